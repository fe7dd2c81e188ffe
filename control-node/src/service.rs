//! The control node's [`ControlService`]: viewpoints, moves and captures over an [`Arm`] and a [`Camera`].

use std::time::{SystemTime, UNIX_EPOCH};

use nalgebra::Isometry3;
use protocol::{
    ArmState, CameraIntrinsics, CaptureMeta, CapturePurpose, ControlError, ControlService,
    Description, FrameSink, MoveAndCapture, Viewpoint,
};

use crate::arm::{Arm, Camera};
use crate::viewpoints::{from_pose, to_pose};

/// Serves one arm and camera with a fixed viewpoint set.
pub struct ArmService {
    arm: Box<dyn Arm>,
    camera: Box<dyn Camera>,
    intrinsics: CameraIntrinsics,
    scene: String,
    backend: String,
    candidates: Vec<Viewpoint>,
    evaluation: Vec<Viewpoint>,
    path_cost_m: Vec<f64>,
    rejected: u32,
    roi_mask: bool,
    sequence: u64,
}

/// The parts an [`ArmService`] is built from.
pub struct ServiceParts {
    pub arm: Box<dyn Arm>,
    pub camera: Box<dyn Camera>,
    pub intrinsics: CameraIntrinsics,
    pub scene: String,
    pub backend: String,
    pub candidates: Vec<Isometry3<f64>>,
    pub evaluation: Vec<Isometry3<f64>>,
    /// Row-major A×A path lengths between candidates, metres.
    pub path_cost_m: Vec<f64>,
    pub rejected: u32,
    pub roi_mask: bool,
}

/// Evaluation viewpoint ids start here, so they never collide with candidates.
pub const EVALUATION_ID_BASE: u32 = 10_000;

impl ArmService {
    /// Assembles the service; candidates get ids 0.., evaluation viewpoints 10000...
    pub fn new(p: ServiceParts) -> Self {
        let vp = |base: u32, v: Vec<Isometry3<f64>>| {
            v.iter()
                .enumerate()
                .map(|(i, iso)| Viewpoint {
                    id: base + i as u32,
                    world_from_camera: to_pose(iso),
                })
                .collect::<Vec<_>>()
        };
        Self {
            arm: p.arm,
            camera: p.camera,
            intrinsics: p.intrinsics,
            scene: p.scene,
            backend: p.backend,
            candidates: vp(0, p.candidates),
            evaluation: vp(EVALUATION_ID_BASE, p.evaluation),
            path_cost_m: p.path_cost_m,
            rejected: p.rejected,
            roi_mask: p.roi_mask,
            sequence: 0,
        }
    }

    fn lookup(&self, id: u32) -> Result<(Isometry3<f64>, CapturePurpose), ControlError> {
        if let Some(v) = self.candidates.iter().find(|v| v.id == id) {
            return Ok((from_pose(&v.world_from_camera), CapturePurpose::Train));
        }
        if let Some(v) = self.evaluation.iter().find(|v| v.id == id) {
            return Ok((from_pose(&v.world_from_camera), CapturePurpose::Eval));
        }
        Err(ControlError::UnknownViewpoint {
            viewpoint_id: id,
            reason: format!(
                "candidates are 0..{} and evaluation viewpoints {}..{}; ask `describe` for the set",
                self.candidates.len(),
                EVALUATION_ID_BASE,
                EVALUATION_ID_BASE as usize + self.evaluation.len()
            ),
        })
    }

    fn state(&mut self) -> Result<ArmState, ControlError> {
        Ok(ArmState {
            joint_positions: self.arm.joint_positions()?,
            world_from_camera: to_pose(&self.arm.world_from_camera()?),
        })
    }
}

impl ControlService for ArmService {
    fn describe(&mut self) -> Result<Description, ControlError> {
        Ok(Description {
            arm: self.arm.model().to_string(),
            backend: self.backend.clone(),
            scene: self.scene.clone(),
            joints: self.arm.joints().to_vec(),
            intrinsics: self.intrinsics,
            candidates: self.candidates.clone(),
            evaluation: self.evaluation.clone(),
            path_cost_m: self.path_cost_m.clone(),
            candidates_rejected: self.rejected,
        })
    }

    fn move_and_capture(
        &mut self,
        request: &MoveAndCapture,
        frame: &mut dyn FrameSink,
    ) -> Result<CaptureMeta, ControlError> {
        let (target, purpose) = self.lookup(request.viewpoint_id)?;
        let report = self.arm.move_camera_to(request.viewpoint_id, &target)?;
        let stamp_ns = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map(|d| d.as_nanos() as u64)
            .unwrap_or(0);
        self.camera
            .capture(&report.world_from_camera, self.roi_mask, frame)?;
        let sequence = self.sequence;
        self.sequence += 1;
        Ok(CaptureMeta {
            sequence,
            viewpoint_id: request.viewpoint_id,
            purpose,
            stamp_ns,
            world_from_camera: to_pose(&report.world_from_camera),
            joint_positions: report.joint_positions,
            path_length_m: report.path_length_m,
            move_duration_s: report.duration_s,
        })
    }

    fn hold(&mut self) -> Result<ArmState, ControlError> {
        self.arm.hold()?;
        self.state()
    }

    fn home(&mut self) -> Result<ArmState, ControlError> {
        self.arm.home()?;
        self.state()
    }
}
