//! The preference store: what the operator and the session must not lose —
//! the segments and their scores, the questions asked, the operator's
//! answers (preferences) and the inspector's ROI marks ([`Click`]s) — in
//! SQLite with WAL and synchronous=FULL, so every answer is on disk before it
//! is acknowledged or used, and a repeated answer (same idempotency key) is
//! stored once.
//!
//! It may import `recon` (for the image [`Scores`] a segment is kept with)
//! and nothing else of PrefView: no configuration, session, page or
//! recording; those import it.

use std::path::{Path, PathBuf};

pub use recon::metrics::Scores;
use rusqlite::{params, Connection, OptionalExtension};
use serde::{Deserialize, Serialize};

/// One click on an image, pixel coordinates with the corner at 0 (a pixel's
/// centre is at +0.5), as the page and the MCAP record it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Click {
    pub x: f64,
    pub y: f64,
    /// `true`: inside a region of interest; `false`: not.
    pub positive: bool,
}

/// A store error, naming the file.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum StoreError {
    /// The file is not a PrefView store, or is damaged.
    #[error("preference store {path} is corrupt or not a PrefView store ({reason}); it was not changed — move it away to start a new session")]
    Corrupt { path: PathBuf, reason: String },
    /// A preference names a segment the store does not know.
    #[error("preference for unknown segment {segment} (pair {pair})")]
    UnknownSegment { pair: String, segment: i64 },
    /// Any other SQLite failure.
    #[error("preference store {path}: {source}")]
    Sqlite {
        path: PathBuf,
        source: rusqlite::Error,
    },
}

/// A k-capture segment σ and what became of it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Segment {
    pub id: i64,
    /// Round it came from (0 = random exploration).
    pub round: u32,
    /// Viewpoint ids in order.
    pub viewpoints: Vec<u32>,
    /// End-effector path length between its captures, metres.
    pub path_length_m: f64,
    /// Saved reconstruction.
    pub model_path: Option<String>,
    /// Mean scores at the evaluation viewpoints (`psnr`, `ssim`, `roi_psnr`, `roi_ssim`).
    pub scores: Option<Scores>,
}

/// One stored answer: which of two segments the operator preferred.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Preference {
    /// Idempotency key of the question.
    pub pair: String,
    pub segment_a: i64,
    pub segment_b: i64,
    /// 1 = a preferred, 0 = b preferred, 0.5 = can't tell.
    pub mu: f64,
    /// Who answered (`synthetic`, `file`, `web`).
    pub operator: String,
    /// Reward-model ids in force when the question was asked.
    pub model_ids: Vec<String>,
    /// Unix seconds.
    pub time: f64,
}

/// The open store.
pub struct Store {
    conn: Connection,
    path: PathBuf,
}

const SCHEMA_VERSION: i64 = 1;

