//! The learner's side: typed calls over any transport.

use std::time::Duration;

use crate::{
    ArmState, Capture, ClientTransport, ControlError, Description, Liveness, MoveAndCapture, Reply,
    Request, Response,
};

/// How long each kind of call may take before it fails with [`ControlError::Timeout`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Timeouts {
    /// `describe` (the control node may plan A×A moves first).
    pub describe: Duration,
    /// One move, settle and capture.
    pub move_and_capture: Duration,
    /// `hold` and `home`.
    pub motion: Duration,
    /// Liveness probe.
    pub ping: Duration,
}

impl Default for Timeouts {
    fn default() -> Self {
        Self {
            describe: Duration::from_secs(120),
            move_and_capture: Duration::from_secs(60),
            motion: Duration::from_secs(60),
            ping: Duration::from_secs(1),
        }
    }
}

/// The learner's handle on a control node, whatever carries it.
pub struct ControlClient<T: ClientTransport> {
    transport: T,
    timeouts: Timeouts,
}

impl<T: ClientTransport> ControlClient<T> {
    /// Wraps a connected transport.
    pub fn new(transport: T, timeouts: Timeouts) -> Self {
        Self {
            transport,
            timeouts,
        }
    }

    /// Gives the transport back (to reuse it after the control node restarted).
    pub fn into_transport(self) -> T {
        self.transport
    }

    /// The timeouts in force.
    pub fn timeouts(&self) -> Timeouts {
        self.timeouts
    }

    fn call(&mut self, request: Request, timeout: Duration) -> Result<Response, ControlError> {
        let response = self.transport.call(&request, timeout)?;
        match response.reply {
            Ok(_) => Ok(response),
            Err(e) => Err(e),
        }
    }

    fn unexpected(request: &str, reply: &Reply) -> ControlError {
        ControlError::malformed(format!(
            "'{request}' was answered with an unrelated reply {reply:?}"
        ))
    }

    /// Arm, camera, viewpoints and path costs of the control node.
    pub fn describe(&mut self) -> Result<Description, ControlError> {
        match self
            .call(Request::Describe, self.timeouts.describe)?
            .reply?
        {
            Reply::Description(d) => {
                let a = d.candidates.len();
                if d.path_cost_m.len() != a * a {
                    return Err(ControlError::malformed(format!(
                        "description has {a} candidates but a path-cost matrix of {} entries (want {})",
                        d.path_cost_m.len(),
                        a * a
                    )));
                }
                Ok(*d)
            }
            other => Err(Self::unexpected("describe", &other)),
        }
    }

    /// Moves the camera to `viewpoint_id` and captures.
    pub fn move_and_capture(&mut self, viewpoint_id: u32) -> Result<Capture, ControlError> {
        let response = self.call(
            Request::MoveAndCapture(MoveAndCapture {
                viewpoint_id,
                timeout_ms: self
                    .timeouts
                    .move_and_capture
                    .as_millis()
                    .min(u32::MAX as u128) as u32,
            }),
            self.timeouts.move_and_capture,
        )?;
        match response.reply? {
            // A capture of another viewpoint is not this request's answer
            // (a late or forged reply): it must not enter the cache as this one.
            Reply::Captured(meta) if meta.viewpoint_id != viewpoint_id => {
                Err(ControlError::malformed(format!(
                    "the capture for viewpoint {viewpoint_id} came back as viewpoint {}: not this request's answer, so it is not used",
                    meta.viewpoint_id
                )))
            }
            Reply::Captured(meta) => {
                let image = response.image.ok_or_else(|| {
                    ControlError::malformed(format!(
                        "capture at viewpoint {viewpoint_id} came without an image"
                    ))
                })?;
                Ok(Capture {
                    meta,
                    image,
                    roi_mask: response.mask,
                })
            }
            other => Err(Self::unexpected("move_and_capture", &other)),
        }
    }

    /// Stops the arm where it is.
    pub fn hold(&mut self) -> Result<ArmState, ControlError> {
        match self.call(Request::Hold, self.timeouts.motion)?.reply? {
            Reply::State(s) => Ok(s),
            other => Err(Self::unexpected("hold", &other)),
        }
    }

    /// Moves the arm to its home pose.
    pub fn home(&mut self) -> Result<ArmState, ControlError> {
        match self.call(Request::Home, self.timeouts.motion)?.reply? {
            Reply::State(s) => Ok(s),
            other => Err(Self::unexpected("home", &other)),
        }
    }

    /// Gives the arm back at the end of a session, so another learner may
    /// hold it; `Ok(false)` when this learner held none.
    pub fn release(&mut self) -> Result<bool, ControlError> {
        match self.call(Request::Release, self.timeouts.ping)?.reply? {
            Reply::Released { held } => Ok(held),
            other => Err(Self::unexpected("release", &other)),
        }
    }

    /// Asks whether the control node is alive and answering.
    pub fn liveness(&mut self) -> Result<Liveness, ControlError> {
        match self.call(Request::Ping, self.timeouts.ping)?.reply? {
            Reply::Pong(l) => Ok(l),
            other => Err(Self::unexpected("ping", &other)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{CaptureMeta, CapturePurpose, Encoding, Image, ImageLayout, Pose, Response};

    /// Answers every call with a capture of viewpoint 9.
    struct Nine;

    impl ClientTransport for Nine {
        fn call(&mut self, _: &Request, _: Duration) -> Result<Response, ControlError> {
            let layout = ImageLayout {
                width: 2,
                height: 1,
                encoding: Encoding::Rgb8,
                step: 6,
            };
            Ok(Response {
                reply: Ok(Reply::Captured(CaptureMeta {
                    sequence: 0,
                    viewpoint_id: 9,
                    purpose: CapturePurpose::Train,
                    stamp_ns: 0,
                    world_from_camera: Pose {
                        translation: [0.0; 3],
                        rotation_xyzw: [0.0, 0.0, 0.0, 1.0],
                    },
                    joint_positions: vec![0.0; 6],
                    path_length_m: 0.0,
                    move_duration_s: 0.0,
                })),
                image: Some(Image::new(layout, vec![0u8; 6]).unwrap()),
                mask: None,
            })
        }
    }

    #[test]
    fn a_capture_of_another_viewpoint_is_not_taken_as_the_answer() {
        let mut c = ControlClient::new(Nine, Timeouts::default());
        assert_eq!(c.move_and_capture(9).unwrap().meta.viewpoint_id, 9);
        let e = c.move_and_capture(4).unwrap_err().to_string();
        assert!(
            e.contains("viewpoint 4 came back as viewpoint 9") && e.contains("not used"),
            "{e}"
        );
    }
}
