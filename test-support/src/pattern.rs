//! A deterministic [`ControlService`] for transport tests and examples:
//! images whose every byte can be checked, plus viewpoints that hang or fail.

use std::time::Duration;

use protocol::{
    ArmState, CameraIntrinsics, CaptureMeta, CapturePurpose, ControlError, ControlService,
    Description, Encoding, FrameSink, ImageLayout, JointInfo, MoveAndCapture, Pose, Viewpoint,
};

/// Candidate viewpoints 0..=3 capture 640×480 rgb8 with a mask.
pub const SMALL_VIEWPOINTS: std::ops::RangeInclusive<u32> = 0..=3;
/// Evaluation viewpoint that captures 1280×720 rgb8 with a mask.
pub const LARGE_VIEWPOINT: u32 = 100;
/// A viewpoint whose move never finishes (for timeouts and kills mid-request).
pub const HANGING_VIEWPOINT: u32 = 900;

/// The byte at `index` of the image (`plane` 0) or mask (`plane` 1) of capture `sequence` at `viewpoint`.
pub fn pattern_byte(sequence: u64, viewpoint: u32, plane: u8, index: usize) -> u8 {
    (index as u64)
        .wrapping_mul(31)
        .wrapping_add(sequence.wrapping_mul(7))
        .wrapping_add(viewpoint as u64 * 13 + plane as u64 * 101) as u8
}

/// Index of the first byte that differs from the pattern, if any.
pub fn first_pattern_mismatch(
    data: &[u8],
    sequence: u64,
    viewpoint: u32,
    plane: u8,
) -> Option<usize> {
    data.iter()
        .enumerate()
        .position(|(i, &b)| b != pattern_byte(sequence, viewpoint, plane, i))
}

/// Serves checkable patterns; see the constants for which viewpoint does what.
#[derive(Debug, Default)]
pub struct PatternService {
    sequence: u64,
    /// When set while a move hangs, the service panics: the in-process
    /// stand-in for a control node killed mid-request.
    pub abort: Option<std::sync::Arc<std::sync::atomic::AtomicBool>>,
}

impl PatternService {
    /// A service that panics mid-move once `abort` is set.
    pub fn with_abort(abort: std::sync::Arc<std::sync::atomic::AtomicBool>) -> Self {
        Self {
            sequence: 0,
            abort: Some(abort),
        }
    }
}

fn pose(id: u32) -> Pose {
    Pose {
        translation: [0.3 + id as f64 * 0.01, 0.0, 0.4],
        rotation_xyzw: [1.0, 0.0, 0.0, 0.0],
    }
}

impl ControlService for PatternService {
    fn describe(&mut self) -> Result<Description, ControlError> {
        let candidates: Vec<Viewpoint> = SMALL_VIEWPOINTS
            .map(|id| Viewpoint {
                id,
                world_from_camera: pose(id),
                roi_kind: None,
            })
            .collect();
        let a = candidates.len();
        let path_cost_m = (0..a * a)
            .map(|k| {
                candidates[k / a]
                    .world_from_camera
                    .distance_to(&candidates[k % a].world_from_camera)
            })
            .collect();
        Ok(Description {
            arm: "pattern".into(),
            backend: "test".into(),
            scene: "pattern".into(),
            joints: vec![JointInfo {
                name: "j".into(),
                min_rad: -1.0,
                max_rad: 1.0,
                max_velocity_rad_s: 1.0,
            }],
            intrinsics: CameraIntrinsics::D435I_640X480,
            candidates,
            evaluation: vec![Viewpoint {
                id: LARGE_VIEWPOINT,
                world_from_camera: pose(LARGE_VIEWPOINT),
                roi_kind: Some("top".into()),
            }],
            path_cost_m,
            candidates_rejected: 0,
        })
    }

    fn move_and_capture(
        &mut self,
        request: &MoveAndCapture,
        frame: &mut dyn FrameSink,
    ) -> Result<CaptureMeta, ControlError> {
        let vp = request.viewpoint_id;
        let (w, h, purpose) = match vp {
            v if SMALL_VIEWPOINTS.contains(&v) => (640, 480, CapturePurpose::Train),
            LARGE_VIEWPOINT => (1280, 720, CapturePurpose::Eval),
            HANGING_VIEWPOINT => loop {
                std::thread::sleep(Duration::from_millis(5));
                if self
                    .abort
                    .as_ref()
                    .is_some_and(|a| a.load(std::sync::atomic::Ordering::Relaxed))
                {
                    panic!("pattern service aborted mid-request");
                }
            },
            _ => {
                return Err(ControlError::UnknownViewpoint {
                    viewpoint_id: vp,
                    reason: "the pattern service knows 0..=3 and 100".into(),
                })
            }
        };
        let seq = self.sequence;
        self.sequence += 1;
        let buffers = frame.buffers(
            ImageLayout::packed(w, h, Encoding::Rgb8),
            Some(ImageLayout::packed(w, h, Encoding::Mono8)),
        )?;
        for (i, b) in buffers.image.iter_mut().enumerate() {
            *b = pattern_byte(seq, vp, 0, i);
        }
        for (i, b) in buffers.mask.into_iter().flatten().enumerate() {
            *b = pattern_byte(seq, vp, 1, i);
        }
        Ok(CaptureMeta {
            sequence: seq,
            viewpoint_id: vp,
            purpose,
            stamp_ns: 0,
            world_from_camera: pose(vp),
            joint_positions: vec![0.0],
            path_length_m: 0.1,
            move_duration_s: 0.0,
        })
    }

    fn hold(&mut self) -> Result<ArmState, ControlError> {
        Ok(ArmState {
            joint_positions: vec![0.0],
            world_from_camera: Pose::IDENTITY,
        })
    }

    fn home(&mut self) -> Result<ArmState, ControlError> {
        Ok(ArmState {
            joint_positions: vec![0.0],
            world_from_camera: Pose::IDENTITY,
        })
    }
}
