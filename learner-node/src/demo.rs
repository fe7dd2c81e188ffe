//! `learner-node demo`: the whole system on one host — the control node as a
//! child process, the session over iceoryx2.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use protocol::shm::{ShmClient, ShmConfig};
use std::sync::{Arc, Mutex};

use protocol::{ClientTransport, ControlClient, ControlError, Timeouts};
use startup::TomlConfig;

use crate::config::Config;
use crate::results::Report;
use crate::session::run_session;

/// The learner config of the main job when none is given.
pub const DEMO_CONFIG: &str = include_str!("../assets/demo.toml");
/// The learner config of `learner-node table` when none is given.
pub const TABLE_CONFIG: &str = include_str!("../assets/table.toml");

/// [`TABLE_CONFIG`], parsed.
pub fn table_config() -> anyhow::Result<Config> {
    Config::parse(TABLE_CONFIG, Path::new("learner-node/assets/table.toml"))
}

/// [`DEMO_CONFIG`], parsed.
pub fn demo_config() -> anyhow::Result<Config> {
    Config::parse(DEMO_CONFIG, Path::new("learner-node/assets/demo.toml"))
}

/// The control-node config of the main job when none is given.
pub const DEMO_CONTROL_CONFIG: &str = include_str!("../assets/demo-control.toml");

/// Where the demo finds things.
#[derive(Debug, Clone)]
pub struct DemoOptions {
    /// The control-node executable; next to this one when `None`.
    pub control_bin: Option<PathBuf>,
    /// Config file passed to the control node.
    pub control_config: Option<PathBuf>,
    /// Session directory.
    pub session_dir: PathBuf,
    /// The learner's configuration.
    pub config: Config,
}

/// The control node's executable next to the running one.
pub fn sibling_control_bin() -> anyhow::Result<PathBuf> {
    let me = std::env::current_exe().context("cannot locate the learner-node executable")?;
    let path = me.with_file_name(format!("control-node{}", std::env::consts::EXE_SUFFIX));
    if !path.exists() {
        bail!("control-node not found at {} (build it with `cargo build --bin control-node`, or pass --control-bin)", path.display());
    }
    Ok(path)
}

/// A child that is stopped (SIGTERM, then SIGKILL) when dropped.
pub struct ChildGuard {
    child: Child,
    name: String,
}

impl ChildGuard {
    /// The exit status if the child has ended.
    pub fn exited(&mut self) -> Option<ExitStatus> {
        self.child.try_wait().ok().flatten()
    }

