//! End-to-end tests of the `shapepose` command line: the real binary, the real renderer.

mod common;

use std::path::Path;

use common::{failure, succeed};

fn png_size(path: &Path) -> (u32, u32) {
    image::open(path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .into_rgb8()
        .dimensions()
}

#[test]
fn render_writes_views_poses_and_a_contact_sheet() {
    let dir = tempfile::tempdir().unwrap();
    let render_mug = |out: &Path| {
        succeed(&[
            "render",
            "--category",
            "mug",
            "--instance",
            "3",
            "--views",
            "5",
            "--seed",
            "0",
            "--out",
            out.to_str().unwrap(),
        ])
    };
    let out = dir.path().join("mug");
    render_mug(&out);
    for i in 0..5 {
        assert_eq!(png_size(&out.join(format!("view_{i:03}.png"))), (120, 120));
    }
    assert!(!out.join("view_005.png").exists());
    let poses: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("poses.json")).unwrap()).unwrap();
    assert_eq!(poses["mesh"]["category"], "mug");
    assert_eq!(poses["mesh"]["instance"], 3);
    assert_eq!(poses["views_seed"], 0);
    assert_eq!(poses["render"]["msaa_samples"], 4);
    let poses = poses["views"].as_array().unwrap();
    assert_eq!(poses.len(), 5);
    for p in poses {
        let (az, el, r) = (
            p["azimuth"].as_f64().unwrap(),
            p["elevation"].as_f64().unwrap(),
            p["radius"].as_f64().unwrap(),
        );
        let pose: Vec<f64> = p["pose"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        assert_eq!(pose.len(), 7);
        // The position is on the sphere of the viewpoint, and the quaternion is unit, w >= 0.
        let (x, y, z) = (pose[0], pose[1], pose[2]);
        assert!(((x * x + y * y + z * z).sqrt() - r).abs() < 1e-4);
        assert!((y - r * el.to_radians().sin()).abs() < 1e-4);
        assert!(
            (x.atan2(z).to_degrees() - az)
                .rem_euclid(360.0)
                .min((az - x.atan2(z).to_degrees()).rem_euclid(360.0))
                < 1e-2
        );
        let q_len = pose[3..].iter().map(|v| v * v).sum::<f64>().sqrt();
        assert!((q_len - 1.0).abs() < 1e-5 && pose[6] >= 0.0);
    }
    let (w, h) = png_size(&out.join("sheet.png"));
    assert!(w > 2 * 120 && h > 120, "sheet is {w}×{h}");
    // The same seed renders the same images.
    let again = dir.path().join("again");
    render_mug(&again);
    assert_eq!(
        std::fs::read(out.join("view_004.png")).unwrap(),
        std::fs::read(again.join("view_004.png")).unwrap()
    );
    // A smaller render into the same folder leaves only its own views beside its poses.json
    // (and what else is there, untouched).
    std::fs::write(out.join("notes.txt"), "mine").unwrap();
    succeed(&[
        "render",
        "--category",
        "mug",
        "--views",
        "2",
        "--out",
        out.to_str().unwrap(),
    ]);
    let mut views: Vec<String> = std::fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().to_string())
        .filter(|n| n.starts_with("view_"))
        .collect();
    views.sort();
    assert_eq!(views, ["view_000.png", "view_001.png"]);
    let poses: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("poses.json")).unwrap()).unwrap();
    assert_eq!(poses["views"].as_array().unwrap().len(), 2);
    assert!(out.join("notes.txt").is_file());
}

/// OBJ text of a box `sx × sy × sz` centred on the origin, faces wound outward.
fn box_obj(sx: f32, sy: f32, sz: f32) -> String {
    let mut text = String::new();
    for i in 0..8 {
        let corner = |bit: usize, size: f32| {
            if i & bit == 0 {
                -size / 2.0
            } else {
                size / 2.0
            }
        };
        text += &format!("v {} {} {}\n", corner(1, sx), corner(2, sy), corner(4, sz));
    }
    // Quads as 1-based corner indices, counter-clockwise seen from outside.
    for [a, b, c, d] in [
        [1, 3, 4, 2],
        [5, 6, 8, 7],
        [1, 2, 6, 5],
        [3, 7, 8, 4],
        [1, 5, 7, 3],
        [2, 4, 8, 6],
    ] {
        text += &format!("f {a} {b} {c} {d}\n");
    }
    text
}

