//! Who may make the control node move over ROS 2: a learner holding the
//! cell's key.
//!
//! Every `Control` request carries an HMAC-SHA256 tag (the `auth` field) over
//! its fields and the instance id of the control node it is meant for (the
//! random id in that node's heartbeat, new at each start). The control node
//! refuses, with a logged reason, a request whose tag does not verify under
//! one of its keys, and one whose id is not above the highest that learner
//! sent ([`ReplayWindow`]: a resend of a served id gets silence, a late or
//! far-ahead one an error reply). A request recorded on the LAN
//! therefore cannot be sent again: not to the same control node (its id was
//! seen), not after a restart (another instance id).
//!
//! Why a MAC and not DDS Security: RustDDS 0.15's security plugins (behind
//! its and ros2-client's `security` feature) need OpenSSL (a C build or the
//! system library), a certificate authority, a certificate per participant
//! and signed governance and permissions documents on each host, to be
//! renewed before they expire; a Cyclone DDS peer in the lab would need the
//! same set. A per-cell shared key is one file copied to two hosts, leaves
//! the wire readable by any ROS 2 tool, and costs microseconds per request
//! (`cargo bench -p protocol --bench link`). What it does not do: hide the
//! traffic (captures go in clear, as on any unsecured ROS 2 graph).
//!
//! The control node signs what it sends back the same way. A reply's tag
//! ([`CellKeys::sign_reply`]) covers its instance id, the tag of the request
//! it answers and a SHA-256 digest of every field of the reply, pixels
//! included ([`FieldDigest`]), under the key that verified the request. So a
//! reply is the answer to one signed request only: a forged one, a recorded
//! one sent again, or the control node's refusal of a forged request under a
//! learner's ids does not verify against the learner's own request, and the
//! learner drops it. A heartbeat carries one tag per key of the control node
//! ([`CellKeys::sign_beat`]), so a learner still holding the old key verifies
//! it during a rotation.
//!
//! The key file holds one or more keys, one per line as 64 hex digits (`#`
//! starts a comment). The first signs; any verifies. Rotation: put the new
//! key first and the old one second on the control node, restart it, give
//! the learner the new key, then remove the old one. Files readable by the
//! group or others, or owned by another user than the node's or root, are
//! refused ([`read_private`], checked on the opened file).

use std::collections::{HashMap, VecDeque};
use std::path::{Path, PathBuf};

use hmac::{Hmac, Mac};
use sha2::Sha256;

/// Bytes of a key.
pub const KEY_BYTES: usize = 32;
/// Bytes of a request's tag.
pub const TAG_BYTES: usize = 32;
/// What the tag covers, first: the protocol and its version.
const DOMAIN: &[u8] = b"prefview/control/v1\0";
/// A reply's tag starts with this, so no tag of one kind verifies as another.
const REPLY_DOMAIN: &[u8] = b"prefview/control-reply/v1\0";
/// A heartbeat's tags start with this.
const BEAT_DOMAIN: &[u8] = b"prefview/heartbeat/v1\0";
/// Bytes of a [`FieldDigest`].
pub const DIGEST_BYTES: usize = 32;

/// Why a key file cannot be used; each names the file and the fix.
#[derive(Debug, thiserror::Error)]
pub enum KeyError {
    #[error("cannot read the cell key file {path}: {source} (make one with `control-node keygen --out {path}`)")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error(
        "the cell key file {path} can be read by {who} (mode {mode:o}): run `chmod 600 {path}`"
    )]
    Permissions {
        path: PathBuf,
        who: &'static str,
        mode: u32,
    },
    #[error("the cell key file {path} belongs to user {owner}, not to this user ({me}) or root: whoever owns it can change the key; `chown` it, or make one with `control-node keygen --out {path}`")]
    Owner { path: PathBuf, owner: u32, me: u32 },
    #[error("the cell key file {path}, line {line}: {reason}")]
    Format {
        path: PathBuf,
        line: usize,
        reason: String,
    },
    #[error("the cell key file {path} holds no key (one per line, 64 hex digits)")]
    Empty { path: PathBuf },
    #[error("cannot write the cell key file {path}: {source}")]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
}

