//! The live view: `learner-node demo --live` serves the session over the
//! Foxglove WebSocket protocol, and an independent client (Python's
//! `websockets`, written from the protocol spec, decoding CDR with the PyPI
//! ROS 2 decoders from the schemas the server advertises) receives every
//! channel's advertisement and the session's messages on them.

use std::time::{Duration, Instant};

use tests::{demo_command, python, small_control_config, tempdir, Proc};

/// `learner-node demo --live` in `dir` (a free port, images at most 4 a
/// second, moves that take time so the session lasts long enough to
/// rate-limit its images); the demo and its live view's URL once it serves.
fn live_demo(dir: &std::path::Path) -> (Proc, String) {
    let mut config = tests::small_learner(4);
    config.live.port = 0;
    config.live.image_hz = 4.0;
    let learner = tests::write_config(&dir.join("learner.toml"), &config);
    let control = small_control_config(dir, 0.05);
    let mut cmd = demo_command(&dir.join("session"), &learner, &control);
    cmd.arg("--live");
    let mut demo = Proc::spawn(cmd);
    let line = demo.wait_for_line("live view at ws://", Duration::from_secs(30));
    let url = line
        .split_whitespace()
        .find(|w| w.starts_with("ws://"))
        .unwrap()
        .to_string();
    (demo, url)
}

/// The independent client (`python/foxglove_client.py`) on `url`, offering
/// only `subprotocol`, until the server closes; what it printed.
fn foxglove_client(url: &str, subprotocol: &str) -> std::process::Output {
    std::process::Command::new(python())
        .arg(std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("python/foxglove_client.py"))
        .args([url, "--seconds", "280", "--subprotocol", subprotocol])
        .output()
        .unwrap()
}

