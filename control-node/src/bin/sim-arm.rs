//! `sim-arm`: a ROS 2 stand-in for ur_robot_driver and realsense2_camera,
//! backed by the simulated UR3e and camera, so `control-node --arm ur` runs
//! end to end without hardware.
//!
//! It speaks exactly the driver's interfaces: the
//! `control_msgs/action/FollowJointTrajectory` action on `ur.controller_action`
//! (goals with foreign joint names or positions outside the UR3e's limits are
//! rejected), `sensor_msgs/msg/JointState` on `/joint_states` at 100 Hz in the
//! driver's alphabetical joint order, and `sensor_msgs/msg/Image` (rgb8) plus
//! `CameraInfo` on `/camera/camera/color/*` at `--rate` Hz, each stamped with
//! the instant of the joint positions it was rendered at.
//!
//! A goal is executed as joint_trajectory_controller executes it: sampled at
//! its 500 Hz through the same spline interpolation
//! ([`control_node::interpolation`]: cubic from the held state to the first
//! point, quintic between points with accelerations), in `arm.sim_time_scale`
//! × real time, with feedback. A cancel stops the arm where it is and ends the
//! goal `Canceled`. After every goal it prints one line
//! `sim-arm executed {json}` with the goal number, how it ended, and the peak
//! velocity and acceleration of each joint computed from the executed
//! positions by finite differences, so tests can assert on what the driver did.

// Joint-indexed loops read as the maths does.
#![allow(clippy::needless_range_loop)]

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
use control_node::interpolation::{sample, Waypoint};
use control_node::planner::CONTROLLER_DT;
use control_node::rig;
use futures::future::{select, Either};
use futures::FutureExt;
use protocol::ros::now_ns;
use protocol::ros::{
    CameraInfo, Header, JointState, RosImage, Time, CAMERA_FRAME, CAMERA_INFO_TOPIC,
};
use protocol::ros2::{absolute_name, best_effort, join, publisher, reliable};
use ros2_client::action::{ActionServerQosPolicies, AsyncActionServer, GoalEndStatus};
use ros2_client::{ActionTypeName, Publisher};
use startup::TomlConfig;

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
    /// Fault injection: goal number N stops making progress halfway and never
    /// finishes by itself (a hung controller, or the speed slider at 0).
    #[arg(long)]
    stall_goal: Option<u64>,
    /// Fault injection: /joint_states falls silent a second after goal N has
    /// ended (the driver died while the arm was idle).
    #[arg(long)]
    silence_joints_after: Option<u64>,
    /// Fault injection: once goal N has ended (so from its capture on), images
    /// declare a row step whose product with the height overflows 32 bits.
    #[arg(long)]
    bad_image_after: Option<u64>,
    /// Fault injection: a gripper's JointState (one foreign joint) is published
    /// on the joint-states topic too.
    #[arg(long)]
    gripper_joint_states: bool,
    #[arg(short, long, action = clap::ArgAction::Count)]
    verbose: u8,
}

struct State {
    /// Controller order.
    q: Vec<f64>,
    v: Vec<f64>,
    /// When `q` last changed.
    at_ns: u64,
    /// Goals ended so far (for the fault injections that start after goal N), and when the last ended.
    goals_ended: u64,
    ended_at: Instant,
}

