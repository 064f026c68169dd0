//! End-to-end tests of the renderer on the real device (lavapipe where there is no GPU).

mod common;

use common::{coverage, mse, renderer, unlit_renderer};
use glam::Vec3;
use shapepose::camera::{FIELD_OF_VIEW_DEG, Viewpoint, ViewpointRanges, ViewpointSampler};
use shapepose::mesh::obj::{self, ObjOptions};
use shapepose::mesh::procedural::{self, Category, uv_sphere};
use shapepose::mesh::{Material, Mesh};
use shapepose::render::{IMAGE_SIZE, RenderSettings, Renderer, View};

fn pose(azimuth: f32, elevation: f32, radius: f32) -> shapepose::camera::Pose {
    Viewpoint::new(azimuth, elevation, radius).unwrap().pose()
}

#[test]
fn sphere_silhouette_matches_its_analytic_projected_area() {
    let radius = 0.3;
    let sphere = uv_sphere(
        radius,
        Vec3::ZERO,
        64,
        128,
        Material::color("white", [1.0; 3]),
    );
    let r = unlit_renderer();
    let mesh = r.upload(&sphere).unwrap();
    let focal = (IMAGE_SIZE as f32 / 2.0) / (FIELD_OF_VIEW_DEG.to_radians() / 2.0).tan();
    for (az, el, d) in [
        (0.0, 0.0, 1.6),
        (37.0, 25.0, 1.2),
        (-120.0, -40.0, 2.5),
        (200.0, 80.0, 0.9),
    ] {
        let images = r.render_poses(&mesh, &[pose(az, el, d)]).unwrap();
        // A sphere seen from distance d subtends a cone of half-angle asin(R/d); its silhouette is
        // a disc of radius f·tan(asin(R/d)) pixels.
        let expected = std::f32::consts::PI * (focal * (radius / d).asin().tan()).powi(2);
        let measured = coverage(&images, 0);
        let error = (measured - expected).abs() / expected;
        assert!(
            error < 0.03,
            "az {az} el {el} d {d}: {measured:.1} px vs {expected:.1} px ({:.2}%)",
            error * 100.0
        );
    }
}

#[test]
fn near_object_occludes_far_one_whatever_the_draw_order() {
    let near = uv_sphere(
        0.15,
        Vec3::new(0.0, 0.0, 0.4),
        16,
        32,
        Material::color("red", [1.0, 0.0, 0.0]),
    );
    let far = uv_sphere(
        0.35,
        Vec3::new(0.0, 0.0, -0.4),
        16,
        32,
        Material::color("blue", [0.0, 0.0, 1.0]),
    );
    let r = unlit_renderer();
    let near_first = r.upload(&near.clone().merge(far.clone())).unwrap();
    let far_first = r.upload(&far.merge(near)).unwrap();
    let front = pose(0.0, 0.0, 2.0);
    let images = r
        .render(&[
            View {
                mesh: &near_first,
                pose: front,
            },
            View {
                mesh: &far_first,
                pose: front,
            },
        ])
        .unwrap();
    let c = IMAGE_SIZE / 2;
    for i in 0..2 {
        assert_eq!(
            images.pixel(i, c, c),
            [1.0, 0.0, 0.0],
            "view {i}: centre should be the near red sphere"
        );
        // Beyond the red sphere's silhouette but inside the blue one's.
        assert_eq!(images.pixel(i, c + 20, c), [0.0, 0.0, 1.0], "view {i}");
    }
    assert_eq!(mse(&images, 0, &images, 1), 0.0);
    // From behind, the blue sphere hides the red one entirely.
    let back = r
        .render_poses(&near_first, &[pose(180.0, 0.0, 2.0)])
        .unwrap();
    assert_eq!(back.pixel(0, c, c), [0.0, 0.0, 1.0]);
}

#[test]
fn same_pose_gives_identical_images_and_different_poses_differ() {
    let mesh = renderer()
        .upload(&procedural::instance(Category::Mug, 4))
        .unwrap();
    let mut sampler = ViewpointSampler::new(ViewpointRanges::default(), 9).unwrap();
    let poses: Vec<_> = sampler.sample_many(6).iter().map(Viewpoint::pose).collect();
    let a = renderer().render_poses(&mesh, &poses).unwrap();
    let b = renderer().render_poses(&mesh, &poses).unwrap();
    assert_eq!(a, b);
    // A second device gives the same pixels too.
    let other = Renderer::new(RenderSettings::default()).unwrap();
    let c = other
        .render_poses(
            &other
                .upload(&procedural::instance(Category::Mug, 4))
                .unwrap(),
            &poses,
        )
        .unwrap();
    assert_eq!(a, c);
    for i in 1..poses.len() {
        assert!(
            mse(&a, 0, &a, i) > 1e-4,
            "view 0 and view {i} are the same image"
        );
    }
}

