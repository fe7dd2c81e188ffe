//! The session recording: `<session>/session.mcap`, profile `ros2`, its
//! channels (topics, encodings, schemas: the live view serves the same ones
//! through [`Tee`]) and the scene's ROS markers ([`markers`]). It may import
//! `protocol` (the messages and their ROS forms), `recon` (a reconstruction's
//! scores) and `store` (answers, marks): nothing of the learner, which
//! re-exports it as `learner_node::record`.
//!
//! Captures go on the topics a ROS 2 graph would carry them on, as CDR with
//! full `ros2msg` schemas (Foxglove and `ros2 bag` read them): colour images
//! and ROI masks (`sensor_msgs/msg/Image`), `CameraInfo`, `JointState`, the
//! camera pose (`tf2_msgs/msg/TFMessage` on `/tf` and a
//! `geometry_msgs/msg/PoseStamped`). The session's own records — actions,
//! segments, reconstructions, preferences, rounds, the report — are JSON on
//! `/prefview/*` channels with JSON schemas.
//!
//! Records are written unchunked and flushed to the OS one by one, so a
//! `kill -9` loses at most the record being written; [`read`] reads such a
//! truncated file up to its last whole record, and a resumed session first
//! copies what the old file holds into a new one, then carries on.
//!
//! All messages of one capture share the MCAP `sequence` number, the
//! recorder's capture index (`/prefview/action` carries it as `index`).

mod bounds;
pub mod channels;
pub mod markers;

pub use channels::*;

use std::collections::BTreeMap;
use std::fs::{self, File};
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use mcap::records::MessageHeader;
use mcap::{Message, WriteOptions, Writer};
use protocol::ros::{self, RosMessage};
use protocol::{CameraIntrinsics, Capture, CaptureMeta, Description};
use serde::{Deserialize, Serialize};

use crate::markers as scene;
use recon::metrics::Scores;
use store::Preference;

/// File name of the recording inside a session directory.
pub const FILE_NAME: &str = "session.mcap";

/// `/prefview/roi/clicks`: one image's marks.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RoiClicksRecord {
    pub viewpoint: u32,
    pub clicks: Vec<store::Click>,
    /// Who marked (`synthetic`, `file`, `web`) and which segmenter made the mask.
    pub operator: String,
    pub segmenter: String,
}

const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";

/// A recording problem, naming the file.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RecordError {
    #[error("{path}: cannot read ({source})")]
    Open {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path} is not an MCAP file (it starts with {start:02x?}, not the MCAP magic 89 4d 43 41 50 30 0d 0a){hint}")]
    Foreign {
        path: PathBuf,
        start: Vec<u8>,
        hint: &'static str,
    },
    #[error("cannot write the session recording {path} (disk full?); everything before this record is intact, and running again with the same --session-dir resumes once there is room")]
    Write {
        path: PathBuf,
        source: mcap::McapError,
    },
    #[error("{path} holds no PrefView session ({what}); was it recorded by `learner-node`?")]
    NotASession { path: PathBuf, what: String },
}

/// `/prefview/session`: what a replay needs to start from.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SessionRecord {
    /// The learner configuration in force.
    pub config: serde_json::Value,
    pub description: Description,
    /// True when this run resumed an earlier one in the same directory.
    pub resumed: bool,
    /// `learner-node` version that wrote it.
    pub version: String,
}

/// `/prefview/action`: one move and capture.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ActionRecord {
    /// The recorder's capture index (= MCAP sequence of the capture's messages).
    pub index: u32,
    /// Round of the session the capture belongs to (0: exploration and ground truth).
    pub round: u32,
    pub meta: CaptureMeta,
    pub has_roi_mask: bool,
}

/// `/prefview/reconstruction`: a segment's reconstruction and its scores.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ReconstructionRecord {
    pub segment: i64,
    pub backend: String,
    pub model_path: String,
    pub scores: Scores,
}

