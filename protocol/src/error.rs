//! The one error type of the protocol: what went wrong on the arm, or on the link.

use serde::{Deserialize, Serialize};

/// Everything a control request can fail with. Each variant carries a
/// human-readable reason that names the problem and, where there is one, the fix.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, thiserror::Error)]
#[non_exhaustive]
pub enum ControlError {
    /// No inverse-kinematics solution reaches the pose.
    #[error("viewpoint {viewpoint_id} is unreachable: {reason}")]
    Unreachable { viewpoint_id: u32, reason: String },
    /// A joint position, velocity or the workspace bounds would be violated.
    #[error("out of limits on {joint}: {reason}")]
    OutOfLimits { joint: String, reason: String },
    /// The planned motion would make a link touch the scene or the arm itself.
    #[error("collision of {link}: {reason}")]
    Collision { link: String, reason: String },
    /// The viewpoint id is in neither the candidate nor the evaluation set.
    #[error("unknown viewpoint {viewpoint_id}: {reason}")]
    UnknownViewpoint { viewpoint_id: u32, reason: String },
    /// No answer within the allowed time.
    #[error("timed out after {after_ms} ms waiting for {what}")]
    Timeout { what: String, after_ms: u64 },
    /// The control node is serving another learner or is mid-motion.
    #[error("busy: {reason}")]
    Busy { reason: String },
    /// The arm or camera reported a fault (protective stop, driver error, ...).
    #[error("arm fault: {reason}")]
    ArmFault { reason: String },
    /// The other node is gone (crashed, killed, or shut down).
    #[error("peer gone: {reason}")]
    PeerGone { reason: String },
    /// A message could not be decoded or violates the protocol.
    #[error("malformed message: {reason}")]
    Malformed { reason: String },
    /// The transport itself could not be set up or used.
    #[error("transport error: {reason}")]
    Transport { reason: String },
    /// The request is not signed with the cell's key (`ros2.key_file`).
    #[error("not authorised: {reason}")]
    Unauthorized { reason: String },
}

impl ControlError {
    /// Shorthand for [`ControlError::Transport`].
    pub fn transport(reason: impl Into<String>) -> Self {
        Self::Transport {
            reason: reason.into(),
        }
    }
    /// Shorthand for [`ControlError::Malformed`].
    pub fn malformed(reason: impl Into<String>) -> Self {
        Self::Malformed {
            reason: reason.into(),
        }
    }
    /// Shorthand for [`ControlError::PeerGone`].
    pub fn peer_gone(reason: impl Into<String>) -> Self {
        Self::PeerGone {
            reason: reason.into(),
        }
    }
    /// True when the peer vanished and the caller should wait for it to come back.
    pub fn is_peer_gone(&self) -> bool {
        matches!(self, Self::PeerGone { .. })
    }
}
