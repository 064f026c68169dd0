//! Seeded procedural instances of the four categories: the built-in default, since ShapeNet cannot
//! be downloaded everywhere.
//!
//! An instance is addressed by [`Category`] and an integer id; the id seeds every shape parameter
//! and colour, so the same id is the same object everywhere. Ids `0..15` are the training instances
//! and `1000..1050` the test instances ([`Split`]), like the paper's 15 training instances and
//! unseen test meshes; any other id works too.
//!
//! Every body is a surface of revolution about +Y built from a 2-D profile, so walls
//! have thickness and open objects (mugs, bowls) have a real inside surface; the mug handle is a
//! swept, capped tube. Each piece is closed and outward-facing, so the renderer may cull back
//! faces. Meshes stay at a few thousand triangles: lavapipe's cost is per triangle and a 120×120
//! view needs no more.

use std::f32::consts::{PI, TAU};
use std::fmt;
use std::str::FromStr;

use glam::{Vec2, Vec3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::{Material, Mesh, MeshError, MeshPart, Texture, Vertex, face_normal, winding_agreement};

/// The four object categories of the paper.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Category {
    /// A mug: open-topped thick-walled body with a handle.
    Mug,
    /// A bottle: body, shoulder, neck and cap.
    Bottle,
    /// A bowl: open thick shell on a foot.
    Bowl,
    /// A can: cylinder with rims and a recessed lid.
    Can,
}

impl Category {
    /// All categories, in the paper's order of tables.
    pub const ALL: [Category; 4] = [
        Category::Bottle,
        Category::Bowl,
        Category::Can,
        Category::Mug,
    ];

    /// The lowercase name used on the command line and in config files.
    pub fn name(self) -> &'static str {
        match self {
            Category::Mug => "mug",
            Category::Bottle => "bottle",
            Category::Bowl => "bowl",
            Category::Can => "can",
        }
    }

    /// The ShapeNetCore v2 synset folder of the category.
    pub fn shapenet_synset(self) -> &'static str {
        match self {
            Category::Mug => "03797390",
            Category::Bottle => "02876657",
            Category::Bowl => "02880940",
            Category::Can => "02946921",
        }
    }
}

impl fmt::Display for Category {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Category {
    type Err = MeshError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Category::ALL
            .into_iter()
            .find(|c| c.name().eq_ignore_ascii_case(s.trim()))
            .ok_or_else(|| MeshError::UnknownCategory(s.to_string()))
    }
}

/// Which instances a stage may use: training and test instances never overlap.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    /// Instance ids `0..15`.
    Train,
    /// Instance ids `1000..1050`.
    Test,
}

impl Split {
    /// The instance ids of this split.
    pub fn instance_ids(self) -> std::ops::Range<u64> {
        match self {
            Split::Train => 0..15,
            Split::Test => 1000..1050,
        }
    }
}

/// Generates instance `id` of `category`, normalised (bounding-box diagonal 1, centred).
pub fn instance(category: Category, id: u64) -> Mesh {
    // Mix the category into the seed so that mug 3 and can 3 share no parameters.
    let seed = id
        .wrapping_mul(0x9E37_79B9_7F4A_7C15)
        .wrapping_add(category as u64 + 1);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut builder = match category {
        Category::Mug => mug(&mut rng),
        Category::Bottle => bottle(&mut rng),
        Category::Bowl => bowl(&mut rng),
        Category::Can => can(&mut rng),
    };
    builder.name = format!("{category}-{id}");
    builder
        .build()
        .expect("procedural generators build valid meshes")
        .normalized()
}

/// `mesh` painted for instance `id`: each untextured material a random colour of the range the
/// generator paints its own bodies in (saturation 0.1–0.9, value 0.35–0.95), seeded by `id`;
/// textured materials keep their texture and colour. Real models are mostly one plain grey (the
/// YCB scans have no colour at all): painted, a few shapes stand for instances of many colours,
/// as the procedural ones do, and a model does not learn that real objects are grey.
pub fn paint(mesh: Mesh, id: u64) -> Mesh {
    let mut rng = ChaCha8Rng::seed_from_u64(id.wrapping_mul(0xA076_1D64_78BD_642F) ^ 0x7061_696E);
    mesh.map_materials(|material| match material.texture {
        Some(_) => material,
        None => Material::color(
            material.name,
            random_color(&mut rng, [0.1, 0.9], [0.35, 0.95]),
        ),
    })
}

