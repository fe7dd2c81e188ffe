//! The control node's side: the service it implements and the loop that serves it.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use crate::{
    ArmState, CaptureMeta, ControlError, Description, ImageLayout, Liveness, MoveAndCapture, Reply,
    Request, ServerTransport,
};

/// Writable image buffers handed out by the transport. On shared memory they
/// are the message itself, so an image is written once and never copied.
pub struct FrameBuffers<'a> {
    /// `image.len()` bytes of the colour image.
    pub image: &'a mut [u8],
    /// The ROI mask's bytes, when a mask layout was asked for.
    pub mask: Option<&'a mut [u8]>,
}

/// Where a [`ControlService`] writes a capture's pixels.
pub trait FrameSink {
    /// Reserves buffers for an image (and optionally a mask) of these layouts.
    /// Call at most once per request.
    fn buffers(
        &mut self,
        image: ImageLayout,
        mask: Option<ImageLayout>,
    ) -> Result<FrameBuffers<'_>, ControlError>;
}

/// What the control node does for each request. Implemented by the arm
/// backends; the transport and the loop are not its concern.
pub trait ControlService {
    /// Step 1 of a session: arm, camera, viewpoints, path costs.
    fn describe(&mut self) -> Result<Description, ControlError>;
    /// Plans, checks, moves, settles and captures, writing the pixels into `frame`.
    fn move_and_capture(
        &mut self,
        request: &MoveAndCapture,
        frame: &mut dyn FrameSink,
    ) -> Result<CaptureMeta, ControlError>;
    /// Stops and holds the current position.
    fn hold(&mut self) -> Result<ArmState, ControlError>;
    /// Moves to the home pose.
    fn home(&mut self) -> Result<ArmState, ControlError>;
}

/// How [`serve`] runs.
#[derive(Debug, Clone)]
pub struct ServeOptions {
    /// Name reported in liveness answers.
    pub node_name: String,
    /// How often the loop looks at `stop` while idle.
    pub poll: Duration,
    /// Set to end the loop (Ctrl-C, SIGTERM).
    pub stop: Arc<AtomicBool>,
    /// One learner at a time: the first whose request moves the arm holds it
    /// until it sends [`Request::Release`] or stays silent this long; every
    /// request it sends renews the lease. Others get [`ControlError::Busy`]
    /// for motion (describe, ping and hold are open to all).
    pub lease: Duration,
}

impl Default for ServeOptions {
    fn default() -> Self {
        Self {
            node_name: "control-node".into(),
            poll: Duration::from_millis(100),
            stop: Arc::new(AtomicBool::new(false)),
            lease: Duration::from_secs(120),
        }
    }
}

/// Counters of one [`serve`] run.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ServeStats {
    /// Requests answered (including refusals).
    pub requests: u64,
    /// Requests the service refused with an error.
    pub errors: u64,
}

/// Which learner holds the arm, since when it was last heard from.
#[derive(Debug, Default)]
struct Lease {
    holder: Option<(u64, Instant)>,
}

impl Lease {
    /// Renews or grants the lease for `client`, or says why `request` is refused.
    fn admit(&mut self, client: u64, request: &Request, timeout: Duration) -> Option<ControlError> {
        if let Some((holder, at)) = self.holder {
            // Only another learner's move takes a lapsed lease (a ping, a
            // healthcheck's, leaves it be: the holder may be training).
            if holder != client && request.moves_the_arm() && at.elapsed() > timeout {
                tracing::info!(
                    learner = %format!("{holder:016x}"),
                    "the arm's lease lapsed after {:.0} s without a request",
                    at.elapsed().as_secs_f64()
                );
                self.holder = None;
            }
        }
        match self.holder {
            Some((holder, _)) if holder == client => {
                self.holder = Some((client, Instant::now()));
                None
            }
            Some((holder, at)) if request.moves_the_arm() => Some(ControlError::Busy {
                reason: format!(
                    "the arm is held by learner {holder:016x} (its last request {:.0} s ago); it is released when that learner's session ends, or after {:.0} s without a request from it",
                    at.elapsed().as_secs_f64(),
                    timeout.as_secs_f64()
                ),
            }),
            None if request.moves_the_arm() => {
                tracing::info!(learner = %format!("{client:016x}"), "a learner holds the arm");
                self.holder = Some((client, Instant::now()));
                None
            }
            _ => None,
        }
    }