fn main() {
    let cli = Cli::parse();
    startup::init_logging(cli.verbose);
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
    // The driver's graph, as the control node's UR backend joins it.
    let ros = cfg.ur.driver_graph(&cfg.ros2)?;
    let ur = cfg.ur.clone();
    let state = Arc::new(Mutex::new(State {
        q: robot.home.clone(),
        v: vec![0.0; names.len()],
        at_ns: now_ns(),
        goals_ended: 0,
        ended_at: Instant::now(),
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
        let (silence_after, gripper) = (cli.silence_joints_after, cli.gripper_joint_states);
        threads.push(std::thread::spawn(move || {
            let order: BTreeMap<String, usize> = names
                .iter()
                .enumerate()
                .map(|(i, n)| (n.clone(), i))
                .collect();
            let mut silenced = false;
            while !stop.load(Ordering::Relaxed) {
                let (q, v, ended, since) = {
                    let s = state.lock().unwrap();
                    (s.q.clone(), s.v.clone(), s.goals_ended, s.ended_at)
                };
                if gripper {
                    let _ = joints.publish(JointState {
                        header: Header {
                            stamp: Time::now(),
                            frame_id: String::new(),
                        },
                        name: vec!["robotiq_85_left_knuckle_joint".into()],
                        position: vec![0.1],
                        velocity: vec![0.0],
                        effort: vec![0.0],
                    });
                }
                // A second after the goal ended (its settle and capture still see
                // the driver), and from then on for good: the driver died.
                if silenced
                    || (silence_after.is_some_and(|n| ended >= n)
                        && since.elapsed() > Duration::from_secs(1))
                {
                    if !silenced {
                        println!(
                            "sim-arm fault injected: joint states silenced after goal {ended}"
                        );
                        silenced = true;
                    }
                    std::thread::sleep(Duration::from_millis(10));
                    continue;
                }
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
        let bad_after = cli.bad_image_after;
        let period = Duration::from_secs_f64(1.0 / cli.rate);
        threads.push(std::thread::spawn(move || {
            let mut rendered: Option<(Vec<f64>, Vec<u8>, u64)> = None;
            let mut frames = 0u64;
            while !stop.load(Ordering::Relaxed) {
                let t = Instant::now();
                let (q, at, ended) = {
                    let s = state.lock().unwrap();
                    (s.q.clone(), s.at_ns, s.goals_ended)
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
                let bad = bad_after.is_some_and(|n| ended >= n);
                // A bad image: step · height wraps to a few bytes in 32 bits.
                let (step, data) = if bad {
                    (
                        (u32::MAX / k.height.max(1)) + 1,
                        vec![0; (k.width * 3) as usize],
                    )
                } else {
                    (k.width * 3, px.clone())
                };
                let _ = image.publish(RosImage {
                    header,
                    height: k.height,
                    width: k.width,
                    encoding: "rgb8".into(),
                    is_bigendian: 0,
                    step,
                    data,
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
    let faults = Faults {
        abort_goal: cli.abort_goal,
        abort_code: cli.error_code,
        stall_goal: cli.stall_goal,
    };
    let mut goals = 0u64;
    futures::executor::block_on(async {
        while !stop.load(Ordering::Relaxed) {
            let next = std::pin::pin!(server.receive_new_goal());
            let cancel = std::pin::pin!(server.receive_cancel_request());
            let idle = futures_timer::Delay::new(Duration::from_millis(200));
            let handle = match select(next, select(cancel, idle)).await {
                Either::Left((Ok(h), _)) => h,
                Either::Left((Err(e), _)) => {
                    tracing::error!(error = ?e, "a goal does not decode as control_msgs/action/FollowJointTrajectory");
                    continue;
                }
                Either::Right((Either::Left((Ok(c), _)), _)) => {
                    // Nothing runs: nothing to cancel.
                    let _ = server
                        .respond_to_cancel_requests(&c, std::iter::empty())
                        .await;
                    println!("sim-arm cancel request while idle: nothing to cancel");
                    continue;
                }
                Either::Right(_) => continue,
            };
            let Some(goal) = server.get_new_goal(handle.clone()) else {
                continue;
            };
            let points = match check_goal(&goal, &names, &limits) {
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
            println!("sim-arm goal {goals} accepted ({} points)", points.len());
            let before = {
                let s = state.lock().unwrap();
                // The controller holds positions and velocities; the UR has no acceleration state.
                Waypoint {
                    time_s: 0.0,
                    positions: s.q.clone(),
                    velocities: s.v.clone(),
                    accelerations: vec![],
                }
            };
            let run = execute(
                &server, &executing, &state, &names, &before, &points, time_scale, &faults, goals,
                &stop,
            )
            .await;
            let (status, result) = match run.ended {
                Ended::Succeeded => (
                    GoalEndStatus::Succeeded,
                    FollowJointTrajectoryResult {
                        error_code: error_code::SUCCESSFUL,
                        error_string: String::new(),
                    },
                ),
                Ended::Aborted => {
                    tracing::warn!(
                        goal = goals,
                        code = faults.abort_code,
                        "fault injected: goal aborted halfway"
                    );
                    (
                        GoalEndStatus::Aborted,
                        FollowJointTrajectoryResult {
                            error_code: faults.abort_code,
                            error_string: "sim-arm: injected fault (--abort-goal)".into(),
                        },
                    )
                }
                Ended::Canceled => (
                    GoalEndStatus::Canceled,
                    FollowJointTrajectoryResult {
                        error_code: error_code::SUCCESSFUL,
                        error_string: "canceled".into(),
                    },
                ),
            };
            {
                let mut s = state.lock().unwrap();
                s.goals_ended = goals;
                s.ended_at = Instant::now();
            }
            println!("sim-arm executed {}", run.report(goals, &names));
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

/// Fault injections of one run.
struct Faults {
    abort_goal: Option<u64>,
    abort_code: i32,
    stall_goal: Option<u64>,
}

/// How a goal ended.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Ended {
    Succeeded,
    Aborted,
    Canceled,
}

/// What one goal did, from the executed 2 ms samples.
struct Run {
    ended: Ended,
    /// Per joint: peak |velocity| and |acceleration| by finite differences.
    peak_velocity: Vec<f64>,
    peak_acceleration: Vec<f64>,
    samples: usize,
}

impl Run {
    fn report(&self, goal: u64, names: &[String]) -> String {
        serde_json::json!({
            "goal": goal,
            "ended": format!("{:?}", self.ended).to_lowercase(),
            "joints": names,
            "peak_velocity_rad_s": self.peak_velocity,
            "peak_acceleration_rad_s2": self.peak_acceleration,
            "samples": self.samples,
        })
        .to_string()
    }
}

/// Executes `points` from `before` at the controller's 2 ms, in `time_scale`
/// × real time (0: as fast as it computes), publishing state and feedback,
/// until the end, an injected fault, or a cancel.
#[allow(clippy::too_many_arguments)]
async fn execute(
    server: &AsyncActionServer<
        FollowJointTrajectoryGoal,
        FollowJointTrajectoryResult,
        FollowJointTrajectoryFeedback,
    >,
    executing: &ros2_client::action::ExecutingGoalHandle<FollowJointTrajectoryGoal>,
    state: &Mutex<State>,
    names: &[String],
    before: &Waypoint,
    points: &[Waypoint],
    time_scale: f64,
    faults: &Faults,
    goal: u64,
    stop: &AtomicBool,
) -> Run {
    let n = names.len();
    let full = points.last().map(|p| p.time_s).unwrap_or(0.0);
    let aborts = faults.abort_goal == Some(goal);
    let stalls = faults.stall_goal == Some(goal);
    // An aborted or stalled goal stops halfway along its path.
    let total = if aborts || stalls { full / 2.0 } else { full };
    let dt = CONTROLLER_DT;
    let steps = (total / dt).ceil() as usize;
    let started = Instant::now();
    let mut run = Run {
        ended: if aborts {
            Ended::Aborted
        } else {
            Ended::Succeeded
        },
        peak_velocity: vec![0.0; n],
        peak_acceleration: vec![0.0; n],
        samples: 0,
    };
    // The held position twice before the start: a jump at the first sample shows.
    let mut last = [before.positions.clone(), before.positions.clone()];
    let mut k = 0usize;
    loop {
        let t = (k as f64 * dt).min(total);
        let c = sample(before, points, t);
        for i in 0..n {
            let v = (c.positions[i] - last[1][i]) / dt;
            let a = (c.positions[i] - 2.0 * last[1][i] + last[0][i]) / (dt * dt);
            run.peak_velocity[i] = run.peak_velocity[i].max(v.abs());
            run.peak_acceleration[i] = run.peak_acceleration[i].max(a.abs());
        }
        last = [last[1].clone(), c.positions.clone()];
        run.samples += 1;
        let done = k >= steps;
        {
            let mut s = state.lock().unwrap();
            s.q = c.positions.clone();
            s.v = if done {
                vec![0.0; n]
            } else {
                c.velocities.clone()
            };
            s.at_ns = now_ns();
        }
        if k.is_multiple_of(5) || done {
            let feedback = FollowJointTrajectoryFeedback {
                joint_names: names.to_vec(),
                desired: JointTrajectoryPoint {
                    positions: c.positions.clone(),
                    velocities: c.velocities.clone(),
                    accelerations: c.accelerations.clone(),
                    time_from_start: RosDuration::from_secs_f64(t),
                    ..Default::default()
                },
                actual: JointTrajectoryPoint {
                    positions: c.positions.clone(),
                    velocities: c.velocities.clone(),
                    time_from_start: RosDuration::from_secs_f64(t),
                    ..Default::default()
                },
                ..Default::default()
            };
            let _ = server.publish_feedback(executing.clone(), feedback).await;
        }
        // A cancel stops the arm where it is, as the controller's hold does.
        if let Some(Ok(cancel)) = server.receive_cancel_request().now_or_never() {
            let id = executing.goal_id();
            let ours = cancel.contains_goal(&id);
            let _ = server
                .respond_to_cancel_requests(&cancel, cancel.goals().filter(|g| *g == id))
                .await;
            if ours {
                let mut s = state.lock().unwrap();
                s.v = vec![0.0; n];
                s.at_ns = now_ns();
                println!("sim-arm goal {goal} canceled at {t:.3} s");
                run.ended = Ended::Canceled;
                return run;
            }
        }
        if stop.load(Ordering::Relaxed) {
            return run;
        }
        if done {
            if !stalls {
                return run;
            }
            // Stalled: hold still, never finish, until cancelled.
            {
                let mut s = state.lock().unwrap();
                s.v = vec![0.0; n];
            }
            futures_timer::Delay::new(Duration::from_millis(10)).await;
            continue;
        }
        k += 1;
        if time_scale > 0.0 {
            let due = started + Duration::from_secs_f64(k as f64 * dt * time_scale);
            // Sleep only when ahead by more than a millisecond: 500 timers a second would cost more than the step.
            if let Some(wait) = due.checked_duration_since(Instant::now()) {
                if wait > Duration::from_millis(1) {
                    futures_timer::Delay::new(wait).await;
                }
            }
        }
    }
}

/// The goal's points in controller order, or why the goal is refused.
fn check_goal(
    goal: &FollowJointTrajectoryGoal,
    names: &[String],
    limits: &control_node::planner::JointLimits,
) -> Result<Vec<Waypoint>, String> {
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
    let reorder = |v: &[f64], what: &str, k: usize| -> Result<Vec<f64>, String> {
        match v.len() {
            0 => Ok(vec![]),
            l if l == names.len() => Ok(index.iter().map(|&i| v[i]).collect()),
            l => Err(format!("INVALID_GOAL: point {k} has {l} {what}")),
        }
    };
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
            if !(*x >= limits.lower[j] && *x <= limits.upper[j]) {
                return Err(format!(
                    "INVALID_GOAL: point {k} puts {} at {x:.3} rad, outside [{:.3}, {:.3}]",
                    names[j], limits.lower[j], limits.upper[j]
                ));
            }
        }
        out.push(Waypoint {
            time_s: time,
            positions: q,
            velocities: reorder(&p.velocities, "velocities", k)?,
            accelerations: reorder(&p.accelerations, "accelerations", k)?,
        });
    }
    Ok(out)
}