impl Store {
    /// Opens or creates `path`, refusing a damaged or foreign file.
    pub fn open(path: &Path) -> Result<Self, StoreError> {
        let corrupt = |reason: String| StoreError::Corrupt {
            path: path.into(),
            reason,
        };
        let existed = path.exists();
        let conn = Connection::open(path).map_err(|e| corrupt(e.to_string()))?;
        let sq = |source| StoreError::Sqlite {
            path: path.into(),
            source,
        };
        if existed {
            let ok: String = conn
                .query_row("PRAGMA integrity_check", [], |r| r.get(0))
                .map_err(|e| corrupt(e.to_string()))?;
            if ok != "ok" {
                return Err(corrupt(ok));
            }
            let version: Option<i64> = conn
                .query_row(
                    "SELECT value FROM meta WHERE key = 'schema_version'",
                    [],
                    |r| r.get(0),
                )
                .optional()
                .map_err(|e| corrupt(format!("no PrefView schema: {e}")))?;
            if version != Some(SCHEMA_VERSION) {
                return Err(corrupt(format!(
                    "schema version {version:?}, expected {SCHEMA_VERSION}"
                )));
            }
        }
        // The operator page answers from its own connection while the session reads.
        conn.busy_timeout(std::time::Duration::from_secs(10))
            .map_err(sq)?;
        conn.pragma_update(None, "journal_mode", "WAL")
            .map_err(sq)?;
        conn.pragma_update(None, "synchronous", "FULL")
            .map_err(sq)?;
        // Per connection, off by default in SQLite: a question or answer naming a missing segment is refused.
        conn.pragma_update(None, "foreign_keys", "ON").map_err(sq)?;
        conn.execute_batch(
            "CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value INTEGER NOT NULL);
             INSERT OR IGNORE INTO meta VALUES ('schema_version', 1);
             CREATE TABLE IF NOT EXISTS segments (
                 id INTEGER PRIMARY KEY, round INTEGER NOT NULL, viewpoints TEXT NOT NULL,
                 path_length_m REAL NOT NULL, model_path TEXT, scores TEXT, created REAL NOT NULL);
             CREATE TABLE IF NOT EXISTS preferences (
                 id INTEGER PRIMARY KEY, pair TEXT NOT NULL UNIQUE,
                 segment_a INTEGER NOT NULL REFERENCES segments(id), segment_b INTEGER NOT NULL REFERENCES segments(id),
                 mu REAL NOT NULL, operator TEXT NOT NULL, poses TEXT NOT NULL, model_ids TEXT NOT NULL, time REAL NOT NULL);
             CREATE TABLE IF NOT EXISTS questions (
                 pair TEXT PRIMARY KEY, segment_a INTEGER NOT NULL REFERENCES segments(id),
                 segment_b INTEGER NOT NULL REFERENCES segments(id), poses TEXT NOT NULL,
                 model_ids TEXT NOT NULL, created REAL NOT NULL);
             CREATE TABLE IF NOT EXISTS answer_keys (
                 key TEXT PRIMARY KEY, pair TEXT NOT NULL, mu REAL NOT NULL);
             CREATE TABLE IF NOT EXISTS mark_images (viewpoint INTEGER PRIMARY KEY, created REAL NOT NULL);
             CREATE TABLE IF NOT EXISTS marks (
                 viewpoint INTEGER PRIMARY KEY REFERENCES mark_images(viewpoint), clicks TEXT NOT NULL,
                 operator TEXT NOT NULL, key TEXT NOT NULL UNIQUE, time REAL NOT NULL);",
        )
        .map_err(sq)?;
        Ok(Self {
            conn,
            path: path.into(),
        })
    }

    /// Another connection to a store that [`Store::open`] opened and checked
    /// before (the operator page keeps a few): its per-connection settings
    /// only, and no write, so it never waits for another connection's write.
    pub fn connect(path: &Path) -> Result<Self, StoreError> {
        let sq = |source| StoreError::Sqlite {
            path: path.into(),
            source,
        };
        let conn = Connection::open_with_flags(
            path,
            rusqlite::OpenFlags::SQLITE_OPEN_READ_WRITE | rusqlite::OpenFlags::SQLITE_OPEN_NO_MUTEX,
        )
        .map_err(sq)?;
        conn.busy_timeout(std::time::Duration::from_secs(10))
            .map_err(sq)?;
        conn.pragma_update(None, "synchronous", "FULL")
            .map_err(sq)?;
        conn.pragma_update(None, "foreign_keys", "ON").map_err(sq)?;
        Ok(Self {
            conn,
            path: path.into(),
        })
    }

