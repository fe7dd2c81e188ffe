//! `sim-arm`: a ROS 2 stand-in for ur_robot_driver and realsense2_camera,
//! backed by the simulated UR3e and camera, so `control-node --arm ur` runs
//! end to end without hardware.
//!
//! It speaks exactly the driver's interfaces: the
//! `control_msgs/action/FollowJointTrajectory` action on `ur.controller_action`
//! (goals with foreign joint names or positions outside the UR3e's limits are
//! rejected; a trajectory runs in `arm.sim_time_scale` × real time with
//! feedback), `sensor_msgs/msg/JointState` on `/joint_states` at 100 Hz in the
//! driver's alphabetical joint order, and `sensor_msgs/msg/Image` (rgb8) plus
//! `CameraInfo` on `/camera/camera/color/*` at `--rate` Hz, each stamped with
//! the instant of the joint positions it was rendered at.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Parser;
use control_node::camera::render;
use control_node::config::Config;
use control_node::driver_msgs::*;
use control_node::rig;
use futures::future::{select, Either};
use protocol::app::TomlConfig;
use protocol::ros::now_ns;
use protocol::ros::{
    CameraInfo, Header, JointState, RosImage, Time, CAMERA_FRAME, CAMERA_INFO_TOPIC,
};
use protocol::ros2::{absolute_name, best_effort, join, publisher, reliable};
use ros2_client::action::{ActionServerQosPolicies, AsyncActionServer, GoalEndStatus};
use ros2_client::{ActionTypeName, Publisher};

#[derive(Parser)]
#[command(
    version,
    about = "ROS 2 stand-in for ur_robot_driver + realsense2_camera (simulated UR3e)"
)]
struct Cli {
    /// Control-node TOML config (scene, camera, arm, [ros2], [ur]); defaults when absent.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Camera frame rate, Hz.
    #[arg(long, default_value_t = 30.0)]
    rate: f64,
    /// Fault injection: goal number N (1-based) stops halfway and aborts, as a
    /// protective stop does.
    #[arg(long)]
    abort_goal: Option<u64>,
    /// The error code the aborted goal reports (control_msgs; -4 PATH_TOLERANCE_VIOLATED).
    #[arg(long, default_value_t = error_code::PATH_TOLERANCE_VIOLATED, allow_hyphen_values = true)]
    error_code: i32,
    #[arg(short, long, action = clap::ArgAction::Count)]
    verbose: u8,
}

struct State {
    /// Controller order.
    q: Vec<f64>,
    v: Vec<f64>,
    /// When `q` last changed.
    at_ns: u64,
}

fn main() {
    let cli = Cli::parse();
    protocol::app::init_logging(cli.verbose);
    if let Err(e) = run(cli) {
        eprintln!("error: {e:#}");
        std::process::exit(2);
    }
}

