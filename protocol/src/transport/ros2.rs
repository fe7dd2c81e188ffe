//! The two-host transport: ROS 2 over DDS with ros2-client (pure Rust, no ROS
//! installation needed on either host).
//!
//! On the ROS graph, under the configured namespace (default `/prefview`):
//!
//! - service `<ns>/control` of type `prefview_interfaces/srv/Control`: one
//!   request, one response; a capture's response carries the colour image and
//!   the ROI mask as `sensor_msgs/msg/Image`. Request and response QoS:
//!   reliable, volatile, keep-last 8, so nothing is silently dropped. The
//!   service is written as its two DDS topics (`rq<ns>/controlRequest`,
//!   `rr<ns>/controlReply`) in rmw_cyclonedds' mapping (a 16-byte header of
//!   client GUID half and sequence number before the message), not through
//!   ros2-client's `Server`: RustDDS 0.15 mis-sizes a fragmented sample that
//!   carries inline QoS (the related-sample identity a service reply has), so
//!   every reply over 64 KB was lost. Plain samples fragment correctly.
//! - topic `<ns>/heartbeat` (`prefview_interfaces/msg/Heartbeat`, best effort,
//!   keep-last 1): the control node's pulse every [`Ros2Config::heartbeat_period`].
//!   A learner that hears none for [`Ros2Config::peer_timeout`] reports
//!   [`ControlError::PeerGone`] — within about a second instead of after DDS's
//!   participant lease. The heartbeat also says which request the control
//!   node received last, so a request written before discovery matched the
//!   two ends is sent again (the control node drops the duplicate).
//! - with a cell key ([`crate::auth`]) requests, replies and heartbeats are
//!   signed (`auth` fields); a learner drops, counts and logs a reply or a
//!   heartbeat that does not verify, so a forged one ends nothing.
//! - after each capture: `<ns>/camera_pose` (`geometry_msgs/msg/PoseStamped`)
//!   and, when [`Ros2Config::publish_sensor_topics`] is on (the simulated arm,
//!   where no driver publishes them), `/tf`, `/joint_states`,
//!   `/camera/camera/color/{image_raw,camera_info,roi_mask}`.
//!
//! The interface definitions ship as a colcon package in
//! `deploy/ros2/prefview_interfaces`, for `ros2 service list`, `ros2 topic echo
//! /prefview/heartbeat` and `ros2 interface show` on the lab's machines (not
//! exercised here: no ROS installation).
//!
//! Large replies are paced by a token bucket ([`Ros2Config::max_bytes_per_s`]):
//! unpaced bursts of megabyte samples overrun the receiver's socket buffer
//! (clamped by the kernel's `rmem_max`) and stall reliable delivery.

use std::net::IpAddr;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use futures::future::{select, Either};
use ros2_client::{
    qos::{Durability, History, WhenFull},
    Context, MessageTypeName, Name, Node, NodeName, NodeOptions, Publisher, QosProfile,
    Subscription,
};
use serde::{Deserialize, Serialize};

use crate::auth::{CellKeys, FieldDigest, ReplayWindow, RequestFields, Seen, DIGEST_BYTES};
use crate::image::Encoding;
use crate::ros::{
    CameraInfo, Header, JointState, PoseStamped, RosImage, RosPose, TfMessage, Time, CAMERA_FRAME,
    CAMERA_INFO_TOPIC, IMAGE_TOPIC, JOINT_STATES_TOPIC, ROI_MASK_TOPIC, TF_TOPIC, WORLD_FRAME,
};
use crate::transport::memory::VecFrame;
use crate::transport::{decode, encode, ReplyFn};
use crate::{
    CameraIntrinsics, ClientTransport, ControlError, Image, ImageLayout, Incoming, MoveAndCapture,
    Reply, Request, Response, ServerTransport,
};

/// The ROS 2 package of the interfaces below (`deploy/ros2/prefview_interfaces`).
pub const INTERFACE_PACKAGE: &str = "prefview_interfaces";
/// Highest domain id ROS 2 allows on Linux (ports stay below 65535).
pub const MAX_DOMAIN_ID: u16 = 232;

/// How a node joins the ROS 2 graph and how the link behaves.
#[derive(Debug, Clone, PartialEq)]
pub struct Ros2Config {
    /// DDS domain; [`domain_from_env`] gives the `ROS_DOMAIN_ID` one.
    pub domain_id: u16,
    /// Namespace of the service and topics, e.g. `/prefview` or `/lab1/prefview`.
    pub namespace: String,
    /// Interfaces (by address) that discovery and multicast use; empty: all.
    /// The lab sets the arm LAN's address so nothing goes out on other networks.
    pub only_networks: Vec<IpAddr>,
    /// The control node's pulse.
    pub heartbeat_period: Duration,
    /// A learner that hears no pulse for this long reports the control node gone.
    pub peer_timeout: Duration,
    /// Sustained rate of large replies, bytes per second (token bucket).
    pub max_bytes_per_s: f64,
    /// Bytes that may go out at once before pacing starts.
    pub burst_bytes: f64,
    /// Socket receive buffer requested from the kernel (clamped by `net.core.rmem_max`).
    pub socket_buffer_bytes: usize,
    /// Also publish `/tf`, `/joint_states` and the camera topics after each
    /// capture (on for the simulated arm; off where ur_robot_driver and
    /// realsense2_camera publish them).
    pub publish_sensor_topics: bool,
    /// The cell's key file ([`crate::auth`]): the learner signs its requests
    /// with it and the control node serves only requests signed with it;
    /// the control node signs its replies and heartbeats with it, and the
    /// learner takes only those that verify.
    /// `None`: nothing is authenticated (anyone on the domain may send requests).
    pub key_file: Option<std::path::PathBuf>,
}

impl Ros2Config {
    /// Defaults in `namespace` on `domain_id`: 100 ms pulse, 1 s peer timeout,
    /// 80 MB/s sustained with 8 MB bursts, 8 MiB socket buffers.
    pub fn new(domain_id: u16, namespace: impl Into<String>) -> Self {
        Self {
            domain_id,
            namespace: namespace.into(),
            only_networks: vec![],
            heartbeat_period: Duration::from_millis(100),
            peer_timeout: Duration::from_secs(1),
            max_bytes_per_s: 80e6,
            burst_bytes: 8e6,
            socket_buffer_bytes: 8 << 20,
            publish_sensor_topics: false,
            key_file: None,
        }
    }

    /// Loopback only: for tests and for both nodes on one host.
    pub fn loopback(domain_id: u16, namespace: impl Into<String>) -> Self {
        Self {
            only_networks: vec![IpAddr::from([127, 0, 0, 1])],
            ..Self::new(domain_id, namespace)
        }
    }

    fn check(&self) -> Result<(), ControlError> {
        if self.domain_id > MAX_DOMAIN_ID {
            return Err(ControlError::transport(format!(
                "ROS 2 domain id {} is out of range: use 0..={MAX_DOMAIN_ID}",
                self.domain_id
            )));
        }
        if !self.namespace.starts_with('/')
            || self.namespace.ends_with('/') && self.namespace.len() > 1
        {
            return Err(ControlError::transport(format!(
                "ROS 2 namespace '{}' must start with '/' and not end with one, e.g. '/prefview'",
                self.namespace
            )));
        }
        if self.peer_timeout <= self.heartbeat_period * 2 {
            return Err(ControlError::transport(format!(
                "peer timeout {:?} must exceed two heartbeat periods ({:?})",
                self.peer_timeout, self.heartbeat_period
            )));
        }
        if !(self.max_bytes_per_s > 0.0 && self.burst_bytes > 0.0) {
            return Err(ControlError::transport(
                "max_bytes_per_s and burst_bytes must be positive",
            ));
        }
        Ok(())
    }

    fn topic(&self, name: &str) -> String {
        if self.namespace == "/" {
            format!("/{name}")
        } else {
            format!("{}/{name}", self.namespace)
        }
    }
}

/// The cell's keys named by `ros2.key_file`, checked now (at start).
fn load_keys(config: &Ros2Config) -> Result<Option<Arc<CellKeys>>, ControlError> {
    config
        .key_file
        .as_deref()
        .map(|p| {
            CellKeys::load(p)
                .map(Arc::new)
                .map_err(|e| ControlError::transport(e.to_string()))
        })
        .transpose()
}

/// The domain named by `ROS_DOMAIN_ID` (0 when unset or empty), as every ROS 2 node reads it.
pub fn domain_from_env() -> Result<u16, ControlError> {
    parse_domain(std::env::var("ROS_DOMAIN_ID").ok().as_deref())
}

