//! The fuzz targets without libFuzzer: every seed (real messages, made here
//! from the project's own encoders), every corpus entry kept in the repo and
//! every crash ever found (`fuzz/regressions/<target>/`) goes through the same
//! target functions `cargo fuzz` runs (fuzz/src/lib.rs is compiled into this
//! test). A crash found by the fuzzer becomes a test by saving its input under
//! `fuzz/regressions/<target>/`.
//!
//! The seed set is generated: `PREFVIEW_WRITE_SEEDS=1 cargo test -p tests
//! --test system fuzz::` rewrites `fuzz/seeds/`; without it the test fails when a seed
//! in the repo no longer matches what the encoders write (the wire changed).

#[allow(dead_code)]
#[path = "../../../fuzz/src/lib.rs"]
mod targets;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use protocol::ros::{to_cdr, Header, JointState, RosImage, Time};
use protocol::ros2::{ControlRequest, ControlResponse, Heartbeat, ServiceHeader, ServiceSample};
use protocol::shm::{WireHeader, WireLayout};
use protocol::{
    ControlError, ControlService, Encoding, FrameBuffers, FrameSink, ImageLayout, Reply, Request,
};

fn fuzz_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz")
}

/// A sink that keeps nothing: the pattern service's metadata is what we want.
struct Discard(Vec<u8>, Vec<u8>);
impl FrameSink for Discard {
    fn buffers(
        &mut self,
        image: ImageLayout,
        mask: Option<ImageLayout>,
    ) -> Result<FrameBuffers<'_>, ControlError> {
        self.0 = vec![0; image.len()];
        self.1 = vec![0; mask.map_or(0, |m| m.len())];
        Ok(FrameBuffers {
            image: &mut self.0,
            mask: mask.map(|_| self.1.as_mut_slice()),
        })
    }
}

fn shm_header(
    kind: u16,
    meta_len: usize,
    image: Option<ImageLayout>,
    mask: Option<ImageLayout>,
) -> WireHeader {
    let wl = |l: Option<ImageLayout>| {
        l.map(|l| WireLayout {
            width: l.width,
            height: l.height,
            step: l.step,
            encoding: l.encoding as u32,
        })
        .unwrap_or_default()
    };
    WireHeader {
        magic: 0x5056_4957,
        version: 1,
        kind,
        request_id: 7,
        client_id: 0x1234_5678_9abc_def0,
        meta_len: meta_len as u32,
        image: wl(image),
        mask: wl(mask),
    }
}

fn small_image(w: u32, h: u32, encoding: Encoding) -> (ImageLayout, Vec<u8>) {
    let l = ImageLayout::packed(w, h, encoding);
    (l, (0..l.len()).map(|i| (i * 37) as u8).collect())
}

fn ros_image(p: Option<&(ImageLayout, Vec<u8>)>) -> RosImage {
    match p {
        Some((l, d)) => RosImage {
            header: Header::default(),
            height: l.height,
            width: l.width,
            encoding: l.encoding.ros_name().into(),
            is_bigendian: 0,
            step: l.step,
            data: d.clone(),
        },
        None => RosImage {
            header: Header::default(),
            height: 0,
            width: 0,
            encoding: String::new(),
            is_bigendian: 0,
            step: 0,
            data: vec![],
        },
    }
}

