//! The session recording (`session.mcap`): written by a real session, read by
//! the PyPI mcap packages, checked and recovered by `record check`, and
//! replayed offline by `learner-node replay`.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use tests::{bin, demo_command, small_control_config, small_learner_config, tempdir, Proc};

/// Runs a small session to its end; returns its directory.
fn recorded_session(dir: &Path) -> PathBuf {
    let session = dir.join("s");
    let cmd = demo_command(
        &session,
        &small_learner_config(dir, 4),
        &small_control_config(dir, 0.0),
    );
    let (status, out) = Proc::spawn(cmd).finish(Duration::from_secs(300));
    assert!(status.success(), "{out}");
    session
}

fn check(file: &Path) -> (i32, serde_json::Value, String) {
    let out = Command::new(bin("learner-node"))
        .args(["record", "check", "--json"])
        .arg(file)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    let json = serde_json::from_str(&stdout).unwrap_or(serde_json::Value::Null);
    (out.status.code().unwrap_or(-1), json, stderr)
}

fn count(report: &serde_json::Value, topic: &str) -> u64 {
    report["channels"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["topic"] == topic)
        .map(|c| c["messages"].as_u64().unwrap())
        .unwrap_or(0)
}

#[test]
fn a_session_recording_is_complete_decodes_everywhere_and_replays() {
    let dir = tempdir("record");
    let session = recorded_session(&dir);
    let file = session.join("session.mcap");

    // Our own check: complete, every message decodes, one image per action.
    let (code, report, stderr) = check(&file);
    assert_eq!(code, 0, "{stderr}");
    assert_eq!(report["complete"], true, "{report}");
    for c in report["channels"].as_array().unwrap() {
        assert_eq!(c["undecodable"], 0, "{c}");
    }
    let actions = count(&report, "/prefview/action");
    assert!(actions >= 20, "{report}");
    for topic in [
        "/camera/camera/color/image_raw",
        "/camera/camera/color/roi_mask",
        "/camera/camera/color/roi_outline",
        "/camera/camera/color/camera_info",
        "/joint_states",
        "/tf",
        "/prefview/camera_pose",
    ] {
        assert_eq!(count(&report, topic), actions, "{topic}: {report}");
    }
    let session_report = tests::report(&session);
    assert_eq!(
        count(&report, "/prefview/preference"),
        session_report.preference_queries as u64
    );
    assert_eq!(count(&report, "/prefview/report"), 1);
    // The scene: a cloud per reconstruction, the viewpoints at the start and after each segment capture.
    assert_eq!(
        count(&report, "/prefview/reconstruction/points"),
        count(&report, "/prefview/reconstruction")
    );
    assert!(count(&report, "/prefview/viewpoints") > 1, "{report}");

    // The independent reader: every channel decodes, images equal the cache byte for byte.
    let expected = dir.join("expected");
    std::fs::create_dir_all(&expected).unwrap();
    let mut cached = 0;
    for e in std::fs::read_dir(session.join("captures")).unwrap() {
        let p = e.unwrap().path();
        let name = p.file_name().unwrap().to_str().unwrap().to_string();
        if let Some(stem) = name.strip_suffix(".png") {
            let (_, _, _, bytes) = learner_node::imageio::read_png(&p).unwrap();
            let out = match stem.strip_suffix("-roi") {
                Some(vp) => format!("{vp}.roi"),
                None => format!("{stem}.rgb"),
            };
            std::fs::write(expected.join(out), bytes).unwrap();
            cached += 1;
        }
    }
    let py = tests::python_check("check_mcap.py", &[file.as_os_str(), expected.as_os_str()]);
    assert!(
        py["counts"]["/prefview/reconstruction/points#points"]
            .as_u64()
            .unwrap()
            > 0,
        "{py}"
    );
    assert!(
        py["counts"]["/prefview/viewpoints#candidates"]
            .as_u64()
            .unwrap()
            > 0,
        "{py}"
    );
    for c in report["channels"].as_array().unwrap() {
        let topic = c["topic"].as_str().unwrap();
        assert_eq!(py["counts"][topic], c["messages"], "{topic}: {py}");
    }
    // Every recorded image and mask was compared with the cached bytes of its
    // viewpoint (a viewpoint visited twice renders the same static scene).
    let description: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(session.join("description.json")).unwrap())
            .unwrap();
    let viewpoints = description["candidates"].as_array().unwrap().len()
        + description["evaluation"].as_array().unwrap().len();
    assert_eq!(
        cached,
        2 * viewpoints,
        "image and mask of every viewpoint cached"
    );
    assert_eq!(
        py["images_compared"].as_u64().unwrap(),
        count(&report, "/camera/camera/color/image_raw")
            + count(&report, "/camera/camera/color/roi_mask"),
        "{py}"
    );

    // Replay: the same answers, retrained offline, a new report.
    let out_dir = dir.join("replayed");
    let replay = || {
        Command::new(bin("learner-node"))
            .arg("replay")
            .arg(&file)
            .arg("--out")
            .arg(&out_dir)
            .output()
            .unwrap()
    };
    let out = replay();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let replayed = tests::report(&out_dir);
    assert_eq!(
        replayed.preference_queries,
        session_report.preference_queries
    );
    // The policies that learn nothing from the answers replay to the same rows
    // as the live session (same captures, same seeds); RLHF retrains.
    tests::assert_same_fixed_rows(&session_report, &replayed, 1e-6, "live, replayed");
    let rlhf = tests::policy(&replayed, "rlhf");
    assert!(rlhf.psnr.mean.is_finite(), "{rlhf:?}");
    assert!(out_dir.join("recorded-report.md").exists());
    // The rebuilt cache holds the recorded images byte for byte.
    let a = learner_node::imageio::read_png(&session.join("captures/vp0.png")).unwrap();
    let b = learner_node::imageio::read_png(&out_dir.join("captures/vp0.png")).unwrap();
    assert_eq!(a.3, b.3);
    // A replay never overwrites a session.
    let again = replay();
    assert!(!again.status.success());
    assert!(String::from_utf8_lossy(&again.stderr).contains("already holds a session"));

    // Truncated (a kill -9 or a full disk mid-record): reported, recovered, the original untouched.
    let bytes = std::fs::read(&file).unwrap();
    let cut = dir.join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() * 3 / 5]).unwrap();
    let (code, damaged, _) = check(&cut);
    assert_eq!(code, 3, "{damaged}");
    assert_eq!(damaged["complete"], false);
    assert!(
        damaged["damage"].as_str().unwrap().contains("truncated"),
        "{damaged}"
    );
    let kept = damaged["messages"].as_u64().unwrap();
    assert!(kept > 10 && kept < report["messages"].as_u64().unwrap());
    let recovered = dir.join("cut.recovered.mcap");
    let (code, fixed, stderr) = check(&recovered);
    assert_eq!(code, 0, "{stderr}");
    assert_eq!(fixed["complete"], true);
    assert_eq!(fixed["messages"].as_u64().unwrap(), kept);
    assert_eq!(std::fs::read(&cut).unwrap().len(), bytes.len() * 3 / 5);

    // A foreign file: a clear error, exit 1.
    let png = dir.join("foreign.mcap");
    std::fs::copy(session.join("captures/vp0.png"), &png).unwrap();
    let (code, _, stderr) = check(&png);
    assert_eq!(code, 1);
    assert!(stderr.contains("is not an MCAP file"), "{stderr}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_killed_session_keeps_its_recording_and_the_resumed_one_completes_it() {
    let dir = tempdir("record-kill");
    let session = dir.join("s");
    let run = || {
        Proc::spawn(demo_command(
            &session,
            &small_learner_config(&dir, 4),
            &small_control_config(&dir, 0.0),
        ))
    };
    let mut first = run();
    first.wait_for_line("reward model and policy trained", Duration::from_secs(120));
    first.signal(libc::SIGKILL);
    let _ = first.finish(Duration::from_secs(10));
    // What the killed run left: readable up to its last record, with the first answers.
    let (code, left, _) = check(&session.join("session.mcap"));
    assert_eq!(code, 3, "{left}");
    assert!(count(&left, "/prefview/preference") >= 4, "{left}");
    let _ = std::fs::remove_file(session.join("session.recovered.mcap"));

    let (status, out) = run().finish(Duration::from_secs(300));
    assert!(status.success(), "{out}");
    let (code, done, stderr) = check(&session.join("session.mcap"));
    assert_eq!(code, 0, "{stderr}");
    // Every answer once: the store's six, no more.
    assert_eq!(count(&done, "/prefview/preference"), 6, "{done}");
    assert_eq!(count(&done, "/prefview/session"), 2, "{done}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_full_disk_stops_the_session_cleanly_with_everything_so_far_intact() {
    let dir = tempdir("record-full");
    let mount = dir.join("small-disk");
    let saved = dir.join("saved");
    std::fs::create_dir_all(&mount).unwrap();
    std::fs::create_dir_all(&saved).unwrap();
    let learner = small_learner_config(&dir, 4);
    let control = small_control_config(&dir, 0.0);
    // A 300 KiB tmpfs in a private mount namespace holds the session directory;
    // what it holds is copied out before the namespace (and the tmpfs) goes.
    let script = format!(
        "mount -t tmpfs -o size=300k tmpfs '{m}' || exit 97; \
         '{bin}' demo --session-dir '{m}/s' --config '{l}' --control-config '{c}' --control-bin '{cb}'; \
         rc=$?; cp -a '{m}/.' '{s}/'; exit $rc",
        m = mount.display(),
        bin = bin("learner-node").display(),
        l = learner.display(),
        c = control.display(),
        cb = bin("control-node").display(),
        s = saved.display(),
    );
    let mut cmd = Command::new("unshare");
    cmd.args(["--user", "--map-root-user", "--mount", "sh", "-c", &script]);
    let (status, out) = Proc::spawn(cmd).finish(Duration::from_secs(300));
    if status.code() == Some(97) || out.contains("unshare failed") {
        tests::skip_or_fail(
            "unshare",
            &format!("this machine cannot make a private tmpfs (unshare --user --mount): {out}"),
        );
        return;
    }
    // A clean stop: an error naming the disk, exit status 1, no panic. Which
    // write meets the full disk first — the recording's, a capture's, a
    // model's — depends on a few bytes and on timing; each says so.
    assert_eq!(status.code(), Some(1), "{out}");
    assert!(
        out.contains("(disk full?)") || out.contains("No space left on device"),
        "{out}"
    );
    assert!(!out.contains("panicked"), "{out}");
    // Everything written so far is intact: the recording reads to its last
    // whole record and the preference store opens.
    let s = saved.join("s");
    let (code, left, stderr) = check(&s.join("session.mcap"));
    assert!(code == 0 || code == 3, "{stderr}");
    assert!(left["messages"].as_u64().unwrap() > 0, "{left}");
    for c in left["channels"].as_array().unwrap() {
        assert_eq!(c["undecodable"], 0, "{c}");
    }
    learner_node::store::Store::open(&s.join("preferences.sqlite")).unwrap();
    let _ = std::fs::remove_dir_all(&dir);
}
