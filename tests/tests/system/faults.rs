//! The fault matrix, bounded: both nodes as real processes over iceoryx2
//! (`learner-node session` + `control-node serve`), hit by hangs (SIGSTOP of
//! either node, shorter and longer than `link.move_timeout_s`) and by SIGKILL
//! of the learner, the control node or both at seeded random moments of a
//! session, restarted each time; the kills also over ROS 2 (loopback, signed
//! with a cell key). After every case:
//!
//! - the session completes, with exactly the configured questions answered;
//! - every answer in the store is in the recording once, and no other;
//! - no PrefView process of the case is left running;
//! - no iceoryx2 resource is left in /dev/shm or /tmp/iceoryx2 once both
//!   nodes have exited.
//!
//! The seed is printed; `PREFVIEW_FAULT_SEED=N` replays a run and
//! `PREFVIEW_FAULT_KILLS=N` sets how many kills the random case makes
//! (default 6).

use std::collections::BTreeSet;
use std::path::PathBuf;
use std::process::Command;
use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use tests::{
    bin, serve_control, small_control, small_learner, tempdir, unique_prefix, write_config, Proc,
};

/// The iceoryx2 files of one domain: its shared memory in /dev/shm and its
/// state under /tmp/iceoryx2, every file named with the domain's prefix.
/// Not the domain's global management segment (`*.global_mgmt`), which
/// iceoryx2 makes once per domain and keeps: the case removes it at its end.
fn iceoryx2_files(domain: &str) -> BTreeSet<PathBuf> {
    let mut out = BTreeSet::new();
    let mut todo = vec![PathBuf::from("/dev/shm"), PathBuf::from("/tmp/iceoryx2")];
    while let Some(d) = todo.pop() {
        for e in std::fs::read_dir(&d).into_iter().flatten().flatten() {
            let p = e.path();
            if p.is_dir() {
                todo.push(p);
            } else if p.file_name().is_some_and(|n| {
                let n = n.to_string_lossy();
                n.starts_with(domain) && !n.ends_with(".global_mgmt")
            }) {
                out.insert(p);
            }
        }
    }
    out
}

struct Case {
    name: String,
    dir: PathBuf,
    prefix: String,
    /// The case's own iceoryx2 domain: its leftovers are told apart from
    /// those of the tests running beside it.
    domain: String,
    control_cfg: PathBuf,
    learner_cfg: PathBuf,
    before: BTreeSet<PathBuf>,
    /// What each learner run printed, for the failure message.
    log: Vec<String>,
}

impl Case {
    /// A case in a folder and iceoryx2 domain of its own; `move_timeout_s`
    /// overrides the learner's `link.move_timeout_s`.
    fn new(name: &str, time_scale: f64, move_timeout_s: Option<f64>) -> Case {
        Self::over(name, time_scale, move_timeout_s, false)
    }

    /// [`Case::new`], over ROS 2 on loopback (a namespace of its own, the
    /// requests, replies and heartbeats signed with a cell key) when `ros2`.
    fn over(name: &str, time_scale: f64, move_timeout_s: Option<f64>, ros2: bool) -> Case {
        let dir = tempdir(&format!("faults-{name}"));
        let prefix = unique_prefix(&format!("faults-{name}"));
        let domain = format!(
            "pvf{}_",
            prefix.rsplit('/').next().unwrap().replace('-', "")
        );
        let mut learner = small_learner(3);
        learner.link.domain = domain.clone();
        if let Some(t) = move_timeout_s {
            learner.link.move_timeout_s = t;
        }
        let mut control = small_control(time_scale);
        control.shm.domain = domain.clone();
        if ros2 {
            let key = dir.join("cell.key");
            protocol::auth::CellKeys::generate(&key).unwrap();
            let ns = tests::unique_namespace(&format!("faults-{name}"));
            for (link, section) in [
                (&mut learner.link.transport, &mut learner.ros2),
                (&mut control.link.transport, &mut control.ros2),
            ] {
                *link = protocol::settings::TransportKind::Ros2;
                section.domain_id = Some(tests::test_ros_domain());
                section.namespace = ns.clone();
                section.interfaces = vec!["127.0.0.1".parse().unwrap()];
                section.key_file = Some(key.clone());
            }
        }
        let learner_cfg = write_config(&dir.join("learner.toml"), &learner);
        let control_cfg = write_config(&dir.join("control.toml"), &control);
        Case {
            name: name.into(),
            prefix,
            before: iceoryx2_files(&domain),
            domain,
            control_cfg,
            learner_cfg,
            log: vec![],
            dir,
        }
    }

