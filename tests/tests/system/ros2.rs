//! Both nodes over ROS 2 as real processes: on two "hosts" (network
//! namespaces joined by a veth pair, made and removed by the tests), the same
//! session as over iceoryx2, and a cut cable mid-session.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use test_support::netns::NetPair;
use tests::{
    bin, serve_control, small_control_config, small_learner_config, tempdir, test_ros_domain,
    unique_namespace, unique_prefix, Proc,
};

fn with_ros2(
    ros2: &mut protocol::settings::Ros2Section,
    domain: u16,
    namespace: &str,
    address: &str,
) {
    ros2.domain_id = Some(domain);
    ros2.namespace = namespace.into();
    ros2.interfaces = vec![address.parse().unwrap()];
}

fn pair_or_skip(tag: &str) -> Option<NetPair> {
    match NetPair::create(tag) {
        Ok(p) => Some(p),
        Err(e) => {
            tests::skip_or_fail(
                "netns",
                &format!(
                    "cannot make two network namespaces here ({e}); run as root with iproute2"
                ),
            );
            None
        }
    }
}

/// Control node in `a`, learner in `b`, over ROS 2; returns the learner's
/// process (already running) and the control node's.
fn start_two_hosts(
    pair: &NetPair,
    dir: &Path,
    mut control: tests::ControlConfig,
    trajectories: u32,
) -> (Proc, Proc, PathBuf) {
    let domain = test_ros_domain();
    let ns = unique_namespace("twohost");
    with_ros2(&mut control.ros2, domain, &ns, &pair.addr_a);
    let control_cfg = &tests::write_config(&dir.join("control.toml"), &control);
    let mut learner = tests::small_learner(trajectories);
    with_ros2(&mut learner.ros2, domain, &ns, &pair.addr_b);
    let learner_cfg = tests::write_config(&dir.join("learner.toml"), &learner);
    let mut control = Command::new(bin("control-node"));
    control
        .args(["serve", "--transport", "ros2", "--config"])
        .arg(control_cfg);
    let mut control = Proc::spawn(NetPair::exec(&pair.a, &control));
    control.wait_for_line("control-node serving over ROS 2", Duration::from_secs(30));
    let session = dir.join("ros2-session");
    let mut learner = Command::new(bin("learner-node"));
    learner
        .args(["session", "--transport", "ros2", "--session-dir"])
        .arg(&session)
        .arg("--config")
        .arg(&learner_cfg);
    (
        Proc::spawn(NetPair::exec(&pair.b, &learner)),
        control,
        session,
    )
}

use tests::report;

fn captures(session: &Path) -> Vec<(String, Vec<u8>)> {
    let mut v: Vec<_> = std::fs::read_dir(session.join("captures"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "png"))
        .map(|p| {
            (
                p.file_name().unwrap().to_string_lossy().into_owned(),
                std::fs::read(&p).unwrap(),
            )
        })
        .collect();
    v.sort();
    v
}

