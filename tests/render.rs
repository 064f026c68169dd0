//! End-to-end tests of the renderer on the real device (lavapipe where there is no GPU).

mod common;

use std::path::Path;

use common::{coverage, mse, renderer, unlit_renderer};
use glam::Vec3;
use shapepose::camera::{FIELD_OF_VIEW_DEG, Viewpoint, ViewpointRanges, ViewpointSampler};
use shapepose::mesh::obj::{self, ObjOptions};
use shapepose::mesh::procedural::{self, Category, uv_sphere};
use shapepose::mesh::{Material, Mesh};
use shapepose::render::{IMAGE_SIZE, RenderOutput, RenderSettings, Renderer, View};

fn pose(azimuth: f32, elevation: f32, radius: f32) -> shapepose::camera::Pose {
    Viewpoint::new(azimuth, elevation, radius).unwrap().pose()
}

/// A finely tessellated white sphere of radius 0.3 at the origin, and its radius.
fn white_sphere() -> (f32, Mesh) {
    let radius = 0.3;
    let sphere = uv_sphere(
        radius,
        Vec3::ZERO,
        64,
        128,
        Material::color("white", [1.0; 3]),
    );
    (radius, sphere)
}

#[test]
fn sphere_silhouette_matches_its_analytic_projected_area() {
    let (radius, sphere) = white_sphere();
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
fn depth_views_give_the_analytic_depth_of_a_sphere_and_its_exact_silhouette() {
    let (radius, sphere) = white_sphere();
    let depth_renderer = Renderer::new(RenderSettings {
        msaa_samples: 1,
        output: RenderOutput::Depth,
        ..RenderSettings::default()
    })
    .unwrap();
    let colour_renderer = Renderer::new(RenderSettings {
        msaa_samples: 1,
        ..RenderSettings::default()
    })
    .unwrap();
    let focal = (IMAGE_SIZE as f32 / 2.0) / (FIELD_OF_VIEW_DEG.to_radians() / 2.0).tan();
    for (az, el, d) in [(0.0, 0.0, 1.6), (37.0, 25.0, 1.2), (-120.0, -40.0, 2.5)] {
        let at = [pose(az, el, d)];
        let depth = depth_renderer
            .render_poses(&depth_renderer.upload(&sphere).unwrap(), &at)
            .unwrap();
        let depth = shapepose::render::decode_depth(depth.view(0));
        let colour = colour_renderer
            .render_poses(&colour_renderer.upload(&sphere).unwrap(), &at)
            .unwrap();
        let mut checked = 0;
        for y in 0..IMAGE_SIZE {
            for x in 0..IMAGE_SIZE {
                let z = depth[(y * IMAGE_SIZE + x) as usize];
                // The object's pixels are exactly the colour view's lit ones.
                let lit = colour.pixel(0, x, y).iter().any(|&v| v > 0.0);
                assert_eq!(
                    z > 0.0,
                    lit,
                    "az {az}: pixel ({x}, {y}) depth {z}, lit {lit}"
                );
                if z == 0.0 {
                    continue;
                }
                // The ray through the pixel's centre, in camera space with unit depth, meets the
                // sphere (centre at depth d on the axis) at depth t: |t·ray − (0, 0, d)| = R.
                let (u, v) = (
                    (x as f32 + 0.5 - 60.0) / focal,
                    (60.0 - (y as f32 + 0.5)) / focal,
                );
                let a = u * u + v * v + 1.0;
                let disc = d * d - a * (d * d - radius * radius);
                if disc < 1e-3 {
                    continue; // the rim, where the tessellated sphere and the ideal one part
                }
                let t = (d - disc.sqrt()) / a;
                assert!(
                    (z - t).abs() < 2e-3,
                    "az {az} el {el} d {d}: pixel ({x}, {y}) depth {z} m, analytic {t} m"
                );
                checked += 1;
            }
        }
        assert!(checked > 500, "{checked} pixels checked");
    }
    // Depth is drawn without multisampling.
    let err = Renderer::new(RenderSettings {
        output: RenderOutput::Depth,
        ..RenderSettings::default()
    })
    .err()
    .unwrap();
    assert!(err.to_string().contains("msaa_samples 1"), "{err}");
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

/// The label of [`atlas_can`]: sharp stripes, at label coordinates `(u, v)` in `[0, 1]²`.
fn label(u: f32, v: f32) -> image::Rgb<u8> {
    if ((u * 16.0) as u32).is_multiple_of(2) {
        image::Rgb([220, 30, 30])
    } else if ((v * 8.0) as u32).is_multiple_of(2) {
        image::Rgb([250, 220, 40])
    } else {
        image::Rgb([20, 20, 20])
    }
}

/// A finely tessellated textured can, as a scanner writes one: a side of `segments × rings` quads
/// whose texture is an atlas of `charts × charts` UV charts, each a block of the side placed in
/// its own (shuffled) tile of the texture, so that every chart border is a UV seam on duplicated
/// vertices; a lid on its own UV island; sharp label stripes. Normals are per vertex, or with
/// `flat` per face, as flat-shaded exports write them: then no two side faces share a vertex.
fn atlas_can(dir: &Path, segments: u32, rings: u32, charts: u32, flat: bool) -> std::path::PathBuf {
    let tiles = charts + 1; // one more row and column of tiles: the lid's island is the last tile
    let tile_px = 32u32;
    let size = tiles * tile_px;
    // Chart (a, b) lives in tile `place[a * charts + b]`: a fixed shuffle.
    let place: Vec<u32> = (0..charts * charts)
        .map(|k| (k * 7 + 3) % (charts * charts))
        .collect();
    let tile_of = |k: u32| (place[k as usize] % charts, place[k as usize] / charts);
    let mut texture = image::RgbImage::from_pixel(size, size, image::Rgb([240, 240, 240]));
    for a in 0..charts {
        for b in 0..charts {
            let (tx, ty) = tile_of(a * charts + b);
            for y in 0..tile_px {
                for x in 0..tile_px {
                    let u = (a as f32 + (x as f32 + 0.5) / tile_px as f32) / charts as f32;
                    let v = (b as f32 + (y as f32 + 0.5) / tile_px as f32) / charts as f32;
                    texture.put_pixel(tx * tile_px + x, ty * tile_px + y, label(u, v));
                }
            }
        }
    }
    let lid_tile = (charts, charts);
    for y in 0..tile_px {
        for x in 0..tile_px {
            let (dx, dy) = (x as f32 - 16.0, y as f32 - 16.0);
            if dx * dx + dy * dy < 14.0 * 14.0 {
                let pixel = image::Rgb([30, 60, 200]);
                texture.put_pixel(lid_tile.0 * tile_px + x, lid_tile.1 * tile_px + y, pixel);
            }
        }
    }
    texture.save(dir.join("label.png")).unwrap();
    std::fs::write(
        dir.join("can.mtl"),
        "newmtl label\nKd 1 1 1\nmap_Kd label.png\n",
    )
    .unwrap();

    let (radius, height) = (0.3f32, 0.8f32);
    let mut text = String::from("mtllib can.mtl\nusemtl label\n");
    let mut count = 0u32;
    let mut vertex = |text: &mut String, p: [f32; 3], uv: [f32; 2], n: [f32; 3]| -> u32 {
        // OBJ's v runs up from the bottom of the texture.
        *text += &format!(
            "v {} {} {}\nvt {} {}\nvn {} {} {}\n",
            p[0],
            p[1],
            p[2],
            uv[0],
            1.0 - uv[1],
            n[0],
            n[1],
            n[2]
        );
        count += 1;
        count
    };
    let (cw, ch) = (segments / charts, rings / charts);
    for a in 0..charts {
        for b in 0..charts {
            let (tx, ty) = tile_of(a * charts + b);
            let mut ids = vec![vec![0u32; ch as usize + 1]; cw as usize + 1];
            for (di, column) in ids.iter_mut().enumerate() {
                for (dj, id) in column.iter_mut().enumerate() {
                    let (i, j) = (a * cw + di as u32, b * ch + dj as u32);
                    let angle = i as f32 / segments as f32 * std::f32::consts::TAU;
                    let y = -height / 2.0 + height * j as f32 / rings as f32;
                    let uv = [
                        (tx as f32 + di as f32 / cw as f32) * tile_px as f32 / size as f32,
                        (ty as f32 + dj as f32 / ch as f32) * tile_px as f32 / size as f32,
                    ];
                    let (c, s) = (angle.cos(), angle.sin());
                    *id = vertex(&mut text, [radius * c, y, radius * s], uv, [c, 0.0, s]);
                }
            }
            for di in 0..cw as usize {
                for dj in 0..ch as usize {
                    let (p, q, r, t) = (
                        ids[di][dj],
                        ids[di + 1][dj],
                        ids[di + 1][dj + 1],
                        ids[di][dj + 1],
                    );
                    if flat {
                        let angle = ((a * cw) as f32 + di as f32 + 0.5) / segments as f32
                            * std::f32::consts::TAU;
                        text += &format!("vn {} 0 {}\n", angle.cos(), angle.sin());
                        let nn = -1;
                        text += &format!("f {p}/{p}/{nn} {t}/{t}/{nn} {r}/{r}/{nn} {q}/{q}/{nn}\n");
                    } else {
                        text += &format!("f {p}/{p}/{p} {t}/{t}/{t} {r}/{r}/{r} {q}/{q}/{q}\n");
                    }
                }
            }
        }
    }
    // The lid: rings around its centre, mapped into the lid's tile.
    let lid_rings = 20;
    let to_lid_uv = |x: f32, z: f32| {
        [
            (lid_tile.0 as f32 + 0.5 + 0.45 * x / radius) * tile_px as f32 / size as f32,
            (lid_tile.1 as f32 + 0.5 + 0.45 * z / radius) * tile_px as f32 / size as f32,
        ]
    };
    let up = [0.0, 1.0, 0.0];
    let centre = vertex(&mut text, [0.0, height / 2.0, 0.0], to_lid_uv(0.0, 0.0), up);
    let mut rings_ids = Vec::new();
    for k in 1..=lid_rings {
        let r = radius * k as f32 / lid_rings as f32;
        let ring: Vec<u32> = (0..segments)
            .map(|i| {
                let angle = i as f32 / segments as f32 * std::f32::consts::TAU;
                let (x, z) = (r * angle.cos(), r * angle.sin());
                vertex(&mut text, [x, height / 2.0, z], to_lid_uv(x, z), up)
            })
            .collect();
        rings_ids.push(ring);
    }
    let n = segments as usize;
    for i in 0..n {
        let (a, b) = (rings_ids[0][i], rings_ids[0][(i + 1) % n]);
        text += &format!("f {centre}/{centre}/{centre} {b}/{b}/{b} {a}/{a}/{a}\n");
    }
    for k in 0..lid_rings as usize - 1 {
        for i in 0..n {
            let (a, b) = (rings_ids[k][i], rings_ids[k][(i + 1) % n]);
            let (c, d) = (rings_ids[k + 1][(i + 1) % n], rings_ids[k + 1][i]);
            text += &format!("f {a}/{a}/{a} {b}/{b}/{b} {c}/{c}/{c} {d}/{d}/{d}\n");
        }
    }
    let path = dir.join("can.obj");
    std::fs::write(&path, text).unwrap();
    path
}

#[test]
fn simplifying_a_textured_seamed_mesh_to_the_budget_keeps_its_look() {
    for flat in [false, true] {
        simplified_can_looks_like_the_full_one(flat);
    }
}

/// Renders [`atlas_can`] (31,800 triangles) simplified to the default budget and in full from
/// eight viewpoints: mean SSIM at least 0.95, and no view loses more than 1% of its lit pixels.
fn simplified_can_looks_like_the_full_one(flat: bool) {
    let dir = tempfile::tempdir().unwrap();
    let path = atlas_can(dir.path(), 200, 60, 10, flat);
    let load = |budget| {
        obj::load(
            &path,
            &ObjOptions {
                triangle_budget: budget,
                ..ObjOptions::default()
            },
        )
        .unwrap()
    };
    let full = load(usize::MAX);
    assert!(full.triangle_count() > 20_000, "{}", full.triangle_count());
    let simplified = load(shapepose::mesh::DEFAULT_TRIANGLE_BUDGET);
    assert!(simplified.triangle_count() < full.triangle_count());
    let r = renderer();
    let poses: Vec<_> = [
        (0.0, 10.0),
        (45.0, 30.0),
        (90.0, -10.0),
        (135.0, 60.0),
        (180.0, 20.0),
        (-135.0, 0.0),
        (-90.0, 45.0),
        (-45.0, 75.0),
    ]
    .iter()
    .map(|&(az, el)| pose(az, el, 1.6))
    .collect();
    let a = r.render_poses(&r.upload(&full).unwrap(), &poses).unwrap();
    let b = r
        .render_poses(&r.upload(&simplified).unwrap(), &poses)
        .unwrap();
    let mut scores = Vec::new();
    for i in 0..poses.len() {
        let ssim = shapepose::eval::metrics::view_ssim(a.view(i), b.view(i));
        // Lit pixels of the full render that the simplified one draws (near) black.
        let plane = a.view(i).len() / 3;
        let lit = |view: &[f32], p: usize| (0..3).any(|c| view[c * plane + p] > 0.02);
        let full_lit = (0..plane).filter(|&p| lit(a.view(i), p)).count();
        let lost = (0..plane)
            .filter(|&p| lit(a.view(i), p) && !lit(b.view(i), p))
            .count();
        scores.push((ssim, lost as f64 / full_lit as f64));
    }
    let mean = scores.iter().map(|s| s.0).sum::<f64>() / scores.len() as f64;
    let triangles = (full.triangle_count(), simplified.triangle_count());
    assert!(
        mean >= 0.95,
        "flat {flat}, {triangles:?}: mean SSIM {mean}: {scores:?}"
    );
    for (i, (_, lost)) in scores.iter().enumerate() {
        assert!(
            *lost <= 0.01,
            "flat {flat}, {triangles:?}: view {i} lost {lost} of its lit pixels: {scores:?}"
        );
    }
    // It was simplified, not kept whole: at most twice the budget.
    assert!(
        triangles.1 <= 2 * shapepose::mesh::DEFAULT_TRIANGLE_BUDGET,
        "{triangles:?}"
    );
}

/// How [`labelled_bottle`]'s label lies on its glass.
#[derive(Debug, Clone, Copy)]
enum LabelFit {
    /// A thin shell just outside the glass (0.4% of the radius), as a modeller wraps a label
    /// round a bottle: the glass runs on beneath it.
    Shell,
    /// In the glass's place, with vertices of its own at the glass's positions: the surface is
    /// closed, its two materials meeting along the label's edges.
    Inlay,
    /// As [`LabelFit::Inlay`], its positions written with rounding noise (up to 2e-5 of the
    /// radius), so that its borders with the glass are no exact seam.
    NoisyInlay,
}

/// A wine bottle as a modeller builds one, 5,376 triangles: a black glass cylinder of 384 × 6
/// quads with its ends capped, and a paper label, a band of a sixth of its height textured with
/// sharp stripes, its own material and UV chart (`u` once round, a seam where it closes).
fn labelled_bottle(dir: &Path, fit: LabelFit) -> std::path::PathBuf {
    let mut texture = image::RgbImage::new(128, 32);
    for (x, y, pixel) in texture.enumerate_pixels_mut() {
        *pixel = if (x / 8).is_multiple_of(4) {
            image::Rgb([200, 40, 40])
        } else if (50..80).contains(&x) && (8..24).contains(&y) {
            image::Rgb([40, 60, 180])
        } else {
            image::Rgb([235, 225, 200])
        };
    }
    texture.save(dir.join("label.png")).unwrap();
    std::fs::write(
        dir.join("bottle.mtl"),
        "newmtl glass\nKd 0 0 0\nnewmtl label\nKd 1 1 1\nmap_Kd label.png\n",
    )
    .unwrap();
    let (segments, rings, radius) = (384usize, 7usize, 0.15f32);
    let label_rings = [3usize, 4]; // the band between these rings
    let height_of = |j: usize| -0.5 + j as f32 / (rings - 1) as f32;
    let at = |r: f32, i: usize, j: usize| {
        let angle = (i % segments) as f32 / segments as f32 * std::f32::consts::TAU;
        [r * angle.cos(), height_of(j), r * angle.sin()]
    };
    let mut positions: Vec<[f32; 3]> = Vec::new();
    let mut point = |p: [f32; 3]| {
        positions.push(p);
        positions.len()
    };
    let glass: Vec<Vec<usize>> = (0..rings)
        .map(|j| (0..segments).map(|i| point(at(radius, i, j))).collect())
        .collect();
    let label: Vec<Vec<usize>> = (label_rings[0]..=label_rings[1])
        .map(|j| {
            (0..=segments)
                .map(|i| {
                    let r = match fit {
                        LabelFit::Shell => radius * 1.004,
                        LabelFit::Inlay => radius,
                        LabelFit::NoisyInlay => {
                            radius * (1.0 + 1e-5 * ((i % segments * 7 + j) % 3) as f32)
                        }
                    };
                    point(at(r, i, j))
                })
                .collect()
        })
        .collect();
    let (bottom, top) = (point([0.0, -0.5, 0.0]), point([0.0, 0.5, 0.0]));
    let mut text = String::from("mtllib bottle.mtl\n");
    for p in &positions {
        text += &format!("v {} {} {}\n", p[0], p[1], p[2]);
    }
    // One plain texture coordinate for the glass, then the label's chart.
    text += "vt 0.5 0.5\n";
    let (a, b) = (label_rings[0], label_rings[1]);
    for j in a..=b {
        for i in 0..=segments {
            text += &format!(
                "vt {} {}\n",
                i as f32 / segments as f32,
                (j - a) as f32 / (b - a) as f32
            );
        }
    }
    let label_uv = |i: usize, j: usize| 2 + (j - a) * (segments + 1) + i;
    let quad = |text: &mut String, [p, q, r, s]: [(usize, usize); 4]| {
        *text += &format!("f {}/{} {}/{} {}/{}\n", p.0, p.1, s.0, s.1, q.0, q.1);
        *text += &format!("f {}/{} {}/{} {}/{}\n", q.0, q.1, s.0, s.1, r.0, r.1);
    };
    text += "usemtl glass\n";
    for j in 0..rings - 1 {
        let under_label = (a..b).contains(&j);
        if under_label && !matches!(fit, LabelFit::Shell) {
            continue;
        }
        for i in 0..segments {
            let g = |i: usize, j: usize| (glass[j][i % segments], 1);
            quad(
                &mut text,
                [g(i, j), g(i + 1, j), g(i + 1, j + 1), g(i, j + 1)],
            );
        }
    }
    for i in 0..segments {
        let (p, q) = (glass[0][i], glass[0][(i + 1) % segments]);
        text += &format!("f {bottom}/1 {p}/1 {q}/1\n");
        let (p, q) = (glass[rings - 1][i], glass[rings - 1][(i + 1) % segments]);
        text += &format!("f {top}/1 {q}/1 {p}/1\n");
    }
    text += "usemtl label\n";
    for j in a..b {
        for i in 0..segments {
            let l = |i: usize, j: usize| (label[j - a][i], label_uv(i, j));
            quad(
                &mut text,
                [l(i, j), l(i + 1, j), l(i + 1, j + 1), l(i, j + 1)],
            );
        }
    }
    let path = dir.join("bottle.obj");
    std::fs::write(&path, text).unwrap();
    path
}

/// A wine bottle's paper label (a thin textured band on a cylinder, its own material and chart)
/// keeps its look through simplification to the default budget, whether it is a shell over the
/// glass or an inlay whose borders with the glass are exact or written with rounding noise: no
/// stripe of the black glass beneath or beside it shows through. An inlaid label's bottle stays
/// closed: its borders move with the glass's, opening no crack.
#[test]
fn a_bottles_label_survives_simplification() {
    for fit in [LabelFit::Shell, LabelFit::Inlay, LabelFit::NoisyInlay] {
        let dir = tempfile::tempdir().unwrap();
        let path = labelled_bottle(dir.path(), fit);
        let load = |triangle_budget| {
            obj::load(
                &path,
                &ObjOptions {
                    triangle_budget,
                    ..ObjOptions::default()
                },
            )
            .unwrap()
        };
        let budget = shapepose::mesh::DEFAULT_TRIANGLE_BUDGET;
        let (full, simplified) = (load(usize::MAX), load(budget));
        assert!(full.triangle_count() >= 5376, "{fit:?}");
        assert!(
            simplified.triangle_count() <= budget,
            "{fit:?}: {} triangles",
            simplified.triangle_count()
        );
        if matches!(fit, LabelFit::Inlay) {
            assert!(full.is_watertight());
            assert!(simplified.is_watertight(), "{fit:?}: a crack opened");
        }
        let report = shapepose::bench::simplify(&path, obj::UpAxis::Y, budget, 8).unwrap();
        assert!(report.keeps_its_look(), "{fit:?}: {report}");
    }
}
