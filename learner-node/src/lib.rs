//! PrefView learner node: everything learned — features, reward model, PPO,
//! reconstruction, the operator's preferences, evaluation and reports. It
//! touches the arm only through a [`protocol::ControlClient`].
//!
//! It may import `geometry`, `protocol`, `startup` and its own `recon`,
//! `store` and `record` crates, never `control-node` (a dev-dependency for its tests and benches
//! only, which make cells) or `test-support`.

// Kernels index channels and corners by number, as the maths does.
#![allow(clippy::needless_range_loop)]

// The reconstruction library and its image helpers, under the
// paths the learner's modules name them by.
pub use recon::{self, imageio, metrics};
// The preference store, under the path the learner's modules name it by.
pub use store;
// The session recording (and the scene's ROS markers, `record::markers`).
pub use record;

pub mod alive;
pub mod cache;
pub mod config;
pub mod coverage;
pub mod demo;
pub mod env;
pub mod features;
pub mod files;
pub mod live;
pub mod nets;
pub mod onnx;
pub mod operator;
pub mod ppo;
pub mod replay;
pub mod report;
pub mod results;
pub mod reward;
pub mod roi;
pub mod session;
pub mod stats;
pub mod table;
pub mod web;