/// Width and height of the non-black part of a PNG.
fn silhouette_size(path: &Path) -> (u32, u32) {
    let img = image::open(path).unwrap().into_rgb8();
    let lit: Vec<(u32, u32)> = img
        .enumerate_pixels()
        .filter(|(_, _, p)| p.0 != [0, 0, 0])
        .map(|(x, y, _)| (x, y))
        .collect();
    assert!(!lit.is_empty(), "{} is all black", path.display());
    let (xs, ys): (Vec<u32>, Vec<u32>) = lit.into_iter().unzip();
    let span = |v: &[u32]| v.iter().max().unwrap() - v.iter().min().unwrap() + 1;
    (span(&xs), span(&ys))
}

#[test]
fn render_one_given_view_of_an_obj_file_with_z_up() {
    let dir = tempfile::tempdir().unwrap();
    // A post standing along +Z, as a Z-up tool would write it.
    let mesh = dir.path().join("post.obj");
    std::fs::write(&mesh, box_obj(0.2, 0.2, 2.0)).unwrap();
    let render = |up: &str, out: &Path| {
        succeed(&[
            "render",
            "--mesh",
            mesh.to_str().unwrap(),
            "--up",
            up,
            "--azimuth",
            "-30",
            "--elevation",
            "0",
            "--radius",
            "1.8",
            "--out",
            out.to_str().unwrap(),
        ])
    };
    let (z_up, y_up) = (dir.path().join("z"), dir.path().join("y"));
    render("z", &z_up);
    render("y", &y_up);
    let poses: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(z_up.join("poses.json")).unwrap()).unwrap();
    assert_eq!(poses["views"].as_array().unwrap().len(), 1);
    assert_eq!(poses["views"][0]["azimuth"].as_f64().unwrap(), -30.0);
    assert_eq!(poses["views"][0]["radius"].as_f64().unwrap() as f32, 1.8);
    assert_eq!(poses["mesh"]["source"], "obj");
    assert_eq!(poses["mesh"]["up"], "z");
    assert_eq!(poses["views_seed"], serde_json::Value::Null);
    // Read as Z-up the post stands upright: a tall, narrow silhouette. Read as Y-up it lies
    // along the ground, pointing mostly at the camera: wider than tall.
    let (w, h) = silhouette_size(&z_up.join("view_000.png"));
    assert!(h > 3 * w, "z-up post is {w}×{h}");
    let (w, h) = silhouette_size(&y_up.join("view_000.png"));
    assert!(w > h, "y-up post is {w}×{h}");
}

#[test]
fn render_writes_depth_and_mask_that_agree_with_the_colour_view() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("mug");
    succeed(&[
        "render",
        "--category",
        "mug",
        "--instance",
        "2",
        "--views",
        "3",
        "--msaa",
        "1",
        "--depth",
        "--mask",
        "--out",
        out.to_str().unwrap(),
    ]);
    let poses: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("poses.json")).unwrap()).unwrap();
    let scale = poses["depth"]["metres_per_unit"].as_f64().unwrap();
    for (i, view) in poses["views"].as_array().unwrap().iter().enumerate() {
        let colour = image::open(out.join(format!("view_{i:03}.png")))
            .unwrap()
            .into_rgb8();
        let mask = image::open(out.join(format!("mask_{i:03}.png")))
            .unwrap()
            .into_luma8();
        let depth = image::open(out.join(format!("depth_{i:03}.png")))
            .unwrap()
            .into_luma16();
        let radius = view["radius"].as_f64().unwrap();
        let mut object = 0;
        for (x, y, p) in colour.enumerate_pixels() {
            let lit = p.0 != [0, 0, 0];
            let m = mask.get_pixel(x, y).0[0];
            let z = f64::from(depth.get_pixel(x, y).0[0]) * scale;
            // Without MSAA the silhouette is the colour view's lit pixels exactly, and the depth
            // is set exactly there, within the object's extent around the camera distance.
            assert_eq!(
                m == 255,
                lit,
                "view {i} pixel ({x}, {y}): mask {m}, colour {p:?}"
            );
            assert_eq!(z > 0.0, lit, "view {i} pixel ({x}, {y}): depth {z}");
            if lit {
                assert!(
                    (z - radius).abs() < 0.5,
                    "view {i}: depth {z} m at distance {radius}"
                );
                object += 1;
            }
        }
        assert!(object > 1000, "view {i}: {object} object pixels");
    }
    // A render without them removes the earlier depth and mask files.
    succeed(&[
        "render",
        "--category",
        "mug",
        "--views",
        "1",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!out.join("depth_000.png").exists() && !out.join("mask_001.png").exists());
}

