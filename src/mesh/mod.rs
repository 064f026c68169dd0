//! Triangle meshes: the first stage of the pipeline (mesh → renderer → trainer → agent → service).
//!
//! A [`Mesh`] is an indexed triangle list with per-vertex position, normal and texture
//! coordinate, split into [`MeshPart`]s that each use one [`Material`] (a diffuse colour and an
//! optional diffuse texture). Meshes come from three places:
//!
//! * [`procedural`]: seeded instances of the four categories (mug, bottle, bowl, can), the
//!   built-in default;
//! * [`obj`]: real `.obj` files (or folders of them) through `tobj`, with MTL colours and textures;
//! * [`shapenet`]: the ShapeNetCore v2 folder layout, listing and loading a category's models.
//!
//! A [`library::MeshLibrary`] hands every later stage a run's training and test objects from
//! whichever of these its config names.
//!
//! Every mesh is validated on construction ([`Mesh::new`]) and can be normalised to docs/design.md's
//! convention (bounding box centred on the origin, diagonal 1) with [`Mesh::normalized`].

pub mod library;
pub mod obj;
pub mod procedural;
pub mod shapenet;
mod simplify;

use std::collections::HashMap;
use std::path::PathBuf;

use glam::Vec3;

pub use simplify::DEFAULT_TRIANGLE_BUDGET;

/// One mesh vertex as the renderer uploads it (32 bytes, `#[repr(C)]`).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Vertex {
    /// Position in model space.
    pub position: [f32; 3],
    /// Unit normal, pointing out of the surface.
    pub normal: [f32; 3],
    /// Texture coordinate; `(0, 0)` is the top-left texel of the texture.
    pub uv: [f32; 2],
}

/// An RGBA8 image used as a diffuse texture, rows top to bottom.
#[derive(Debug, Clone, PartialEq)]
pub struct Texture {
    /// Width in texels.
    pub width: u32,
    /// Height in texels.
    pub height: u32,
    /// `width * height * 4` bytes, RGBA, row-major from the top row.
    pub rgba: Vec<u8>,
}

impl Texture {
    /// A texture from raw RGBA8 bytes; fails when the byte count does not match the size.
    pub fn new(width: u32, height: u32, rgba: Vec<u8>) -> Result<Self, MeshError> {
        let expected = width as usize * height as usize * 4;
        if width == 0 || height == 0 || rgba.len() != expected {
            return Err(MeshError::Invalid(format!(
                "texture of {width}x{height} texels has {} bytes; expected {expected} (RGBA8) and a non-zero size",
                rgba.len()
            )));
        }
        Ok(Self {
            width,
            height,
            rgba,
        })
    }
}

/// A surface's look: diffuse colour, multiplied by the diffuse texture where there is one.
#[derive(Debug, Clone, PartialEq)]
pub struct Material {
    /// A name for logs (the MTL name, or the procedural part's role).
    pub name: String,
    /// Diffuse colour, RGB in `[0, 1]`.
    pub diffuse: [f32; 3],
    /// Diffuse texture, sampled with the vertex `uv`.
    pub texture: Option<Texture>,
}

impl Material {
    /// An untextured material of one colour.
    pub fn color(name: impl Into<String>, diffuse: [f32; 3]) -> Self {
        Self {
            name: name.into(),
            diffuse,
            texture: None,
        }
    }

    /// The light grey used when a file names no material or its material cannot be read.
    pub fn fallback() -> Self {
        Self::color("default", [0.7, 0.7, 0.7])
    }
}

/// A run of the index buffer drawn with one material.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MeshPart {
    /// Index into [`Mesh::materials`].
    pub material: usize,
    /// First index (not triangle) of the run in [`Mesh::indices`].
    pub first_index: u32,
    /// Number of indices (three per triangle).
    pub index_count: u32,
}

/// A validated, indexed triangle mesh with materials.
#[derive(Debug, Clone, PartialEq)]
pub struct Mesh {
    vertices: Vec<Vertex>,
    indices: Vec<u32>,
    parts: Vec<MeshPart>,
    materials: Vec<Material>,
}

