//! Authenticated requests over ROS 2: only a learner holding the cell's key
//! makes the control node (a real `control-node serve` process, loopback)
//! move. Unsigned, wrongly signed and replayed requests, sent on the DDS
//! topics as any peer on the domain could, are refused with a logged reason,
//! and the arm does not move: the served count in the heartbeat and the next
//! capture's sequence number say so.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use protocol::auth::CellKeys;
use protocol::ros2::{
    ControlRequest, ControlResponse, Heartbeat, Ros2Client, Ros2Config, ServiceHeader,
    ServiceSample,
};
use protocol::{ClientTransport, ControlError, MoveAndCapture, Reply, Request};
use tests::{bin, forge, tempdir, test_ros_domain, unique_namespace, Proc};

fn key(dir: &Path, name: &str) -> PathBuf {
    let p = dir.join(name);
    let out = Command::new(bin("control-node"))
        .args(["keygen", "--out"])
        .arg(&p)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    p
}

fn serve(dir: &Path, ns: &str, key_file: Option<&Path>) -> Proc {
    let mut control = tests::small_control(0.0);
    control.ros2.domain_id = Some(test_ros_domain());
    control.ros2.namespace = ns.into();
    control.ros2.interfaces = vec!["127.0.0.1".parse().unwrap()];
    control.ros2.key_file = key_file.map(Path::to_path_buf);
    let cfg = tests::write_config(&dir.join("control.toml"), &control);
    let mut c = Command::new(bin("control-node"));
    c.args(["serve", "--transport", "ros2", "--config"])
        .arg(&cfg);
    Proc::spawn(c)
}

/// A control node serving with the cell key `key`, once it says so.
fn serve_keyed(dir: &Path, ns: &str, key: &Path) -> Proc {
    let mut control = serve(dir, ns, Some(key));
    control.wait_for_line(
        "only requests signed with the cell's key",
        Duration::from_secs(30),
    );
    control
}

/// Why a learner holding `key` finds no control node of its cell in `ns`.
fn refused_at_connect(ns: &str, key: &Path) -> String {
    match Ros2Client::connect(&config(ns, Some(key)), Duration::from_secs(4)) {
        Ok(_) => panic!(
            "a learner with {} took this control node for its cell's",
            key.display()
        ),
        Err(e) => e.to_string(),
    }
}

fn config(ns: &str, key_file: Option<&Path>) -> Ros2Config {
    Ros2Config {
        key_file: key_file.map(Path::to_path_buf),
        ..Ros2Config::loopback(test_ros_domain(), ns)
    }
}

fn capture(c: &mut Ros2Client, viewpoint_id: u32) -> Result<u64, ControlError> {
    let r = c.call(
        &Request::MoveAndCapture(MoveAndCapture {
            viewpoint_id,
            timeout_ms: 20_000,
        }),
        Duration::from_secs(20),
    )?;
    match r.reply? {
        Reply::Captured(m) => Ok(m.sequence),
        other => panic!("{other:?}"),
    }
}

/// A peer on the domain that writes `Control` requests itself, as anyone
/// on the arm LAN can, and reads the heartbeat and the replies.
struct Peer {
    requests: ros2_client::Publisher<ServiceSample<ControlRequest>>,
    replies: ros2_client::Subscription<ServiceSample<ControlResponse>>,
    heartbeat: ros2_client::Subscription<Heartbeat>,
    _node: ros2_client::Node,
    sequence: u32,
}

impl Peer {
    fn join(config: &Ros2Config) -> Peer {
        let (context, mut node) = protocol::ros2::join(config, "peer").unwrap();
        let (rq, rr) =
            protocol::ros2::service_topics(&context, config, protocol::ros2::ServiceEnd::Client)
                .unwrap();
        let qos = protocol::ros2::reliable(8);
        let requests = node.create_publisher(&rq, Some(qos.clone())).unwrap();
        let replies = node.create_subscription(&rr, Some(qos)).unwrap();
        let heartbeat = protocol::ros2::subscription(
            &mut node,
            &format!("{}/heartbeat", config.namespace),
            ("prefview_interfaces", "Heartbeat"),
            protocol::ros2::best_effort(),
        )
        .unwrap();
        Peer {
            requests,
            replies,
            heartbeat,
            _node: node,
            sequence: 0,
        }
    }

