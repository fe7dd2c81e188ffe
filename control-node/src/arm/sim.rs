//! A minimal simulated arm: the camera moves in a straight line between poses
//! (no kinematics yet), and a pinhole camera sees a checkered table with one
//! marked region of interest.

use std::time::Duration;

use nalgebra::{Isometry3, Point3, Vector3};
use protocol::{ControlError, Encoding, FrameSink, ImageLayout, JointInfo};

use super::{Arm, Camera, MoveReport};

/// The straight-line stand-in arm.
pub struct SimArm {
    joints: Vec<JointInfo>,
    pose: Isometry3<f64>,
    home: Isometry3<f64>,
    time_scale: f64,
    speed_m_s: f64,
}

impl SimArm {
    /// An arm resting at `home`; `time_scale` 0 moves instantly, 1 in real time.
    pub fn new(home: Isometry3<f64>, time_scale: f64) -> Self {
        let names = [
            "shoulder_pan_joint",
            "shoulder_lift_joint",
            "elbow_joint",
            "wrist_1_joint",
            "wrist_2_joint",
            "wrist_3_joint",
        ];
        let joints = names
            .iter()
            .map(|n| {
                let (lim, vel) = match *n {
                    "elbow_joint" => (std::f64::consts::PI, std::f64::consts::PI),
                    "wrist_1_joint" | "wrist_2_joint" | "wrist_3_joint" => {
                        (2.0 * std::f64::consts::PI, 2.0 * std::f64::consts::PI)
                    }
                    _ => (2.0 * std::f64::consts::PI, std::f64::consts::PI),
                };
                JointInfo {
                    name: n.to_string(),
                    min_rad: -lim,
                    max_rad: lim,
                    max_velocity_rad_s: vel,
                }
            })
            .collect();
        Self {
            joints,
            pose: home,
            home,
            time_scale,
            speed_m_s: 0.25,
        }
    }

    fn go(&mut self, target: Isometry3<f64>) -> MoveReport {
        let path = (target.translation.vector - self.pose.translation.vector).norm();
        let duration = path / self.speed_m_s;
        if self.time_scale > 0.0 {
            std::thread::sleep(Duration::from_secs_f64(duration * self.time_scale));
        }
        self.pose = target;
        MoveReport {
            joint_positions: vec![0.0; 6],
            world_from_camera: target,
            path_length_m: path,
            duration_s: duration,
        }
    }
}

impl Arm for SimArm {
    fn model(&self) -> &str {
        "ur3e"
    }
    fn joints(&self) -> &[JointInfo] {
        &self.joints
    }
    fn joint_positions(&mut self) -> Result<Vec<f64>, ControlError> {
        Ok(vec![0.0; 6])
    }
    fn world_from_camera(&mut self) -> Result<Isometry3<f64>, ControlError> {
        Ok(self.pose)
    }
    fn move_camera_to(
        &mut self,
        _viewpoint_id: u32,
        world_from_camera: &Isometry3<f64>,
    ) -> Result<MoveReport, ControlError> {
        Ok(self.go(*world_from_camera))
    }
    fn home(&mut self) -> Result<MoveReport, ControlError> {
        Ok(self.go(self.home))
    }
    fn hold(&mut self) -> Result<(), ControlError> {
        Ok(())
    }
}

/// Pinhole camera over a checkered table (z = 0) with a red region of interest.
pub struct CheckerCamera {
    /// Colour image layout.
    pub layout: ImageLayout,
    /// Focal lengths and principal point, pixels.
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    /// Centre and radius of the region of interest on the table, metres.
    pub roi_center: Point3<f64>,
    pub roi_radius: f64,
}

impl Camera for CheckerCamera {
    fn layout(&self) -> ImageLayout {
        self.layout
    }
    fn capture(
        &mut self,
        world_from_camera: &Isometry3<f64>,
        mask: bool,
        frame: &mut dyn FrameSink,
    ) -> Result<(), ControlError> {
        let (w, h) = (self.layout.width, self.layout.height);
        let mask_layout = mask.then(|| ImageLayout::packed(w, h, Encoding::Mono8));
        let buffers = frame.buffers(self.layout, mask_layout)?;
        let origin = world_from_camera.translation.vector;
        let mut mask_buf = buffers.mask;
        for y in 0..h {
            for x in 0..w {
                let dir_cam = Vector3::new(
                    (x as f64 + 0.5 - self.cx) / self.fx,
                    (y as f64 + 0.5 - self.cy) / self.fy,
                    1.0,
                );
                let dir = world_from_camera.rotation * dir_cam;
                let (rgb, inside) = if dir.z < -1e-9 {
                    let t = -origin.z / dir.z;
                    let p = origin + dir * t;
                    let inside = (Point3::from(p) - self.roi_center).norm() < self.roi_radius;
                    let checker = ((p.x / 0.02).floor() as i64 + (p.y / 0.02).floor() as i64)
                        .rem_euclid(2)
                        == 0;
                    let base = if checker {
                        [200u8, 200, 190]
                    } else {
                        [70, 70, 80]
                    };
                    (
                        if inside {
                            [220, base[1] / 3, base[2] / 3]
                        } else {
                            base
                        },
                        inside,
                    )
                } else {
                    ([30, 30, 40], false)
                };
                let i = (y * self.layout.step + x * 3) as usize;
                buffers.image[i..i + 3].copy_from_slice(&rgb);
                if let Some(m) = mask_buf.as_deref_mut() {
                    m[(y * w + x) as usize] = if inside { 255 } else { 0 };
                }
            }
        }
        Ok(())
    }
}