fn parse_domain(value: Option<&str>) -> Result<u16, ControlError> {
    match value.map(str::trim) {
        None | Some("") => Ok(0),
        Some(v) => v
            .parse::<u16>()
            .ok()
            .filter(|d| *d <= MAX_DOMAIN_ID)
            .ok_or_else(|| {
                ControlError::transport(format!(
                    "ROS_DOMAIN_ID='{v}' is not a ROS 2 domain id: set it to a number in 0..={MAX_DOMAIN_ID} or unset it"
                ))
            }),
    }
}

// ---------------------------------------------------------------------------
// The interfaces (their .msg/.srv text is in deploy/ros2/prefview_interfaces)

/// `prefview_interfaces/srv/Control` request.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ControlRequest {
    /// Random id of the learner that asks.
    pub client_id: u64,
    /// The learner's number for this request (a resend keeps it).
    pub request_id: u64,
    /// `describe`, `move_and_capture`, `hold`, `home`, `ping` or `release`.
    pub request: String,
    /// The viewpoint of a `move_and_capture`.
    pub viewpoint_id: u32,
    /// How long the learner waits for a `move_and_capture`, ms (0: no limit).
    pub timeout_ms: u32,
    /// HMAC-SHA256 of the fields above and the control node's instance id
    /// under the cell's key ([`crate::auth`]); empty when the learner has no key.
    #[serde(with = "serde_bytes")]
    pub auth: Vec<u8>,
}
impl ros2_client::Message for ControlRequest {}

impl ControlRequest {
    /// The fields a tag covers.
    pub fn fields(&self) -> RequestFields<'_> {
        RequestFields {
            client_id: self.client_id,
            request_id: self.request_id,
            request: &self.request,
            viewpoint_id: self.viewpoint_id,
            timeout_ms: self.timeout_ms,
        }
    }
}

/// `prefview_interfaces/srv/Control` response.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ControlResponse {
    /// Echo of the request's ids.
    pub client_id: u64,
    /// Echo of the request's ids.
    pub request_id: u64,
    /// False when the control node refused (`reply` then holds the error).
    pub ok: bool,
    /// For people and `ros2 service call`: what happened, in words.
    pub text: String,
    /// The reply (ok) or the error (not ok), postcard-encoded.
    #[serde(with = "serde_bytes")]
    pub reply: Vec<u8>,
    /// The colour image of a capture (0×0 otherwise).
    pub image: RosImage,
    /// The ROI mask of a capture (0×0 when none).
    pub roi_mask: RosImage,
    /// HMAC-SHA256 of the control node's instance id, the tag of the request
    /// answered and [`ControlResponse::digest`] under the key that verified
    /// the request ([`CellKeys::sign_reply`]); empty without a key.
    #[serde(with = "serde_bytes")]
    pub auth: Vec<u8>,
}
impl ros2_client::Message for ControlResponse {}

impl ControlResponse {
    /// SHA-256 of every field but `auth`, pixels included: what the reply's tag covers.
    pub fn digest(&self) -> [u8; DIGEST_BYTES] {
        let d = FieldDigest::default()
            .u64(self.client_id)
            .u64(self.request_id)
            .u8(self.ok as u8)
            .str(&self.text)
            .bytes(&self.reply);
        image_digest(image_digest(d, &self.image), &self.roi_mask).finish()
    }
}

fn image_digest(d: FieldDigest, m: &RosImage) -> FieldDigest {
    d.i32(m.header.stamp.sec)
        .u32(m.header.stamp.nanosec)
        .str(&m.header.frame_id)
        .u32(m.height)
        .u32(m.width)
        .str(&m.encoding)
        .u8(m.is_bigendian)
        .u32(m.step)
        .bytes(&m.data)
}

/// `prefview_interfaces/msg/Heartbeat`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Heartbeat {
    pub stamp: Time,
    /// Node name.
    pub node: String,
    /// Random per start: a change means the control node restarted.
    pub instance_id: u64,
    /// Period of this pulse.
    pub period_ms: u32,
    /// Client and request ids of the request received last.
    pub last_client_id: u64,
    pub last_request_id: u64,
    /// Requests received since start.
    pub requests_received: u64,
    /// One HMAC-SHA256 tag per key of the control node, of its instance id
    /// and [`Heartbeat::digest`] ([`CellKeys::sign_beat`]); empty without a key.
    #[serde(with = "serde_bytes")]
    pub auth: Vec<u8>,
}
impl ros2_client::Message for Heartbeat {}

impl Heartbeat {
    /// SHA-256 of every field but `auth`: what the heartbeat's tags cover.
    pub fn digest(&self) -> [u8; DIGEST_BYTES] {
        FieldDigest::default()
            .i32(self.stamp.sec)
            .u32(self.stamp.nanosec)
            .str(&self.node)
            .u64(self.instance_id)
            .u32(self.period_ms)
            .u64(self.last_client_id)
            .u64(self.last_request_id)
            .u64(self.requests_received)
            .finish()
    }
}

/// The header rmw_cyclonedds puts before a service request or reply: the
/// second half of the client's request-writer GUID and the request's sequence number.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ServiceHeader {
    pub guid_second_half: [u8; 8],
    pub sequence_number_high: i32,
    pub sequence_number_low: u32,
}

/// A service sample on the wire: header, then the message.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ServiceSample<T> {
    pub header: ServiceHeader,
    pub body: T,
}
impl<T: Serialize + serde::de::DeserializeOwned> ros2_client::Message for ServiceSample<T> {}

impl ros2_client::Message for RosImage {}
impl ros2_client::Message for CameraInfo {}
impl ros2_client::Message for JointState {}
impl ros2_client::Message for PoseStamped {}
impl ros2_client::Message for TfMessage {}

fn empty_image() -> RosImage {
    RosImage {
        header: Header::default(),
        height: 0,
        width: 0,
        encoding: String::new(),
        is_bigendian: 0,
        step: 0,
        data: vec![],
    }
}

fn image_from_ros(m: RosImage, what: &str) -> Result<Option<Image>, ControlError> {
    if m.height == 0 && m.width == 0 && m.data.is_empty() {
        return Ok(None);
    }
    let encoding = match m.encoding.as_str() {
        "rgb8" => Encoding::Rgb8,
        "mono8" => Encoding::Mono8,
        other => {
            return Err(ControlError::malformed(format!(
                "{what} has encoding '{other}'; this learner reads rgb8 and mono8"
            )))
        }
    };
    if m.is_bigendian != 0 && encoding.bytes_per_pixel() > 1 {
        return Err(ControlError::malformed(format!("{what} is big-endian")));
    }
    let layout = ImageLayout {
        width: m.width,
        height: m.height,
        step: m.step,
        encoding,
    };
    Image::new(layout, m.data)
        .map(Some)
        .map_err(|e| ControlError::malformed(format!("{what}: {e}")))
}

fn request_to_ros(client_id: u64, request_id: u64, r: &Request) -> ControlRequest {
    ControlRequest {
        client_id,
        request_id,
        request: r.name().to_string(),
        viewpoint_id: match r {
            Request::MoveAndCapture(m) => m.viewpoint_id,
            _ => 0,
        },
        timeout_ms: match r {
            Request::MoveAndCapture(m) => m.timeout_ms,
            _ => 0,
        },
        auth: vec![],
    }
}

/// What the control node makes of a decoded `Control` request.
pub fn request_from_ros(r: &ControlRequest) -> Result<Request, ControlError> {
    Ok(match r.request.as_str() {
        "describe" => Request::Describe,
        "move_and_capture" => Request::MoveAndCapture(MoveAndCapture {
            viewpoint_id: r.viewpoint_id,
            timeout_ms: r.timeout_ms,
        }),
        "hold" => Request::Hold,
        "home" => Request::Home,
        "ping" => Request::Ping,
        "release" => Request::Release,
        other => {
            return Err(ControlError::malformed(format!(
                "unknown request '{other}': use describe, move_and_capture, hold, home, ping or release"
            )))
        }
    })
}

/// Reliable (waits up to 2 s when the send window is full), volatile, keep-last `depth`.
pub fn reliable(depth: usize) -> QosProfile {
    QosProfile::publisher_default()
        .reliability_reliable(WhenFull::Wait(Duration::from_secs(2)))
        .durability(Durability::Volatile)
        .history(History::KeepLast { depth })
}

/// Best effort, volatile, keep-last 1: sensor streams and the heartbeat.
pub fn best_effort() -> QosProfile {
    QosProfile::subscription_default()
        .reliability_best_effort()
        .durability(Durability::Volatile)
        .history(History::KeepLast { depth: 1 })
}

