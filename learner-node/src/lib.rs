//! PrefView learner node: everything learned — features, reward model, PPO,
//! reconstruction, the operator's preferences, evaluation and reports. It
//! touches the arm only through a [`protocol::ControlClient`].

pub mod config;
pub mod demo;
pub mod imageio;
pub mod session;