/// `/prefview/learning`: what a plot of the learning shows, per round.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct LearningRecord {
    pub round: u32,
    /// Fraction of the answers the reward model orders as the operator did.
    pub reward_train_accuracy: f64,
    /// The same on the held-out answers, when any were held out.
    pub reward_holdout_accuracy: Option<f64>,
    /// Mean episode return of the round's last PPO rollout.
    pub ppo_return: Option<f64>,
}

/// `/prefview/preference`: one stored answer with the camera poses of both sides.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PreferenceRecord {
    pub preference: Preference,
    pub poses: serde_json::Value,
}

fn unix_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

/// Writes `session.mcap` as the session goes.
pub struct Recorder {
    path: PathBuf,
    writer: Writer<BufWriter<File>>,
    sync: File,
    channels: BTreeMap<&'static str, u16>,
    next_index: u32,
    /// Pairs whose answers the file holds (an earlier run's included).
    answers: std::collections::HashSet<String>,
    /// Bytes handed to the file so far (for the overhead figures).
    pub bytes_written: u64,
    /// The live view, which gets every new message too.
    live: Option<std::sync::Arc<dyn Tee>>,
}

impl Recorder {
    /// Creates `path`, or — when an earlier run of the session left one —
    /// copies every whole record it holds into a fresh file that replaces it,
    /// then continues after them. A file that is not MCAP is refused untouched.
    pub fn open(path: &Path) -> Result<Self, RecordError> {
        let previous = if path.exists() {
            let r = read(path)?;
            if let Some(e) = &r.damage {
                tracing::warn!(file = %path.display(), damage = %e, messages = r.messages.len(), "the earlier run's recording was cut short; keeping its {} whole records", r.messages.len());
            }
            Some(r)
        } else {
            None
        };
        let tmp = path.with_extension("mcap.tmp");
        let mut rec = Self::create(&tmp, path, true)?;
        if let Some(prev) = &previous {
            rec.copy_messages(&prev.messages)?;
            rec.next_index = prev
                .messages
                .iter()
                .filter(|m| m.channel.topic == ACTION_TOPIC)
                .map(|m| m.sequence + 1)
                .max()
                .unwrap_or(0);
            rec.answers = prev
                .messages
                .iter()
                .filter(|m| m.channel.topic == PREFERENCE_TOPIC)
                .filter_map(|m| serde_json::from_slice::<PreferenceRecord>(&m.data).ok())
                .map(|p| p.preference.pair)
                .collect();
        }
        rec.flush()?;
        rec.sync.sync_all().map_err(|e| RecordError::Write {
            path: path.into(),
            source: e.into(),
        })?;
        fs::rename(&tmp, path).map_err(|e| RecordError::Write {
            path: path.into(),
            source: e.into(),
        })?;
        Ok(rec)
    }

    fn create(file: &Path, name: &Path, with_channels: bool) -> Result<Self, RecordError> {
        let werr = |source: mcap::McapError| RecordError::Write {
            path: name.into(),
            source,
        };
        let f = File::create(file).map_err(|e| werr(e.into()))?;
        // mcap's Writer does not lend its inner writer: sync through a second handle.
        let sync = f.try_clone().map_err(|e| werr(e.into()))?;
        let writer = WriteOptions::new()
            .profile("ros2")
            .library(concat!("prefview learner-node ", env!("CARGO_PKG_VERSION")))
            .compression(None)
            .use_chunks(false)
            .create(BufWriter::with_capacity(1 << 20, f))
            .map_err(werr)?;
        let mut rec = Self {
            path: name.into(),
            writer,
            sync,
            channels: BTreeMap::new(),
            next_index: 0,
            answers: Default::default(),
            bytes_written: 0,
            live: None,
        };
        if !with_channels {
            return Ok(rec);
        }
        for c in channels() {
            let s = rec
                .writer
                .add_schema(c.schema_name, c.schema_encoding, &c.schema)
                .map_err(werr)?;
            let id = rec
                .writer
                .add_channel(s, c.topic, c.message_encoding, &BTreeMap::new())
                .map_err(werr)?;
            rec.channels.insert(c.topic, id);
        }
        Ok(rec)
    }

