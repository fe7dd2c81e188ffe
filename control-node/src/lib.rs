//! PrefView control node: everything physical — the arm, the camera, the
//! viewpoint set and the path length of every move. It never learns.
//!
//! [`service::ArmService`] implements the protocol's
//! [`ControlService`](protocol::ControlService) over an [`arm::Arm`] backend.

pub mod arm;
pub mod config;
pub mod kinematics;
pub mod service;
pub mod viewpoints;