    fn sq(&self) -> impl Fn(rusqlite::Error) -> StoreError + '_ {
        |source| StoreError::Sqlite {
            path: self.path.clone(),
            source,
        }
    }

    /// Adds a segment and returns its id.
    pub fn add_segment(
        &self,
        round: u32,
        viewpoints: &[u32],
        path_length_m: f64,
    ) -> Result<i64, StoreError> {
        self.conn
            .execute(
                "INSERT INTO segments (round, viewpoints, path_length_m, created) VALUES (?1, ?2, ?3, ?4)",
                params![round, serde_json::to_string(viewpoints).unwrap(), path_length_m, now()],
            )
            .map_err(self.sq())?;
        Ok(self.conn.last_insert_rowid())
    }

    /// Adds a segment under its own id (importing a recording); a segment
    /// already there is left as it is.
    pub fn import_segment(&self, s: &Segment) -> Result<(), StoreError> {
        self.conn
            .execute(
                "INSERT OR IGNORE INTO segments (id, round, viewpoints, path_length_m, model_path, scores, created) VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7)",
                params![
                    s.id,
                    s.round,
                    serde_json::to_string(&s.viewpoints).unwrap(),
                    s.path_length_m,
                    s.model_path,
                    s.scores.map(|x| serde_json::to_string(&x).unwrap()),
                    now()
                ],
            )
            .map_err(self.sq())?;
        Ok(())
    }

    /// Records a segment's reconstruction and scores.
    pub fn set_reconstruction(
        &self,
        id: i64,
        model_path: &str,
        scores: &Scores,
    ) -> Result<(), StoreError> {
        self.conn
            .execute(
                "UPDATE segments SET model_path = ?1, scores = ?2 WHERE id = ?3",
                params![model_path, serde_json::to_string(scores).unwrap(), id],
            )
            .map_err(self.sq())?;
        Ok(())
    }

    /// All segments, oldest first.
    pub fn segments(&self) -> Result<Vec<Segment>, StoreError> {
        let mut st = self.conn.prepare("SELECT id, round, viewpoints, path_length_m, model_path, scores FROM segments ORDER BY id").map_err(self.sq())?;
        let rows = st
            .query_map([], |r| {
                let vps: String = r.get(2)?;
                let scores: Option<String> = r.get(5)?;
                Ok(Segment {
                    id: r.get(0)?,
                    round: r.get(1)?,
                    viewpoints: serde_json::from_str(&vps).unwrap_or_default(),
                    path_length_m: r.get(3)?,
                    model_path: r.get(4)?,
                    scores: scores.and_then(|s| serde_json::from_str(&s).ok()),
                })
            })
            .map_err(self.sq())?;
        rows.collect::<Result<_, _>>().map_err(self.sq())
    }

    /// Refuses a pair naming a segment the store does not hold.
    fn known_segments(&self, pair: &str, segments: [i64; 2]) -> Result<(), StoreError> {
        for seg in segments {
            let known: Option<i64> = self
                .conn
                .query_row("SELECT id FROM segments WHERE id = ?1", [seg], |r| r.get(0))
                .optional()
                .map_err(self.sq())?;
            if known.is_none() {
                return Err(StoreError::UnknownSegment {
                    pair: pair.to_string(),
                    segment: seg,
                });
            }
        }
        Ok(())
    }

    /// Stores an answer durably (committed before returning). Storing the same
    /// pair again is a no-op that returns `false`: answers are idempotent.
    pub fn add_preference(
        &self,
        p: &Preference,
        poses: &serde_json::Value,
    ) -> Result<bool, StoreError> {
        self.known_segments(&p.pair, [p.segment_a, p.segment_b])?;
        let n = self
            .conn
            .execute(
                "INSERT OR IGNORE INTO preferences (pair, segment_a, segment_b, mu, operator, poses, model_ids, time) VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8)",
                params![p.pair, p.segment_a, p.segment_b, p.mu, p.operator, poses.to_string(), serde_json::to_string(&p.model_ids).unwrap(), p.time],
            )
            .map_err(self.sq())?;
        Ok(n == 1)
    }

    /// The camera poses stored with an answer (`{"a": [...], "b": [...]}`).
    pub fn poses(&self, pair: &str) -> Result<serde_json::Value, StoreError> {
        let t: Option<String> = self
            .conn
            .query_row(
                "SELECT poses FROM preferences WHERE pair = ?1",
                [pair],
                |r| r.get(0),
            )
            .optional()
            .map_err(self.sq())?;
        Ok(t.and_then(|t| serde_json::from_str(&t).ok())
            .unwrap_or(serde_json::Value::Null))
    }

    /// All answers, oldest first.
    pub fn preferences(&self) -> Result<Vec<Preference>, StoreError> {
        let mut st = self.conn.prepare("SELECT pair, segment_a, segment_b, mu, operator, model_ids, time FROM preferences ORDER BY id").map_err(self.sq())?;
        let rows = st
            .query_map([], |r| {
                let ids: String = r.get(5)?;
                Ok(Preference {
                    pair: r.get(0)?,
                    segment_a: r.get(1)?,
                    segment_b: r.get(2)?,
                    mu: r.get(3)?,
                    operator: r.get(4)?,
                    model_ids: serde_json::from_str(&ids).unwrap_or_default(),
                    time: r.get(6)?,
                })
            })
            .map_err(self.sq())?;
        rows.collect::<Result<_, _>>().map_err(self.sq())
    }
}