/// A closed UV sphere (poles on ±Y) of one material: test geometry with a known silhouette.
pub fn uv_sphere(radius: f32, centre: Vec3, rings: u32, slices: u32, material: Material) -> Mesh {
    let mut builder = Builder::default();
    let m = builder.material(material);
    let points = (0..=rings)
        .map(|k| {
            let t = PI * k as f32 / rings as f32;
            Vec2::new(radius * t.sin(), -radius * t.cos())
        })
        .collect();
    builder.revolve(&Profile::one_material(points, m), slices as usize);
    let mut mesh = builder.build().expect("a sphere is a valid mesh");
    for v in &mut mesh.vertices {
        v.position = (Vec3::from(v.position) + centre).into();
    }
    mesh
}

/// Number of slices around the axis of every surface of revolution: enough for a round
/// silhouette at 120×120 (about 2 pixels per edge), few enough to keep triangle counts low.
const SLICES: usize = 48;

/// Joints whose segment normals differ by more than this are shaded as creases.
const CREASE_DEG: f32 = 40.0;

/// A 2-D profile `(radius, height)` to revolve about +Y, traversed so that the surface's outside is
/// on the right: the outward normal of a segment with direction `(dr, dy)` is `(dy, −dr)`.
/// Profiles start and end on the axis so that the revolved surface is closed.
struct Profile {
    points: Vec<Vec2>,
    /// Material of the segment from `points[i]` to `points[i + 1]`.
    materials: Vec<usize>,
}

impl Profile {
    fn one_material(points: Vec<Vec2>, material: usize) -> Self {
        let materials = vec![material; points.len() - 1];
        Self { points, materials }
    }

    fn new() -> Self {
        Self {
            points: Vec::new(),
            materials: Vec::new(),
        }
    }

    /// Continues the profile to `(r, y)` with a segment of `material` (the first call only places
    /// the starting point).
    fn to(&mut self, r: f32, y: f32, material: usize) -> &mut Self {
        if !self.points.is_empty() {
            self.materials.push(material);
        }
        self.points.push(Vec2::new(r.max(0.0), y));
        self
    }

    /// Continues from the current point up (or down) to height `y_to` in `steps` segments of
    /// `material`, at the radius `radius(y)` of a curved wall.
    fn along(
        &mut self,
        y_to: f32,
        steps: usize,
        radius: impl Fn(f32) -> f32,
        material: usize,
    ) -> &mut Self {
        let y_from = self.points.last().expect("a profile starts with a point").y;
        for (r, y) in curve(steps, |t| {
            let y = y_from + (y_to - y_from) * t;
            (radius(y), y)
        }) {
            self.to(r, y, material);
        }
        self
    }

    /// Continues from the outer wall's top `(outer_r, y)` over a half-round lip of thickness
    /// `wall` to the inner wall's top `(outer_r − wall, y)`.
    fn rounded_lip(&mut self, outer_r: f32, y: f32, wall: f32, material: usize) -> &mut Self {
        let centre = outer_r - 0.5 * wall;
        for (r, ly) in curve(4, |t| {
            let a = PI * t;
            (centre + 0.5 * wall * a.cos(), y + 0.5 * wall * a.sin())
        }) {
            self.to(r, ly, material);
        }
        self
    }
}

/// Accumulates triangles per material, then packs them into a [`Mesh`] with one part a material.
#[derive(Default)]
struct Builder {
    name: String,
    vertices: Vec<Vertex>,
    triangles: Vec<Vec<u32>>,
    materials: Vec<Material>,
}

impl Builder {
    fn material(&mut self, material: Material) -> usize {
        self.materials.push(material);
        self.triangles.push(Vec::new());
        self.materials.len() - 1
    }

    /// With probability `p_same` reuses material `same`; otherwise adds a new plain material
    /// named `name` with a random colour (saturation and value ranges as in [`random_color`]).
    fn material_or_same(
        &mut self,
        rng: &mut ChaCha8Rng,
        p_same: f64,
        same: usize,
        name: &str,
        saturation: [f32; 2],
        value: [f32; 2],
    ) -> usize {
        if rng.random_bool(p_same) {
            same
        } else {
            self.material(Material::color(name, random_color(rng, saturation, value)))
        }
    }

