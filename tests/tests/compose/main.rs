//! Both nodes in containers, started by docker-compose from the shipped
//! compose files and the image `scripts/docker-images` makes: one host over
//! iceoryx2 (the same rows as the same session on the host), and two hosts
//! over ROS 2 through a cut link and a crashed control node.
//!
//! A binary of its own, not a module of `system`: these sessions time their
//! faults against the session's captures and its restarts against the
//! clock, on both cores, as they always ran (as a module of `system` the
//! two-host test failed in 2 of 7 runs: the learner's container was not
//! running after the control node's crash; the cause is not yet found, and
//! `Project::captures` now prints the container's state and log when it
//! happens). `cargo test -p tests --test compose` runs them.

use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use tests::docker::{self, Project};
use tests::{
    bin, serve_control, small_control_config, small_learner_config, tempdir, test_ros_domain, Proc,
};

/// Docker is there (or the test is skipped knowingly); the images are built.
fn docker_or_skip() -> bool {
    if let Some(why) = docker::unavailable() {
        tests::skip_or_fail("docker", &format!("skipped: {why}"));
        return false;
    }
    docker::build_images();
    true
}

/// Configs in `dir` readable by the containers' user (bind-mounted read-only).
fn readable(dir: &Path) {
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(dir, std::fs::Permissions::from_mode(0o755)).unwrap();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o644)).unwrap();
    }
}

fn json(text: &str) -> serde_json::Value {
    serde_json::from_str(text).unwrap_or_else(|e| panic!("not JSON ({e}): {text}"))
}

/// A small control config in `dir` moving at 0.3 of real time over
/// `candidates` viewpoints: a move takes about half a second, so a fault sent right after
/// a new capture lands mid-move, and the session takes a third of the time
/// real-time motion would (about 100 s).
fn moving_control_config(dir: &Path, candidates: u32) -> std::path::PathBuf {
    let mut control = tests::small_control(0.3);
    control.viewpoints.count = candidates;
    tests::write_config(&dir.join("control.toml"), &control)
}

/// SIGKILL to `service`'s main process from outside, as a crash or the OOM
/// killer would (`docker kill` counts as an operator's stop: no restart).
fn crash(project: &Project, service: &str) {
    let pid: i32 = project.inspect(service, "{{.State.Pid}}").parse().unwrap();
    assert!(pid > 1, "{service}'s pid {pid}");
    // SAFETY: kill(2) on the container's main process, found by docker inspect.
    assert_eq!(unsafe { libc::kill(pid, libc::SIGKILL) }, 0);
}

/// Waits for the two-host session's next new capture: the session is
/// asking for moves, and asks for the next at once.
fn next_capture(project: &Project) {
    let session = "sessions/two-host";
    let now = project.captures("learner-node", session);
    project.wait_for_captures("learner-node", session, now + 1, Duration::from_secs(60));
    println!("fault at capture {}", now + 1);
}

/// The learner's container exits 0 with its report printed.
fn learner_finishes(project: &Project) {
    let code = project.wait_exit("learner-node", Duration::from_secs(600));
    let log = project.logs("learner-node");
    assert_eq!(code, 0, "the learner failed:\n{log}");
    assert!(log.contains("| RLHF (ours) |"), "{log}");
}

/// `record check` in the `inspect` service: the recording of session `name`
/// is complete, every message decodes, and it holds `answers` answers.
fn assert_recording_complete(project: &Project, name: &str, answers: u64) {
    let path = format!("sessions/{name}/session.mcap");
    let check = json(&project.inspect_run(&["learner-node", "record", "check", "--json", &path]));
    assert_eq!(check["complete"], true, "{check}");
    let channels = check["channels"].as_array().unwrap();
    for c in channels {
        assert_eq!(c["undecodable"], 0, "{c}");
    }
    let recorded = channels
        .iter()
        .find(|c| c["topic"] == learner_node::record::PREFERENCE_TOPIC)
        .unwrap_or_else(|| panic!("no preference channel: {check}"));
    assert_eq!(recorded["messages"], answers, "{recorded}");
}

