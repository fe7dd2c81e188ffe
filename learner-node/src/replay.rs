//! Learning again from a recording, without the arm: `learner-node replay`.
//!
//! The recording's captures rebuild the capture cache (so the replay
//! environment), its segments, reconstruction scores and answers rebuild the
//! preference store; then the reward model and the policy are trained again
//! offline, every policy is evaluated on the recorded ground truth, and a new
//! report is written. The recorded report, where the session got that far,
//! is kept beside it as `recorded-report.md`.

use std::collections::BTreeMap;
use std::fs;
use std::path::Path;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use anyhow::{bail, Context};
use protocol::ros;
use protocol::{
    Capture, ClientTransport, ControlClient, ControlError, Description, Encoding, Image,
    ImageLayout, Reply, Request, Response, Timeouts,
};

use crate::cache::CaptureCache;
use crate::config::Config;
use crate::record::{
    self, ActionRecord, PreferenceRecord, ReconstructionRecord, Recording, SessionRecord,
};
use crate::results::{Report, RoundRecord};
use crate::session::{run_session_in, Mode};
use crate::store::{Segment, Store};

/// Everything a recording holds, decoded.
pub struct Recorded {
    pub session: SessionRecord,
    pub captures: Vec<Capture>,
    pub segments: Vec<Segment>,
    pub preferences: Vec<PreferenceRecord>,
    pub rounds: Vec<RoundRecord>,
    pub report: Option<Report>,
    /// The inspector's marks, the last of each image.
    pub marks: Vec<record::RoiClicksRecord>,
    /// Messages that could not be decoded, with why (topic: reason).
    pub undecodable: Vec<String>,
}

fn image_from(msg: &ros::RosImage, want: Encoding) -> Result<Image, String> {
    if msg.encoding != want.ros_name() {
        return Err(format!(
            "encoding {} where {} was expected",
            msg.encoding,
            want.ros_name()
        ));
    }
    Image::new(
        ImageLayout {
            width: msg.width,
            height: msg.height,
            encoding: want,
            step: msg.step,
        },
        msg.data.clone(),
    )
    .map_err(|e| e.to_string())
}

/// Decodes a recording read by [`record::read`].
pub fn decode(rec: &Recording) -> anyhow::Result<Recorded> {
    let mut session: Option<SessionRecord> = None;
    let mut actions: BTreeMap<u32, ActionRecord> = BTreeMap::new();
    let mut images: BTreeMap<u32, Image> = BTreeMap::new();
    let mut masks: BTreeMap<u32, Image> = BTreeMap::new();
    let mut segments: BTreeMap<i64, Segment> = BTreeMap::new();
    let mut preferences = Vec::new();
    let mut rounds: Vec<RoundRecord> = Vec::new();
    let mut report = None;
    let mut marks: BTreeMap<u32, record::RoiClicksRecord> = BTreeMap::new();
    let mut undecodable = Vec::new();
    for m in &rec.messages {
        let topic = m.channel.topic.as_str();
        let bad = |e: String| format!("{topic} (message {}): {e}", m.sequence);
        let json = |e: serde_json::Error| bad(e.to_string());
        let r: Result<(), String> = (|| {
            match topic {
                record::SESSION_TOPIC => {
                    // The first run's record; a resumed run repeats it.
                    let s: SessionRecord = serde_json::from_slice(&m.data).map_err(json)?;
                    session.get_or_insert(s);
                }
                record::ACTION_TOPIC => {
                    let a: ActionRecord = serde_json::from_slice(&m.data).map_err(json)?;
                    actions.insert(a.index, a);
                }
                ros::IMAGE_TOPIC | ros::ROI_MASK_TOPIC => {
                    let msg: ros::RosImage =
                        ros::from_cdr(&m.data).map_err(|e| bad(e.to_string()))?;
                    if topic == ros::IMAGE_TOPIC {
                        images.insert(m.sequence, image_from(&msg, Encoding::Rgb8).map_err(bad)?);
                    } else {
                        masks.insert(m.sequence, image_from(&msg, Encoding::Mono8).map_err(bad)?);
                    }
                }
                record::SEGMENT_TOPIC => {
                    let s: Segment = serde_json::from_slice(&m.data).map_err(json)?;
                    segments.insert(s.id, s);
                }
                record::RECONSTRUCTION_TOPIC => {
                    let r: ReconstructionRecord = serde_json::from_slice(&m.data).map_err(json)?;
                    match segments.get_mut(&r.segment) {
                        Some(s) => {
                            s.model_path = Some(r.model_path);
                            s.scores = Some(r.scores);
                        }
                        None => return Err(bad(format!("unknown segment {}", r.segment))),
                    }
                }
                record::PREFERENCE_TOPIC => {
                    preferences.push(serde_json::from_slice(&m.data).map_err(json)?);
                }
                record::ROUND_TOPIC => {
                    let r: RoundRecord = serde_json::from_slice(&m.data).map_err(json)?;
                    rounds.retain(|x| x.round != r.round);
                    rounds.push(r);
                }
                record::REPORT_TOPIC => {
                    report = Some(serde_json::from_slice(&m.data).map_err(json)?);
                }
                record::ROI_CLICKS_TOPIC => {
                    let r: record::RoiClicksRecord =
                        serde_json::from_slice(&m.data).map_err(json)?;
                    marks.insert(r.viewpoint, r);
                }
                _ => {
                    let schema = m.channel.schema.as_ref().map(|s| s.name.as_str());
                    if !record::decodes(schema.unwrap_or(""), &m.channel.message_encoding, &m.data)
                    {
                        return Err(bad("does not decode as its schema".into()));
                    }
                }
            }
            Ok(())
        })();
        if let Err(e) = r {
            undecodable.push(e);
        }
    }
    let Some(session) = session else {
        bail!(record::RecordError::NotASession {
            path: rec.path.clone(),
            what: format!("no {} record", record::SESSION_TOPIC),
        });
    };
    let captures = actions
        .into_values()
        .filter_map(|a| {
            let image = images.remove(&a.index)?;
            Some(Capture {
                meta: a.meta,
                image,
                roi_mask: masks.remove(&a.index),
            })
        })
        .collect();
    Ok(Recorded {
        session,
        captures,
        segments: segments.into_values().collect(),
        preferences,
        rounds,
        report,
        marks: marks.into_values().collect(),
        undecodable,
    })
}