/// Why a secret file (a cell key, the page's token) is not used.
#[derive(Debug)]
pub enum Private {
    /// It cannot be opened or read.
    Read(std::io::Error),
    /// The group or everyone may read it.
    Shared { who: &'static str, mode: u32 },
    /// Another user (not root) owns it, and so may change it.
    Owner { owner: u32, me: u32 },
}

/// Reads a secret file: mode and owner are checked on the opened file
/// (`fstat` of the descriptor that is then read), so the file read is the
/// file checked, even if its path is swapped meanwhile. Refused when its
/// group or others may read it, or when a user other than this one or root
/// owns it.
pub fn read_private(path: &Path) -> Result<String, Private> {
    use std::io::Read;
    use std::os::unix::fs::MetadataExt;
    let mut file = std::fs::File::open(path).map_err(Private::Read)?;
    let meta = file.metadata().map_err(Private::Read)?;
    let mode = meta.mode() & 0o777;
    if mode & 0o077 != 0 {
        let who = if mode & 0o007 != 0 {
            "everyone"
        } else {
            "its group"
        };
        return Err(Private::Shared { who, mode });
    }
    // SAFETY: geteuid has no preconditions and cannot fail.
    let me = unsafe { libc::geteuid() };
    if meta.uid() != me && meta.uid() != 0 {
        return Err(Private::Owner {
            owner: meta.uid(),
            me,
        });
    }
    let mut text = String::new();
    file.read_to_string(&mut text).map_err(Private::Read)?;
    Ok(text)
}

/// The cell's keys: the first signs, any verifies.
#[derive(Clone)]
pub struct CellKeys {
    keys: Vec<[u8; KEY_BYTES]>,
    path: PathBuf,
}

impl std::fmt::Debug for CellKeys {
    // Never the key bytes: a debug log of the config must not leak them.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CellKeys")
            .field("path", &self.path)
            .field("keys", &self.keys.len())
            .finish()
    }
}

impl CellKeys {
    /// Reads `path`, refusing it when the group or others may read it or
    /// another user owns it ([`read_private`]).
    pub fn load(path: &Path) -> Result<Self, KeyError> {
        let path_buf = || path.to_path_buf();
        let text = read_private(path).map_err(|e| match e {
            Private::Read(source) => KeyError::Read {
                path: path_buf(),
                source,
            },
            Private::Shared { who, mode } => KeyError::Permissions {
                path: path_buf(),
                who,
                mode,
            },
            Private::Owner { owner, me } => KeyError::Owner {
                path: path_buf(),
                owner,
                me,
            },
        })?;
        Self::parse(&text, path)
    }

    /// Keys from the file's text (`path` names it in errors).
    pub fn parse(text: &str, path: &Path) -> Result<Self, KeyError> {
        let mut keys = vec![];
        for (i, line) in text.lines().enumerate() {
            let line = line.split('#').next().unwrap_or("").trim();
            if line.is_empty() {
                continue;
            }
            let bytes = data_encoding::HEXLOWER_PERMISSIVE
                .decode(line.as_bytes())
                .map_err(|e| KeyError::Format {
                    path: path.into(),
                    line: i + 1,
                    reason: format!("not hex ({e})"),
                })?;
            let key: [u8; KEY_BYTES] = bytes.try_into().map_err(|b: Vec<u8>| KeyError::Format {
                path: path.into(),
                line: i + 1,
                reason: format!(
                    "a key is {KEY_BYTES} bytes (64 hex digits), this one {}",
                    b.len()
                ),
            })?;
            keys.push(key);
        }
        if keys.is_empty() {
            return Err(KeyError::Empty { path: path.into() });
        }
        Ok(Self {
            keys,
            path: path.into(),
        })
    }

    /// Writes a new random key to `path` (mode 600); an existing file is kept.
    pub fn generate(path: &Path) -> Result<(), KeyError> {
        use rand::TryRngCore;
        use std::io::Write;
        use std::os::unix::fs::OpenOptionsExt;
        let mut key = [0u8; KEY_BYTES];
        rand::rngs::OsRng
            .try_fill_bytes(&mut key)
            .map_err(|e| KeyError::Write {
                path: path.into(),
                source: std::io::Error::other(format!("no randomness from the OS: {e}")),
            })?;
        let write = |source| KeyError::Write {
            path: path.into(),
            source,
        };
        let mut f = std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .mode(0o600)
            .open(path)
            .map_err(write)?;
        writeln!(
            f,
            "# PrefView cell key (HMAC-SHA256 of Control requests). Same file on both hosts; mode 600.\n{}",
            data_encoding::HEXLOWER.encode(&key)
        )
        .and_then(|()| f.sync_all())
        .map_err(write)
    }

