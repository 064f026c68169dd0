//! Triangle-budget simplification with `meshopt`: lavapipe's cost is per triangle and a 120×120
//! view has only 14,400 pixels, so high-poly real meshes are reduced before they are rendered.

use super::{Mesh, MeshPart, Vertex};

/// Default triangle budget for loaded meshes: a few thousand, as many as a 120×120 view can show.
pub const DEFAULT_TRIANGLE_BUDGET: usize = 4000;

/// How much the simplifier weighs normals and UVs against position error (meshopt's attribute
/// weights); UVs weigh more so that texture seams survive.
const NORMAL_WEIGHT: f32 = 0.5;
const UV_WEIGHT: f32 = 1.0;

/// Simplifies `mesh` to about `budget` triangles, each part in proportion to its share; a mesh
/// within the budget is returned as it is.
pub(super) fn simplify_to_budget(mesh: Mesh, budget: usize) -> Mesh {
    let before = mesh.triangle_count();
    if before <= budget || budget == 0 {
        return mesh;
    }
    let (vertices, indices, parts, materials) =
        (mesh.vertices, mesh.indices, mesh.parts, mesh.materials);
    let vertex_bytes: &[u8] = bytemuck::cast_slice(&vertices);
    let adapter = meshopt::VertexDataAdapter::new(vertex_bytes, size_of::<Vertex>(), 0)
        .expect("vertex stride is a whole number of bytes");
    let attributes: Vec<f32> = vertices
        .iter()
        .flat_map(|v| [v.normal[0], v.normal[1], v.normal[2], v.uv[0], v.uv[1]])
        .collect();
    let weights = [
        NORMAL_WEIGHT,
        NORMAL_WEIGHT,
        NORMAL_WEIGHT,
        UV_WEIGHT,
        UV_WEIGHT,
    ];
    let flags = seam_flags(&vertices);
    let mut new_indices = Vec::with_capacity(budget * 3);
    let mut new_parts = Vec::with_capacity(parts.len());
    for part in &parts {
        let range = part.first_index as usize..(part.first_index + part.index_count) as usize;
        let part_indices = &indices[range];
        let share = part_indices.len() as f64 / (before * 3) as f64;
        // At least one triangle per part, so no material disappears.
        let target = ((budget as f64 * share).round() as usize).max(1) * 3;
        // Collapses may cross a normal-only discontinuity (a flat-shaded file gives every face
        // its own vertices, which would otherwise pin every edge), never a UV seam. Where the
        // error limit stops the simplifier above the budget, the mesh keeps those triangles: a
        // topology-blind (sloppy) fallback reached the budget but tore holes and smeared labels.
        let mut reduced = meshopt::simplify_with_attributes_and_locks(
            part_indices,
            &adapter,
            &attributes,
            &weights,
            size_of::<[f32; 5]>(), // attribute stride, in bytes
            &flags,
            target,
            ERROR_LIMIT,
            meshopt::SimplifyOptions::Permissive,
            None,
        );
        if reduced.is_empty() {
            reduced = part_indices[..3].to_vec();
        }
        new_parts.push(MeshPart {
            material: part.material,
            first_index: new_indices.len() as u32,
            index_count: reduced.len() as u32,
        });
        new_indices.extend(reduced);
    }
    let vertices = drop_unused_vertices(&vertices, &mut new_indices);
    let simplified = Mesh::new(vertices, new_indices, new_parts, materials)
        .expect("simplification keeps indices within the vertex buffer");
    let after = simplified.triangle_count();
    if after > budget * 3 / 2 {
        tracing::warn!(
            before,
            after,
            budget,
            "simplification stopped well above the triangle budget"
        );
    } else {
        tracing::info!(
            before,
            after,
            budget,
            "simplified mesh to its triangle budget"
        );
    }
    simplified
}

/// The simplifier's error limit, relative to the mesh's extent: about half a pixel at the default
/// framing. At 2% the silhouettes of real meshes shrank by a pixel (1.4% of their lit pixels lost).
const ERROR_LIMIT: f32 = 0.005;

/// Per vertex, `Protect` where a vertex at the same position has other texture coordinates (a UV
/// seam, which a collapse across would smear), else nothing.
fn seam_flags(vertices: &[Vertex]) -> Vec<meshopt::SimplifyVertex> {
    use std::collections::HashMap;
    let key = |v: &Vertex| v.position.map(f32::to_bits);
    let mut first_uv: HashMap<[u32; 3], [f32; 2]> = HashMap::new();
    let mut seams: std::collections::HashSet<[u32; 3]> = Default::default();
    for v in vertices {
        let uv = *first_uv.entry(key(v)).or_insert(v.uv);
        if uv != v.uv {
            seams.insert(key(v));
        }
    }
    vertices
        .iter()
        .map(|v| {
            if seams.contains(&key(v)) {
                meshopt::SimplifyVertex::Protect
            } else {
                meshopt::SimplifyVertex::None
            }
        })
        .collect()
}

/// Keeps only the vertices `indices` use, in first-use order (which also suits the GPU's vertex
/// cache), and renumbers `indices` to match.
fn drop_unused_vertices(vertices: &[Vertex], indices: &mut [u32]) -> Vec<Vertex> {
    let mut new_index = vec![u32::MAX; vertices.len()];
    let mut kept = Vec::new();
    for i in indices.iter_mut() {
        let slot = &mut new_index[*i as usize];
        if *slot == u32::MAX {
            *slot = kept.len() as u32;
            kept.push(vertices[*i as usize]);
        }
        *i = *slot;
    }
    kept
}

#[cfg(test)]
mod tests {
    use glam::Vec3;

    use crate::mesh::Material;
    use crate::mesh::procedural::uv_sphere;

    #[test]
    fn high_poly_sphere_is_reduced_to_the_budget_and_keeps_its_silhouette() {
        let mesh = uv_sphere(1.0, Vec3::ZERO, 100, 200, Material::fallback());
        assert!(mesh.triangle_count() > 30_000);
        let (lo, hi) = mesh.bounds();
        let small = mesh.simplified(2000);
        let n = small.triangle_count();
        assert!((1000..=3000).contains(&n), "{n} triangles");
        let (slo, shi) = small.bounds();
        assert!(
            lo.abs_diff_eq(slo, 0.05) && hi.abs_diff_eq(shi, 0.05),
            "{slo} {shi}"
        );
        // Vertices no triangle uses are gone.
        let used: std::collections::HashSet<u32> = small.indices().iter().copied().collect();
        assert_eq!(used.len(), small.vertices().len());
    }

    #[test]
    fn mesh_within_budget_is_unchanged() {
        let mesh = uv_sphere(1.0, Vec3::ZERO, 8, 16, Material::fallback());
        assert_eq!(mesh.clone().simplified(10_000), mesh);
    }
}
