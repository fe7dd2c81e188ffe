//! Files a session writes.

use std::fs::{self, File};
use std::io::{BufWriter, Write};
use std::path::Path;

use anyhow::Context;
use serde::Serialize;

/// Writes pretty JSON atomically (temp file + rename), so a crash never leaves half a file.
pub fn write_json<T: Serialize + ?Sized>(path: &Path, value: &T) -> anyhow::Result<()> {
    let tmp = path.with_extension("json.tmp");
    let mut f = BufWriter::new(
        File::create(&tmp).with_context(|| format!("cannot create {}", tmp.display()))?,
    );
    serde_json::to_writer_pretty(&mut f, value)?;
    f.write_all(b"\n")?;
    f.into_inner()
        .map_err(|e| e.into_error())?
        .sync_all()
        .with_context(|| format!("cannot write {} (disk full?)", tmp.display()))?;
    fs::rename(&tmp, path).with_context(|| format!("cannot write {}", path.display()))?;
    Ok(())
}

/// The file holding a session's learner identity.
pub const LEARNER_ID_FILE: &str = "learner.id";

/// The id this session's learner speaks as on the link, made at its first
/// start and kept in its directory: a learner restarted on the same session
/// (after a crash or a kill) still holds the arm it held, instead of waiting
/// out the lease of the learner it was.
pub fn learner_identity(session_dir: &Path) -> anyhow::Result<u64> {
    let path = session_dir.join(LEARNER_ID_FILE);
    match fs::read_to_string(&path) {
        Ok(t) => u64::from_str_radix(t.trim(), 16).with_context(|| {
            format!(
                "{} is not a learner id (16 hex digits); delete it to make a new one",
                path.display()
            )
        }),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            fs::create_dir_all(session_dir)
                .with_context(|| format!("cannot create {}", session_dir.display()))?;
            let id: u64 = rand::random();
            let tmp = path.with_extension("tmp");
            fs::write(&tmp, format!("{id:016x}\n"))
                .and_then(|()| fs::rename(&tmp, &path))
                .with_context(|| format!("cannot write {}", path.display()))?;
            Ok(id)
        }
        Err(e) => Err(e).with_context(|| format!("cannot read {}", path.display())),
    }
}

/// The file saying which step a running session is in (for the page).
pub const PHASE_FILE: &str = "phase.json";

/// The step a session is in, as its page tells the operator.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    /// Capturing segments (random ones in round 0, the policy's later).
    Exploring,
    /// Waiting for the inspector to mark the regions of interest.
    Marking,
    /// Asking the operator to compare segments, or waiting for the answers.
    Asking,
    /// Training the reward model and the policy on the answers.
    Learning,
    /// Evaluating the final policy against the others.
    Evaluating,
    /// The report and its figures are written.
    Finished,
}

/// What [`PHASE_FILE`] holds.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, serde::Deserialize)]
pub struct PhaseRecord {
    pub phase: Phase,
    /// The RLHF round (0: the first questions and model).
    pub round: u32,
    /// When the session entered it, seconds since the epoch.
    pub since_unix_s: f64,
}

/// Writes `dir`'s phase (atomically, like every session file).
pub fn write_phase(dir: &Path, phase: Phase, round: u32) -> anyhow::Result<()> {
    write_json(
        &dir.join(PHASE_FILE),
        &PhaseRecord {
            phase,
            round,
            since_unix_s: recon::unix_seconds(),
        },
    )
}

/// `dir`'s phase, if a session wrote one.
pub fn read_phase(dir: &Path) -> Option<PhaseRecord> {
    let text = fs::read_to_string(dir.join(PHASE_FILE)).ok()?;
    serde_json::from_str(&text).ok()
}

/// Whether a learner holds `dir` (a session running in it): its lock is
/// taken. Probed with a shared lock let go at once, which a learner
/// starting in that instant waits out ([`lock_session_dir`] retries).
pub fn session_running(dir: &Path) -> bool {
    match File::open(dir.join(LOCK_FILE)) {
        Ok(f) => matches!(f.try_lock_shared(), Err(fs::TryLockError::WouldBlock)),
        Err(_) => false,
    }
}

/// The lock file of a session directory.
pub const LOCK_FILE: &str = "session.lock";

/// A session directory held by this process: two learners writing one folder
/// (a session started twice, a replay into a running session's folder) would
/// interleave its store, captures and recording. The lock is the kernel's
/// (`flock`), so it goes with the process however that ends; the page
/// (`serve-ui`) reads and answers beside a running session and takes none.
#[derive(Debug)]
pub struct SessionLock {
    _file: File,
}

/// Takes `dir`'s lock, or says which folder is in use and what to do.
pub fn lock_session_dir(dir: &Path) -> anyhow::Result<SessionLock> {
    let path = dir.join(LOCK_FILE);
    let file = fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .read(true)
        .write(true)
        .open(&path)
        .with_context(|| format!("cannot open the session's lock file {}", path.display()))?;
    // A page probing the lock ([`session_running`]) holds it for an instant.
    let mut tries = 0;
    let locked = loop {
        match file.try_lock() {
            Err(fs::TryLockError::WouldBlock) if tries < 10 => {
                tries += 1;
                std::thread::sleep(std::time::Duration::from_millis(20));
            }
            other => break other,
        }
    };
    match locked {
        Ok(()) => {}
        Err(fs::TryLockError::WouldBlock) => anyhow::bail!(
            "session directory {} is in use by another learner-node (it holds {}): wait for that session to end, or give this one another --session-dir",
            dir.display(),
            path.display()
        ),
        Err(fs::TryLockError::Error(e)) => {
            return Err(e).with_context(|| format!("cannot lock {}", path.display()))
        }
    }
    Ok(SessionLock { _file: file })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_session_directory_is_held_by_one_process_until_it_lets_go() {
        let dir = std::env::temp_dir().join(format!("prefview-lock-{}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        fs::create_dir_all(&dir).unwrap();
        let held = lock_session_dir(&dir).unwrap();
        // flock locks belong to the open file: a second opening is refused
        // here as in another process.
        let e = lock_session_dir(&dir).unwrap_err().to_string();
        assert!(
            e.contains("in use by another learner-node") && e.contains("--session-dir"),
            "{e}"
        );
        assert!(session_running(&dir), "held: a session runs in it");
        drop(held);
        assert!(!session_running(&dir), "let go: none runs");
        // A probe takes no lock a learner would have to wait out.
        assert!(!session_running(&dir));
        let held = lock_session_dir(&dir).expect("free again once the holder lets go");
        assert!(session_running(&dir));
        drop(held);
        assert!(!session_running(
            &std::env::temp_dir().join("prefview-no-such-session")
        ));
        let _ = fs::remove_dir_all(&dir);
    }
}
