//! The external reconstruction backend end to end with a stand-in trainer
//! that renders from the exported files alone: paths, poses and axis
//! conventions are right exactly when its renders match the ground truth.

use std::path::PathBuf;

use learner_node::metrics::psnr;
use learner_node::recon::external::{
    export_dataset, import_poses, ExternalConfig, ExternalReconstructor,
};
use learner_node::recon::{JobControl, ReconError, Reconstructor, View};
use nalgebra::{Isometry3, Point3};
use protocol::CameraIntrinsics;
use tests::bin;

const K: CameraIntrinsics = CameraIntrinsics {
    width: 64,
    height: 48,
    fx: 60.0,
    fy: 60.0,
    cx: 32.0,
    cy: 24.0,
};

/// A camera at `eye` looking at the origin (the project's own `look_at`).
fn look(eye: Point3<f64>) -> Isometry3<f64> {
    geometry::look_at(eye, Point3::origin())
}

/// A checkerboard with a distinct corner mark on the plane z = 0, seen from `pose`.
fn truth(pose: &Isometry3<f64>) -> Vec<u8> {
    let mut img = vec![0u8; 64 * 48 * 3];
    for v in 0..48 {
        for u in 0..64 {
            let (o, d) = K.ray(pose, u as f64 + 0.5, v as f64 + 0.5);
            let p = o + d * (-o.z / d.z);
            let on = ((p.x / 0.05).floor() as i64 + (p.y / 0.05).floor() as i64).rem_euclid(2) == 0;
            let c = if p.x > 0.03 && p.y > 0.03 {
                [40, 200, 40]
            } else if on {
                [220, 60, 60]
            } else {
                [50, 50, 210]
            };
            img[(v * 64 + u) * 3..(v * 64 + u) * 3 + 3].copy_from_slice(&c);
        }
    }
    img
}

/// Nearest-pixel reprojection of a hard-edged checker is judged by the share
/// of drawn pixels that land on the right colour (not by PSNR: edges dominate
/// it): (that share, the share of the view drawn at all).
fn agree(a: &[u8], b: &[u8]) -> (f64, f64) {
    let px: Vec<(&[u8], &[u8])> = a
        .chunks(3)
        .zip(b.chunks(3))
        .filter(|(x, _)| *x != [0, 0, 0])
        .collect();
    let ok = px
        .iter()
        .filter(|(x, y)| {
            x.iter()
                .zip(y.iter())
                .all(|(p, q)| (*p as i32 - *q as i32).abs() < 30)
        })
        .count();
    (
        ok as f64 / px.len().max(1) as f64,
        px.len() as f64 / (a.len() / 3) as f64,
    )
}

fn views() -> Vec<View> {
    (0..5)
        .map(|i| {
            let a = i as f64 * 1.2;
            let pose = look(Point3::new(0.2 * a.cos(), 0.2 * a.sin(), 0.25));
            View {
                rgb: truth(&pose),
                mask: Some(vec![255; 64 * 48]),
                world_from_camera: pose,
                intrinsics: K,
            }
        })
        .collect()
}