impl Mesh {
    /// Builds a mesh, checking every invariant the renderer relies on: at least one triangle, a
    /// multiple of three indices, indices within the vertex buffer, finite vertex data, parts that
    /// tile the index buffer in order and name existing materials, and a non-degenerate extent.
    pub fn new(
        vertices: Vec<Vertex>,
        indices: Vec<u32>,
        parts: Vec<MeshPart>,
        materials: Vec<Material>,
    ) -> Result<Self, MeshError> {
        if indices.is_empty() || vertices.is_empty() {
            return Err(MeshError::Empty);
        }
        if !indices.len().is_multiple_of(3) {
            return Err(MeshError::Invalid(format!(
                "{} indices is not a whole number of triangles; expected a multiple of 3",
                indices.len()
            )));
        }
        if let Some((at, &index)) = indices
            .iter()
            .enumerate()
            .find(|(_, i)| **i as usize >= vertices.len())
        {
            return Err(MeshError::IndexOutOfRange {
                triangle: at / 3,
                index,
                vertex_count: vertices.len(),
            });
        }
        if let Some((at, vertex)) = vertices.iter().enumerate().find(|(_, v)| {
            v.position
                .iter()
                .chain(&v.normal)
                .chain(&v.uv)
                .any(|x| !x.is_finite())
        }) {
            return Err(MeshError::NotFinite {
                vertex: at,
                position: vertex.position,
            });
        }
        let mut next = 0u32;
        for part in &parts {
            if part.first_index != next
                || part.index_count == 0
                || !part.index_count.is_multiple_of(3)
            {
                return Err(MeshError::Invalid(format!(
                    "part {part:?} does not continue the index buffer at {next} with whole triangles"
                )));
            }
            if part.material >= materials.len() {
                return Err(MeshError::Invalid(format!(
                    "part names material {} but the mesh has {} materials",
                    part.material,
                    materials.len()
                )));
            }
            next += part.index_count;
        }
        if next as usize != indices.len() {
            return Err(MeshError::Invalid(format!(
                "parts cover {next} of {} indices; expected them to cover all",
                indices.len()
            )));
        }
        let mesh = Self {
            vertices,
            indices,
            parts,
            materials,
        };
        let (lo, hi) = mesh.bounds();
        if (hi - lo).length() <= f32::EPSILON {
            return Err(MeshError::Invalid(
                "all vertices are at one point; expected a mesh with an extent".into(),
            ));
        }
        Ok(mesh)
    }

    /// A mesh of one material, from vertices and triangle indices.
    pub fn single_part(
        vertices: Vec<Vertex>,
        indices: Vec<u32>,
        material: Material,
    ) -> Result<Self, MeshError> {
        let index_count = indices.len() as u32;
        Self::new(
            vertices,
            indices,
            vec![MeshPart {
                material: 0,
                first_index: 0,
                index_count,
            }],
            vec![material],
        )
    }

    /// The vertex buffer.
    pub fn vertices(&self) -> &[Vertex] {
        &self.vertices
    }

    /// The index buffer, three indices per triangle, counter-clockwise seen from outside.
    pub fn indices(&self) -> &[u32] {
        &self.indices
    }

    /// The parts, in index-buffer order.
    pub fn parts(&self) -> &[MeshPart] {
        &self.parts
    }

    /// The materials the parts refer to.
    pub fn materials(&self) -> &[Material] {
        &self.materials
    }

    /// The same geometry and parts with each material replaced by `f` of it (a repainted copy).
    pub fn map_materials(mut self, f: impl FnMut(Material) -> Material) -> Self {
        self.materials = self.materials.into_iter().map(f).collect();
        self
    }

    /// Number of triangles.
    pub fn triangle_count(&self) -> usize {
        self.indices.len() / 3
    }

