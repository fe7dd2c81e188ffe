//! Regions of interest from the inspector's marks (issue 18), with both
//! nodes as processes: the synthetic inspector clicks on the first step's
//! captures of the simulated cell, the marks are committed to the store and
//! the recording, lifted into `base_link` and projected into every view, and
//! the session scores in those masks; and the UR backend against `sim-arm`
//! with no ROI from any scene file, marked from a marks file a person (here
//! the test, from the cell it knows) wrote.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use startup::TomlConfig;
use tests::{bin, demo_command, serve_control, tempdir, unique_prefix, Proc};

/// The small session with the inspector's ROI (`roi.images` of its 4-capture segments).
/// `marks_file`: the inspector's marks from a file instead of a synthetic inspector.
fn operator_config(dir: &Path, marks_file: Option<&Path>) -> PathBuf {
    let mut config = tests::small_learner(4);
    config.roi.source = learner_node::roi::RoiSource::Operator;
    config.roi.images = 4;
    config.roi.marks_file = marks_file.map(Path::to_path_buf);
    tests::write_config(&dir.join("learner.toml"), &config)
}

/// A control node whose camera is big enough to see the damage (160×120).
fn control_config() -> tests::ControlConfig {
    let mut config = tests::small_control(0.0);
    (config.camera.width, config.camera.height) = (160, 120);
    config
}

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn the_synthetic_inspector_marks_the_first_step_and_every_view_gets_its_roi() {
    let dir = tempdir("roi-operator");
    let session = dir.join("s");
    let (status, out) = Proc::spawn(demo_command(
        &session,
        &operator_config(&dir, None),
        &tests::write_config(&dir.join("control.toml"), &control_config()),
    ))
    .finish(Duration::from_secs(300));
    assert!(status.success(), "{out}");
    assert!(out.contains("ROI from 4 marked images"), "{out}");
    // The marks are in the store, the synthetic inspector's, one to three clicks a region.
    let store = learner_node::store::Store::open(&session.join("preferences.sqlite")).unwrap();
    let marks = store.marks().unwrap();
    assert_eq!(marks.len(), 4, "{marks:?}");
    assert!(marks.iter().all(|m| m.operator == "synthetic"));
    assert!(marks.iter().any(|m| m.clicks.iter().any(|c| c.positive)));
    // …and in the recording: a mono8 mask per marked image, and its clicks.
    let rec = learner_node::record::read(&session.join("session.mcap")).unwrap();
    let on = |topic: &str| {
        rec.messages
            .iter()
            .filter(|m| m.channel.topic == topic)
            .collect::<Vec<_>>()
    };
    let masks = on(learner_node::record::ROI_MARKS_TOPIC);
    assert_eq!(masks.len(), 4);
    assert!(masks.iter().all(|m| m
        .channel
        .schema
        .as_ref()
        .is_some_and(|s| s.name == "sensor_msgs/msg/Image")));
    let clicks = on(learner_node::record::ROI_CLICKS_TOPIC);
    assert_eq!(clicks.len(), 4);
    let first: serde_json::Value = serde_json::from_slice(&clicks[0].data).unwrap();
    assert!(
        first["clicks"].as_array().is_some_and(|c| !c.is_empty()),
        "{first}"
    );
    // Every capture has a projected mask, and they agree with the scene's
    // ground truth far better than chance (at 160×120; the bench measures 320×240).
    let description = json(&session.join("description.json"));
    let views = description["candidates"].as_array().unwrap().len()
        + description["evaluation"].as_array().unwrap().len();
    let projected = std::fs::read_dir(session.join("roi/masks"))
        .unwrap()
        .count();
    assert_eq!(projected, views);
    let report = tests::report(&session);
    let roi = report
        .roi
        .as_ref()
        .expect("the report names the ROI's source");
    assert_eq!(roi.source, "operator", "{roi:?}");
    assert_eq!(roi.marked_images, 4);
    let iou = roi
        .candidates_iou
        .expect("the camera's masks to compare with")[0];
    assert!(iou > 0.25, "projected masks' IoU {iou}");
    // The session scored in those masks: every policy has an ROI PSNR.
    for (name, p) in &report.policies {
        assert!(p.roi_psnr.is_some(), "{name}: {p:?}");
    }
    let md = std::fs::read_to_string(session.join("report.md")).unwrap();
    assert!(md.contains("marked by the inspector (synthetic)"), "{md}");
    // A replay of the recording takes the recorded marks and makes the same ROI.
    let out_dir = dir.join("replayed");
    let out = Command::new(bin("learner-node"))
        .arg("replay")
        .arg(session.join("session.mcap"))
        .arg("--out")
        .arg(&out_dir)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let replayed = learner_node::store::Store::open(&out_dir.join("preferences.sqlite"))
        .unwrap()
        .marks()
        .unwrap();
    let clicks = |m: &[learner_node::store::StoredMark]| {
        m.iter()
            .map(|m| (m.viewpoint, m.clicks.clone()))
            .collect::<Vec<_>>()
    };
    assert_eq!(clicks(&replayed), clicks(&marks));
    assert_eq!(
        std::fs::read(out_dir.join("roi/roi.json")).unwrap(),
        std::fs::read(session.join("roi/roi.json")).unwrap(),
        "the replay's ROI set differs from the session's"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// Marks for every candidate of the cell of `control` (the test knows the
/// cell as an inspector looking at the images would): the synthetic
/// inspector's clicks on its ground truth, written as `roi.marks_file`.
fn marks_for_every_candidate(control: &Path, out: &Path) {
    use control_node::viewpoints::ViewpointSet;
    let cfg = control_node::config::Config::load(Some(control)).unwrap();
    let scene = control_node::rig::scene(&cfg).unwrap();
    let robot = control_node::rig::robot(&cfg, &scene).unwrap();
    let set = ViewpointSet::build(&robot, &scene, &cfg.viewpoints).unwrap();
    let k = control_node::rig::intrinsics(&cfg);
    let (w, h) = (k.width as usize, k.height as usize);
    let seg = learner_node::roi::segment::ClickSegmenter::default();
    let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(9);
    let mut all = vec![];
    // Candidate ids are their indices (evaluation viewpoints count from 10000).
    for (id, c) in set.candidates.iter().enumerate() {
        let (mut rgb, mut mask) = (vec![0u8; w * h * 3], vec![0u8; w * h]);
        control_node::camera::render(
            &scene,
            &k,
            &c.world_from_camera,
            &Default::default(),
            1,
            &mut rgb,
            Some(&mut mask),
        );
        let m =
            learner_node::roi::marker::mark(&seg, &rgb, &mask, w, h, &Default::default(), &mut rng)
                .unwrap();
        all.push(serde_json::json!({"viewpoint": id, "clicks": m.clicks}));
    }
    std::fs::write(out, serde_json::to_string(&all).unwrap()).unwrap();
}

#[test]
fn the_ur_backend_runs_a_session_with_the_inspectors_roi_and_no_scene_masks() {
    let dir = tempdir("roi-ur");
    let domain = 170 + (std::process::id() % 25) as u16;
    // The camera sends no ROI mask: nothing about the damage comes from a scene file.
    let mut control = control_config();
    control.camera.roi_mask = false;
    control.arm.backend = control_node::config::Backend::Ur;
    control.arm.sim_time_scale = 0.2;
    control.ros2.domain_id = Some(domain);
    control.ros2.interfaces = vec!["127.0.0.1".parse().unwrap()];
    control.ur.connect_timeout_s = 20.0;
    let cfg = tests::write_config(&dir.join("control.toml"), &control);
    let marks = dir.join("marks.json");
    marks_for_every_candidate(&cfg, &marks);
    let mut sim = Command::new(bin("sim-arm"));
    sim.arg("--config").arg(&cfg);
    let mut sim = Proc::spawn(sim);
    sim.wait_for_line("sim-arm ready", Duration::from_secs(30));
    let prefix = unique_prefix("roi-ur");
    let control = serve_control(&prefix, &cfg);
    let session = dir.join("s");
    let learner = tests::session_command(&prefix, &session, operator_config(&dir, Some(&marks)));
    let (status, out) = Proc::spawn(learner).finish(Duration::from_secs(300));
    assert!(status.success(), "{out}");
    // No capture came with a mask, every one has the inspector's.
    let caps = std::fs::read_dir(session.join("captures")).unwrap();
    let names: Vec<String> = caps
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert!(names.iter().all(|n| !n.ends_with("-roi.png")), "{names:?}");
    let store = learner_node::store::Store::open(&session.join("preferences.sqlite")).unwrap();
    let marks = store.marks().unwrap();
    assert_eq!(marks.len(), 4, "{marks:?}");
    assert!(marks.iter().all(|m| m.operator == "file"));
    let report = tests::report(&session);
    let roi = report
        .roi
        .as_ref()
        .expect("the report names the ROI's source");
    assert_eq!(roi.operator, "file", "{roi:?}");
    assert!(roi.candidates_iou.is_none(), "no truth to compare with");
    let masked = std::fs::read_dir(session.join("roi/masks"))
        .unwrap()
        .count();
    assert!(masked >= 12, "{masked} projected masks");
    let rlhf = tests::policy(&report, "rlhf");
    assert!(rlhf.roi_psnr.is_some(), "{rlhf:?}");
    control.signal(libc::SIGINT);
    let _ = control.finish(Duration::from_secs(10));
    sim.signal(libc::SIGINT);
    let _ = sim.finish(Duration::from_secs(10));
    let _ = std::fs::remove_dir_all(&dir);
}
