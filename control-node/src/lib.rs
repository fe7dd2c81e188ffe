//! PrefView control node: everything physical — the arm, the camera, the
//! viewpoint set and the path length of every move. It never learns.
//!
//! [`service::ArmService`] implements the protocol's
//! [`ControlService`](protocol::ControlService) over an [`arm::Arm`] backend.
//!
//! It may import `geometry`, `protocol` and `startup`, and nothing of the
//! learner: what the learner knows of the cell reaches it through the
//! link's messages.

// NaN must fail every limit check, hence `!(a < b)`; joint-indexed loops
// read as the maths does.
#![allow(clippy::neg_cmp_op_on_partial_ord, clippy::needless_range_loop)]

pub mod arm;
pub mod camera;
pub mod collision;
pub mod config;
pub mod driver_msgs;
pub mod interpolation;
pub mod kinematics;
pub mod limits;
pub mod motion;
pub mod planner;
pub mod plot;
pub mod probe;
pub mod rig;
pub mod scene;
pub mod service;
pub mod viewpoints;