    /// The axis-aligned bounding box `(min, max)` of the vertices.
    pub fn bounds(&self) -> (Vec3, Vec3) {
        self.vertices.iter().fold(
            (Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY)),
            |(lo, hi), v| {
                let p = Vec3::from(v.position);
                (lo.min(p), hi.max(p))
            },
        )
    }

    /// The mesh re-centred on the centre of its bounding box and scaled so that the box's diagonal
    /// is 1 (ShapeNet's `model_normalized` convention, recomputed).
    ///
    /// Computed in `f64`, so that coordinates near `f32`'s range cannot overflow to NaN.
    pub fn normalized(mut self) -> Self {
        let (lo, hi) = self.bounds();
        let (lo, hi) = (lo.as_dvec3(), hi.as_dvec3());
        let centre = (lo + hi) * 0.5;
        let scale = 1.0 / (hi - lo).length();
        for v in &mut self.vertices {
            v.position = ((Vec3::from(v.position).as_dvec3() - centre) * scale)
                .as_vec3()
                .into();
        }
        self
    }

    /// The volume enclosed by the triangles, positive when they wind counter-clockwise seen from
    /// outside (meaningful for closed surfaces only).
    pub fn signed_volume(&self) -> f64 {
        self.indices
            .chunks_exact(3)
            .map(|t| {
                let [a, b, c] =
                    [0, 1, 2].map(|k| Vec3::from(self.vertices[t[k] as usize].position).as_dvec3());
                a.dot(b.cross(c)) / 6.0
            })
            .sum()
    }

    /// Whether the surface is closed, consistently oriented and facing outward: the meshes whose
    /// back faces can never be seen, which the renderer culls.
    pub fn is_closed_outward(&self) -> bool {
        self.is_watertight() && self.signed_volume() > 0.0
    }

    /// Turns a closed surface that is wound inside out (negative volume) the right way round:
    /// reverses every triangle and, where the normals agreed with the old winding, the normals
    /// too. Open surfaces are left as they are. Returns whether anything changed.
    pub fn orient_outward(&mut self) -> bool {
        if !self.is_watertight() || self.signed_volume() >= 0.0 {
            return false;
        }
        for t in self.indices.chunks_exact_mut(3) {
            t.swap(1, 2);
        }
        // Area-weighted agreement of vertex normals with the (new) geometric normals.
        let agreement: f32 = self
            .indices
            .chunks_exact(3)
            .map(|t| winding_agreement(&self.vertices, t))
            .sum();
        if agreement < 0.0 {
            for v in &mut self.vertices {
                v.normal = (-Vec3::from(v.normal)).into();
            }
        }
        true
    }

    /// Appends `other`'s triangles and materials to this mesh (a multi-part model from several
    /// files or several procedural pieces).
    pub fn merge(mut self, other: Mesh) -> Self {
        let vertex_offset = self.vertices.len() as u32;
        let index_offset = self.indices.len() as u32;
        let material_offset = self.materials.len();
        self.vertices.extend(other.vertices);
        self.indices
            .extend(other.indices.iter().map(|i| i + vertex_offset));
        self.parts.extend(other.parts.iter().map(|p| MeshPart {
            material: p.material + material_offset,
            first_index: p.first_index + index_offset,
            index_count: p.index_count,
        }));
        self.materials.extend(other.materials);
        self
    }

    /// Whether the surface is closed and consistently oriented: after welding vertices at the same
    /// position, every directed edge is matched by exactly one opposite edge.
    ///
    /// The renderer culls back faces of such meshes (they can never be seen from outside) and draws
    /// both faces of every other mesh, so open surfaces such as a zero-thickness bowl show their
    /// inside.
    pub fn is_watertight(&self) -> bool {
        let mut welded: HashMap<[u32; 3], u32> = HashMap::with_capacity(self.vertices.len());
        let ids: Vec<u32> = self
            .vertices
            .iter()
            .map(|v| {
                // Quantise to 1e-5 of the mesh scale: positions written twice by a generator or a
                // file's split vertices land on the same key.
                let key = v.position.map(|x| (x * 1e5).round() as i32 as u32);
                let next = welded.len() as u32;
                *welded.entry(key).or_insert(next)
            })
            .collect();
        let mut edges: HashMap<(u32, u32), i32> = HashMap::with_capacity(self.indices.len());
        for tri in self.indices.chunks_exact(3) {
            let t = [
                ids[tri[0] as usize],
                ids[tri[1] as usize],
                ids[tri[2] as usize],
            ];
            if t[0] == t[1] || t[1] == t[2] || t[0] == t[2] {
                continue; // a degenerate triangle covers no pixels and has no edges that matter
            }
            for k in 0..3 {
                let (a, b) = (t[k], t[(k + 1) % 3]);
                // +1 for a→b, −1 for b→a: a closed, oriented surface sums to zero on every edge.
                let (key, sign) = if a < b { ((a, b), 1) } else { ((b, a), -1) };
                *edges.entry(key).or_insert(0) += sign;
            }
        }
        edges.values().all(|&balance| balance == 0)
    }

    /// Recomputes smooth per-vertex normals from the triangles (area-weighted), for files that have
    /// none.
    pub fn recompute_normals(&mut self) {
        compute_normals(&mut self.vertices, &self.indices);
    }

    /// Reduces the mesh to at most about `budget` triangles if it has more, keeping silhouette and
    /// UVs as well as `meshopt`'s simplifier allows; returns the mesh unchanged otherwise.
    pub fn simplified(self, budget: usize) -> Self {
        simplify::simplify_to_budget(self, budget)
    }
}