#[test]
fn the_intrinsics_in_poses_json_predict_where_a_cube_lands_in_the_image() {
    let dir = tempfile::tempdir().unwrap();
    let mesh = dir.path().join("cube.obj");
    std::fs::write(&mesh, box_obj(1.0, 1.0, 1.0)).unwrap();
    let out = dir.path().join("cube");
    succeed(&[
        "render",
        "--mesh",
        mesh.to_str().unwrap(),
        "--azimuth",
        "0",
        "--elevation",
        "0",
        "--radius",
        "2",
        "--msaa",
        "1",
        "--out",
        out.to_str().unwrap(),
    ]);
    let poses: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("poses.json")).unwrap()).unwrap();
    let k = &poses["intrinsics"];
    let (fx, fy) = (k["fx"].as_f64().unwrap(), k["fy"].as_f64().unwrap());
    assert_eq!(k["matrix"][0][0].as_f64(), Some(fx));
    assert_eq!(k["matrix"][1][2].as_f64(), Some(60.0));
    assert_eq!(k["width"], 120);
    // Loaded meshes are normalised to a bounding-box diagonal of 1: a cube of side 1/√3. Seen
    // face on from 2 units, its silhouette is its front face, at depth 2 − side/2.
    let side = 1.0 / 3f64.sqrt();
    let depth = 2.0 - side / 2.0;
    let expected = (fx * side / depth, fy * side / depth);
    let (w, h) = silhouette_size(&out.join("view_000.png"));
    assert!(
        (f64::from(w) - expected.0).abs() <= 1.5 && (f64::from(h) - expected.1).abs() <= 1.5,
        "silhouette {w}×{h}, intrinsics predict {expected:?}"
    );
}

#[test]
fn render_a_shapenet_model_by_id() {
    let root = tempfile::tempdir().unwrap();
    let model = root.path().join("02946921/abc123/models");
    std::fs::create_dir_all(&model).unwrap();
    std::fs::write(
        model.join("model_normalized.obj"),
        "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n",
    )
    .unwrap();
    let root_arg = root.path().to_str().unwrap();
    let list = |category| ["list", "--shapenet", root_arg, "--category", category];
    let listed = succeed(&list("can"));
    assert_eq!(String::from_utf8_lossy(&listed.stdout), "abc123\n");
    let none = failure(&list("mug"));
    assert!(none.contains("cannot read"), "{none}");
    let out = root.path().join("out");
    let out_arg = out.to_str().unwrap();
    let render = |id| {
        [
            "render",
            "--shapenet",
            root_arg,
            "--category",
            "can",
            "--model-id",
            id,
            "--views",
            "2",
            "--out",
            out_arg,
        ]
    };
    succeed(&render("abc123"));
    assert!(out.join("view_001.png").exists());
    let err = failure(&render("nope"));
    assert!(err.contains("no ShapeNet model 'nope'"), "{err}");
}

