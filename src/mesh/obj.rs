//! Real meshes from Wavefront OBJ files through `tobj`.
//!
//! A path is one `.obj` file or a folder whose `.obj` files (searched recursively, in name order)
//! are merged into one model. Polygons are triangulated, MTL diffuse colours (`Kd`) and diffuse
//! textures (`map_Kd`, PNG or JPEG) are read, faces without normals get computed ones. A missing or
//! broken MTL file or texture is a logged warning and a default material, never a failure. The
//! result is normalised (docs/design.md) and simplified to a triangle budget.

use std::path::{Path, PathBuf};
use std::str::FromStr;

use glam::Vec3;

use super::{DEFAULT_TRIANGLE_BUDGET, Material, Mesh, MeshError, MeshPart, Texture, Vertex};

/// Which axis of the file points up. The project's world is +Y up; files from Z-up tools are
/// rotated on load.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum UpAxis {
    /// +Y up (ShapeNet, most OBJ exporters): loaded as is.
    #[default]
    Y,
    /// +Z up (Blender's and CAD tools' authoring convention): rotated −90° about X.
    Z,
}

impl FromStr for UpAxis {
    type Err = MeshError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim().to_ascii_lowercase().as_str() {
            "y" => Ok(UpAxis::Y),
            "z" => Ok(UpAxis::Z),
            other => Err(MeshError::Invalid(format!(
                "unknown up axis '{other}'; expected y or z"
            ))),
        }
    }
}

impl UpAxis {
    fn to_y_up(self, v: [f32; 3]) -> [f32; 3] {
        match self {
            UpAxis::Y => v,
            UpAxis::Z => [v[0], v[2], -v[1]],
        }
    }
}

/// How to load an OBJ mesh.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ObjOptions {
    /// The file's up axis.
    pub up: UpAxis,
    /// Meshes with more triangles are simplified to about this many.
    pub triangle_budget: usize,
}

impl Default for ObjOptions {
    fn default() -> Self {
        Self {
            up: UpAxis::Y,
            triangle_budget: DEFAULT_TRIANGLE_BUDGET,
        }
    }
}

/// Loads an `.obj` file, or every `.obj` file under a folder merged into one model; normalised and
/// simplified to `options.triangle_budget`.
pub fn load(path: &Path, options: &ObjOptions) -> Result<Mesh, MeshError> {
    let metadata = std::fs::metadata(path).map_err(|cause| MeshError::Io {
        path: path.to_path_buf(),
        cause,
    })?;
    let files = if metadata.is_dir() {
        let mut files = Vec::new();
        collect_obj_files(path, &mut files)?;
        if files.is_empty() {
            return Err(MeshError::Invalid(format!(
                "folder {} has no .obj files; expected at least one",
                path.display()
            )));
        }
        files.sort();
        files
    } else {
        vec![path.to_path_buf()]
    };
    let mut merged: Option<Mesh> = None;
    for file in &files {
        let mesh = load_file(file, options.up)?;
        merged = Some(match merged {
            Some(m) => m.merge(mesh),
            None => mesh,
        });
    }
    let mut mesh = merged.expect("at least one file was loaded");
    if mesh.orient_outward() {
        tracing::warn!(path = %path.display(), "closed mesh was wound inside out; turned it outward");
    }
    tracing::info!(
        path = %path.display(),
        files = files.len(),
        triangles = mesh.triangle_count(),
        materials = mesh.materials().len(),
        "loaded OBJ mesh"
    );
    Ok(mesh.normalized().simplified(options.triangle_budget))
}

