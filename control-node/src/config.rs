//! The control node's TOML configuration: serde defaults for every key,
//! unknown keys rejected, errors that name the key and the file.

use std::path::PathBuf;

use anyhow::bail;
use serde::{Deserialize, Serialize};

/// Everything the control node can be configured with.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// Which transport serves the learner.
    pub link: LinkSection,
    /// The one-host link (iceoryx2).
    pub shm: ShmSection,
    /// The ROS 2 graph: the learner link's and, for `arm.backend = "ur"`, the driver's.
    pub ros2: protocol::settings::Ros2Section,
    /// ur_robot_driver and realsense2_camera names (`arm.backend = "ur"`).
    pub ur: crate::arm::ur::UrSection,
    /// Which arm and how it moves.
    pub arm: ArmSection,
    /// The colour camera.
    pub camera: CameraSection,
    /// The candidate and evaluation viewpoint sets.
    pub viewpoints: ViewpointSection,
    /// The camera's mounting on the flange (hand-eye calibration result).
    pub hand_eye: HandEyeSection,
    /// Box the tool and camera must stay inside.
    pub workspace: crate::collision::Workspace,
    /// The simulated scene: a scene file, the name of a shipped one (open:
    /// `tiles-3x3`, `tiles-2x4`, `tiles-4x4-sparse`; restricted sightlines:
    /// `tiles-gaps-3x3`, `bricks-bored-2x3`, `castellated-2x2`), or
    /// `tiles-3x3` when empty.
    pub scene: Option<PathBuf>,
}

/// `[hand_eye]`: `tool0_from_camera` in the optical frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct HandEyeSection {
    /// Camera optical centre in tool0, metres.
    pub translation: [f64; 3],
    /// Rotation tool0 → camera optical frame, quaternion x, y, z, w.
    pub rotation_xyzw: [f64; 4],
}

impl Default for HandEyeSection {
    fn default() -> Self {
        // A D435i on a bracket beside the flange, looking along tool0's z.
        Self {
            translation: [0.0, -0.045, 0.03],
            rotation_xyzw: [0.0, 0.0, 0.0, 1.0],
        }
    }
}

impl HandEyeSection {
    /// As a pose.
    pub fn pose(&self) -> geometry::Pose {
        geometry::Pose {
            translation: self.translation,
            rotation_xyzw: self.rotation_xyzw,
        }
    }

    /// As an isometry (the rotation checked at load: [`Config::check`]).
    pub fn tool0_from_camera(&self) -> nalgebra::Isometry3<f64> {
        self.pose()
            .to_isometry()
            .expect("hand_eye is checked when the config is loaded")
    }
}

/// `[link]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct LinkSection {
    /// `shm` (iceoryx2, one host) or `ros2` (two hosts on the lab LAN).
    pub transport: protocol::settings::TransportKind,
    /// One learner at a time: the first to move the arm holds it until its
    /// session ends, or until it has sent no request for this long, seconds.
    pub lease_s: f64,
}

impl Default for LinkSection {
    fn default() -> Self {
        Self {
            transport: Default::default(),
            lease_s: 120.0,
        }
    }
}

/// `[shm]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct ShmSection {
    /// Service-name prefix; the learner must use the same one.
    pub prefix: String,
    /// iceoryx2 domain: the prefix of every file iceoryx2 makes in /dev/shm
    /// and under /tmp/iceoryx2 ("" = iceoryx2's own, `iox2_`). Cells on one
    /// host in different domains share no file; the learner must name the same one.
    pub domain: String,
}

impl Default for ShmSection {
    fn default() -> Self {
        Self {
            prefix: "prefview/default".into(),
            domain: String::new(),
        }
    }
}

impl ShmSection {
    /// The link's settings: this prefix and domain, iceoryx2's defaults otherwise.
    pub fn link(&self) -> protocol::shm::ShmConfig {
        protocol::shm::ShmConfig::new(&self.prefix).with_domain(&self.domain)
    }
}

/// The arm backends.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum, schemars::JsonSchema,
)]
#[serde(rename_all = "lowercase")]
pub enum Backend {
    /// The simulated arm and camera.
    Sim,
    /// The UR3e through ur_robot_driver and the RealSense through
    /// realsense2_camera, over ROS 2 (`[ur]`, `[ros2]`).
    Ur,
}