#[test]
fn session_across_two_hosts_over_ros2_matches_iceoryx2() {
    let Some(pair) = pair_or_skip("s") else {
        return;
    };
    let dir = tempdir("ros2-two-hosts");

    // The reference: the same session over iceoryx2 on one host.
    let shm_dir = dir.join("shm");
    std::fs::create_dir_all(&shm_dir).unwrap();
    let prefix = unique_prefix("twohost");
    let control = serve_control(&prefix, &small_control_config(&shm_dir, 0.0));
    let learner = tests::session_command(
        &prefix,
        shm_dir.join("session"),
        small_learner_config(&shm_dir, 3),
    );
    let (status, out) = Proc::spawn(learner).finish(Duration::from_secs(400));
    assert!(status.success(), "{out}");
    drop(control);

    let ros_dir = dir.join("ros2");
    std::fs::create_dir_all(&ros_dir).unwrap();
    let (learner, control, session) =
        start_two_hosts(&pair, &ros_dir, tests::small_control(0.0), 3);
    let (status, out) = learner.finish(Duration::from_secs(400));
    assert!(status.success(), "{out}");
    assert!(out.contains("| RLHF (ours) |"), "{out}");

    // The same captures, byte for byte, wherever both took one.
    let a = captures(&shm_dir.join("session"));
    let b = captures(&session);
    let common: Vec<_> = a
        .iter()
        .filter_map(|(n, x)| b.iter().find(|(m, _)| m == n).map(|(_, y)| (n, x, y)))
        .collect();
    assert!(
        common.len() >= 12,
        "only {} captures in common",
        common.len()
    );
    for (name, x, y) in &common {
        assert!(x == y, "capture {name} differs between iceoryx2 and ROS 2");
    }
    // The seeded policies (random, coverage, ROI-aware NBV, oracle) give the same numbers.
    let (ra, rb) = (report(&shm_dir.join("session")), report(&session));
    for policy in ["random", "coverage", "roi_nbv", "oracle"] {
        assert_eq!(
            tests::policy(&ra, policy),
            tests::policy(&rb, policy),
            "{policy} differs between the transports"
        );
    }
    assert_eq!(ra.preference_queries, rb.preference_queries);

    // The control node saw the requests come over ROS 2 and stops cleanly.
    control.signal(libc::SIGINT);
    let (status, out) = control.finish(Duration::from_secs(10));
    assert!(status.success(), "{out}");
    assert!(out.contains("control-node stopped"), "{out}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Issue 35's forged-peer target. Host a is the arm PC: sim-arm (the
/// driver) on a DDS domain of its own over a's loopback, and the control
/// node (UR backend) bridging it to the lab LAN, signed with the cell key.
/// Host b is the GPU server: the learner's session with the key, and a peer
/// with no key (`lan-forger`) on the same LAN domain, publishing forged
/// joint states at 1 kHz and camera images, forged `Captured` replies and
/// heartbeats for the learner's next request, and sending the driver's
/// trajectory action itself every second. The session completes; the
/// forger's goals reach no driver; the control node never hears the
/// forged states (they are on another DDS world); every move sim-arm
/// executed succeeded; no forged capture is in the session.
#[test]
fn a_keyless_peer_on_the_lab_lan_moves_nothing_and_ends_no_session() {
    let Some(pair) = pair_or_skip("f") else {
        return;
    };
    let dir = tempdir("ros2-forged-peer");
    let key = dir.join("cell.key");
    protocol::auth::CellKeys::generate(&key).unwrap();
    let lan = test_ros_domain();
    let driver = 200 + ((std::process::id() + 23) % 30) as u16;
    let ns = unique_namespace("forged");
    let mut control = tests::small_control(0.1);
    control.arm.backend = control_node::config::Backend::Ur;
    with_ros2(&mut control.ros2, lan, &ns, &pair.addr_a);
    control.ros2.key_file = Some(key.clone());
    control.ur.domain_id = Some(driver);
    control.ur.interfaces = vec!["127.0.0.1".parse().unwrap()];
    control.ur.connect_timeout_s = 20.0;
    let control_cfg = tests::write_config(&dir.join("control.toml"), &control);
    let mut learner = tests::small_learner(3);
    with_ros2(&mut learner.ros2, lan, &ns, &pair.addr_b);
    learner.ros2.key_file = Some(key.clone());
    let learner_cfg = tests::write_config(&dir.join("learner.toml"), &learner);

    let mut sim = Command::new(bin("sim-arm"));
    sim.arg("--config").arg(&control_cfg);
    let mut sim = Proc::spawn(NetPair::exec(&pair.a, &sim));
    sim.wait_for_line("sim-arm ready", Duration::from_secs(30));
    let mut serve = Command::new(bin("control-node"));
    serve
        .args(["serve", "--transport", "ros2", "--config"])
        .arg(&control_cfg);
    let mut serve = Proc::spawn(NetPair::exec(&pair.a, &serve));
    serve.wait_for_line("control-node serving over ROS 2", Duration::from_secs(30));
    let stop_file = dir.join("forger.stop");
    let mut forger = Command::new(bin("lan-forger"));
    forger
        .args([lan.to_string(), ns.clone(), pair.addr_b.clone()])
        .arg(&stop_file);
    let mut forger = Proc::spawn(NetPair::exec(&pair.b, &forger));
    forger.wait_for_line("lan-forger running", Duration::from_secs(30));
    // Its writers are matched before the learner starts.
    std::thread::sleep(Duration::from_secs(2));

    let session = dir.join("session");
    let mut run = Command::new(bin("learner-node"));
    run.args(["session", "--transport", "ros2", "--session-dir"])
        .arg(&session)
        .arg("--config")
        .arg(&learner_cfg);
    let (status, out) = Proc::spawn(NetPair::exec(&pair.b, &run)).finish(Duration::from_secs(400));
    std::fs::write(&stop_file, b"").unwrap();
    let (_, forged) = forger.finish(Duration::from_secs(30));
    assert!(status.success(), "the session ended: {out}");
    assert!(out.contains("| RLHF (ours) |"), "{out}");
    // The forgeries reached the learner, which dropped them.
    assert!(
        out.contains("is not the control node's signed answer to it"),
        "no forged reply reached the learner: {out}"
    );
    let sent: serde_json::Value = serde_json::from_str(
        forged
            .lines()
            .find_map(|l| l.split_once("lan-forger sent ").map(|(_, j)| j))
            .unwrap_or_else(|| panic!("{forged}")),
    )
    .unwrap();
    assert!(sent["joint_states"].as_u64().unwrap() > 10_000, "{sent}");
    assert!(sent["replies"].as_u64().unwrap() > 0, "{sent}");
    assert!(sent["goals"].as_u64().unwrap() > 10, "{sent}");
    assert_eq!(
        sent["goals_answered"], 0,
        "a driver answered the forger: {sent}"
    );

    // No forged capture: every colour capture has the camera's size.
    let description: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(session.join("description.json")).unwrap())
            .unwrap();
    let width = description["intrinsics"]["width"].as_u64().unwrap();
    let caps: Vec<_> = captures(&session)
        .into_iter()
        .filter(|(name, _)| !name.ends_with("-roi.png"))
        .collect();
    assert!(caps.len() >= 12, "{} captures", caps.len());
    for (name, png) in &caps {
        let w = u32::from_be_bytes(png[16..20].try_into().unwrap()) as u64;
        assert_eq!(w, width, "{name} is not the camera's");
    }

    serve.signal(libc::SIGINT);
    let (_, control_out) = serve.finish(Duration::from_secs(10));
    assert!(
        !control_out.contains("a second writer publishes here"),
        "the forged states reached the driver's graph: {control_out}"
    );
    sim.signal(libc::SIGINT);
    let (_, sim_out) = sim.finish(Duration::from_secs(10));
    let goals = executed_goals(&sim_out);
    assert!(goals.len() >= 12, "{} goals: {sim_out}", goals.len());
    for g in &goals {
        assert_eq!(g["ended"], "succeeded", "{g}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn cut_link_mid_session_pauses_it_and_it_resumes_when_the_link_is_back() {
    let Some(pair) = pair_or_skip("c") else {
        return;
    };
    let dir = tempdir("ros2-cut");
    // Real-time motion, so the session is mid-move when the cable is cut.
    let (mut learner, _control, session) =
        start_two_hosts(&pair, &dir, tests::small_control(1.0), 3);
    // Mid-session: once the first captures are in.
    tests::wait_for_captures(&session, 2, Duration::from_secs(60));
    pair.set_link_a(false).unwrap();
    let t = std::time::Instant::now();
    learner.wait_for_line(
        "session is paused until it is back",
        Duration::from_secs(10),
    );
    let noticed = t.elapsed();
    println!("link cut noticed after {noticed:?}");
    std::thread::sleep(Duration::from_secs(3));
    pair.set_link_a(true).unwrap();
    learner.wait_for_line("control node is back", Duration::from_secs(60));
    let (status, out) = learner.finish(Duration::from_secs(400));
    assert!(status.success(), "{out}");
    assert!(out.contains("| RLHF (ours) |"), "{out}");
    // The cut was noticed by the heartbeat (1 s peer timeout), not after DDS's lease.
    assert!(
        noticed < Duration::from_secs(2),
        "noticed after {noticed:?}"
    );
    // Nothing lost: every capture the session made is in its cache and in its recording.
    let r = report(&session);
    assert_eq!(r.preference_queries, 6, "{r:?}");
    let check = Command::new(bin("learner-node"))
        .args(["record", "check"])
        .arg(session.join("session.mcap"))
        .output()
        .unwrap();
    assert!(
        check.status.success(),
        "{}",
        String::from_utf8_lossy(&check.stdout)
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// The control node's cable flapping: down and up at seeded random
/// intervals of 0.5–2 s for 30 s mid-session. The session rides it out
/// (pausing and resuming as often as it must) and completes with every answer
/// in the store recorded once.
#[test]
fn a_flapping_link_mid_session_loses_nothing() {
    use rand::{Rng, SeedableRng};
    let Some(pair) = pair_or_skip("f") else {
        return;
    };
    let seed: u64 = std::env::var("PREFVIEW_FAULT_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| rand::rng().random());
    println!("link flap: seed {seed} (PREFVIEW_FAULT_SEED={seed} replays it)");
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let dir = tempdir("ros2-flap");
    let (learner, _control, session) = start_two_hosts(&pair, &dir, tests::small_control(1.0), 3);
    tests::wait_for_captures(&session, 2, Duration::from_secs(60));
    let started = std::time::Instant::now();
    let mut flaps = 0;
    let mut up = true;
    while started.elapsed() < Duration::from_secs(30) {
        std::thread::sleep(Duration::from_millis(rng.random_range(500..2_000)));
        up = !up;
        pair.set_link_a(up).unwrap();
        flaps += 1;
    }
    pair.set_link_a(true).unwrap();
    println!("link flap: seed {seed}: {flaps} changes in 30 s");
    let (status, out) = learner.finish(Duration::from_secs(600));
    assert!(status.success(), "{out}");
    let r = report(&session);
    assert_eq!(r.preference_queries, 6, "{r:?}");
    let (mut stored, mut recorded) = tests::answers_stored_and_recorded(&session);
    stored.sort();
    recorded.sort();
    assert_eq!(stored, recorded, "the store and the recording disagree");
    assert_eq!(stored.len(), 6);
    let _ = std::fs::remove_dir_all(&dir);
}

/// A control config for the UR backend against `sim-arm` on loopback.
fn ur_control_config(dir: &Path, domain: u16, connect_timeout_s: f64) -> PathBuf {
    let mut c = tests::small_control(0.2);
    c.arm.backend = control_node::config::Backend::Ur;
    c.ros2.domain_id = Some(domain);
    c.ros2.interfaces = vec!["127.0.0.1".parse().unwrap()];
    c.ur.connect_timeout_s = connect_timeout_s;
    // The shipped defaults, as on a real cell: states older than 1 s are
    // stale, an image must come within 2 s of settling.
    c.ur.joint_states_max_age_s = 1.0;
    c.ur.image_timeout_s = 2.0;
    tests::write_config(&dir.join("control.toml"), &c)
}

#[test]
fn ur_backend_runs_a_session_against_sim_arm_over_the_driver_interfaces() {
    let dir = tempdir("ur-sim-arm");
    // A domain of its own: sim-arm uses the driver's global names (/joint_states, ...).
    let domain = 200 + (std::process::id() % 30) as u16;
    let cfg = ur_control_config(&dir, domain, 20.0);
    let mut sim = Command::new(bin("sim-arm"));
    // A gripper's joint states share the topic: skipped, never fatal.
    sim.arg("--config").arg(&cfg).arg("--gripper-joint-states");
    let mut sim = Proc::spawn(sim);
    sim.wait_for_line("sim-arm ready", Duration::from_secs(30));
    let prefix = unique_prefix("ur");
    let mut control = Command::new(bin("control-node"));
    control
        .args(["serve", "--prefix", &prefix, "--config"])
        .arg(&cfg);
    let mut control = Proc::spawn(control);
    control.wait_for_line("UR driver found", Duration::from_secs(30));
    control.wait_for_line("control-node serving", Duration::from_secs(30));
    let session = dir.join("s");
    let learner = tests::session_command(&prefix, &session, small_learner_config(&dir, 3));
    let (status, out) = Proc::spawn(learner).finish(Duration::from_secs(300));
    assert!(status.success(), "{out}");
    assert!(out.contains("| RLHF (ours) |"), "{out}");
    let description: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(session.join("description.json")).unwrap())
            .unwrap();
    assert_eq!(description["backend"], "ur", "{description}");
    // The images came through the camera topic, one per viewpoint: every
    // two colour images differ (a stale frame served twice would not).
    let caps: Vec<_> = captures(&session)
        .into_iter()
        .filter(|(name, _)| !name.ends_with("-roi.png"))
        .collect();
    assert!(caps.len() >= 12, "{} captures", caps.len());
    for (i, a) in caps.iter().enumerate() {
        for b in &caps[i + 1..] {
            assert!(a.1 != b.1, "{} and {} are the same image", a.0, b.0);
        }
    }
    control.signal(libc::SIGINT);
    let (status, out) = control.finish(Duration::from_secs(10));
    assert!(status.success(), "{out}");
    assert!(
        out.contains("skipping joint states that lack the UR joints"),
        "the gripper's joint states went unnoticed: {out}"
    );
    sim.signal(libc::SIGINT);
    let (_, out) = sim.finish(Duration::from_secs(10));
    assert!(out.contains("sim-arm stopped"), "{out}");
    // What the driver executed, as sim-arm measured it from its 2 ms samples.
    let goals = executed_goals(&out);
    assert!(goals.len() >= 12, "{} goals: {out}", goals.len());
    let pi = std::f64::consts::PI;
    let max_velocity = [pi, pi, pi, 2.0 * pi, 2.0 * pi, 2.0 * pi];
    for g in &goals {
        assert_eq!(g["ended"], "succeeded", "{g}");
        for i in 0..6 {
            let a = g["peak_acceleration_rad_s2"][i].as_f64().unwrap();
            let v = g["peak_velocity_rad_s"][i].as_f64().unwrap();
            assert!(
                a <= 3.0 * 1.01,
                "joint {i} executed {a} rad/s² (limit 3): {g}"
            );
            assert!(
                v <= max_velocity[i] * 1.01,
                "joint {i} executed {v} rad/s: {g}"
            );
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// The `sim-arm executed {json}` lines: what each goal did.
fn executed_goals(out: &str) -> Vec<serde_json::Value> {
    out.lines()
        .filter_map(|l| l.split_once("sim-arm executed ").map(|(_, j)| j))
        .map(|j| serde_json::from_str(j).unwrap())
        .collect()
}

/// sim-arm with `faults`, a control node on the UR backend, and a client.
struct UrCell {
    sim: Proc,
    control: Proc,
    client: protocol::ControlClient<protocol::shm::ShmClient>,
    description: protocol::Description,
    dir: PathBuf,
    /// The driver's ROS 2 domain (sim-arm's).
    domain: u16,
}

impl UrCell {
    fn start(name: &str, salt: u32, faults: &[&str]) -> Self {
        Self::start_with(name, salt, faults, protocol::Timeouts::default())
    }

    fn start_with(name: &str, salt: u32, faults: &[&str], timeouts: protocol::Timeouts) -> Self {
        use protocol::shm::{ShmClient, ShmConfig};
        use protocol::ControlClient;
        let dir = tempdir(name);
        let domain = 200 + ((std::process::id() + salt) % 30) as u16;
        let cfg = ur_control_config(&dir, domain, 20.0);
        let mut sim = Command::new(bin("sim-arm"));
        sim.arg("--config").arg(&cfg).args(faults);
        let mut sim = Proc::spawn(sim);
        sim.wait_for_line("sim-arm ready", Duration::from_secs(30));
        let prefix = unique_prefix(name);
        let control = serve_control(&prefix, &cfg);
        let transport =
            ShmClient::connect(&ShmConfig::new(&prefix), Duration::from_secs(10)).expect("connect");
        let mut client = ControlClient::new(transport, timeouts);
        let description = client.describe().unwrap();
        assert_eq!(description.backend, "ur");
        Self {
            sim,
            control,
            client,
            description,
            dir,
            domain,
        }
    }

    fn candidate(&self, k: usize) -> u32 {
        self.description.candidates[k].id
    }

    /// Stops both processes: (control node's output, sim-arm's output).
    fn finish(self) -> (String, String) {
        drop(self.client);
        self.control.signal(libc::SIGINT);
        let (_, control) = self.control.finish(Duration::from_secs(10));
        self.sim.signal(libc::SIGINT);
        let (_, sim) = self.sim.finish(Duration::from_secs(10));
        let _ = std::fs::remove_dir_all(&self.dir);
        (control, sim)
    }
}

#[test]
fn a_stalled_goal_is_cancelled_and_the_arm_is_at_rest_before_the_error_returns() {
    let mut cell = UrCell::start("ur-stall", 3, &["--stall-goal", "2"]);
    cell.client
        .move_and_capture(cell.candidate(0))
        .expect("goal 1 runs");
    match cell.client.move_and_capture(cell.candidate(1)) {
        Err(protocol::ControlError::Timeout { what, .. }) => assert!(
            what.contains("no progress")
                && what.contains("the goal was cancelled and the arm is at rest"),
            "{what}"
        ),
        other => panic!("expected a Timeout for the stalled goal, got {other:?}"),
    }
    // The driver saw the cancel, and the next move plans from where the arm stopped.
    let third = cell
        .client
        .move_and_capture(cell.candidate(2))
        .expect("goal 3 runs");
    assert_eq!(third.meta.viewpoint_id, cell.candidate(2));
    let (_, sim) = cell.finish();
    assert!(sim.contains("sim-arm goal 2 canceled"), "{sim}");
    let goals = executed_goals(&sim);
    assert_eq!(goals.len(), 3, "{sim}");
    assert_eq!(goals[1]["ended"], "canceled");
}

#[test]
fn a_move_still_running_at_the_learners_deadline_is_cancelled_on_the_driver() {
    // The learner waits 6 s for a move: the control node cancels at 3 s.
    let timeouts = protocol::Timeouts {
        move_and_capture: Duration::from_secs(6),
        ..protocol::Timeouts::default()
    };
    let mut cell = UrCell::start_with("ur-deadline", 11, &["--stall-goal", "1"], timeouts);
    let asked = std::time::Instant::now();
    match cell.client.move_and_capture(cell.candidate(0)) {
        Err(protocol::ControlError::Timeout { what, .. }) => assert!(
            what.contains("learner's deadline")
                && what.contains("the goal was cancelled and the arm is at rest"),
            "{what}"
        ),
        other => panic!("expected the control node's Timeout, got {other:?}"),
    }
    // The control node answered (cancelled, at rest) before the learner gave up.
    assert!(
        asked.elapsed() < Duration::from_secs(6),
        "{:?}",
        asked.elapsed()
    );
    let next = cell
        .client
        .move_and_capture(cell.candidate(1))
        .expect("the next move runs");
    assert_eq!(next.meta.viewpoint_id, cell.candidate(1));
    let (_, sim) = cell.finish();
    assert!(sim.contains("sim-arm goal 1 canceled"), "{sim}");
    assert_eq!(executed_goals(&sim).len(), 2, "{sim}");
}

#[test]
fn ctrl_c_of_the_control_node_mid_move_cancels_the_goal_before_it_exits() {
    let UrCell {
        mut sim,
        control,
        mut client,
        description,
        dir,
        ..
    } = UrCell::start("ur-sigint", 13, &["--stall-goal", "1"]);
    let id = description.candidates[0].id;
    let mover = std::thread::spawn(move || client.move_and_capture(id));
    sim.wait_for_line("sim-arm goal 1 accepted", Duration::from_secs(20));
    let t = std::time::Instant::now();
    control.signal(libc::SIGINT);
    let (status, out) = control.finish(Duration::from_secs(20));
    assert!(status.success(), "{out}");
    assert!(
        t.elapsed() < Duration::from_secs(6),
        "stopped after {:?}",
        t.elapsed()
    );
    assert!(
        out.contains("the control node is stopping")
            && out.contains("the goal was cancelled and the arm is at rest"),
        "{out}"
    );
    // The learner hears of it, one way or the other, and is not left hanging.
    assert!(mover.join().unwrap().is_err());
    sim.signal(libc::SIGINT);
    let (_, sim_out) = sim.finish(Duration::from_secs(10));
    assert!(sim_out.contains("sim-arm goal 1 canceled"), "{sim_out}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn stale_joint_states_are_refused_by_their_stamp_and_nothing_moves() {
    // The default staleness limit (1 s).
    let mut cell = UrCell::start("ur-stale", 5, &["--silence-joints-after", "1"]);
    cell.client
        .move_and_capture(cell.candidate(0))
        .expect("goal 1 runs");
    // The driver falls silent a second later, while the arm is idle; its last state stays queued.
    std::thread::sleep(Duration::from_secs(3));
    match cell.client.move_and_capture(cell.candidate(1)) {
        Err(protocol::ControlError::ArmFault { reason }) => {
            assert!(
                reason.contains("s old") && reason.contains("driver"),
                "{reason}"
            )
        }
        other => panic!("expected an ArmFault for stale joint states, got {other:?}"),
    }
    let (_, sim) = cell.finish();
    assert_eq!(
        executed_goals(&sim).len(),
        1,
        "a goal was sent from a stale state: {sim}"
    );
}

/// Issue 35, finding 2: the UR backend kept the last `JointState` of any
/// writer, so a forged state at P′ had a path checked from P′ while the
/// controller moved the arm from P (and a forged image could be captured).
/// A second participant on the driver's domain publishes the UR joints at
/// 1 kHz, far from the arm, and white images at 60 Hz, stamped now: the
/// backend uses only the writers it found at start (the driver's), the
/// captures are the arm's, and the log names the second writer.
#[test]
fn a_second_writer_of_joint_states_and_images_is_not_used() {
    use protocol::ros::{Header, JointState, RosImage, Time};
    use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
    use std::sync::Arc;
    let mut cell = UrCell::start("ur-forged-states", 19, &[]);
    let names: Vec<String> = cell
        .description
        .joints
        .iter()
        .map(|j| j.name.clone())
        .collect();
    let (w, h) = (
        cell.description.intrinsics.width,
        cell.description.intrinsics.height,
    );
    const FORGED_Q: f64 = 0.1;
    let stop = Arc::new(AtomicBool::new(false));
    let sent = Arc::new(AtomicU64::new(0));
    let forger = {
        let (stop, sent, domain) = (stop.clone(), sent.clone(), cell.domain);
        std::thread::spawn(move || {
            let config = protocol::ros2::Ros2Config::loopback(domain, "/forger");
            let (_context, mut node) = protocol::ros2::join(&config, "forger").unwrap();
            let joints: ros2_client::Publisher<JointState> = protocol::ros2::publisher(
                &mut node,
                protocol::ros::JOINT_STATES_TOPIC,
                ("sensor_msgs", "JointState"),
                protocol::ros2::reliable(10),
            )
            .unwrap();
            let images: ros2_client::Publisher<RosImage> = protocol::ros2::publisher(
                &mut node,
                protocol::ros::IMAGE_TOPIC,
                ("sensor_msgs", "Image"),
                protocol::ros2::best_effort(),
            )
            .unwrap();
            let mut i = 0u64;
            while !stop.load(Ordering::Relaxed) {
                let header = Header {
                    stamp: Time::now(),
                    frame_id: String::new(),
                };
                let _ = joints.publish(JointState {
                    header: header.clone(),
                    name: names.clone(),
                    position: vec![FORGED_Q; names.len()],
                    velocity: vec![0.0; names.len()],
                    effort: vec![],
                });
                if i.is_multiple_of(16) {
                    let _ = images.publish(RosImage {
                        header,
                        height: h,
                        width: w,
                        encoding: "rgb8".into(),
                        is_bigendian: 0,
                        step: w * 3,
                        data: vec![255; (w * h * 3) as usize],
                    });
                }
                i += 1;
                sent.store(i, Ordering::Relaxed);
                std::thread::sleep(Duration::from_millis(1));
            }
        })
    };
    // Discovery of the forger's writers by the backend's readers.
    std::thread::sleep(Duration::from_secs(2));
    for k in 1..=3 {
        let c = cell
            .client
            .move_and_capture(cell.candidate(k))
            .unwrap_or_else(|e| panic!("capture {k} under forged states: {e}"));
        let off = c
            .meta
            .joint_positions
            .iter()
            .map(|q| (q - FORGED_Q).abs())
            .fold(0.0, f64::max);
        assert!(
            off > 0.05,
            "capture {k} has the forged joints: {:?}",
            c.meta.joint_positions
        );
        assert!(
            c.image.data.iter().any(|&b| b != 255),
            "capture {k} is the forged all-white image"
        );
    }
    stop.store(true, Ordering::Relaxed);
    forger.join().unwrap();
    assert!(
        sent.load(Ordering::Relaxed) > 1000,
        "the forger sent too little"
    );
    let (control, sim) = cell.finish();
    assert!(
        control.contains("a second writer publishes here") && control.contains("/joint_states"),
        "{control}"
    );
    assert!(
        control.contains(protocol::ros::IMAGE_TOPIC),
        "the forged images went unnoticed: {control}"
    );
    let goals = executed_goals(&sim);
    assert_eq!(goals.len(), 3, "{sim}");
    for g in &goals {
        assert_eq!(g["ended"], "succeeded", "{g}");
    }
}

#[test]
fn a_malformed_camera_image_is_an_error_not_a_crash() {
    let mut cell = UrCell::start("ur-badimg", 9, &["--bad-image-after", "2"]);
    cell.client
        .move_and_capture(cell.candidate(0))
        .expect("goal 1 runs");
    match cell.client.move_and_capture(cell.candidate(1)) {
        Err(protocol::ControlError::Malformed { reason }) => {
            assert!(
                reason.contains("step") && reason.contains("rgb8"),
                "{reason}"
            )
        }
        other => panic!("expected Malformed for the overflowing image, got {other:?}"),
    }
    // Still serving.
    let alive = cell.client.liveness().expect("the control node survived");
    assert!(alive.requests_served >= 3);
    let (control, _) = cell.finish();
    assert!(!control.contains("panicked"), "{control}");
}

#[test]
fn ur_backend_without_a_driver_names_the_missing_topic() {
    let dir = tempdir("ur-missing");
    let domain = 200 + ((std::process::id() + 13) % 30) as u16;
    let cfg = ur_control_config(&dir, domain, 2.0);
    let mut control = Command::new(bin("control-node"));
    control
        .args(["serve", "--prefix", &unique_prefix("urmiss"), "--config"])
        .arg(&cfg);
    let (status, out) = Proc::spawn(control).finish(Duration::from_secs(30));
    assert_eq!(status.code(), Some(2), "{out}");
    assert!(
        out.contains("no sensor_msgs/msg/JointState of the UR joints on /joint_states within 2 s")
            && out.contains("ur_robot_driver"),
        "{out}"
    );
}

/// A peer on our heartbeat topic: `type_name` as the DDS type, `Short` as the payload.
fn fake_heartbeat_peer(
    config: &protocol::ros2::Ros2Config,
    type_pkg: &str,
    type_name: &str,
) -> (ros2_client::Node, ros2_client::Publisher<Short>) {
    let (_ctx, mut node) = protocol::ros2::join(config, "impostor").unwrap();
    let topic = node
        .create_topic(
            &ros2_client::Name::new(&config.namespace, "heartbeat").unwrap(),
            ros2_client::MessageTypeName::new(type_pkg, type_name),
            &protocol::ros2::best_effort(),
        )
        .unwrap();
    let p = node
        .create_publisher::<Short>(&topic, Some(protocol::ros2::best_effort()))
        .unwrap();
    (node, p)
}

#[derive(serde::Serialize)]
struct Short {
    x: u8,
}

/// Connects to `config` while an impostor publishes `Short` on its heartbeat
/// topic with DDS type `type_pkg/type_name`; the connect error.
fn connect_beside_impostor(
    config: &protocol::ros2::Ros2Config,
    type_pkg: &str,
    type_name: &str,
    wait: Duration,
) -> String {
    let (_node, publisher) = fake_heartbeat_peer(config, type_pkg, type_name);
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let s2 = stop.clone();
    let pump = std::thread::spawn(move || {
        while !s2.load(std::sync::atomic::Ordering::Relaxed) {
            let _ = publisher.publish(Short { x: 1 });
            std::thread::sleep(Duration::from_millis(50));
        }
    });
    let err = protocol::ros2::Ros2Client::connect(config, wait)
        .err()
        .expect("an impostor is not a control node")
        .to_string();
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    pump.join().unwrap();
    err
}

#[test]
fn wrong_interface_type_and_undecodable_messages_are_named_not_hung() {
    use protocol::ros2::Ros2Config;
    // A peer offering another type on our heartbeat topic (RustDDS matches by
    // name only, so its samples arrive): the error names its type and the topic.
    let config = Ros2Config::loopback(test_ros_domain(), unique_namespace("wrongtype"));
    let t = std::time::Instant::now();
    let err = connect_beside_impostor(&config, "std_msgs", "String", Duration::from_secs(2));
    assert!(
        t.elapsed() < Duration::from_secs(5),
        "took {:?}",
        t.elapsed()
    );
    assert!(
        err.contains("a peer offers type 'std_msgs::msg::dds_::String_'")
            && err.contains("prefview_interfaces::msg::dds_::Heartbeat_")
            && err.contains(&format!("{}/heartbeat", config.namespace)),
        "{err}"
    );

    // Our type name, but a payload that is not a Heartbeat: Malformed, naming the topic.
    let config = Ros2Config::loopback(test_ros_domain(), unique_namespace("undecodable"));
    let err = connect_beside_impostor(
        &config,
        "prefview_interfaces",
        "Heartbeat",
        Duration::from_secs(5),
    );
    assert!(
        err.contains("does not decode as prefview_interfaces/msg/Heartbeat")
            && err.contains(&format!("{}/heartbeat", config.namespace)),
        "{err}"
    );
}

/// Issue 35: one undecodable sample on the heartbeat topic ended the
/// learner's call (Malformed), so any peer on the domain could end a
/// session. A third participant floods the topic with garbage of our type
/// name at 1 kHz beside a real control node: every call is answered.
#[test]
fn garbage_on_the_heartbeat_topic_is_dropped_and_the_calls_go_on() {
    use protocol::ros2::{Ros2Client, Ros2Config};
    use protocol::{ControlClient, Timeouts};
    let config = Ros2Config::loopback(test_ros_domain(), unique_namespace("garbage"));
    let domain = config.domain_id.to_string();
    let mut peer = Command::new(bin("conformance-peer"));
    peer.args(["ros2", &domain, &config.namespace]);
    let mut peer = Proc::spawn(peer);
    peer.wait_for_line("ready on", Duration::from_secs(20));
    let (_node, publisher) = fake_heartbeat_peer(&config, "prefview_interfaces", "Heartbeat");
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let s2 = stop.clone();
    let flood = std::thread::spawn(move || {
        let mut sent = 0u64;
        while !s2.load(std::sync::atomic::Ordering::Relaxed) {
            let _ = publisher.publish(Short { x: 1 });
            sent += 1;
            std::thread::sleep(Duration::from_millis(1));
        }
        sent
    });
    // Let the flood match before the learner joins, so it meets it from the start.
    std::thread::sleep(Duration::from_millis(500));
    let t =
        Ros2Client::connect(&config, Duration::from_secs(20)).expect("connects beside the flood");
    let mut client = ControlClient::new(t, Timeouts::default());
    for i in 0..20 {
        client
            .describe()
            .unwrap_or_else(|e| panic!("call {i} beside the flood: {e}"));
        std::thread::sleep(Duration::from_millis(50));
    }
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let sent = flood.join().unwrap();
    assert!(sent > 500, "the flood sent only {sent} samples");
}

#[test]
fn ur_backend_reports_a_protective_stop_as_an_arm_fault_and_recovers() {
    use protocol::ControlError;
    let mut cell = UrCell::start("ur-abort", 7, &["--abort-goal", "2", "--error-code", "-4"]);
    let (client, d) = (&mut cell.client, cell.description.clone());
    let first = client
        .move_and_capture(d.candidates[0].id)
        .expect("goal 1 runs");
    match client.move_and_capture(d.candidates[1].id) {
        Err(ControlError::ArmFault { reason }) => assert!(
            reason.contains("Aborted")
                && reason.contains("error code -4")
                && reason.contains("PATH_TOLERANCE_VIOLATED")
                && reason.contains("injected fault")
                && reason.contains("the arm is at rest"),
            "{reason}"
        ),
        other => panic!("expected ArmFault for the aborted goal, got {other:?}"),
    }
    // The arm stopped halfway: the next goal plans from there and runs.
    let third = client
        .move_and_capture(d.candidates[2].id)
        .expect("goal 3 runs");
    assert_ne!(first.meta.joint_positions, third.meta.joint_positions);
    assert_eq!(third.meta.viewpoint_id, d.candidates[2].id);
    cell.finish();
}

const SEP: &str =
    "================================================================================\n";

fn with_deps(main: &str, deps: &[(&str, &str)]) -> String {
    let mut s = main.to_string();
    for (name, text) in deps {
        s.push_str(&format!("{SEP}MSG: {name}\n{text}"));
    }
    s
}

fn entry<T: serde::Serialize>(name: &str, definition: String, value: &T) -> serde_json::Value {
    let hex: String = protocol::ros::to_cdr(value)[..]
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect();
    serde_json::json!({"name": name, "definition": definition, "cdr_hex": hex,
        "value": serde_json::to_value(value).unwrap()})
}

/// Our wire messages, decoded and re-encoded by another CDR implementation
/// (mcap-ros2-support, PyPI) that knows only the interface definitions' text:
/// the shipped prefview_interfaces files, and control_msgs' FollowJointTrajectory.
#[test]
fn wire_messages_agree_byte_for_byte_with_an_independent_cdr_codec() {
    use control_node::driver_msgs::*;
    use protocol::ros::{Header, RosImage, RosMessage, Time};
    use protocol::ros2::{ControlRequest, ControlResponse, Heartbeat};
    let pkg = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/ros2/prefview_interfaces");
    let time = ("builtin_interfaces/Time", "int32 sec\nuint32 nanosec\n");
    let heartbeat_msg = std::fs::read_to_string(pkg.join("msg/Heartbeat.msg")).unwrap();
    let srv = std::fs::read_to_string(pkg.join("srv/Control.srv")).unwrap();
    let (req, resp) = srv.split_once("\n---\n").unwrap();
    let image_def = format!("{SEP}MSG: sensor_msgs/Image\n{}", RosImage::definition());

    let image = RosImage {
        header: Header {
            stamp: Time::from_ns(1_700_000_000_123_456_789),
            frame_id: "camera_color_optical_frame".into(),
        },
        height: 2,
        width: 3,
        encoding: "rgb8".into(),
        is_bigendian: 0,
        step: 9,
        data: (0..18).collect(),
    };
    let mut mask = image.clone();
    mask.encoding = "mono8".into();
    mask.step = 3;
    mask.data = vec![0, 255, 0, 255, 0, 255];
    let point = |t: f64, q: f64| JointTrajectoryPoint {
        positions: vec![q, -1.5, 1.2, -0.1, 1.57, q / 2.0],
        velocities: vec![0.0; 6],
        accelerations: vec![],
        effort: vec![],
        time_from_start: RosDuration::from_secs_f64(t),
    };
    let names: Vec<String> = [
        "shoulder_pan_joint",
        "shoulder_lift_joint",
        "elbow_joint",
        "wrist_1_joint",
        "wrist_2_joint",
        "wrist_3_joint",
    ]
    .map(String::from)
    .to_vec();
    let goal = FollowJointTrajectoryGoal {
        trajectory: RosJointTrajectory {
            header: Header::default(),
            joint_names: names.clone(),
            points: vec![point(0.0, 0.1), point(0.75, 0.4), point(1.5, 0.7)],
        },
        goal_tolerance: vec![JointTolerance {
            name: "elbow_joint".into(),
            position: 0.01,
            velocity: 0.0,
            acceleration: 0.0,
        }],
        goal_time_tolerance: RosDuration::from_secs_f64(0.5),
        ..Default::default()
    };
    let feedback = FollowJointTrajectoryFeedback {
        joint_names: names,
        actual: point(0.75, 0.4),
        ..Default::default()
    };
    let duration = ("builtin_interfaces/Duration", "int32 sec\nuint32 nanosec\n");
    let header = (
        "std_msgs/Header",
        "builtin_interfaces/Time stamp\nstring frame_id\n",
    );
    let vector3 = ("geometry_msgs/Vector3", "float64 x\nfloat64 y\nfloat64 z\n");
    let quaternion = (
        "geometry_msgs/Quaternion",
        "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n",
    );
    let transform = (
        "geometry_msgs/Transform",
        "Vector3 translation\nQuaternion rotation\n",
    );
    let twist = ("geometry_msgs/Twist", "Vector3 linear\nVector3 angular\n");
    let jtp = ("trajectory_msgs/JointTrajectoryPoint", "float64[] positions\nfloat64[] velocities\nfloat64[] accelerations\nfloat64[] effort\nbuiltin_interfaces/Duration time_from_start\n");
    let mdjtp = ("trajectory_msgs/MultiDOFJointTrajectoryPoint", "geometry_msgs/Transform[] transforms\ngeometry_msgs/Twist[] velocities\ngeometry_msgs/Twist[] accelerations\nbuiltin_interfaces/Duration time_from_start\n");
    let goal_def = with_deps(
        "trajectory_msgs/JointTrajectory trajectory\ntrajectory_msgs/MultiDOFJointTrajectory multi_dof_trajectory\nJointTolerance[] path_tolerance\nJointComponentTolerance[] component_path_tolerance\nJointTolerance[] goal_tolerance\nJointComponentTolerance[] component_goal_tolerance\nbuiltin_interfaces/Duration goal_time_tolerance\n",
        &[
            ("trajectory_msgs/JointTrajectory", "std_msgs/Header header\nstring[] joint_names\nJointTrajectoryPoint[] points\n"),
            header,
            time,
            jtp,
            duration,
            ("trajectory_msgs/MultiDOFJointTrajectory", "std_msgs/Header header\nstring[] joint_names\nMultiDOFJointTrajectoryPoint[] points\n"),
            mdjtp,
            transform,
            vector3,
            quaternion,
            twist,
            ("control_msgs/JointTolerance", "string name\nfloat64 position\nfloat64 velocity\nfloat64 acceleration\n"),
            ("control_msgs/JointComponentTolerance", "uint16 X_AXIS=1\nuint16 Y_AXIS=2\nuint16 Z_AXIS=3\nuint16 TRANSLATION=4\nuint16 ROTATION=5\nstring joint_name\nuint16 component\nfloat64 position\nfloat64 velocity\nfloat64 acceleration\n"),
        ],
    );
    let feedback_def = with_deps(
        "std_msgs/Header header\nstring[] joint_names\ntrajectory_msgs/JointTrajectoryPoint desired\ntrajectory_msgs/JointTrajectoryPoint actual\ntrajectory_msgs/JointTrajectoryPoint error\nstring[] multi_dof_joint_names\ntrajectory_msgs/MultiDOFJointTrajectoryPoint multi_dof_desired\ntrajectory_msgs/MultiDOFJointTrajectoryPoint multi_dof_actual\ntrajectory_msgs/MultiDOFJointTrajectoryPoint multi_dof_error\n",
        &[header, time, jtp, duration, mdjtp, transform, vector3, quaternion, twist],
    );
    let manifest = serde_json::json!([
        entry(
            "prefview_interfaces/msg/Heartbeat",
            with_deps(&heartbeat_msg, &[time]),
            &Heartbeat {
                stamp: Time::from_ns(1_700_000_000_000_000_001),
                node: "/prefview/control_node".into(),
                instance_id: u64::MAX - 3,
                period_ms: 100,
                last_client_id: 0x1234_5678_9abc_def0,
                last_request_id: 42,
                requests_received: 43,
                auth: (0..64).collect(),
            }
        ),
        entry(
            "prefview_interfaces/srv/Control_Request",
            req.to_string(),
            &ControlRequest {
                client_id: 7,
                request_id: 8,
                request: "move_and_capture".into(),
                viewpoint_id: 12,
                timeout_ms: 60_000,
                auth: (0..32).collect(),
            }
        ),
        entry(
            "prefview_interfaces/srv/Control_Response",
            format!("{resp}{image_def}"),
            &ControlResponse {
                client_id: 7,
                request_id: 8,
                ok: true,
                text: "captured viewpoint 12".into(),
                reply: vec![1, 2, 3, 250],
                image,
                roi_mask: mask,
                auth: (100..132).collect(),
            }
        ),
        entry("control_msgs/action/FollowJointTrajectory_Goal", goal_def, &goal),
        entry(
            "control_msgs/action/FollowJointTrajectory_Result",
            "int32 SUCCESSFUL=0\nint32 INVALID_GOAL=-1\nint32 INVALID_JOINTS=-2\nint32 OLD_HEADER_TIMESTAMP=-3\nint32 PATH_TOLERANCE_VIOLATED=-4\nint32 GOAL_TOLERANCE_VIOLATED=-5\nint32 error_code\nstring error_string\n".into(),
            &FollowJointTrajectoryResult {
                error_code: -4,
                error_string: "protective stop".into(),
            }
        ),
        entry("control_msgs/action/FollowJointTrajectory_Feedback", feedback_def, &feedback),
    ]);
    let dir = tempdir("cdr");
    let path = dir.join("manifest.json");
    std::fs::write(&path, serde_json::to_string_pretty(&manifest).unwrap()).unwrap();
    let out = Command::new(tests::python())
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("python/check_cdr.py"))
        .arg(&path)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains("\"messages\": 6"), "{stdout}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn second_control_node_in_the_same_namespace_is_refused() {
    let ns = unique_namespace("busy");
    let domain = test_ros_domain().to_string();
    let mut first = Command::new(bin("conformance-peer"));
    first.args(["ros2", &domain, &ns]);
    let mut first = Proc::spawn(first);
    first.wait_for_line("ready on", Duration::from_secs(20));
    let mut second = Command::new(bin("conformance-peer"));
    second.args(["ros2", &domain, &ns]);
    let (status, out) = Proc::spawn(second).finish(Duration::from_secs(20));
    assert_eq!(status.code(), Some(2), "{out}");
    assert!(
        out.contains("bind failed: busy") && out.contains("already serves") && out.contains(&ns),
        "{out}"
    );
    // Another namespace on the same domain is fine.
    let mut other = Command::new(bin("conformance-peer"));
    other.args(["ros2", &domain, &format!("{ns}_other")]);
    Proc::spawn(other).wait_for_line("ready on", Duration::from_secs(20));
}

/// A control node killed and started again, over ROS 2 on loopback: the
/// learner's end carries on at once. The dead node's request reader stays
/// matched, never acknowledging, until its discovery lease ends (50 s in
/// RustDDS), so every request after the restart stays unacknowledged by it:
/// with a send window of 8 the 9th blocked and failed ("WouldBlock", seen in
/// the two-host compose test). 20 captures must come within 40 s.
#[test]
fn a_restarted_control_node_serves_on_while_the_dead_one_is_still_matched() {
    use protocol::ros2::{Ros2Client, Ros2Config};
    use protocol::{ControlClient, ControlError, Timeouts};
    let dir = tempdir("ros2-restart");
    let namespace = unique_namespace("ros2-restart");
    let domain = test_ros_domain();
    let mut config = tests::small_control(0.0);
    with_ros2(&mut config.ros2, domain, &namespace, "127.0.0.1");
    let control = tests::write_config(&dir.join("control.toml"), &config);
    let start = || {
        let mut c = Command::new(bin("control-node"));
        c.args(["serve", "--transport", "ros2", "--config"])
            .arg(&control);
        let mut p = Proc::spawn(c);
        p.wait_for_line("serving over ROS 2", Duration::from_secs(30));
        p
    };
    let mut first = start();
    let t = Ros2Client::connect(
        &Ros2Config::loopback(domain, namespace.clone()),
        Duration::from_secs(30),
    )
    .unwrap();
    let mut client = ControlClient::new(t, Timeouts::default());
    let ids: Vec<u32> = client
        .describe()
        .unwrap()
        .candidates
        .iter()
        .map(|c| c.id)
        .collect();
    client.move_and_capture(ids[0]).unwrap();
    first.child.kill().unwrap();
    first.child.wait().unwrap();
    let mut second = start();
    let started = std::time::Instant::now();
    let mut done = 0;
    let mut paused = 0;
    while done < 20 {
        assert!(
            started.elapsed() < Duration::from_secs(40),
            "{done} of 20 captures in 40 s after the restart ({paused} refused as gone)"
        );
        match client.move_and_capture(ids[(done + 1) % ids.len()]) {
            Ok(_) => done += 1,
            Err(ControlError::PeerGone { .. }) | Err(ControlError::Timeout { .. }) => {
                paused += 1;
                std::thread::sleep(Duration::from_millis(200));
            }
            Err(e) => panic!("capture {done} after the restart: {e}"),
        }
    }
    println!(
        "20 captures {:.1} s after the restart ({paused} refused while it started)",
        started.elapsed().as_secs_f64()
    );
    second.poll_lines();
    let _ = std::fs::remove_dir_all(&dir);
}
