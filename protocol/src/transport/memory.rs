//! An in-process transport over channels: the reference the others are held to.

use std::sync::mpsc::{channel, Receiver, RecvTimeoutError, Sender};
use std::time::{Duration, Instant};

use crate::server::{FrameBuffers, FrameSink};
use crate::{
    ClientTransport, ControlError, Image, ImageLayout, Incoming, Request, Response, ServerTransport,
};

type Reply = (u64, Response);

/// A connected client and server end.
pub fn pair() -> (MemoryClient, MemoryServer) {
    let (req_tx, req_rx) = channel();
    let (rep_tx, rep_rx) = channel();
    (
        MemoryClient {
            tx: req_tx,
            rx: rep_rx,
            next_id: 1,
        },
        MemoryServer {
            rx: req_rx,
            tx: rep_tx,
        },
    )
}

/// The learner's end.
pub struct MemoryClient {
    tx: Sender<(u64, Request)>,
    rx: Receiver<Reply>,
    next_id: u64,
}

/// The control node's end.
pub struct MemoryServer {
    rx: Receiver<(u64, Request)>,
    tx: Sender<Reply>,
}

impl ClientTransport for MemoryClient {
    fn call(&mut self, request: &Request, timeout: Duration) -> Result<Response, ControlError> {
        let id = self.next_id;
        self.next_id += 1;
        self.tx
            .send((id, request.clone()))
            .map_err(|_| ControlError::peer_gone("the in-process control node has stopped"))?;
        let deadline = Instant::now() + timeout;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match self.rx.recv_timeout(left) {
                Ok((rid, response)) if rid == id => return Ok(response),
                Ok(_) => continue, // answer to an earlier request that timed out
                Err(RecvTimeoutError::Timeout) => {
                    return Err(ControlError::Timeout {
                        what: request.name().into(),
                        after_ms: timeout.as_millis() as u64,
                    })
                }
                Err(RecvTimeoutError::Disconnected) => {
                    return Err(ControlError::peer_gone(format!(
                        "the in-process control node stopped during '{}'",
                        request.name()
                    )))
                }
            }
        }
    }
}

/// Frame buffers in plain vectors (transports that copy the bytes anyway).
#[derive(Default)]
pub(crate) struct VecFrame {
    pub(crate) image: Option<(ImageLayout, Vec<u8>)>,
    pub(crate) mask: Option<(ImageLayout, Vec<u8>)>,
}

impl FrameSink for VecFrame {
    fn buffers(
        &mut self,
        image: ImageLayout,
        mask: Option<ImageLayout>,
    ) -> Result<FrameBuffers<'_>, ControlError> {
        self.image = Some((image, vec![0; image.len()]));
        self.mask = mask.map(|m| (m, vec![0; m.len()]));
        Ok(FrameBuffers {
            image: &mut self.image.as_mut().unwrap().1,
            mask: self.mask.as_mut().map(|m| m.1.as_mut_slice()),
        })
    }
}

impl ServerTransport for MemoryServer {
    fn next_request(&mut self, timeout: Duration) -> Result<Option<Incoming>, ControlError> {
        match self.rx.recv_timeout(timeout) {
            Ok((id, request)) => Ok(Some(Incoming {
                id,
                client: 0,
                request: Ok(request),
            })),
            Err(RecvTimeoutError::Timeout) => Ok(None),
            Err(RecvTimeoutError::Disconnected) => {
                Err(ControlError::peer_gone("the in-process learner has gone"))
            }
        }
    }

    fn respond(
        &mut self,
        incoming: &Incoming,
        reply: &mut crate::transport::ReplyFn<'_>,
    ) -> Result<(), ControlError> {
        let mut frame = VecFrame::default();
        let reply = reply(&mut frame);
        let to_image =
            |p: Option<(ImageLayout, Vec<u8>)>| p.map(|(l, d)| Image::new(l, d)).transpose();
        let (image, mask) = match &reply {
            Ok(_) => (to_image(frame.image)?, to_image(frame.mask)?),
            Err(_) => (None, None),
        };
        // A learner that has gone is not an error of this request.
        let _ = self.tx.send((incoming.id, Response { reply, image, mask }));
        Ok(())
    }
}