#[test]
fn an_independent_foxglove_client_sees_the_session_live() {
    let dir = tempdir("live");
    let started = Instant::now();
    let (demo, url) = live_demo(&dir);
    let client = foxglove_client(&url, "foxglove.sdk.v1");
    let since_start = started.elapsed();
    let (status, out) = demo.finish(Duration::from_secs(60));
    assert!(status.success(), "demo failed:\n{out}");
    let stdout = String::from_utf8_lossy(&client.stdout);
    assert!(
        client.status.success(),
        "client: {stdout}\n{}",
        String::from_utf8_lossy(&client.stderr)
    );
    let v: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
    println!("{v}");
    assert_eq!(v["server"], "PrefView learner-node 0.1.0");
    assert_eq!(v["subprotocol"], "foxglove.sdk.v1");
    let ch = &v["channels"];
    // Every channel of the recording is advertised, with its encoding and
    // schema, within 5 s of the session starting.
    for spec in learner_node::record::channels() {
        let c = &ch[spec.topic];
        assert_eq!(c["encoding"], spec.message_encoding, "{}: {c}", spec.topic);
        assert_eq!(c["schema_name"], spec.schema_name, "{}: {c}", spec.topic);
        assert_eq!(
            c["schema_encoding"], spec.schema_encoding,
            "{}: {c}",
            spec.topic
        );
        assert!(
            c["advertised_s"].as_f64().unwrap() < 5.0,
            "{}: {c}",
            spec.topic
        );
    }
    let first = |t: &str| ch[t]["first_message_s"].as_f64();
    let count = |t: &str| ch[t]["messages"].as_u64().unwrap();
    // The feed of the arm and camera, and the scene, within 5 s.
    for t in [
        "/camera/camera/color/image_raw",
        "/camera/camera/color/camera_info",
        "/camera/camera/color/roi_mask",
        "/camera/camera/color/roi_outline",
        "/tf",
        "/joint_states",
        "/prefview/camera_pose",
        "/prefview/viewpoints",
        "/prefview/session",
        "/prefview/action",
    ] {
        let s = first(t).unwrap_or_else(|| panic!("{t}: no message: {v}"));
        assert!(s < 5.0, "{t}: first message after {s} s: {v}");
    }
    // What the session makes later: reconstructions, answers, learning, the report.
    for t in [
        "/prefview/reconstruction/points",
        "/prefview/reconstruction",
        "/prefview/segment",
        "/prefview/preference",
        "/prefview/round",
        "/prefview/learning",
        "/prefview/report",
    ] {
        assert!(count(t) >= 1, "{t}: no message: {v}");
    }
    // Every capture's pose and camera info went out; its images at most 4 a second.
    let captures = count("/prefview/action");
    assert_eq!(count("/tf"), captures, "{v}");
    assert_eq!(count("/camera/camera/color/camera_info"), captures, "{v}");
    let seconds = v["seconds"].as_f64().unwrap();
    let images = count("/camera/camera/color/image_raw");
    assert!(
        images as f64 <= 4.0 * seconds + 1.0 && images < captures,
        "{images} images of {captures} captures in {seconds:.1} s: {v}"
    );
    // The recording holds at least what was sent live.
    let rec = learner_node::record::read(&dir.join("session/session.mcap")).unwrap();
    let recorded = |t: &str| rec.messages.iter().filter(|m| m.channel.topic == t).count() as u64;
    assert_eq!(recorded("/prefview/action"), captures);
    assert_eq!(
        recorded("/prefview/reconstruction/points"),
        count("/prefview/reconstruction/points")
    );
    assert!(since_start < Duration::from_secs(300));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_spec_client_that_joins_mid_session_still_gets_the_session_record() {
    // The session record goes out once, before the first move: a client
    // that connects after the first capture gets the server's copy. This
    // client offers only the published spec's subprotocol name,
    // `foxglove.websocket.v1` (Lichtblick's and every ws-protocol client's),
    // which the SDK's server alone answers with HTTP 400.
    let dir = tempdir("live-late");
    let session = dir.join("session");
    let (demo, url) = live_demo(&dir);
    tests::wait_for_captures(&session, 1, Duration::from_secs(60));
    let client = foxglove_client(&url, "foxglove.websocket.v1");
    let (status, out) = demo.finish(Duration::from_secs(60));
    assert!(status.success(), "demo failed:\n{out}");
    let stdout = String::from_utf8_lossy(&client.stdout);
    assert!(
        client.status.success(),
        "client: {stdout}\n{}",
        String::from_utf8_lossy(&client.stderr)
    );
    let v: serde_json::Value =
        serde_json::from_str(stdout.trim()).unwrap_or_else(|e| panic!("client: {e}: {stdout}"));
    println!("{v}");
    assert_eq!(v["subprotocol"], "foxglove.websocket.v1", "{v}");
    assert_eq!(v["server"], "PrefView learner-node 0.1.0", "{v}");
    let ch = &v["channels"];
    // Every channel, within 5 s of connecting, with its schema.
    for spec in learner_node::record::channels() {
        let c = &ch[spec.topic];
        assert_eq!(c["schema_name"], spec.schema_name, "{}: {c}", spec.topic);
        assert!(
            c["advertised_s"].as_f64().unwrap() < 5.0,
            "{}: {c}",
            spec.topic
        );
    }
    // It joined late: it missed the first capture's pose.
    let recorded = learner_node::record::read(&session.join("session.mcap")).unwrap();
    let actions = recorded
        .messages
        .iter()
        .filter(|m| m.channel.topic == "/prefview/action")
        .count() as u64;
    assert!(
        ch["/prefview/action"]["messages"].as_u64().unwrap() < actions,
        "{v}"
    );
    assert_eq!(ch["/prefview/session"]["messages"], 1, "{v}");
    assert_eq!(ch["/prefview/report"]["messages"], 1, "{v}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_taken_port_is_refused_with_the_fix() {
    let dir = tempdir("live-port");
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let port = taken.local_addr().unwrap().port();
    let mut config = tests::small_learner(4);
    config.live.port = port;
    let learner = tests::write_config(&dir.join("learner.toml"), &config);
    let mut cmd = demo_command(
        &dir.join("session"),
        &learner,
        &small_control_config(&dir, 0.0),
    );
    cmd.arg("--live");
    let (status, out) = Proc::spawn(cmd).finish(Duration::from_secs(60));
    assert!(!status.success(), "{out}");
    assert!(
        out.contains(&format!("cannot serve the live view on 127.0.0.1:{port}"))
            && out.contains("live.port"),
        "{out}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// The layout names only channels the session has (live and recorded), and
/// fields its messages carry, and every panel it places is configured.
#[test]
fn the_foxglove_layout_shows_what_the_session_publishes() {
    let path =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/foxglove/prefview.json");
    let layout: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    let topics: Vec<&str> = learner_node::record::channels()
        .iter()
        .map(|c| c.topic)
        .collect();
    let panels = layout["configById"].as_object().unwrap();
    let mut named = vec![];
    for (id, cfg) in panels {
        let m = &cfg["imageMode"];
        for key in ["imageTopic", "calibrationTopic"] {
            if let Some(t) = m[key].as_str() {
                named.push((id.clone(), t.to_string()));
            }
        }
        for group in [&cfg["topics"], &m["annotations"]] {
            for t in group.as_object().into_iter().flatten().map(|(k, _)| k) {
                named.push((id.clone(), t.clone()));
            }
        }
        for p in cfg["paths"].as_array().into_iter().flatten() {
            let (topic, field) = p["value"].as_str().unwrap().split_once('.').unwrap();
            named.push((id.clone(), topic.to_string()));
            assert_eq!(topic, learner_node::record::LEARNING_TOPIC, "{id}");
            let rec = serde_json::to_value(learner_node::record::LearningRecord {
                round: 1,
                reward_train_accuracy: 0.5,
                reward_holdout_accuracy: Some(0.5),
                ppo_return: Some(1.0),
            })
            .unwrap();
            assert!(rec.get(field).is_some(), "{id}: no field {field} in {rec}");
        }
        if let Some(t) = cfg["topicPath"].as_str() {
            named.push((id.clone(), t.to_string()));
        }
    }
    assert!(named.len() >= 10, "{named:?}");
    for (id, t) in &named {
        assert!(
            topics.contains(&t.as_str()),
            "{id} shows {t}, which no channel carries"
        );
    }
    // Panels placed in the layout tree are all configured.
    fn leaves(v: &serde_json::Value, out: &mut Vec<String>) {
        match v {
            serde_json::Value::String(s) => out.push(s.clone()),
            serde_json::Value::Object(o) => {
                for k in ["first", "second"] {
                    leaves(&o[k], out);
                }
            }
            _ => panic!("layout node {v}"),
        }
    }
    let mut placed = vec![];
    leaves(&layout["layout"], &mut placed);
    assert_eq!(placed.len(), panels.len());
    for p in &placed {
        assert!(panels.contains_key(p), "{p} is placed but not configured");
    }
}
