//! One conformance suite over every transport: the same specification is run
//! for the in-memory channel and for iceoryx2 between two processes.

use std::process::Command;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use protocol::memory::{self, MemoryClient};
use protocol::ros2::{Ros2Client, Ros2Config};
use protocol::shm::{ShmClient, ShmConfig};
use protocol::{
    serve, ClientTransport, ControlClient, ControlError, Encoding, ServeOptions, Timeouts,
};
use test_support::{
    first_pattern_mismatch, PatternService, HANGING_VIEWPOINT, LARGE_VIEWPOINT, SMALL_VIEWPOINTS,
};
use tests::{bin, test_ros_domain, unique_namespace, unique_prefix, Proc};

/// What the suite needs from a transport: a peer it can start and kill, and clients.
trait Fixture {
    type Client: ClientTransport;
    fn start_peer(&mut self);
    /// Something another thread can call to kill the peer abruptly.
    fn killer(&mut self) -> Box<dyn FnOnce() + Send>;
    fn connect(&mut self) -> Self::Client;
    /// The client to use after the peer came back under the same names.
    fn after_restart(&mut self, old: Self::Client) -> Self::Client;
}

struct MemoryFixture {
    pending: Option<MemoryClient>,
    abort: Arc<AtomicBool>,
}

impl Fixture for MemoryFixture {
    type Client = MemoryClient;
    fn start_peer(&mut self) {
        let (client, server) = memory::pair();
        self.abort = Arc::new(AtomicBool::new(false));
        let abort = self.abort.clone();
        std::thread::spawn(move || {
            let mut service = PatternService::with_abort(abort);
            let _ = serve(server, &mut service, &ServeOptions::default());
        });
        self.pending = Some(client);
    }
    fn killer(&mut self) -> Box<dyn FnOnce() + Send> {
        let abort = self.abort.clone();
        Box::new(move || abort.store(true, Ordering::Relaxed))
    }
    fn connect(&mut self) -> MemoryClient {
        self.pending.take().expect("start_peer first")
    }
    fn after_restart(&mut self, _old: MemoryClient) -> MemoryClient {
        self.connect()
    }
}

/// `conformance-peer ARGS...`, once it says it is ready.
fn start_peer_process(args: &[&str]) -> Proc {
    let mut cmd = Command::new(bin("conformance-peer"));
    cmd.args(args);
    let mut p = Proc::spawn(cmd);
    p.wait_for_line("ready on", Duration::from_secs(20));
    p
}

/// Kills the peer process abruptly when called (from another thread).
fn sigkill(peer: Option<&Proc>) -> Box<dyn FnOnce() + Send> {
    let pid = peer.expect("peer").child.id() as i32;
    Box::new(move || unsafe {
        libc::kill(pid, libc::SIGKILL);
    })
}

struct ShmFixture {
    prefix: String,
    peer: Option<Proc>,
}

impl Fixture for ShmFixture {
    type Client = ShmClient;
    fn start_peer(&mut self) {
        self.peer = Some(start_peer_process(&[&self.prefix]));
    }
    fn killer(&mut self) -> Box<dyn FnOnce() + Send> {
        sigkill(self.peer.as_ref())
    }
    fn connect(&mut self) -> ShmClient {
        ShmClient::connect(&ShmConfig::new(&self.prefix), Duration::from_secs(10)).expect("connect")
    }
    fn after_restart(&mut self, old: ShmClient) -> ShmClient {
        old // the same client carries on: names, not connections, identify the peer
    }
}

struct Ros2Fixture {
    config: Ros2Config,
    peer: Option<Proc>,
}

impl Ros2Fixture {
    fn new(test: &str) -> Self {
        Self {
            config: Ros2Config::loopback(test_ros_domain(), unique_namespace(test)),
            peer: None,
        }
    }
}

impl Fixture for Ros2Fixture {
    type Client = Ros2Client;
    fn start_peer(&mut self) {
        let domain = self.config.domain_id.to_string();
        self.peer = Some(start_peer_process(&[
            "ros2",
            &domain,
            &self.config.namespace,
        ]));
    }
    fn killer(&mut self) -> Box<dyn FnOnce() + Send> {
        sigkill(self.peer.as_ref())
    }
    fn connect(&mut self) -> Ros2Client {
        Ros2Client::connect(&self.config, Duration::from_secs(20)).expect("connect")
    }
    fn after_restart(&mut self, old: Ros2Client) -> Ros2Client {
        old // names, not connections: the same client finds the new control node
    }
}