fn collect_obj_files(dir: &Path, out: &mut Vec<PathBuf>) -> Result<(), MeshError> {
    let io_error = |cause| MeshError::Io {
        path: dir.to_path_buf(),
        cause,
    };
    for entry in std::fs::read_dir(dir).map_err(io_error)? {
        let entry = entry.map_err(io_error)?;
        let path = entry.path();
        // Symlinked folders are not followed: a link loop would never end.
        if entry.file_type().map_err(io_error)?.is_dir() {
            collect_obj_files(&path, out)?;
        } else if path
            .extension()
            .is_some_and(|e| e.eq_ignore_ascii_case("obj"))
        {
            out.push(path);
        }
    }
    Ok(())
}

/// Loads one OBJ file as it is (not normalised, not simplified).
fn load_file(path: &Path, up: UpAxis) -> Result<Mesh, MeshError> {
    if !path.is_file() {
        return Err(MeshError::Io {
            path: path.to_path_buf(),
            cause: std::io::Error::new(std::io::ErrorKind::NotFound, "no such file"),
        });
    }
    let options = tobj::LoadOptions {
        triangulate: true,
        single_index: true,
        ignore_points: true,
        ignore_lines: true,
    };
    let folder = path.parent().unwrap_or(Path::new("."));
    let file = std::fs::File::open(path).map_err(|cause| MeshError::Io {
        path: path.to_path_buf(),
        cause,
    })?;
    let mut reader = std::io::BufReader::new(file);
    let loaded = without_panics(path, move || {
        tobj::load_obj_buf(&mut reader, &options, |mtl| {
            // A material file tobj panics on is a material file that fails to parse: the warning
            // and the default material below, like a missing one.
            let mtl_path = folder.join(mtl);
            without_panics(&mtl_path, || tobj::load_mtl(&mtl_path))
                .unwrap_or(Err(tobj::LoadError::MaterialParseError))
        })
    })?;
    let (models, materials) = loaded.map_err(|e| MeshError::Obj {
        path: path.to_path_buf(),
        reason: match std::fs::read(path)
            .ok()
            .and_then(|bytes| offending_line(&String::from_utf8_lossy(&bytes), &e))
        {
            Some((line, text)) => format!("{e} at line {line}: `{text}`"),
            None => e.to_string(),
        },
    })?;
    let mut materials: Vec<Material> = match materials {
        Ok(list) => list.iter().map(|m| convert_material(m, folder)).collect(),
        Err(e) => {
            tracing::warn!(path = %path.display(), error = %e, "cannot read the MTL file; using the default material");
            Vec::new()
        }
    };
    let fallback = materials.len();
    materials.push(Material::fallback());

    let mut vertices = Vec::new();
    let mut indices = Vec::new();
    let mut parts = Vec::new();
    for model in &models {
        let m = &model.mesh;
        if m.indices.is_empty() {
            continue;
        }
        let count = m.positions.len() / 3;
        let has_normals = m.normals.len() == m.positions.len();
        let has_uvs = m.texcoords.len() == count * 2;
        let base = vertices.len() as u32;
        let mut model_vertices: Vec<Vertex> = (0..count)
            .map(|i| Vertex {
                position: up.to_y_up([
                    m.positions[3 * i],
                    m.positions[3 * i + 1],
                    m.positions[3 * i + 2],
                ]),
                normal: if has_normals {
                    up.to_y_up([m.normals[3 * i], m.normals[3 * i + 1], m.normals[3 * i + 2]])
                } else {
                    [0.0; 3]
                },
                // OBJ's v runs up from the bottom of the image; textures here start at the top.
                uv: if has_uvs {
                    [m.texcoords[2 * i], 1.0 - m.texcoords[2 * i + 1]]
                } else {
                    [0.0; 2]
                },
            })
            .collect();
        if let Some(&bad) = m.indices.iter().find(|&&i| i as usize >= count) {
            return Err(MeshError::IndexOutOfRange {
                triangle: 0,
                index: bad,
                vertex_count: count,
            });
        }
        if has_normals {
            for v in &mut model_vertices {
                let n = Vec3::from(v.normal);
                v.normal = n.try_normalize().unwrap_or(Vec3::Y).into();
            }
        } else {
            super::compute_normals(&mut model_vertices, &m.indices);
        }
        let material = match m.material_id {
            Some(id) if id < fallback => id,
            Some(id) => {
                tracing::warn!(model = %model.name, material = id, "face group names a material the MTL file lacks; using the default");
                fallback
            }
            None => fallback,
        };
        parts.push(MeshPart {
            material,
            first_index: indices.len() as u32,
            index_count: m.indices.len() as u32,
        });
        indices.extend(m.indices.iter().map(|i| i + base));
        vertices.extend(model_vertices);
    }
    Mesh::new(vertices, indices, parts, materials).map_err(|e| match e {
        MeshError::Empty => MeshError::Obj {
            path: path.to_path_buf(),
            reason: "no faces found; expected 'v' and 'f' lines".into(),
        },
        other => other,
    })
}