fn ros_err<E: std::fmt::Debug>(what: String) -> impl FnOnce(E) -> ControlError {
    move |e| ControlError::transport(format!("{what}: {e:?}"))
}

/// A participant on the configured domain and networks, and a node named
/// `name` in the configured namespace on it (no rosout, no parameter services).
pub fn join(config: &Ros2Config, name: &str) -> Result<(Context, Node), ControlError> {
    config.check()?;
    let mut builder = rustdds::DomainParticipantBuilder::new(config.domain_id)
        .socket_receive_buffer_size(config.socket_buffer_bytes)
        .socket_send_buffer_size(config.socket_buffer_bytes);
    if !config.only_networks.is_empty() {
        builder = builder.with_only_networks(config.only_networks.clone());
    }
    let participant = builder.build().map_err(ros_err(format!(
        "cannot join ROS 2 domain {} (DDS participant)",
        config.domain_id
    )))?;
    let context = Context::from_domain_participant(participant)
        .map_err(ros_err("cannot create the ROS 2 context".into()))?;
    let node_name = NodeName::new(&config.namespace, name).map_err(|e| {
        ControlError::transport(format!(
            "'{}' is not a ROS 2 namespace: {e:?}",
            config.namespace
        ))
    })?;
    let node = context
        .new_node(
            node_name,
            NodeOptions::new()
                .enable_rosout(false)
                .start_parameter_services(false),
        )
        .map_err(ros_err(format!("cannot create ROS 2 node '{name}'")))?;
    Ok((context, node))
}

fn name(config: &Ros2Config, base: &str) -> Result<Name, ControlError> {
    Name::new(&config.namespace, base).map_err(|e| {
        ControlError::transport(format!(
            "'{}/{base}' is not a ROS 2 name: {e:?}",
            config.namespace
        ))
    })
}

/// A ROS name from an absolute path like `/a/b/c`.
pub fn absolute_name(path: &str) -> Result<Name, ControlError> {
    let (ns, base) = path
        .rsplit_once('/')
        .filter(|_| path.starts_with('/'))
        .ok_or_else(|| ControlError::transport(format!("'{path}' is not an absolute ROS name")))?;
    Name::new(if ns.is_empty() { "/" } else { ns }, base)
        .map_err(|e| ControlError::transport(format!("'{path}' is not a ROS name: {e:?}")))
}

/// A publisher of `ty` (package, type) on the absolute `topic`.
pub fn publisher<M: Serialize>(
    node: &mut Node,
    topic: &str,
    ty: (&str, &str),
    qos: QosProfile,
) -> Result<Publisher<M>, ControlError> {
    let t = node
        .create_topic(
            &absolute_name(topic)?,
            MessageTypeName::new(ty.0, ty.1),
            &qos,
        )
        .map_err(ros_err(format!("cannot create topic {topic}")))?;
    node.create_publisher(&t, Some(qos))
        .map_err(ros_err(format!("cannot publish {topic}")))
}

/// A subscription to `ty` (package, type) on the absolute `topic`.
pub fn subscription<M: 'static>(
    node: &mut Node,
    topic: &str,
    ty: (&str, &str),
    qos: QosProfile,
) -> Result<Subscription<M>, ControlError> {
    let t = node
        .create_topic(
            &absolute_name(topic)?,
            MessageTypeName::new(ty.0, ty.1),
            &qos,
        )
        .map_err(ros_err(format!("cannot create topic {topic}")))?;
    node.create_subscription(&t, Some(qos))
        .map_err(ros_err(format!("cannot subscribe to {topic}")))
}

/// Runs a future on this thread; `None` when `timeout` passes first.
pub fn block_on_timeout<F: std::future::Future>(f: F, timeout: Duration) -> Option<F::Output> {
    futures::executor::block_on(async {
        let f = std::pin::pin!(f);
        match select(f, futures_timer::Delay::new(timeout)).await {
            Either::Left((v, _)) => Some(v),
            Either::Right(_) => None,
        }
    })
}

/// Which end of the control service a process is: the learner writes
/// requests and reads replies, the control node the other way round.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ServiceEnd {
    /// The learner's end (and a test peer's).
    Client,
    /// The control node's end.
    Server,
}

/// The control service's request and reply topics (see the module docs).
/// The DDS topics of `<ns>/control` (requests, replies) in rmw_cyclonedds'
/// mapping, made on `context` for `end`: the topic this end writes gets the
/// writer's window, the one it reads the reader's cache (see [`dds_topic`]).
pub fn service_topics(
    context: &Context,
    config: &Ros2Config,
    end: ServiceEnd,
) -> Result<(rustdds::Topic, rustdds::Topic), ControlError> {
    let types = expected_types(config);
    let (rq, rr) = match end {
        ServiceEnd::Client => (SERVICE_WINDOW, SERVICE_DEPTH),
        ServiceEnd::Server => (SERVICE_DEPTH, SERVICE_WINDOW),
    };
    Ok((
        dds_topic(context, &types[0].0, &types[0].1, rq)?,
        dds_topic(context, &types[1].0, &types[1].1, rr)?,
    ))
}

/// Samples the service's topics keep (history), and the most a reader's
/// cache holds.
const SERVICE_DEPTH: i32 = 8;

/// The most samples a service writer has unacknowledged before a write
/// waits (RustDDS takes its reliable send window from the resource limit).
/// A peer that crashed stays matched, never acknowledging, until its
/// discovery lease ends (50 s in RustDDS: 5 SPDP periods of 10 s), so the
/// window must hold what is sent in that time: with a window of 8, the 9th
/// request after a control node's restart blocked and failed the session
/// (seen in the two-host compose test), and a control node's 9th reply to a
/// restarted learner would have waited 10 s and been dropped. A writer holds
/// at most this many unacknowledged replies (at 640×480, 58 MB) while a dead
/// reader is matched; acknowledged ones beyond the depth are let go.
pub const SERVICE_WINDOW: i32 = 64;

/// A topic by its DDS name and DDS type name (services' `rq`/`rr` topics,
/// whose `srv` type names ros2-client's `MessageTypeName` cannot spell):
/// reliable, keep-last [`SERVICE_DEPTH`], and a resource limit of `limit`
/// samples. The limit is a reader's cache and a writer's send window, so
/// the end that reads a topic makes it with the depth and the end that
/// writes it with [`SERVICE_WINDOW`]. Without a limit RustDDS's readers
/// keep 64 samples per topic whatever the history: 64 capture replies,
/// 77 MB at 640×480 and 300 MB at 1280×720 (seen in `soak-link`: the
/// learner's memory grew by a frame per capture up to the 64th).
fn dds_topic(
    context: &Context,
    dds_name: &str,
    dds_type: &str,
    limit: i32,
) -> Result<rustdds::Topic, ControlError> {
    let limits = rustdds::QosPolicyBuilder::new()
        .resource_limits(rustdds::policy::ResourceLimits {
            max_samples: limit,
            max_instances: 1,
            max_samples_per_instance: limit,
        })
        .build();
    let qos = rustdds::QosPolicies::from(reliable(SERVICE_DEPTH as usize)).modify_by(&limits);
    context
        .domain_participant()
        .create_topic(
            dds_name.to_string(),
            dds_type.to_string(),
            &qos,
            rustdds::TopicKind::NoKey,
        )
        .map_err(ros_err(format!("cannot create DDS topic {dds_name}")))
}

/// DDS topic name and type of each entity we use, for the type check.
fn expected_types(config: &Ros2Config) -> Vec<(String, String)> {
    let ns = if config.namespace == "/" {
        ""
    } else {
        &config.namespace
    };
    vec![
        (
            format!("rq{ns}/controlRequest"),
            format!("{INTERFACE_PACKAGE}::srv::dds_::Control_Request_"),
        ),
        (
            format!("rr{ns}/controlReply"),
            format!("{INTERFACE_PACKAGE}::srv::dds_::Control_Response_"),
        ),
        (
            format!("rt{ns}/heartbeat"),
            format!("{INTERFACE_PACKAGE}::msg::dds_::Heartbeat_"),
        ),
    ]
}

/// Every discovered topic of ours whose type is not the one we speak.
pub fn type_conflicts(context: &Context, expected: &[(String, String)]) -> Vec<String> {
    let topics: Vec<(String, String)> = context
        .discovered_topics()
        .into_iter()
        .map(|t| (t.name, t.type_name))
        .collect();
    let mut out = vec![];
    for (topic, ty) in expected {
        for t in topics.iter().filter(|t| &t.0 == topic && &t.1 != ty) {
            out.push(format!(
                "a peer offers type '{}' on DDS topic '{}', this node speaks '{ty}'",
                t.1, t.0
            ));
        }
    }
    out.sort();
    out.dedup();
    out
}