    fn session(&self) -> PathBuf {
        self.dir.join("s")
    }

    fn control(&self) -> Proc {
        serve_control(&self.prefix, &self.control_cfg)
    }

    fn learner(&self) -> Proc {
        let mut c = Command::new(bin("learner-node"));
        c.args(["session", "--prefix", &self.prefix, "--session-dir"])
            .arg(self.session())
            .arg("--config")
            .arg(&self.learner_cfg);
        Proc::spawn(c)
    }

    /// Runs the learner to its end (restarting it once if a fault made it
    /// give up) and checks everything the matrix promises.
    fn complete(&mut self, learner: Proc, control: Proc) {
        let (status, out) = learner.finish(Duration::from_secs(300));
        self.log.push(out);
        if !status.success() {
            let (status, out) = self.learner().finish(Duration::from_secs(300));
            self.log.push(out);
            assert!(
                status.success(),
                "{}: the restarted session failed:\n{}",
                self.name,
                self.log.join("\n----\n")
            );
        }
        control.signal(libc::SIGTERM);
        let (status, out) = control.finish(Duration::from_secs(30));
        assert!(
            status.success(),
            "{}: the control node did not stop cleanly: {out}",
            self.name
        );
        self.check();
    }

    fn check(&self) {
        let report = tests::report(&self.session());
        // small_learner_config: 4 initial questions, then 2 in its one round.
        assert_eq!(report.preference_queries, 6, "{}: {report:?}", self.name);
        let (stored, recorded) = tests::answers_stored_and_recorded(&self.session());
        assert_eq!(stored.len(), 6, "{}: {stored:?}", self.name);
        let unique: BTreeSet<_> = recorded.iter().collect();
        assert_eq!(
            unique.len(),
            recorded.len(),
            "{}: an answer recorded twice: {recorded:?}",
            self.name
        );
        assert_eq!(
            unique,
            stored.iter().collect::<BTreeSet<_>>(),
            "{}: the store and the recording disagree",
            self.name
        );
        // No process of this case left (their command lines name its folder).
        let left = Command::new("pgrep")
            .args(["-f", &self.dir.to_string_lossy()])
            .output()
            .unwrap();
        assert!(
            left.stdout.is_empty(),
            "{}: still running: {}",
            self.name,
            String::from_utf8_lossy(&left.stdout)
        );
        // Nothing of iceoryx2's left behind once both nodes are gone.
        let deadline = Instant::now() + Duration::from_secs(5);
        loop {
            let new: Vec<_> = iceoryx2_files(&self.domain)
                .difference(&self.before)
                .cloned()
                .collect();
            if new.is_empty() {
                break;
            }
            assert!(
                Instant::now() < deadline,
                "{}: iceoryx2 resources left after both nodes exited: {new:?}",
                self.name
            );
            std::thread::sleep(Duration::from_millis(200));
        }
        // The domain was the case's alone: nothing of it stays on the machine.
        for e in std::fs::read_dir("/dev/shm")
            .into_iter()
            .flatten()
            .flatten()
        {
            if e.file_name().to_string_lossy().starts_with(&self.domain) {
                let _ = std::fs::remove_file(e.path());
            }
        }
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

fn stop(p: &Proc, sig: i32) {
    unsafe {
        libc::kill(p.child.id() as i32, sig);
    }
}

#[test]
fn a_control_node_stopped_shorter_than_the_move_timeout_delays_the_session_only() {
    let mut case = Case::new("stop-short", 0.3, None);
    let control = case.control();
    let learner = case.learner();
    tests::wait_for_captures(&case.session(), 2, Duration::from_secs(60));
    stop(&control, libc::SIGSTOP);
    std::thread::sleep(Duration::from_secs(5));
    stop(&control, libc::SIGCONT);
    case.complete(learner, control);
}

#[test]
fn a_control_node_stopped_past_the_move_timeout_pauses_the_session_until_it_continues() {
    // Moves of the simulated arm at 0.3 of real time take about a second:
    // 10 s is past any of them, and the stop lasts longer than that.
    let mut case = Case::new("stop-long", 0.3, Some(10.0));
    let control = case.control();
    let mut learner = case.learner();
    tests::wait_for_captures(&case.session(), 2, Duration::from_secs(60));
    stop(&control, libc::SIGSTOP);
    learner.wait_for_line(
        "session is paused until it is back",
        Duration::from_secs(20),
    );
    std::thread::sleep(Duration::from_secs(2));
    stop(&control, libc::SIGCONT);
    learner.wait_for_line("control node is back", Duration::from_secs(30));
    case.complete(learner, control);
}

#[test]
fn a_learner_stopped_mid_move_carries_on_when_continued() {
    let mut case = Case::new("stop-learner", 0.3, None);
    let control = case.control();
    let learner = case.learner();
    tests::wait_for_captures(&case.session(), 2, Duration::from_secs(60));
    stop(&learner, libc::SIGSTOP);
    std::thread::sleep(Duration::from_secs(4));
    stop(&learner, libc::SIGCONT);
    case.complete(learner, control);
}

/// SIGKILL of the learner, the control node or both at seeded random moments
/// (whatever stage the session is in then: exploring, reconstructing,
/// training, evaluating, writing), each restarted, until the session is done.
#[test]
fn kills_at_random_moments_never_lose_or_repeat_an_answer() {
    kill_matrix(false);
}

/// The same kills over ROS 2: a restarted control node is another instance
/// (the learner signs for it anew) and the dead one stays matched in DDS
/// until its lease ends; a restarted learner keeps its identity.
#[test]
fn kills_at_random_moments_over_ros2_never_lose_or_repeat_an_answer() {
    kill_matrix(true);
}

fn kill_matrix(ros2: bool) {
    let seed: u64 = std::env::var("PREFVIEW_FAULT_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| rand::rng().random());
    let kills: usize = std::env::var("PREFVIEW_FAULT_KILLS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(6);
    let over = if ros2 { "ROS 2" } else { "iceoryx2" };
    println!("fault matrix over {over}: seed {seed} (PREFVIEW_FAULT_SEED={seed} replays it), {kills} kills");
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    // Moves at a third of real time: a session long enough for every kill.
    let mut case = Case::over(if ros2 { "kills-ros2" } else { "kills" }, 0.3, None, ros2);
    let mut control = case.control();
    let mut learner = case.learner();
    let mut done = 0;
    let mut plan = vec![];
    while done < kills {
        let after = Duration::from_millis(rng.random_range(300..6_000));
        let who = ["learner", "control node", "both"][rng.random_range(0..3)];
        plan.push(format!("{who} at {:.1} s", after.as_secs_f64()));
        let started = Instant::now();
        while started.elapsed() < after {
            if learner.child.try_wait().unwrap().is_some() {
                break;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        if learner.child.try_wait().unwrap().is_some() {
            // The session ended before this kill: it is complete.
            break;
        }
        // Where the session was: its last line (exploring, training, ...).
        learner.poll_lines();
        let stage = learner
            .seen
            .last()
            .map(|l| {
                let msg = ["INFO ", "WARN ", "ERROR "]
                    .iter()
                    .find_map(|lvl| l.split_once(lvl).map(|(_, m)| m))
                    .unwrap_or(l);
                msg.chars().take(60).collect::<String>()
            })
            .unwrap_or_else(|| "starting".into());
        plan.last_mut().unwrap().push_str(&format!(" ({stage})"));
        let kill_learner = who != "control node";
        if kill_learner {
            learner.signal(libc::SIGKILL);
            let _ = learner.child.wait();
        }
        if who != "learner" {
            control.signal(libc::SIGKILL);
            let _ = control.finish(Duration::from_secs(10));
            control = case.control();
        }
        if kill_learner {
            let dead = std::mem::replace(&mut learner, case.learner());
            let (_, out) = dead.finish(Duration::from_secs(10));
            case.log.push(out);
        }
        done += 1;
    }
    println!("fault matrix over {over}: seed {seed}: {}", plan.join(", "));
    case.complete(learner, control);
}