fn run(cli: Cli) -> anyhow::Result<()> {
    let cfg = Config::load(cli.config.as_deref())?;
    if !(cli.rate > 0.0 && cli.rate <= 200.0) {
        anyhow::bail!("--rate must be in (0, 200] Hz (got {})", cli.rate);
    }
    let stop = Arc::new(AtomicBool::new(false));
    let flag = stop.clone();
    ctrlc::set_handler(move || flag.store(true, Ordering::Relaxed))
        .context("cannot install the Ctrl-C handler")?;
    let scene = Arc::new(rig::scene(&cfg)?);
    let robot = rig::robot(&cfg, &scene)?;
    let names = robot.limits.names.clone();
    let limits = robot.limits.clone();
    let k = rig::intrinsics(&cfg);
    let ros = cfg.ros2.resolve()?;
    let ur = cfg.ur.clone();
    let state = Arc::new(Mutex::new(State {
        q: robot.home.clone(),
        v: vec![0.0; names.len()],
        at_ns: now_ns(),
    }));

    let (_context, mut node) = join(&ros, "sim_arm")?;
    // /joint_states at 100 Hz, alphabetical like the driver's joint_state_broadcaster.
    let joints: Publisher<JointState> = publisher(
        &mut node,
        &ur.joint_states_topic,
        ("sensor_msgs", "JointState"),
        reliable(10),
    )?;
    let image: Publisher<RosImage> = publisher(
        &mut node,
        &ur.image_topic,
        ("sensor_msgs", "Image"),
        reliable(2),
    )?;
    let info: Publisher<CameraInfo> = publisher(
        &mut node,
        CAMERA_INFO_TOPIC,
        ("sensor_msgs", "CameraInfo"),
        reliable(2),
    )?;
    let mut threads = vec![];
    {
        let (state, stop, names) = (state.clone(), stop.clone(), names.clone());
        threads.push(std::thread::spawn(move || {
            let order: BTreeMap<String, usize> = names
                .iter()
                .enumerate()
                .map(|(i, n)| (n.clone(), i))
                .collect();
            while !stop.load(Ordering::Relaxed) {
                let (q, v) = {
                    let s = state.lock().unwrap();
                    (s.q.clone(), s.v.clone())
                };
                let msg = JointState {
                    header: Header {
                        stamp: Time::now(),
                        frame_id: String::new(),
                    },
                    name: order.keys().cloned().collect(),
                    position: order.values().map(|&i| q[i]).collect(),
                    velocity: order.values().map(|&i| v[i]).collect(),
                    effort: vec![0.0; q.len()],
                };
                let _ = joints.publish(msg);
                std::thread::sleep(Duration::from_millis(10));
            }
        }));
    }
    {
        let (state, stop, scene) = (state.clone(), stop.clone(), scene.clone());
        let options = cfg.camera.render;
        let period = Duration::from_secs_f64(1.0 / cli.rate);
        threads.push(std::thread::spawn(move || {
            let mut rendered: Option<(Vec<f64>, Vec<u8>, u64)> = None;
            let mut frames = 0u64;
            while !stop.load(Ordering::Relaxed) {
                let t = Instant::now();
                let (q, at) = {
                    let s = state.lock().unwrap();
                    (s.q.clone(), s.at_ns)
                };
                if rendered.as_ref().is_none_or(|r| r.0 != q) {
                    let mut px = vec![0u8; (k.width * k.height * 3) as usize];
                    frames += 1;
                    render(
                        &scene,
                        &k,
                        &robot.camera_pose(&q),
                        &options,
                        frames,
                        &mut px,
                        None,
                    );
                    rendered = Some((q, px, at));
                }
                let (_, px, since) = rendered.as_ref().unwrap();
                // Exposed now, at a pose held since `since`.
                let stamp = Time::from_ns(now_ns().max(*since));
                let header = Header {
                    stamp,
                    frame_id: CAMERA_FRAME.into(),
                };
                let _ = info.publish(CameraInfo::pinhole(&k, header.clone()));
                let _ = image.publish(RosImage {
                    header,
                    height: k.height,
                    width: k.width,
                    encoding: "rgb8".into(),
                    is_bigendian: 0,
                    step: k.width * 3,
                    data: px.clone(),
                });
                if let Some(d) = period.checked_sub(t.elapsed()) {
                    std::thread::sleep(d);
                }
            }
        }));
    }

    let qos = ActionServerQosPolicies {
        goal_service: reliable(10),
        result_service: reliable(10),
        cancel_service: reliable(10),
        feedback_publisher: best_effort(),
        status_publisher: reliable(1),
    };
    let server = AsyncActionServer::new(
        node.create_action_server::<FollowJointTrajectoryGoal, FollowJointTrajectoryResult, FollowJointTrajectoryFeedback>(
            ur.mapping()?,
            &absolute_name(&ur.controller_action)?,
            &ActionTypeName::new(FOLLOW_JOINT_TRAJECTORY.0, FOLLOW_JOINT_TRAJECTORY.1),
            qos,
        )
        .map_err(|e| anyhow::anyhow!("cannot create the action server {}: {e:?}", ur.controller_action))?,
    );
    println!(
        "sim-arm ready: {} , {} , {} (domain {})",
        ur.controller_action, ur.joint_states_topic, ur.image_topic, ros.domain_id
    );
    let time_scale = cfg.arm.sim_time_scale;
    let (abort_goal, abort_code) = (cli.abort_goal, cli.error_code);
    let mut goals = 0u64;
    futures::executor::block_on(async {
        while !stop.load(Ordering::Relaxed) {
            let next = std::pin::pin!(server.receive_new_goal());
            let handle = match select(next, futures_timer::Delay::new(Duration::from_millis(200)))
                .await
            {
                Either::Left((Ok(h), _)) => h,
                Either::Left((Err(e), _)) => {
                    tracing::error!(error = ?e, "a goal does not decode as control_msgs/action/FollowJointTrajectory");
                    continue;
                }
                Either::Right(_) => continue,
            };
            let Some(goal) = server.get_new_goal(handle.clone()) else {
                continue;
            };
            let plan = match check_goal(&goal, &names, &limits) {
                Ok(p) => p,
                Err(why) => {
                    tracing::warn!(%why, "goal rejected");
                    let _ = server.reject_goal(handle).await;
                    continue;
                }
            };
            let Ok(accepted) = server.accept_goal(handle).await else {
                continue;
            };
            let Ok(executing) = server.start_executing_goal(accepted).await else {
                continue;
            };
            goals += 1;
            let aborts = abort_goal == Some(goals);
            let started = Instant::now();
            let full = plan.last().map(|p| p.0).unwrap_or(0.0);
            // An aborted goal stops halfway along its path.
            let total = if aborts { full / 2.0 } else { full };
            loop {
                let t = if time_scale > 0.0 {
                    started.elapsed().as_secs_f64() / time_scale
                } else {
                    total
                };
                let (q, v) = sample(&plan, t.min(total));
                {
                    let mut s = state.lock().unwrap();
                    s.q = q.clone();
                    s.v = if t >= total { vec![0.0; q.len()] } else { v };
                    s.at_ns = now_ns();
                }
                let feedback = FollowJointTrajectoryFeedback {
                    joint_names: names.clone(),
                    actual: JointTrajectoryPoint {
                        positions: q,
                        time_from_start: RosDuration::from_secs_f64(t.min(total)),
                        ..Default::default()
                    },
                    ..Default::default()
                };
                let _ = server.publish_feedback(executing.clone(), feedback).await;
                if t >= total || stop.load(Ordering::Relaxed) {
                    break;
                }
                futures_timer::Delay::new(Duration::from_millis(10)).await;
            }
            let (status, result) = if aborts {
                tracing::warn!(
                    goal = goals,
                    code = abort_code,
                    "fault injected: goal aborted halfway"
                );
                (
                    GoalEndStatus::Aborted,
                    FollowJointTrajectoryResult {
                        error_code: abort_code,
                        error_string: "sim-arm: injected fault (--abort-goal)".into(),
                    },
                )
            } else {
                (
                    GoalEndStatus::Succeeded,
                    FollowJointTrajectoryResult {
                        error_code: error_code::SUCCESSFUL,
                        error_string: String::new(),
                    },
                )
            };
            let send = std::pin::pin!(server.send_result_response(executing, status, result));
            if let Either::Right(_) =
                select(send, futures_timer::Delay::new(Duration::from_secs(10))).await
            {
                tracing::warn!("no one asked for the trajectory result within 10 s");
            }
        }
    });
    for t in threads {
        let _ = t.join();
    }
    println!("sim-arm stopped");
    Ok(())
}