// ---------------------------------------------------------------------------
// Both ends: the interfaces under a participant

/// The interfaces a participant's sockets were made on: each address with
/// its interface's index. RustDDS fixes a multicast socket's interface by
/// index when the participant is made, so when an interface is re-created (a
/// re-plugged NIC, `docker network disconnect` then `connect`) that socket
/// fails with ENODEV for ever, though the address is back: the participant
/// must be made again.
#[derive(Debug, Clone, PartialEq)]
pub struct Attachment(Vec<(IpAddr, u32)>);

impl Attachment {
    /// The interfaces carrying `addresses` now (every non-loopback one when
    /// `addresses` is empty, as DDS then uses them all).
    pub fn now(addresses: &[IpAddr]) -> Self {
        let mut v: Vec<(IpAddr, u32)> = if_addrs::get_if_addrs()
            .unwrap_or_default()
            .into_iter()
            .filter(|i| {
                if addresses.is_empty() {
                    !i.is_loopback()
                } else {
                    addresses.contains(&i.ip())
                }
            })
            .map(|i| (i.ip(), i.index.unwrap_or(0)))
            .collect();
        v.sort();
        v.dedup();
        Self(v)
    }

    /// Whether a participant made on `self` must be made again, now that the
    /// interfaces are `now`: every address it used is there again (a missing
    /// one is a cut link: wait), and some interface is not the one it was.
    pub fn needs_rejoin(&self, now: &Attachment) -> bool {
        let back = self
            .0
            .iter()
            .all(|(a, _)| now.0.iter().any(|(b, _)| a == b));
        back && now != self
    }
}

impl std::fmt::Display for Attachment {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let parts: Vec<String> = self
            .0
            .iter()
            .map(|(a, i)| format!("{a} (interface {i})"))
            .collect();
        if parts.is_empty() {
            f.write_str("no interface")
        } else {
            f.write_str(&parts.join(", "))
        }
    }
}

/// How often a node looks at its interfaces.
const ATTACHMENT_CHECK: Duration = Duration::from_secs(1);

/// The interfaces under a participant, looked at again at most once per
/// [`ATTACHMENT_CHECK`].
#[derive(Debug)]
struct InterfaceWatch {
    attached: Attachment,
    checked: Instant,
}

impl InterfaceWatch {
    fn new(networks: &[IpAddr]) -> Self {
        Self {
            attached: Attachment::now(networks),
            checked: Instant::now(),
        }
    }

    /// The interfaces now, when the participant must be made again on them
    /// (said in the log); `None` when it need not, or was looked at just now.
    /// Until the caller records a rejoin in `attached`, it is due again.
    fn rejoin_due(&mut self, networks: &[IpAddr]) -> Option<Attachment> {
        if self.checked.elapsed() < ATTACHMENT_CHECK {
            return None;
        }
        self.checked = Instant::now();
        let now = Attachment::now(networks);
        if !self.attached.needs_rejoin(&now) {
            return None;
        }
        tracing::warn!(was = %self.attached, now = %now, "the link's interface was made again: rejoining the ROS 2 graph");
        Some(now)
    }
}

// ---------------------------------------------------------------------------
// The learner's end

#[derive(Debug, Clone)]
struct Heard {
    at: Instant,
    beat: Heartbeat,
}

/// Samples on the heartbeat or reply topic that did not decode, or (with a
/// key) were not signed by the cell's key for this learner's request:
/// dropped and counted, never fatal (any peer on the domain can publish on
/// those topics), and named in the error when no control node is heard at all.
#[derive(Debug, Default)]
pub struct Dropped {
    count: u64,
    last: Option<String>,
}

impl Dropped {
    /// Counts a dropped sample; `what` says what it was and why (logged at
    /// the 1st, 2nd, 4th, 8th, … drop).
    pub fn note(&mut self, what: String) {
        self.count += 1;
        // Logged at 1, 2, 4, 8, …: a flood does not flood the log.
        if self.count.is_power_of_two() {
            tracing::warn!(dropped = self.count, "{what}; dropped");
        }
        self.last = Some(what);
    }

    /// For an error message: "" or "; N samples … were dropped (the last: …)".
    pub fn summary(&self) -> String {
        match &self.last {
            None => String::new(),
            Some(last) => format!(
                "; {} sample(s) on its topics were dropped (the last: {last})",
                self.count
            ),
        }
    }
}

/// The learner's end: calls the control node's `<ns>/control` service.
pub struct Ros2Client {
    config: Ros2Config,
    // Field order: ports before the node that owns them.
    requests: Publisher<ServiceSample<ControlRequest>>,
    replies: Subscription<ServiceSample<ControlResponse>>,
    guid_half: [u8; 8],
    sequence: i64,
    heartbeat: Subscription<Heartbeat>,
    _node: Node,
    context: Context,
    client_id: u64,
    next_id: u64,
    last: Option<Heard>,
    watch: InterfaceWatch,
    /// Signs each request when the cell has a key.
    keys: Option<Arc<CellKeys>>,
    dropped: Dropped,
}

