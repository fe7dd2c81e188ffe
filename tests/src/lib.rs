//! System tests of PrefView: both nodes as real processes.
//!
//! Helpers live here; the tests are in `tests/`. Every spawned process is
//! killed when its [`Proc`] is dropped, so a failing test never leaves one behind.
//! It may import every PrefView crate (it drives both nodes' binaries and
//! reads their configs and reports); no shipped crate may import it.

pub mod cdp;
pub mod docker;
pub mod forge;

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

/// A unique service prefix for one test, so parallel tests never meet.
/// A ROS 2 domain id for one test process (100..=199), so concurrent test
/// binaries rarely share discovery traffic; namespaces keep them apart anyway.
pub fn test_ros_domain() -> u16 {
    100 + (std::process::id() % 100) as u16
}

/// A ROS 2 namespace no other test uses.
pub fn unique_namespace(test: &str) -> String {
    format!("/{}", unique_prefix(test).replace(['/', '-'], "_"))
}

pub fn unique_prefix(test: &str) -> String {
    use std::sync::atomic::{AtomicU32, Ordering};
    static N: AtomicU32 = AtomicU32::new(0);
    format!(
        "prefview-test/{}-{}-{}",
        test,
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    )
}

/// The directory holding the workspace's binaries (target/debug).
pub fn bin_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("current exe");
    // target/debug/deps/<test> -> target/debug
    exe.parent()
        .and_then(Path::parent)
        .expect("target dir")
        .to_path_buf()
}

/// Path of a workspace binary; a missing one is an error naming the command
/// that builds it (`scripts/test` does, before any test runs).
pub fn bin(name: &str) -> PathBuf {
    let path = bin_dir().join(name);
    assert!(
        path.exists(),
        "{} is missing: build the workspace's binaries first with `cargo build --workspace --bins` (scripts/test does)",
        path.display()
    );
    path
}

/// `control-node serve --prefix <prefix> --config <config>`, once it serves:
/// the one way the tests start a control node of their own on iceoryx2.
pub fn serve_control(prefix: &str, config: &Path) -> Proc {
    let mut c = Command::new(bin("control-node"));
    c.args(["serve", "--prefix", prefix, "--config"])
        .arg(config);
    let mut p = Proc::spawn(c);
    // Ready when it answers, asked as a learner (or a container's
    // healthcheck) asks: `control-node ping` waits for the link and the answer.
    let ping = Command::new(bin("control-node"))
        .args(["ping", "--prefix", prefix, "--timeout-s", "60", "--config"])
        .arg(config)
        .output()
        .expect("control-node ping runs");
    if !ping.status.success() {
        p.poll_lines();
        panic!(
            "the control node on '{prefix}' did not answer a ping: {}\nits output:\n{}",
            String::from_utf8_lossy(&ping.stderr),
            p.seen.join("\n")
        );
    }
    p
}

/// A child process that is killed on drop, with its output collected line by line.
pub struct Proc {
    pub child: Child,
    lines: mpsc::Receiver<String>,
    pub seen: Vec<String>,
}

impl Proc {
    /// Spawns `cmd` with stdout and stderr captured.
    pub fn spawn(mut cmd: Command) -> Proc {
        cmd.stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .stdin(Stdio::null());
        let mut child = cmd
            .spawn()
            .unwrap_or_else(|e| panic!("cannot spawn {cmd:?}: {e}"));
        let (tx, lines) = mpsc::channel();
        for stream in [
            Box::new(child.stdout.take().unwrap()) as Box<dyn std::io::Read + Send>,
            Box::new(child.stderr.take().unwrap()),
        ] {
            let tx = tx.clone();
            std::thread::spawn(move || {
                for line in BufReader::new(stream).lines().map_while(Result::ok) {
                    let _ = tx.send(line);
                }
            });
        }
        Proc {
            child,
            lines,
            seen: Vec::new(),
        }
    }