#[test]
fn batching_does_not_change_any_view() {
    // Tiles of 2×2 per pass force several passes and atlas sizes within one submission, and every
    // lane must draw a view exactly as lane 0 does alone.
    let r = Renderer::new(RenderSettings {
        tiles_per_side: 2,
        ..RenderSettings::default()
    })
    .unwrap();
    common::assert_batching_keeps_every_view(&r);
}

#[test]
fn inside_of_a_bowl_is_visible_from_above() {
    let c = IMAGE_SIZE / 2;
    // A closed procedural bowl (thick wall): looking down, the centre is the lit inner floor.
    let bowl = procedural::instance(Category::Bowl, 0);
    let mesh = renderer().upload(&bowl).unwrap();
    assert!(!mesh.is_two_sided());
    let top = renderer()
        .render_poses(&mesh, &[pose(0.0, 85.0, 1.6)])
        .unwrap();
    // Lit by the light, not only by ambient light: facing the camera and the light, the floor is
    // well above the ambient share of its glaze colour.
    let glaze = bowl.materials().last().unwrap().diffuse;
    let centre = top.pixel(0, c, c);
    let ambient_only: f32 = glaze
        .iter()
        .map(|g| g * RenderSettings::default().ambient)
        .sum();
    assert!(
        centre.iter().sum::<f32>() > 2.0 * ambient_only,
        "bowl floor {centre:?} is no brighter than ambient light on {glaze:?}"
    );

    // An open, zero-thickness hemisphere (normals outward only): its inside is made of back faces,
    // drawn two-sided and lit with the flipped normal, so it is brighter than ambient light alone.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("cup.obj");
    std::fs::write(&path, hemisphere_obj(12, 24)).unwrap();
    std::fs::write(dir.path().join("cup.mtl"), "newmtl green\nKd 0 1 0\n").unwrap();
    let cup = obj::load(&path, &ObjOptions::default()).unwrap();
    let mesh = renderer().upload(&cup).unwrap();
    assert!(mesh.is_two_sided());
    let inside = renderer()
        .render_poses(&mesh, &[pose(0.0, 89.0, 1.6)])
        .unwrap();
    let [r, g, b] = inside.pixel(0, c, c);
    let ambient = RenderSettings::default().ambient;
    assert!(
        g > ambient + 0.3 && r < 0.05 && b < 0.05,
        "inside of the open cup: {:?}",
        [r, g, b]
    );
}

/// A bowl-shaped open hemisphere (the lower half of a sphere) as OBJ text, faces wound so their
/// normals point outward (down and out), with `mtllib cup.mtl`.
fn hemisphere_obj(rings: u32, slices: u32) -> String {
    let mut text = String::from("mtllib cup.mtl\nusemtl green\n");
    for k in 0..=rings {
        let t = std::f32::consts::FRAC_PI_2 * k as f32 / rings as f32; // 0 at the bottom pole
        for s in 0..slices {
            let a = std::f32::consts::TAU * s as f32 / slices as f32;
            text += &format!(
                "v {} {} {}\n",
                t.sin() * a.sin(),
                -t.cos(),
                t.sin() * a.cos()
            );
        }
    }
    let at = |k: u32, s: u32| k * slices + (s % slices) + 1;
    for k in 0..rings {
        for s in 0..slices {
            let (a0, a1, b0, b1) = (at(k, s), at(k, s + 1), at(k + 1, s), at(k + 1, s + 1));
            text += &format!("f {a0} {b1} {a1}\nf {a0} {b0} {b1}\n");
        }
    }
    text
}

