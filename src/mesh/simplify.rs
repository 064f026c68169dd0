//! Triangle-budget simplification with `meshopt`: lavapipe's cost is per triangle and a 120×120
//! view has only 14,400 pixels, so high-poly real meshes are reduced before they are rendered.

use super::{Mesh, MeshPart, Vertex};

/// Default triangle budget for loaded meshes: a few thousand, as many as a 120×120 view can show.
pub const DEFAULT_TRIANGLE_BUDGET: usize = 4000;

/// How much the simplifier weighs normals and UVs against position error (meshopt's attribute
/// weights); UVs weigh more so that texture seams survive.
const NORMAL_WEIGHT: f32 = 0.5;
const UV_WEIGHT: f32 = 1.0;

/// Simplifies `mesh` to about `budget` triangles; a mesh within the budget is returned as it is.
///
/// All parts are simplified together, so that a border between two materials (a label's edge on
/// a bottle) moves alike on both sides: simplified apart, each side would slide on its own and
/// open cracks. Positions closer than [`SAME_POSITION`] are first made one (a border written
/// with rounding noise is still a border), and every vertex where two parts or two UV charts
/// meet is protected, so collapses run along such a seam but never across it.
pub(super) fn simplify_to_budget(mesh: Mesh, budget: usize) -> Mesh {
    let before = mesh.triangle_count();
    if before <= budget || budget == 0 {
        return mesh;
    }
    let geometry = PartGeometry::of(&mesh);
    let Some(simplified) = simplify_parts_together(&mesh, &geometry, budget) else {
        return mesh;
    };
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

/// One simplification of every part of `mesh` at once (see [`simplify_to_budget`]); `None`
/// (logged) when the result moved a part's surface or texture, which
/// [`texture_drift`] checks part by part.
fn simplify_parts_together(mesh: &Mesh, geometry: &PartGeometry, budget: usize) -> Option<Mesh> {
    let vertices = &geometry.snapped;
    let vertex_bytes: &[u8] = bytemuck::cast_slice(vertices);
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
    // Collapses may cross a normal-only discontinuity (a flat-shaded file gives every face its
    // own vertices, which would otherwise pin every edge), never a UV seam or a material border.
    // Where the error limit stops the simplifier above the budget, the mesh keeps those
    // triangles: a topology-blind (sloppy) fallback reached the budget but tore holes and smeared
    // labels.
    let error_limit = geometry.error_limit();
    let reduced = meshopt::simplify_with_attributes_and_locks(
        &mesh.indices,
        &adapter,
        &attributes,
        &weights,
        size_of::<[f32; 5]>(), // attribute stride, in bytes
        &geometry.flags,
        budget * 3,
        error_limit,
        meshopt::SimplifyOptions::Permissive,
        None,
    );
    // Each triangle goes back to its part: vertices belong to one part each, and collapses run
    // along edges, which join vertices of one part.
    let mut by_part: Vec<Vec<u32>> = vec![Vec::new(); mesh.parts.len()];
    for tri in reduced.chunks_exact(3) {
        if let Some(p) = geometry.part_of[tri[0] as usize] {
            by_part[p].extend_from_slice(tri);
        }
    }
    let reach = 2.0 * error_limit * geometry.extent;
    let mut new_indices = Vec::with_capacity(reduced.len());
    let mut new_parts = Vec::with_capacity(mesh.parts.len());
    for (p, (part, mut triangles)) in mesh.parts.iter().zip(by_part).enumerate() {
        let original = &mesh.indices[part_range(part)];
        if triangles.is_empty() {
            // No material disappears: a part the simplifier removed keeps its triangles.
            triangles = original.to_vec();
        }
        // Whatever the cause (a seam no check found, a chart collapsed across a
        // discontinuity), a simplification that moved a part's surface or texture is refused.
        let textured = mesh.materials[part.material].texture.is_some();
        if let Some(drift) = texture_drift(vertices, original, &triangles, reach, textured) {
            tracing::warn!(
                part = p,
                triangles = original.len() / 3,
                "kept the mesh unsimplified: simplified, part {p} {drift}"
            );
            return None;
        }
        new_parts.push(MeshPart {
            material: part.material,
            first_index: new_indices.len() as u32,
            index_count: triangles.len() as u32,
        });
        new_indices.extend(triangles);
    }
    let vertices = drop_unused_vertices(vertices, &mut new_indices);
    Some(
        Mesh::new(vertices, new_indices, new_parts, mesh.materials.clone())
            .expect("simplification keeps indices within the vertex buffer"),
    )
}

/// The simplifier's error limit, relative to the mesh's extent: about half a pixel at the default
/// framing. At 2% the silhouettes of real meshes shrank by a pixel (1.4% of their lit pixels lost).
const ERROR_LIMIT: f32 = 0.005;

/// The index range of `part`.
fn part_range(part: &MeshPart) -> std::ops::Range<usize> {
    part.first_index as usize..(part.first_index + part.index_count) as usize
}

/// Positions closer than this share of the mesh's extent are one position: a seam or the border
/// between two parts written with rounding noise (separate vertex lists, say) is still one.
const SAME_POSITION: f32 = 1e-5;

/// What simplification must respect of how a mesh's vertices and parts lie: which vertices sit
/// on a UV seam or on the border between two parts, and how close a part comes to another one
/// without touching it (a label's height above the bottle it wraps).
struct PartGeometry {
    /// Meshopt's extent: the largest side of the bounding box (its errors are relative to it).
    extent: f32,
    /// The vertices, each within [`SAME_POSITION`] of an earlier one moved onto it.
    snapped: Vec<Vertex>,
    /// Per vertex, the part whose triangles use it.
    part_of: Vec<Option<usize>>,
    /// Per vertex, `Protect` where another vertex at the same position belongs to another part
    /// (a material border) or has other texture coordinates (a UV seam), else nothing.
    flags: Vec<meshopt::SimplifyVertex>,
    /// The smallest distance between vertices of two parts that do not touch, where it is below
    /// the error limit's distance: how far above the other a layer lies.
    gap: Option<f32>,
}

impl PartGeometry {
    /// Finds, for every vertex used by a part, the vertices within the error limit's distance
    /// (on a grid of cells that size, each vertex looking at its own cell and the 26 around it).
    fn of(mesh: &Mesh) -> Self {
        use meshopt::SimplifyVertex;
        let (vertices, indices, parts) = (&mesh.vertices, &mesh.indices, &mesh.parts);
        let (lo, hi) = mesh.bounds();
        let extent = (hi - lo).max_element().max(1e-12);
        let mut part_of = vec![None; vertices.len()];
        for (p, part) in parts.iter().enumerate() {
            for &i in &indices[part_range(part)] {
                part_of[i as usize] = Some(p);
            }
        }
        let (same, reach) = (SAME_POSITION * extent, ERROR_LIMIT * extent);
        let cell_of = |v: &Vertex| v.position.map(|x| (x / reach).floor() as i64);
        let mut cells: std::collections::HashMap<[i64; 3], Vec<usize>> = Default::default();
        for (i, v) in vertices.iter().enumerate() {
            if part_of[i].is_some() {
                cells.entry(cell_of(v)).or_default().push(i);
            }
        }
        let mut snapped = vertices.to_vec();
        let mut flags = vec![SimplifyVertex::None; vertices.len()];
        let mut gap: Option<f32> = None;
        for (i, v) in vertices.iter().enumerate() {
            let Some(p) = part_of[i] else { continue };
            let cell = cell_of(v);
            for offset in 0..27 {
                let near = [offset % 3 - 1, offset / 3 % 3 - 1, offset / 9 - 1];
                let key = std::array::from_fn(|a| cell[a] + near[a]);
                for &j in cells.get(&key).into_iter().flatten() {
                    let d = (0..3)
                        .map(|a| (vertices[j].position[a] - v.position[a]).powi(2))
                        .sum::<f32>()
                        .sqrt();
                    let other = part_of[j] != Some(p);
                    if d <= same {
                        if j < i {
                            snapped[i].position = snapped[j].position;
                        }
                        if other || vertices[j].uv != v.uv {
                            flags[i] = SimplifyVertex::Protect;
                        }
                    } else if d < reach && other && gap.is_none_or(|g| d < g) {
                        gap = Some(d);
                    }
                }
            }
        }
        Self {
            extent,
            snapped,
            part_of,
            flags,
            gap,
        }
    }

    /// The error limit, relative to the extent: [`ERROR_LIMIT`], or less where a part lies closer
    /// than that above another one (half the gap, so that neither side crosses it and the part
    /// beneath shows through).
    fn error_limit(&self) -> f32 {
        match self.gap {
            Some(gap) => ERROR_LIMIT.min(0.5 * gap / self.extent),
            None => ERROR_LIMIT,
        }
    }
}

/// The largest change of texture coordinates a simplified part may make where an original vertex
/// lies (a 100th of the texture: a few texels of a label).
const UV_TOLERANCE: f32 = 0.01;

/// The share of a textured part's vertices whose texture coordinates may move by more than
/// [`UV_TOLERANCE`]: where the coordinates are singular (the poles of a sphere's latitude and
/// longitude, where one position has every `u`), any simplification moves them.
const UV_OUTLIERS: f64 = 0.01;

/// How `simplified` (triangles of `vertices`) fails to keep the surface and, when `textured`, the
/// texture of `original`: every vertex of `original` must lie within `reach` of `simplified`,
/// and, but for [`UV_OUTLIERS`], have a nearest point there whose texture coordinates are within
/// [`UV_TOLERANCE`] of its own. `None` when they do; else what moved, for the log.
fn texture_drift(
    vertices: &[Vertex],
    original: &[u32],
    simplified: &[u32],
    reach: f32,
    textured: bool,
) -> Option<String> {
    use glam::{Vec2, Vec3};
    let position = |i: u32| Vec3::from(vertices[i as usize].position);
    let uv = |i: u32| Vec2::from(vertices[i as usize].uv);
    // Triangles by the grid cells (of side `cell`) their bounding boxes overlap.
    let cell = reach.max(1e-9) * 4.0;
    let cell_of = |p: Vec3| (p / cell).floor().as_ivec3();
    let mut cells: std::collections::HashMap<glam::IVec3, Vec<usize>> = Default::default();
    for (t, tri) in simplified.chunks_exact(3).enumerate() {
        let (lo, hi) = tri.iter().fold(
            (Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY)),
            |(lo, hi), &i| (lo.min(position(i)), hi.max(position(i))),
        );
        let (a, b) = (cell_of(lo - reach), cell_of(hi + reach));
        for x in a.x..=b.x {
            for y in a.y..=b.y {
                for z in a.z..=b.z {
                    cells.entry(glam::IVec3::new(x, y, z)).or_default().push(t);
                }
            }
        }
    }
    let mut seen = std::collections::HashSet::new();
    let mut moved_uv = Vec::new();
    for &v in original {
        if !seen.insert(v) {
            continue;
        }
        let (p, want) = (position(v), uv(v));
        let mut nearest = f32::INFINITY;
        let mut uv_error = f32::INFINITY;
        for &t in cells.get(&cell_of(p)).into_iter().flatten() {
            let tri = &simplified[3 * t..3 * t + 3];
            let (q, weights) =
                closest_point(p, [position(tri[0]), position(tri[1]), position(tri[2])]);
            let distance = p.distance(q);
            if distance > reach {
                continue;
            }
            nearest = nearest.min(distance);
            let at = uv(tri[0]) * weights.x + uv(tri[1]) * weights.y + uv(tri[2]) * weights.z;
            uv_error = uv_error.min(at.distance(want));
        }
        if !nearest.is_finite() {
            return Some(format!(
                "its surface moved more than {reach:.2e} away from a vertex at {p}"
            ));
        }
        if textured && uv_error > UV_TOLERANCE {
            moved_uv.push((uv_error, p));
        }
    }
    let allowed = (UV_OUTLIERS * seen.len() as f64) as usize;
    if moved_uv.len() > allowed {
        let (error, at) = moved_uv
            .iter()
            .fold((0.0f32, Vec3::ZERO), |worst, &(e, p)| {
                if e > worst.0 { (e, p) } else { worst }
            });
        return Some(format!(
            "its texture coordinates moved by more than {UV_TOLERANCE} at {} of {} vertices \
             (at most {allowed}), by {error:.3} at {at}",
            moved_uv.len(),
            seen.len()
        ));
    }
    None
}