#[test]
fn bad_input_exits_non_zero_with_one_line_that_says_what_was_wrong() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let out = out.to_str().unwrap();
    let garbage = dir.path().join("garbage.obj");
    std::fs::write(&garbage, [0xff, 0xfe, 0x00, 0x12, 0x80]).unwrap();
    let nan = dir.path().join("nan.obj");
    std::fs::write(&nan, "v 0 0 0\nv NaN 0 0\nv 0 1 0\nf 1 2 3\n").unwrap();
    let cases: [(&[&str], &str); 15] = [
        (
            &["render", "--category", "teapot", "--out", out],
            "unknown category 'teapot'",
        ),
        (
            &["render", "--mesh", "/nonexistent/mesh.obj", "--out", out],
            "cannot read /nonexistent/mesh.obj",
        ),
        (
            &["render", "--mesh", garbage.to_str().unwrap(), "--out", out],
            "garbage.obj",
        ),
        (
            &["render", "--mesh", nan.to_str().unwrap(), "--out", out],
            "non-finite",
        ),
        (
            &[
                "render",
                "--category",
                "can",
                "--azimuth",
                "0",
                "--elevation",
                "100",
                "--out",
                out,
            ],
            "elevation 100 is out of range",
        ),
        (
            &[
                "render",
                "--category",
                "can",
                "--azimuth",
                "nan",
                "--elevation",
                "0",
                "--out",
                out,
            ],
            "non-finite",
        ),
        (
            &["render", "--category", "can", "--views", "0", "--out", out],
            "--views must be from 1 to 1000000, got 0",
        ),
        (
            &["render", "--instance", "2", "--out", out],
            "--category is required",
        ),
        (
            &["bench", "render", "--category", "can", "--msaa", "3"],
            "expected 1 or 4",
        ),
        (
            &["bench", "render", "--batch", "100000"],
            "--batch 100000 is too large",
        ),
        (
            &[
                "render",
                "--mesh",
                nan.to_str().unwrap(),
                "--triangle-budget",
                "0",
                "--out",
                out,
            ],
            "--triangle-budget must be at least 1",
        ),
        (
            &["render", "--category", "vase", "--out", out],
            "expected one of mug, bottle, bowl, can",
        ),
        (
            &[
                "render",
                "--category",
                "can",
                "--model-id",
                "x",
                "--out",
                out,
            ],
            "required arguments were not provided",
        ),
        (
            &["render", "--category", "can", "--up", "z", "--out", out],
            "required arguments were not provided",
        ),
        (
            &[
                "render",
                "--category",
                "can",
                "--azimuth",
                "0",
                "--elevation",
                "0",
                "--radius",
                "20",
                "--out",
                out,
            ],
            "radius 20 is out of range",
        ),
    ];
    for (args, expected) in cases {
        let line = failure(args);
        assert!(line.contains(expected), "{args:?}: {line}");
    }
}

#[test]
fn what_users_type_gets_a_clear_message() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("views").display().to_string();
    // A negative radius is a value, refused by its range rather than taken for a flag.
    let err = failure(&[
        "render",
        "--category",
        "can",
        "--azimuth",
        "10",
        "--elevation",
        "-5",
        "--radius",
        "-1",
        "--out",
        &out,
    ]);
    assert!(
        err.contains("radius") && !err.contains("unexpected argument"),
        "{err}"
    );
    // An OS error is said once.
    let err = failure(&["train", "--config", "no/such.toml", "--model", "vae"]);
    assert_eq!(err.matches("No such file or directory").count(), 1, "{err}");
    // `info` on a path that is not there says so.
    let missing = dir.path().join("nothing-here").display().to_string();
    let err = failure(&["info", &missing]);
    assert!(err.contains("does not exist"), "{err}");
    // A models folder for the pipeline that is missing, or holds no models, names the folder.
    let empty = dir.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    for models in [dir.path().join("no-models"), empty] {
        let models = models.display().to_string();
        let err = failure(&["pipeline", "--out", &out, "--models", &models]);
        assert!(err.contains(&models), "{err}");
    }
}

#[test]
fn info_reads_a_checkpoint_file_as_well_as_its_folder() {
    let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/paper/can-vae");
    for path in [shipped.clone(), shipped.join("model.ckpt")] {
        let out = succeed(&["info", path.to_str().unwrap()]);
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(
            text.contains("model:      vae") && text.contains("category:   can"),
            "{text}"
        );
    }
}

/// `shapepose info run | head -1` ends as any Unix tool does when the reader of its output is
/// gone (by SIGPIPE), not with a panic about a failed print.
#[test]
fn a_closed_pipe_ends_a_printing_command_without_a_panic() {
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/paper/can-vae");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_shapepose"))
        .args(["info", shipped.to_str().unwrap()])
        .stdout(writer)
        .stderr(std::process::Stdio::piped())
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!stderr.contains("panicked"), "{stderr}");
    #[cfg(unix)]
    {
        use std::os::unix::process::ExitStatusExt;
        assert_eq!(out.status.signal(), Some(libc::SIGPIPE), "{stderr}");
    }
}

