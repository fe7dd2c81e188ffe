//! Both nodes as real processes, started the way a user starts them.

use std::process::Command;
use std::time::{Duration, Instant};

use tests::{bin, unique_prefix, Proc};

fn tempdir(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!(
        "prefview-{name}-{}-{}",
        std::process::id(),
        unique_prefix("d").rsplit('-').next().unwrap()
    ));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn small_learner_config(dir: &std::path::Path, trajectories: u32) -> std::path::PathBuf {
    let p = dir.join("learner.toml");
    std::fs::write(&p, format!("[session]\ntrajectories = {trajectories}\nsteps = 5\nseed = 3\n\n[link]\nconnect_timeout_s = 20\n")).unwrap();
    p
}

#[test]
fn demo_runs_a_session_and_writes_its_directory() {
    let dir = tempdir("demo");
    let session = dir.join("session");
    let mut cmd = Command::new(bin("learner-node"));
    cmd.args(["demo", "--session-dir"])
        .arg(&session)
        .arg("--config")
        .arg(small_learner_config(&dir, 2));
    cmd.arg("--control-bin").arg(bin("control-node"));
    let (status, out) = Proc::spawn(cmd).finish(Duration::from_secs(120));
    assert!(status.success(), "demo failed:\n{out}");
    assert!(out.contains("trajectory 1: 5 viewpoints"), "{out}");
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(session.join("summary.json")).unwrap())
            .unwrap();
    assert_eq!(summary["completed"], true);
    let evals = summary["evaluation_viewpoints"].as_u64().unwrap();
    assert_eq!(summary["captures"].as_u64().unwrap(), 2 * 5 + evals);
    for t in summary["trajectories"].as_array().unwrap() {
        assert!(t["path_length_m"].as_f64().unwrap() > 0.05, "{t}");
    }
    let records = std::fs::read_to_string(session.join("captures.jsonl")).unwrap();
    assert_eq!(records.lines().count() as u64, 2 * 5 + evals);
    for line in records.lines() {
        let r: serde_json::Value = serde_json::from_str(line).unwrap();
        let png = session.join(r["image"].as_str().unwrap());
        let bytes = std::fs::read(&png).unwrap();
        assert_eq!(&bytes[1..4], b"PNG", "{}", png.display());
    }
    let d: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(session.join("description.json")).unwrap())
            .unwrap();
    assert_eq!(d["joints"][0]["name"], "shoulder_pan_joint");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn learner_and_control_node_started_separately_meet_on_a_prefix() {
    let dir = tempdir("separate");
    let prefix = unique_prefix("separate");
    let mut control = Command::new(bin("control-node"));
    control.args(["serve", "--prefix", &prefix]);
    let mut control = Proc::spawn(control);
    control.wait_for_line("control-node serving", Duration::from_secs(20));
    let mut learner = Command::new(bin("learner-node"));
    learner
        .args(["session", "--prefix", &prefix, "--session-dir"])
        .arg(dir.join("s"))
        .arg("--config")
        .arg(small_learner_config(&dir, 1));
    let (status, out) = Proc::spawn(learner).finish(Duration::from_secs(60));
    assert!(status.success(), "{out}");
    assert!(out.contains("trajectory 0: 5 viewpoints"), "{out}");
    // The control node keeps serving the next learner.
    control.signal(libc::SIGINT);
    let (status, out) = control.finish(Duration::from_secs(10));
    assert!(
        status.success(),
        "control node did not stop cleanly on SIGINT:\n{out}"
    );
    assert!(out.contains("control-node stopped"), "{out}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn second_control_node_on_the_same_prefix_is_refused() {
    let prefix = unique_prefix("second");
    let mut first = Command::new(bin("control-node"));
    first.args(["serve", "--prefix", &prefix]);
    let mut first = Proc::spawn(first);
    first.wait_for_line("control-node serving", Duration::from_secs(20));
    let mut second = Command::new(bin("control-node"));
    second.args(["serve", "--prefix", &prefix]);
    let (status, out) = Proc::spawn(second).finish(Duration::from_secs(20));
    assert!(!status.success());
    assert!(
        out.contains("another control node is already serving prefix") && out.contains(&prefix),
        "{out}"
    );
}

#[test]
fn learner_without_control_node_gives_up_with_a_clear_message() {
    let dir = tempdir("alone");
    let cfg = dir.join("l.toml");
    std::fs::write(&cfg, "[link]\nconnect_timeout_s = 1.0\n").unwrap();
    let prefix = unique_prefix("alone");
    let mut learner = Command::new(bin("learner-node"));
    learner
        .args(["session", "--prefix", &prefix, "--session-dir"])
        .arg(dir.join("s"))
        .arg("--config")
        .arg(&cfg);
    let t = Instant::now();
    let (status, out) = Proc::spawn(learner).finish(Duration::from_secs(30));
    assert!(!status.success());
    assert!(
        t.elapsed() < Duration::from_secs(15),
        "took {:?}",
        t.elapsed()
    );
    assert!(out.contains("waiting for a control node"), "{out}");
    assert!(
        out.contains("timed out after 1000 ms") && out.contains("control-node serve"),
        "{out}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn config_with_unknown_key_names_key_and_file() {
    let dir = tempdir("badcfg");
    let cfg = dir.join("control.toml");
    std::fs::write(&cfg, "[camera]\nwidht = 320\n").unwrap();
    let mut c = Command::new(bin("control-node"));
    c.args(["config", "show", "--config"]).arg(&cfg);
    let (status, out) = Proc::spawn(c).finish(Duration::from_secs(10));
    assert!(!status.success());
    assert!(
        out.contains("widht") && out.contains("control.toml"),
        "{out}"
    );

    std::fs::write(&cfg, "[session]\nsteps = 0\n").unwrap();
    let mut l = Command::new(bin("learner-node"));
    l.args(["config", "show", "--config"]).arg(&cfg);
    let (status, out) = Proc::spawn(l).finish(Duration::from_secs(10));
    assert!(!status.success());
    assert!(
        out.contains("session.steps") && out.contains("control.toml"),
        "{out}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn config_show_prints_effective_defaults() {
    let (status, out) = Proc::spawn({
        let mut c = Command::new(bin("control-node"));
        c.args(["config", "show"]);
        c
    })
    .finish(Duration::from_secs(10));
    assert!(status.success(), "{out}");
    assert!(
        out.contains("[viewpoints]") && out.contains("prefix = \"prefview/default\""),
        "{out}"
    );
}

fn slow_control_config(dir: &std::path::Path) -> std::path::PathBuf {
    let p = dir.join("control.toml");
    // Real-time motion, so the session is mid-flight when we interfere.
    std::fs::write(&p, "[arm]\nsim_time_scale = 1.0\n").unwrap();
    p
}

#[test]
fn ctrl_c_stops_demo_and_control_node_cleanly() {
    let dir = tempdir("ctrlc");
    let session = dir.join("s");
    let mut cmd = Command::new(bin("learner-node"));
    cmd.args(["demo", "--session-dir"])
        .arg(&session)
        .arg("--config")
        .arg(small_learner_config(&dir, 4));
    cmd.arg("--control-config")
        .arg(slow_control_config(&dir))
        .arg("--control-bin")
        .arg(bin("control-node"));
    let mut demo = Proc::spawn(cmd);
    demo.wait_for_line("control-node serving", Duration::from_secs(30));
    std::thread::sleep(Duration::from_millis(1500));
    demo.signal(libc::SIGINT);
    let t = Instant::now();
    let (status, out) = demo.finish(Duration::from_secs(20));
    assert_eq!(status.code(), Some(130), "{out}");
    assert!(t.elapsed() < Duration::from_secs(10));
    assert!(
        out.contains("control-node stopped"),
        "the control node was not stopped cleanly:\n{out}"
    );
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(session.join("summary.json")).unwrap())
            .unwrap();
    assert_eq!(summary["completed"], false);
    assert!(summary["captures"].as_u64().unwrap() >= 1);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn crash_of_the_control_node_is_reported_not_hung() {
    let dir = tempdir("crash");
    let mut cmd = Command::new(bin("learner-node"));
    cmd.args(["demo", "--session-dir"])
        .arg(dir.join("s"))
        .arg("--config")
        .arg(small_learner_config(&dir, 4));
    cmd.arg("--control-config")
        .arg(slow_control_config(&dir))
        .arg("--control-bin")
        .arg(bin("control-node"));
    let mut demo = Proc::spawn(cmd);
    demo.wait_for_line("control-node serving", Duration::from_secs(30));
    std::thread::sleep(Duration::from_millis(1000));
    // Find the child control node and kill it hard.
    let out = Command::new("pgrep")
        .args(["-P", &demo.child.id().to_string()])
        .output()
        .expect("pgrep");
    let pid: i32 = String::from_utf8_lossy(&out.stdout)
        .trim()
        .lines()
        .next()
        .expect("control-node child")
        .parse()
        .unwrap();
    unsafe {
        libc::kill(pid, libc::SIGKILL);
    }
    let t = Instant::now();
    let (status, out) = demo.finish(Duration::from_secs(20));
    assert_eq!(status.code(), Some(1), "{out}");
    assert!(
        t.elapsed() < Duration::from_secs(5),
        "took {:?}",
        t.elapsed()
    );
    assert!(out.contains("was killed by signal 9"), "{out}");
    assert!(out.contains("peer gone"), "{out}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn viewpoints_and_capture_commands_write_pictures_for_people() {
    let dir = tempdir("pictures");
    let scene = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../control-node/assets/scenes/tiles-2x4.toml");
    let mut c = Command::new(bin("control-node"));
    c.args(["viewpoints", "--json", "--scene"])
        .arg(&scene)
        .arg("--plot")
        .arg(dir.join("vp.png"));
    let (status, out) = Proc::spawn(c).finish(Duration::from_secs(60));
    assert!(status.success(), "{out}");
    let json_start = out.find('{').expect("json");
    let json_end = out.rfind('}').unwrap();
    let v: serde_json::Value = serde_json::from_str(&out[json_start..=json_end]).unwrap();
    assert_eq!(v["scene"], "tiles-2x4");
    let a = v["candidates"].as_array().unwrap().len();
    assert!(a >= 10, "{a} candidates");
    assert_eq!(v["path_cost_m"].as_array().unwrap().len(), a * a);
    assert_eq!(&std::fs::read(dir.join("vp.png")).unwrap()[1..4], b"PNG");

    let mut c = Command::new(bin("control-node"));
    c.args(["capture", "--viewpoint", "10000", "--scene"])
        .arg(&scene)
        .arg("--out")
        .arg(dir.join("cap.png"));
    let (status, out) = Proc::spawn(c).finish(Duration::from_secs(60));
    assert!(status.success(), "{out}");
    assert_eq!(&std::fs::read(dir.join("cap.png")).unwrap()[1..4], b"PNG");
    assert_eq!(
        &std::fs::read(dir.join("cap-roi.png")).unwrap()[1..4],
        b"PNG"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn malformed_scene_file_names_field_and_file() {
    let dir = tempdir("badscene");
    let scene = dir.join("broken-scene.toml");
    std::fs::write(
        &scene,
        "name = \"x\"\nseed = 1\n[tiles]\nrows = 3\ncolz = 2\n",
    )
    .unwrap();
    let mut c = Command::new(bin("control-node"));
    c.args(["viewpoints", "--scene"])
        .arg(&scene)
        .arg("--plot")
        .arg(dir.join("vp.png"));
    let (status, out) = Proc::spawn(c).finish(Duration::from_secs(30));
    assert!(!status.success());
    assert!(
        out.contains("broken-scene.toml") && out.contains("colz"),
        "{out}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
