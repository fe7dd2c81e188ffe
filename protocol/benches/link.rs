//! Link benchmark: captures between two processes over iceoryx2 (through the
//! real `ControlClient` / `serve` path) and, side by side, over a TCP loopback
//! connection that copies the same bytes (the stand-in for the paper's FTP
//! link between its two servers).
//!
//! `cargo bench -p protocol --bench link` prints one JSON object per line:
//! `transport, width, height, p50_us, p99_us, fps, lost`, then the ratios.
//!
//! ROS 2 rows (640×480 rgb8 + nothing else, the `Ros2Client` / `Ros2Server`
//! path): `ros2-loopback` and `ros2-veth` (two network namespaces joined by a
//! veth pair, made for the run; skipped with a message where that cannot be
//! made) ask at the camera's 30 Hz; `ros2-loopback-unpaced` back to back.
//!
//! On iceoryx2 the control node renders straight into the loaned shared
//! memory, so the bench's service writes only a frame counter into a frame
//! that is already there; the TCP server sends a pre-rendered frame of the
//! same size, and the client reads every byte of it.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{TcpListener, TcpStream};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use protocol::ros2::{Ros2Client, Ros2Config, Ros2Server};
use protocol::shm::{ShmClient, ShmConfig, ShmServer};
use protocol::{
    serve, ArmState, CameraIntrinsics, CaptureMeta, CapturePurpose, ControlClient, ControlError,
    ControlService, Description, Encoding, FrameSink, ImageLayout, MoveAndCapture, Pose,
    ServeOptions, Timeouts,
};
use test_support::netns::NetPair;

const SIZES: [(u32, u32); 2] = [(640, 480), (1280, 720)];
const WARMUP: usize = 200;
const ROUNDS: usize = 3000;

/// Serves frames whose size the viewpoint id selects (index into SIZES).
struct FrameService {
    sequence: u64,
}

impl ControlService for FrameService {
    fn describe(&mut self) -> Result<Description, ControlError> {
        Ok(Description {
            arm: "bench".into(),
            backend: "bench".into(),
            scene: "bench".into(),
            joints: vec![],
            intrinsics: CameraIntrinsics::D435I_640X480,
            candidates: vec![],
            evaluation: vec![],
            path_cost_m: vec![],
            candidates_rejected: 0,
        })
    }
    fn move_and_capture(
        &mut self,
        r: &MoveAndCapture,
        frame: &mut dyn FrameSink,
    ) -> Result<CaptureMeta, ControlError> {
        let (w, h) = SIZES[r.viewpoint_id as usize];
        let b = frame.buffers(ImageLayout::packed(w, h, Encoding::Rgb8), None)?;
        b.image[..8].copy_from_slice(&self.sequence.to_le_bytes());
        self.sequence += 1;
        Ok(CaptureMeta {
            sequence: self.sequence - 1,
            viewpoint_id: r.viewpoint_id,
            purpose: CapturePurpose::Train,
            stamp_ns: 0,
            world_from_camera: Pose::IDENTITY,
            joint_positions: vec![0.0; 6],
            path_length_m: 0.0,
            move_duration_s: 0.0,
        })
    }
    fn hold(&mut self) -> Result<ArmState, ControlError> {
        Ok(ArmState {
            joint_positions: vec![],
            world_from_camera: Pose::IDENTITY,
        })
    }
    fn home(&mut self) -> Result<ArmState, ControlError> {
        self.hold()
    }
}

struct Stats {
    transport: String,
    width: u32,
    height: u32,
    p50_us: f64,
    p99_us: f64,
    fps: f64,
    lost: usize,
}

fn stats(
    transport: &str,
    (width, height): (u32, u32),
    mut rtt_us: Vec<f64>,
    wall: Duration,
    lost: usize,
) -> Stats {
    rtt_us.sort_by(f64::total_cmp);
    let pick = |q: f64| rtt_us[((rtt_us.len() - 1) as f64 * q).round() as usize];
    Stats {
        transport: transport.to_string(),
        width,
        height,
        p50_us: pick(0.5),
        p99_us: pick(0.99),
        fps: ROUNDS as f64 / wall.as_secs_f64(),
        lost,
    }
}