/// A question waiting for the operator (asynchronous operators: the web page).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Question {
    pub pair: String,
    pub segment_a: i64,
    pub segment_b: i64,
    pub model_ids: Vec<String>,
    /// Unix seconds.
    pub created: f64,
}

/// What became of one submitted answer. Only `Stored` changed the store:
/// an answer is final, never overwritten.
#[derive(Debug, Clone, PartialEq)]
pub enum AnswerOutcome {
    /// Committed now.
    Stored,
    /// The same key with the same choice was stored before: nothing new.
    Repeat,
    /// The same key was stored before with another choice (μ `stored_mu`): refused, that one stands.
    KeyUsedWithOtherChoice { stored_mu: f64 },
    /// The pair already has an answer (μ `stored_mu`) under another key: refused.
    AlreadyAnswered { stored_mu: f64 },
    /// The key was used for another pair: refused, nothing stored for this one.
    KeyOfAnotherPair { pair: String },
    /// No such question.
    UnknownPair,
}

impl Store {
    /// Posts a question (idempotent: a pair posted or answered before is left alone).
    pub fn post_question(
        &self,
        q: &Question,
        poses: &serde_json::Value,
    ) -> Result<bool, StoreError> {
        self.known_segments(&q.pair, [q.segment_a, q.segment_b])?;
        let n = self
            .conn
            .execute(
                "INSERT OR IGNORE INTO questions (pair, segment_a, segment_b, poses, model_ids, created) VALUES (?1, ?2, ?3, ?4, ?5, ?6)",
                params![q.pair, q.segment_a, q.segment_b, poses.to_string(), serde_json::to_string(&q.model_ids).unwrap(), q.created],
            )
            .map_err(self.sq())?;
        Ok(n == 1)
    }

    /// Every posted question, oldest first, with whether it has an answer.
    pub fn questions(&self) -> Result<Vec<(Question, bool)>, StoreError> {
        let mut st = self
            .conn
            .prepare(
                "SELECT q.pair, q.segment_a, q.segment_b, q.model_ids, q.created, p.pair IS NOT NULL
                 FROM questions q LEFT JOIN preferences p ON p.pair = q.pair ORDER BY q.created, q.pair",
            )
            .map_err(self.sq())?;
        let rows = st
            .query_map([], |r| {
                let ids: String = r.get(3)?;
                Ok((
                    Question {
                        pair: r.get(0)?,
                        segment_a: r.get(1)?,
                        segment_b: r.get(2)?,
                        model_ids: serde_json::from_str(&ids).unwrap_or_default(),
                        created: r.get(4)?,
                    },
                    r.get::<_, bool>(5)?,
                ))
            })
            .map_err(self.sq())?;
        rows.collect::<Result<_, _>>().map_err(self.sq())
    }

