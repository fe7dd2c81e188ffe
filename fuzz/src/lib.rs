//! The fuzz targets' bodies: one function per decoder that reads bytes from
//! outside the process, each asserting its invariants (no panic, a clear error
//! for bad input, sizes from the wire checked before use). `fuzz_targets/*.rs`
//! hand libFuzzer's input to these; the workspace test `tests/tests/system/fuzz.rs`
//! includes this file and replays the seed set and every crash ever found
//! (`fuzz/regressions/`) through the same functions, so a fixed crash stays
//! fixed in `scripts/test` without libFuzzer.
//!
//! Unbounded allocation is caught by [`Capped`], the targets' global
//! allocator: an allocation over [`ALLOCATION_LIMIT`] from an input of at most
//! a few kilobytes can only come from a length taken from the wire.

use std::alloc::{GlobalAlloc, Layout, System};
use std::path::Path;

use protocol::shm::{WireHeader, WireLayout};
use rustdds::no_key::DeserializerAdapter;
use rustdds::{CDRDeserializerAdapter, RepresentationIdentifier};

/// The largest single allocation a target may make.
pub const ALLOCATION_LIMIT: usize = 64 << 20;

/// The system allocator, aborting (a crash libFuzzer reports) on an
/// allocation larger than [`ALLOCATION_LIMIT`].
pub struct Capped;

unsafe impl GlobalAlloc for Capped {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        check(layout.size());
        System.alloc(layout)
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        check(layout.size());
        System.alloc_zeroed(layout)
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        System.dealloc(ptr, layout)
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        check(new_size);
        System.realloc(ptr, layout, new_size)
    }
}

fn check(size: usize) {
    if size > ALLOCATION_LIMIT {
        // No allocation here: write the message with a fixed buffer, then abort.
        let msg =
            b"fuzz: an allocation over the 64 MiB limit (a length from the input was not capped)\n";
        // SAFETY: writing a static buffer to stderr.
        unsafe { libc_write(2, msg.as_ptr(), msg.len()) };
        std::process::abort();
    }
}

extern "C" {
    #[link_name = "write"]
    fn libc_write(fd: i32, buf: *const u8, count: usize) -> isize;
}

/// Bytes of the header part of a frame input.
pub const HEADER_BYTES: usize = 60;

/// A wire header from the first [`HEADER_BYTES`] of `data` (little-endian
/// fields in declaration order), and the rest as the payload.
pub fn split_frame(data: &[u8]) -> Option<(WireHeader, &[u8])> {
    if data.len() < HEADER_BYTES {
        return None;
    }
    let (h, payload) = data.split_at(HEADER_BYTES);
    let u16_at = |i: usize| u16::from_le_bytes([h[i], h[i + 1]]);
    let u32_at = |i: usize| u32::from_le_bytes(h[i..i + 4].try_into().unwrap());
    let u64_at = |i: usize| u64::from_le_bytes(h[i..i + 8].try_into().unwrap());
    let layout = |i: usize| WireLayout {
        width: u32_at(i),
        height: u32_at(i + 4),
        step: u32_at(i + 8),
        encoding: u32_at(i + 12),
    };
    Some((
        WireHeader {
            magic: u32_at(0),
            version: u16_at(4),
            kind: u16_at(6),
            request_id: u64_at(8),
            client_id: u64_at(16),
            meta_len: u32_at(24),
            image: layout(28),
            mask: layout(44),
        },
        payload,
    ))
}

