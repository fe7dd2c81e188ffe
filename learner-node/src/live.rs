//! The live view: a Foxglove WebSocket server in the learner (the Foxglove
//! SDK's, protocol `foxglove.sdk.v1`, and the same protocol under the
//! published spec's name `foxglove.websocket.v1` for Lichtblick and other
//! ws-protocol clients, [`handshake`]) that carries every message the session
//! records, on the same topics with the same encodings and schemas as
//! `session.mcap`, so one Foxglove layout serves a running session and its
//! replay (`deploy/foxglove/prefview.json`).
//!
//! Off by default (`[live] foxglove = true`, or `--live`). The recorder hands
//! each message to [`Live::publish`] after writing it, so the live view adds
//! no serialisation of its own: a message is copied to the server only while
//! a client subscribes to its channel, and images (the capture, its ROI mask,
//! the inspector's marks) at most `image_hz` times a second each.
//!
//! The session record (config and cell) and the report are sent once per
//! session, so the last of each is kept and handed to a client when it
//! subscribes: Foxglove opened mid-session still shows what session it is.

use std::collections::HashMap;
use std::net::IpAddr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Context as _;
use foxglove::{ChannelBuilder, Context, RawChannel, Schema, WebSocketServer};
use serde::{Deserialize, Serialize};

use crate::record::channels as record;

mod handshake;
pub use handshake::SPEC as SPEC_SUBPROTOCOL;

/// `[live]`: the live Foxglove view.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct LiveConfig {
    /// Serve the session live to Foxglove (`--live` sets it).
    pub foxglove: bool,
    /// Address to bind; 127.0.0.1 keeps the feed on this host. The server has
    /// no access token (clients can only watch): bind a LAN address only on
    /// the cell's own network.
    pub bind: String,
    /// TCP port; 0 picks a free one (printed at start). 8765 is the page's.
    pub port: u16,
    /// Images sent per second at most, per image channel (the capture, its
    /// ROI mask, the marks); the rest of a channel's messages all go.
    pub image_hz: f64,
}

impl Default for LiveConfig {
    fn default() -> Self {
        Self {
            foxglove: false,
            bind: "127.0.0.1".into(),
            port: 8766,
            image_hz: 2.0,
        }
    }
}

impl LiveConfig {
    /// Checks the values, naming the key.
    pub fn check(&self) -> anyhow::Result<()> {
        self.bind.parse::<IpAddr>().map_err(|_| {
            anyhow::anyhow!(
                "live.bind = {:?} is not an IP address; use 127.0.0.1 (this host only) or the learner's address on the cell's network",
                self.bind
            )
        })?;
        if !(self.image_hz.is_finite() && self.image_hz > 0.0) {
            anyhow::bail!(
                "live.image_hz = {} must be a positive number of images per second (2 sends one every half second)",
                self.image_hz
            );
        }
        Ok(())
    }
}

/// A running live view.
pub struct Live {
    /// Keeps the channels (dropping a context closes them).
    _context: Arc<Context>,
    server: Mutex<Option<foxglove::WebSocketServerHandle>>,
    /// The configured address, in front of the SDK's server.
    front: Mutex<handshake::Front>,
    channels: HashMap<&'static str, Arc<RawChannel>>,
    /// Image channels and when each last sent one.
    last_image: Mutex<HashMap<&'static str, Option<Instant>>>,
    image_period: Duration,
    port: u16,
    latched: Arc<Latched>,
    sent: AtomicU64,
    /// Nanoseconds the session spent in `publish` (the live view's cost on its thread).
    publish_ns: AtomicU64,
}

/// The channels sent once per session, whose last message a client gets
/// when it subscribes.
const LATCHED_TOPICS: [&str; 2] = [record::SESSION_TOPIC, record::REPORT_TOPIC];

/// The last message of each latched channel, handed to each new subscriber.
struct Latched {
    channels: HashMap<&'static str, Arc<RawChannel>>,
    last: Mutex<HashMap<&'static str, (u64, Vec<u8>)>>,
    sent: AtomicU64,
}

impl foxglove::websocket::ServerListener for Latched {
    fn on_subscribe(
        &self,
        client: foxglove::websocket::Client,
        channel: foxglove::websocket::ChannelView,
    ) {
        let Some((topic, ch)) = self.channels.get_key_value(channel.topic()) else {
            return;
        };
        // Called once the client is a sink of the channel: the message goes to
        // it alone. A client that subscribes while that very message is being
        // published may get it twice (once live); never not at all.
        if let Some((log_time_ns, data)) = self.last.lock().expect("live").get(topic) {
            ch.log_with_meta_to_sink(
                data,
                foxglove::PartialMetadata::with_log_time(*log_time_ns),
                client.sink_id(),
            );
            self.sent.fetch_add(1, Ordering::Relaxed);
        }
    }
}