fn client<F: Fixture>(f: &mut F, move_timeout: Duration) -> ControlClient<F::Client> {
    ControlClient::new(
        f.connect(),
        Timeouts {
            move_and_capture: move_timeout,
            ..Timeouts::default()
        },
    )
}

fn check_capture<T: ClientTransport>(
    c: &mut ControlClient<T>,
    vp: u32,
    w: u32,
    h: u32,
) -> protocol::Capture {
    let cap = c.move_and_capture(vp).expect("capture");
    assert_eq!(
        (cap.image.width, cap.image.height, cap.image.encoding),
        (w, h, Encoding::Rgb8)
    );
    assert_eq!(cap.image.data.len(), (w * h * 3) as usize);
    assert_eq!(
        first_pattern_mismatch(&cap.image.data, cap.meta.sequence, vp, 0),
        None,
        "image bytes differ"
    );
    let mask = cap.roi_mask.as_ref().expect("mask");
    assert_eq!(
        (mask.width, mask.height, mask.encoding),
        (w, h, Encoding::Mono8)
    );
    assert_eq!(
        first_pattern_mismatch(&mask.data, cap.meta.sequence, vp, 1),
        None,
        "mask bytes differ"
    );
    assert_eq!(cap.meta.viewpoint_id, vp);
    cap
}

fn request_response<F: Fixture>(mut f: F) {
    f.start_peer();
    let mut c = client(&mut f, Duration::from_secs(10));
    let d = c.describe().expect("describe");
    assert_eq!(d.candidates.len(), 4);
    assert_eq!(d.path_cost_m.len(), 16);
    assert_eq!(d.evaluation[0].id, LARGE_VIEWPOINT);
    let live = c.liveness().expect("ping");
    assert!(live.requests_served >= 1, "{live:?}");
    c.hold().expect("hold");
    c.home().expect("home");
}

fn images_intact<F: Fixture>(mut f: F) {
    f.start_peer();
    let mut c = client(&mut f, Duration::from_secs(10));
    // Hold every capture at once: more than the zero-copy slots, so the
    // copy-out path is exercised too, and each must still be intact.
    let mut held = Vec::new();
    for round in 0..3 {
        for vp in SMALL_VIEWPOINTS {
            held.push((vp, check_capture(&mut c, vp, 640, 480)));
        }
        held.push((
            LARGE_VIEWPOINT,
            check_capture(&mut c, LARGE_VIEWPOINT, 1280, 720),
        ));
        assert_eq!(held.len(), (round + 1) * 5);
    }
    for (vp, cap) in &held {
        assert_eq!(
            first_pattern_mismatch(&cap.image.data, cap.meta.sequence, *vp, 0),
            None,
            "held image changed"
        );
    }
    let seqs: Vec<u64> = held.iter().map(|(_, c)| c.meta.sequence).collect();
    assert_eq!(seqs, (0..15).collect::<Vec<_>>());
}

fn refusal_carries_reason<F: Fixture>(mut f: F) {
    f.start_peer();
    let mut c = client(&mut f, Duration::from_secs(10));
    match c.move_and_capture(4242) {
        Err(ControlError::UnknownViewpoint {
            viewpoint_id: 4242,
            reason,
        }) => assert!(reason.contains("0..=3")),
        other => panic!("expected UnknownViewpoint, got {other:?}"),
    }
    check_capture(&mut c, 0, 640, 480); // and the link still works
}

fn timeout_is_reported<F: Fixture>(mut f: F) {
    f.start_peer();
    let mut c = client(&mut f, Duration::from_millis(300));
    let t = Instant::now();
    match c.move_and_capture(HANGING_VIEWPOINT) {
        Err(ControlError::Timeout { after_ms: 300, .. }) => {}
        other => panic!("expected Timeout, got {other:?}"),
    }
    let took = t.elapsed();
    assert!(
        took >= Duration::from_millis(300) && took < Duration::from_secs(3),
        "took {took:?}"
    );
    f.killer()();
}