    /// Waits until a line containing `needle` appears; panics with everything seen after `timeout`.
    pub fn wait_for_line(&mut self, needle: &str, timeout: Duration) -> String {
        let deadline = Instant::now() + timeout;
        if let Some(l) = self.seen.iter().find(|l| l.contains(needle)) {
            return l.clone();
        }
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match self.lines.recv_timeout(left) {
                Ok(line) => {
                    self.seen.push(line.clone());
                    if line.contains(needle) {
                        return line;
                    }
                }
                Err(_) => panic!(
                    "no line containing {needle:?} within {timeout:?}; output so far:\n{}",
                    self.seen.join("\n")
                ),
            }
        }
    }

    /// Takes in the lines printed so far, without waiting.
    pub fn poll_lines(&mut self) {
        while let Ok(line) = self.lines.try_recv() {
            self.seen.push(line);
        }
    }

    /// Waits for the process to exit (killing it after `timeout`) and returns its status and all output.
    pub fn finish(mut self, timeout: Duration) -> (std::process::ExitStatus, String) {
        let deadline = Instant::now() + timeout;
        let status = loop {
            if let Some(s) = self.child.try_wait().expect("try_wait") {
                break s;
            }
            if Instant::now() >= deadline {
                let _ = self.child.kill();
                let out = self.drain();
                panic!("process did not exit within {timeout:?}; output:\n{out}");
            }
            std::thread::sleep(Duration::from_millis(20));
        };
        let out = self.drain();
        (status, out)
    }

    fn drain(&mut self) -> String {
        // Readers end when the pipes close; give them a moment.
        let until = Instant::now() + Duration::from_millis(500);
        while let Ok(line) = self
            .lines
            .recv_timeout(until.saturating_duration_since(Instant::now()))
        {
            self.seen.push(line);
        }
        self.seen.join("\n")
    }

    /// Sends a signal (SIGINT, SIGTERM, SIGKILL) to the process.
    pub fn signal(&self, sig: i32) {
        unsafe {
            libc::kill(self.child.id() as i32, sig);
        }
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A fresh, empty directory for one test.
pub fn tempdir(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!(
        "prefview-{name}-{}-{}",
        std::process::id(),
        unique_prefix("d").rsplit('-').next().unwrap()
    ));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

pub use control_node::config::Config as ControlConfig;
pub use learner_node::config::Config as LearnerConfig;

/// A whole RLHF session in seconds: few, small segments and tiny models.
/// Tests change its fields, then write it with [`write_config`].
pub fn small_learner(trajectories: u32) -> LearnerConfig {
    let mut c = LearnerConfig::default();
    c.session.trajectories = trajectories;
    c.session.steps = 4;
    c.session.seed = 3;
    c.link.connect_timeout_s = 20.0;
    c.link.reconnect_timeout_s = 60.0;
    c.rlhf.initial_queries = 4;
    c.rlhf.rounds = 1;
    c.rlhf.segments_per_round = 2;
    c.rlhf.queries_per_round = 2;
    let g = &mut c.recon.grid;
    g.inner_voxels = 16;
    g.z_voxels = 6;
    g.iterations = 30;
    g.coarse_iterations = 10;
    g.batch_rays = 512;
    c.ppo.learning_rate = 1e-3;
    c.ppo.n_steps = 64;
    c.ppo.updates_per_round = 2;
    c.evaluation.trajectories = 1;
    c.evaluation.oracle_candidates = 2;
    c.evaluation.oracle_iterations = 10;
    c
}

/// A control node with a small camera and viewpoint set, the simulated arm
/// moving at `time_scale` of real time (0: at once).
pub fn small_control(time_scale: f64) -> ControlConfig {
    let mut c = ControlConfig::default();
    c.arm.sim_time_scale = time_scale;
    c.camera.width = 64;
    c.camera.height = 48;
    c.viewpoints.count = 20;
    c.viewpoints.evaluation_count = 2;
    c
}

/// A node's configuration as the tests write it: every key, as TOML.
pub trait ConfigFile:
    serde::Serialize + serde::de::DeserializeOwned + PartialEq + std::fmt::Debug
{
    fn to_toml(&self) -> String {
        toml::to_string(self).expect("a configuration serialises as TOML")
    }
}

impl ConfigFile for ControlConfig {}

impl ConfigFile for LearnerConfig {
    /// `ui.token` is never serialised (it must not land in a session's
    /// config.json), so a configured one is put in the file here.
    fn to_toml(&self) -> String {
        let mut v = toml::Value::try_from(self).expect("a configuration serialises as TOML");
        if !self.ui.token.is_empty() {
            v["ui"]
                .as_table_mut()
                .expect("[ui] is a table")
                .insert("token".into(), self.ui.token.clone().into());
        }
        toml::to_string(&v).expect("a TOML value serialises")
    }
}

/// Writes `config` as a TOML file with every key; returns `path`. The text
/// must read back to the same struct (nothing lost in the writing).
pub fn write_config<T: ConfigFile>(path: &Path, config: &T) -> PathBuf {
    let text = config.to_toml();
    let back: T = toml::from_str(&text)
        .unwrap_or_else(|e| panic!("{} does not read back ({e}):\n{text}", path.display()));
    assert_eq!(&back, config, "{} reads back differently", path.display());
    std::fs::write(path, text).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    path.to_path_buf()
}

/// Questions to a person at the operator's page (`operator.kind = "web"`),
/// served on a free port; training waits for the first 4 answers.
pub fn web_operator(c: &mut LearnerConfig) {
    c.operator.kind = learner_node::operator::OperatorKind::Web;
    c.operator.answer_timeout_s = 240.0;
    c.operator.min_answers_before_training = 4;
    c.ui.port = 0;
}

/// [`small_learner`] as `dir/learner.toml`.
pub fn small_learner_config(dir: &Path, trajectories: u32) -> PathBuf {
    write_config(&dir.join("learner.toml"), &small_learner(trajectories))
}

/// `learner-node session` on the control node at `prefix`, into `session`
/// with the learner config `config`.
pub fn session_command(
    prefix: &str,
    session: impl AsRef<Path>,
    config: impl AsRef<Path>,
) -> Command {
    let mut cmd = Command::new(bin("learner-node"));
    cmd.args(["session", "--prefix", prefix, "--session-dir"])
        .arg(session.as_ref())
        .arg("--config")
        .arg(config.as_ref());
    cmd
}

/// `learner-node demo` into `session` with the given learner and control configs.
pub fn demo_command(
    session: &std::path::Path,
    learner: &std::path::Path,
    control: &std::path::Path,
) -> Command {
    let mut cmd = Command::new(bin("learner-node"));
    cmd.args(["demo", "--session-dir"])
        .arg(session)
        .arg("--config")
        .arg(learner);
    cmd.arg("--control-config")
        .arg(control)
        .arg("--control-bin")
        .arg(bin("control-node"));
    cmd
}

/// [`small_control`] as `dir/control.toml`.
pub fn small_control_config(dir: &Path, time_scale: f64) -> PathBuf {
    write_config(&dir.join("control.toml"), &small_control(time_scale))
}

/// The Python of `target/pyenv` (PyPI mcap + mcap-ros2-support), made by `scripts/setup`.
pub fn python() -> PathBuf {
    let py = bin_dir().parent().unwrap().join("pyenv/bin/python");
    assert!(
        py.exists(),
        "{} is missing: run scripts/setup (it makes the Python environment with the PyPI mcap readers)",
        py.display()
    );
    py
}

/// Runs `tests/python/<script>` with `args` in the test Python; asserts it
/// succeeded and returns the JSON it printed.
pub fn python_check(script: &str, args: &[&std::ffi::OsStr]) -> serde_json::Value {
    let out = std::process::Command::new(python())
        .arg(
            std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("python")
                .join(script),
        )
        .args(args)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{script} {args:?}: {stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_str(stdout.trim())
        .unwrap_or_else(|e| panic!("{script} printed no JSON ({e}): {stdout}"))
}

/// A test that needs a privilege or a tool this machine lacks fails, naming
/// what is missing, unless `PREFVIEW_ALLOW_SKIP` names that capability
/// (comma-separated, e.g. `netns,unshare`, or `all`). `scripts/test` sets
/// nothing, so every run proves every capability or says why it cannot.
pub fn skip_or_fail(capability: &str, why: &str) {
    let allowed = std::env::var("PREFVIEW_ALLOW_SKIP").unwrap_or_default();
    if allowed
        .split(',')
        .any(|a| a.trim() == capability || a.trim() == "all")
    {
        eprintln!("skipped ({capability}, allowed by PREFVIEW_ALLOW_SKIP): {why}");
    } else {
        panic!(
            "{why}\nThis test needs `{capability}`; to skip it knowingly, set PREFVIEW_ALLOW_SKIP={capability}"
        );
    }
}

/// Colour captures (not ROI masks) in a session's capture cache.
pub fn colour_captures(session: &std::path::Path) -> usize {
    std::fs::read_dir(session.join("captures"))
        .map(|d| {
            d.filter_map(|e| e.ok())
                .filter(|e| {
                    let n = e.file_name().to_string_lossy().into_owned();
                    n.ends_with(".png") && !n.ends_with("-roi.png")
                })
                .count()
        })
        .unwrap_or(0)
}

/// Waits until the session at `session` has cached `n` colour captures: a
/// readiness signal instead of a fixed sleep. Panics after `timeout`.
pub fn wait_for_captures(session: &std::path::Path, n: usize, timeout: std::time::Duration) {
    let started = std::time::Instant::now();
    while colour_captures(session) < n {
        assert!(
            started.elapsed() < timeout,
            "{} has {} of {n} captures after {timeout:?}",
            session.display(),
            colour_captures(session)
        );
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
}

/// The rows of the policies that learn nothing from the operator's answers
/// (random, coverage, ROI-aware NBV, oracle-greedy): `a` and `b` must agree on them, key by
/// key, within `tolerance`.
pub fn assert_same_fixed_rows(a: &Report, b: &Report, tolerance: f64, what: &str) {
    for p in ["random", "coverage", "roi_nbv", "oracle"] {
        let rows = metric_rows(policy(a, p))
            .into_iter()
            .zip(metric_rows(policy(b, p)))
            .map(|((key, x), (_, y))| (key, x, y));
        for (key, x, y) in rows {
            let (x, y) = (
                x.unwrap_or_else(|| panic!("{p}.{key} missing ({what})"))
                    .mean,
                y.unwrap_or_else(|| panic!("{p}.{key} missing ({what})"))
                    .mean,
            );
            assert!((x - y).abs() < tolerance, "{p}.{key}: {x} vs {y} ({what})");
        }
    }
}

pub use learner_node::results::{MeanStd, PolicyResult, Report};

/// A policy's five scored rows by their report.json keys (the ROI's are
/// none without an ROI).
pub fn metric_rows(p: &PolicyResult) -> [(&'static str, Option<&MeanStd>); 5] {
    [
        ("path_length_m", Some(&p.path_length_m)),
        ("psnr", Some(&p.psnr)),
        ("ssim", Some(&p.ssim)),
        ("roi_psnr", p.roi_psnr.as_ref()),
        ("roi_ssim", p.roi_ssim.as_ref()),
    ]
}

/// `<session>/report.json`, read as the learner writes it.
pub fn report(session: &Path) -> Report {
    let path = session.join("report.json");
    let text = std::fs::read_to_string(&path)
        .unwrap_or_else(|e| panic!("{} cannot be read: {e}", path.display()));
    report_of(&text, &path.display().to_string())
}

/// A `report.json` given as text (e.g. read out of a container); `what` names it.
pub fn report_of(text: &str, what: &str) -> Report {
    serde_json::from_str(text)
        .unwrap_or_else(|e| panic!("{what} is not a session report ({e}): {text}"))
}

/// One policy's row of `report`, by its report.json key.
pub fn policy<'a>(report: &'a Report, name: &str) -> &'a PolicyResult {
    report.policies.get(name).unwrap_or_else(|| {
        panic!(
            "the report has no '{name}' policy (it has {:?})",
            report.policies.keys().collect::<Vec<_>>()
        )
    })
}

/// The address in an "operator page: URL (…)" line.
pub fn page_address(line: &str) -> String {
    line.split("operator page: ")
        .nth(1)
        .unwrap()
        .split_whitespace()
        .next()
        .unwrap()
        .to_string()
}

/// The port of `http://host:port/...`.
pub fn port_of(url: &str) -> u16 {
    url.split(':')
        .nth(2)
        .unwrap()
        .split('/')
        .next()
        .unwrap()
        .parse()
        .unwrap()
}

/// Count, median and maximum of a page's latencies (a JSON array of ms).
pub fn latency_summary(latencies: &serde_json::Value) -> (usize, f64, f64) {
    let mut l: Vec<f64> = latencies
        .as_array()
        .expect("an array of latencies")
        .iter()
        .map(|v| v.as_f64().expect("a number"))
        .collect();
    assert!(!l.is_empty(), "no latency was measured");
    l.sort_by(f64::total_cmp);
    (l.len(), l[l.len() / 2], l[l.len() - 1])
}

/// The pairs a session's store holds answers for, and the pairs its
/// recording carries on /prefview/preference (in file order, repeats kept),
/// after checking the recording is complete.
pub fn answers_stored_and_recorded(session: &std::path::Path) -> (Vec<String>, Vec<String>) {
    let store = learner_node::store::Store::open(&session.join("preferences.sqlite")).unwrap();
    let stored = store
        .preferences()
        .unwrap()
        .into_iter()
        .map(|p| p.pair)
        .collect();
    let rec = learner_node::record::read(&session.join("session.mcap")).unwrap();
    assert!(rec.complete, "{}: {:?}", session.display(), rec.damage);
    let recorded = rec
        .messages
        .iter()
        .filter(|m| m.channel.topic == learner_node::record::PREFERENCE_TOPIC)
        .map(|m| {
            let v: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
            v["preference"]["pair"].as_str().unwrap().to_string()
        })
        .collect();
    (stored, recorded)
}