/// Fills each vertex normal with the area-weighted sum of the normals of the triangles that use it.
pub(crate) fn compute_normals(vertices: &mut [Vertex], indices: &[u32]) {
    let mut sums = vec![Vec3::ZERO; vertices.len()];
    for tri in indices.chunks_exact(3) {
        let weighted_normal = face_normal(vertices, tri);
        for &i in tri {
            sums[i as usize] += weighted_normal;
        }
    }
    for (v, n) in vertices.iter_mut().zip(sums) {
        v.normal = n.try_normalize().unwrap_or(Vec3::Y).into();
    }
}

/// The geometric normal of triangle `tri` (three indices into `vertices`), pointing to the side
/// from which it winds counter-clockwise; its length is twice the triangle's area.
pub(crate) fn face_normal(vertices: &[Vertex], tri: &[u32]) -> Vec3 {
    let [a, b, c] = [0, 1, 2].map(|k| Vec3::from(vertices[tri[k] as usize].position));
    (b - a).cross(c - a)
}

/// How a triangle's winding agrees with its vertex normals: its [`face_normal`] dotted with the
/// sum of the three vertex normals, positive where they point to the same side.
pub(crate) fn winding_agreement(vertices: &[Vertex], tri: &[u32]) -> f32 {
    let shading: Vec3 = tri
        .iter()
        .map(|&i| Vec3::from(vertices[i as usize].normal))
        .sum();
    face_normal(vertices, tri).dot(shading)
}