fn convert_material(m: &tobj::Material, folder: &Path) -> Material {
    let diffuse = m.diffuse.unwrap_or([0.7, 0.7, 0.7]).map(|c| {
        if c.is_finite() {
            c.clamp(0.0, 1.0)
        } else {
            0.7
        }
    });
    let texture = m
        .diffuse_texture
        .as_deref()
        .and_then(|name| load_texture(&texture_path(folder, name)));
    Material {
        name: m.name.clone(),
        diffuse,
        texture,
    }
}

/// Where a `map_Kd` value points: the whole value where that file exists (names with spaces),
/// else its last word, after options such as `-s 1 1 1` or `-bm 0.5`.
fn texture_path(folder: &Path, value: &str) -> PathBuf {
    let whole = folder.join(value.trim());
    if whole.is_file() {
        return whole;
    }
    folder.join(value.split_whitespace().last().unwrap_or_default())
}

/// Textures are scaled down to at most this many texels on their longer side.
pub const MAX_TEXTURE_SIDE: u32 = 1024;

/// Reads a PNG or JPEG texture, scaled down to [`MAX_TEXTURE_SIDE`]; a missing or unreadable
/// image is a warning and no texture.
fn load_texture(path: &Path) -> Option<Texture> {
    match image::open(path) {
        Ok(img) => {
            // A 120×120 view never shows more texels than this; larger images only cost upload
            // time and memory.
            let img = if img.width().max(img.height()) > MAX_TEXTURE_SIDE {
                img.resize(
                    MAX_TEXTURE_SIDE,
                    MAX_TEXTURE_SIDE,
                    image::imageops::FilterType::Triangle,
                )
            } else {
                img
            };
            let rgba = img.to_rgba8();
            let (w, h) = rgba.dimensions();
            Texture::new(w, h, rgba.into_raw()).ok()
        }
        Err(e) => {
            tracing::warn!(path = %path.display(), error = %e, "cannot read texture; using the plain diffuse colour");
            None
        }
    }
}

/// Runs the third-party parser `parse` on `path`, turning a panic inside it into an error that names
/// the file (and keeping the panic's message off stderr). tobj 4.0.5 unwraps a short list in
/// `parse_float3`, so an MTL colour line with fewer than three numbers (`Kd 0.0`, as a cut-off
/// download leaves it) panics instead of returning its `MaterialParseError`: a bug of the crate.
fn without_panics<T>(path: &Path, parse: impl FnOnce() -> T) -> Result<T, MeshError> {
    std::thread_local! {
        static QUIET: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
    }
    static HOOK: std::sync::Once = std::sync::Once::new();
    HOOK.call_once(|| {
        let default = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            if !QUIET.with(|q| q.get()) {
                default(info);
            }
        }));
    });
    let was = QUIET.with(|q| q.replace(true));
    let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(parse));
    QUIET.with(|q| q.set(was));
    result.map_err(|panic| {
        let why = panic
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| panic.downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "the parser failed".into());
        MeshError::Obj {
            path: path.to_path_buf(),
            reason: format!("the OBJ/MTL parser gave up ({why})"),
        }
    })
}