#[test]
fn one_host_compose_runs_a_session_over_iceoryx2_between_containers() {
    let _one = docker::serial();
    if !docker_or_skip() {
        return;
    }
    let dir = tempdir("compose-one-host");
    let configs = dir.join("configs");
    std::fs::create_dir_all(&configs).unwrap();
    small_control_config(&configs, 0.0);
    small_learner_config(&configs, 3);
    readable(&configs);

    // The reference: the same configs on the host, both nodes as processes.
    let prefix = tests::unique_prefix("compose");
    let control = serve_control(&prefix, &configs.join("control.toml"));
    let host_session = dir.join("host-session");
    let mut learner = Command::new(bin("learner-node"));
    learner
        .args(["session", "--prefix", &prefix, "--session-dir"])
        .arg(&host_session)
        .arg("--config")
        .arg(configs.join("learner.toml"));
    let t = Instant::now();
    let (status, out) = Proc::spawn(learner).finish(Duration::from_secs(400));
    let host_s = t.elapsed().as_secs_f64();
    assert!(status.success(), "{out}");
    drop(control);

    let project = Project::new(
        "deploy/docker-compose.yml",
        "one",
        &[
            ("PREFVIEW_CONFIG", configs.display().to_string()),
            ("PREFVIEW_UI_PUBLISH", "127.0.0.1:".into()),
        ],
    );
    let t = Instant::now();
    let out = project
        .command()
        .args(["up", "--exit-code-from", "learner-node"])
        .output()
        .unwrap();
    let compose_s = t.elapsed().as_secs_f64();
    let log = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.status.success(), "compose up failed:\n{log}");
    assert!(log.contains("| RLHF (ours) |"), "{log}");
    println!(
        "session on the host {host_s:.1} s, in containers {compose_s:.1} s (×{:.2}, compose's start and stop included)",
        compose_s / host_s
    );

    // What iceoryx2 shares, and only that: the holder's IPC namespace, joined.
    let holder = project.container("ipc");
    assert_eq!(
        project.inspect("ipc", "{{.HostConfig.IpcMode}}"),
        "shareable"
    );
    for node in ["control-node", "learner-node"] {
        assert_eq!(
            project.inspect(node, "{{.HostConfig.IpcMode}}"),
            format!("container:{holder}"),
            "{node}"
        );
        let mounts = project.inspect(node, "{{json .Mounts}}");
        assert!(
            !mounts.contains("\"/dev/shm\""),
            "{node} binds /dev/shm: {mounts}"
        );
        assert!(mounts.contains("\"/tmp/iceoryx2\""), "{node}: {mounts}");
        assert_eq!(project.inspect(node, "{{.Config.User}}"), "prefview");
        assert_eq!(
            project.inspect(node, "{{.HostConfig.ReadonlyRootfs}}"),
            "true"
        );
    }
    // The learner waited for the control node's healthcheck (a ping over iceoryx2).
    let health = project.inspect("control-node", "{{json .State.Health}}");
    assert!(health.contains("answered in"), "no ping answered: {health}");

    // The runtime image has no build tools.
    let tools = project.inspect_run(&[
        "sh",
        "-c",
        "for t in cc gcc ld as make cargo rustc objcopy; do command -v $t; done; true",
    ]);
    assert_eq!(tools.trim(), "", "build tools in the runtime image");

    // The session is in the named volume, and readable with `run`.
    let report = tests::report_of(
        &project.inspect_run(&["cat", "sessions/compose/report.json"]),
        "the container's sessions/compose/report.json",
    );
    let host = tests::report(&host_session);
    tests::assert_same_fixed_rows(&host, &report, 1e-9, "host vs compose");
    assert_eq!(host.preference_queries, report.preference_queries);
    assert_recording_complete(&project, "compose", 6);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn one_host_compose_brings_a_crashed_control_node_back_on_the_same_shared_memory() {
    let _one = docker::serial();
    if !docker_or_skip() {
        return;
    }
    let dir = tempdir("compose-one-host-crash");
    let configs = dir.join("configs");
    std::fs::create_dir_all(&configs).unwrap();
    // Timed motion over 40 candidates: mid-move when the node dies.
    moving_control_config(&configs, 40);
    small_learner_config(&configs, 3);
    readable(&configs);
    let project = Project::new(
        "deploy/docker-compose.yml",
        "crash",
        &[
            ("PREFVIEW_CONFIG", configs.display().to_string()),
            ("PREFVIEW_UI_PUBLISH", "127.0.0.1:".into()),
        ],
    );
    project.run(&["up", "-d"]);
    project.wait_for_captures(
        "learner-node",
        "sessions/compose",
        2,
        Duration::from_secs(120),
    );
    crash(&project, "control-node");
    project.wait_for_log(
        "learner-node",
        "session is paused until it is back",
        1,
        Duration::from_secs(10),
    );
    // Restarted by its policy, it joins the holder's /dev/shm again and the
    // learner (which never left it) finds it.
    project.wait_for_log(
        "learner-node",
        "control node is back",
        1,
        Duration::from_secs(60),
    );
    assert_eq!(project.inspect("control-node", "{{.RestartCount}}"), "1");
    learner_finishes(&project);
    assert_recording_complete(&project, "compose", 6);
    let _ = std::fs::remove_dir_all(&dir);
}