/// (time, positions in controller order) of each point, or why the goal is refused.
fn check_goal(
    goal: &FollowJointTrajectoryGoal,
    names: &[String],
    limits: &control_node::planner::JointLimits,
) -> Result<Vec<(f64, Vec<f64>)>, String> {
    let t = &goal.trajectory;
    let mut index = vec![];
    for n in names {
        match t.joint_names.iter().position(|x| x == n) {
            Some(i) => index.push(i),
            None => {
                return Err(format!(
                    "INVALID_JOINTS: goal lacks joint '{n}' (it names {:?})",
                    t.joint_names
                ))
            }
        }
    }
    if t.joint_names.len() != names.len() {
        return Err(format!("INVALID_JOINTS: goal names {:?}", t.joint_names));
    }
    if t.points.is_empty() {
        return Err("INVALID_GOAL: empty trajectory".into());
    }
    let mut out = vec![];
    let mut last = -1.0;
    for (k, p) in t.points.iter().enumerate() {
        let time = p.time_from_start.as_secs_f64();
        if time <= last && k > 0 {
            return Err(format!(
                "INVALID_GOAL: point {k} is not later than the one before"
            ));
        }
        last = time;
        if p.positions.len() != names.len() {
            return Err(format!(
                "INVALID_GOAL: point {k} has {} positions",
                p.positions.len()
            ));
        }
        let q: Vec<f64> = index.iter().map(|&i| p.positions[i]).collect();
        for (j, x) in q.iter().enumerate() {
            if *x < limits.lower[j] || *x > limits.upper[j] {
                return Err(format!(
                    "INVALID_GOAL: point {k} puts {} at {x:.3} rad, outside [{:.3}, {:.3}]",
                    names[j], limits.lower[j], limits.upper[j]
                ));
            }
        }
        out.push((time, q));
    }
    Ok(out)
}

/// Linear interpolation of the plan at `t`: positions and velocities.
fn sample(plan: &[(f64, Vec<f64>)], t: f64) -> (Vec<f64>, Vec<f64>) {
    let i = plan.partition_point(|p| p.0 <= t);
    if i == 0 {
        return (plan[0].1.clone(), vec![0.0; plan[0].1.len()]);
    }
    if i >= plan.len() {
        let last = &plan[plan.len() - 1].1;
        return (last.clone(), vec![0.0; last.len()]);
    }
    let (a, b) = (&plan[i - 1], &plan[i]);
    let s = (t - a.0) / (b.0 - a.0);
    let q = a.1.iter().zip(&b.1).map(|(x, y)| x + (y - x) * s).collect();
    let v =
        a.1.iter()
            .zip(&b.1)
            .map(|(x, y)| (y - x) / (b.0 - a.0))
            .collect();
    (q, v)
}