    /// The file the keys came from.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The tag of a request meant for control-node instance `instance`.
    pub fn sign(&self, instance: u64, fields: &RequestFields<'_>) -> Vec<u8> {
        tag(&self.keys[0], instance, fields).to_vec()
    }

    /// Whether `tag` is a request's tag under one of the keys (constant time per key).
    pub fn verify(&self, instance: u64, fields: &RequestFields<'_>, tag: &[u8]) -> bool {
        self.verifying_key(instance, fields, tag).is_some()
    }

    /// Which key `tag` verifies under (its index in the file), if any: the
    /// key the reply to that request is signed with.
    pub fn verifying_key(
        &self,
        instance: u64,
        fields: &RequestFields<'_>,
        tag: &[u8],
    ) -> Option<usize> {
        self.keys
            .iter()
            .position(|k| mac(k, instance, fields).verify_slice(tag).is_ok())
    }

    /// The tag of a reply from control-node instance `instance` to the
    /// request whose tag is `request_tag`, `digest` being the reply's
    /// [`FieldDigest`], under key `key` (the one that verified the request;
    /// the first when none did).
    pub fn sign_reply(
        &self,
        key: usize,
        instance: u64,
        request_tag: &[u8],
        digest: &[u8; DIGEST_BYTES],
    ) -> Vec<u8> {
        let k = self.keys.get(key).unwrap_or(&self.keys[0]);
        reply_mac(k, instance, request_tag, digest)
            .finalize()
            .into_bytes()
            .to_vec()
    }

    /// Whether `tag` is the tag of a reply to the request tagged
    /// `request_tag`, under one of the keys.
    pub fn verify_reply(
        &self,
        instance: u64,
        request_tag: &[u8],
        digest: &[u8; DIGEST_BYTES],
        tag: &[u8],
    ) -> bool {
        self.keys.iter().any(|k| {
            reply_mac(k, instance, request_tag, digest)
                .verify_slice(tag)
                .is_ok()
        })
    }

    /// The tags of a heartbeat of instance `instance` whose fields digest to
    /// `digest`: one per key, concatenated, so a learner holding any of them
    /// verifies it (the old key and the new during a rotation).
    pub fn sign_beat(&self, instance: u64, digest: &[u8; DIGEST_BYTES]) -> Vec<u8> {
        self.keys
            .iter()
            .flat_map(|k| beat_mac(k, instance, digest).finalize().into_bytes())
            .collect()
    }

    /// Whether one of the tags in `auth` (a heartbeat's) verifies under one
    /// of the keys. At most 8 tags are looked at.
    pub fn verify_beat(&self, instance: u64, digest: &[u8; DIGEST_BYTES], auth: &[u8]) -> bool {
        if auth.is_empty() || !auth.len().is_multiple_of(TAG_BYTES) {
            return false;
        }
        auth.chunks(TAG_BYTES).take(8).any(|tag| {
            self.keys
                .iter()
                .any(|k| beat_mac(k, instance, digest).verify_slice(tag).is_ok())
        })
    }
}

fn reply_mac(
    key: &[u8; KEY_BYTES],
    instance: u64,
    request_tag: &[u8],
    digest: &[u8; DIGEST_BYTES],
) -> Hmac<Sha256> {
    let mut m = <Hmac<Sha256> as Mac>::new_from_slice(key).expect("HMAC takes any key length");
    m.update(REPLY_DOMAIN);
    m.update(&instance.to_le_bytes());
    m.update(&(request_tag.len() as u32).to_le_bytes());
    m.update(request_tag);
    m.update(digest);
    m
}

fn beat_mac(key: &[u8; KEY_BYTES], instance: u64, digest: &[u8; DIGEST_BYTES]) -> Hmac<Sha256> {
    let mut m = <Hmac<Sha256> as Mac>::new_from_slice(key).expect("HMAC takes any key length");
    m.update(BEAT_DOMAIN);
    m.update(&instance.to_le_bytes());
    m.update(digest);
    m
}

/// SHA-256 over a message's fields, each written with its length or width,
/// so that no two different messages give the same bytes: what a reply's
/// or a heartbeat's tag covers (the pixels are hashed once, then the tag
/// is a MAC of 32 bytes under each key).
#[derive(Clone, Default)]
pub struct FieldDigest(Sha256);