#[test]
fn obj_with_mtl_and_png_texture_renders_the_texture() {
    let dir = tempfile::tempdir().unwrap();
    // A texture whose top half is red and bottom half green, on a unit quad facing +Z.
    let texture = image::RgbImage::from_fn(16, 16, |_, y| {
        if y < 8 {
            image::Rgb([255, 0, 0])
        } else {
            image::Rgb([0, 255, 0])
        }
    });
    texture.save(dir.path().join("label.png")).unwrap();
    std::fs::write(
        dir.path().join("quad.mtl"),
        "newmtl label\nKd 1 1 1\nmap_Kd label.png\n",
    )
    .unwrap();
    let obj_text = "mtllib quad.mtl\nv -1 -1 0\nv 1 -1 0\nv 1 1 0\nv -1 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nvn 0 0 1\nusemtl label\nf 1/1/1 2/2/1 3/3/1 4/4/1\n";
    std::fs::write(dir.path().join("quad.obj"), obj_text).unwrap();
    let quad: Mesh = obj::load(&dir.path().join("quad.obj"), &ObjOptions::default()).unwrap();
    assert!(quad.materials()[0].texture.is_some());
    let r = unlit_renderer();
    let images = r
        .render_poses(&r.upload(&quad).unwrap(), &[pose(0.0, 0.0, 1.6)])
        .unwrap();
    let c = IMAGE_SIZE / 2;
    let upper = images.pixel(0, c, c - 15);
    let lower = images.pixel(0, c, c + 15);
    assert!(
        upper[0] > 0.9 && upper[1] < 0.1,
        "upper half should be red: {upper:?}"
    );
    assert!(
        lower[1] > 0.9 && lower[0] < 0.1,
        "lower half should be green: {lower:?}"
    );
}

#[test]
fn every_category_fills_the_frame_without_clipping_and_instances_differ() {
    let r = renderer();
    let mut sampler = ViewpointSampler::new(ViewpointRanges::default(), 5).unwrap();
    let poses: Vec<_> = sampler
        .sample_many(16)
        .iter()
        .map(Viewpoint::pose)
        .collect();
    let last = IMAGE_SIZE - 1;
    for category in Category::ALL {
        let a = r
            .render_poses(
                &r.upload(&procedural::instance(category, 0)).unwrap(),
                &poses,
            )
            .unwrap();
        let b = r
            .render_poses(
                &r.upload(&procedural::instance(category, 1)).unwrap(),
                &poses,
            )
            .unwrap();
        for i in 0..poses.len() {
            // Nothing touches the border: the object is not clipped.
            for t in 0..IMAGE_SIZE {
                for (x, y) in [(t, 0), (t, last), (0, t), (last, t)] {
                    assert_eq!(
                        a.pixel(i, x, y),
                        [0.0; 3],
                        "{category} view {i} touches the border at ({x}, {y})"
                    );
                }
            }
            // The object covers a good part of the frame.
            let plane = (IMAGE_SIZE * IMAGE_SIZE) as usize;
            let covered = (0..plane)
                .filter(|&p| a.view(i)[p] + a.view(i)[plane + p] + a.view(i)[2 * plane + p] > 0.0)
                .count();
            assert!(
                covered as f32 > 0.08 * plane as f32,
                "{category} view {i} covers only {covered} pixels"
            );
            assert!(
                mse(&a, i, &b, i) > 1e-4,
                "{category} instances 0 and 1 look the same from view {i}"
            );
        }
    }
}

#[test]
fn non_finite_pose_and_oversized_batch_are_errors_not_panics() {
    let r = renderer();
    let mesh = r.upload(&procedural::instance(Category::Can, 0)).unwrap();
    let mut bad = pose(0.0, 0.0, 1.6);
    bad.position.x = f32::NAN;
    let err = r
        .render_poses(&mesh, &[pose(10.0, 10.0, 1.6), bad])
        .unwrap_err();
    assert!(
        err.to_string().contains("view 1 has a non-finite pose"),
        "{err}"
    );
    // An oversized request is refused up front rather than allocating gigabytes.
    let too_many = vec![pose(0.0, 0.0, 1.6); shapepose::render::MAX_VIEWS_PER_CALL + 1];
    let err = r.render_poses(&mesh, &too_many).unwrap_err();
    assert!(err.to_string().contains("expected at most 16384"), "{err}");
}

#[test]
fn textures_larger_than_the_device_allows_still_upload_and_render() {
    // A texture wider than any device's limit (wgpu's default maximum is 8192 texels).
    let width = 20_000;
    let rgba: Vec<u8> = (0..width).flat_map(|_| [0, 0, 255, 255]).collect();
    let texture = shapepose::mesh::Texture::new(width, 1, rgba).unwrap();
    let material = Material {
        name: "wide".into(),
        diffuse: [1.0; 3],
        texture: Some(texture),
    };
    let sphere = uv_sphere(0.3, Vec3::ZERO, 16, 32, material);
    let r = unlit_renderer();
    let images = r
        .render_poses(&r.upload(&sphere).unwrap(), &[pose(0.0, 0.0, 1.6)])
        .unwrap();
    let c = IMAGE_SIZE / 2;
    assert_eq!(images.pixel(0, c, c), [0.0, 0.0, 1.0]);
}