/// A /24 for one test run, out of 10.231.0.0/16, that no Docker network uses.
fn free_subnet() -> (String, String, String) {
    let networks = docker::docker(&["network", "ls", "-q"]);
    let mut args = vec![
        "network",
        "inspect",
        "--format",
        "{{range .IPAM.Config}}{{.Subnet}} {{end}}",
    ];
    args.extend(networks.lines());
    let taken = docker::docker(&args);
    let start = std::process::id() % 200;
    for k in 0..200 {
        let third = 20 + (start + k) % 200;
        let net = format!("10.231.{third}.0/24");
        if !taken.contains(&net) {
            return (
                net,
                format!("10.231.{third}.10"),
                format!("10.231.{third}.20"),
            );
        }
    }
    panic!("no free 10.231.x.0/24 subnet for the test's arm LAN");
}

#[test]
fn two_host_compose_survives_a_cut_link_and_a_crashed_control_node() {
    let _one = docker::serial();
    if !docker_or_skip() {
        return;
    }
    let dir = tempdir("compose-two-host");
    let configs = dir.join("configs");
    std::fs::create_dir_all(&configs).unwrap();
    // Timed motion, so the session is mid-move at each cut and at the kill,
    // over 60 candidates: a session's captures are cached, and this one
    // takes 54 new ones (35 with 40 candidates), so new captures go on well
    // after the third fault (with 40 the learner's cut once came at capture
    // 34 of 35).
    let mut control = tests::small_control(0.3);
    control.viewpoints.count = 60;
    control.link.transport = protocol::settings::TransportKind::Ros2;
    let mut learner = tests::small_learner(3);
    learner.link.transport = protocol::settings::TransportKind::Ros2;
    for ros2 in [&mut control.ros2, &mut learner.ros2] {
        ros2.namespace = "/prefview".into();
        ros2.heartbeat_ms = 100;
        ros2.peer_timeout_ms = 1000;
    }
    tests::write_config(&configs.join("control.toml"), &control);
    tests::write_config(&configs.join("learner.toml"), &learner);
    readable(&configs);
    let (subnet, control_addr, learner_addr) = free_subnet();
    println!("arm LAN {subnet}: control node {control_addr}, learner {learner_addr}");
    let project = Project::new(
        "deploy/docker-compose.two-host.yml",
        "two",
        &[
            ("PREFVIEW_CONFIG", configs.display().to_string()),
            ("PREFVIEW_UI_PUBLISH", "127.0.0.1:".into()),
            ("PREFVIEW_LAN_SUBNET", subnet.clone()),
            ("PREFVIEW_CONTROL_ADDR", control_addr.clone()),
            ("PREFVIEW_LEARNER_ADDR", learner_addr.clone()),
            ("ROS_DOMAIN_ID", test_ros_domain().to_string()),
        ],
    );
    project.run(&["up", "-d"]);
    let lan = format!("{}_arm-lan", project.name);
    // Each node has its own address on the arm LAN.
    assert_eq!(
        project.inspect(
            "control-node",
            &format!("{{{{(index .NetworkSettings.Networks \"{lan}\").IPAddress}}}}")
        ),
        control_addr
    );
    assert_eq!(
        project.inspect(
            "learner-node",
            &format!("{{{{(index .NetworkSettings.Networks \"{lan}\").IPAddress}}}}")
        ),
        learner_addr
    );

    // Mid-session: the cable is pulled for 3 s.
    project.wait_for_captures(
        "learner-node",
        "sessions/two-host",
        2,
        Duration::from_secs(120),
    );
    let control = project.container("control-node");
    docker::docker(&["network", "disconnect", &lan, &control]);
    let t = Instant::now();
    project.wait_for_log(
        "learner-node",
        "session is paused until it is back",
        1,
        Duration::from_secs(10),
    );
    println!("link cut noticed after {:.2} s", t.elapsed().as_secs_f64());
    std::thread::sleep(Duration::from_secs(3));
    docker::docker(&["network", "connect", "--ip", &control_addr, &lan, &control]);
    project.wait_for_log(
        "learner-node",
        "control node is back",
        1,
        Duration::from_secs(60),
    );
    // The control node saw its interface made again and rejoined the graph
    // (its old multicast sockets were bound to the deleted interface).
    project.wait_for_log(
        "control-node",
        "rejoining the ROS 2 graph",
        1,
        Duration::from_secs(5),
    );

    // Then the control node's process dies (killed from outside, as a crash
    // or the OOM killer would): the restart policy brings it back. Each
    // fault from here on waits for the session's next new capture, so it
    // hits a session that is asking for moves: the session's captures are
    // cached, and late in a session every viewpoint it asks for may be one
    // it has, so a fault then would meet no request and never be noticed.
    next_capture(&project);
    crash(&project, "control-node");
    project.wait_for_log(
        "learner-node",
        "control node is back",
        2,
        Duration::from_secs(120),
    );
    assert_eq!(project.inspect("control-node", "{{.RestartCount}}"), "1");

    // The learner's cable last: its own participant is made again too.
    next_capture(&project);
    let learner = project.container("learner-node");
    docker::docker(&["network", "disconnect", &lan, &learner]);
    project.wait_for_log(
        "learner-node",
        "session is paused until it is back",
        3,
        Duration::from_secs(10),
    );
    std::thread::sleep(Duration::from_secs(3));
    docker::docker(&["network", "connect", "--ip", &learner_addr, &lan, &learner]);
    project.wait_for_log(
        "learner-node",
        "control node is back",
        3,
        Duration::from_secs(60),
    );
    project.wait_for_log(
        "learner-node",
        "rejoining the ROS 2 graph",
        1,
        Duration::from_secs(1),
    );

    learner_finishes(&project);

    // Nothing lost: every answer is in the report and in the recording.
    let report = tests::report_of(
        &project.inspect_run(&["cat", "sessions/two-host/report.json"]),
        "the container's sessions/two-host/report.json",
    );
    assert_eq!(report.preference_queries, 6, "{report:?}");
    assert_recording_complete(&project, "two-host", 6);
    let _ = std::fs::remove_dir_all(&dir);
}