/// What was wrong with a mesh or the file it came from.
#[derive(Debug, thiserror::Error)]
pub enum MeshError {
    /// A file or folder could not be read.
    #[error("cannot read {path}: {cause}")]
    Io {
        /// The path that failed.
        path: PathBuf,
        /// Why (part of the message, so not also reported as a source).
        cause: std::io::Error,
    },
    /// `tobj` rejected an OBJ file.
    #[error("{path} is not a valid OBJ file: {reason}")]
    Obj {
        /// The file.
        path: PathBuf,
        /// The parser's reason.
        reason: String,
    },
    /// The source had no triangles.
    #[error("mesh has no triangles; expected at least one face")]
    Empty,
    /// A vertex had a NaN or infinite component.
    #[error(
        "vertex {vertex} has a non-finite component (position {position:?}); expected finite numbers"
    )]
    NotFinite {
        /// The vertex index.
        vertex: usize,
        /// Its position.
        position: [f32; 3],
    },
    /// A face referred to a vertex that does not exist.
    #[error(
        "triangle {triangle} refers to vertex {index}, but the mesh has {vertex_count} vertices"
    )]
    IndexOutOfRange {
        /// The triangle.
        triangle: usize,
        /// The bad index.
        index: u32,
        /// How many vertices there are.
        vertex_count: usize,
    },
    /// A category name was not one of the four.
    #[error("unknown category '{0}'; expected one of mug, bottle, bowl, can")]
    UnknownCategory(String),
    /// Any other broken invariant, described in full.
    #[error("invalid mesh: {0}")]
    Invalid(String),
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A closed, outward-facing UV sphere of the given radius centred on `centre`.
    pub(crate) fn sphere(
        radius: f32,
        centre: Vec3,
        color: [f32; 3],
        rings: u32,
        slices: u32,
    ) -> Mesh {
        crate::mesh::procedural::uv_sphere(
            radius,
            centre,
            rings,
            slices,
            Material::color("s", color),
        )
    }

    fn triangle() -> (Vec<Vertex>, Vec<u32>) {
        let v = |p: [f32; 3]| Vertex {
            position: p,
            normal: [0.0, 0.0, 1.0],
            uv: [0.0, 0.0],
        };
        (
            vec![v([0.0, 0.0, 0.0]), v([1.0, 0.0, 0.0]), v([0.0, 1.0, 0.0])],
            vec![0, 1, 2],
        )
    }

    #[test]
    fn rejects_empty_nan_and_out_of_range_indices() {
        let err = Mesh::single_part(vec![], vec![], Material::fallback()).unwrap_err();
        assert!(matches!(err, MeshError::Empty), "{err}");

        let (mut vertices, indices) = triangle();
        vertices[1].position[2] = f32::NAN;
        let err = Mesh::single_part(vertices, indices, Material::fallback()).unwrap_err();
        assert!(
            err.to_string().contains("vertex 1 has a non-finite"),
            "{err}"
        );

        let (vertices, _) = triangle();
        let err = Mesh::single_part(vertices, vec![0, 1, 7], Material::fallback()).unwrap_err();
        assert!(err.to_string().contains("refers to vertex 7"), "{err}");

        let (vertices, _) = triangle();
        let err = Mesh::single_part(vertices, vec![0, 1], Material::fallback()).unwrap_err();
        assert!(err.to_string().contains("multiple of 3"), "{err}");
    }

    #[test]
    fn rejects_parts_that_do_not_tile_or_name_missing_materials() {
        let (vertices, indices) = triangle();
        let part = MeshPart {
            material: 3,
            first_index: 0,
            index_count: 3,
        };
        let err = Mesh::new(vertices, indices, vec![part], vec![Material::fallback()]).unwrap_err();
        assert!(err.to_string().contains("names material 3"), "{err}");
    }

    #[test]
    fn normalisation_centres_and_scales_to_unit_diagonal() {
        let mesh = sphere(3.0, Vec3::new(5.0, -2.0, 1.0), [1.0; 3], 8, 16).normalized();
        let (lo, hi) = mesh.bounds();
        assert!(((hi - lo).length() - 1.0).abs() < 1e-5);
        assert!(((lo + hi) * 0.5).length() < 1e-5);
    }

    #[test]
    fn sphere_is_watertight_and_a_cut_sphere_is_not() {
        let mesh = sphere(1.0, Vec3::ZERO, [1.0; 3], 8, 16);
        assert!(mesh.is_watertight());
        let mut cut_indices = mesh.indices().to_vec();
        cut_indices.truncate(cut_indices.len() - 3);
        let cut =
            Mesh::single_part(mesh.vertices().to_vec(), cut_indices, Material::fallback()).unwrap();
        assert!(!cut.is_watertight());
        // Flipping one triangle breaks consistent orientation.
        let mut flipped = mesh.indices().to_vec();
        flipped.swap(0, 1);
        let flipped =
            Mesh::single_part(mesh.vertices().to_vec(), flipped, Material::fallback()).unwrap();
        assert!(!flipped.is_watertight());
    }

    #[test]
    fn sphere_volume_is_positive_and_an_inside_out_sphere_is_turned_outward() {
        let mesh = sphere(1.0, Vec3::ZERO, [1.0; 3], 32, 64);
        let volume = mesh.signed_volume();
        let exact = 4.0 / 3.0 * std::f64::consts::PI;
        assert!((volume - exact).abs() / exact < 0.01, "{volume}");
        assert!(mesh.is_closed_outward());

        // Wound inside out, normals still pointing out: only the winding is reversed back.
        let mut indices = mesh.indices().to_vec();
        indices.chunks_exact_mut(3).for_each(|t| t.swap(0, 1));
        let mut inside_out = Mesh::single_part(
            mesh.vertices().to_vec(),
            indices.clone(),
            Material::fallback(),
        )
        .unwrap();
        assert!(inside_out.is_watertight() && !inside_out.is_closed_outward());
        assert!(inside_out.orient_outward());
        assert!(inside_out.is_closed_outward());
        assert_eq!(inside_out.vertices(), mesh.vertices());

        // Wound inside out with inward normals too: both are turned around.
        let mut flipped_vertices = mesh.vertices().to_vec();
        flipped_vertices
            .iter_mut()
            .for_each(|v| v.normal = (-Vec3::from(v.normal)).into());
        let mut both = Mesh::single_part(flipped_vertices, indices, Material::fallback()).unwrap();
        assert!(both.orient_outward());
        let top = both
            .vertices()
            .iter()
            .max_by(|a, b| a.position[1].total_cmp(&b.position[1]))
            .unwrap();
        assert!(top.normal[1] > 0.9, "{top:?}");
        // An outward mesh is left alone.
        let mut same = mesh.clone();
        assert!(!same.orient_outward());
        assert_eq!(same, mesh);
    }

    #[test]
    fn normalising_huge_coordinates_stays_finite() {
        let mut mesh = sphere(1.0, Vec3::ZERO, [1.0; 3], 4, 8);
        for v in &mut mesh.vertices {
            v.position = (Vec3::from(v.position) * 1.0e37 + 2.0e38).into();
        }
        let mesh = mesh.normalized();
        assert!(
            mesh.vertices()
                .iter()
                .all(|v| v.position.iter().all(|x| x.is_finite()))
        );
        let (lo, hi) = mesh.bounds();
        assert!(((hi - lo).length() - 1.0).abs() < 1e-3);
    }

    #[test]
    fn merge_offsets_indices_parts_and_materials() {
        let a = sphere(1.0, Vec3::ZERO, [1.0, 0.0, 0.0], 4, 8);
        let b = sphere(1.0, Vec3::X * 3.0, [0.0, 0.0, 1.0], 4, 8);
        let (na, nb) = (a.vertices().len() as u32, a.indices().len() as u32);
        let merged = a.clone().merge(b.clone());
        assert_eq!(
            merged.triangle_count(),
            a.triangle_count() + b.triangle_count()
        );
        assert_eq!(merged.parts()[1].first_index, nb);
        assert_eq!(merged.parts()[1].material, 1);
        assert_eq!(merged.indices()[nb as usize], b.indices()[0] + na);
        assert_eq!(merged.materials()[1].diffuse, [0.0, 0.0, 1.0]);
    }

    #[test]
    fn recomputed_normals_point_outward_on_a_sphere() {
        let mut mesh = sphere(1.0, Vec3::ZERO, [1.0; 3], 12, 24);
        for v in &mut mesh.vertices {
            v.normal = [0.0; 3];
        }
        mesh.recompute_normals();
        // Pole rings have vertices no triangle uses; only used vertices get meaningful normals.
        let used: std::collections::HashSet<u32> = mesh.indices().iter().copied().collect();
        for v in used.iter().map(|&i| &mesh.vertices()[i as usize]) {
            let p = Vec3::from(v.position);
            assert!(Vec3::from(v.normal).dot(p.normalize()) > 0.9, "{v:?}");
        }
    }
}