#[test]
fn closed_surfaces_face_outward_and_are_lit_from_the_camera_side() {
    // If normals or winding were inside out, the visible side of a sphere would get ambient light
    // only (or be culled away entirely).
    let sphere = uv_sphere(0.3, Vec3::ZERO, 32, 64, Material::color("white", [1.0; 3]));
    assert!(sphere.is_closed_outward());
    let r = renderer();
    let mesh = r.upload(&sphere).unwrap();
    assert!(!mesh.is_two_sided());
    let images = r.render_poses(&mesh, &[pose(20.0, 10.0, 1.6)]).unwrap();
    let c = IMAGE_SIZE / 2;
    let settings = RenderSettings::default();
    let centre = images.pixel(0, c, c)[0];
    assert!(
        centre > settings.ambient + 0.5 * settings.diffuse,
        "centre {centre}"
    );
}

#[test]
fn the_light_turns_with_the_camera() {
    // The shader lights with a direction fixed in the camera's frame (up, left and in front of
    // it), turned into world space per view. A sphere looks the same from every side then: lit
    // alike, its highlight where the light direction meets the sphere, seen from the camera. A
    // light fixed in world space would light the far side of it from some of these cameras, and
    // from others move the highlight across it or leave the visible side in ambient light only.
    let radius = 0.3;
    let distance = 1.6;
    let grey = 0.8;
    let sphere = uv_sphere(
        radius,
        Vec3::ZERO,
        64,
        128,
        Material::color("grey", [grey; 3]),
    );
    let r = renderer();
    let mesh = r.upload(&sphere).unwrap();
    let viewpoints = [
        (0.0, 0.0),
        (180.0, 0.0),
        (90.0, 0.0),
        (-90.0, 0.0),
        (30.0, 60.0),
        (210.0, -40.0),
    ];
    let poses: Vec<_> = viewpoints
        .iter()
        .map(|&(az, el)| pose(az, el, distance))
        .collect();
    let images = r.render_poses(&mesh, &poses).unwrap();

    // Where the highlight must be: the sphere's point whose normal is the light direction (the
    // brightest Lambert shading), projected into the image (+X right, +Y up, the camera on +Z).
    let settings = RenderSettings::default();
    let light = settings.light_direction.normalize();
    assert!(light.z > 0.0, "the light is in front of the camera");
    let focal = (IMAGE_SIZE as f32 / 2.0) / (FIELD_OF_VIEW_DEG.to_radians() / 2.0).tan();
    let depth = distance - radius * light.z;
    let centre = IMAGE_SIZE as f32 / 2.0;
    let expected = (
        centre + focal * radius * light.x / depth,
        centre - focal * radius * light.y / depth,
    );
    let brightest = (grey * (settings.ambient + settings.diffuse)).min(1.0);

    let plane = (IMAGE_SIZE * IMAGE_SIZE) as usize;
    let total = |i: usize| images.view(i).iter().sum::<f32>();
    for (i, &(az, el)) in viewpoints.iter().enumerate() {
        // The same picture from every side, as bright overall.
        assert!(
            mse(&images, i, &images, 0) < 1e-5,
            "az {az} el {el} looks different from az 0 el 0: mse {}",
            mse(&images, i, &images, 0)
        );
        assert!(
            (total(i) - total(0)).abs() < 0.005 * total(0),
            "az {az} el {el}: brightness {} vs {}",
            total(i),
            total(0)
        );
        // The highlight is fully lit, and centred where the light meets the sphere.
        let red = &images.view(i)[..plane];
        let peak = red.iter().copied().fold(0.0, f32::max);
        assert!(
            (peak - brightest).abs() < 0.02,
            "az {az} el {el}: brightest value {peak}, expected {brightest}"
        );
        let lit: Vec<(f32, f32)> = (0..plane)
            .filter(|&p| red[p] >= peak - 0.02)
            .map(|p| {
                let (x, y) = (p % IMAGE_SIZE as usize, p / IMAGE_SIZE as usize);
                (x as f32 + 0.5, y as f32 + 0.5)
            })
            .collect();
        let n = lit.len() as f32;
        let (x, y) = lit
            .iter()
            .fold((0.0, 0.0), |(sx, sy), (x, y)| (sx + x / n, sy + y / n));
        assert!(
            (x - expected.0).abs() < 2.0 && (y - expected.1).abs() < 2.0,
            "az {az} el {el}: highlight at ({x:.1}, {y:.1}), expected ({:.1}, {:.1})",
            expected.0,
            expected.1
        );
    }
}