    /// Stores the operator's answer to a posted question under an idempotency
    /// key, in one transaction committed (synchronous=FULL) before returning.
    pub fn answer(
        &mut self,
        pair: &str,
        mu: f64,
        operator: &str,
        key: &str,
    ) -> Result<AnswerOutcome, StoreError> {
        let path = self.path.clone();
        let sq = move |source| StoreError::Sqlite {
            path: path.clone(),
            source,
        };
        let tx = self
            .conn
            .transaction_with_behavior(rusqlite::TransactionBehavior::Immediate)
            .map_err(&sq)?;
        let seen: Option<String> = tx
            .query_row("SELECT pair FROM answer_keys WHERE key = ?1", [key], |r| {
                r.get(0)
            })
            .optional()
            .map_err(&sq)?;
        let stored_mu = |tx: &rusqlite::Transaction| -> Result<Option<f64>, StoreError> {
            tx.query_row("SELECT mu FROM preferences WHERE pair = ?1", [pair], |r| {
                r.get(0)
            })
            .optional()
            .map_err(&sq)
        };
        if let Some(p) = seen {
            if p != pair {
                return Ok(AnswerOutcome::KeyOfAnotherPair { pair: p });
            }
            let stored = stored_mu(&tx)?.unwrap_or(f64::NAN);
            return Ok(if (stored - mu).abs() < 1e-9 {
                AnswerOutcome::Repeat
            } else {
                AnswerOutcome::KeyUsedWithOtherChoice { stored_mu: stored }
            });
        }
        let q: Option<(i64, i64, String, String)> = tx
            .query_row(
                "SELECT segment_a, segment_b, poses, model_ids FROM questions WHERE pair = ?1",
                [pair],
                |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?, r.get(3)?)),
            )
            .optional()
            .map_err(&sq)?;
        let Some((a, b, poses, ids)) = q else {
            return Ok(AnswerOutcome::UnknownPair);
        };
        let n = tx
            .execute(
                "INSERT OR IGNORE INTO preferences (pair, segment_a, segment_b, mu, operator, poses, model_ids, time) VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8)",
                params![pair, a, b, mu, operator, poses, ids, now()],
            )
            .map_err(&sq)?;
        if n == 0 {
            let stored = stored_mu(&tx)?.unwrap_or(f64::NAN);
            return Ok(AnswerOutcome::AlreadyAnswered { stored_mu: stored });
        }
        tx.execute(
            "INSERT INTO answer_keys (key, pair, mu) VALUES (?1, ?2, ?3)",
            params![key, pair, mu],
        )
        .map_err(&sq)?;
        tx.commit().map_err(&sq)?;
        Ok(AnswerOutcome::Stored)
    }
}

/// One image's marks as stored.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StoredMark {
    pub viewpoint: u32,
    pub clicks: Vec<Click>,
    /// Who marked (`synthetic`, `file`, `web`).
    pub operator: String,
    /// Unix seconds.
    pub time: f64,
}

/// What committing an image's marks did.
#[derive(Debug, Clone, PartialEq)]
pub enum MarkOutcome {
    /// Stored (replacing the image's earlier marks, if any).
    Stored,
    /// The same key with the same clicks: already stored, nothing changed.
    Repeat,
    /// The key was used for other marks.
    KeyUsedOtherwise,
    /// The session did not ask for this image to be marked.
    UnknownImage,
}

impl Store {
    /// The images the session asks the inspector to mark (idempotent).
    pub fn post_mark_images(&self, viewpoints: &[u32]) -> Result<(), StoreError> {
        for v in viewpoints {
            self.conn
                .execute(
                    "INSERT OR IGNORE INTO mark_images (viewpoint, created) VALUES (?1, ?2)",
                    params![v, now()],
                )
                .map_err(self.sq())?;
        }
        Ok(())
    }

    /// The images to mark, in viewpoint order.
    pub fn mark_images(&self) -> Result<Vec<u32>, StoreError> {
        let mut st = self
            .conn
            .prepare("SELECT viewpoint FROM mark_images ORDER BY viewpoint")
            .map_err(self.sq())?;
        let rows = st.query_map([], |r| r.get(0)).map_err(self.sq())?;
        rows.collect::<Result<_, _>>().map_err(self.sq())
    }