fn peer_killed_mid_request_then_restarted<F: Fixture>(mut f: F) {
    f.start_peer();
    let mut c = client(&mut f, Duration::from_secs(30));
    check_capture(&mut c, 1, 640, 480);
    let kill = f.killer();
    let killed_at = Arc::new(std::sync::Mutex::new(None));
    let k2 = killed_at.clone();
    let killer = std::thread::spawn(move || {
        std::thread::sleep(Duration::from_millis(300));
        *k2.lock().unwrap() = Some(Instant::now());
        kill();
    });
    let result = c.move_and_capture(HANGING_VIEWPOINT);
    let noticed = Instant::now();
    killer.join().unwrap();
    let after_kill = noticed - killed_at.lock().unwrap().expect("killed");
    assert!(
        matches!(result, Err(ControlError::PeerGone { .. })),
        "expected PeerGone, got {result:?}"
    );
    assert!(
        after_kill < Duration::from_secs(1),
        "dead peer noticed only after {after_kill:?}"
    );
    // Later calls fail fast, not hang.
    let t = Instant::now();
    assert!(c.liveness().is_err());
    assert!(t.elapsed() < Duration::from_secs(2));

    // The peer comes back under the same names and the session carries on.
    f.start_peer();
    let transport = f.after_restart(c.into_transport());
    let mut c = ControlClient::new(transport, Timeouts::default());
    c.describe().expect("describe after restart");
    let cap = check_capture(&mut c, 2, 640, 480);
    assert_eq!(cap.meta.sequence, 0, "a fresh peer counts from 0");
}

/// One learner at a time: the first to move the arm holds it, a second gets
/// `Busy` naming the holder, and after a release the second may move. (Not
/// run on the in-memory channel, which has one client by construction.)
fn one_learner_at_a_time<F: Fixture>(mut f: F) {
    f.start_peer();
    let mut first = client(&mut f, Duration::from_secs(20));
    let mut second = client(&mut f, Duration::from_secs(20));
    let v = *SMALL_VIEWPOINTS.start();
    first
        .move_and_capture(v)
        .expect("the first learner moves the arm");
    // Describe and ping stay open to everyone.
    second.describe().expect("describe is open to all");
    second.liveness().expect("ping is open to all");
    match second.move_and_capture(v) {
        Err(ControlError::Busy { reason }) => {
            assert!(
                reason.contains("held by learner") && reason.contains("session ends"),
                "{reason}"
            )
        }
        other => panic!("a second learner moved the arm: {other:?}"),
    }
    assert!(
        !second.release().unwrap(),
        "the second learner held nothing"
    );
    assert!(first.release().unwrap(), "the first learner held the arm");
    second
        .move_and_capture(v)
        .expect("released, the arm is the second learner's");
    assert!(matches!(
        first.move_and_capture(v),
        Err(ControlError::Busy { .. })
    ));
}

#[test]
fn iceoryx2_one_learner_at_a_time() {
    one_learner_at_a_time(ShmFixture {
        prefix: unique_prefix("lease"),
        peer: None,
    })
}

#[test]
fn ros2_one_learner_at_a_time() {
    one_learner_at_a_time(Ros2Fixture::new("lease"))
}

macro_rules! suite {
    ($module:ident, $fixture:expr) => {
        mod $module {
            use super::*;
            #[test]
            fn request_response_round_trip() {
                request_response($fixture)
            }
            #[test]
            fn images_640x480_and_1280x720_intact_byte_for_byte() {
                images_intact($fixture)
            }
            #[test]
            fn refusal_carries_typed_error_and_reason() {
                refusal_carries_reason($fixture)
            }
            #[test]
            fn request_times_out_with_timeout_error() {
                timeout_is_reported($fixture)
            }
            #[test]
            fn peer_killed_mid_request_is_reported_within_1s_then_restarts() {
                peer_killed_mid_request_then_restarted($fixture)
            }
        }
    };
}

suite!(
    memory_channel,
    MemoryFixture {
        pending: None,
        abort: Arc::new(AtomicBool::new(false))
    }
);
suite!(
    iceoryx2,
    ShmFixture {
        prefix: unique_prefix("conformance"),
        peer: None
    }
);
suite!(ros2, Ros2Fixture::new("conformance"));