fn print(s: &Stats) {
    println!(
        "{}",
        serde_json::json!({"transport": s.transport, "width": s.width, "height": s.height,
            "p50_us": (s.p50_us * 10.0).round() / 10.0, "p99_us": (s.p99_us * 10.0).round() / 10.0,
            "fps": s.fps.round(), "lost": s.lost})
    );
}

struct Peer(Child);
impl Drop for Peer {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn spawn_peer(role: &str, arg: &str) -> (Peer, String) {
    spawn_peer_in(None, role, &[arg])
}

/// The bench binary again as a peer, inside network namespace `ns` when given.
fn spawn_peer_in(ns: Option<&str>, role: &str, args: &[&str]) -> (Peer, String) {
    let exe = std::env::current_exe().unwrap();
    let mut cmd = match ns {
        Some(ns) => {
            let mut c = Command::new("ip");
            c.args(["netns", "exec", ns]).arg(&exe);
            c
        }
        None => Command::new(&exe),
    };
    let mut child = cmd
        .env("PREFVIEW_LINK_ROLE", role)
        .args(args)
        .stdout(Stdio::piped())
        .spawn()
        .expect("spawn bench peer");
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    (Peer(child), line.trim().to_string())
}

fn bench_shm() -> Vec<Stats> {
    let prefix = format!("prefview-bench/link-{}", std::process::id());
    let (_peer, ready) = spawn_peer("shm", &prefix);
    assert_eq!(ready, "ready");
    let transport =
        ShmClient::connect(&ShmConfig::new(&prefix), Duration::from_secs(10)).expect("connect");
    let mut client = ControlClient::new(
        transport,
        Timeouts {
            move_and_capture: Duration::from_secs(1),
            ..Timeouts::default()
        },
    );
    SIZES
        .iter()
        .enumerate()
        .map(|(i, &size)| {
            let mut rtt = Vec::with_capacity(ROUNDS);
            let mut lost = 0;
            for _ in 0..WARMUP {
                let _ = client.move_and_capture(i as u32);
            }
            let wall = Instant::now();
            for _ in 0..ROUNDS {
                let t = Instant::now();
                match client.move_and_capture(i as u32) {
                    Ok(c)
                        if c.image.data[..8] == c.meta.sequence.to_le_bytes()
                            && c.image.data.len() == (size.0 * size.1 * 3) as usize =>
                    {
                        rtt.push(t.elapsed().as_secs_f64() * 1e6)
                    }
                    _ => lost += 1,
                }
            }
            stats("iceoryx2", size, rtt, wall.elapsed(), lost)
        })
        .collect()
}

fn bench_tcp() -> Vec<Stats> {
    let (_peer, port) = spawn_peer("tcp", "");
    let mut s = TcpStream::connect(format!("127.0.0.1:{port}")).expect("connect tcp");
    s.set_nodelay(true).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(1))).unwrap();
    SIZES
        .iter()
        .enumerate()
        .map(|(i, &size)| {
            let len = (size.0 * size.1 * 3) as usize;
            let mut buf = vec![0u8; len];
            let mut rtt = Vec::with_capacity(ROUNDS);
            let mut lost = 0;
            let one = |seq: u64, s: &mut TcpStream, buf: &mut [u8]| -> bool {
                let mut req = [0u8; 16];
                req[..8].copy_from_slice(&seq.to_le_bytes());
                req[8..].copy_from_slice(&(i as u64).to_le_bytes());
                s.write_all(&req).is_ok()
                    && s.read_exact(buf).is_ok()
                    && buf[..8] == seq.to_le_bytes()
            };
            for k in 0..WARMUP {
                one(k as u64, &mut s, &mut buf);
            }
            let wall = Instant::now();
            for k in 0..ROUNDS {
                let t = Instant::now();
                if one((WARMUP + k) as u64, &mut s, &mut buf) {
                    rtt.push(t.elapsed().as_secs_f64() * 1e6);
                } else {
                    lost += 1;
                }
            }
            stats("tcp-copy", size, rtt, wall.elapsed(), lost)
        })
        .collect()
}

const ROS_FRAMES: usize = 300;