/// The first line of OBJ `text` that explains `error` (tobj names the problem, not where it is):
/// its 1-based number and its text, shortened. Covers the statements people get wrong by hand or
/// by truncation: `v`/`vn` without three numbers, `vt` without two, and `f` with an index that is
/// not a number or points past the file's vertices, texture coordinates or normals.
fn offending_line(text: &str, error: &tobj::LoadError) -> Option<(usize, String)> {
    use tobj::LoadError as E;
    let numbers = |rest: &[&str], n: usize| {
        rest.len() >= n && rest[..n].iter().all(|v| v.parse::<f32>().is_ok())
    };
    // Totals over the file: tobj checks face indices against them once all is read.
    let mut totals = [0usize; 3];
    for line in text.lines() {
        match line.split_whitespace().next() {
            Some("v") => totals[0] += 1,
            Some("vt") => totals[1] += 1,
            Some("vn") => totals[2] += 1,
            _ => {}
        }
    }
    let mut seen = [0usize; 3];
    let face_ok = |rest: &[&str], seen: &[usize; 3], check_bounds: bool| {
        rest.iter().all(|corner| {
            corner.split('/').enumerate().all(|(slot, index)| {
                if index.is_empty() {
                    return slot > 0;
                }
                let Some(&count) = seen.get(slot) else {
                    return false;
                };
                match index.parse::<isize>() {
                    Ok(i) if i < 0 => !check_bounds || count as isize + i >= 0,
                    Ok(i) => !check_bounds || (i >= 1 && i as usize <= totals[slot]),
                    Err(_) => false,
                }
            })
        })
    };
    for (number, line) in text.lines().enumerate() {
        let mut words = line.split_whitespace();
        let keyword = words.next();
        let rest: Vec<&str> = words.collect();
        let bad = match (keyword, error) {
            (Some("v"), E::PositionParseError) | (Some("vn"), E::NormalParseError) => {
                !numbers(&rest, 3)
            }
            (Some("vt"), E::TexcoordParseError) => !numbers(&rest, 2),
            (Some("f"), E::FaceParseError) => !face_ok(&rest, &seen, false),
            (
                Some("f"),
                E::FaceVertexOutOfBounds | E::FaceTexCoordOutOfBounds | E::FaceNormalOutOfBounds,
            ) => !face_ok(&rest, &seen, true),
            _ => false,
        };
        if bad {
            let shown: String = line.trim().chars().take(80).collect();
            return Some((number + 1, shown));
        }
        match keyword {
            Some("v") => seen[0] += 1,
            Some("vt") => seen[1] += 1,
            Some("vn") => seen[2] += 1,
            _ => {}
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    const QUAD_OBJ: &str = "mtllib quad.mtl\nv 0 0 0\nv 1 0 0\nv 1 0 2\nv 0 0 2\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nusemtl red\nf 1/1 2/2 3/3 4/4\n";

    fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
        let path = dir.join(name);
        std::fs::write(&path, text).unwrap();
        path
    }

    /// Loads the quad of [`QUAD_OBJ`] beside `quad.mtl` holding `mtl` (no MTL file for `None`).
    fn quad_with_mtl(mtl: Option<&str>) -> Mesh {
        let dir = tempfile::tempdir().unwrap();
        if let Some(text) = mtl {
            write(dir.path(), "quad.mtl", text);
        }
        let path = write(dir.path(), "quad.obj", QUAD_OBJ);
        load(&path, &ObjOptions::default()).unwrap()
    }

    fn first_material(mesh: &Mesh) -> &Material {
        &mesh.materials()[mesh.parts()[0].material]
    }

    #[test]
    fn quad_is_triangulated_with_material_and_computed_normals() {
        let mesh = quad_with_mtl(Some("newmtl red\nKd 1 0 0\n"));
        assert_eq!(mesh.triangle_count(), 2);
        assert_eq!(first_material(&mesh).diffuse, [1.0, 0.0, 0.0]);
        // The file has no normals: the computed one is ±Y, unit length.
        let n = Vec3::from(mesh.vertices()[0].normal);
        assert!((n.abs() - Vec3::Y).length() < 1e-5, "{n}");
        // v is flipped: OBJ's v = 1 is the top row of the texture.
        assert_eq!(mesh.vertices()[2].uv, [1.0, 0.0]);
    }

    #[test]
    fn z_up_file_is_rotated_to_y_up() {
        let dir = tempfile::tempdir().unwrap();
        // A tall thin box along +Z.
        let obj = "v 0 0 0\nv 0.1 0 0\nv 0 0.1 0\nv 0 0 1\nf 1 2 3\nf 1 2 4\nf 1 3 4\n";
        let path = write(dir.path(), "tall.obj", obj);
        let options = ObjOptions {
            up: UpAxis::Z,
            ..ObjOptions::default()
        };
        let (lo, hi) = load(&path, &options).unwrap().bounds();
        let extent = hi - lo;
        assert!(
            extent.y > 5.0 * extent.x && extent.y > 5.0 * extent.z,
            "{extent}"
        );
    }

    #[test]
    fn missing_mtl_and_texture_are_warnings_with_default_material() {
        assert_eq!(first_material(&quad_with_mtl(None)), &Material::fallback());
        let mesh = quad_with_mtl(Some("newmtl red\nKd 0 1 0\nmap_Kd missing.png\n"));
        assert_eq!(first_material(&mesh).diffuse, [0.0, 1.0, 0.0]);
        assert!(first_material(&mesh).texture.is_none());
    }

    #[test]
    fn large_textures_are_scaled_down_keeping_their_aspect() {
        let dir = tempfile::tempdir().unwrap();
        image::RgbImage::from_pixel(2048, 16, image::Rgb([10, 200, 30]))
            .save(dir.path().join("wide.png"))
            .unwrap();
        let texture = load_texture(&dir.path().join("wide.png")).unwrap();
        assert_eq!((texture.width, texture.height), (MAX_TEXTURE_SIDE, 8));
        assert_eq!(&texture.rgba[..4], &[10, 200, 30, 255]);
    }

    #[test]
    fn texture_options_before_the_file_name_are_skipped() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("my tex.png"), b"").unwrap();
        assert_eq!(
            texture_path(dir.path(), "-s 1 1 1 -bm 0.5 tex.png"),
            dir.path().join("tex.png")
        );
        assert_eq!(
            texture_path(dir.path(), "my tex.png"),
            dir.path().join("my tex.png")
        );
        assert_eq!(
            texture_path(dir.path(), " ../images/t.jpg "),
            dir.path().join("../images/t.jpg")
        );
    }

    #[test]
    fn broken_mtl_is_a_warning_with_default_material() {
        let mesh = quad_with_mtl(Some("newmtl red\nKd one two\n"));
        assert_eq!(first_material(&mesh), &Material::fallback());
    }

    #[test]
    fn a_truncated_colour_line_in_the_mtl_is_the_default_material_not_a_panic() {
        // tobj 4.0.5 panics on this line; the guard makes it a material file that fails to parse.
        for mtl in [
            "newmtl red\nKd 0.0\n",
            "newmtl red\nKa 1\nKd 1 0 0\n",
            "newmtl red\nKs\n",
        ] {
            let mesh = quad_with_mtl(Some(mtl));
            assert_eq!(first_material(&mesh), &Material::fallback(), "{mtl:?}");
        }
    }

    #[test]
    fn no_mutation_of_an_obj_and_its_mtl_panics_the_loader() {
        use rand::{Rng, SeedableRng};
        let mtl = "newmtl red\nKa 0.1 0.1 0.1\nKd 1 0 0\nKs 0.5 0.5 0.5\nNs 10\nmap_Kd label.png\n";
        let dir = tempfile::tempdir().unwrap();
        image::RgbImage::from_pixel(4, 4, image::Rgb([200, 10, 10]))
            .save(dir.path().join("label.png"))
            .unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let junk = [
            "nan",
            "inf",
            "-1e39",
            "99999999999999999999",
            "-0",
            "",
            "1/2/3/4",
            "\u{0}",
        ];
        let mutate = |text: &str, rng: &mut rand_chacha::ChaCha8Rng| -> Vec<u8> {
            let mut bytes = text.as_bytes().to_vec();
            match rng.random_range(0..5) {
                // Truncated anywhere.
                0 => bytes.truncate(rng.random_range(0..bytes.len())),
                // A line deleted.
                1 => {
                    let lines: Vec<&str> = text.lines().collect();
                    let drop = rng.random_range(0..lines.len());
                    let kept: Vec<&str> = (0..lines.len())
                        .filter(|&i| i != drop)
                        .map(|i| lines[i])
                        .collect();
                    bytes = (kept.join("\n") + "\n").into_bytes();
                }
                // A number or index replaced by junk, a huge or a negative value.
                2 | 3 => {
                    let mut words: Vec<String> = text.split(' ').map(str::to_string).collect();
                    let at = rng.random_range(0..words.len());
                    let tail = if words[at].ends_with('\n') { "\n" } else { "" };
                    words[at] = format!("{}{tail}", junk[rng.random_range(0..junk.len())]);
                    bytes = words.join(" ").into_bytes();
                }
                // Junk bytes written over a stretch.
                _ => {
                    let at = rng.random_range(0..bytes.len());
                    for b in bytes.iter_mut().skip(at).take(rng.random_range(1..16)) {
                        *b = rng.random();
                    }
                }
            }
            bytes
        };
        let (mut loaded, mut refused) = (0, 0);
        for case in 0..300 {
            let (obj, material) = if case % 2 == 0 {
                (mutate(QUAD_OBJ, &mut rng), mtl.as_bytes().to_vec())
            } else {
                (QUAD_OBJ.as_bytes().to_vec(), mutate(mtl, &mut rng))
            };
            std::fs::write(dir.path().join("quad.obj"), &obj).unwrap();
            std::fs::write(dir.path().join("quad.mtl"), &material).unwrap();
            let outcome = std::panic::catch_unwind(|| {
                load(&dir.path().join("quad.obj"), &ObjOptions::default())
            });
            match outcome {
                Ok(Ok(_)) => loaded += 1,
                Ok(Err(e)) => {
                    let message = e.to_string();
                    assert!(!message.contains('\n'), "case {case}: {message:?}");
                    refused += 1;
                }
                Err(_) => panic!(
                    "case {case} panicked the loader:\nOBJ {:?}\nMTL {:?}",
                    String::from_utf8_lossy(&obj),
                    String::from_utf8_lossy(&material)
                ),
            }
        }
        // Both outcomes occur, so the mutations reach the parser's failure paths and its
        // success path alike.
        assert!(
            loaded > 20 && refused > 20,
            "{loaded} loaded, {refused} refused"
        );
    }

    #[test]
    fn mesh_over_the_budget_is_simplified_on_load_keeping_its_extent_and_uvs() {
        // A 100×100 grid of quads (20,000 triangles) with UVs across it.
        let n = 100;
        let mut text = String::new();
        for j in 0..=n {
            for i in 0..=n {
                let (u, v) = (i as f32 / n as f32, j as f32 / n as f32);
                let z = 0.1 * (6.0 * u).sin() * (6.0 * v).cos();
                text += &format!("v {u} {v} {z}\nvt {u} {v}\n");
            }
        }
        let at = |i: u32, j: u32| j * (n + 1) + i + 1;
        for j in 0..n {
            for i in 0..n {
                let (a, b, c, d) = (at(i, j), at(i + 1, j), at(i + 1, j + 1), at(i, j + 1));
                text += &format!("f {a}/{a} {b}/{b} {c}/{c} {d}/{d}\n");
            }
        }
        let dir = tempfile::tempdir().unwrap();
        let path = write(dir.path(), "grid.obj", &text);
        let options = ObjOptions {
            triangle_budget: 1000,
            ..ObjOptions::default()
        };
        let full = load(
            &path,
            &ObjOptions {
                triangle_budget: usize::MAX,
                ..options
            },
        )
        .unwrap();
        let small = load(&path, &options).unwrap();
        assert_eq!(full.triangle_count(), 20_000);
        assert!(
            small.triangle_count() <= 1500,
            "{} triangles",
            small.triangle_count()
        );
        let ((lo, hi), (slo, shi)) = (full.bounds(), small.bounds());
        assert!(
            lo.abs_diff_eq(slo, 0.02) && hi.abs_diff_eq(shi, 0.02),
            "{slo} {shi}"
        );
        // Every kept vertex keeps its own UV: u still follows x across the grid.
        let used: std::collections::HashSet<u32> = small.indices().iter().copied().collect();
        for v in used.iter().map(|&i| small.vertices()[i as usize]) {
            let expected_u = (v.position[0] - lo.x) / (hi.x - lo.x);
            assert!((v.uv[0] - expected_u).abs() < 1e-3, "{v:?}");
        }
    }

    #[test]
    fn folder_of_parts_is_merged() {
        let dir = tempfile::tempdir().unwrap();
        write(dir.path(), "a.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n");
        std::fs::create_dir(dir.path().join("sub")).unwrap();
        write(
            &dir.path().join("sub"),
            "b.OBJ",
            "v 0 0 1\nv 1 0 1\nv 0 1 1\nf 1 2 3\n",
        );
        let mesh = load(dir.path(), &ObjOptions::default()).unwrap();
        assert_eq!(mesh.triangle_count(), 2);
        assert_eq!(mesh.parts().len(), 2);
    }

    #[test]
    fn malformed_inputs_are_errors_that_say_what_was_wrong() {
        let dir = tempfile::tempdir().unwrap();
        let cases = [
            ("empty.obj", "", "no faces"),
            (
                "garbage.obj",
                "hello world\n\u{1}\u{2} not an obj\n",
                "not a valid OBJ",
            ),
            (
                "nan.obj",
                "v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n",
                "non-finite",
            ),
            (
                "range.obj",
                "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n",
                "face vertex index out of bounds at line 4: `f 1 2 9`",
            ),
            (
                "truncated.obj",
                "# cut off\nv 0 0 0\nv 1 0\nv 0 1 0\nf 1 2 3\n",
                "position parse error at line 3: `v 1 0`",
            ),
            (
                "face.obj",
                "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\nf 1 two 3\n",
                "face parse error at line 5: `f 1 two 3`",
            ),
            (
                "points.obj",
                "v 0 0 0\nv 0 0 0\nv 0 0 0\nf 1 2 3\n",
                "one point",
            ),
        ];
        for (name, text, expected) in cases {
            let path = write(dir.path(), name, text);
            let err = load(&path, &ObjOptions::default()).unwrap_err().to_string();
            assert!(err.contains(expected), "{name}: {err}");
        }
        let err = load(&dir.path().join("absent.obj"), &ObjOptions::default()).unwrap_err();
        assert!(err.to_string().contains("cannot read"), "{err}");
        let empty_dir = tempfile::tempdir().unwrap();
        let err = load(empty_dir.path(), &ObjOptions::default()).unwrap_err();
        assert!(err.to_string().contains("no .obj files"), "{err}");
    }

    #[test]
    fn up_axis_parses() {
        assert_eq!("Z".parse::<UpAxis>().unwrap(), UpAxis::Z);
        assert!("x".parse::<UpAxis>().is_err());
    }
}