/// The point of triangle `[a, b, c]` closest to `p`, with its barycentric weights (Ericson,
/// *Real-Time Collision Detection*, 5.1.5).
fn closest_point(p: glam::Vec3, [a, b, c]: [glam::Vec3; 3]) -> (glam::Vec3, glam::Vec3) {
    use glam::Vec3;
    let (ab, ac, ap) = (b - a, c - a, p - a);
    let (d1, d2) = (ab.dot(ap), ac.dot(ap));
    if d1 <= 0.0 && d2 <= 0.0 {
        return (a, Vec3::X);
    }
    let bp = p - b;
    let (d3, d4) = (ab.dot(bp), ac.dot(bp));
    if d3 >= 0.0 && d4 <= d3 {
        return (b, Vec3::Y);
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        let v = d1 / (d1 - d3);
        return (a + ab * v, Vec3::new(1.0 - v, v, 0.0));
    }
    let cp = p - c;
    let (d5, d6) = (ab.dot(cp), ac.dot(cp));
    if d6 >= 0.0 && d5 <= d6 {
        return (c, Vec3::Z);
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        let w = d2 / (d2 - d6);
        return (a + ac * w, Vec3::new(1.0 - w, 0.0, w));
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        let w = (d4 - d3) / ((d4 - d3) + (d5 - d6));
        return (b + (c - b) * w, Vec3::new(0.0, 1.0 - w, w));
    }
    let denominator = va + vb + vc;
    if denominator.abs() < f32::MIN_POSITIVE {
        // A degenerate triangle: its first corner stands for it.
        return (a, Vec3::X);
    }
    let (v, w) = (vb / denominator, vc / denominator);
    (a + ab * v + ac * w, Vec3::new(1.0 - v - w, v, w))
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