impl FieldDigest {
    pub fn u64(mut self, v: u64) -> Self {
        sha2::Digest::update(&mut self.0, v.to_le_bytes());
        self
    }
    pub fn u32(mut self, v: u32) -> Self {
        sha2::Digest::update(&mut self.0, v.to_le_bytes());
        self
    }
    pub fn i32(mut self, v: i32) -> Self {
        sha2::Digest::update(&mut self.0, v.to_le_bytes());
        self
    }
    pub fn u8(mut self, v: u8) -> Self {
        sha2::Digest::update(&mut self.0, [v]);
        self
    }
    /// Bytes of any length: their length first.
    pub fn bytes(mut self, v: &[u8]) -> Self {
        sha2::Digest::update(&mut self.0, (v.len() as u64).to_le_bytes());
        sha2::Digest::update(&mut self.0, v);
        self
    }
    pub fn str(self, v: &str) -> Self {
        self.bytes(v.as_bytes())
    }
    pub fn finish(self) -> [u8; DIGEST_BYTES] {
        sha2::Digest::finalize(self.0).into()
    }
}

/// The fields of a `Control` request that its tag covers: all of them.
#[derive(Debug, Clone, Copy)]
pub struct RequestFields<'a> {
    pub client_id: u64,
    pub request_id: u64,
    pub request: &'a str,
    pub viewpoint_id: u32,
    pub timeout_ms: u32,
}

fn mac(key: &[u8; KEY_BYTES], instance: u64, r: &RequestFields<'_>) -> Hmac<Sha256> {
    let mut m = <Hmac<Sha256> as Mac>::new_from_slice(key).expect("HMAC takes any key length");
    m.update(DOMAIN);
    m.update(&instance.to_le_bytes());
    m.update(&r.client_id.to_le_bytes());
    m.update(&r.request_id.to_le_bytes());
    m.update(&(r.request.len() as u32).to_le_bytes());
    m.update(r.request.as_bytes());
    m.update(&r.viewpoint_id.to_le_bytes());
    m.update(&r.timeout_ms.to_le_bytes());
    m
}

fn tag(key: &[u8; KEY_BYTES], instance: u64, r: &RequestFields<'_>) -> [u8; TAG_BYTES] {
    mac(key, instance, r).finalize().into_bytes().into()
}

/// Microseconds since the Unix epoch (0 on a clock set before it): how
/// learners number their requests and what the replay window holds them to.
pub(crate) fn unix_micros() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_micros() as u64)
        .unwrap_or(0)
}

/// What the replay window says of a request id.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Seen {
    /// Above the highest id this learner sent (or its first): serve it.
    Fresh,
    /// An id already served (a learner's resend of its last request, or a
    /// replay of one recorded on the wire): answer nothing.
    Again,
    /// Below the highest id and not known to be served: a request held
    /// back and delivered late, or older than the window. Refuse, with an
    /// error reply.
    Late { highest: u64 },
    /// More than [`ReplayWindow::MAX_AHEAD_US`] ahead of this host's
    /// clock (`now_us`, microseconds since the epoch): refuse; nothing is
    /// recorded.
    TooFar { now_us: u64 },
}

/// Request ids each learner (client id) has sent: only ids above its
/// highest are served, so a signed request held back from the wire and
/// delivered after a later one is refused. Learners send one request at a
/// time with increasing ids (a resend keeps its id), so a legitimate request
/// is never below the highest. The last [`ReplayWindow::WIDTH`] ids below the
/// highest that were served are remembered, so a resend is told from a late
/// request: the first gets silence, the second an error reply.
#[derive(Debug, Default)]
pub struct ReplayWindow {
    /// client id → (highest id, bit i set: highest − i served).
    clients: HashMap<u64, (u64, u64)>,
    /// Client ids, least recently heard first (to forget the oldest).
    order: VecDeque<u64>,
}

impl ReplayWindow {
    /// Served ids below a client's highest that are still told apart.
    pub const WIDTH: u64 = 64;
    /// How far ahead of this host's clock an id may be, microseconds: a
    /// learner numbers its requests from its microsecond clock at start, one
    /// after another, so an id an hour ahead is a forgery or a learner whose
    /// clock is off, and serving it would make every later id of the real
    /// learner look late.
    pub const MAX_AHEAD_US: u64 = 3_600_000_000;
    /// Learners remembered; the least recently heard is forgotten beyond it.
    pub const CLIENTS: usize = 1024;

