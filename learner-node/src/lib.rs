//! PrefView learner node: everything learned — features, reward model, PPO,
//! reconstruction, the operator's preferences, evaluation and reports. It
//! touches the arm only through a [`protocol::ControlClient`].

// Kernels index channels and corners by number, as the maths does.
#![allow(clippy::needless_range_loop)]

pub mod config;
pub mod demo;
pub mod imageio;
pub mod metrics;
pub mod pose;
pub mod recon;
pub mod session;