    fn vertex(&mut self, position: Vec3, normal: Vec3, uv: Vec2) -> u32 {
        self.vertices.push(Vertex {
            position: position.into(),
            normal: normal.normalize_or(Vec3::Y).into(),
            uv: uv.into(),
        });
        self.vertices.len() as u32 - 1
    }

    /// Adds triangle `a, b, c`, wound counter-clockwise around the side its vertex normals point
    /// to; degenerate triangles are dropped.
    fn triangle(&mut self, material: usize, a: u32, b: u32, c: u32) {
        let flip = winding_agreement(&self.vertices, &[a, b, c]) < 0.0;
        self.triangle_wound(material, [a, b, c], flip);
    }

    fn quad(&mut self, material: usize, a0: u32, a1: u32, b0: u32, b1: u32) {
        self.triangle(material, a0, a1, b1);
        self.triangle(material, a0, b1, b0);
    }

    /// Adds triangle `a, b, c` as wound, or `a, c, b` when `flip`: for surfaces that fold (a tube
    /// bending sharply), where a per-triangle vote of the normals would be inconsistent.
    fn triangle_wound(&mut self, material: usize, [a, b, c]: [u32; 3], flip: bool) {
        if face_normal(&self.vertices, &[a, b, c]).length_squared() < 1e-14 {
            return;
        }
        let tris = &mut self.triangles[material];
        if flip {
            tris.extend([a, c, b]);
        } else {
            tris.extend([a, b, c]);
        }
    }

    /// Revolves `profile` about +Y with `slices` slices. Joints between segments of one material
    /// are shaded smooth unless they bend by more than [`CREASE_DEG`]. Texture `v` runs from 0 to 1
    /// along each run of segments of one material, `u` once around the axis.
    fn revolve(&mut self, profile: &Profile, slices: usize) {
        let p = &profile.points;
        let segments = p.len() - 1;
        let normals: Vec<Vec2> = (0..segments)
            .map(|i| {
                let d = p[i + 1] - p[i];
                Vec2::new(d.y, -d.x).normalize_or_zero()
            })
            .collect();
        let smooth_joint = |j: usize| {
            j > 0
                && j < segments
                && profile.materials[j - 1] == profile.materials[j]
                && normals[j - 1].angle_to(normals[j]).abs() < CREASE_DEG.to_radians()
        };
        let v_coords = texture_v_along_runs(p, &profile.materials);
        let mut previous_end: Option<Vec<u32>> = None;
        for i in 0..segments {
            let material = profile.materials[i];
            let start = match previous_end.take() {
                Some(ring) if smooth_joint(i) => ring,
                _ => self.ring(p[i], normals[i], v_coords[i].0, slices),
            };
            let end_normal = if smooth_joint(i + 1) {
                (normals[i] + normals[i + 1]).normalize_or(normals[i])
            } else {
                normals[i]
            };
            let end = self.ring(p[i + 1], end_normal, v_coords[i].1, slices);
            for s in 0..slices {
                self.quad(material, start[s], start[s + 1], end[s], end[s + 1]);
            }
            previous_end = Some(end);
        }
    }

    /// One ring of `slices + 1` vertices (the seam is duplicated so `u` can wrap).
    fn ring(&mut self, point: Vec2, normal: Vec2, v: f32, slices: usize) -> Vec<u32> {
        (0..=slices)
            .map(|s| {
                let u = s as f32 / slices as f32;
                let (sin, cos) = (TAU * u).sin_cos();
                self.vertex(
                    Vec3::new(point.x * sin, point.y, point.x * cos),
                    Vec3::new(normal.x * sin, normal.y, normal.x * cos),
                    Vec2::new(u, v),
                )
            })
            .collect()
    }