/// `[arm]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct ArmSection {
    /// `sim` or `ur`.
    pub backend: Backend,
    /// URDF of the arm; the shipped UR3e when empty.
    pub urdf: Option<PathBuf>,
    /// Home pose, degrees, controller joint order.
    pub home_deg: [f64; 6],
    /// Joint acceleration limit used by the planner, rad/s² (the UR manual gives none per joint).
    pub max_acceleration_rad_s2: f64,
    /// Joint jerk limit used by the planner, rad/s³: the acceleration ramps
    /// over `max_acceleration / max_jerk` seconds instead of jumping, so the
    /// controller's spline interpolation reproduces the plan exactly.
    pub max_jerk_rad_s3: f64,
    /// Wait after each move for vibrations to die down, seconds.
    pub settle_s: f64,
    /// Simulated time: 0 executes moves instantly, 1 in real time.
    pub sim_time_scale: f64,
    /// Distance every link keeps from the table, the tiles and itself, metres.
    pub clearance_m: f64,
}

impl Default for ArmSection {
    fn default() -> Self {
        Self {
            backend: Backend::Sim,
            urdf: None,
            home_deg: [0.0, -100.0, 100.0, -90.0, -90.0, 0.0],
            max_acceleration_rad_s2: 3.0,
            max_jerk_rad_s3: 30.0,
            settle_s: 0.3,
            sim_time_scale: 0.0,
            clearance_m: 0.005,
        }
    }
}

/// `[camera]`: RealSense D435i colour intrinsics by default.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct CameraSection {
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Focal length at 640 px width, pixels; scaled with `width`.
    pub fx_at_640: f64,
    /// Focal length at 640 px width, pixels; scaled with `width`.
    pub fy_at_640: f64,
    /// Whether captures come with a region-of-interest mask.
    pub roi_mask: bool,
    /// Rendering of the simulated camera.
    pub render: crate::camera::RenderOptions,
}

impl Default for CameraSection {
    fn default() -> Self {
        Self {
            width: geometry::CameraIntrinsics::D435I_640X480.width,
            height: geometry::CameraIntrinsics::D435I_640X480.height,
            fx_at_640: geometry::CameraIntrinsics::D435I_640X480.fx,
            fy_at_640: geometry::CameraIntrinsics::D435I_640X480.fy,
            roi_mask: true,
            render: Default::default(),
        }
    }
}

/// `[viewpoints]`: candidate camera poses on a spherical cap around `look_at`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct ViewpointSection {
    /// Candidates generated (before reachability checks).
    pub count: u32,
    /// Held-out evaluation viewpoints near the regions of interest.
    pub evaluation_count: u32,
    /// Camera distance from `look_at`, metres, [min, max].
    pub distance_m: [f64; 2],
    /// Elevation above the table plane, degrees, [min, max].
    pub elevation_deg: [f64; 2],
    /// Azimuth range around `look_at`, degrees, [min, max]: 0 puts the
    /// camera on the −x side of `look_at` looking along +x of base_link, 90
    /// on its −y side (`geometry::orbit_eye`).
    pub azimuth_deg: [f64; 2],
    /// The point every camera looks at, in base_link, metres; the tile grid's centre when absent.
    pub look_at: Option<[f64; 3]>,
    /// Distance of evaluation cameras from the damage site they look at, metres, [min, max].
    pub evaluation_distance_m: [f64; 2],
    /// Seed of the viewpoint sampler.
    pub seed: u64,
    /// Close-up candidates (a second shell, aimed in turn at every tile's top
    /// centre and every gap's midpoint, not the grid centre); 0: the survey shell only.
    pub closeup_count: u32,
    /// Distance of close-up candidates from their aim point, metres, [min, max].
    pub closeup_distance_m: [f64; 2],
    /// Elevation of close-up candidates, degrees, [min, max].
    pub closeup_elevation_deg: [f64; 2],
    /// Azimuth range of close-up candidates, degrees, [min, max] (as `azimuth_deg`).
    pub closeup_azimuth_deg: [f64; 2],
    /// Close-up evaluation viewpoints per damage site, drawn from the site's
    /// line-of-sight cone (`roi_evaluation_*`) instead of `evaluation_count`
    /// views from the survey's directions; 0: the survey-style evaluation.
    pub evaluation_per_roi: u32,
    /// Distance of per-site evaluation cameras from their site, metres, [min, max].
    pub roi_evaluation_distance_m: [f64; 2],
    /// Largest angle between a per-site evaluation camera's line of sight and the site's normal, degrees.
    pub roi_evaluation_cone_deg: f64,
    /// Candidates keep at least this angle, seen from an evaluation view's
    /// site, from that evaluation camera, degrees (novel views stay novel).
    pub evaluation_separation_deg: f64,
    /// ... and at least this distance from it, metres.
    pub evaluation_separation_m: f64,
    /// Each damage site must be seen, with line of sight, at incidence
    /// ≤ 80° and at least a pixel across its region, by this many candidates;
    /// otherwise the cell is refused naming the site.
    pub min_sightlines: u32,
}