    /// Asks the child to stop and waits up to `grace` before killing it.
    pub fn stop(&mut self, grace: Duration) -> Option<ExitStatus> {
        if let Some(s) = self.exited() {
            return Some(s);
        }
        unsafe {
            libc::kill(self.child.id() as i32, libc::SIGTERM);
        }
        let until = Instant::now() + grace;
        while Instant::now() < until {
            if let Some(s) = self.exited() {
                return Some(s);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        tracing::warn!("{} did not stop within {grace:?}; killing it", self.name);
        let _ = self.child.kill();
        self.child.wait().ok()
    }
}

impl Drop for ChildGuard {
    fn drop(&mut self) {
        self.stop(Duration::from_secs(5));
    }
}

/// Describes how a child ended, for people.
pub fn describe_exit(status: ExitStatus) -> String {
    use std::os::unix::process::ExitStatusExt;
    match (status.code(), status.signal()) {
        (Some(c), _) => format!("exited with status {c}"),
        (None, Some(s)) => format!("was killed by signal {s}"),
        _ => "ended".into(),
    }
}

/// Starts the control node, runs one session over iceoryx2 and stops the control node.
pub fn run_demo(opts: &DemoOptions, stop: &AtomicBool) -> anyhow::Result<Report> {
    let bin = match &opts.control_bin {
        Some(p) => p.clone(),
        None => sibling_control_bin()?,
    };
    let prefix = format!("prefview/demo-{}", std::process::id());
    let mut cmd = Command::new(&bin);
    cmd.arg("serve")
        .arg("--prefix")
        .arg(&prefix)
        .stdin(Stdio::null());
    let control_config = match &opts.control_config {
        Some(c) => c.clone(),
        None => {
            std::fs::create_dir_all(&opts.session_dir)
                .with_context(|| format!("cannot create {}", opts.session_dir.display()))?;
            let p = opts.session_dir.join("control.toml");
            std::fs::write(&p, DEMO_CONTROL_CONFIG)
                .with_context(|| format!("cannot write {}", p.display()))?;
            p
        }
    };
    cmd.arg("--config").arg(&control_config);
    // The control node is this demo's child: when the learner dies, even by
    // SIGKILL, the kernel stops the arm's node too (SIGTERM: it stops cleanly).
    #[cfg(target_os = "linux")]
    unsafe {
        use std::os::unix::process::CommandExt;
        let parent = libc::getpid();
        cmd.pre_exec(move || {
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            // The parent may already be gone between fork and prctl.
            if libc::getppid() != parent {
                libc::raise(libc::SIGTERM);
            }
            Ok(())
        });
    }
    tracing::info!(control_bin = %bin.display(), %prefix, "starting the control node");
    let child = cmd
        .spawn()
        .with_context(|| format!("cannot start {}", bin.display()))?;
    let mut child = ChildGuard {
        child,
        name: "control-node".into(),
    };

    let client = connect(
        &prefix,
        opts.config.link.connect_timeout_s,
        &mut child,
        stop,
    )?;
    let child = Arc::new(Mutex::new(child));
    let timeouts = Timeouts {
        move_and_capture: Duration::from_secs_f64(opts.config.link.move_timeout_s),
        ..Timeouts::default()
    };
    let mut client = ControlClient::new(
        Watched {
            inner: client,
            child: child.clone(),
        },
        timeouts,
    );
    let result = run_session(&mut client, &opts.config, &opts.session_dir, stop);
    drop(client);
    let mut child = child.lock().unwrap();
    match result {
        Ok(summary) => {
            let status = child.stop(Duration::from_secs(5));
            tracing::info!(
                "control node {}",
                status.map(describe_exit).unwrap_or_default()
            );
            Ok(summary)
        }
        Err(e) => {
            // If the control node died, say so: that is the cause.
            std::thread::sleep(Duration::from_millis(100));
            if let Some(status) = child.exited() {
                return Err(e.context(format!("the control node {} during the session; the session directory {} keeps what was captured", describe_exit(status), opts.session_dir.display())));
            }
            Err(e)
        }
    }
}

/// The demo's link: a control node that is our own child and has exited will
/// not come back, so that is reported as fatal rather than waited for.
struct Watched {
    inner: ShmClient,
    child: Arc<Mutex<ChildGuard>>,
}

impl ClientTransport for Watched {
    fn call(
        &mut self,
        request: &protocol::Request,
        timeout: Duration,
    ) -> Result<protocol::Response, ControlError> {
        match self.inner.call(request, timeout) {
            Err(ControlError::PeerGone { reason }) => match self.child.lock().unwrap().exited() {
                Some(status) => Err(ControlError::Transport {
                    reason: format!(
                        "peer gone: the control node {} ({reason})",
                        describe_exit(status)
                    ),
                }),
                None => Err(ControlError::PeerGone { reason }),
            },
            other => other,
        }
    }
}

fn connect(
    prefix: &str,
    timeout_s: f64,
    child: &mut ChildGuard,
    stop: &AtomicBool,
) -> anyhow::Result<ShmClient> {
    let until = Instant::now() + Duration::from_secs_f64(timeout_s);
    tracing::info!(%prefix, "waiting for the control node to serve (up to {timeout_s:.0} s)");
    loop {
        if let Some(status) = child.exited() {
            bail!(
                "the control node {} before it served (see its log above)",
                describe_exit(status)
            );
        }
        if stop.load(std::sync::atomic::Ordering::Relaxed) {
            bail!("interrupted while waiting for the control node");
        }
        match ShmClient::connect(&ShmConfig::new(prefix), Duration::from_millis(200)) {
            Ok(c) => return Ok(c),
            Err(ControlError::Timeout { .. }) if Instant::now() < until => continue,
            Err(e) => {
                return Err(anyhow::Error::new(e).context(format!(
                    "cannot connect to the control node within {timeout_s} s"
                )))
            }
        }
    }
}

/// Default session root: `./sessions`.
pub fn default_session_root() -> &'static Path {
    Path::new("sessions")
}