    /// A tube of elliptical cross-section (`half_width` in the path's plane, `half_depth` along +Z)
    /// swept along a path in the XY plane, with both ends capped.
    fn tube(
        &mut self,
        material: usize,
        path: &[Vec3],
        half_width: f32,
        half_depth: f32,
        sides: usize,
    ) {
        let tangent = |k: usize| {
            let (a, b) = (path[k.saturating_sub(1)], path[(k + 1).min(path.len() - 1)]);
            (b - a).normalize()
        };
        let mut rings = Vec::with_capacity(path.len());
        for (k, &centre) in path.iter().enumerate() {
            let t = tangent(k);
            let across = t.cross(Vec3::Z).normalize();
            let ring: Vec<u32> = (0..=sides)
                .map(|j| {
                    let (sin, cos) = (TAU * j as f32 / sides as f32).sin_cos();
                    let offset = across * (half_width * cos) + Vec3::Z * (half_depth * sin);
                    let normal = across * (cos / half_width) + Vec3::Z * (sin / half_depth);
                    self.vertex(
                        centre + offset,
                        normal,
                        Vec2::new(j as f32 / sides as f32, 0.0),
                    )
                })
                .collect();
            rings.push(ring);
        }
        // One winding for the whole tube, chosen where it is straightest (the middle), so that
        // sharp bends near the ends cannot flip single triangles.
        let middle = path.len() / 2 - 1;
        let (m0, m1) = (&rings[middle], &rings[middle + 1]);
        let flip = winding_agreement(&self.vertices, &[m0[0], m0[1], m1[1]]) < 0.0;
        for k in 0..path.len() - 1 {
            for j in 0..sides {
                let (a, b) = (&rings[k], &rings[k + 1]);
                let (a0, a1, b0, b1) = (a[j], a[j + 1], b[j], b[j + 1]);
                self.triangle_wound(material, [a0, a1, b1], flip);
                self.triangle_wound(material, [a0, b1, b0], flip);
            }
        }
        for (end, outward) in [(0, -tangent(0)), (path.len() - 1, tangent(path.len() - 1))] {
            let centre = self.vertex(path[end], outward, Vec2::ZERO);
            let rim: Vec<u32> = rings[end]
                .iter()
                .map(|&i| {
                    let p = Vec3::from(self.vertices[i as usize].position);
                    self.vertex(p, outward, Vec2::ZERO)
                })
                .collect();
            for j in 0..sides {
                self.triangle(material, centre, rim[j], rim[j + 1]);
            }
        }
    }

    fn build(self) -> Result<Mesh, MeshError> {
        let mut indices = Vec::new();
        let mut parts = Vec::new();
        let mut materials = Vec::new();
        for (material, tris) in self.materials.into_iter().zip(self.triangles) {
            if tris.is_empty() {
                continue;
            }
            parts.push(MeshPart {
                material: materials.len(),
                first_index: indices.len() as u32,
                index_count: tris.len() as u32,
            });
            indices.extend(tris);
            materials.push(material);
        }
        let mesh = Mesh::new(self.vertices, indices, parts, materials)?;
        tracing::debug!(
            name = %self.name,
            triangles = mesh.triangle_count(),
            "built procedural mesh"
        );
        Ok(mesh)
    }
}

/// Texture `v` at the start and end of each segment: 0 → 1 along each run of consecutive
/// segments that share a material, proportional to arc length.
fn texture_v_along_runs(points: &[Vec2], materials: &[usize]) -> Vec<(f32, f32)> {
    let lengths: Vec<f32> = points.windows(2).map(|w| w[0].distance(w[1])).collect();
    let mut coords = vec![(0.0, 0.0); lengths.len()];
    let mut start = 0;
    while start < lengths.len() {
        let mut end = start;
        while end + 1 < lengths.len() && materials[end + 1] == materials[start] {
            end += 1;
        }
        let total: f32 = lengths[start..=end].iter().sum::<f32>().max(1e-6);
        let mut run = 0.0;
        for i in start..=end {
            let v0 = run / total;
            run += lengths[i];
            // Profiles mostly run upwards; flip so that v = 0 is the top of the run, as in images.
            coords[i] = (1.0 - v0, 1.0 - run / total);
        }
        start = end + 1;
    }
    coords
}

/// An RGB colour from hue (turns), saturation and value in `[0, 1]`.
fn hsv(h: f32, s: f32, v: f32) -> [f32; 3] {
    let h = h.rem_euclid(1.0) * 6.0;
    let c = v * s;
    let x = c * (1.0 - (h % 2.0 - 1.0).abs());
    let (r, g, b) = match h as u32 {
        0 => (c, x, 0.0),
        1 => (x, c, 0.0),
        2 => (0.0, c, x),
        3 => (0.0, x, c),
        4 => (x, 0.0, c),
        _ => (c, 0.0, x),
    };
    let m = v - c;
    [r + m, g + m, b + m]
}

fn random_color(rng: &mut ChaCha8Rng, saturation: [f32; 2], value: [f32; 2]) -> [f32; 3] {
    hsv(
        rng.random(),
        rng.random_range(saturation[0]..=saturation[1]),
        rng.random_range(value[0]..=value[1]),
    )
}

