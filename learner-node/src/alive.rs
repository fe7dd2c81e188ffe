//! The learner's liveness file, for a supervisor that cannot ask the process
//! (a container healthcheck): a running session rewrites
//! `<session>/learner.alive` every [`PERIOD`], and `learner-node status`
//! reads its age. A stopped, hung-at-exit or killed learner stops writing it.

use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::time::{Duration, SystemTime};

use anyhow::Context;

/// The file's name in the session directory.
pub const FILE: &str = "learner.alive";
/// How often a running session rewrites it.
pub const PERIOD: Duration = Duration::from_secs(2);

/// Rewrites the liveness file until dropped; then removes it.
pub struct Heartbeat {
    path: PathBuf,
    /// Dropped to stop the thread at once.
    stop: Option<mpsc::Sender<()>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Heartbeat {
    /// Starts beating in `session_dir` (made if missing).
    pub fn start(session_dir: &Path) -> anyhow::Result<Self> {
        std::fs::create_dir_all(session_dir).with_context(|| {
            format!(
                "cannot make the session directory {}",
                session_dir.display()
            )
        })?;
        let path = session_dir.join(FILE);
        beat(&path).with_context(|| format!("cannot write {}", path.display()))?;
        let (stop, stopped) = mpsc::channel::<()>();
        let p = path.clone();
        let thread = std::thread::Builder::new()
            .name("alive".into())
            .spawn(move || {
                while let Err(mpsc::RecvTimeoutError::Timeout) = stopped.recv_timeout(PERIOD) {
                    if let Err(e) = beat(&p) {
                        tracing::debug!(error = %e, "cannot rewrite the liveness file");
                    }
                }
            })
            .context("cannot start the liveness thread")?;
        Ok(Self {
            path,
            stop: Some(stop),
            thread: Some(thread),
        })
    }
}

impl Drop for Heartbeat {
    fn drop(&mut self) {
        drop(self.stop.take());
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        let _ = std::fs::remove_file(&self.path);
    }
}

fn beat(path: &Path) -> std::io::Result<()> {
    let now = SystemTime::now()
        .duration_since(SystemTime::UNIX_EPOCH)
        .unwrap_or_default();
    let tmp = path.with_extension("alive.tmp");
    std::fs::write(
        &tmp,
        format!("{} {:.3}\n", std::process::id(), now.as_secs_f64()),
    )?;
    std::fs::rename(&tmp, path)
}

/// How long ago the session in `session_dir` last wrote its liveness file.
pub fn age(session_dir: &Path) -> anyhow::Result<Duration> {
    let path = session_dir.join(FILE);
    let text = std::fs::read_to_string(&path).with_context(|| {
        format!(
            "no learner is running a session in {} ({} is missing)",
            session_dir.display(),
            FILE
        )
    })?;
    let stamp: f64 = text
        .split_whitespace()
        .nth(1)
        .and_then(|t| t.parse().ok())
        .with_context(|| format!("{} does not hold '<pid> <unix time>'", path.display()))?;
    let now = SystemTime::now()
        .duration_since(SystemTime::UNIX_EPOCH)
        .unwrap_or_default()
        .as_secs_f64();
    Ok(Duration::from_secs_f64((now - stamp).max(0.0)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_running_heartbeat_is_fresh_and_its_file_goes_with_it() {
        let dir = std::env::temp_dir().join(format!("prefview-alive-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        assert!(age(&dir).is_err(), "no session yet");
        let beat = Heartbeat::start(&dir).unwrap();
        assert!(age(&dir).unwrap() < Duration::from_secs(1));
        // It is rewritten while the session runs.
        let first = std::fs::read_to_string(dir.join(FILE)).unwrap();
        std::thread::sleep(PERIOD + Duration::from_secs(1));
        let later = std::fs::read_to_string(dir.join(FILE)).unwrap();
        assert_ne!(first, later, "not rewritten within {PERIOD:?}");
        drop(beat);
        let err = age(&dir).unwrap_err().to_string();
        assert!(err.contains("no learner is running"), "{err}");
        std::fs::write(dir.join(FILE), "1 100.0\n").unwrap();
        assert!(
            age(&dir).unwrap() > Duration::from_secs(3600),
            "an old stamp is old"
        );
        std::fs::write(dir.join(FILE), "garbage").unwrap();
        assert!(age(&dir).is_err());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