    /// The first heartbeat heard from now on that `ok` accepts (10 s at most).
    fn beat(&mut self, ok: impl Fn(&Heartbeat) -> bool) -> Heartbeat {
        while let Ok(Some(_)) = self.heartbeat.take() {}
        let deadline = Instant::now() + Duration::from_secs(10);
        while Instant::now() < deadline {
            while let Ok(Some((b, _))) = self.heartbeat.take() {
                if ok(&b) {
                    return b;
                }
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        panic!("no such heartbeat within 10 s");
    }

    /// Sends `r` (resending it until the control node has matched us, as a
    /// learner does) and returns the reply, or `None` when none comes in `wait`.
    fn send(&mut self, r: &ControlRequest, wait: Duration) -> Option<ControlResponse> {
        self.sequence += 1;
        let sample = ServiceSample {
            header: ServiceHeader {
                guid_second_half: [9; 8],
                sequence_number_high: 0,
                sequence_number_low: self.sequence,
            },
            body: r.clone(),
        };
        let deadline = Instant::now() + wait;
        let mut sent = Instant::now() - Duration::from_secs(1);
        while Instant::now() < deadline {
            // Until the control node has matched us a sample can be lost:
            // say it again each second, as a learner does (a resend is not served twice).
            if sent.elapsed() >= Duration::from_secs(1) {
                self.requests.publish(sample.clone()).unwrap();
                sent = Instant::now();
            }
            while let Ok(Some((s, _))) = self.replies.take() {
                if s.body.client_id == r.client_id && s.body.request_id == r.request_id {
                    return Some(s.body);
                }
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        None
    }
}

fn request(client_id: u64, request_id: u64, what: &str, viewpoint_id: u32) -> ControlRequest {
    ControlRequest {
        client_id,
        request_id,
        request: what.into(),
        viewpoint_id,
        timeout_ms: 20_000,
        auth: vec![],
    }
}

fn unauthorized(r: &ControlResponse) -> String {
    assert!(!r.ok, "{r:?}");
    let e: ControlError = postcard::from_bytes(&r.reply).unwrap();
    assert!(matches!(e, ControlError::Unauthorized { .. }), "{e:?}");
    e.to_string()
}

#[test]
fn only_a_learner_with_the_cells_key_moves_the_arm_and_replays_are_refused() {
    let dir = tempdir("auth");
    let cell = key(&dir, "cell.key");
    let other = key(&dir, "other.key");
    let ns = unique_namespace("auth");
    let mut control = serve_keyed(&dir, &ns, &cell);

    // The learner with the key: served.
    let mut learner =
        Ros2Client::connect(&config(&ns, Some(&cell)), Duration::from_secs(20)).unwrap();
    // Sequence numbers count the control node's captures from 0.
    assert_eq!(capture(&mut learner, 0).unwrap(), 0);

    // A learner without a key: refused, named.
    let mut c = Ros2Client::connect(&config(&ns, None), Duration::from_secs(20)).unwrap();
    let e = capture(&mut c, 1).expect_err("no key").to_string();
    assert!(
        e.contains("not authorised") && e.contains("it is not signed"),
        "{e}"
    );
    // One with another cell's key does not take this control node's
    // heartbeats for its cell's: it never sends, and says why.
    let e = refused_at_connect(&ns, &other);
    assert!(
        e.contains("do not verify under this learner's key") && e.contains("another cell's key"),
        "{e}"
    );
    // Nothing moved: the next capture is the second.
    assert_eq!(capture(&mut learner, 2).unwrap(), 1);

    // The learner lets go of the arm, so another key holder may take it.
    let released = learner
        .call(&Request::Release, Duration::from_secs(10))
        .unwrap();
    assert!(matches!(released.reply, Ok(Reply::Released { held: true })));

    // A peer writing its own requests, signed with the key, for this instance.
    let keys = CellKeys::load(&cell).unwrap();
    let mut peer = Peer::join(&config(&ns, None));
    let beat = peer.beat(|_| true);
    let served = beat.requests_received;
    let sign = |mut r: ControlRequest, instance: u64| {
        r.auth = keys.sign(instance, &r.fields());
        r
    };
    let recorded = sign(request(77, 1, "move_and_capture", 3), beat.instance_id);
    let reply = peer
        .send(&recorded, Duration::from_secs(20))
        .expect("a signed request is served");
    assert!(reply.ok, "{reply:?}");

    // The same bytes again (a replay of what was seen on the wire): not served.
    assert!(peer.send(&recorded, Duration::from_secs(2)).is_none());
    // A changed field under the recorded tag: refused.
    let mut changed = recorded.clone();
    changed.viewpoint_id = 4;
    changed.request_id = 2;
    let e = unauthorized(&peer.send(&changed, Duration::from_secs(10)).unwrap());
    assert!(e.contains("does not verify"), "{e}");
    // Ids further on, then one from below them: refused, with an error reply.
    let width = protocol::auth::ReplayWindow::WIDTH;
    for id in 100..=100 + width {
        let r = sign(request(77, id, "ping", 0), beat.instance_id);
        assert!(peer.send(&r, Duration::from_secs(10)).unwrap().ok);
    }
    let old = sign(request(77, 5, "move_and_capture", 4), beat.instance_id);
    let e = unauthorized(&peer.send(&old, Duration::from_secs(10)).unwrap());
    assert!(e.contains("below 164") && e.contains("never served"), "{e}");
    control.wait_for_line("never served", Duration::from_secs(5));
    // A signed move held back from the wire while a later request went
    // through, then delivered: refused.
    let held = sign(request(77, 200, "move_and_capture", 4), beat.instance_id);
    let later = sign(request(77, 201, "ping", 0), beat.instance_id);
    assert!(peer.send(&later, Duration::from_secs(10)).unwrap().ok);
    let e = unauthorized(&peer.send(&held, Duration::from_secs(10)).unwrap());
    assert!(e.contains("held back"), "{e}");
    // An id far in the future (ids are a learner's microsecond clock at
    // start): refused, and the learner's ids go on being served.
    let far = sign(request(77, u64::MAX / 2, "ping", 0), beat.instance_id);
    let e = unauthorized(&peer.send(&far, Duration::from_secs(10)).unwrap());
    assert!(e.contains("ahead of this host's clock"), "{e}");
    let r = sign(request(77, 1000, "release", 0), beat.instance_id);
    assert!(peer.send(&r, Duration::from_secs(10)).unwrap().ok);

    // Served: the recorded move once, the pings, the later ping, the
    // release; nothing else.
    let expected = served + 1 + (width + 1) + 1 + 1;
    let after = peer.beat(|b| b.requests_received >= expected);
    assert_eq!(after.requests_received, expected);
    assert_eq!(
        capture(&mut learner, 5).unwrap(),
        3,
        "the replays moved the arm"
    );

    // After a restart the recorded request is refused: another instance.
    drop(learner);
    let (_, out) = {
        control.signal(libc::SIGTERM);
        control.finish(Duration::from_secs(20))
    };
    assert!(out.contains("refused"), "{out}");
    let control = serve_keyed(&dir, &ns, &cell);
    peer.beat(|b| b.instance_id != beat.instance_id);
    let e = unauthorized(
        &peer
            .send(&recorded, Duration::from_secs(20))
            .expect("refused, not dropped"),
    );
    assert!(
        e.contains("recorded before this control node started"),
        "{e}"
    );
    let now = peer.beat(|b| b.instance_id != beat.instance_id);
    assert_eq!(now.requests_received, 0, "the restarted node served it");
    control.signal(libc::SIGTERM);
    let (_, out) = control.finish(Duration::from_secs(20));
    assert!(
        out.contains("request 'move_and_capture' refused") && out.contains("the arm does not move"),
        "{out}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// Issue 35, finding 3: an unsigned request with a learner's client id and
/// its next request id drew an `Unauthorized` reply under those ids, which
/// the learner took as the answer to its own (signed) request, ending its
/// session. The learner holds such a refusal while the control node's
/// heartbeat may still show its own request accepted, and then ignores it.
#[test]
fn a_refusal_drawn_under_a_learners_ids_by_another_peer_does_not_end_its_call() {
    let dir = tempdir("auth-forged-refusal");
    let cell = key(&dir, "cell.key");
    let ns = unique_namespace("auth-forged");
    let mut control = serve_keyed(&dir, &ns, &cell);
    let mut learner =
        Ros2Client::connect(&config(&ns, Some(&cell)), Duration::from_secs(20)).unwrap();
    assert_eq!(capture(&mut learner, 0).unwrap(), 0);
    // The heartbeat names the learner and its last request id: all anyone
    // on the LAN needs to aim at its next one.
    let mut peer = Peer::join(&config(&ns, None));
    let beat = peer.beat(|b| b.last_client_id != 0);
    let forged = request(
        beat.last_client_id,
        beat.last_request_id + 1,
        "move_and_capture",
        1,
    );
    let refusal = peer
        .send(&forged, Duration::from_secs(10))
        .expect("the control node answers the unsigned request");
    assert!(unauthorized(&refusal).contains("not signed"));
    // The learner's next call carries exactly those ids: served all the same.
    assert_eq!(
        capture(&mut learner, 1).expect("the forged refusal is not this call's answer"),
        1
    );
    control.poll_lines();
}

/// Issue 35, finding 3: replies and heartbeats were unsigned. Anyone on the
/// LAN could publish a `Captured` reply under a learner's ids (in the
/// heartbeat) and have its image and pose taken and cached, or a heartbeat
/// with another instance id and have the learner sign for a control node
/// that is not there. A peer with no key forges both at 50 Hz while a
/// learner with the key captures: every capture is the control node's, no
/// call fails, and once the control node has stopped the forged
/// heartbeats do not keep it alive for the learner.
#[test]
fn forged_replies_and_heartbeats_are_dropped_and_end_nothing() {
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::{Arc, Mutex};
    let dir = tempdir("auth-forged-replies");
    let cell = key(&dir, "cell.key");
    let other = CellKeys::load(&key(&dir, "other.key")).unwrap();
    let ns = unique_namespace("auth-forged-replies");
    let control = serve_keyed(&dir, &ns, &cell);
    let mut learner =
        Ros2Client::connect(&config(&ns, Some(&cell)), Duration::from_secs(20)).unwrap();
    let first = learner
        .call(
            &Request::MoveAndCapture(MoveAndCapture {
                viewpoint_id: 0,
                timeout_ms: 20_000,
            }),
            Duration::from_secs(20),
        )
        .unwrap();
    let genuine = first.image.expect("a capture has an image").layout();

    let stop = Arc::new(AtomicBool::new(false));
    let forged_ids = Arc::new(Mutex::new(std::collections::BTreeSet::new()));
    let forger = {
        let (stop, forged_ids, ns) = (stop.clone(), forged_ids.clone(), ns.clone());
        std::thread::spawn(move || {
            let config = config(&ns, None);
            let (context, mut node) = protocol::ros2::join(&config, "forger").unwrap();
            let (_, rr) = protocol::ros2::service_topics(
                &context,
                &config,
                protocol::ros2::ServiceEnd::Server,
            )
            .unwrap();
            let replies: ros2_client::Publisher<ServiceSample<ControlResponse>> = node
                .create_publisher(&rr, Some(protocol::ros2::reliable(8)))
                .unwrap();
            let beats: ros2_client::Publisher<Heartbeat> = protocol::ros2::publisher(
                &mut node,
                &format!("{ns}/heartbeat"),
                ("prefview_interfaces", "Heartbeat"),
                protocol::ros2::best_effort(),
            )
            .unwrap();
            let heard = protocol::ros2::subscription::<Heartbeat>(
                &mut node,
                &format!("{ns}/heartbeat"),
                ("prefview_interfaces", "Heartbeat"),
                protocol::ros2::best_effort(),
            )
            .unwrap();
            let mut last: Option<Heartbeat> = None;
            let mut n = 0u32;
            while !stop.load(Ordering::Relaxed) {
                while let Ok(Some((b, _))) = heard.take() {
                    // Only the control node's own (signed) beats say where
                    // the learner is.
                    if forge::is_genuine(&b) {
                        last = Some(b);
                    }
                }
                if let Some(b) = &last {
                    for viewpoint_id in 1..=3 {
                        for forged in forge::captured_replies(b, viewpoint_id, &mut n) {
                            let _ = replies.publish(forged);
                        }
                    }
                    forged_ids.lock().unwrap().insert(b.last_request_id + 1);
                    // Another instance, fresh: unsigned, and signed by another cell.
                    let mut beat = forge::other_instance(b);
                    let _ = beats.publish(beat.clone());
                    beat.auth = other.sign_beat(beat.instance_id, &beat.digest());
                    let _ = beats.publish(beat);
                }
                std::thread::sleep(Duration::from_millis(20));
            }
        })
    };
    // Waits until the forger has aimed at `n` request ids (it reads them
    // off the control node's heartbeat: the learner's last id + 1).
    let aimed_at = |n: usize| {
        let deadline = Instant::now() + Duration::from_secs(20);
        while forged_ids.lock().unwrap().len() < n {
            assert!(
                Instant::now() < deadline,
                "the forger never aimed at {n} ids"
            );
            std::thread::sleep(Duration::from_millis(10));
        }
    };
    aimed_at(1);
    // The forger's writers are matched by the learner's readers.
    std::thread::sleep(Duration::from_secs(2));
    let mut used = vec![];
    for viewpoint_id in 1..=3 {
        // Forged answers to this very request are already on the wire.
        aimed_at(viewpoint_id as usize);
        std::thread::sleep(Duration::from_millis(100));
        let r = learner
            .call(
                &Request::MoveAndCapture(MoveAndCapture {
                    viewpoint_id,
                    timeout_ms: 20_000,
                }),
                Duration::from_secs(20),
            )
            .unwrap_or_else(|e| panic!("capture {viewpoint_id} ended by a forgery: {e}"));
        let Ok(Reply::Captured(m)) = r.reply else {
            panic!("{:?}", r.reply)
        };
        assert_eq!(
            (m.sequence, m.viewpoint_id),
            (viewpoint_id as u64, viewpoint_id),
            "a forged capture was taken"
        );
        assert_ne!(m.world_from_camera.translation, forge::FORGED_TRANSLATION);
        assert_eq!(r.image.unwrap().layout(), genuine);
        used.push(m.sequence);
    }
    // The forger aimed at the ids the learner then used (read off the heartbeat).
    let aimed = forged_ids.lock().unwrap().len();
    assert!(aimed >= 3, "the forger aimed at {aimed} request ids");

    // The control node stops; the forged beats go on: the learner hears no
    // control node, and says what it dropped.
    control.signal(libc::SIGTERM);
    let _ = control.finish(Duration::from_secs(20));
    let e = learner
        .call(&Request::Ping, Duration::from_secs(10))
        .expect_err("no control node");
    assert!(e.is_peer_gone(), "{e}");
    let e = e.to_string();
    assert!(
        e.contains("no heartbeat") && e.contains("were dropped (the last: a "),
        "{e}"
    );
    stop.store(true, Ordering::Relaxed);
    forger.join().unwrap();
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_key_file_others_can_read_is_refused_at_start_naming_the_fix() {
    use std::os::unix::fs::PermissionsExt;
    let dir = tempdir("auth-mode");
    let cell = key(&dir, "cell.key");
    std::fs::set_permissions(&cell, std::fs::Permissions::from_mode(0o644)).unwrap();
    let (status, out) =
        serve(&dir, &unique_namespace("authmode"), Some(&cell)).finish(Duration::from_secs(30));
    assert_eq!(status.code(), Some(2), "{out}");
    assert!(
        out.contains("can be read by everyone") && out.contains("chmod 600"),
        "{out}"
    );
    // keygen never overwrites a key.
    let again = Command::new(bin("control-node"))
        .args(["keygen", "--out"])
        .arg(&cell)
        .output()
        .unwrap();
    assert!(!again.status.success());
    // Without a key the control node warns that anyone may move the arm,
    // and a learner with a key does not take it for its cell's.
    let ns = unique_namespace("authnone");
    let mut open = serve(&dir, &ns, None);
    open.wait_for_line("WITHOUT authentication", Duration::from_secs(30));
    let learner_key = key(&dir, "learner.key");
    let e = refused_at_connect(&ns, &learner_key);
    assert!(
        e.contains("it is not signed") && e.contains("runs without ros2.key_file"),
        "{e}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
