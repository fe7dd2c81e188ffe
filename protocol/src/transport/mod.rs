//! The transports: how requests and replies travel.
//!
//! - [`memory`]: in-process channels, for tests and single-binary use;
//! - [`shm`]: iceoryx2 zero-copy shared memory between processes on one host;
//! - [`ros2`]: ROS 2 (DDS) between the hosts of a lab LAN.
//!
//! A transport moves a [`Request`] one way and a [`Response`] back; it knows
//! nothing about arms or cameras.

use std::time::Duration;

use serde::{de::DeserializeOwned, Serialize};

use crate::{ControlError, FrameSink, Image, Reply, Request};

pub mod memory;
pub mod ros2;
pub mod shm;

/// What comes back for one request.
#[derive(Debug, Clone)]
pub struct Response {
    /// The reply, or the control node's error.
    pub reply: Result<Reply, ControlError>,
    /// The colour image of a capture.
    pub image: Option<Image>,
    /// The ROI mask of a capture.
    pub mask: Option<Image>,
}

/// The learner's end of a transport.
pub trait ClientTransport {
    /// Sends `request` and waits at most `timeout` for its response.
    ///
    /// Transport failures are `Err` ([`ControlError::Timeout`],
    /// [`ControlError::PeerGone`], ...); the control node's own refusals are in
    /// [`Response::reply`].
    fn call(&mut self, request: &Request, timeout: Duration) -> Result<Response, ControlError>;
}

/// A request as the control node receives it.
#[derive(Debug, Clone, PartialEq)]
pub struct Incoming {
    /// Correlates the response with the request.
    pub id: u64,
    /// Which client sent it (transport-specific, 0 where there is one).
    pub client: u64,
    /// The request, or why it could not be decoded.
    pub request: Result<Request, ControlError>,
}

/// Builds the reply of one request, writing image bytes into the transport's frame.
pub type ReplyFn<'a> = dyn FnMut(&mut dyn FrameSink) -> Result<Reply, ControlError> + 'a;

/// The control node's end of a transport.
pub trait ServerTransport {
    /// Waits at most `timeout` for the next request; `Ok(None)` when none came.
    /// `Err(PeerGone)` when no client can ever come again (in-process transports).
    fn next_request(&mut self, timeout: Duration) -> Result<Option<Incoming>, ControlError>;

    /// Answers `incoming` with what `reply` produces.
    fn respond(&mut self, incoming: &Incoming, reply: &mut ReplyFn<'_>)
        -> Result<(), ControlError>;
}

/// The first request id of a client: microseconds since the epoch, so a
/// learner restarted under the same identity ([`ClientTransport`]'s
/// `with_identity`) numbers its requests after every one it sent before.
pub(crate) fn first_request_id() -> u64 {
    crate::auth::unix_micros().max(1)
}

/// A random id (per process start): client ids, instance ids.
pub(crate) fn random_id() -> u64 {
    use std::hash::{BuildHasher, Hasher};
    let mut h = std::collections::hash_map::RandomState::new().build_hasher();
    h.write_u32(std::process::id());
    h.finish()
}

/// Encodes the non-image part of a message.
pub(crate) fn encode<T: Serialize>(value: &T) -> Result<Vec<u8>, ControlError> {
    postcard::to_stdvec(value)
        .map_err(|e| ControlError::malformed(format!("cannot encode message: {e}")))
}

/// Decodes the non-image part of a message.
pub(crate) fn decode<T: DeserializeOwned>(bytes: &[u8], what: &str) -> Result<T, ControlError> {
    postcard::from_bytes(bytes).map_err(|e| {
        ControlError::malformed(format!("cannot decode {what} ({} bytes): {e}", bytes.len()))
    })
}