/// A label texture: a background colour, a few horizontal stripes and a logo block, so that labels
/// differ between instances the way printed labels do.
fn label_texture(rng: &mut ChaCha8Rng) -> Texture {
    const W: u32 = 128;
    const H: u32 = 32;
    let to_u8 = |c: [f32; 3]| c.map(|x| (x.clamp(0.0, 1.0) * 255.0).round() as u8);
    let background = to_u8(random_color(rng, [0.2, 0.9], [0.5, 1.0]));
    let stripes: Vec<(u32, u32, [u8; 3])> = (0..rng.random_range(1..=3))
        .map(|_| {
            let y0 = rng.random_range(0..H - 3);
            let height = rng.random_range(2..=6);
            (
                y0,
                y0 + height,
                to_u8(random_color(rng, [0.3, 1.0], [0.2, 1.0])),
            )
        })
        .collect();
    let logo_color = to_u8(random_color(rng, [0.5, 1.0], [0.3, 1.0]));
    let (lx, lw) = (rng.random_range(0..W), rng.random_range(16..40));
    let (ly, lh) = (rng.random_range(6..14), rng.random_range(8..16));
    let mut rgba = Vec::with_capacity((W * H * 4) as usize);
    for y in 0..H {
        for x in 0..W {
            let in_logo = (x + W - lx) % W < lw && (ly..ly + lh).contains(&y);
            let stripe = stripes.iter().find(|(a, b, _)| (*a..*b).contains(&y));
            let c = match (in_logo, stripe) {
                (true, _) => logo_color,
                (false, Some((_, _, c))) => *c,
                (false, None) => background,
            };
            rgba.extend([c[0], c[1], c[2], 255]);
        }
    }
    Texture::new(W, H, rgba).expect("label size matches its bytes")
}

/// A label material: white diffuse so the texture shows its own colours.
fn label_material(rng: &mut ChaCha8Rng) -> Material {
    Material {
        name: "label".into(),
        diffuse: [1.0; 3],
        texture: Some(label_texture(rng)),
    }
}

/// Points `(r(t), y(t))` for `t` in `(0, 1]` (the start point is the caller's last point).
fn curve(steps: usize, f: impl Fn(f32) -> (f32, f32)) -> Vec<(f32, f32)> {
    (1..=steps).map(|k| f(k as f32 / steps as f32)).collect()
}

fn can(rng: &mut ChaCha8Rng) -> Builder {
    let mut b = Builder::default();
    let metal = b.material(Material::color(
        "metal",
        if rng.random_bool(0.5) {
            random_color(rng, [0.0, 0.08], [0.6, 0.85]) // bare aluminium
        } else {
            random_color(rng, [0.3, 0.9], [0.35, 0.9]) // painted
        },
    ));
    let label = b.material(label_material(rng));
    let r = 1.0;
    let h = rng.random_range(0.9..2.6_f32);
    let bevel = rng.random_range(0.05..0.12_f32);
    let dome = rng.random_range(0.02..0.08_f32);
    let label_lo = rng.random_range(0.08..0.25_f32) * h;
    let label_hi = h - rng.random_range(0.08..0.25_f32) * h;
    let rim = rng.random_range(0.04..0.08_f32);
    let lid_depth = rng.random_range(0.04..0.1_f32);
    let mut p = Profile::new();
    p.to(0.0, dome, metal)
        .to(0.75 * r, 0.0, metal)
        .to(r - bevel, 0.0, metal);
    // Rounded bottom edge, then the wall with its label.
    for (cr, cy) in curve(3, |t| {
        let a = t * PI / 2.0;
        (r - bevel + bevel * a.sin(), bevel - bevel * a.cos())
    }) {
        p.to(cr, cy, metal);
    }
    p.to(r, label_lo, metal)
        .to(r, label_hi, label)
        .to(r, h - bevel, metal);
    // Necked-in shoulder, then the rolled rim over the top and down into the recessed lid.
    let neck_r = r - 0.5 * bevel;
    for (cr, cy) in curve(4, |t| {
        (
            neck_r + 0.5 * bevel * (t * PI / 2.0).cos(),
            h - bevel + bevel * t,
        )
    }) {
        p.to(cr, cy, metal);
    }
    let curl_centre = neck_r - 0.5 * rim;
    for (cr, cy) in curve(6, |t| {
        let a = PI * t;
        (curl_centre + 0.5 * rim * a.cos(), h + 0.5 * rim * a.sin())
    }) {
        p.to(cr, cy, metal);
    }
    let lid_r = neck_r - rim * 1.1;
    p.to(lid_r, h - lid_depth, metal)
        .to(0.7 * lid_r, h - lid_depth, metal)
        .to(0.67 * lid_r, h - lid_depth - 0.02, metal)
        .to(0.64 * lid_r, h - lid_depth, metal)
        .to(0.0, h - lid_depth, metal);
    b.revolve(&p, SLICES);
    b
}