    fn werr(&self, source: mcap::McapError) -> RecordError {
        RecordError::Write {
            path: self.path.clone(),
            source,
        }
    }

    /// Copies messages read from another file, adding their channels as needed.
    fn copy_messages(&mut self, messages: &[Message<'static>]) -> Result<(), RecordError> {
        let mut ids: BTreeMap<u16, u16> = BTreeMap::new();
        for m in messages {
            let id = match ids.get(&m.channel.id) {
                Some(id) => *id,
                None => {
                    let schema = match &m.channel.schema {
                        Some(s) => self
                            .writer
                            .add_schema(&s.name, &s.encoding, &s.data)
                            .map_err(|e| self.werr(e))?,
                        None => 0,
                    };
                    let id = self
                        .writer
                        .add_channel(
                            schema,
                            &m.channel.topic,
                            &m.channel.message_encoding,
                            &m.channel.metadata,
                        )
                        .map_err(|e| self.werr(e))?;
                    ids.insert(m.channel.id, id);
                    id
                }
            };
            self.put_raw(id, m.sequence, m.log_time, m.publish_time, &m.data)?;
        }
        Ok(())
    }

    fn put_raw(
        &mut self,
        channel_id: u16,
        sequence: u32,
        log_time: u64,
        publish_time: u64,
        data: &[u8],
    ) -> Result<(), RecordError> {
        self.writer
            .write_to_known_channel(
                &MessageHeader {
                    channel_id,
                    sequence,
                    log_time,
                    publish_time,
                },
                data,
            )
            .map_err(|e| self.werr(e))?;
        self.bytes_written += data.len() as u64 + 31;
        Ok(())
    }

    fn put(
        &mut self,
        topic: &str,
        sequence: u32,
        time: u64,
        data: &[u8],
    ) -> Result<(), RecordError> {
        let id = self.channels[topic];
        self.put_raw(id, sequence, time, time, data)?;
        if let Some(live) = &self.live {
            live.publish(topic, time, data);
        }
        Ok(())
    }

    /// Sends every message recorded from now on to the live view as well.
    pub fn set_live(&mut self, live: std::sync::Arc<dyn Tee>) {
        self.live = Some(live);
    }

    /// Records a ROS message on one of the scene's channels ([`crate::markers`]).
    pub fn ros<M: RosMessage>(
        &mut self,
        topic: &'static str,
        time_ns: u64,
        msg: &M,
    ) -> Result<(), RecordError> {
        self.put(topic, 0, time_ns, &ros::to_cdr(msg))?;
        self.flush()
    }

    /// Hands everything written so far to the OS (a kill -9 keeps it).
    pub fn flush(&mut self) -> Result<(), RecordError> {
        self.writer.flush().map_err(|e| self.werr(e))
    }

    /// Records a JSON record on one of the `/prefview/*` channels.
    pub fn json<T: Serialize>(
        &mut self,
        topic: &'static str,
        value: &T,
    ) -> Result<(), RecordError> {
        let data = serde_json::to_vec(value).expect("records serialise to JSON");
        self.put(topic, 0, unix_ns(), &data)?;
        self.flush()
    }

    /// Whether the answer to `pair` is in the file.
    pub fn has_answer(&self, pair: &str) -> bool {
        self.answers.contains(pair)
    }

    /// Records an answer once (a second call for the same pair writes nothing).
    pub fn answer(
        &mut self,
        preference: Preference,
        poses: serde_json::Value,
    ) -> Result<(), RecordError> {
        if self.answers.contains(&preference.pair) {
            return Ok(());
        }
        let pair = preference.pair.clone();
        self.json(PREFERENCE_TOPIC, &PreferenceRecord { preference, poses })?;
        self.answers.insert(pair);
        Ok(())
    }

    /// Records one marked image: the mask (mono8, in the capture's optical
    /// frame, stamped with the capture's time) and the clicks behind it.
    pub fn roi_marks(
        &mut self,
        clicks: &RoiClicksRecord,
        mask: &[u8],
        width: u32,
        height: u32,
        stamp_ns: u64,
    ) -> Result<(), RecordError> {
        let image = protocol::Image::new(
            protocol::ImageLayout::packed(width, height, protocol::Encoding::Mono8),
            mask.to_vec(),
        )
        .expect("a packed mask");
        let header = ros::Header {
            stamp: ros::Time::from_ns(stamp_ns),
            frame_id: ros::CAMERA_FRAME.into(),
        };
        let t = unix_ns();
        self.put(
            ROI_MARKS_TOPIC,
            clicks.viewpoint,
            t,
            &ros::image_to_cdr(&image, header),
        )?;
        self.json(ROI_CLICKS_TOPIC, clicks)?;
        self.flush()
    }

    /// Records a capture: image, mask, camera info, joint states, tf, camera pose and the action.
    pub fn capture(
        &mut self,
        c: &Capture,
        round: u32,
        joint_names: &[String],
        k: &CameraIntrinsics,
    ) -> Result<u32, RecordError> {
        let index = self.next_index;
        self.next_index += 1;
        let t = c.meta.stamp_ns;
        let stamp = ros::Time::from_ns(t);
        let header = |frame: &str| ros::Header {
            stamp,
            frame_id: frame.into(),
        };
        self.put(
            ros::IMAGE_TOPIC,
            index,
            t,
            &ros::image_to_cdr(&c.image, header(ros::CAMERA_FRAME)),
        )?;
        if let Some(m) = &c.roi_mask {
            self.put(
                ros::ROI_MASK_TOPIC,
                index,
                t,
                &ros::image_to_cdr(m, header(ros::CAMERA_FRAME)),
            )?;
            self.put(
                ros::ROI_OUTLINE_TOPIC,
                index,
                t,
                &ros::to_cdr(&scene::roi_outline(m, header(ros::CAMERA_FRAME))),
            )?;
        }
        self.put(
            ros::CAMERA_INFO_TOPIC,
            index,
            t,
            &ros::to_cdr(&ros::CameraInfo::pinhole(k, header(ros::CAMERA_FRAME))),
        )?;
        self.put(
            ros::JOINT_STATES_TOPIC,
            index,
            t,
            &ros::to_cdr(&ros::JointState {
                header: header(""),
                name: joint_names.to_vec(),
                position: c.meta.joint_positions.clone(),
                velocity: vec![],
                effort: vec![],
            }),
        )?;
        self.put(
            ros::TF_TOPIC,
            index,
            t,
            &ros::to_cdr(&ros::TfMessage::single(
                stamp,
                ros::WORLD_FRAME,
                ros::CAMERA_FRAME,
                &c.meta.world_from_camera,
            )),
        )?;
        self.put(
            ros::CAMERA_POSE_TOPIC,
            index,
            t,
            &ros::to_cdr(&ros::PoseStamped {
                header: header(ros::WORLD_FRAME),
                pose: (&c.meta.world_from_camera).into(),
            }),
        )?;
        let action = ActionRecord {
            index,
            round,
            meta: c.meta.clone(),
            has_roi_mask: c.roi_mask.is_some(),
        };
        let data = serde_json::to_vec(&action).expect("JSON");
        self.put(ACTION_TOPIC, index, t, &data)?;
        self.flush()?;
        Ok(index)
    }

    /// Writes the summary and footer: the file is complete.
    pub fn finish(mut self) -> Result<(), RecordError> {
        self.writer.finish().map_err(|e| self.werr(e))?;
        Ok(())
    }
}

/// What [`read`] found in a file.
pub struct Recording {
    pub path: PathBuf,
    /// Every whole message, in file order.
    pub messages: Vec<Message<'static>>,
    /// True when the file ends with its summary, footer and magic.
    pub complete: bool,
    /// Why reading stopped early, for a truncated or damaged file.
    pub damage: Option<String>,
    /// File size in bytes.
    pub size: u64,
}

/// Reads every whole message of an MCAP file, stopping at the first damage
/// (a truncated last record, a corrupt one) and saying why.
pub fn read(path: &Path) -> Result<Recording, RecordError> {
    let buf = fs::read(path).map_err(|source| RecordError::Open {
        path: path.into(),
        source,
    })?;
    read_bytes(path, buf)
}

/// [`read`] of a file's bytes already in memory (`path` names it in errors).
pub fn read_bytes(path: &Path, buf: Vec<u8>) -> Result<Recording, RecordError> {
    if buf.len() < MAGIC.len() || &buf[..MAGIC.len()] != MAGIC {
        return Err(RecordError::Foreign {
            path: path.into(),
            start: buf.iter().take(8).copied().collect(),
            hint: if buf.is_empty() {
                " — the file is empty"
            } else {
                ""
            },
        });
    }
    let (safe, out_of_bounds) = bounds::safe_prefix(&buf);
    let complete =
        out_of_bounds.is_none() && buf.ends_with(MAGIC) && mcap::read::footer(&buf).is_ok();
    let mut messages = Vec::new();
    let mut damage: Option<String>;
    let stream = mcap::MessageStream::new_with_options(
        &buf[..safe],
        mcap::read::Options::IgnoreEndMagic.into(),
    );
    match stream {
        Ok(stream) => {
            // mcap 0.26 can panic on a corrupt record length (an unchecked
            // addition in its reader): a damaged file must still be reported.
            let hook = std::panic::take_hook();
            std::panic::set_hook(Box::new(|_| {}));
            let walked = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                for m in stream {
                    match m {
                        Ok(m) => messages.push(m),
                        Err(e) => {
                            return Some(match e {
                                mcap::McapError::UnexpectedEof => format!(
                                    "the file ends in the middle of a record after {} whole messages (truncated: the writer was killed or the disk filled)",
                                    messages.len()
                                ),
                                e => format!("{e} after {} whole messages", messages.len()),
                            });
                        }
                    }
                }
                None
            }));
            std::panic::set_hook(hook);
            damage = walked.unwrap_or_else(|_| {
                Some(format!(
                    "a corrupt record after {} whole messages (the MCAP reader could not parse it)",
                    messages.len()
                ))
            });
        }
        Err(e) => damage = Some(e.to_string()),
    }
    if let Some(why) = out_of_bounds {
        // The reader stopped where it was told to: say why it was told.
        damage = Some(format!("{why} ({} whole messages)", messages.len()));
    }
    if damage.is_none() && !complete {
        damage = Some(format!(
            "no summary or footer after {} whole messages (the writer did not finish)",
            messages.len()
        ));
    }
    Ok(Recording {
        path: path.into(),
        messages,
        complete,
        damage,
        size: buf.len() as u64,
    })
}