/// 640×480 captures over ROS 2, one every `period` (zero: back to back).
fn ros2_rows(label: &str, client: &mut ControlClient<Ros2Client>, period: Duration) -> Stats {
    let size = SIZES[0];
    for _ in 0..20 {
        let _ = client.move_and_capture(0);
    }
    let mut rtt = Vec::with_capacity(ROS_FRAMES);
    let mut lost = 0;
    let wall = Instant::now();
    for k in 0..ROS_FRAMES {
        let due = wall + period * k as u32;
        if let Some(d) = due.checked_duration_since(Instant::now()) {
            std::thread::sleep(d);
        }
        let t = Instant::now();
        match client.move_and_capture(0) {
            Ok(c)
                if c.image.data[..8] == c.meta.sequence.to_le_bytes()
                    && c.image.data.len() == (size.0 * size.1 * 3) as usize =>
            {
                rtt.push(t.elapsed().as_secs_f64() * 1e6)
            }
            _ => lost += 1,
        }
    }
    let mut s = stats(label, size, rtt, wall.elapsed(), lost);
    s.fps = ROS_FRAMES as f64 / wall.elapsed().as_secs_f64();
    s
}

fn ros2_client(config: &Ros2Config) -> ControlClient<Ros2Client> {
    ControlClient::new(
        Ros2Client::connect(config, Duration::from_secs(20)).expect("connect over ROS 2"),
        Timeouts {
            move_and_capture: Duration::from_secs(2),
            ..Timeouts::default()
        },
    )
}

fn bench_ros2() -> Vec<Stats> {
    let camera = Duration::from_secs_f64(1.0 / 30.0);
    let domain = (100 + std::process::id() % 100).to_string();
    let ns = format!("/prefview_bench_{}", std::process::id());
    let (_peer, ready) = spawn_peer_in(None, "ros2", &[&domain, &ns, "127.0.0.1"]);
    assert_eq!(ready, "ready");
    let config = Ros2Config::loopback(domain.parse().unwrap(), ns.as_str());
    let mut client = ros2_client(&config);
    let mut out = vec![
        ros2_rows("ros2-loopback", &mut client, camera),
        ros2_rows("ros2-loopback-unpaced", &mut client, Duration::ZERO),
    ];
    drop(client);
    drop(_peer);
    match NetPair::create("b") {
        Err(e) => eprintln!("ros2-veth skipped: cannot make two network namespaces here ({e})"),
        Ok(pair) => {
            let (_peer, ready) =
                spawn_peer_in(Some(&pair.a), "ros2", &[&domain, &ns, &pair.addr_a]);
            assert_eq!(ready, "ready");
            // The client side runs in the other namespace: this binary once more.
            let (_client, line) = spawn_peer_in(
                Some(&pair.b),
                "ros2-veth-client",
                &[&domain, &ns, &pair.addr_b],
            );
            let v: serde_json::Value = serde_json::from_str(&line).expect("client row");
            out.push(Stats {
                transport: "ros2-veth".into(),
                width: SIZES[0].0,
                height: SIZES[0].1,
                p50_us: v["p50_us"].as_f64().unwrap(),
                p99_us: v["p99_us"].as_f64().unwrap(),
                fps: v["fps"].as_f64().unwrap(),
                lost: v["lost"].as_u64().unwrap() as usize,
            });
        }
    }
    out
}

fn ros2_config_from_args() -> Ros2Config {
    let a: Vec<String> = std::env::args().skip(1).collect();
    let mut c = Ros2Config::new(a[0].parse().unwrap(), a[1].as_str());
    c.only_networks = vec![a[2].parse().unwrap()];
    // A fourth argument: the cell key file (authenticated requests).
    c.key_file = a.get(3).filter(|k| !k.starts_with("--")).map(Into::into);
    c
}

const PINGS: usize = 2000;
/// Rounds of each configuration, taken in turn (off, on, off, on, ...), so
/// that a change in the machine's load falls on both alike.
const AUTH_ROUNDS: usize = 5;

/// `PINGS` small requests back to back (`ping`): what signing and verifying
/// each request costs shows here, not behind a 900 KB image. Requests per
/// second and the round trips (µs).
fn ping_round(client: &mut ControlClient<Ros2Client>) -> (f64, Vec<f64>) {
    let mut rtt = Vec::with_capacity(PINGS);
    let wall = Instant::now();
    for _ in 0..PINGS {
        let t = Instant::now();
        client.liveness().expect("ping");
        rtt.push(t.elapsed().as_secs_f64() * 1e6);
    }
    (PINGS as f64 / wall.elapsed().as_secs_f64(), rtt)
}