fn bottle(rng: &mut ChaCha8Rng) -> Builder {
    let mut b = Builder::default();
    let glass = b.material(Material::color(
        "glass",
        random_color(rng, [0.2, 0.8], [0.25, 0.8]),
    ));
    let label = b.material(label_material(rng));
    let cap = b.material(Material::color(
        "cap",
        random_color(rng, [0.3, 1.0], [0.3, 1.0]),
    ));
    let r = 1.0;
    let body = rng.random_range(1.4..3.4_f32);
    let shoulder = rng.random_range(0.5..1.4_f32);
    let neck_r = rng.random_range(0.25..0.45_f32);
    let neck = rng.random_range(0.25..1.2_f32);
    let cap_r = neck_r * rng.random_range(1.05..1.3_f32);
    let cap_h = rng.random_range(0.2..0.5_f32);
    // Shoulder shape: 1 is a round shoulder, larger exponents a more conical one.
    let roundness = rng.random_range(1.0..2.5_f32);
    let label_lo = rng.random_range(0.1..0.3_f32) * body;
    let label_hi = rng.random_range(0.65..0.95_f32) * body;
    // Body sides: straight, bellied (> 0) or waisted (< 0).
    let bulge = rng.random_range(-0.06..0.1_f32);
    let side = move |y: f32| r + bulge * (PI * y / body).sin();
    let mut p = Profile::new();
    p.to(0.0, 0.06, glass)
        .to(0.85 * r, 0.0, glass)
        .to(side(0.12), 0.12, glass)
        .along(label_lo, 1, side, glass)
        .along(label_hi, 3, side, label)
        .along(body, 1, side, glass);
    for (sr, sy) in curve(8, |t| {
        let blend = (1.0 - (t * PI / 2.0).sin().powf(roundness)).max(0.0);
        (neck_r + (r - neck_r) * blend.sqrt(), body + shoulder * t)
    }) {
        p.to(sr, sy, glass);
    }
    let neck_top = body + shoulder + neck;
    p.to(neck_r, neck_top, glass)
        .to(cap_r, neck_top, cap)
        .to(cap_r, neck_top + cap_h, cap)
        .to(cap_r * 0.9, neck_top + cap_h * 1.08, cap)
        .to(0.0, neck_top + cap_h * 1.08, cap);
    b.revolve(&p, SLICES);
    b
}

fn bowl(rng: &mut ChaCha8Rng) -> Builder {
    let mut b = Builder::default();
    let outside = b.material(Material::color(
        "outer glaze",
        random_color(rng, [0.1, 0.9], [0.35, 0.95]),
    ));
    let inside = b.material_or_same(rng, 0.5, outside, "inner glaze", [0.0, 0.6], [0.6, 1.0]);
    let r = 1.0;
    let depth = rng.random_range(0.3..0.75_f32);
    let foot_r = rng.random_range(0.3..0.55_f32);
    let foot_h = rng.random_range(0.03..0.1_f32);
    let wall = rng.random_range(0.03..0.07_f32);
    // Wall shape: height grows as ((r − r0)/(R − r0))^flare; larger flare is a flatter bowl.
    let flare = rng.random_range(1.3..2.6_f32);
    let r0 = foot_r + 0.03;
    let outer = |t: f32| (r0 + (r - r0) * t, foot_h + (depth - foot_h) * t.powf(flare));
    let mut p = Profile::new();
    p.to(0.0, foot_h, outside)
        .to(foot_r - 0.04, foot_h, outside)
        .to(foot_r - 0.04, 0.0, outside)
        .to(foot_r, 0.0, outside)
        .to(r0, foot_h, outside);
    for (cr, cy) in curve(9, outer) {
        p.to(cr, cy, outside);
    }
    p.rounded_lip(r, depth, wall, outside);
    let inner = |t: f32| {
        let (cr, cy) = outer(1.0 - t);
        ((cr - wall).max(0.0), (cy + wall).min(depth))
    };
    for (cr, cy) in curve(9, inner) {
        p.to(cr, cy, inside);
    }
    p.to(0.0, foot_h + wall, inside);
    b.revolve(&p, SLICES);
    b
}