/// One channel as `record check` reports it.
#[derive(Debug, Clone, Serialize)]
pub struct ChannelSummary {
    pub topic: String,
    pub schema: String,
    pub message_encoding: String,
    pub messages: u64,
    /// Messages whose payload does not decode as the channel's schema.
    pub undecodable: u64,
    pub first_ns: u64,
    pub last_ns: u64,
}

/// What `record check` found.
#[derive(Debug, Clone, Serialize)]
pub struct CheckReport {
    pub path: PathBuf,
    pub size_bytes: u64,
    pub complete: bool,
    pub damage: Option<String>,
    pub messages: u64,
    pub channels: Vec<ChannelSummary>,
    pub start_ns: Option<u64>,
    pub end_ns: Option<u64>,
}

/// Whether a payload decodes as its schema (ROS messages this project knows, or JSON).
pub fn decodes(schema: &str, encoding: &str, data: &[u8]) -> bool {
    use protocol::ros::{
        from_cdr, CameraInfo, ImageMarker, JointState, MarkerArray, PointCloud2, PoseStamped,
        RosImage, TfMessage,
    };
    match (encoding, schema) {
        ("json", _) => serde_json::from_slice::<serde_json::Value>(data).is_ok(),
        ("cdr", RosImage::NAME) => from_cdr::<RosImage>(data)
            .is_ok_and(|m| m.data.len() == m.step as usize * m.height as usize),
        ("cdr", CameraInfo::NAME) => from_cdr::<CameraInfo>(data).is_ok(),
        ("cdr", JointState::NAME) => from_cdr::<JointState>(data).is_ok(),
        ("cdr", PoseStamped::NAME) => from_cdr::<PoseStamped>(data).is_ok(),
        ("cdr", TfMessage::NAME) => from_cdr::<TfMessage>(data).is_ok(),
        ("cdr", MarkerArray::NAME) => from_cdr::<MarkerArray>(data).is_ok(),
        ("cdr", ImageMarker::NAME) => from_cdr::<ImageMarker>(data).is_ok(),
        ("cdr", PointCloud2::NAME) => from_cdr::<PointCloud2>(data).is_ok_and(|m| {
            m.data.len() == m.row_step as usize * m.height as usize
                && m.row_step == m.point_step * m.width
        }),
        // A schema this project does not know: not judged.
        _ => true,
    }
}

