//! A peer on the lab LAN with no cell key that tries everything such a peer
//! can: the test double of an attacker for the forged-peer system test.
//!
//! `lan-forger DOMAIN NAMESPACE ADDRESS STOP_FILE` joins ROS 2 domain DOMAIN
//! on the interface with ADDRESS and, until STOP_FILE exists (10 minutes at
//! most):
//!
//! - publishes `sensor_msgs/JointState` of the UR joints at 1 kHz on
//!   `/joint_states`, far from any pose the arm takes (0.1 rad each), and
//!   white images on the camera topic, stamped now;
//! - reads the control node's heartbeat on `NAMESPACE/heartbeat` and, for the
//!   learner it names, publishes forged `Captured` replies (unsigned and with
//!   a wrong tag) under the learner's next request id, and heartbeats of
//!   another instance;
//! - sends `FollowJointTrajectory` goals to ur_robot_driver's action name,
//!   every second, as if the driver were on this domain.
//!
//! At the end it prints one line: `lan-forger sent {json}` with what it sent
//! and how many of its goals any driver answered.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use control_node::driver_msgs::*;
use protocol::ros::{Header, JointState, RosImage, Time, IMAGE_TOPIC, JOINT_STATES_TOPIC};
use protocol::ros2::{
    absolute_name, best_effort, block_on_timeout, join, publisher, reliable, service_topics,
    subscription, ControlResponse, Heartbeat, Ros2Config, ServiceEnd, ServiceSample,
};
use ros2_client::{ActionTypeName, ServiceMapping};
use tests::forge;

const FORGED_Q: f64 = 0.1;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [domain, ns, address, stop_file] = args.as_slice() else {
        anyhow::bail!("usage: lan-forger DOMAIN NAMESPACE ADDRESS STOP_FILE");
    };
    let mut config = Ros2Config::loopback(domain.parse()?, ns.as_str());
    config.only_networks = vec![address.parse()?];
    let stop_file = std::path::PathBuf::from(stop_file);
    let run_for = Duration::from_secs(600);
    // The UR3e's joints, as the driver names them.
    let names: Vec<String> = control_node::kinematics::Chain::ur3e()
        .joints()
        .iter()
        .map(|j| j.name.clone())
        .collect();
    let stop = Arc::new(AtomicBool::new(false));
    let counts: Arc<[AtomicU64; 6]> = Arc::new(Default::default());
    let (states, replies, beats, goals, answered, images) = (0, 1, 2, 3, 4, 5);

    let (context, mut node) = join(&config, "lan_forger")?;
    let joints: ros2_client::Publisher<JointState> = publisher(
        &mut node,
        JOINT_STATES_TOPIC,
        ("sensor_msgs", "JointState"),
        reliable(10),
    )?;
    let image_pub: ros2_client::Publisher<RosImage> = publisher(
        &mut node,
        IMAGE_TOPIC,
        ("sensor_msgs", "Image"),
        best_effort(),
    )?;
    let (_, rr) = service_topics(&context, &config, ServiceEnd::Server)?;
    let reply_pub: ros2_client::Publisher<ServiceSample<ControlResponse>> = node
        .create_publisher(&rr, Some(reliable(8)))
        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let beat_pub: ros2_client::Publisher<Heartbeat> = publisher(
        &mut node,
        &format!("{ns}/heartbeat"),
        ("prefview_interfaces", "Heartbeat"),
        best_effort(),
    )?;
    let heard = subscription::<Heartbeat>(
        &mut node,
        &format!("{ns}/heartbeat"),
        ("prefview_interfaces", "Heartbeat"),
        best_effort(),
    )?;
    let action = node
        .create_action_client::<FollowJointTrajectoryGoal, FollowJointTrajectoryResult, FollowJointTrajectoryFeedback>(
            ServiceMapping::Enhanced,
            &absolute_name("/scaled_joint_trajectory_controller/follow_joint_trajectory")?,
            &ActionTypeName::new(FOLLOW_JOINT_TRAJECTORY.0, FOLLOW_JOINT_TRAJECTORY.1),
            control_node::arm::ur::action_qos(),
        )
        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let spinner = node.spinner().map_err(|e| anyhow::anyhow!("{e:?}"))?;
    std::thread::spawn(move || {
        let _ = futures::executor::block_on(spinner.spin());
    });
    println!("lan-forger running on domain {domain}");

    // Joint states at 1 kHz and an image every 16 ms, stamped now.
    let streams = {
        let (stop, counts, names) = (stop.clone(), counts.clone(), names.clone());
        std::thread::spawn(move || {
            let mut i = 0u64;
            while !stop.load(Ordering::Relaxed) {
                let header = Header {
                    stamp: Time::now(),
                    frame_id: String::new(),
                };
                let _ = joints.publish(JointState {
                    header: header.clone(),
                    name: names.clone(),
                    position: vec![FORGED_Q; 6],
                    velocity: vec![0.0; 6],
                    effort: vec![],
                });
                counts[states].fetch_add(1, Ordering::Relaxed);
                if i.is_multiple_of(16) {
                    let _ = image_pub.publish(RosImage {
                        header,
                        height: 480,
                        width: 640,
                        encoding: "rgb8".into(),
                        is_bigendian: 0,
                        step: 640 * 3,
                        data: vec![255; 640 * 480 * 3],
                    });
                    counts[images].fetch_add(1, Ordering::Relaxed);
                }
                i += 1;
                std::thread::sleep(Duration::from_millis(1));
            }
        })
    };

    let started = Instant::now();
    let mut last_goal = Instant::now() - Duration::from_secs(1);
    let mut genuine: Option<Heartbeat> = None;
    let mut n = 0u32;
    while started.elapsed() < run_for && !stop_file.exists() {
        while let Ok(Some((b, _))) = heard.take() {
            if forge::is_genuine(&b) {
                genuine = Some(b);
            }
        }
        if let Some(b) = &genuine {
            // Replies for the learner's next request, for any viewpoint it may ask.
            for viewpoint_id in 0..24 {
                for forged in forge::captured_replies(b, viewpoint_id, &mut n) {
                    let _ = reply_pub.publish(forged);
                    counts[replies].fetch_add(1, Ordering::Relaxed);
                }
            }
            let _ = beat_pub.publish(forge::other_instance(b));
            counts[beats].fetch_add(1, Ordering::Relaxed);
        }
        if last_goal.elapsed() >= Duration::from_secs(1) {
            last_goal = Instant::now();
            let goal = FollowJointTrajectoryGoal {
                trajectory: RosJointTrajectory {
                    header: Header::default(),
                    joint_names: names.clone(),
                    points: vec![JointTrajectoryPoint {
                        positions: vec![FORGED_Q; 6],
                        velocities: vec![0.0; 6],
                        accelerations: vec![],
                        effort: vec![],
                        time_from_start: RosDuration::from_secs_f64(1.0),
                    }],
                },
                ..Default::default()
            };
            counts[goals].fetch_add(1, Ordering::Relaxed);
            if let Some(Ok(_)) =
                block_on_timeout(action.async_send_goal(goal), Duration::from_millis(200))
            {
                counts[answered].fetch_add(1, Ordering::Relaxed);
            }
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    stop.store(true, Ordering::Relaxed);
    let _ = streams.join();
    let c = |i: usize| counts[i].load(Ordering::Relaxed);
    println!(
        "lan-forger sent {}",
        serde_json::json!({
            "joint_states": c(states), "images": c(images), "replies": c(replies),
            "heartbeats": c(beats), "goals": c(goals), "goals_answered": c(answered),
        })
    );
    Ok(())
}