fn mug(rng: &mut ChaCha8Rng) -> Builder {
    let mut b = Builder::default();
    let body_color = random_color(rng, [0.1, 0.9], [0.3, 0.95]);
    let body = b.material(Material::color("body", body_color));
    let inside = b.material_or_same(rng, 0.6, body, "inside", [0.0, 0.2], [0.8, 1.0]);
    let handle = b.material_or_same(rng, 0.7, body, "handle", [0.3, 1.0], [0.3, 1.0]);
    let band = b.material(Material::color(
        "band",
        random_color(rng, [0.4, 1.0], [0.2, 1.0]),
    ));
    let r_bottom = 1.0;
    let r_top = rng.random_range(0.85..1.15_f32);
    let h = rng.random_range(1.5..2.6_f32);
    let wall = rng.random_range(0.06..0.12_f32);
    let floor = rng.random_range(0.1..0.2_f32);
    let has_band = rng.random_bool(0.5);
    let band_lo = rng.random_range(0.3..0.6_f32) * h;
    let band_hi = band_lo + rng.random_range(0.08..0.25_f32) * h;
    // Body: tapered from r_bottom to r_top, bellied (> 0) or waisted (< 0).
    let belly = rng.random_range(-0.06..0.12_f32);
    let outer_r =
        move |y: f32| r_bottom + (r_top - r_bottom) * (y / h) + belly * (PI * y / h).sin();
    let inner_r = move |y: f32| outer_r(y) - wall;
    let mut p = Profile::new();
    p.to(0.0, 0.03, body)
        .to(r_bottom - 0.08, 0.0, body)
        .to(outer_r(0.06), 0.06, body);
    if has_band {
        p.along(band_lo, 2, outer_r, body)
            .along(band_hi, 1, outer_r, band)
            .along(h, 2, outer_r, body);
    } else {
        p.along(h, 4, outer_r, body);
    }
    p.rounded_lip(r_top, h, wall, body)
        .along(floor + wall, 4, inner_r, inside)
        .to(outer_r(floor) - wall - 0.05, floor, inside)
        .to(0.0, floor, inside);
    b.revolve(&p, SLICES);

    // Handle: a tube from high on the body to low on it along half a superellipse bulging out
    // along +X. `squareness` < 1 gives a D-shaped handle, 1 a round C. Both ends start inside the
    // wall with a horizontal tangent, so the tube meets the body without a gap and never pokes
    // through into the inside.
    let tube = rng.random_range(0.07..0.13_f32);
    let depth = tube * rng.random_range(1.0..1.7_f32);
    let y_top = rng.random_range(0.65..0.85_f32) * h;
    let y_bottom = rng.random_range(0.15..0.4_f32) * h;
    let reach = rng.random_range(0.35..0.75_f32);
    let squareness = rng.random_range(0.6..1.0_f32);
    let steps = 20;
    let (y_mid, half_height) = ((y_top + y_bottom) / 2.0, (y_top - y_bottom) / 2.0);
    let path: Vec<Vec3> = (0..=steps)
        .map(|k| {
            let angle = PI * k as f32 / steps as f32 - PI / 2.0;
            let y = y_mid - half_height * angle.sin();
            let bulge = angle.cos().max(0.0).powf(squareness);
            Vec3::new(
                outer_r(y) - 0.5 * wall + (reach + 0.5 * wall) * bulge,
                y,
                0.0,
            )
        })
        .collect();
    b.tube(handle, &path, tube, depth, 10);
    b
}

#[cfg(test)]
mod tests {
    use super::*;

    fn all_instances() -> impl Iterator<Item = (Category, u64, Mesh)> {
        Category::ALL.into_iter().flat_map(|c| {
            [0, 1, 7, 14, 1000, 1049, 123_456]
                .into_iter()
                .map(move |id| (c, id, instance(c, id)))
        })
    }

