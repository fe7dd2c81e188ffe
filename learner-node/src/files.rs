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