/// Requests per second over ROS 2 loopback with authentication off and on
/// (a control node each, both running, measured in alternating rounds in
/// this run), and the HMAC's own cost per request (sign on the learner plus
/// verify on the control node).
fn bench_auth() -> Vec<serde_json::Value> {
    let domain = (100 + std::process::id() % 100).to_string();
    let dir = std::env::temp_dir().join(format!("prefview-bench-key-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let key = dir.join("cell.key");
    let _ = std::fs::remove_file(&key);
    protocol::auth::CellKeys::generate(&key).unwrap();
    let key_arg = key.to_string_lossy().into_owned();
    let mut peers = vec![];
    let mut clients = vec![];
    for with_key in [false, true] {
        let ns = format!("/prefview_bench_auth_{}_{with_key}", std::process::id());
        let mut args = vec![domain.as_str(), ns.as_str(), "127.0.0.1"];
        if with_key {
            args.push(&key_arg);
        }
        let (peer, ready) = spawn_peer_in(None, "ros2", &args);
        assert_eq!(ready, "ready");
        peers.push(peer);
        let mut config = Ros2Config::loopback(domain.parse().unwrap(), ns.as_str());
        config.key_file = with_key.then(|| key.clone());
        let mut client = ros2_client(&config);
        for _ in 0..200 {
            client.liveness().expect("ping");
        }
        clients.push(client);
    }
    let mut rates = [vec![], vec![]];
    let mut rtts = [vec![], vec![]];
    for _ in 0..AUTH_ROUNDS {
        for (i, client) in clients.iter_mut().enumerate() {
            let (rate, rtt) = ping_round(client);
            rates[i].push(rate);
            rtts[i].extend(rtt);
        }
    }
    let mut rows = vec![];
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    for (i, label) in ["ros2-loopback-auth-off", "ros2-loopback-auth-on"]
        .iter()
        .enumerate()
    {
        let rate = median(&mut rates[i]);
        let r = &mut rtts[i];
        r.sort_by(f64::total_cmp);
        rows.push(
            serde_json::json!({"transport": label, "request": "ping", "rounds": AUTH_ROUNDS,
            "requests_per_s_median": rate.round(),
            "requests_per_s_rounds": rates[i].iter().map(|x| x.round()).collect::<Vec<_>>(),
            "p50_us": r[r.len() / 2].round(), "p99_us": r[r.len() * 99 / 100].round()}),
        );
    }
    drop(clients);
    drop(peers);
    let keys = protocol::auth::CellKeys::load(&key).unwrap();
    let request = protocol::ros2::ControlRequest {
        client_id: 1,
        request_id: 2,
        request: "move_and_capture".into(),
        viewpoint_id: 3,
        timeout_ms: 60_000,
        auth: vec![],
    };
    let n = 100_000;
    let t = Instant::now();
    let mut ok = 0;
    for i in 0..n {
        let tag = keys.sign(i, &request.fields());
        ok += keys.verify(i, &request.fields(), &tag) as usize;
    }
    assert_eq!(ok, n as usize);
    rows.push(serde_json::json!({"hmac_sign_and_verify_us": (t.elapsed().as_secs_f64() * 1e6 / n as f64 * 100.0).round() / 100.0}));
    // A capture's reply: the control node digests and signs it, the learner
    // digests and verifies it (the pixels are hashed once per end).
    let tag = keys.sign(1, &request.fields());
    for (w, h) in [(640usize, 480usize), (1280, 720)] {
        let image = protocol::ros::RosImage {
            header: Default::default(),
            height: h as u32,
            width: w as u32,
            encoding: "rgb8".into(),
            is_bigendian: 0,
            step: (w * 3) as u32,
            data: (0..w * h * 3).map(|i| i as u8).collect(),
        };
        let mut reply = protocol::ros2::ControlResponse {
            client_id: 1,
            request_id: 2,
            ok: true,
            text: "captured".into(),
            reply: vec![0; 120],
            roi_mask: protocol::ros::RosImage {
                encoding: "mono8".into(),
                step: w as u32,
                data: vec![0; w * h],
                ..image.clone()
            },
            image,
            auth: vec![],
        };
        let n = 50;
        let t = Instant::now();
        for _ in 0..n {
            reply.auth = keys.sign_reply(0, 1, &tag, &reply.digest());
            assert!(keys.verify_reply(1, &tag, &reply.digest(), &reply.auth));
        }
        rows.push(
            serde_json::json!({"reply_sign_and_verify_ms": format!("{w}x{h} rgb8 + mono8 mask"),
            "value": (t.elapsed().as_secs_f64() * 1e3 / n as f64 * 100.0).round() / 100.0}),
        );
    }
    let rate = |i: usize| rows[i]["requests_per_s_median"].as_f64().unwrap();
    let ratio = rate(1) / rate(0);
    rows.push(serde_json::json!({"ratio": "ping requests/s (medians), auth on / off", "value": (ratio * 100.0).round() / 100.0}));
    let _ = std::fs::remove_dir_all(&dir);
    rows
}

fn serve_tcp() {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    println!("{}", listener.local_addr().unwrap().port());
    std::io::stdout().flush().unwrap();
    let (mut s, _) = listener.accept().unwrap();
    s.set_nodelay(true).unwrap();
    // Pre-rendered frames, as a file server would have them on disk/cache.
    let mut frames: Vec<Vec<u8>> = SIZES
        .iter()
        .map(|&(w, h)| (0..w * h * 3).map(|i| i as u8).collect())
        .collect();
    let mut req = [0u8; 16];
    while s.read_exact(&mut req).is_ok() {
        let size = u64::from_le_bytes(req[8..].try_into().unwrap()) as usize;
        let frame = &mut frames[size];
        frame[..8].copy_from_slice(&req[..8]);
        if s.write_all(frame).is_err() {
            break;
        }
    }
}

fn main() {
    match std::env::var("PREFVIEW_LINK_ROLE").as_deref() {
        Ok("shm") => {
            let prefix = std::env::args().nth(1).unwrap();
            let server = ShmServer::bind(&ShmConfig::new(&prefix)).expect("bind");
            println!("ready");
            std::io::stdout().flush().unwrap();
            let _ = serve(
                server,
                &mut FrameService { sequence: 0 },
                &ServeOptions::default(),
            );
            return;
        }
        Ok("tcp") => return serve_tcp(),
        Ok("ros2") => {
            let server = Ros2Server::bind(&ros2_config_from_args(), "bench_peer").expect("bind");
            println!("ready");
            std::io::stdout().flush().unwrap();
            let _ = serve(
                server,
                &mut FrameService { sequence: 0 },
                &ServeOptions::default(),
            );
            return;
        }
        Ok("ros2-veth-client") => {
            let mut client = ros2_client(&ros2_config_from_args());
            let s = ros2_rows(
                "ros2-veth",
                &mut client,
                Duration::from_secs_f64(1.0 / 30.0),
            );
            println!(
                "{}",
                serde_json::json!({"p50_us": s.p50_us, "p99_us": s.p99_us, "fps": s.fps, "lost": s.lost})
            );
            std::io::stdout().flush().unwrap();
            return;
        }
        _ => {}
    }
    // `cargo bench` passes --bench; nothing else to parse.
    // PREFVIEW_LINK_ONLY=auth: only the authentication rows (a minute).
    if std::env::var("PREFVIEW_LINK_ONLY").as_deref() == Ok("auth") {
        for row in bench_auth() {
            println!("{row}");
        }
        return;
    }
    let shm = bench_shm();
    let tcp = bench_tcp();
    let ros = bench_ros2();
    let auth = bench_auth();
    for s in shm.iter().chain(&tcp).chain(&ros) {
        print(s);
    }
    for row in &auth {
        println!("{row}");
    }
    for (a, b) in shm.iter().zip(&tcp) {
        println!(
            "{}",
            serde_json::json!({"ratio": "tcp-copy p50 / iceoryx2 p50", "width": a.width, "height": a.height,
                "value": ((b.p50_us / a.p50_us) * 10.0).round() / 10.0})
        );
    }
}