impl Default for ViewpointSection {
    fn default() -> Self {
        Self {
            count: 48,
            evaluation_count: 6,
            distance_m: [0.2, 0.32],
            elevation_deg: [40.0, 85.0],
            azimuth_deg: [-110.0, 110.0],
            look_at: None,
            evaluation_distance_m: [0.15, 0.22],
            seed: 7,
            closeup_count: 0,
            closeup_distance_m: [0.10, 0.15],
            closeup_elevation_deg: [18.0, 80.0],
            closeup_azimuth_deg: [-150.0, 150.0],
            evaluation_per_roi: 0,
            roi_evaluation_distance_m: [0.10, 0.14],
            roi_evaluation_cone_deg: 55.0,
            evaluation_separation_deg: 12.0,
            evaluation_separation_m: 0.02,
            min_sightlines: 2,
        }
    }
}

impl startup::TomlConfig for Config {
    fn check(&self) -> anyhow::Result<()> {
        self.validate()
    }
}

impl Config {
    /// Checks values that parse but make no sense.
    pub fn validate(&self) -> anyhow::Result<()> {
        let v = &self.viewpoints;
        if v.count < 2 {
            bail!("viewpoints.count must be at least 2 (got {})", v.count);
        }
        for (key, [lo, hi]) in [
            ("viewpoints.distance_m", v.distance_m),
            ("viewpoints.elevation_deg", v.elevation_deg),
            ("viewpoints.azimuth_deg", v.azimuth_deg),
            ("viewpoints.closeup_distance_m", v.closeup_distance_m),
            ("viewpoints.closeup_elevation_deg", v.closeup_elevation_deg),
            ("viewpoints.closeup_azimuth_deg", v.closeup_azimuth_deg),
            (
                "viewpoints.roi_evaluation_distance_m",
                v.roi_evaluation_distance_m,
            ),
        ] {
            if !(lo.is_finite() && hi.is_finite() && lo <= hi) {
                bail!("{key} must be [min, max] with min ≤ max (got [{lo}, {hi}])");
            }
        }
        if v.distance_m[0] <= 0.05 {
            bail!(
                "viewpoints.distance_m must start above 0.05 m (got {})",
                v.distance_m[0]
            );
        }
        if v.closeup_distance_m[0] <= 0.05 || v.roi_evaluation_distance_m[0] <= 0.05 {
            bail!(
                "viewpoints.closeup_distance_m and viewpoints.roi_evaluation_distance_m must start above 0.05 m (got {:?}, {:?})",
                v.closeup_distance_m, v.roi_evaluation_distance_m
            );
        }
        if !(v.roi_evaluation_cone_deg > 0.0
            && v.roi_evaluation_cone_deg < 90.0
            && v.evaluation_separation_deg >= 0.0
            && v.evaluation_separation_m >= 0.0)
        {
            bail!("viewpoints.roi_evaluation_cone_deg must be within (0, 90) and the evaluation_separation_* non-negative");
        }
        if !(0.0..=90.0).contains(&v.elevation_deg[0])
            || !(0.0..=90.0).contains(&v.elevation_deg[1])
            || !(0.0..=90.0).contains(&v.closeup_elevation_deg[0])
            || !(0.0..=90.0).contains(&v.closeup_elevation_deg[1])
        {
            bail!(
                "viewpoints.elevation_deg and viewpoints.closeup_elevation_deg must lie within [0, 90] (got {:?}, {:?})",
                v.elevation_deg, v.closeup_elevation_deg
            );
        }
        let c = &self.camera;
        if c.width < 16 || c.height < 16 || c.width > 4096 || c.height > 4096 {
            bail!(
                "camera.width and camera.height must be within 16..=4096 (got {}×{})",
                c.width,
                c.height
            );
        }
        if !(c.fx_at_640 > 0.0 && c.fy_at_640 > 0.0) {
            bail!("camera.fx_at_640 and camera.fy_at_640 must be positive");
        }
        if !(self.arm.sim_time_scale >= 0.0 && self.arm.sim_time_scale <= 10.0) {
            bail!(
                "arm.sim_time_scale must be within [0, 10] (got {})",
                self.arm.sim_time_scale
            );
        }
        if !(self.link.lease_s > 0.0 && self.link.lease_s.is_finite()) {
            bail!(
                "link.lease_s = {} must be positive: how long a silent learner keeps the arm, seconds",
                self.link.lease_s
            );
        }
        if !(self.arm.max_jerk_rad_s3 > 0.0 && self.arm.max_jerk_rad_s3.is_finite()) {
            bail!(
                "arm.max_jerk_rad_s3 = {} must be positive and finite (30 ramps 3 rad/s² in 0.1 s)",
                self.arm.max_jerk_rad_s3
            );
        }
        if !(self.arm.max_acceleration_rad_s2 > 0.0
            && self.arm.settle_s >= 0.0
            && self.arm.clearance_m >= 0.0)
        {
            bail!("arm.max_acceleration_rad_s2 must be positive, arm.settle_s and arm.clearance_m non-negative");
        }
        if self.camera.render.antialias == 0
            || self.camera.render.antialias > 8
            || self.camera.render.noise_std < 0.0
        {
            bail!("camera.render.antialias must be within 1..=8 and camera.render.noise_std non-negative");
        }
        if let Err(e) = self.hand_eye.pose().to_isometry() {
            bail!(
                "hand_eye must be a rigid transform: {e} (got translation {:?}, rotation_xyzw {:?})",
                self.hand_eye.translation,
                self.hand_eye.rotation_xyzw
            );
        }
        for i in 0..3 {
            if self.workspace.min[i] >= self.workspace.max[i] {
                bail!("workspace.min must be below workspace.max on every axis");
            }
        }
        let e = self.viewpoints.evaluation_distance_m;
        if !(e[0] > 0.05 && e[0] <= e[1]) {
            bail!("viewpoints.evaluation_distance_m must be [min, max] with 0.05 < min ≤ max (got {e:?})");
        }
        if self.arm.backend == Backend::Ur {
            self.ur.driver_graph(&self.ros2)?;
            self.ur.mapping()?;
            for (key, v) in [
                ("ur.connect_timeout_s", self.ur.connect_timeout_s),
                ("ur.image_timeout_s", self.ur.image_timeout_s),
                ("ur.joint_states_max_age_s", self.ur.joint_states_max_age_s),
            ] {
                if !(v > 0.0 && v.is_finite()) {
                    bail!("{key} must be a positive number of seconds (got {v})");
                }
            }
        }
        if self.link.transport == protocol::settings::TransportKind::Ros2 {
            self.ros2.resolve()?;
        }
        if self.shm.prefix.trim_matches('/').is_empty() {
            bail!("shm.prefix must not be empty");
        }
        if !self.shm.domain.is_empty() {
            protocol::shm::check_domain(&self.shm.domain)
                .map_err(|e| anyhow::anyhow!("shm.domain: {e}"))?;
        }
        Ok(())
    }

    /// The effective configuration as TOML (what `config show` prints).
    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("config serialises")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use startup::TomlConfig;
    use std::path::Path;

    #[test]
    fn the_configuration_reference_in_docs_is_the_structs_own() {
        let docs = Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/configuration.md");
        startup::reference::check_file::<Config>(
            &docs,
            "control-node",
            &Config::default().to_toml(),
        )
        .unwrap_or_else(|e| panic!("{e}"));
    }

    #[test]
    fn defaults_round_trip_through_toml() {
        let c = Config::default();
        assert_eq!(Config::parse(&c.to_toml(), Path::new("x.toml")).unwrap(), c);
    }

    #[test]
    fn unknown_key_is_named_with_the_file() {
        let e = Config::parse("[camera]\nwidht = 320\n", Path::new("lab.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("lab.toml") && e.contains("widht"), "{e}");
    }

    #[test]
    fn invalid_value_is_named_with_the_file() {
        let e = format!(
            "{:#}",
            Config::parse("[viewpoints]\ncount = 1\n", Path::new("lab.toml")).unwrap_err()
        );
        assert!(
            e.contains("lab.toml") && e.contains("viewpoints.count"),
            "{e}"
        );
    }
}