const IMAGE_TOPICS: [&str; 3] = [
    protocol::ros::IMAGE_TOPIC,
    protocol::ros::ROI_MASK_TOPIC,
    record::ROI_MARKS_TOPIC,
];

impl record::Tee for Live {
    fn publish(&self, topic: &str, log_time_ns: u64, data: &[u8]) {
        Live::publish(self, topic, log_time_ns, data);
    }
}

impl Live {
    /// Starts the server with every channel of the recording advertised.
    pub fn start(cfg: &LiveConfig) -> anyhow::Result<Arc<Self>> {
        cfg.check()?;
        let context = Context::new();
        let mut channels = HashMap::new();
        for c in record::channels() {
            let ch = ChannelBuilder::new(c.topic)
                .context(&context)
                .message_encoding(c.message_encoding)
                .schema(Schema::new(c.schema_name, c.schema_encoding, c.schema))
                .build_raw()
                .with_context(|| format!("cannot make the live channel {}", c.topic))?;
            channels.insert(c.topic, ch);
        }
        let latched = Arc::new(Latched {
            channels: LATCHED_TOPICS
                .iter()
                .filter_map(|t| Some((*t, channels.get(t)?.clone())))
                .collect(),
            last: Mutex::new(HashMap::new()),
            sent: AtomicU64::new(0),
        });
        let refused = |e: &dyn std::fmt::Display| {
            anyhow::anyhow!(
                "cannot serve the live view on {}:{}: {e}; set live.port to a free port (0 picks one)",
                cfg.bind,
                cfg.port
            )
        };
        // The configured address is the handshake layer's, bound first; the
        // SDK's server listens on this host only, at a port of its own.
        let bind: IpAddr = cfg.bind.parse().expect("checked");
        let listener = handshake::Front::bind(bind, cfg.port).map_err(|e| refused(&e))?;
        let sdk_bind = handshake::Front::sdk_bind();
        let server = WebSocketServer::new()
            .context(&context)
            .listener(latched.clone())
            .name(concat!("PrefView learner-node ", env!("CARGO_PKG_VERSION")))
            .bind(sdk_bind.to_string(), 0)
            .start_blocking()
            .map_err(|e| refused(&e))?;
        let sdk = std::net::SocketAddr::new(sdk_bind, server.port());
        let front = match handshake::Front::start(listener, sdk) {
            Ok(f) => f,
            Err(e) => {
                // A dropped handle would leave the SDK's server running.
                server.stop().wait_blocking();
                return Err(refused(&e));
            }
        };
        let port = front.port();
        let last_image = IMAGE_TOPICS.iter().map(|t| (*t, None)).collect();
        tracing::info!(
            "live view at ws://{}:{port} (in Foxglove: Open connection, Foxglove WebSocket; the layout is deploy/foxglove/prefview.json)",
            cfg.bind
        );
        Ok(Arc::new(Self {
            _context: context,
            server: Mutex::new(Some(server)),
            front: Mutex::new(front),
            channels,
            last_image: Mutex::new(last_image),
            image_period: Duration::from_secs_f64(1.0 / cfg.image_hz),
            port,
            latched,
            sent: AtomicU64::new(0),
            publish_ns: AtomicU64::new(0),
        }))
    }

    /// The bound TCP port.
    pub fn port(&self) -> u16 {
        self.port
    }

    /// Messages handed to at least one client so far.
    pub fn sent(&self) -> u64 {
        self.sent.load(Ordering::Relaxed) + self.latched.sent.load(Ordering::Relaxed)
    }

    /// Hands one recorded message to the clients subscribed to `topic`, if any.
    pub fn publish(&self, topic: &str, log_time_ns: u64, data: &[u8]) {
        let started = Instant::now();
        self.publish_now(topic, log_time_ns, data);
        self.publish_ns
            .fetch_add(started.elapsed().as_nanos() as u64, Ordering::Relaxed);
    }

