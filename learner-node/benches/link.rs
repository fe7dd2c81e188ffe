//! Link benchmark with and without the session recording: captures between
//! two processes over iceoryx2 (the real `ControlClient` / `serve` path, the
//! pattern service on the control side), once as they come and once with
//! every capture recorded to an MCAP file by the learner's [`Recorder`] —
//! image, ROI mask, camera info, joint states, tf, pose and the action record,
//! flushed to the OS capture by capture as in a session.
//!
//! `cargo bench -p learner-node --bench link` prints one JSON object per line
//! with the keys of `cargo bench -p protocol --bench link` (`transport, width,
//! height, p50_us, p99_us, fps, lost`) plus `recording` and `mb_per_s`, then
//! the frames/s ratio.

use std::io::{BufRead, BufReader, Write};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use learner_node::record::Recorder;
use protocol::shm::{ShmClient, ShmConfig, ShmServer};
use protocol::{serve, ControlClient, ServeOptions, Timeouts};
use test_support::PatternService;

const WARMUP: usize = 50;
const ROUNDS: usize = 600;

struct Peer(Child);
impl Drop for Peer {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn main() {
    if let Ok(prefix) = std::env::var("PREFVIEW_LINK_SERVE") {
        let server = ShmServer::bind(&ShmConfig::new(&prefix)).expect("bind");
        println!("ready");
        std::io::stdout().flush().unwrap();
        let _ = serve(
            server,
            &mut PatternService::default(),
            &ServeOptions::default(),
        );
        return;
    }
    let prefix = format!("prefview-bench/record-{}", std::process::id());
    let mut child = Command::new(std::env::current_exe().unwrap())
        .env("PREFVIEW_LINK_SERVE", &prefix)
        .stdout(Stdio::piped())
        .spawn()
        .expect("spawn the serving peer");
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    assert_eq!(line.trim(), "ready");
    let _peer = Peer(child);
    let transport =
        ShmClient::connect(&ShmConfig::new(&prefix), Duration::from_secs(10)).expect("connect");
    let mut client = ControlClient::new(transport, Timeouts::default());
    let description = client.describe().expect("describe");
    let names: Vec<String> = description.joints.iter().map(|j| j.name.clone()).collect();
    let dir = std::env::temp_dir().join(format!("prefview-bench-record-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();

    let mut fps = Vec::new();
    for recording in [false, true] {
        let mut recorder = recording.then(|| {
            let p = dir.join("bench.mcap");
            let _ = std::fs::remove_file(&p);
            Recorder::open(&p).expect("recorder")
        });
        let vp = 0; // 640×480 rgb8 with a mono8 mask
        let one = |client: &mut ControlClient<ShmClient>,
                   recorder: &mut Option<Recorder>|
         -> Option<(u32, u32)> {
            let c = client.move_and_capture(vp).ok()?;
            if let Some(r) = recorder.as_mut() {
                r.capture(&c, 0, &names, &description.intrinsics).ok()?;
            }
            Some((c.image.width, c.image.height))
        };
        for _ in 0..WARMUP {
            one(&mut client, &mut recorder);
        }
        let start_bytes = recorder.as_ref().map(|r| r.bytes_written).unwrap_or(0);
        let mut rtt = Vec::with_capacity(ROUNDS);
        let (mut lost, mut size) = (0, (0, 0));
        let wall = Instant::now();
        for _ in 0..ROUNDS {
            let t = Instant::now();
            match one(&mut client, &mut recorder) {
                Some(s) => {
                    size = s;
                    rtt.push(t.elapsed().as_secs_f64() * 1e6);
                }
                None => lost += 1,
            }
        }
        let wall = wall.elapsed().as_secs_f64();
        let bytes = recorder.as_ref().map(|r| r.bytes_written).unwrap_or(0) - start_bytes;
        if let Some(r) = recorder {
            r.finish().expect("finish");
        }
        rtt.sort_by(f64::total_cmp);
        let pick = |q: f64| rtt[((rtt.len() - 1) as f64 * q).round() as usize];
        let f = ROUNDS as f64 / wall;
        fps.push(f);
        println!(
            "{}",
            serde_json::json!({"transport": "iceoryx2", "recording": recording,
                "width": size.0, "height": size.1,
                "p50_us": (pick(0.5) * 10.0).round() / 10.0, "p99_us": (pick(0.99) * 10.0).round() / 10.0,
                "fps": f.round(), "lost": lost,
                "mb_per_s": ((bytes as f64 / wall / 1e6) * 10.0).round() / 10.0})
        );
    }
    println!(
        "{}",
        serde_json::json!({"ratio": "fps with recording / fps without", "value": ((fps[1] / fps[0]) * 1000.0).round() / 1000.0})
    );
    let _ = std::fs::remove_dir_all(&dir);
}
