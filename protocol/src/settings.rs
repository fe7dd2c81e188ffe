//! The link's settings as both nodes' configuration files write them:
//! `link.transport` and the `[ros2]` section (the same on both hosts).

/// Which transport a node speaks (`link.transport`).
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    Default,
    serde::Serialize,
    serde::Deserialize,
    schemars::JsonSchema,
)]
#[serde(rename_all = "lowercase")]
pub enum TransportKind {
    /// iceoryx2 shared memory: both nodes on one host.
    #[default]
    Shm,
    /// ROS 2 (DDS): the nodes on two hosts of the lab LAN.
    Ros2,
}

impl std::str::FromStr for TransportKind {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> anyhow::Result<Self> {
        match s {
            "shm" => Ok(Self::Shm),
            "ros2" => Ok(Self::Ros2),
            other => anyhow::bail!("unknown transport '{other}': use shm or ros2"),
        }
    }
}

/// `[ros2]`: how a node joins the lab's ROS 2 graph. The same section on both hosts.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct Ros2Section {
    /// DDS domain; unset: `ROS_DOMAIN_ID` from the environment (0 when that is unset too).
    pub domain_id: Option<u16>,
    /// Namespace of the control service and its topics.
    pub namespace: String,
    /// Addresses of the interfaces discovery may use (the arm LAN's); empty: all.
    pub interfaces: Vec<std::net::IpAddr>,
    /// The control node's heartbeat period, milliseconds.
    pub heartbeat_ms: u64,
    /// Silence after which the learner reports the control node gone, milliseconds.
    pub peer_timeout_ms: u64,
    /// Sustained rate of capture replies, MB/s (pacing; a GbE link carries ~110).
    pub max_mb_per_s: f64,
    /// Bytes that may leave at once before pacing starts, MB.
    pub burst_mb: f64,
    /// Socket buffers asked of the kernel, MiB (capped by net.core.rmem_max / wmem_max).
    pub socket_buffer_mib: usize,
    /// The cell's key file (`control-node keygen`), the same on both hosts:
    /// the control node serves only requests signed with it. Unset: none are
    /// authenticated (the control node warns at start).
    pub key_file: Option<std::path::PathBuf>,
}

impl Default for Ros2Section {
    fn default() -> Self {
        let d = crate::ros2::Ros2Config::new(0, "/prefview");
        Self {
            domain_id: None,
            namespace: d.namespace,
            interfaces: vec![],
            heartbeat_ms: d.heartbeat_period.as_millis() as u64,
            peer_timeout_ms: d.peer_timeout.as_millis() as u64,
            max_mb_per_s: d.max_bytes_per_s / 1e6,
            burst_mb: d.burst_bytes / 1e6,
            socket_buffer_mib: d.socket_buffer_bytes >> 20,
            key_file: None,
        }
    }
}

impl Ros2Section {
    /// The transport's settings; the domain from `ROS_DOMAIN_ID` unless set here.
    pub fn resolve(&self) -> anyhow::Result<crate::ros2::Ros2Config> {
        let domain = match self.domain_id {
            Some(d) => d,
            None => crate::ros2::domain_from_env()?,
        };
        if domain > crate::ros2::MAX_DOMAIN_ID {
            anyhow::bail!(
                "ros2.domain_id = {domain} is out of range: use 0..={}",
                crate::ros2::MAX_DOMAIN_ID
            );
        }
        if self.peer_timeout_ms < 2 * self.heartbeat_ms + 1 {
            anyhow::bail!(
                "ros2.peer_timeout_ms ({}) must exceed two heartbeats (ros2.heartbeat_ms = {})",
                self.peer_timeout_ms,
                self.heartbeat_ms
            );
        }
        let positive = |x: f64| x.is_finite() && x > 0.0;
        if self.heartbeat_ms == 0 || !positive(self.max_mb_per_s) || !positive(self.burst_mb) {
            anyhow::bail!(
                "ros2.heartbeat_ms, ros2.max_mb_per_s and ros2.burst_mb must be positive"
            );
        }
        Ok(crate::ros2::Ros2Config {
            domain_id: domain,
            namespace: self.namespace.clone(),
            only_networks: self.interfaces.clone(),
            heartbeat_period: std::time::Duration::from_millis(self.heartbeat_ms),
            peer_timeout: std::time::Duration::from_millis(self.peer_timeout_ms),
            max_bytes_per_s: self.max_mb_per_s * 1e6,
            burst_bytes: self.burst_mb * 1e6,
            socket_buffer_bytes: self.socket_buffer_mib << 20,
            publish_sensor_topics: false,
            key_file: self.key_file.clone(),
        })
    }
}