impl Ros2Client {
    /// Joins the graph and waits at most `wait` for a control node's heartbeat.
    ///
    /// [`ControlError::Timeout`] when none is heard (the message lists any
    /// peer that offers our names with another interface type).
    pub fn connect(config: &Ros2Config, wait: Duration) -> Result<Self, ControlError> {
        let keys = load_keys(config)?;
        let mut me = Self::open(config)?;
        me.keys = keys;
        let started = Instant::now();
        loop {
            me.drain_heartbeats()?;
            if me.alive() {
                tracing::debug!(
                    node = %me.last.as_ref().unwrap().beat.node,
                    domain = config.domain_id,
                    "control node found over ROS 2"
                );
                return Ok(me);
            }
            if started.elapsed() >= wait {
                let conflicts = type_conflicts(&me.context, &expected_types(config));
                let why = if conflicts.is_empty() {
                    String::new()
                } else {
                    format!(" ({})", conflicts.join("; "))
                };
                return Err(ControlError::Timeout {
                    what: format!(
                        "a control node's heartbeat on {} in ROS 2 domain {}{why}: is the control node running with the same domain (ROS_DOMAIN_ID) and namespace?{}",
                        config.topic("heartbeat"),
                        config.domain_id,
                        me.dropped.summary()
                    ),
                    after_ms: wait.as_millis() as u64,
                });
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    /// This learner speaks as `client_id` (a session's identity, kept in its
    /// directory): restarted, it still holds the arm's lease it held before,
    /// and its request ids (from the clock) follow every one it sent then.
    pub fn with_identity(mut self, client_id: u64) -> Self {
        self.client_id = client_id;
        self
    }

    /// Makes the participant again when an interface it used was re-created
    /// (see [`Attachment`]), keeping this learner's id and request numbers.
    fn rejoin_if_reattached(&mut self) {
        if self.watch.rejoin_due(&self.config.only_networks).is_none() {
            return;
        }
        // The fresh client watches the interfaces it is made on.
        match Self::open(&self.config) {
            Ok(mut fresh) => {
                fresh.client_id = self.client_id;
                fresh.next_id = self.next_id;
                fresh.keys = self.keys.clone();
                *self = fresh;
            }
            Err(e) => {
                tracing::error!(error = %e, "cannot rejoin the ROS 2 graph; trying again at the next call")
            }
        }
    }

    /// The participant and the client's topics, without waiting for a peer.
    fn open(config: &Ros2Config) -> Result<Self, ControlError> {
        let (context, mut node) = join(
            config,
            &format!("learner_{:08x}", crate::transport::random_id() as u32),
        )?;
        let (rq, rr) = service_topics(&context, config, ServiceEnd::Client)?;
        let requests = node
            .create_publisher::<ServiceSample<ControlRequest>>(
                &rq,
                Some(reliable(SERVICE_DEPTH as usize)),
            )
            .map_err(ros_err(format!(
                "cannot create the client of {}",
                config.topic("control")
            )))?;
        let replies = node
            .create_subscription::<ServiceSample<ControlResponse>>(
                &rr,
                Some(reliable(SERVICE_DEPTH as usize)),
            )
            .map_err(ros_err(format!(
                "cannot create the client of {}",
                config.topic("control")
            )))?;
        let mut guid_half = [0u8; 8];
        guid_half.copy_from_slice(&requests.guid().to_bytes()[8..16]);
        let heartbeat = subscription(
            &mut node,
            &config.topic("heartbeat"),
            (INTERFACE_PACKAGE, "Heartbeat"),
            best_effort(),
        )?;
        Ok(Self {
            config: config.clone(),
            requests,
            replies,
            guid_half,
            sequence: 0,
            heartbeat,
            _node: node,
            context,
            client_id: crate::transport::random_id(),
            next_id: crate::transport::first_request_id(),
            last: None,
            watch: InterfaceWatch::new(&config.only_networks),
            keys: None,
            dropped: Dropped::default(),
        })
    }

    fn drain_heartbeats(&mut self) -> Result<(), ControlError> {
        // Bounded: a flood on the topic cannot keep the caller here.
        for _ in 0..4096 {
            match self.heartbeat.take() {
                Ok(Some((beat, _info))) => {
                    if let Some(keys) = &self.keys {
                        if !keys.verify_beat(beat.instance_id, &beat.digest(), &beat.auth) {
                            let why = if beat.auth.is_empty() {
                                "it is not signed: that control node runs without ros2.key_file; set the same key file on both hosts"
                            } else {
                                "its tags do not verify under this learner's key: a control node with another cell's key (copy the same key file to both hosts), or a forgery"
                            };
                            self.dropped.note(format!(
                                "a heartbeat on {} (instance {:016x}) is not from this cell's control node: {why} (ros2.key_file {})",
                                self.config.topic("heartbeat"),
                                beat.instance_id,
                                keys.path().display()
                            ));
                            continue;
                        }
                    }
                    // A beat older than the last one heard is a replay (or
                    // a reordering): it says nothing of the node now. Another
                    // instance is a restart when it is newer, or when the
                    // one heard has gone silent (a clock set back).
                    let newer = self.last.as_ref().is_none_or(|s| {
                        if beat.instance_id == s.beat.instance_id {
                            beat.stamp > s.beat.stamp
                        } else {
                            beat.stamp > s.beat.stamp
                                || s.at.elapsed() >= self.config.peer_timeout
                        }
                    });
                    if newer {
                        self.last = Some(Heard {
                            at: Instant::now(),
                            beat,
                        });
                    }
                }
                Ok(None) => return Ok(()),
                // RustDDS matches readers and writers by topic name only, so a
                // peer of another type gets here, as does anyone's garbage:
                // dropped, counted, and named if no control node is heard.
                Err(e) => self.dropped.note(format!(
                    "a message on {} does not decode as {INTERFACE_PACKAGE}/msg/Heartbeat (a peer with another interface version, or not a control node): {e:?}",
                    self.config.topic("heartbeat")
                )),
            }
        }
        Ok(())
    }

    fn alive(&self) -> bool {
        self.last
            .as_ref()
            .is_some_and(|s| s.at.elapsed() < self.config.peer_timeout)
    }

    fn silent_for(&self) -> String {
        match &self.last {
            Some(s) => format!("{} ms", s.at.elapsed().as_millis()),
            None => "ever".into(),
        }
    }
}

impl ClientTransport for Ros2Client {
    fn call(&mut self, request: &Request, timeout: Duration) -> Result<Response, ControlError> {
        let topic = self.config.topic("control");
        self.rejoin_if_reattached();
        self.drain_heartbeats()?;
        // A control node that (re)started moments ago is heard once discovery
        // has matched us: give it one peer timeout before calling it gone.
        let waited = Instant::now();
        while !self.alive() && waited.elapsed() < self.config.peer_timeout {
            std::thread::sleep(Duration::from_millis(10));
            self.drain_heartbeats()?;
        }
        if !self.alive() {
            return Err(ControlError::peer_gone(format!(
                "no heartbeat from the control node on {} for {} (stopped, crashed or unreachable) — '{}' not sent{}",
                self.config.topic("heartbeat"),
                self.silent_for(),
                request.name(),
                self.dropped.summary()
            )));
        }
        let instance = self.last.as_ref().map(|s| s.beat.instance_id);
        let id = self.next_id;
        self.next_id += 1;
        let mut message = request_to_ros(self.client_id, id, request);
        if let (Some(keys), Some(instance)) = (&self.keys, instance) {
            message.auth = keys.sign(instance, &message.fields());
        }
        let send = |me: &mut Self| {
            me.sequence += 1;
            let sample = ServiceSample {
                header: ServiceHeader {
                    guid_second_half: me.guid_half,
                    sequence_number_high: (me.sequence >> 32) as i32,
                    sequence_number_low: me.sequence as u32,
                },
                body: message.clone(),
            };
            me.requests.publish(sample).map_err(|e| match e {
                // A matched reader that does not acknowledge: a control node
                // that crashed, until its discovery lease ends. The session
                // pauses and asks again, as for a silent heartbeat.
                ros2_client::WriteError::WouldBlock { .. } => ControlError::peer_gone(format!(
                    "'{}' not sent on {topic}: the last {SERVICE_WINDOW} requests are not acknowledged \
                     (a control node that stopped stays matched until its DDS lease ends, up to 50 s)",
                    request.name()
                )),
                e => ControlError::transport(format!(
                    "cannot send '{}' on {topic}: {e:?}",
                    request.name()
                )),
            })
        };
        send(self)?;
        let started = Instant::now();
        let mut sent_at = started;
        let mut acknowledged = false;
        let mut poll = Duration::from_micros(100);
        // Samples taken since the timeout and the heartbeat were last
        // looked at: a flood on the reply topic cannot hold the call past
        // its timeout or a control node's death.
        let mut burst = 0u32;
        loop {
            let taken = match self.replies.take() {
                Ok(Some((ServiceSample { body: r, .. }, _)))
                    if r.client_id == self.client_id && r.request_id == id =>
                {
                    // With a key, only the control node's answer to this
                    // very request: anyone can publish under our ids (they
                    // are in the heartbeat), or send an unsigned request
                    // with them and so draw a refusal signed for that one.
                    if let (Some(keys), Some(instance)) = (&self.keys, instance) {
                        if !keys.verify_reply(instance, &message.auth, &r.digest(), &r.auth) {
                            self.dropped.note(format!(
                                "a reply on {topic} under this learner's ids (request {id}, '{}') is not the control node's signed answer to it: {}; ignored (someone on the LAN sends requests or replies in its name)",
                                request.name(),
                                if r.auth.is_empty() { "it is not signed" } else { "its tag does not verify" }
                            ));
                            true
                        } else {
                            return response_from_ros(r, &topic);
                        }
                    } else {
                        return response_from_ros(r, &topic);
                    }
                }
                Ok(Some(_)) => true, // another learner's, or a late answer to a timed-out request
                Ok(None) => false,
                // Anyone may publish on the reply topic: one sample that does
                // not decode is not this request's answer; the timeout stands.
                Err(e) => {
                    self.dropped.note(format!(
                        "a reply on {topic} does not decode as {INTERFACE_PACKAGE}/srv/Control (a control node with another interface version?): {e:?}"
                    ));
                    true
                }
            };
            if taken && burst < 64 {
                burst += 1;
                continue;
            }
            burst = 0;
            let elapsed = started.elapsed();
            if elapsed >= timeout {
                return Err(ControlError::Timeout {
                    what: format!("'{}' on {topic}{}", request.name(), self.dropped.summary()),
                    after_ms: timeout.as_millis() as u64,
                });
            }
            self.drain_heartbeats()?;
            if !self.alive() {
                return Err(ControlError::peer_gone(format!(
                    "no heartbeat from the control node on {} for {} during '{}' (crashed, or the link is down){}",
                    self.config.topic("heartbeat"),
                    self.silent_for(),
                    request.name(),
                    self.dropped.summary()
                )));
            }
            if let Some(s) = &self.last {
                if Some(s.beat.instance_id) != instance {
                    return Err(ControlError::peer_gone(format!(
                        "the control node restarted during '{}'",
                        request.name()
                    )));
                }
                if s.beat.last_client_id == self.client_id && s.beat.last_request_id >= id {
                    acknowledged = true;
                }
            }
            // Written before the two ends matched (discovery after a restart or a
            // cut link): say it again; the control node drops duplicates.
            if !acknowledged && sent_at.elapsed() > self.config.heartbeat_period * 4 {
                tracing::debug!(
                    request = request.name(),
                    id,
                    "no receipt in the heartbeat: resending"
                );
                send(self)?;
                sent_at = Instant::now();
            }
            std::thread::sleep(poll.min(timeout - elapsed));
            poll = (poll * 2).min(Duration::from_millis(1));
        }
    }
}

/// What the learner makes of a decoded `Control` response: the reply or the
/// control node's error, and the images checked against their layouts.
pub fn response_from_ros(r: ControlResponse, topic: &str) -> Result<Response, ControlError> {
    if !r.ok {
        let error: ControlError = decode(&r.reply, "error")
            .unwrap_or_else(|_| ControlError::malformed(format!("refused on {topic}: {}", r.text)));
        return Ok(Response {
            reply: Err(error),
            image: None,
            mask: None,
        });
    }
    let reply: Reply = decode(&r.reply, "reply")?;
    Ok(Response {
        reply: Ok(reply),
        image: image_from_ros(r.image, &format!("the image on {topic}"))?,
        mask: image_from_ros(r.roi_mask, &format!("the ROI mask on {topic}"))?,
    })
}

// ---------------------------------------------------------------------------
// The control node's end

/// What the heartbeat tells about requests.
#[derive(Default)]
struct Receipts {
    last_client_id: AtomicU64,
    last_request_id: AtomicU64,
    received: AtomicU64,
    /// This control node's random id, in every heartbeat; requests are signed for it.
    instance_id: AtomicU64,
}

/// Token bucket over reply bytes.
#[derive(Debug)]
pub struct Pacer {
    rate: f64,
    burst: f64,
    tokens: f64,
    at: Instant,
}

impl Pacer {
    /// `rate` bytes per second sustained, `burst` at once.
    pub fn new(rate: f64, burst: f64) -> Self {
        Self {
            rate,
            burst,
            tokens: burst,
            at: Instant::now(),
        }
    }

    /// How long to wait before `bytes` may go (and takes them).
    pub fn delay_for(&mut self, bytes: usize, now: Instant) -> Duration {
        self.tokens = (self.tokens + (now - self.at).as_secs_f64() * self.rate).min(self.burst);
        self.at = now;
        self.tokens -= bytes as f64;
        if self.tokens >= 0.0 {
            Duration::ZERO
        } else {
            Duration::from_secs_f64(-self.tokens / self.rate)
        }
    }
}

struct SensorTopics {
    tf: Publisher<TfMessage>,
    joints: Publisher<JointState>,
    image: Publisher<RosImage>,
    mask: Publisher<RosImage>,
    info: Publisher<CameraInfo>,
}

/// The control node's end: serves `<ns>/control` and beats `<ns>/heartbeat`.
pub struct Ros2Server {
    config: Ros2Config,
    node_name: String,
    endpoints: ServerEndpoints,
    receipts: Arc<Receipts>,
    /// Requests being served: their header, the request, and the index of
    /// the key that verified it (the key its reply is signed with).
    pending: std::collections::HashMap<u64, (ServiceHeader, ControlRequest, usize)>,
    /// Request ids served per learner: a resend or a replay is not served twice.
    window: ReplayWindow,
    /// Serves only requests signed with these (`ros2.key_file`).
    keys: Option<Arc<CellKeys>>,
    /// Requests refused (unsigned, badly signed, replayed), for the log's counts.
    refused: u64,
    next_incoming: u64,
    pacer: Pacer,
    /// Joint names and intrinsics from the last `describe` reply, for the sensor topics.
    described: Option<(Vec<String>, CameraIntrinsics)>,
    watch: InterfaceWatch,
}

/// The server's participant and everything made on it.
struct ServerEndpoints {
    requests: Subscription<ServiceSample<ControlRequest>>,
    replies: Publisher<ServiceSample<ControlResponse>>,
    camera_pose: Publisher<PoseStamped>,
    sensors: Option<SensorTopics>,
    stop: Arc<AtomicBool>,
    beat: Option<std::thread::JoinHandle<()>>,
    _node: Node,
}

impl Drop for ServerEndpoints {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(b) = self.beat.take() {
            let _ = b.join();
        }
    }
}

impl Ros2Server {
    /// Joins the graph, creates the service and starts the heartbeat.
    ///
    /// Two control nodes in one namespace cannot be told apart by a learner:
    /// refused with [`ControlError::Busy`] when another one's heartbeat is heard.
    pub fn bind(config: &Ros2Config, node_name: &str) -> Result<Self, ControlError> {
        let keys = load_keys(config)?;
        let receipts = Arc::new(Receipts::default());
        // One id for this process, kept when the participant is made again:
        // a rejoin is not a restart.
        receipts
            .instance_id
            .store(crate::transport::random_id(), Ordering::Relaxed);
        let endpoints = ServerEndpoints::open(config, node_name, &receipts, keys.clone(), true)?;
        match &keys {
            Some(k) => tracing::info!(
                service = %config.topic("control"),
                domain = config.domain_id,
                key_file = %k.path().display(),
                "serving over ROS 2; only requests signed with the cell's key are served"
            ),
            None => tracing::warn!(
                service = %config.topic("control"),
                domain = config.domain_id,
                "serving over ROS 2 WITHOUT authentication: anyone who reaches this domain can move the arm; make a key with `control-node keygen --out cell.key` and set ros2.key_file on both hosts"
            ),
        }
        Ok(Self {
            pacer: Pacer::new(config.max_bytes_per_s, config.burst_bytes),
            config: config.clone(),
            node_name: node_name.to_string(),
            endpoints,
            receipts,
            pending: Default::default(),
            window: ReplayWindow::default(),
            keys,
            refused: 0,
            next_incoming: 1,
            described: None,
            watch: InterfaceWatch::new(&config.only_networks),
        })
    }

    /// Makes the participant again when an interface it used was re-created
    /// (see [`Attachment`]); requests in flight are answered on the new one.
    fn rejoin_if_reattached(&mut self) {
        let Some(now) = self.watch.rejoin_due(&self.config.only_networks) else {
            return;
        };
        match ServerEndpoints::open(
            &self.config,
            &self.node_name,
            &self.receipts,
            self.keys.clone(),
            false,
        ) {
            Ok(e) => {
                self.endpoints = e;
                self.watch.attached = now;
                tracing::info!(service = %self.config.topic("control"), "serving over ROS 2 again");
            }
            Err(e) => {
                tracing::error!(error = %e, "cannot rejoin the ROS 2 graph; trying again in a second")
            }
        }
    }
}

impl Ros2Server {
    /// Signs `response`, the answer to the request tagged `request_tag`,
    /// under key `key` (nothing without a key).
    fn sign(&self, response: &mut ControlResponse, request_tag: &[u8], key: usize) {
        if let Some(keys) = &self.keys {
            let instance = self.receipts.instance_id.load(Ordering::Relaxed);
            response.auth = keys.sign_reply(key, instance, request_tag, &response.digest());
        }
    }

    /// Refuses a request that is not signed with the cell's key:
    /// [`Self::refuse_as`] with the sentence naming the key, so a learner with
    /// a wrong key learns why at once.
    fn refuse(&mut self, header: ServiceHeader, message: &ControlRequest, why: String) {
        self.refuse_as(
            header,
            message,
            format!("{why}; the control node serves only requests signed with its cell key (ros2.key_file)"),
        );
    }

    /// Refuses a request: logged (the first ten, then every hundredth, with
    /// the count) and answered with [`ControlError::Unauthorized`] `why` under
    /// its own ids. Nothing is done with it.
    fn refuse_as(&mut self, header: ServiceHeader, message: &ControlRequest, why: String) {
        self.refused += 1;
        if self.refused <= 10 || self.refused.is_multiple_of(100) {
            tracing::warn!(
                client = format!("{:016x}", message.client_id),
                request = message.request_id,
                refused = self.refused,
                "request '{}' refused: {why}; the arm does not move",
                message.request.chars().take(40).collect::<String>()
            );
        }
        let error = ControlError::Unauthorized { reason: why };
        let mut response = ControlResponse {
            client_id: message.client_id,
            request_id: message.request_id,
            ok: false,
            text: error.to_string(),
            reply: encode(&error).unwrap_or_default(),
            image: empty_image(),
            roi_mask: empty_image(),
            auth: vec![],
        };
        // Signed for the request it answers: a learner whose ids a forger
        // used does not take this as the answer to its own request.
        self.sign(&mut response, &message.auth, 0);
        let _ = block_on_timeout(
            self.endpoints.replies.async_publish(ServiceSample {
                header,
                body: response,
            }),
            Duration::from_secs(1),
        );
    }
}

impl ServerEndpoints {
    /// The participant, the service's topics, the capture topics and the
    /// heartbeat. `first`: also refuse when another control node serves here.
    fn open(
        config: &Ros2Config,
        node_name: &str,
        receipts: &Arc<Receipts>,
        keys: Option<Arc<CellKeys>>,
        first: bool,
    ) -> Result<Self, ControlError> {
        let (context, mut node) = join(config, node_name)?;
        let hb_topic = node
            .create_topic(
                &name(config, "heartbeat")?,
                MessageTypeName::new(INTERFACE_PACKAGE, "Heartbeat"),
                &best_effort(),
            )
            .map_err(ros_err("cannot create the heartbeat topic".into()))?;
        if first {
            // Another control node here? Listen for one peer timeout first: discovery
            // of a running participant takes a few hundred milliseconds.
            let listen = node
                .create_subscription::<Heartbeat>(&hb_topic, Some(best_effort()))
                .map_err(ros_err("cannot subscribe to the heartbeat".into()))?;
            let until = Instant::now() + config.peer_timeout;
            while Instant::now() < until {
                if let Ok(Some((beat, _))) = listen.take() {
                    return Err(ControlError::Busy {
                        reason: format!(
                            "control node '{}' already serves {} in ROS 2 domain {}: stop it, or give this one another namespace",
                            beat.node,
                            config.topic("control"),
                            config.domain_id
                        ),
                    });
                }
                std::thread::sleep(Duration::from_millis(10));
            }
            drop(listen);
            let conflicts = type_conflicts(&context, &expected_types(config));
            if !conflicts.is_empty() {
                return Err(ControlError::transport(format!(
                    "cannot serve {}: {}",
                    config.topic("control"),
                    conflicts.join("; ")
                )));
            }
        }
        let (rq, rr) = service_topics(&context, config, ServiceEnd::Server)?;
        let what = || format!("cannot create the service {}", config.topic("control"));
        let requests = node
            .create_subscription::<ServiceSample<ControlRequest>>(
                &rq,
                Some(reliable(SERVICE_DEPTH as usize)),
            )
            .map_err(ros_err(what()))?;
        let replies = node
            .create_publisher::<ServiceSample<ControlResponse>>(
                &rr,
                Some(reliable(SERVICE_DEPTH as usize)),
            )
            .map_err(ros_err(what()))?;
        let camera_pose = publisher(
            &mut node,
            &config.topic("camera_pose"),
            ("geometry_msgs", "PoseStamped"),
            reliable(8),
        )?;
        let sensors = if config.publish_sensor_topics {
            let image = ("sensor_msgs", "Image");
            Some(SensorTopics {
                tf: publisher(
                    &mut node,
                    TF_TOPIC,
                    ("tf2_msgs", "TFMessage"),
                    reliable(100),
                )?,
                joints: publisher(
                    &mut node,
                    JOINT_STATES_TOPIC,
                    ("sensor_msgs", "JointState"),
                    reliable(10),
                )?,
                image: publisher(&mut node, IMAGE_TOPIC, image, reliable(2))?,
                mask: publisher(&mut node, ROI_MASK_TOPIC, image, reliable(2))?,
                info: publisher(
                    &mut node,
                    CAMERA_INFO_TOPIC,
                    ("sensor_msgs", "CameraInfo"),
                    reliable(10),
                )?,
            })
        } else {
            None
        };
        let heartbeat = node
            .create_publisher::<Heartbeat>(&hb_topic, Some(best_effort()))
            .map_err(ros_err("cannot publish the heartbeat".into()))?;
        let stop = Arc::new(AtomicBool::new(false));
        let beat = {
            let (receipts, stop) = (receipts.clone(), stop.clone());
            let period = config.heartbeat_period;
            let node_name = node.fully_qualified_name();
            let instance_id = receipts.instance_id.load(Ordering::Relaxed);
            std::thread::Builder::new()
                .name("ros2-heartbeat".into())
                .spawn(move || {
                    while !stop.load(Ordering::Relaxed) {
                        let mut beat = Heartbeat {
                            stamp: Time::now(),
                            node: node_name.clone(),
                            instance_id,
                            period_ms: period.as_millis() as u32,
                            last_client_id: receipts.last_client_id.load(Ordering::Acquire),
                            last_request_id: receipts.last_request_id.load(Ordering::Acquire),
                            requests_received: receipts.received.load(Ordering::Relaxed),
                            auth: vec![],
                        };
                        if let Some(keys) = &keys {
                            beat.auth = keys.sign_beat(instance_id, &beat.digest());
                        }
                        if let Err(e) = heartbeat.publish(beat) {
                            tracing::warn!(error = ?e, "cannot publish the heartbeat");
                        }
                        std::thread::sleep(period);
                    }
                })
                .map_err(|e| ControlError::transport(format!("cannot start the heartbeat: {e}")))?
        };
        Ok(Self {
            requests,
            replies,
            camera_pose,
            sensors,
            stop,
            beat: Some(beat),
            _node: node,
        })
    }
}

impl Ros2Server {
    /// The capture on the ecosystem topics (after its reply has gone).
    fn publish_capture(&self, meta: &crate::CaptureMeta, image: RosImage, mask: RosImage) {
        let stamp = if meta.stamp_ns > 0 {
            Time::from_ns(meta.stamp_ns)
        } else {
            Time::now()
        };
        let header = |frame: &str| Header {
            stamp,
            frame_id: frame.into(),
        };
        let pose = PoseStamped {
            header: header(WORLD_FRAME),
            pose: RosPose::from(&meta.world_from_camera),
        };
        if let Err(e) = self.endpoints.camera_pose.publish(pose) {
            tracing::warn!(error = ?e, topic = %self.config.topic("camera_pose"), "cannot publish");
        }
        let Some(s) = &self.endpoints.sensors else {
            return;
        };
        let warn = |topic: &str, r: Result<(), String>| {
            if let Err(e) = r {
                tracing::warn!(error = %e, topic, "cannot publish");
            }
        };
        let tf = TfMessage::single(stamp, WORLD_FRAME, CAMERA_FRAME, &meta.world_from_camera);
        warn(TF_TOPIC, s.tf.publish(tf).map_err(|e| format!("{e:?}")));
        if let Some((names, intrinsics)) = &self.described {
            let joints = JointState {
                header: header(""),
                name: names.clone(),
                position: meta.joint_positions.clone(),
                velocity: vec![],
                effort: vec![],
            };
            warn(
                JOINT_STATES_TOPIC,
                s.joints.publish(joints).map_err(|e| format!("{e:?}")),
            );
            let info = CameraInfo::pinhole(intrinsics, header(CAMERA_FRAME));
            warn(
                CAMERA_INFO_TOPIC,
                s.info.publish(info).map_err(|e| format!("{e:?}")),
            );
        }
        for (topic, publisher, m) in [
            (IMAGE_TOPIC, &s.image, image),
            (ROI_MASK_TOPIC, &s.mask, mask),
        ] {
            if m.height > 0 {
                let m = RosImage {
                    header: header(CAMERA_FRAME),
                    ..m
                };
                warn(topic, publisher.publish(m).map_err(|e| format!("{e:?}")));
            }
        }
    }
}

fn ros_image(p: Option<(ImageLayout, Vec<u8>)>) -> RosImage {
    match p {
        Some((l, data)) => RosImage {
            header: Header::default(),
            height: l.height,
            width: l.width,
            encoding: l.encoding.ros_name().into(),
            is_bigendian: 0,
            step: l.step,
            data,
        },
        None => empty_image(),
    }
}

impl ServerTransport for Ros2Server {
    fn next_request(&mut self, timeout: Duration) -> Result<Option<Incoming>, ControlError> {
        let topic = self.config.topic("control");
        let deadline = Instant::now() + timeout;
        loop {
            self.rejoin_if_reattached();
            let left = deadline
                .saturating_duration_since(Instant::now())
                .min(ATTACHMENT_CHECK);
            if left.is_zero() {
                return Ok(None);
            }
            let got = block_on_timeout(self.endpoints.requests.async_take(), left);
            let (header, message) = match got {
                // Not a request within this slice: look at the interfaces again.
                None => continue,
                Some(Ok((sample, _info))) => (sample.header, sample.body),
                Some(Err(e)) => {
                    // Its sender cannot be answered: name the problem and go on.
                    tracing::error!(topic = %topic, error = ?e, "a request does not decode as {INTERFACE_PACKAGE}/srv/Control (a learner with another interface version?); dropped");
                    continue;
                }
            };
            let key = (message.client_id, message.request_id);
            let mut signer = 0;
            if let Some(keys) = &self.keys {
                let instance = self.receipts.instance_id.load(Ordering::Relaxed);
                if let Some(k) = keys.verifying_key(instance, &message.fields(), &message.auth) {
                    signer = k;
                } else {
                    let why = if message.auth.is_empty() {
                        "it is not signed (the learner has no ros2.key_file)".to_string()
                    } else {
                        format!("its signature does not verify for this control node (instance {instance:016x}): another cell's key, a changed request, or one recorded before this control node started")
                    };
                    self.refuse(header, &message, why);
                    continue;
                }
            }
            match self.window.check(key.0, key.1) {
                Seen::Fresh => {}
                Seen::Again => {
                    tracing::debug!(?key, "duplicate request dropped");
                    continue;
                }
                Seen::Late { highest } => {
                    let why = format!("its id {} is below {highest}, the highest this learner sent, and was never served (a request held back and delivered late, or a replay)", key.1);
                    self.refuse_as(header, &message, why);
                    continue;
                }
                Seen::TooFar { now_us } => {
                    let why = format!("its id {} is more than an hour ahead of this host's clock ({now_us} µs since the epoch; a learner numbers its requests from its clock): a forgery, or the learner host's clock is off (synchronise the hosts' clocks)", key.1);
                    self.refuse_as(header, &message, why);
                    continue;
                }
            }
            self.receipts.last_client_id.store(key.0, Ordering::Release);
            self.receipts
                .last_request_id
                .store(key.1, Ordering::Release);
            self.receipts.received.fetch_add(1, Ordering::Relaxed);
            let id = self.next_incoming;
            self.next_incoming += 1;
            let request = request_from_ros(&message);
            self.pending.insert(id, (header, message.clone(), signer));
            return Ok(Some(Incoming {
                id,
                client: message.client_id,
                request,
            }));
        }
    }

    fn respond(
        &mut self,
        incoming: &Incoming,
        reply: &mut ReplyFn<'_>,
    ) -> Result<(), ControlError> {
        let Some((header, message, signer)) = self.pending.remove(&incoming.id) else {
            return Err(ControlError::transport(format!(
                "no pending ROS 2 request {}",
                incoming.id
            )));
        };
        let mut frame = VecFrame::default();
        let reply = reply(&mut frame);
        let (ok, text, bytes, image, mask) = match &reply {
            Ok(r) => {
                if let Reply::Description(d) = r {
                    let names = d.joints.iter().map(|j| j.name.clone()).collect();
                    self.described = Some((names, d.intrinsics));
                }
                let text = match r {
                    Reply::Description(d) => format!(
                        "{} candidates, {} evaluation viewpoints ({} on {})",
                        d.candidates.len(),
                        d.evaluation.len(),
                        d.arm,
                        d.backend
                    ),
                    Reply::Captured(m) => format!(
                        "captured viewpoint {} (sequence {}, path {:.3} m)",
                        m.viewpoint_id, m.sequence, m.path_length_m
                    ),
                    Reply::State(_) => "arm state".into(),
                    Reply::Pong(l) => format!("{} up {:.1} s", l.node, l.uptime_s),
                    Reply::Released { held } => {
                        if *held {
                            "the arm is released".into()
                        } else {
                            "this learner held no arm".into()
                        }
                    }
                };
                (true, text, encode(r)?, frame.image, frame.mask)
            }
            Err(e) => (false, e.to_string(), encode(e)?, None, None),
        };
        let size = image.as_ref().map_or(0, |i| i.1.len()) + mask.as_ref().map_or(0, |m| m.1.len());
        let wait = self.pacer.delay_for(size, Instant::now());
        if !wait.is_zero() {
            std::thread::sleep(wait);
        }
        let mut response = ControlResponse {
            client_id: message.client_id,
            request_id: message.request_id,
            ok,
            text,
            reply: bytes,
            image: ros_image(image),
            roi_mask: ros_image(mask),
            auth: vec![],
        };
        self.sign(&mut response, &message.auth, signer);
        // The ecosystem topics get the capture after its reply has gone (a copy
        // of the pixels only where they are published: the simulated arm).
        let echo = match (&reply, &self.endpoints.sensors) {
            (Ok(Reply::Captured(meta)), Some(_)) => Some((
                meta.clone(),
                response.image.clone(),
                response.roi_mask.clone(),
            )),
            (Ok(Reply::Captured(meta)), None) => Some((meta.clone(), empty_image(), empty_image())),
            _ => None,
        };
        let sent = block_on_timeout(
            self.endpoints.replies.async_publish(ServiceSample {
                header,
                body: response,
            }),
            Duration::from_secs(10),
        );
        if !matches!(sent, Some(Ok(()))) {
            // The learner may have gone: not this request's error, but say so.
            tracing::warn!(topic = %self.config.topic("control"), result = ?sent.map(|r| r.map_err(|e| format!("{e:?}"))), "reply not delivered");
        }
        if let Some((meta, image, mask)) = echo {
            self.publish_capture(&meta, image, mask);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_participant_is_made_again_only_when_its_interfaces_are_back_and_new() {
        let a: IpAddr = "10.56.0.10".parse().unwrap();
        let b: IpAddr = "10.57.0.10".parse().unwrap();
        let bound = Attachment(vec![(a, 7)]);
        // The same interface: nothing to do.
        assert!(!bound.needs_rejoin(&Attachment(vec![(a, 7)])));
        // The cable is out (the address is gone): wait for it.
        assert!(!bound.needs_rejoin(&Attachment(vec![])));
        assert!(!bound.needs_rejoin(&Attachment(vec![(b, 9)])));
        // The address is back on a new interface: make the participant again.
        assert!(bound.needs_rejoin(&Attachment(vec![(a, 9)])));
        // On every interface (no ros2.interfaces): a new one is taken in too.
        assert!(bound.needs_rejoin(&Attachment(vec![(a, 7), (b, 9)])));
        // This host's loopback is never among them, whatever it holds.
        let here = Attachment::now(&[]);
        assert!(here.0.iter().all(|(ip, _)| !ip.is_loopback()), "{here}");
        let lo = Attachment::now(&["127.0.0.1".parse().unwrap()]);
        assert_eq!(lo.0.len(), 1, "{lo}");
        assert!(lo.0[0].1 > 0, "{lo}");
    }

    #[test]
    fn domain_id_from_the_environment_value() {
        assert_eq!(parse_domain(None).unwrap(), 0);
        assert_eq!(parse_domain(Some("")).unwrap(), 0);
        assert_eq!(parse_domain(Some("42")).unwrap(), 42);
        let e = parse_domain(Some("233")).unwrap_err().to_string();
        assert!(
            e.contains("ROS_DOMAIN_ID='233'") && e.contains("0..=232"),
            "{e}"
        );
        assert!(parse_domain(Some("lab")).is_err());
    }

    #[test]
    fn pacer_lets_a_burst_through_then_holds_to_the_rate() {
        let t0 = Instant::now();
        let mut p = Pacer::new(1e6, 2e6);
        assert_eq!(p.delay_for(1_000_000, t0), Duration::ZERO);
        assert_eq!(p.delay_for(1_000_000, t0), Duration::ZERO);
        let d = p.delay_for(500_000, t0);
        assert!((d.as_secs_f64() - 0.5).abs() < 1e-6, "{d:?}");
        // After a quiet second the bucket has refilled by the rate.
        let d = p.delay_for(500_000, t0 + Duration::from_secs(1));
        assert_eq!(d, Duration::ZERO);
    }

    #[test]
    fn requests_round_trip_through_their_ros_form() {
        for r in [
            Request::Describe,
            Request::MoveAndCapture(MoveAndCapture {
                viewpoint_id: 7,
                timeout_ms: 60_000,
            }),
            Request::Hold,
            Request::Home,
            Request::Ping,
            Request::Release,
        ] {
            assert_eq!(request_from_ros(&request_to_ros(1, 2, &r)).unwrap(), r);
        }
        let bad = ControlRequest {
            client_id: 1,
            request_id: 1,
            request: "dance".into(),
            viewpoint_id: 0,
            timeout_ms: 0,
            auth: vec![],
        };
        assert!(request_from_ros(&bad)
            .unwrap_err()
            .to_string()
            .contains("unknown request 'dance'"));
    }

    #[test]
    fn bad_namespace_and_domain_are_refused_with_the_fix() {
        let e = Ros2Config::new(300, "/x").check().unwrap_err().to_string();
        assert!(e.contains("0..=232"), "{e}");
        let e = Ros2Config::new(1, "prefview")
            .check()
            .unwrap_err()
            .to_string();
        assert!(e.contains("must start with '/'"), "{e}");
    }
}