/// Summarises what a read recording holds, decoding every message.
pub fn check(rec: &Recording) -> CheckReport {
    let mut by_topic: BTreeMap<(String, String), ChannelSummary> = BTreeMap::new();
    for m in &rec.messages {
        let schema = m
            .channel
            .schema
            .as_ref()
            .map(|s| s.name.clone())
            .unwrap_or_default();
        let e = by_topic
            .entry((m.channel.topic.clone(), schema.clone()))
            .or_insert_with(|| ChannelSummary {
                topic: m.channel.topic.clone(),
                schema: schema.clone(),
                message_encoding: m.channel.message_encoding.clone(),
                messages: 0,
                undecodable: 0,
                first_ns: u64::MAX,
                last_ns: 0,
            });
        e.messages += 1;
        if !decodes(&schema, &m.channel.message_encoding, &m.data) {
            e.undecodable += 1;
        }
        e.first_ns = e.first_ns.min(m.log_time);
        e.last_ns = e.last_ns.max(m.log_time);
    }
    let channels: Vec<ChannelSummary> = by_topic.into_values().collect();
    CheckReport {
        path: rec.path.clone(),
        size_bytes: rec.size,
        complete: rec.complete,
        damage: rec.damage.clone(),
        messages: rec.messages.len() as u64,
        start_ns: channels.iter().map(|c| c.first_ns).min(),
        end_ns: channels.iter().map(|c| c.last_ns).max(),
        channels,
    }
}