    /// Commits one image's clicks under an idempotency key, in one transaction
    /// on disk (synchronous=FULL) before it returns; later marks of an image replace earlier ones.
    pub fn put_mark(
        &mut self,
        viewpoint: u32,
        clicks: &[Click],
        operator: &str,
        key: &str,
    ) -> Result<MarkOutcome, StoreError> {
        let path = self.path.clone();
        let sq = move |source| StoreError::Sqlite {
            path: path.clone(),
            source,
        };
        let text = serde_json::to_string(clicks).expect("clicks are JSON");
        let tx = self
            .conn
            .transaction_with_behavior(rusqlite::TransactionBehavior::Immediate)
            .map_err(&sq)?;
        let asked: bool = tx
            .query_row(
                "SELECT COUNT(*) FROM mark_images WHERE viewpoint = ?1",
                [viewpoint],
                |r| r.get::<_, i64>(0),
            )
            .map_err(&sq)?
            > 0;
        if !asked {
            return Ok(MarkOutcome::UnknownImage);
        }
        let seen: Option<(u32, String)> = tx
            .query_row(
                "SELECT viewpoint, clicks FROM marks WHERE key = ?1",
                [key],
                |r| Ok((r.get(0)?, r.get(1)?)),
            )
            .optional()
            .map_err(&sq)?;
        if let Some((v, c)) = seen {
            return Ok(if v == viewpoint && c == text {
                MarkOutcome::Repeat
            } else {
                MarkOutcome::KeyUsedOtherwise
            });
        }
        tx.execute(
            "INSERT OR REPLACE INTO marks (viewpoint, clicks, operator, key, time) VALUES (?1, ?2, ?3, ?4, ?5)",
            params![viewpoint, text, operator, key, now()],
        )
        .map_err(&sq)?;
        tx.commit().map_err(&sq)?;
        Ok(MarkOutcome::Stored)
    }

    /// Every image's current marks, in viewpoint order.
    pub fn marks(&self) -> Result<Vec<StoredMark>, StoreError> {
        let mut st = self
            .conn
            .prepare("SELECT viewpoint, clicks, operator, time FROM marks ORDER BY viewpoint")
            .map_err(self.sq())?;
        let rows = st
            .query_map([], |r| {
                Ok((
                    r.get::<_, u32>(0)?,
                    r.get::<_, String>(1)?,
                    r.get::<_, String>(2)?,
                    r.get::<_, f64>(3)?,
                ))
            })
            .map_err(self.sq())?;
        let mut out = Vec::new();
        for row in rows {
            let (viewpoint, clicks, operator, time) = row.map_err(self.sq())?;
            let clicks = serde_json::from_str(&clicks).map_err(|e| StoreError::Corrupt {
                path: self.path.clone(),
                reason: format!("the marks of viewpoint {viewpoint} are not click JSON: {e}"),
            })?;
            out.push(StoredMark {
                viewpoint,
                clicks,
                operator,
                time,
            });
        }
        Ok(out)
    }

    /// The inspector has finished marking (or reopened marking: `false`).
    pub fn set_marks_done(&self, done: bool) -> Result<(), StoreError> {
        self.conn
            .execute(
                "INSERT OR REPLACE INTO meta (key, value) VALUES ('marks_done', ?1)",
                [done as i64],
            )
            .map_err(self.sq())?;
        Ok(())
    }

    /// Whether the inspector has said marking is finished.
    pub fn marks_done(&self) -> Result<bool, StoreError> {
        let v: Option<i64> = self
            .conn
            .query_row("SELECT value FROM meta WHERE key = 'marks_done'", [], |r| {
                r.get(0)
            })
            .optional()
            .map_err(self.sq())?;
        Ok(v == Some(1))
    }
}

impl Store {
    /// The pair and μ an idempotency key stored, if it stored one.
    pub fn answer_for_key(&self, key: &str) -> Result<Option<(String, f64)>, StoreError> {
        self.conn
            .query_row(
                "SELECT pair, mu FROM answer_keys WHERE key = ?1",
                [key],
                |r| Ok((r.get(0)?, r.get(1)?)),
            )
            .optional()
            .map_err(self.sq())
    }
}