#[test]
fn pipeline_renders_trains_and_evaluates_end_to_end() {
    let dir = tempfile::tempdir().unwrap();
    let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("models");
    let out = succeed(&[
        "pipeline",
        "--out",
        dir.path().to_str().unwrap(),
        "--models",
        models.to_str().unwrap(),
        "--train-steps",
        "12",
    ]);
    // It trains the three models briefly, evaluates them and the shipped ones, and says where the
    // reports are.
    let stdout = String::from_utf8_lossy(&out.stdout);
    for report in ["report-trained", "report-shipped"] {
        let path = dir.path().join(report).join("report.md");
        assert!(
            stdout.contains(&format!("report: {}", path.display())),
            "{stdout}"
        );
        let results =
            std::fs::read_to_string(dir.path().join(report).join("results.json")).unwrap();
        let json: serde_json::Value = serde_json::from_str(&results).unwrap();
        assert_eq!(json["prediction"].as_array().unwrap().len(), 5, "{report}");
    }
    for model in ["vae", "gqn", "vaesp"] {
        let summary = dir.path().join(format!("runs/can-{model}/summary.json"));
        let json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(summary).unwrap()).unwrap();
        assert_eq!(json["step"], 12);
    }
    for category in ["bottle", "bowl", "can", "mug"] {
        let (w, h) = png_size(&dir.path().join(format!("{category}.png")));
        assert!(w >= 6 * 120 && h >= 4 * 120, "{category}: {w}×{h}");
    }
    let shipped: Vec<String> = std::fs::read_dir(&models)
        .map(|entries| {
            entries
                .filter_map(|e| e.ok())
                .filter(|e| e.path().join("model.ckpt").is_file())
                .map(|e| e.file_name().to_string_lossy().to_string())
                .collect()
        })
        .unwrap_or_default();
    for name in &shipped {
        let (w, h) = png_size(&dir.path().join(format!("{name}-recon.png")));
        assert_eq!((w, h), (8 * 122 + 2, 4 * 122 + 2), "{name}");
    }
}

#[test]
fn bench_render_prints_one_figure_per_batch_size() {
    let result = succeed(&["bench", "render", "--batch", "1,8", "--seconds", "0.2"]);
    let stdout = String::from_utf8_lossy(&result.stdout);
    assert!(
        stdout.lines().next().unwrap().starts_with("adapter: "),
        "{stdout}"
    );
    let figures: Vec<&str> = stdout.lines().filter(|l| l.contains("views/s")).collect();
    assert_eq!(figures.len(), 2, "{stdout}");
    assert!(figures[1].contains("batch    8"), "{stdout}");

    // A mesh from disk, simplified to the budget asked for: a 20,000-triangle grid to about 500.
    let dir = tempfile::tempdir().unwrap();
    let n = 100;
    let mut grid = String::new();
    for j in 0..=n {
        for i in 0..=n {
            let (u, v) = (i as f32 / n as f32, j as f32 / n as f32);
            grid += &format!("v {u} {v} {}\n", 0.1 * (6.0 * u).sin() * (5.0 * v).cos());
        }
    }
    for j in 0..n {
        for i in 0..n {
            let at = |i: u32, j: u32| j * (n + 1) + i + 1;
            let (a, b, c, d) = (at(i, j), at(i + 1, j), at(i + 1, j + 1), at(i, j + 1));
            grid += &format!("f {a} {b} {c} {d}\n");
        }
    }
    let path = dir.path().join("grid.obj");
    std::fs::write(&path, grid).unwrap();
    let path = path.to_str().unwrap();
    let result = succeed(&[
        "bench",
        "render",
        "--mesh",
        path,
        "--up",
        "z",
        "--triangle-budget",
        "500",
        "--batch",
        "4",
        "--seconds",
        "0.1",
    ]);
    let stdout = String::from_utf8_lossy(&result.stdout);
    let figure = stdout.lines().find(|l| l.contains("views/s")).unwrap();
    assert!(figure.contains(path), "{stdout}");
    let triangles: usize = figure
        .split('(')
        .nth(1)
        .and_then(|t| t.split_whitespace().next())
        .and_then(|t| t.parse().ok())
        .unwrap_or_else(|| panic!("no triangle count in {figure}"));
    assert!((250..=1000).contains(&triangles), "{figure}");

    // The same grid simplified against unsimplified: the acceptance figures of simplification.
    let result = succeed(&[
        "bench",
        "simplify",
        "--mesh",
        path,
        "--up",
        "z",
        "--triangle-budget",
        "2000",
        "--views",
        "3",
    ]);
    let line = String::from_utf8_lossy(&result.stdout).to_string();
    assert!(
        line.contains("20000 ->") && line.contains("SSIM mean") && line.contains("keeps its look"),
        "{line}"
    );
}