impl std::fmt::Display for CheckReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(f, "{} ({} bytes)", self.path.display(), self.size_bytes)?;
        match (&self.damage, self.complete) {
            (None, _) => writeln!(
                f,
                "status: complete (summary, footer and end magic present)"
            )?,
            (Some(d), _) => writeln!(f, "status: damaged — {d}")?,
        }
        if let (Some(s), Some(e)) = (self.start_ns, self.end_ns) {
            let t = std::time::UNIX_EPOCH + std::time::Duration::from_nanos(s);
            writeln!(
                f,
                "time range: {} + {:.1} s",
                humantime::format_rfc3339_millis(t),
                (e - s) as f64 * 1e-9
            )?;
        }
        writeln!(f, "messages: {}", self.messages)?;
        writeln!(
            f,
            "{:<34} {:<30} {:<5} {:>8} {:>11}",
            "topic", "schema", "enc", "messages", "undecodable"
        )?;
        for c in &self.channels {
            writeln!(
                f,
                "{:<34} {:<30} {:<5} {:>8} {:>11}",
                c.topic, c.schema, c.message_encoding, c.messages, c.undecodable
            )?;
        }
        Ok(())
    }
}

/// Writes every whole message of a damaged recording into a new, complete file.
pub fn recover(rec: &Recording, out: &Path) -> Result<usize, RecordError> {
    if out.exists() {
        return Err(RecordError::Write {
            path: out.into(),
            source: std::io::Error::new(
                std::io::ErrorKind::AlreadyExists,
                "the recovered file already exists; remove it or choose another --out",
            )
            .into(),
        });
    }
    let tmp = out.with_extension("mcap.tmp");
    let mut w = Recorder::create(&tmp, out, false)?;
    w.copy_messages(&rec.messages)?;
    w.finish()?;
    fs::rename(&tmp, out).map_err(|e| RecordError::Write {
        path: out.into(),
        source: e.into(),
    })?;
    Ok(rec.messages.len())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("prefview-record-{name}-{}", std::process::id()));
        let _ = fs::remove_dir_all(&d);
        fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn a_foreign_file_is_refused_untouched() {
        let d = tmp("foreign");
        let p = d.join(FILE_NAME);
        fs::write(&p, b"not a recording at all").unwrap();
        let e = Recorder::open(&p).err().expect("refused").to_string();
        assert!(e.contains("is not an MCAP file"), "{e}");
        assert_eq!(fs::read(&p).unwrap(), b"not a recording at all");
        let e = read(&d.join("absent.mcap")).err().unwrap().to_string();
        assert!(e.contains("cannot read"), "{e}");
        let _ = fs::remove_dir_all(&d);
    }

    #[test]
    fn a_corrupt_record_stops_reading_there_and_what_came_before_is_kept() {
        let d = tmp("corrupt");
        let p = d.join(FILE_NAME);
        let mut r = Recorder::open(&p).unwrap();
        for i in 0..10 {
            r.json(ROUND_TOPIC, &serde_json::json!({ "round": i }))
                .unwrap();
        }
        r.finish().unwrap();
        let good = read(&p).unwrap();
        assert!(good.complete && good.messages.len() == 10);
        // Overwrite the opcode and length of the 6th message with garbage.
        let mut bytes = fs::read(&p).unwrap();
        let needle = br#"{"round":5}"#;
        let at = bytes
            .windows(needle.len())
            .position(|w| w == needle)
            .unwrap();
        let record_start = at - (1 + 8 + 2 + 4 + 8 + 8);
        bytes[record_start] = 0x05; // a chunk opcode
        bytes[record_start + 1..record_start + 9].copy_from_slice(&u64::MAX.to_le_bytes());
        fs::write(&p, &bytes).unwrap();
        let bad = read(&p).unwrap();
        assert_eq!(bad.messages.len(), 5);
        assert!(bad.damage.is_some());
        let out = d.join("recovered.mcap");
        assert_eq!(recover(&bad, &out).unwrap(), 5);
        let back = read(&out).unwrap();
        assert!(back.complete && back.damage.is_none() && back.messages.len() == 5);
        assert!(recover(&bad, &out).is_err(), "never overwrites");
        let _ = fs::remove_dir_all(&d);
    }

    #[test]
    fn reopening_keeps_every_record_and_continues_the_capture_index() {
        let d = tmp("reopen");
        let p = d.join(FILE_NAME);
        let mut r = Recorder::open(&p).unwrap();
        r.json(ROUND_TOPIC, &serde_json::json!({"round": 0}))
            .unwrap();
        // Dropped without finish: as after a kill, the file has no summary.
        std::mem::forget(r);
        let left = read(&p).unwrap();
        assert!(!left.complete);
        assert_eq!(left.messages.len(), 1);
        let mut r = Recorder::open(&p).unwrap();
        r.json(ROUND_TOPIC, &serde_json::json!({"round": 1}))
            .unwrap();
        r.finish().unwrap();
        let done = read(&p).unwrap();
        assert!(done.complete && done.damage.is_none());
        let rounds: Vec<serde_json::Value> = done
            .messages
            .iter()
            .map(|m| serde_json::from_slice(&m.data).unwrap())
            .collect();
        assert_eq!(
            rounds,
            [
                serde_json::json!({"round": 0}),
                serde_json::json!({"round": 1})
            ]
        );
        let _ = fs::remove_dir_all(&d);
    }
}