impl StoreError {
    /// SQLite gave up waiting for another connection's write (`busy_timeout` passed).
    pub fn is_busy(&self) -> bool {
        matches!(
            self,
            StoreError::Sqlite {
                source: rusqlite::Error::SqliteFailure(e, _),
                ..
            } if matches!(e.code, rusqlite::ErrorCode::DatabaseBusy | rusqlite::ErrorCode::DatabaseLocked)
        )
    }
}

/// Unix time in seconds: the rows' time stamps (the one clock, recon's).
pub use recon::unix_seconds as now;

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("prefview-store-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d.join("prefs.sqlite")
    }

    #[test]
    fn marks_are_stored_once_per_key_replaced_by_a_new_key_and_survive_reopening() {
        let path = tmp("marks");
        let mut s = Store::open(&path).unwrap();
        let a = [Click {
            x: 10.5,
            y: 4.5,
            positive: true,
        }];
        let b = [
            Click {
                x: 10.5,
                y: 4.5,
                positive: true,
            },
            Click {
                x: 2.0,
                y: 3.0,
                positive: false,
            },
        ];
        // An image the session did not ask about is refused.
        assert_eq!(
            s.put_mark(7, &a, "web", "k1").unwrap(),
            MarkOutcome::UnknownImage
        );
        s.post_mark_images(&[7, 9]).unwrap();
        s.post_mark_images(&[7]).unwrap();
        assert_eq!(s.mark_images().unwrap(), vec![7, 9]);
        assert_eq!(s.put_mark(7, &a, "web", "k1").unwrap(), MarkOutcome::Stored);
        assert_eq!(s.put_mark(7, &a, "web", "k1").unwrap(), MarkOutcome::Repeat);
        assert_eq!(
            s.put_mark(7, &b, "web", "k1").unwrap(),
            MarkOutcome::KeyUsedOtherwise
        );
        assert_eq!(
            s.put_mark(9, &a, "web", "k1").unwrap(),
            MarkOutcome::KeyUsedOtherwise
        );
        // A new save of the image, with a new key, replaces its marks.
        assert_eq!(s.put_mark(7, &b, "web", "k2").unwrap(), MarkOutcome::Stored);
        assert!(!s.marks_done().unwrap());
        s.set_marks_done(true).unwrap();
        drop(s);
        let s = Store::open(&path).unwrap();
        let m = s.marks().unwrap();
        assert_eq!(m.len(), 1);
        assert_eq!(m[0].clicks, b.to_vec());
        assert!(s.marks_done().unwrap());
    }

    #[test]
    fn answers_survive_reopening_and_are_stored_once() {
        let path = tmp("reopen");
        let s = Store::open(&path).unwrap();
        let a = s.add_segment(0, &[1, 2, 3], 0.5).unwrap();
        let b = s.add_segment(0, &[4, 5, 6], 0.7).unwrap();
        let p = Preference {
            pair: "q1".into(),
            segment_a: a,
            segment_b: b,
            mu: 1.0,
            operator: "synthetic".into(),
            model_ids: vec![],
            time: now(),
        };
        assert!(s.add_preference(&p, &serde_json::json!({})).unwrap());
        assert!(
            !s.add_preference(&p, &serde_json::json!({})).unwrap(),
            "a repeated answer was stored twice"
        );
        drop(s);
        let s = Store::open(&path).unwrap();
        assert_eq!(s.preferences().unwrap(), vec![p]);
        assert_eq!(s.segments().unwrap().len(), 2);
        let mode: String = s
            .conn
            .query_row("PRAGMA journal_mode", [], |r| r.get(0))
            .unwrap();
        assert_eq!(mode, "wal");
        let sync: i64 = s
            .conn
            .query_row("PRAGMA synchronous", [], |r| r.get(0))
            .unwrap();
        assert_eq!(sync, 2, "synchronous must be FULL");
    }

    #[test]
    fn preference_for_unknown_segment_is_rejected() {
        let s = Store::open(&tmp("unknown")).unwrap();
        let a = s.add_segment(0, &[1], 0.0).unwrap();
        let p = Preference {
            pair: "q".into(),
            segment_a: a,
            segment_b: 99,
            mu: 0.0,
            operator: "x".into(),
            model_ids: vec![],
            time: 0.0,
        };
        assert!(matches!(
            s.add_preference(&p, &serde_json::json!({})),
            Err(StoreError::UnknownSegment { segment: 99, .. })
        ));
    }

    /// Questions and a store with one segment-1 vs segment-2 question.
    fn asked(name: &str) -> Store {
        let s = Store::open(&tmp(name)).unwrap();
        let a = s.add_segment(0, &[1], 0.0).unwrap();
        let b = s.add_segment(0, &[2], 0.0).unwrap();
        for pair in ["p1", "p2"] {
            let q = Question {
                pair: pair.into(),
                segment_a: a,
                segment_b: b,
                model_ids: vec![],
                created: now(),
            };
            assert!(s.post_question(&q, &serde_json::json!({})).unwrap());
        }
        s
    }

    #[test]
    fn a_key_resent_with_another_choice_is_refused_and_the_stored_choice_named() {
        let mut s = asked("key-choice");
        assert_eq!(
            s.answer("p1", 1.0, "web", "K").unwrap(),
            AnswerOutcome::Stored
        );
        assert_eq!(
            s.answer("p1", 1.0, "web", "K").unwrap(),
            AnswerOutcome::Repeat
        );
        assert_eq!(
            s.answer("p1", 0.0, "web", "K").unwrap(),
            AnswerOutcome::KeyUsedWithOtherChoice { stored_mu: 1.0 }
        );
        assert_eq!(
            s.answer("p1", 0.5, "web", "K2").unwrap(),
            AnswerOutcome::AlreadyAnswered { stored_mu: 1.0 }
        );
        let prefs = s.preferences().unwrap();
        assert_eq!(prefs.len(), 1);
        assert_eq!((prefs[0].pair.as_str(), prefs[0].mu), ("p1", 1.0));
        assert_eq!(s.answer_for_key("K").unwrap(), Some(("p1".into(), 1.0)));
        assert_eq!(s.answer_for_key("K2").unwrap(), None);
    }

    #[test]
    fn a_key_of_another_pair_is_refused_and_leaves_that_pair_unanswered() {
        let mut s = asked("key-pair");
        assert_eq!(
            s.answer("p1", 0.0, "web", "K").unwrap(),
            AnswerOutcome::Stored
        );
        assert_eq!(
            s.answer("p2", 0.0, "web", "K").unwrap(),
            AnswerOutcome::KeyOfAnotherPair { pair: "p1".into() }
        );
        let open: Vec<_> = s
            .questions()
            .unwrap()
            .into_iter()
            .filter(|q| !q.1)
            .map(|q| q.0.pair)
            .collect();
        assert_eq!(open, vec!["p2".to_string()]);
        assert_eq!(
            s.answer("p2", 0.5, "web", "K3").unwrap(),
            AnswerOutcome::Stored
        );
    }

    #[test]
    fn sqlite_itself_refuses_a_question_naming_a_missing_segment() {
        let s = asked("foreign");
        for conn in [&s.conn, &Store::connect(&s.path).unwrap().conn] {
            let err = conn
                .execute(
                    "INSERT INTO questions (pair, segment_a, segment_b, poses, model_ids, created) VALUES ('bad', 1, 999, '{}', '[]', 0)",
                    [],
                )
                .expect_err("a question naming segment 999 was stored");
            assert!(err.to_string().contains("FOREIGN KEY"), "{err}");
        }
    }

    #[test]
    fn corrupt_store_is_named_and_refused_not_replaced() {
        let path = tmp("corrupt");
        std::fs::write(
            &path,
            b"this is not sqlite at all, just some bytes that go on for a while............",
        )
        .unwrap();
        let before = std::fs::read(&path).unwrap();
        let err = Store::open(&path)
            .err()
            .expect("opened a corrupt store")
            .to_string();
        assert!(
            err.contains("prefs.sqlite") && err.contains("corrupt"),
            "{err}"
        );
        assert_eq!(
            std::fs::read(&path).unwrap(),
            before,
            "the file was changed"
        );
    }
}