fn work(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("prefview-external-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

/// A command line of the stand-in trainer.
fn standin(args: &[&str]) -> Vec<String> {
    std::iter::once(bin("recon-standin").display().to_string())
        .chain(args.iter().map(|a| a.to_string()))
        .collect()
}

fn backend(dir: &std::path::Path, train_extra: &[&str]) -> ExternalReconstructor {
    let mut train = standin(&["train", "--data", "{data}", "--work", "{work}"]);
    train.extend(train_extra.iter().map(|x| x.to_string()));
    ExternalReconstructor {
        config: ExternalConfig {
            name: "standin".into(),
            train,
            render: standin(&[
                "render",
                "--work",
                "{work}",
                "--poses",
                "{poses}",
                "--renders",
                "{renders}",
                "--plane-z",
                "0",
            ]),
            work_dir: dir.to_path_buf(),
            timeout_s: 30.0,
        },
    }
}

#[test]
fn export_then_import_gives_back_identical_poses() {
    let dir = work("roundtrip");
    let v = views();
    let t = export_dataset(&v, &dir).unwrap();
    assert_eq!(
        (t.fl_x, t.fl_y, t.cx, t.cy, t.w, t.h),
        (60.0, 60.0, 32.0, 24.0, 64, 48)
    );
    let back = import_poses(&dir.join("transforms.json")).unwrap();
    for (a, b) in v.iter().zip(&back) {
        assert!((a.world_from_camera.translation.vector - b.translation.vector).norm() < 1e-12);
        assert!(a.world_from_camera.rotation.angle_to(&b.rotation) < 1e-9);
    }
    for f in [
        "colmap/cameras.txt",
        "colmap/images.txt",
        "images/frame_0000.png",
        "masks/frame_0004.png",
    ] {
        assert!(dir.join(f).exists(), "{f} missing");
    }
    let images = std::fs::read_to_string(dir.join("colmap/images.txt")).unwrap();
    assert_eq!(
        images
            .lines()
            .filter(|l| !l.starts_with('#') && !l.is_empty())
            .count(),
        5
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn renders_of_the_external_tool_come_back_at_the_requested_poses() {
    let dir = work("render");
    let model = backend(&dir, &[])
        .fit(&views(), &JobControl::default())
        .unwrap();
    let held_out = look(Point3::new(0.15, -0.12, 0.28));
    let r = model.render(&held_out, &K);
    let (share, covered) = agree(&r.rgb, &truth(&held_out));
    assert!(
        covered > 0.7,
        "only {covered:.2} of the held-out view was rendered"
    );
    assert!(
        share > 0.85,
        "only {share:.2} of the stand-in's pixels match the ground truth: a convention is off"
    );
    // A different pose gives a different, also correct picture: the pose was really used.
    let other = look(Point3::new(-0.2, 0.05, 0.22));
    let r2 = model.render(&other, &K);
    assert!(agree(&r2.rgb, &truth(&other)).0 > 0.85);
    assert!(agree(&r2.rgb, &truth(&held_out)).0 < share - 0.2);
    assert!(
        psnr(&r.rgb, &truth(&held_out), None).unwrap()
            > psnr(&r2.rgb, &truth(&held_out), None).unwrap()
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn an_export_without_the_opengl_axis_flip_gives_renders_that_miss() {
    // The standing mutation: the same exchange, with every pose read as an
    // exporter without the OpenCV -> OpenGL flip would have written it. The
    // render check above must tell: most pixels land on the wrong colour.
    let dir = work("unflip");
    let model = backend(&dir, &["--unflip"])
        .fit(&views(), &JobControl::default())
        .unwrap();
    let held_out = look(Point3::new(0.15, -0.12, 0.28));
    let r = model.render(&held_out, &K);
    let (share, covered) = agree(&r.rgb, &truth(&held_out));
    eprintln!("without the flip: {covered:.2} of the view drawn, {share:.2} of it right");
    assert!(
        covered <= 0.7 || share <= 0.85,
        "without the flip {covered:.2} of the view is drawn and {share:.2} of it right: the render check cannot see the flip"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// The views of [`views`] with a region of interest: a box around the image
/// centre, as the scene's masks are.
fn views_with_roi() -> Vec<View> {
    views()
        .into_iter()
        .map(|mut v| {
            let mut m = vec![0u8; 64 * 48];
            for y in 16..32 {
                m[y * 64 + 20..y * 64 + 44].fill(255);
            }
            v.mask = Some(m);
            v
        })
        .collect()
}

/// Found by running nerfstudio: the ROI masks went out as `mask_path`, which
/// nerfstudio reads as the pixels to train on, so it fitted the ROI alone and
/// rendered the rest as whatever its field held. The stand-in reads
/// `mask_path` as nerfstudio does.
#[test]
fn roi_masks_do_not_become_the_trainers_training_masks() {
    let dir = work("roi");
    let model = backend(&dir, &[])
        .fit_external(&views_with_roi(), &JobControl::default())
        .unwrap();
    let held_out = look(Point3::new(0.15, -0.12, 0.28));
    let r = &model.render_many(&[held_out], &K).unwrap()[0];
    let (share, covered) = agree(r, &truth(&held_out));
    assert!(
        covered > 0.7 && share > 0.85,
        "with ROI masks only {covered:.2} of the held-out view was rendered ({share:.2} of it right): the trainer was told to learn the ROI alone"
    );
    let t: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(
            dir.read_dir()
                .unwrap()
                .next()
                .unwrap()
                .unwrap()
                .path()
                .join("data/transforms.json"),
        )
        .unwrap(),
    )
    .unwrap();
    let f = &t["frames"][0];
    assert!(f.get("mask_path").is_none(), "{f}");
    assert_eq!(f["roi_mask_path"], "masks/frame_0000.png", "{f}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// `camera_path.json` as `ns-render camera-path` reads it (the stand-in's
/// `render-camera-path`): the same pictures as from `render_poses.json`.
#[test]
fn the_camera_path_renders_where_ns_render_puts_it() {
    let dir = work("camera-path");
    let mut b = backend(&dir, &[]);
    b.config.render = standin(&[
        "render-camera-path",
        "--work",
        "{work}",
        "--camera-path",
        "{camera_path}",
        "--renders",
        "{renders}",
        "--plane-z",
        "0",
    ]);
    let model = b.fit_external(&views(), &JobControl::default()).unwrap();
    let poses = [
        look(Point3::new(0.15, -0.12, 0.28)),
        look(Point3::new(-0.2, 0.05, 0.22)),
    ];
    let renders = model.render_many(&poses, &K).unwrap();
    for (p, r) in poses.iter().zip(&renders) {
        let (share, covered) = agree(r, &truth(p));
        assert!(
            covered > 0.7 && share > 0.85,
            "through camera_path.json {covered:.2} of the view was rendered, {share:.2} of it right"
        );
    }
    // In order: the second render is of the second pose, not the first.
    assert!(
        agree(&renders[1], &truth(&poses[0])).0 < agree(&renders[1], &truth(&poses[1])).0 - 0.2
    );

    // ns-render's default format is JPEG: the error says how to ask for PNG.
    b.config.render.push("--jpeg".into());
    let model = b.fit_external(&views(), &JobControl::default()).unwrap();
    let err = model.render_many(&poses, &K).unwrap_err().to_string();
    assert!(
        err.contains("2 JPEGs") && err.contains("--image-format png"),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn failing_external_command_reports_its_stderr() {
    let dir = work("fail");
    let err = backend(&dir, &["--fail"])
        .fit(&views(), &JobControl::default())
        .err()
        .expect("a failing trainer succeeded");
    match err {
        ReconError::External { reason, stderr } => {
            assert!(
                reason.contains("train command") && reason.contains("failed"),
                "{reason}"
            );
            assert!(stderr.contains("CUDA out of memory"), "{stderr}");
        }
        other => panic!("expected External, got {other}"),
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn hanging_external_command_times_out() {
    let dir = work("hang");
    let b = ExternalReconstructor {
        config: ExternalConfig {
            name: "hang".into(),
            train: standin(&["hang"]),
            render: standin(&["hang"]),
            work_dir: dir.clone(),
            timeout_s: 0.5,
        },
    };
    let t = std::time::Instant::now();
    let err = b
        .fit(&views(), &JobControl::default())
        .err()
        .unwrap()
        .to_string();
    assert!(
        err.contains("timed out") && t.elapsed() < std::time::Duration::from_secs(5),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// Issue 16, defect 8: every render of the operator page left a `request-<time>`
/// folder behind in the model's work folder, filling the disk over a session.
#[test]
fn renders_leave_no_request_folder_behind_even_when_concurrent() {
    let dir = work("cleanup");
    let model = std::sync::Arc::new(
        backend(&dir, &[])
            .fit(&views(), &JobControl::default())
            .unwrap(),
    );
    let threads: Vec<_> = (0..4)
        .map(|i| {
            let model = model.clone();
            std::thread::spawn(move || {
                let pose = look(Point3::new(0.15, -0.12 + 0.02 * i as f64, 0.28));
                model.render(&pose, &K)
            })
        })
        .collect();
    for t in threads {
        let r = t.join().unwrap();
        // Each render came back whole (no two calls shared a folder).
        assert!(
            r.opacity.iter().all(|o| *o == 1.0),
            "a concurrent render failed"
        );
    }
    let mut left = vec![];
    let mut todo = vec![dir.clone()];
    while let Some(d) = todo.pop() {
        for e in std::fs::read_dir(&d).unwrap().flatten() {
            if e.path().is_dir() {
                if e.file_name().to_string_lossy().starts_with("request-") {
                    left.push(e.path());
                }
                todo.push(e.path());
            }
        }
    }
    assert!(left.is_empty(), "render folders left behind: {left:?}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// The Gaussian backend's model file, read by PyPI plyfile: the reference
/// 3DGS layout, and the values the Rust writer meant.
#[test]
fn gaussian_models_are_standard_3dgs_ply_files() {
    use learner_node::recon::gaussians::{ply, GaussianConfig, GaussianReconstructor};
    let views: Vec<View> = [
        Point3::new(0.25, 0.0, 0.3),
        Point3::new(0.0, 0.25, 0.3),
        Point3::new(-0.2, -0.1, 0.35),
    ]
    .iter()
    .map(|&eye| {
        let pose = look(eye);
        View {
            rgb: truth(&pose),
            mask: None,
            world_from_camera: pose,
            intrinsics: K,
        }
    })
    .collect();
    let backend = GaussianReconstructor {
        config: GaussianConfig {
            iterations: 40,
            densify_from: 20,
            densify_every: 20,
            ..Default::default()
        },
    };
    let model = backend.fit(&views, &JobControl::default()).unwrap();
    let dir = std::env::temp_dir().join(format!("prefview-ply-check-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("model.ply");
    model.save(&path).unwrap();
    let (fitted, _) = ply::read(&path).unwrap();
    assert!(fitted.len() > 100, "{} Gaussians", fitted.len());
    // Known rows, each value telling its Gaussian and parameter apart, as the
    // writer means them: x y z, normals (zero), f_dc, f_rest channel-major,
    // opacity logit, log-scales, rotation w x y z.
    let known: Vec<[f32; 23]> = (0..7)
        .map(|i| std::array::from_fn(|p| i as f32 * 100.0 + p as f32 + 0.25))
        .collect();
    let known_path = dir.join("known.ply");
    ply::write(&known_path, &known, [0.5; 3]).unwrap();
    let names = ply::property_names();
    let rows: Vec<serde_json::Map<String, serde_json::Value>> = known
        .iter()
        .map(|g| {
            let mut values = vec![g[0], g[1], g[2], 0.0, 0.0, 0.0];
            values.extend((0..3).map(|c| g[11 + c]));
            for c in 0..3 {
                values.extend((1..4).map(|k| g[11 + 3 * k + c]));
            }
            values.push(g[10]);
            values.extend(&g[3..10]);
            names
                .iter()
                .cloned()
                .zip(values.into_iter().map(|v| serde_json::json!(v)))
                .collect()
        })
        .collect();
    for (file, count, rows) in [
        (&path, fitted.len(), vec![]),
        (&known_path, known.len(), rows),
    ] {
        let expected = dir.join("expected.json");
        std::fs::write(
            &expected,
            serde_json::json!({"count": count, "rows": rows}).to_string(),
        )
        .unwrap();
        let py = tests::python_check("check_ply.py", &[file.as_os_str(), expected.as_os_str()]);
        assert_eq!(py["count"], count, "{py}");
    }
    // And the Rust reader gives back exactly what was written.
    assert_eq!(ply::read(&known_path).unwrap(), (known, Some([0.5; 3])));
    let _ = std::fs::remove_dir_all(&dir);
}

/// The trainer configs shipped in `deploy/recon/` load as learner configs and
/// keep what running nerfstudio showed it needs: poses left where they are,
/// every capture trained on, and PNG renders.
#[test]
fn shipped_trainer_configs_load_and_keep_what_nerfstudio_needs() {
    use startup::TomlConfig;
    let dir = tests::docker::repo().join("deploy/recon");
    let mut seen = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_none_or(|e| e != "toml") {
            continue;
        }
        seen += 1;
        let cfg = learner_node::config::Config::load(Some(&path)).unwrap();
        assert_eq!(
            cfg.recon.backend,
            learner_node::config::Backend::External,
            "{}",
            path.display()
        );
        let ext = cfg.recon.external.expect("[recon.external]");
        if ext.train.first().is_some_and(|p| p == "ns-train") {
            let train = ext.train.join(" ");
            let flag = "nerfstudio-data --orientation-method none --center-method none --auto-scale-poses False --eval-mode all";
            assert!(
                train.contains(flag),
                "{}: {flag} missing from {train}",
                path.display()
            );
            let render = ext.render.join(" ");
            assert!(
                render.contains("--image-format png"),
                "{}: {render}",
                path.display()
            );
        }
    }
    assert_eq!(seen, 3, "nerfacto-cpu, splatfacto and instant-ngp");
}
