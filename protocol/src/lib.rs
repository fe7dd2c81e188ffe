//! PrefView protocol: the messages the learner and the control node exchange,
//! the transport-neutral [`ControlClient`] / [`serve`] API, and the transports
//! that carry them.
//!
//! Neither node knows which transport it runs over: the learner holds a
//! [`ControlClient`] over any [`ClientTransport`], the control node hands its
//! [`ControlService`] to [`serve`] with any [`ServerTransport`].
//!
//! It imports `geometry` (the poses and intrinsics its messages carry) and
//! neither node: both depend on it, never the other way. Its test doubles
//! are the `test-support` crate's; the nodes' start-up is `startup`'s.
//!
//! ```
//! use std::time::Duration;
//! use protocol::{memory, ControlClient, Timeouts, serve, ServeOptions};
//! use test_support::PatternService;
//!
//! let (client_end, server_end) = memory::pair();
//! let server = std::thread::spawn(move || {
//!     let mut service = PatternService::default();
//!     serve(server_end, &mut service, &ServeOptions::default()).unwrap();
//! });
//! let mut client = ControlClient::new(client_end, Timeouts::default());
//! let description = client.describe().unwrap();
//! let capture = client.move_and_capture(description.candidates[0].id).unwrap();
//! assert_eq!(capture.image.data.len(), capture.image.step as usize * capture.image.height as usize);
//! drop(client); // the server's loop ends when its last client is gone
//! server.join().unwrap();
//! ```

pub mod auth;
pub mod client;
pub mod error;
pub mod image;
pub mod messages;
pub mod ros;
pub mod server;
pub mod settings;
pub mod transport;

pub use client::{ControlClient, Timeouts};
pub use error::ControlError;
pub use image::{Encoding, Image, ImageData, ImageLayout};
pub use messages::*;
pub use server::{serve, ControlService, FrameBuffers, FrameSink, ServeOptions};
pub use transport::{memory, ros2, shm, ClientTransport, Incoming, Response, ServerTransport};