/// The seed set: real messages of each decoder's input, by target and name.
fn seeds() -> BTreeMap<&'static str, Vec<(String, Vec<u8>)>> {
    let mut service = test_support::PatternService::default();
    let description = service.describe().unwrap();
    let mut sink = Discard(vec![], vec![]);
    let captured = service
        .move_and_capture(
            &protocol::MoveAndCapture {
                viewpoint_id: 1,
                timeout_ms: 0,
            },
            &mut sink,
        )
        .unwrap();
    let requests = [
        ("describe", Request::Describe),
        (
            "move_and_capture",
            Request::MoveAndCapture(protocol::MoveAndCapture {
                viewpoint_id: 3,
                timeout_ms: 30_000,
            }),
        ),
        ("hold", Request::Hold),
        ("home", Request::Home),
        ("ping", Request::Ping),
        ("release", Request::Release),
    ];
    let image = small_image(4, 3, Encoding::Rgb8);
    let mask = small_image(4, 3, Encoding::Mono8);
    let replies: Vec<(&str, Result<Reply, ControlError>, bool)> = vec![
        (
            "description",
            Ok(Reply::Description(Box::new(description))),
            false,
        ),
        ("captured", Ok(Reply::Captured(captured)), true),
        ("released", Ok(Reply::Released { held: true }), false),
        (
            "refused",
            Err(ControlError::malformed(
                "viewpoint 999 is not one of the 24 candidates",
            )),
            false,
        ),
    ];
    let mut out: BTreeMap<&str, Vec<(String, Vec<u8>)>> = BTreeMap::new();
    for (name, r) in &requests {
        let meta = postcard::to_stdvec(r).unwrap();
        let frame = targets::join_frame(&shm_header(1, meta.len(), None, None), &meta);
        out.entry("shm_request")
            .or_default()
            .push((name.to_string(), frame));
        let ros = ServiceSample {
            header: ServiceHeader {
                guid_second_half: [1, 2, 3, 4, 5, 6, 7, 8],
                sequence_number_high: 0,
                sequence_number_low: 3,
            },
            body: ControlRequest {
                client_id: 42,
                request_id: 3,
                request: name.to_string(),
                viewpoint_id: 3,
                timeout_ms: 30_000,
                auth: vec![0xa5; 32],
            },
        };
        out.entry("ros2_request")
            .or_default()
            .push((name.to_string(), to_cdr(&ros)));
    }
    for (name, reply, with_images) in &replies {
        let meta = postcard::to_stdvec(reply).unwrap();
        let (i, m) = if *with_images {
            (Some(&image), Some(&mask))
        } else {
            (None, None)
        };
        let mut payload = vec![];
        for p in [i, m].into_iter().flatten() {
            payload.extend_from_slice(&p.1);
        }
        payload.extend_from_slice(&meta);
        let h = shm_header(2, meta.len(), i.map(|p| p.0), m.map(|p| p.0));
        out.entry("shm_response")
            .or_default()
            .push((name.to_string(), targets::join_frame(&h, &payload)));
        let (ok, bytes) = match reply {
            Ok(r) => (true, postcard::to_stdvec(r).unwrap()),
            Err(e) => (false, postcard::to_stdvec(e).unwrap()),
        };
        let ros = ServiceSample {
            header: ServiceHeader {
                guid_second_half: [1, 2, 3, 4, 5, 6, 7, 8],
                sequence_number_high: 0,
                sequence_number_low: 3,
            },
            body: ControlResponse {
                client_id: 42,
                request_id: 3,
                ok,
                text: name.to_string(),
                reply: bytes,
                image: ros_image(i),
                roi_mask: ros_image(m),
                auth: vec![],
            },
        };
        out.entry("ros2_response")
            .or_default()
            .push((name.to_string(), to_cdr(&ros)));
    }
    let beat = Heartbeat {
        stamp: Time::from_ns(1_765_000_000_123_456_789),
        node: "control_node".into(),
        instance_id: 0xfeed,
        period_ms: 200,
        last_client_id: 42,
        last_request_id: 3,
        requests_received: 3,
        auth: vec![],
    };
    out.entry("ros2_heartbeat")
        .or_default()
        .push(("beat".into(), to_cdr(&beat)));

    use control_node::driver_msgs::*;
    let names: Vec<String> = targets::UR_JOINTS.iter().map(|s| s.to_string()).collect();
    let joints = JointState {
        header: Header {
            stamp: Time::from_ns(1_765_000_000_000_000_000),
            frame_id: String::new(),
        },
        name: names.clone(),
        position: vec![0.0, -1.57, 1.2, -1.2, -1.57, 0.0],
        velocity: vec![0.0; 6],
        effort: vec![0.0; 6],
    };
    let point = JointTrajectoryPoint {
        positions: vec![0.1; 6],
        velocities: vec![0.0; 6],
        accelerations: vec![],
        effort: vec![],
        time_from_start: RosDuration::from_secs_f64(1.5),
    };
    let goal = FollowJointTrajectoryGoal {
        trajectory: RosJointTrajectory {
            header: Header::default(),
            joint_names: names.clone(),
            points: vec![point.clone(), point.clone()],
        },
        goal_tolerance: vec![JointTolerance {
            name: names[0].clone(),
            position: 0.01,
            velocity: 0.0,
            acceleration: 0.0,
        }],
        goal_time_tolerance: RosDuration::from_secs_f64(0.5),
        ..Default::default()
    };
    let feedback = FollowJointTrajectoryFeedback {
        joint_names: names,
        desired: point.clone(),
        actual: point.clone(),
        error: point,
        ..Default::default()
    };
    let result = FollowJointTrajectoryResult {
        error_code: error_code::PATH_TOLERANCE_VIOLATED,
        error_string: "shoulder_lift_joint off by 0.2 rad".into(),
    };
    let tagged = |tag: u8, bytes: Vec<u8>| [vec![tag], bytes].concat();
    let ur = out.entry("ur_messages").or_default();
    ur.push(("joint_states".into(), tagged(0, to_cdr(&joints))));
    ur.push(("result".into(), tagged(1, to_cdr(&result))));
    ur.push(("feedback".into(), tagged(2, to_cdr(&feedback))));
    ur.push(("goal".into(), tagged(3, to_cdr(&goal))));

    let web = out.entry("web_bodies").or_default();
    web.push((
        "answer".into(),
        tagged(
            0,
            br#"{"pair":"s1-r0-p2","choice":"left","key":"k-17"}"#.to_vec(),
        ),
    ));
    web.push((
        "marks".into(),
        tagged(
            1,
            br#"{"viewpoint":4,"clicks":[{"x":120.5,"y":80,"positive":true}],"key":"m-1"}"#
                .to_vec(),
        ),
    ));
    web.push((
        "preview".into(),
        tagged(2, br#"{"viewpoint":4,"clicks":[]}"#.to_vec()),
    ));
    web.push(("done".into(), tagged(3, br#"{"done":true}"#.to_vec())));

    let repo = fuzz_dir().join("..");
    let text = |p: &str| std::fs::read(repo.join(p)).unwrap();
    let cfg = out.entry("config_toml").or_default();
    cfg.push((
        "control".into(),
        tagged(0, text("learner-node/assets/demo-control.toml")),
    ));
    cfg.push((
        "learner".into(),
        tagged(1, text("learner-node/assets/demo.toml")),
    ));
    cfg.push((
        "scene".into(),
        tagged(2, text("control-node/assets/scenes/tiles-2x4.toml")),
    ));

    // A short recording, whole and cut off mid-record.
    let dir = std::env::temp_dir().join(format!("prefview-fuzz-seed-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("seed.mcap");
    let mut rec = learner_node::record::Recorder::open(&path).unwrap();
    rec.json(
        learner_node::record::SESSION_TOPIC,
        &serde_json::json!({"seed": 1, "arm": "sim"}),
    )
    .unwrap();
    rec.json(
        learner_node::record::ROUND_TOPIC,
        &serde_json::json!({"round": 0, "accuracy": 0.75}),
    )
    .unwrap();
    rec.finish().unwrap();
    let whole = std::fs::read(&path).unwrap();
    let _ = std::fs::remove_dir_all(&dir);
    let cut = whole[..whole.len() * 2 / 3].to_vec();
    let r = out.entry("record_check").or_default();
    r.push(("whole".into(), whole));
    r.push(("truncated".into(), cut));
    out
}

/// Every file in `dir`, sorted.
fn files(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .map(|d| {
            d.flatten()
                .map(|e| e.path())
                .filter(|p| p.is_file())
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    v
}

#[test]
fn the_seed_set_is_what_the_encoders_write() {
    let write = std::env::var_os("PREFVIEW_WRITE_SEEDS").is_some();
    let all = seeds();
    for (target, _) in targets::TARGETS {
        assert!(
            all.contains_key(target),
            "no seed for the fuzz target {target}"
        );
    }
    for (target, list) in &all {
        let dir = fuzz_dir().join("seeds").join(target);
        if write {
            let _ = std::fs::remove_dir_all(&dir);
            std::fs::create_dir_all(&dir).unwrap();
        }
        for (name, bytes) in list {
            let path = dir.join(name);
            if write {
                std::fs::write(&path, bytes).unwrap();
                continue;
            }
            // Recordings carry their time of writing: compare everything else.
            if *target == "record_check" {
                assert!(
                    path.is_file(),
                    "{} is missing: run PREFVIEW_WRITE_SEEDS=1 cargo test -p tests --test system fuzz::",
                    path.display()
                );
                continue;
            }
            let have = std::fs::read(&path).unwrap_or_default();
            assert!(
                have == *bytes,
                "{} is not what the encoders write now (the wire format changed?): run PREFVIEW_WRITE_SEEDS=1 cargo test -p tests --test system fuzz:: and commit fuzz/seeds",
                path.display()
            );
        }
    }
}

/// The decoders accept the real messages: a seed that is refused means the
/// target (or the decoder) no longer reads what the other end writes.
#[test]
fn every_seed_decodes() {
    let s = seeds();
    use protocol::ros2::{request_from_ros, response_from_ros};
    for (_, f) in &s["shm_request"] {
        let (h, p) = targets::split_frame(f).unwrap();
        protocol::shm::decode_request_frame(&h, p).unwrap().unwrap();
    }
    for (name, f) in &s["shm_response"] {
        let (h, p) = targets::split_frame(f).unwrap();
        let frame = protocol::shm::decode_response_frame(&h, p).unwrap();
        assert_eq!(frame.reply.is_ok(), name != "refused");
        assert_eq!(frame.image.is_some(), name == "captured");
    }
    use rustdds::no_key::DeserializerAdapter;
    let de = |b: &[u8]| {
        (
            rustdds::RepresentationIdentifier::from_bytes(&b[..2]).unwrap(),
            b[4..].to_vec(),
        )
    };
    for (_, f) in &s["ros2_request"] {
        let (r, b) = de(f);
        let s = rustdds::CDRDeserializerAdapter::<ServiceSample<ControlRequest>>::from_bytes(&b, r)
            .unwrap();
        request_from_ros(&s.body).unwrap();
    }
    for (name, f) in &s["ros2_response"] {
        let (r, b) = de(f);
        let s =
            rustdds::CDRDeserializerAdapter::<ServiceSample<ControlResponse>>::from_bytes(&b, r)
                .unwrap();
        let resp = response_from_ros(s.body, "/prefview/control").unwrap();
        assert_eq!(resp.reply.is_ok(), name != "refused");
        assert_eq!(resp.image.is_some(), name == "captured");
    }
    for (_, f) in &s["web_bodies"] {
        let body = &f[1..];
        let ok = match f[0] {
            0 => learner_node::web::bodies::answer(body).is_ok(),
            1 => learner_node::web::bodies::marks(body, true).is_ok(),
            2 => learner_node::web::bodies::marks(body, false).is_ok(),
            _ => learner_node::web::bodies::done(body).is_ok(),
        };
        assert!(ok, "{}", String::from_utf8_lossy(body));
    }
    use startup::TomlConfig;
    for (name, f) in &s["config_toml"] {
        let text = std::str::from_utf8(&f[1..]).unwrap();
        let origin = Path::new("seed.toml");
        match f[0] {
            0 => control_node::config::Config::parse(text, origin).map(|_| ()),
            1 => learner_node::config::Config::parse(text, origin).map(|_| ()),
            _ => control_node::scene::SceneFile::parse(text, "seed.toml").map(|_| ()),
        }
        .unwrap_or_else(|e| panic!("{name}: {e:#}"));
    }
    let whole = &s["record_check"][0].1;
    let rec = learner_node::record::read_bytes(Path::new("seed.mcap"), whole.clone()).unwrap();
    assert!(rec.complete && rec.messages.len() >= 2);
}

/// The seeds, the corpus kept in the repo and every crash found, through the
/// targets (their assertions included).
#[test]
fn seeds_corpus_and_regressions_replay_without_a_crash() {
    let mut replayed = 0;
    for (target, run) in targets::TARGETS {
        for kind in ["seeds", "corpus", "regressions"] {
            for path in files(&fuzz_dir().join(kind).join(target)) {
                let data = std::fs::read(&path).unwrap();
                assert!(capped(run, &data), "{target} crashes on {}", path.display());
                replayed += 1;
            }
        }
    }
    assert!(
        replayed >= 30,
        "only {replayed} inputs replayed: is fuzz/seeds there?"
    );
}

/// The fuzz targets' allocator while a target runs: an allocation over
/// 64 MiB from a few-kilobyte input aborts this test binary (a length not
/// capped). Only on the thread running the target ([`capped`]): the other
/// tests of this binary allocate what they need.
pub struct Allocator;

thread_local! {
    static CAPPED: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

fn is_capped() -> bool {
    CAPPED.try_with(|c| c.get()).unwrap_or(false)
}

// SAFETY: every call goes to the system allocator, through the targets' cap
// (which aborts before allocating) while a target runs on this thread.
unsafe impl std::alloc::GlobalAlloc for Allocator {
    unsafe fn alloc(&self, layout: std::alloc::Layout) -> *mut u8 {
        if is_capped() {
            targets::Capped.alloc(layout)
        } else {
            std::alloc::System.alloc(layout)
        }
    }
    unsafe fn alloc_zeroed(&self, layout: std::alloc::Layout) -> *mut u8 {
        if is_capped() {
            targets::Capped.alloc_zeroed(layout)
        } else {
            std::alloc::System.alloc_zeroed(layout)
        }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: std::alloc::Layout) {
        std::alloc::System.dealloc(ptr, layout)
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: std::alloc::Layout, new_size: usize) -> *mut u8 {
        if is_capped() {
            targets::Capped.realloc(ptr, layout, new_size)
        } else {
            std::alloc::System.realloc(ptr, layout, new_size)
        }
    }
}

/// Runs one target on `input` under the allocation cap; false when it panicked.
fn capped(run: fn(&[u8]), input: &[u8]) -> bool {
    CAPPED.with(|c| c.set(true));
    let ok = std::panic::catch_unwind(|| run(input)).is_ok();
    CAPPED.with(|c| c.set(false));
    ok
}

/// Mutates `input` in place with 1 to 4 of libFuzzer's simpler moves: bit
/// flips, random bytes, inserts, deletes, copies, "interesting" integers
/// (lengths and counts at their limits) and splices with another seed.
fn mutate(rng: &mut rand_chacha::ChaCha8Rng, input: &mut Vec<u8>, others: &[Vec<u8>]) {
    use rand::Rng;
    const INTERESTING: [u64; 9] = [
        0,
        1,
        0x7f,
        0xff,
        0xffff,
        0x7fff_ffff,
        0x8000_0000,
        0xffff_ffff,
        u64::MAX,
    ];
    for _ in 0..rng.random_range(1..=4) {
        let len = input.len();
        match rng.random_range(0..8) {
            0 if len > 0 => {
                let i = rng.random_range(0..len);
                input[i] ^= 1 << rng.random_range(0..8);
            }
            1 if len > 0 => {
                let i = rng.random_range(0..len);
                input[i] = rng.random();
            }
            2 => {
                let i = rng.random_range(0..=len);
                let n = rng.random_range(1..=16);
                let bytes: Vec<u8> = (0..n).map(|_| rng.random()).collect();
                input.splice(i..i, bytes);
            }
            3 if len > 0 => {
                let i = rng.random_range(0..len);
                let n = rng.random_range(1..=(len - i).min(64));
                input.drain(i..i + n);
            }
            4 if len > 0 => {
                let i = rng.random_range(0..len);
                let n = rng.random_range(1..=(len - i).min(64));
                let copy = input[i..i + n].to_vec();
                let at = rng.random_range(0..=input.len());
                input.splice(at..at, copy);
            }
            5 if len >= 4 => {
                let width = [1usize, 2, 4, 8][rng.random_range(0..4)].min(len);
                let i = rng.random_range(0..=len - width);
                let v = INTERESTING[rng.random_range(0..INTERESTING.len())];
                input[i..i + width].copy_from_slice(&v.to_le_bytes()[..width]);
            }
            6 if !others.is_empty() => {
                let o = &others[rng.random_range(0..others.len())];
                let cut = rng.random_range(0..=len);
                let from = rng.random_range(0..=o.len());
                input.truncate(cut);
                input.extend_from_slice(&o[from..]);
            }
            _ => {
                let cut = rng.random_range(0..=len);
                input.truncate(cut);
            }
        }
    }
    input.truncate(65_536);
}

/// `PREFVIEW_FUZZ_SECONDS` (default 5) of mutated seeds and corpus through
/// one target, in this process: the bounded fuzz run of `scripts/test`. Not
/// coverage-guided (that is `scripts/fuzz`, libFuzzer, whose instrumented
/// build takes longer than CI's budget allows); it starts from the corpus the
/// libFuzzer runs kept, so it mutates inputs that already reach deep.
fn mutation_run(target: &str) {
    use rand::{Rng, SeedableRng};
    let (_, run) = targets::TARGETS.iter().find(|(t, _)| *t == target).unwrap();
    let seconds: f64 = std::env::var("PREFVIEW_FUZZ_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(5.0);
    let seed: u64 = std::env::var("PREFVIEW_FUZZ_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(rand::random);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut pool: Vec<Vec<u8>> = ["seeds", "corpus"]
        .iter()
        .flat_map(|k| files(&fuzz_dir().join(k).join(target)))
        .map(|p| std::fs::read(p).unwrap())
        .collect();
    assert!(!pool.is_empty(), "{target}: no seeds");
    let started = std::time::Instant::now();
    let mut runs = 0u64;
    let mut crash = None;
    while started.elapsed().as_secs_f64() < seconds {
        let mut input = pool[rng.random_range(0..pool.len())].clone();
        mutate(&mut rng, &mut input, &pool);
        runs += 1;
        if !capped(*run, &input) {
            crash = Some(input);
            break;
        }
        // Keep a few mutants as parents too, so the run walks away from the seeds.
        if runs.is_multiple_of(64) && pool.len() < 4096 {
            pool.push(input);
        }
    }
    let rate = runs as f64 / started.elapsed().as_secs_f64();
    println!("{{\"target\": \"{target}\", \"seed\": {seed}, \"seconds\": {seconds}, \"runs\": {runs}, \"exec_per_s\": {rate:.0}}}");
    if let Some(input) = crash {
        let dir = fuzz_dir().join("regressions").join(target);
        std::fs::create_dir_all(&dir).unwrap();
        let name = format!("crash-mutation-{seed}-{runs}");
        std::fs::write(dir.join(&name), &input).unwrap();
        panic!(
            "{target} crashed on a mutated input (seed {seed}); saved as fuzz/regressions/{target}/{name}, which the replay test now runs"
        );
    }
}

macro_rules! mutation_tests {
    ($($name:ident),*) => {$(
        #[test]
        fn $name() {
            mutation_run(stringify!($name).trim_start_matches("mutated_"));
        }
    )*};
}

mutation_tests!(
    mutated_shm_request,
    mutated_shm_response,
    mutated_ros2_request,
    mutated_ros2_response,
    mutated_ros2_heartbeat,
    mutated_ur_messages,
    mutated_web_bodies,
    mutated_config_toml,
    mutated_record_check
);
