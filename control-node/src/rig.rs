//! Builds the whole simulated cell from a configuration: robot, scene,
//! camera, viewpoint set and the service over them.

use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use anyhow::Context;
use protocol::CameraIntrinsics;

use crate::arm::sim::SimArm;
use crate::camera::SimCamera;
use crate::collision::CollisionModel;
use crate::config::Config;
use crate::kinematics::Chain;
use crate::limits::StartRules;
use crate::motion::Robot;
use crate::scene::{Scene, SceneFile};
use crate::service::ArmService;
use crate::viewpoints::ViewpointSet;

/// Intrinsics of the configured camera (D435i colour, scaled to the resolution).
pub fn intrinsics(cfg: &Config) -> CameraIntrinsics {
    let c = &cfg.camera;
    let s = c.width as f64 / 640.0;
    CameraIntrinsics {
        width: c.width,
        height: c.height,
        fx: c.fx_at_640 * s,
        fy: c.fy_at_640 * s,
        cx: c.width as f64 / 2.0,
        cy: c.height as f64 / 2.0,
    }
}

/// The scene of `cfg`: its file, a shipped scene by name, or the shipped default.
pub fn scene(cfg: &Config) -> anyhow::Result<Scene> {
    Ok(match &cfg.scene {
        Some(path) if !path.exists() => match crate::scene::SHIPPED
            .iter()
            .find(|(name, _)| path.as_os_str() == *name)
        {
            Some((name, text)) => SceneFile::parse(text, &format!("{name}.toml"))?.build()?,
            None => anyhow::bail!(
                "scene {} is neither a file nor a shipped scene ({}); give a scene file's path or one of those names",
                path.display(),
                crate::scene::SHIPPED.map(|s| s.0).join(", ")
            ),
        },
        Some(path) => SceneFile::load(path)?.build()?,
        None => SceneFile::default_scene().build()?,
    })
}

/// The robot of `cfg` in `scene`.
pub fn robot(cfg: &Config, scene: &Scene) -> anyhow::Result<Robot> {
    let chain = match &cfg.arm.urdf {
        Some(p) => Chain::from_urdf_file(p, "base_link", "tool0")?,
        None => Chain::ur3e(),
    };
    let home: Vec<f64> = cfg.arm.home_deg.iter().map(|d| d.to_radians()).collect();
    Robot::new(
        chain,
        cfg.hand_eye.tool0_from_camera(),
        cfg.arm.max_acceleration_rad_s2,
        cfg.arm.max_jerk_rad_s3,
        CollisionModel::from_scene(scene, cfg.arm.clearance_m),
        cfg.workspace,
        home,
    )
}

/// Everything for `control-node serve --arm sim`.
pub fn sim_service(cfg: &Config) -> anyhow::Result<ArmService> {
    let scene = scene(cfg)?;
    let robot = robot(cfg, &scene).context("cannot set up the arm")?;
    let viewpoints = viewpoint_set(cfg, &robot, &scene)?;
    tracing::info!(
        scene = %scene.name,
        candidates = viewpoints.candidates.len(),
        rejected = viewpoints.rejected.total(),
        evaluation = viewpoints.evaluation.len(),
        "viewpoint set ready"
    );
    let k = intrinsics(cfg);
    let arm = SimArm::new(robot.home.clone(), cfg.arm.sim_time_scale, cfg.arm.settle_s);
    let camera = SimCamera::new(Arc::new(scene.clone()), k, cfg.camera.render);
    Ok(ArmService::new(
        robot,
        Box::new(arm),
        Box::new(camera),
        k,
        scene.name.clone(),
        "sim".into(),
        viewpoints,
        cfg.camera.roi_mask,
        cfg.arm.settle_s,
        start_rules(cfg),
    ))
}

/// Everything for `control-node serve --arm ur`: the same viewpoint set and
/// limits, the real arm and camera over ROS 2. Setting `stop` cancels a
/// running move at once.
pub fn ur_service(cfg: &Config, stop: Arc<AtomicBool>) -> anyhow::Result<ArmService> {
    let scene = scene(cfg)?;
    let robot = robot(cfg, &scene).context("cannot set up the arm")?;
    // The driver's and the camera's graph: their own domain where the
    // config gives one, so that the control node is the only bridge between
    // them and the learners.
    let ros = cfg.ur.driver_graph(&cfg.ros2)?;
    if cfg.link.transport == protocol::settings::TransportKind::Ros2 {
        if let Some(why) = cfg.ur.shared_with(&ros, &cfg.ros2.resolve()?) {
            tracing::warn!("{why}");
        }
    }
    let names = robot.limits.names.clone();
    let arm = crate::arm::ur::UrArm::connect(&ros, &cfg.ur, &names, cfg.arm.settle_s, stop)?;
    let k = intrinsics(cfg);
    let camera = crate::arm::ur::UrCamera::connect(
        &ros,
        &cfg.ur,
        k,
        Arc::new(scene.clone()),
        cfg.camera.render,
    )?;
    let viewpoints = viewpoint_set(cfg, &robot, &scene)?;
    tracing::info!(
        scene = %scene.name,
        candidates = viewpoints.candidates.len(),
        evaluation = viewpoints.evaluation.len(),
        "viewpoint set ready (UR backend)"
    );
    Ok(ArmService::new(
        robot,
        Box::new(arm),
        Box::new(camera),
        k,
        scene.name.clone(),
        "ur".into(),
        viewpoints,
        cfg.camera.roi_mask,
        cfg.arm.settle_s,
        start_rules(cfg),
    ))
}

/// When a measured state may start a trajectory: the UR section's staleness
/// and rest thresholds (the simulated arm is always fresh and at rest).
pub fn start_rules(cfg: &Config) -> StartRules {
    StartRules {
        max_state_age_s: cfg.ur.joint_states_max_age_s,
        rest_velocity_rad_s: cfg.ur.settle_velocity_rad_s,
        ..StartRules::default()
    }
}

/// The viewpoint set of `cfg`, refused when too few candidates are left or
/// some damage site is seen by too few of them ([`check_sightlines`](crate::viewpoints::check_sightlines)).
pub fn viewpoint_set(cfg: &Config, robot: &Robot, scene: &Scene) -> anyhow::Result<ViewpointSet> {
    let set = ViewpointSet::build(robot, scene, &cfg.viewpoints)
        .with_context(|| format!("cannot place the evaluation views in scene {}", scene.name))?;
    enough_viewpoints(cfg, &set)?;
    crate::viewpoints::check_sightlines(scene, &intrinsics(cfg), &set, &cfg.viewpoints)
        .with_context(|| {
            format!(
                "scene {} cannot be inspected from these viewpoints",
                scene.name
            )
        })?;
    Ok(set)
}

fn enough_viewpoints(cfg: &Config, viewpoints: &ViewpointSet) -> anyhow::Result<()> {
    if viewpoints.candidates.len() < 2 {
        anyhow::bail!(
            "only {} of {} candidate viewpoints are reachable ({:?}); widen viewpoints.distance_m / elevation_deg / azimuth_deg",
            viewpoints.candidates.len(),
            cfg.viewpoints.count,
            viewpoints.rejected
        );
    }
    Ok(())
}