    fn publish_now(&self, topic: &str, log_time_ns: u64, data: &[u8]) {
        let Some((topic, ch)) = self.channels.get_key_value(topic) else {
            return;
        };
        if LATCHED_TOPICS.contains(topic) {
            let mut last = self.latched.last.lock().expect("live");
            last.insert(topic, (log_time_ns, data.to_vec()));
        }
        if !ch.has_sinks() {
            return;
        }
        if let Some(last) = self.last_image.lock().expect("live").get_mut(topic) {
            let now = Instant::now();
            if last.is_some_and(|l| now.duration_since(l) < self.image_period) {
                return;
            }
            *last = Some(now);
        }
        ch.log_with_meta(data, foxglove::PartialMetadata::with_log_time(log_time_ns));
        self.sent.fetch_add(1, Ordering::Relaxed);
    }

    /// Closes the clients' connections and stops serving.
    pub fn stop(&self) {
        if let Some(s) = self.server.lock().expect("live").take() {
            // The SDK closes its clients first; the layer in front forwards
            // their close frames, then stops.
            s.stop().wait_blocking();
            self.front.lock().expect("live").stop();
            tracing::info!(
                "live view stopped after sending {} messages; handing them over took the session {:.1} ms",
                self.sent(),
                self.publish_ns.load(Ordering::Relaxed) as f64 / 1e6
            );
        }
    }
}

impl Drop for Live {
    fn drop(&mut self) {
        self.stop();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_values_are_refused_naming_the_key_and_the_fix() {
        assert!(LiveConfig::default().check().is_ok());
        let e = LiveConfig {
            bind: "localhost".into(),
            ..Default::default()
        }
        .check()
        .unwrap_err()
        .to_string();
        assert!(e.contains("live.bind") && e.contains("127.0.0.1"), "{e}");
        for hz in [0.0, -1.0, f64::NAN] {
            let e = LiveConfig {
                image_hz: hz,
                ..Default::default()
            }
            .check()
            .unwrap_err()
            .to_string();
            assert!(e.contains("live.image_hz"), "{e}");
        }
    }

    /// The reply head to a WebSocket upgrade request offering `protocols`.
    fn upgrade(port: u16, protocols: Option<&str>) -> String {
        use std::io::{Read, Write};
        let mut s = std::net::TcpStream::connect(("127.0.0.1", port)).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
        let offer = protocols
            .map(|p| format!("Sec-WebSocket-Protocol: {p}\r\n"))
            .unwrap_or_default();
        write!(s, "GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n{offer}\r\n").unwrap();
        let mut head = vec![];
        let mut b = [0u8; 1];
        while !head.ends_with(b"\r\n\r\n") && s.read(&mut b).unwrap() == 1 {
            head.push(b[0]);
        }
        String::from_utf8(head).unwrap().to_ascii_lowercase()
    }

    #[test]
    fn the_spec_name_and_the_sdk_names_are_negotiated_and_nothing_else() {
        let live = Live::start(&LiveConfig {
            port: 0,
            ..Default::default()
        })
        .unwrap();
        let port = live.port();
        // The RFC 6455 example key's accept value: the handshake stays valid.
        let accept = "sec-websocket-accept: s3pplmbitxaq9kygzzhzrbk+xoo=";
        for (offer, chosen) in [
            (SPEC_SUBPROTOCOL, SPEC_SUBPROTOCOL),
            ("foxglove.sdk.v1", "foxglove.sdk.v1"),
            ("foxglove.sdk.v1.1", "foxglove.sdk.v1.1"),
            ("foxglove.websocket.v1, foxglove.sdk.v1", "foxglove.sdk.v1"),
        ] {
            let reply = upgrade(port, Some(offer));
            assert!(reply.starts_with("http/1.1 101"), "{offer}: {reply}");
            assert!(
                reply.contains(&format!("sec-websocket-protocol: {chosen}\r\n")),
                "{offer}: {reply}"
            );
            assert!(reply.contains(accept), "{offer}: {reply}");
        }
        for offer in [Some("foxglove.websocket.v2"), Some("x"), None] {
            let reply = upgrade(port, offer);
            assert!(reply.starts_with("http/1.1 400"), "{offer:?}: {reply}");
        }
        live.stop();
        assert!(
            std::net::TcpStream::connect(("127.0.0.1", port)).is_err(),
            "still listening after stop"
        );
    }

    #[test]
    fn nothing_is_sent_without_a_client() {
        let live = Live::start(&LiveConfig {
            port: 0,
            image_hz: 1.0,
            ..Default::default()
        })
        .unwrap();
        assert!(live.port() > 0);
        live.publish(protocol::ros::TF_TOPIC, 1, b"x");
        live.publish("/not/a/channel", 1, b"x");
        assert_eq!(live.sent(), 0, "no client subscribes");
        live.stop();
    }
}
