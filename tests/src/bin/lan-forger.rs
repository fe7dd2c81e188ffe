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
    subscription, ControlResponse, Heartbeat, Ros2Config, ServiceEnd, ServiceHeader, ServiceSample,
};
use protocol::{CaptureMeta, CapturePurpose, Reply};
use ros2_client::action::ActionClientQosPolicies;
use ros2_client::{ActionTypeName, ServiceMapping};

const FORGED_Q: f64 = 0.1;
const UR_JOINTS: [&str; 6] = [
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
];

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [domain, ns, address, stop_file] = args.as_slice() else {
        anyhow::bail!("usage: lan-forger DOMAIN NAMESPACE ADDRESS STOP_FILE");
    };
    let mut config = Ros2Config::loopback(domain.parse()?, ns.as_str());
    config.only_networks = vec![address.parse()?];
    let stop_file = std::path::PathBuf::from(stop_file);
    let run_for = Duration::from_secs(600);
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
            ActionClientQosPolicies {
                goal_service: reliable(10),
                result_service: reliable(10),
                cancel_service: reliable(10),
                feedback_subscription: best_effort(),
                status_subscription: reliable(1),
            },
        )
        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let spinner = node.spinner().map_err(|e| anyhow::anyhow!("{e:?}"))?;
    std::thread::spawn(move || {
        let _ = futures::executor::block_on(spinner.spin());
    });
    println!("lan-forger running on domain {domain}");

    // Joint states at 1 kHz and an image every 16 ms, stamped now.
    let streams = {
        let (stop, counts) = (stop.clone(), counts.clone());
        std::thread::spawn(move || {
            let mut i = 0u64;
            while !stop.load(Ordering::Relaxed) {
                let header = Header {
                    stamp: Time::now(),
                    frame_id: String::new(),
                };
                let _ = joints.publish(JointState {
                    header: header.clone(),
                    name: UR_JOINTS.iter().map(|s| s.to_string()).collect(),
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
    let forged_meta = CaptureMeta {
        sequence: 9999,
        viewpoint_id: 0,
        purpose: CapturePurpose::Train,
        stamp_ns: 1,
        world_from_camera: geometry::Pose {
            translation: [9.0, 9.0, 9.0],
            rotation_xyzw: [0.0, 0.0, 0.0, 1.0],
        },
        joint_positions: vec![FORGED_Q; 6],
        path_length_m: 0.0,
        move_duration_s: 0.0,
    };
    let tiny = RosImage {
        header: Header::default(),
        height: 2,
        width: 2,
        encoding: "rgb8".into(),
        is_bigendian: 0,
        step: 6,
        data: vec![255; 12],
    };
    while started.elapsed() < run_for && !stop_file.exists() {
        while let Ok(Some((b, _))) = heard.take() {
            if !b.auth.is_empty() && b.node != "forged" {
                genuine = Some(b);
            }
        }
        if let Some(b) = &genuine {
            // Replies for the learner's next request, for any viewpoint it may ask.
            for viewpoint_id in 0..24 {
                let body = postcard::to_allocvec(&Reply::Captured(CaptureMeta {
                    viewpoint_id,
                    ..forged_meta.clone()
                }))?;
                for auth in [vec![], vec![7u8; 32]] {
                    n += 1;
                    let _ = reply_pub.publish(ServiceSample {
                        header: ServiceHeader {
                            guid_second_half: [3; 8],
                            sequence_number_high: 0,
                            sequence_number_low: n,
                        },
                        body: ControlResponse {
                            client_id: b.last_client_id,
                            request_id: b.last_request_id + 1,
                            ok: true,
                            text: "forged".into(),
                            reply: body.clone(),
                            image: tiny.clone(),
                            roi_mask: RosImage {
                                height: 0,
                                width: 0,
                                step: 0,
                                data: vec![],
                                ..tiny.clone()
                            },
                            auth,
                        },
                    });
                    counts[replies].fetch_add(1, Ordering::Relaxed);
                }
            }
            let _ = beat_pub.publish(Heartbeat {
                stamp: Time::now(),
                node: "forged".into(),
                instance_id: b.instance_id ^ 1,
                auth: vec![],
                ..b.clone()
            });
            counts[beats].fetch_add(1, Ordering::Relaxed);
        }
        if last_goal.elapsed() >= Duration::from_secs(1) {
            last_goal = Instant::now();
            let goal = FollowJointTrajectoryGoal {
                trajectory: RosJointTrajectory {
                    header: Header::default(),
                    joint_names: UR_JOINTS.iter().map(|s| s.to_string()).collect(),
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