    /// Records `id` from `client` and says whether to serve it, against this
    /// host's clock.
    pub fn check(&mut self, client: u64, id: u64) -> Seen {
        self.check_at(client, id, unix_micros())
    }

    /// [`Self::check`] with the clock given: `now_us` microseconds since the epoch.
    pub fn check_at(&mut self, client: u64, id: u64, now_us: u64) -> Seen {
        if id > now_us.saturating_add(Self::MAX_AHEAD_US) {
            return Seen::TooFar { now_us };
        }
        let seen = match self.clients.get_mut(&client) {
            None => {
                self.clients.insert(client, (id, 1));
                Seen::Fresh
            }
            Some((highest, bits)) => {
                if id > *highest {
                    let shift = id - *highest;
                    *bits = if shift >= Self::WIDTH {
                        0
                    } else {
                        *bits << shift
                    } | 1;
                    *highest = id;
                    Seen::Fresh
                } else if *highest - id < Self::WIDTH && *bits & (1u64 << (*highest - id)) != 0 {
                    Seen::Again
                } else {
                    Seen::Late { highest: *highest }
                }
            }
        };
        if let Some(i) = self.order.iter().position(|c| *c == client) {
            self.order.remove(i);
        }
        self.order.push_back(client);
        while self.order.len() > Self::CLIENTS {
            if let Some(old) = self.order.pop_front() {
                self.clients.remove(&old);
            }
        }
        seen
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn keys(text: &str) -> CellKeys {
        CellKeys::parse(text, Path::new("cell.key")).unwrap()
    }

    const K1: &str = "000102030405060708090a0b0c0d0e0f101112131415161718191a1b1c1d1e1f";
    const K2: &str = "ffeeddccbbaa99887766554433221100ffeeddccbbaa99887766554433221100";

    fn fields(request: &str) -> RequestFields<'_> {
        RequestFields {
            client_id: 7,
            request_id: 8,
            request,
            viewpoint_id: 12,
            timeout_ms: 60_000,
        }
    }

    #[test]
    fn a_tag_verifies_only_for_its_fields_its_instance_and_a_key_of_the_cell() {
        let k = keys(K1);
        let f = fields("move_and_capture");
        let t = k.sign(99, &f);
        assert_eq!(t.len(), TAG_BYTES);
        assert!(k.verify(99, &f, &t));
        // Another instance: a request recorded before a restart.
        assert!(!k.verify(100, &f, &t));
        // Any field changed.
        for g in [
            RequestFields { client_id: 6, ..f },
            RequestFields { request_id: 9, ..f },
            RequestFields {
                viewpoint_id: 13,
                ..f
            },
            RequestFields { timeout_ms: 1, ..f },
            fields("home"),
        ] {
            assert!(!k.verify(99, &g, &t), "{g:?}");
        }
        // Another cell's key, a cut tag, no tag.
        assert!(!keys(K2).verify(99, &f, &t));
        assert!(!k.verify(99, &f, &t[..16]));
        assert!(!k.verify(99, &f, &[]));
    }