    #[test]
    fn instances_are_valid_normalised_watertight_and_lean() {
        for (category, id, mesh) in all_instances() {
            let (lo, hi) = mesh.bounds();
            assert!(((hi - lo).length() - 1.0).abs() < 1e-4, "{category} {id}");
            assert!(((lo + hi) * 0.5).length() < 1e-4, "{category} {id}");
            assert!(
                mesh.is_closed_outward(),
                "{category} {id} is not closed or not facing outward"
            );
            let n = mesh.triangle_count();
            assert!((500..=5000).contains(&n), "{category} {id}: {n} triangles");
        }
    }

    #[test]
    fn triangles_wind_counter_clockwise_around_their_normals() {
        for (category, id, mesh) in all_instances() {
            let disagreeing = mesh
                .indices()
                .chunks_exact(3)
                .filter(|t| winding_agreement(mesh.vertices(), t) < 0.0)
                .count();
            assert_eq!(disagreeing, 0, "{category} {id}");
        }
    }

    #[test]
    fn same_id_is_identical_and_instances_differ() {
        for category in Category::ALL {
            assert_eq!(instance(category, 5), instance(category, 5));
            let ids: Vec<u64> = Split::Train.instance_ids().collect();
            for (i, a) in ids.iter().enumerate() {
                for b in &ids[i + 1..] {
                    let (ma, mb) = (instance(category, *a), instance(category, *b));
                    assert!(
                        ma.bounds() != mb.bounds() || ma.materials() != mb.materials(),
                        "{category} {a} and {b} are the same"
                    );
                }
            }
        }
    }

    #[test]
    fn category_names_round_trip_and_unknown_is_an_error() {
        for c in Category::ALL {
            assert_eq!(c.name().parse::<Category>().unwrap(), c);
        }
        assert_eq!("MUG".parse::<Category>().unwrap(), Category::Mug);
        let err = "teapot".parse::<Category>().unwrap_err();
        assert!(
            err.to_string().contains("unknown category 'teapot'"),
            "{err}"
        );
    }

    #[test]
    fn mugs_have_handles_bottles_have_caps_and_labels_are_textured() {
        let mug = instance(Category::Mug, 2);
        // The handle sticks out along +X only: the box is wider in X than in Z.
        let (lo, hi) = mug.bounds();
        assert!(hi.x - lo.x > (hi.z - lo.z) * 1.1, "{lo} {hi}");
        let bottle = instance(Category::Bottle, 2);
        assert!(bottle.materials().iter().any(|m| m.name == "cap"));
        assert!(bottle.materials().iter().any(|m| m.texture.is_some()));
        assert!(
            instance(Category::Can, 2)
                .materials()
                .iter()
                .any(|m| m.texture.is_some())
        );
    }

    #[test]
    fn painting_recolours_plain_materials_by_id_and_keeps_geometry_and_textures() {
        let plain = uv_sphere(1.0, Vec3::ZERO, 4, 6, Material::fallback());
        let a = paint(plain.clone(), 3);
        assert_eq!(a.vertices(), plain.vertices());
        assert_eq!(a.indices(), plain.indices());
        assert_eq!(
            a,
            paint(plain.clone(), 3),
            "the same id paints the same colour"
        );
        let colours: Vec<[f32; 3]> = (0..20)
            .map(|id| paint(plain.clone(), id).materials()[0].diffuse)
            .collect();
        assert!(colours.iter().all(|c| *c != Material::fallback().diffuse));
        let distinct = colours.iter().filter(|c| **c != colours[0]).count();
        assert_eq!(distinct, 19, "each id its own colour: {colours:?}");
        // The palette's saturation reaches colours, not greys only.
        assert!(colours.iter().any(|c| {
            let (max, min) = (c[0].max(c[1]).max(c[2]), c[0].min(c[1]).min(c[2]));
            max - min > 0.3
        }));
        let texture = Texture::new(1, 1, vec![255, 0, 0, 255]).unwrap();
        let textured = plain.map_materials(|m| Material {
            texture: Some(texture.clone()),
            ..m
        });
        assert_eq!(paint(textured.clone(), 3), textured);
    }

    #[test]
    fn hsv_known_values() {
        assert_eq!(hsv(0.0, 1.0, 1.0), [1.0, 0.0, 0.0]);
        assert_eq!(hsv(1.0 / 3.0, 1.0, 1.0), [0.0, 1.0, 0.0]);
        assert_eq!(hsv(0.5, 0.0, 0.5), [0.5, 0.5, 0.5]);
    }
}