/// The inverse of [`split_frame`]: how the seeds are written.
pub fn join_frame(h: &WireHeader, payload: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(HEADER_BYTES + payload.len());
    out.extend_from_slice(&h.magic.to_le_bytes());
    out.extend_from_slice(&h.version.to_le_bytes());
    out.extend_from_slice(&h.kind.to_le_bytes());
    out.extend_from_slice(&h.request_id.to_le_bytes());
    out.extend_from_slice(&h.client_id.to_le_bytes());
    out.extend_from_slice(&h.meta_len.to_le_bytes());
    for l in [h.image, h.mask] {
        for v in [l.width, l.height, l.step, l.encoding] {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    out.extend_from_slice(payload);
    out
}

fn clear<E: std::fmt::Display>(e: &E, what: &str) {
    let text = e.to_string();
    assert!(!text.trim().is_empty(), "{what}: an error with no message");
}

/// `shm_request`: a request frame as the control node reads it.
pub fn shm_request(data: &[u8]) {
    let Some((h, payload)) = split_frame(data) else {
        return;
    };
    match protocol::shm::decode_request_frame(&h, payload) {
        None => assert!(
            h.magic != 0x5056_4957 || h.kind != 1,
            "a request frame was dropped"
        ),
        Some(Ok(r)) => {
            let _ = r.name();
        }
        Some(Err(e)) => clear(&e, "shm request"),
    }
}

/// `shm_response`: a response frame as the learner reads it.
pub fn shm_response(data: &[u8]) {
    let Some((h, payload)) = split_frame(data) else {
        return;
    };
    match protocol::shm::decode_response_frame(&h, payload) {
        Ok(f) => {
            // What was accepted lies inside the payload: the learner slices it next.
            let il = f.image.map_or(0, |l| l.len());
            let ml = f.mask.map_or(0, |l| l.len());
            assert!(il + ml + h.meta_len as usize <= payload.len());
            if let Err(e) = &f.reply {
                clear(e, "the control node's error");
            }
        }
        Err(e) => clear(&e, "shm response"),
    }
}

/// A serialized DDS payload (4-byte encapsulation header, then the body) as
/// RustDDS's CDR adapter decodes it for a subscription.
fn dds<T: serde::de::DeserializeOwned>(data: &[u8]) -> Option<T> {
    if data.len() < 4 {
        return None;
    }
    let repr = RepresentationIdentifier::from_bytes(&data[..2]).ok()?;
    match CDRDeserializerAdapter::<T>::from_bytes(&data[4..], repr) {
        Ok(t) => Some(t),
        Err(e) => {
            clear(&e, "CDR");
            None
        }
    }
}

/// `ros2_request`: a `Control` request sample as the control node reads it.
pub fn ros2_request(data: &[u8]) {
    use protocol::ros2::{request_from_ros, ControlRequest, ServiceSample};
    if let Some(s) = dds::<ServiceSample<ControlRequest>>(data) {
        match request_from_ros(&s.body) {
            Ok(r) => {
                let _ = r.name();
            }
            Err(e) => clear(&e, "ros2 request"),
        }
    }
}

/// `ros2_response`: a `Control` response sample as the learner reads it.
pub fn ros2_response(data: &[u8]) {
    use protocol::ros2::{response_from_ros, ControlResponse, ServiceSample};
    if let Some(s) = dds::<ServiceSample<ControlResponse>>(data) {
        // What a learner with a key hashes before it looks at anything else.
        let _ = s.body.digest();
        match response_from_ros(s.body, "/prefview/control") {
            Ok(r) => {
                for i in [&r.image, &r.mask].into_iter().flatten() {
                    assert_eq!(
                        i.data.len(),
                        i.layout().len(),
                        "an image that does not fill its layout"
                    );
                }
            }
            Err(e) => clear(&e, "ros2 response"),
        }
    }
}

/// `ros2_heartbeat`: the control node's pulse as the learner reads it.
pub fn ros2_heartbeat(data: &[u8]) {
    if let Some(b) = dds::<protocol::ros2::Heartbeat>(data) {
        let _ = b.stamp.as_ns();
        let _ = b.digest();
    }
}

/// The UR joints in controller order, as `ur.joints` names them by default.
pub const UR_JOINTS: [&str; 6] = [
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
];

/// `ur_messages`: what the UR backend reads from ur_robot_driver (joint
/// states, the trajectory action's result and feedback) and what sim-arm
/// reads (the goal). The first byte picks the message.
pub fn ur_messages(data: &[u8]) {
    use control_node::driver_msgs::*;
    let Some((&which, rest)) = data.split_first() else {
        return;
    };
    match which % 4 {
        0 => {
            if let Ok(m) = protocol::ros::from_cdr::<protocol::ros::JointState>(rest) {
                let names: Vec<String> = UR_JOINTS.iter().map(|s| s.to_string()).collect();
                if let Some((q, v)) = control_node::arm::ur::ur_joints(&names, &m) {
                    assert_eq!((q.len(), v.len()), (6, 6));
                }
            }
        }
        1 => {
            if let Some(r) = dds::<FollowJointTrajectoryResult>(rest) {
                assert!(!describe_error_code(r.error_code).is_empty());
            }
        }
        2 => {
            let _ = dds::<FollowJointTrajectoryFeedback>(rest);
        }
        _ => {
            if let Some(g) = dds::<FollowJointTrajectoryGoal>(rest) {
                let _ = g
                    .trajectory
                    .points
                    .iter()
                    .map(|p| p.time_from_start.as_secs_f64())
                    .sum::<f64>();
            }
        }
    }
}

/// `web_bodies`: the page's answer, marks and done bodies. The first byte
/// picks the endpoint; a refusal must be a 400 with a JSON error.
pub fn web_bodies(data: &[u8]) {
    use learner_node::web::bodies;
    let Some((&which, body)) = data.split_first() else {
        return;
    };
    let refused = match which % 4 {
        0 => bodies::answer(body)
            .map(|a| assert!([0.0, 0.5, 1.0].contains(&a.mu)))
            .err(),
        1 => bodies::marks(body, true)
            .and_then(|m| bodies::check_clicks(&m.clicks, 640, 480))
            .err(),
        2 => bodies::marks(body, false).map(|_| ()).err(),
        _ => bodies::done(body).map(|_| ()).err(),
    };
    if let Some(r) = refused {
        assert_eq!(r.status, 400, "a bad body must be refused with 400");
        let v: serde_json::Value = serde_json::from_slice(&r.body).expect("the refusal is JSON");
        assert!(
            v["error"].as_str().is_some_and(|e| !e.is_empty()),
            "the refusal names the problem"
        );
    }
}

/// `config_toml`: the control node's and the learner's config files and a
/// scene file. The first byte picks which; an error must name the file.
pub fn config_toml(data: &[u8]) {
    use startup::TomlConfig;
    let Some((&which, rest)) = data.split_first() else {
        return;
    };
    let Ok(text) = std::str::from_utf8(rest) else {
        return;
    };
    let origin = Path::new("fuzz.toml");
    let err = match which % 3 {
        0 => control_node::config::Config::parse(text, origin).err(),
        1 => learner_node::config::Config::parse(text, origin).err(),
        _ => control_node::scene::SceneFile::parse(text, "fuzz.toml")
            .map(|s| {
                let _ = s.build();
            })
            .err(),
    };
    if let Some(e) = err {
        assert!(
            format!("{e:#}").contains("fuzz.toml"),
            "the error names the file: {e:#}"
        );
    }
}

/// `record_check`: `learner-node record check` on arbitrary bytes: a report
/// or a clear error, never a panic escaping the reader.
pub fn record_check(data: &[u8]) {
    use learner_node::record;
    match record::read_bytes(Path::new("fuzz.mcap"), data.to_vec()) {
        Ok(rec) => {
            let report = record::check(&rec);
            assert_eq!(report.complete, rec.complete);
            if !rec.complete {
                assert!(rec.damage.is_some(), "an incomplete recording says why");
            }
            let _ = report.to_string();
        }
        Err(e) => clear(&e, "record"),
    }
}

/// A target's body.
pub type Target = fn(&[u8]);

/// Every target by name, for the replay test.
pub const TARGETS: [(&str, Target); 9] = [
    ("shm_request", shm_request),
    ("shm_response", shm_response),
    ("ros2_request", ros2_request),
    ("ros2_response", ros2_response),
    ("ros2_heartbeat", ros2_heartbeat),
    ("ur_messages", ur_messages),
    ("web_bodies", web_bodies),
    ("config_toml", config_toml),
    ("record_check", record_check),
];
