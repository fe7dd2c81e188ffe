//! What a peer on the LAN without the cell key forges: the one home of the
//! forged samples of `lan-forger` and of the in-process forgers of the
//! system tests.

use protocol::ros::{Header, RosImage, Time};
use protocol::ros2::{ControlResponse, Heartbeat, ServiceHeader, ServiceSample};
use protocol::{CaptureMeta, CapturePurpose, Reply};

/// The sequence number of every forged capture: a capture taken as the
/// control node's has another.
pub const FORGED_SEQUENCE: u64 = 9999;
/// Where every forged capture says the camera was (no real viewpoint).
pub const FORGED_TRANSLATION: [f64; 3] = [9.0, 9.0, 9.0];
/// The node name of forged heartbeats, so a forger can tell the control
/// node's own beats (which name the learner to aim at) from its own.
pub const FORGED_NODE: &str = "forged";

/// A true heartbeat of the control node, one a forger can aim by: signed
/// (with a key on the link) and not the forger's own.
pub fn is_genuine(beat: &Heartbeat) -> bool {
    !beat.auth.is_empty() && beat.node != FORGED_NODE
}

/// The forged replies to the request after the last one `beat` names, for
/// `viewpoint_id`: a `Captured` with a 2×2 white image, once unsigned and
/// once with a 32-byte tag of sevens. `n` numbers the samples (the header's
/// sequence number); it is advanced by two.
pub fn captured_replies(
    beat: &Heartbeat,
    viewpoint_id: u32,
    n: &mut u32,
) -> [ServiceSample<ControlResponse>; 2] {
    let meta = CaptureMeta {
        sequence: FORGED_SEQUENCE,
        viewpoint_id,
        purpose: CapturePurpose::Train,
        stamp_ns: 1,
        world_from_camera: geometry::Pose {
            translation: FORGED_TRANSLATION,
            rotation_xyzw: [0.0, 0.0, 0.0, 1.0],
        },
        joint_positions: vec![0.1; 6],
        path_length_m: 0.0,
        move_duration_s: 0.0,
    };
    let reply = postcard::to_allocvec(&Reply::Captured(meta)).expect("a capture encodes");
    let image = RosImage {
        header: Header::default(),
        height: 2,
        width: 2,
        encoding: "rgb8".into(),
        is_bigendian: 0,
        step: 6,
        data: vec![255; 12],
    };
    [vec![], vec![7u8; 32]].map(|auth| {
        *n += 1;
        ServiceSample {
            header: ServiceHeader {
                guid_second_half: [3; 8],
                sequence_number_high: 0,
                sequence_number_low: *n,
            },
            body: ControlResponse {
                client_id: beat.last_client_id,
                request_id: beat.last_request_id + 1,
                ok: true,
                text: "forged".into(),
                reply: reply.clone(),
                image: image.clone(),
                roi_mask: RosImage {
                    height: 0,
                    width: 0,
                    step: 0,
                    data: vec![],
                    ..image.clone()
                },
                auth,
            },
        }
    })
}

/// A heartbeat of another instance than `beat`'s, stamped now, unsigned.
pub fn other_instance(beat: &Heartbeat) -> Heartbeat {
    Heartbeat {
        stamp: Time::now(),
        node: FORGED_NODE.into(),
        instance_id: beat.instance_id ^ 1,
        auth: vec![],
        ..beat.clone()
    }
}