    /// Ends `client`'s lease; whether it held one.
    fn release(&mut self, client: u64) -> bool {
        if self.holder.is_some_and(|(h, _)| h == client) {
            tracing::info!(learner = %format!("{client:016x}"), "the learner released the arm");
            self.holder = None;
            true
        } else {
            false
        }
    }
}

/// Serves `service` over `transport` until `options.stop` is set or the
/// transport reports that no client can come again.
pub fn serve<T: ServerTransport, S: ControlService + ?Sized>(
    mut transport: T,
    service: &mut S,
    options: &ServeOptions,
) -> Result<ServeStats, ControlError> {
    let started = Instant::now();
    let mut stats = ServeStats::default();
    let mut lease = Lease::default();
    while !options.stop.load(Ordering::Relaxed) {
        let incoming = match transport.next_request(options.poll) {
            Ok(Some(incoming)) => incoming,
            Ok(None) => continue,
            Err(e) if e.is_peer_gone() => break,
            Err(e) => return Err(e),
        };
        let request = incoming.request.clone();
        let refusal = match &request {
            Ok(r) => lease.admit(incoming.client, r, options.lease),
            Err(_) => None,
        };
        let served = stats.requests;
        let name = options.node_name.as_str();
        let mut failed = false;
        transport.respond(&incoming, &mut |frame| {
            if let Some(busy) = &refusal {
                failed = true;
                tracing::warn!(error = %busy, "request refused");
                return Err(busy.clone());
            }
            let reply = match &request {
                Err(e) => Err(e.clone()),
                Ok(Request::Describe) => service.describe().map(|d| Reply::Description(Box::new(d))),
                Ok(Request::MoveAndCapture(m)) => service.move_and_capture(m, frame).map(Reply::Captured),
                Ok(Request::Hold) => service.hold().map(Reply::State),
                Ok(Request::Home) => service.home().map(Reply::State),
                Ok(Request::Ping) => Ok(Reply::Pong(Liveness {
                    node: name.to_string(),
                    uptime_s: started.elapsed().as_secs_f64(),
                    requests_served: served,
                })),
                Ok(Request::Release) => Ok(Reply::Released {
                    held: lease.release(incoming.client),
                }),
            };
            if let Err(e) = &reply {
                tracing::warn!(request = request.as_ref().map(|r| r.name()).unwrap_or("undecodable"), error = %e, "request refused");
                failed = true;
            }
            reply
        })?;
        stats.requests += 1;
        stats.errors += failed as u64;
    }
    Ok(stats)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_lapsed_lease_goes_only_to_another_learners_move() {
        let mut lease = Lease::default();
        let timeout = Duration::from_millis(20);
        assert!(lease.admit(1, &Request::Home, timeout).is_none());
        // Within the lease another learner may not move the arm.
        assert!(matches!(
            lease.admit(2, &Request::Home, timeout),
            Some(ControlError::Busy { .. })
        ));
        std::thread::sleep(Duration::from_millis(30));
        // Lapsed, but a ping (a healthcheck's) leaves the holder be.
        assert!(lease.admit(2, &Request::Ping, timeout).is_none());
        assert_eq!(lease.holder.map(|h| h.0), Some(1));
        // Another learner's move takes it.
        assert!(lease.admit(2, &Request::Home, timeout).is_none());
        assert_eq!(lease.holder.map(|h| h.0), Some(2));
    }
}
