//! Test and bench support for PrefView's crates, kept out of every shipped
//! crate: only `[dev-dependencies]` and the `tests` crate name it (the
//! `deploy::layout` system test checks that).
//!
//! - [`PatternService`]: a deterministic `protocol::ControlService` whose
//!   images can be checked byte by byte, with viewpoints that hang or fail,
//!   for transport tests, benches and examples.
//! - [`netns::NetPair`]: two "hosts" on one machine, network namespaces
//!   joined by a veth pair (root and iproute2's `ip`).
//!
//! It may import `protocol` and the standard library only.

pub mod netns;
pub mod pattern;

pub use pattern::*;