    #[test]
    fn a_reply_verifies_only_as_the_answer_to_its_request_and_a_beat_under_any_key_of_the_cell() {
        let k = keys(K1);
        let f = fields("move_and_capture");
        let request_tag = k.sign(99, &f);
        let digest = FieldDigest::default().u64(7).str("captured").finish();
        let tag = k.sign_reply(0, 99, &request_tag, &digest);
        assert_eq!(tag.len(), TAG_BYTES);
        assert!(k.verify_reply(99, &request_tag, &digest, &tag));
        // The answer to another request (a refusal drawn by a forger's
        // request under the same ids), another instance, other contents,
        // another cell: not this request's answer.
        let forged_request = k.sign(99, &fields("home"));
        assert!(!k.verify_reply(99, &forged_request, &digest, &tag));
        assert!(!k.verify_reply(99, &[], &digest, &tag));
        assert!(!k.verify_reply(100, &request_tag, &digest, &tag));
        let other = FieldDigest::default().u64(7).str("capturee").finish();
        assert!(!k.verify_reply(99, &request_tag, &other, &tag));
        assert!(!keys(K2).verify_reply(99, &request_tag, &digest, &tag));
        // A request's tag is not a reply's, nor a beat's (each kind has its domain).
        assert!(!k.verify_beat(99, &digest, &tag));
        assert!(!k.verify(99, &f, &tag));

        // A heartbeat: one tag per key, so a learner holding either key of
        // a rotation verifies it, and a third cell's does not.
        let both = keys(&format!("{K2}\n{K1}\n"));
        let beat = both.sign_beat(5, &digest);
        assert_eq!(beat.len(), 2 * TAG_BYTES);
        assert!(keys(K1).verify_beat(5, &digest, &beat));
        assert!(keys(K2).verify_beat(5, &digest, &beat));
        let k3 = keys(&"ab".repeat(32));
        assert!(!k3.verify_beat(5, &digest, &beat));
        assert!(!keys(K1).verify_beat(6, &digest, &beat));
        assert!(!keys(K1).verify_beat(5, &other, &beat));
        for cut in [&beat[..0], &beat[..31], &beat[..33]] {
            assert!(!keys(K1).verify_beat(5, &digest, cut));
        }
        // The reply is signed under the key that verified the request.
        let old = both.sign_reply(1, 99, &request_tag, &digest);
        assert!(keys(K1).verify_reply(99, &request_tag, &digest, &old));
        assert!(!keys(K2).verify_reply(99, &request_tag, &digest, &old));
        assert_eq!(both.verifying_key(99, &f, &request_tag), Some(1));
    }

    #[test]
    fn field_digests_tell_apart_fields_that_would_concatenate_alike() {
        let a = FieldDigest::default().str("ab").str("c").finish();
        let b = FieldDigest::default().str("a").str("bc").finish();
        assert_ne!(a, b);
        assert_ne!(
            FieldDigest::default().u32(1).finish(),
            FieldDigest::default().u64(1).finish()
        );
        assert_eq!(a, FieldDigest::default().str("ab").str("c").finish());
    }

    #[test]
    fn during_rotation_both_keys_verify_and_the_first_signs() {
        let both = keys(&format!(
            "# new\n{K2}\n# old, until the learner has the new one\n{K1}\n"
        ));
        let f = fields("ping");
        assert!(both.verify(1, &f, &keys(K1).sign(1, &f)));
        assert!(both.verify(1, &f, &keys(K2).sign(1, &f)));
        assert_eq!(both.sign(1, &f), keys(K2).sign(1, &f));
    }