/// A control node that only describes itself: the replay never moves an arm.
struct NoArm {
    description: Description,
}

impl ClientTransport for NoArm {
    fn call(&mut self, request: &Request, _timeout: Duration) -> Result<Response, ControlError> {
        let reply = match request {
            Request::Describe => Ok(Reply::Description(Box::new(self.description.clone()))),
            Request::Release => Ok(Reply::Released { held: false }),
            Request::MoveAndCapture(m) => Err(ControlError::ArmFault {
                reason: format!(
                    "replay: viewpoint {} is not in the recording (it holds only what the session captured)",
                    m.viewpoint_id
                ),
            }),
            other => Err(ControlError::ArmFault {
                reason: format!("replay: no arm to {}", other.name()),
            }),
        };
        Ok(Response {
            reply,
            image: None,
            mask: None,
        })
    }
}

/// Replays `recording` into `out` (a new directory) and returns the new report.
pub fn replay(
    recording: &Path,
    out: &Path,
    config: Option<Config>,
    stop: &AtomicBool,
) -> anyhow::Result<Report> {
    let rec = record::read(recording)?;
    if let Some(d) = &rec.damage {
        tracing::warn!(file = %recording.display(), damage = %d, "replaying what the recording holds");
    }
    let recorded = decode(&rec)?;
    for u in &recorded.undecodable {
        tracing::warn!(message = %u, "skipped an undecodable record");
    }
    if out.join("preferences.sqlite").exists() {
        bail!(
            "{} already holds a session; replay into a new directory",
            out.display()
        );
    }
    let cfg = match config {
        Some(c) => c,
        None => serde_json::from_value::<Config>(recorded.session.config.clone())
            .context("the recorded configuration does not parse as this version's learner config; pass --config")?,
    };
    let d = &recorded.session.description;
    fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let mut cache = CaptureCache::open(&out.join("captures"))?;
    for c in &recorded.captures {
        cache.insert(c)?;
    }
    let missing: Vec<u32> = d
        .candidates
        .iter()
        .chain(&d.evaluation)
        .map(|v| v.id)
        .filter(|id| !cache.contains(*id))
        .collect();
    if !missing.is_empty() {
        bail!(
            "{}: the recording holds captures of {} of the {} viewpoints a replay needs (missing {:?}); the session was cut short before every candidate was captured, so the replay environment cannot be rebuilt",
            recording.display(),
            d.candidates.len() + d.evaluation.len() - missing.len(),
            d.candidates.len() + d.evaluation.len(),
            missing
        );
    }
    let store = Store::open(&out.join("preferences.sqlite"))?;
    for s in &recorded.segments {
        store.import_segment(s)?;
    }
    for p in &recorded.preferences {
        store.add_preference(&p.preference, &p.poses)?;
    }
    // The inspector's marks, as they were last saved.
    let mut store = store;
    let images: Vec<u32> = recorded.marks.iter().map(|m| m.viewpoint).collect();
    store.post_mark_images(&images)?;
    for m in &recorded.marks {
        let key = format!("replay-{}-vp{}", m.operator, m.viewpoint);
        store.put_mark(m.viewpoint, &m.clicks, &m.operator, &key)?;
    }
    drop(store);
    if let Some(r) = &recorded.report {
        fs::write(out.join("recorded-report.md"), crate::report::markdown(r))?;
    }
    tracing::info!(
        captures = recorded.captures.len(),
        segments = recorded.segments.len(),
        preferences = recorded.preferences.len(),
        "recording imported; training again offline"
    );
    let mut client = ControlClient::new(
        NoArm {
            description: d.clone(),
        },
        Timeouts::default(),
    );
    run_session_in(&mut client, &cfg, out, stop, Mode::Replay)
}