    #[test]
    fn a_key_file_another_user_owns_is_refused_and_the_checks_are_of_the_file_read() {
        let dir = std::env::temp_dir().join(format!("prefview-auth-owner-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("cell.key");
        CellKeys::generate(&path).unwrap();
        assert!(read_private(&path).unwrap().contains("PrefView cell key"));
        // A link to the key reads the key, and is judged by the key's mode.
        let link = dir.join("link.key");
        std::os::unix::fs::symlink(&path, &link).unwrap();
        CellKeys::load(&link).expect("a link to a private key");
        // SAFETY: geteuid has no preconditions.
        if unsafe { libc::geteuid() } == 0 {
            // As root the test can give the file away: to a user who is not
            // this one (root) and not root.
            std::os::unix::fs::chown(&path, Some(4242), None).unwrap();
            let e = CellKeys::load(&path).unwrap_err().to_string();
            assert!(
                e.contains("belongs to user 4242") && e.contains("chown"),
                "{e}"
            );
            assert!(matches!(
                read_private(&link),
                Err(Private::Owner { owner: 4242, .. })
            ));
        } else {
            // Not root: a file of this user's passes, and root's would too;
            // the refusal is checked where the tests run as root (CI).
            assert!(read_private(&path).is_ok());
        }
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn bad_key_files_are_refused_naming_the_line_and_the_fix() {
        let e = CellKeys::parse("abcd\n", Path::new("c.key"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("line 1") && e.contains("64 hex digits"), "{e}");
        let e = CellKeys::parse(&format!("{K1}\nnot hex at all\n"), Path::new("c.key"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("line 2") && e.contains("not hex"), "{e}");
        let e = CellKeys::parse("# nothing\n\n", Path::new("c.key"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("holds no key"), "{e}");
    }

    #[test]
    fn a_generated_key_is_private_and_readable_and_a_shared_one_is_refused() {
        use std::os::unix::fs::PermissionsExt;
        let dir = std::env::temp_dir().join(format!("prefview-auth-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("cell.key");
        let _ = std::fs::remove_file(&path);
        CellKeys::generate(&path).unwrap();
        let mode = std::fs::metadata(&path).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o600);
        let k = CellKeys::load(&path).unwrap();
        let f = fields("describe");
        assert!(k.verify(5, &f, &k.sign(5, &f)));
        // Never overwritten: a second generate fails and the key stays.
        assert!(CellKeys::generate(&path).is_err());
        assert!(CellKeys::load(&path).unwrap().verify(5, &f, &k.sign(5, &f)));
        // Two keys made the same way differ.
        let other = dir.join("other.key");
        let _ = std::fs::remove_file(&other);
        CellKeys::generate(&other).unwrap();
        assert!(!CellKeys::load(&other)
            .unwrap()
            .verify(5, &f, &k.sign(5, &f)));
        for (mode, who) in [(0o640, "its group"), (0o604, "everyone")] {
            std::fs::set_permissions(&path, std::fs::Permissions::from_mode(mode)).unwrap();
            let e = CellKeys::load(&path).unwrap_err().to_string();
            assert!(e.contains(who) && e.contains("chmod 600"), "{e}");
        }
        assert!(
            !format!("{k:?}").contains("0102"),
            "the debug form shows no key bytes"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn the_replay_window_serves_each_id_once_and_refuses_old_ones() {
        let mut w = ReplayWindow::default();
        assert_eq!(w.check(1, 10), Seen::Fresh);
        assert_eq!(w.check(1, 10), Seen::Again);
        assert_eq!(w.check(1, 12), Seen::Fresh);
        // Below the highest and never served (held back, delivered late): refused.
        assert_eq!(w.check(1, 11), Seen::Late { highest: 12 });
        assert_eq!(w.check(1, 11), Seen::Late { highest: 12 });
        // Served ones below the highest are still resends, not late.
        assert_eq!(w.check(1, 10), Seen::Again);
        assert_eq!(w.check(1, 12 + ReplayWindow::WIDTH), Seen::Fresh);
        // Beyond the window nothing is known: late.
        assert_eq!(w.check(1, 12), Seen::Late { highest: 76 });
        assert_eq!(w.check(1, 13), Seen::Late { highest: 76 });
        // Other learners have their own ids.
        assert_eq!(w.check(2, 10), Seen::Fresh);
        // A jump ahead is served and forgets what was below.
        assert_eq!(w.check(2, 10_000), Seen::Fresh);
        assert_eq!(w.check(2, 9_999), Seen::Late { highest: 10_000 });
        assert_eq!(w.check(2, 10), Seen::Late { highest: 10_000 });
        // Ids from a learner's clock at start are served; more than an hour
        // ahead of this host's clock is refused, recording nothing, and the
        // learner's next id is still served.
        let now = 1_766_300_000_000_000; // 2025-12-21 in microseconds
        assert_eq!(w.check_at(3, now - 5_000_000, now), Seen::Fresh);
        let far = now + ReplayWindow::MAX_AHEAD_US + 1;
        assert_eq!(w.check_at(3, far, now), Seen::TooFar { now_us: now });
        assert_eq!(w.check_at(3, u64::MAX, now), Seen::TooFar { now_us: now });
        assert_eq!(w.check_at(3, now - 4_999_999, now), Seen::Fresh);
        assert_eq!(
            w.check_at(3, now + ReplayWindow::MAX_AHEAD_US, now),
            Seen::Fresh
        );
        assert_eq!(w.check_at(4, far, now), Seen::TooFar { now_us: now });
        assert_eq!(w.clients.len(), 3, "a refused id records no learner");
    }

    #[test]
    fn the_replay_window_forgets_the_least_recently_heard_learner_first() {
        let mut w = ReplayWindow::default();
        w.check(0, 1);
        for c in 1..=ReplayWindow::CLIENTS as u64 {
            w.check(c, 1);
            // Learner 0 keeps talking, so it is never the one forgotten.
            assert_eq!(w.check(0, c + 1), Seen::Fresh);
        }
        assert_eq!(w.clients.len(), ReplayWindow::CLIENTS);
        assert_eq!(w.check(0, ReplayWindow::CLIENTS as u64 + 1), Seen::Again);
        // Learner 1 was forgotten: its id 1 looks new again (harmless: only
        // a key holder gets this far, and its requests have moved on).
        assert_eq!(w.check(1, 1), Seen::Fresh);
    }
}
