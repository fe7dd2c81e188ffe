//! `cargo bench -p learner-node --bench ui`: how fast the operator page
//! answers a view change.
//!
//! A real session (the demo's learner and control configs, the simulated arm
//! in-process over the memory transport, the web operator) runs until its
//! first questions are posted; then the page's render endpoint is asked, over
//! HTTP as the browser asks it, for a sweep of orbit views of both sides of a
//! pair at the page's 320×240, with and without the ROI highlight. Prints one
//! JSON line per case: `p50_ms`, `p95_ms` (request to last byte) and the
//! server's own `render_p50_ms`, and the first (cold, model load + ROI lift) request.
//! `PREFVIEW_BENCH_BACKEND=gaussians` serves the Gaussian backend's models.
//! `PREFVIEW_BENCH_MARKS=1` runs the session with the inspector's ROI and
//! first measures the marking step: a click on each damage site of the
//! images to mark (found from the simulated camera's ground truth), each
//! click one overlay request, as the page sends them; the renders' ROI then
//! comes from those marks.

use std::io::{Read, Write};
use std::net::TcpStream;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use learner_node::config::Config;
use learner_node::demo::{DEMO_CONFIG, DEMO_CONTROL_CONFIG};
use learner_node::session::run_session;
use protocol::{memory, serve, ControlClient, ServeOptions, Timeouts};
use startup::TomlConfig;

const TOKEN: &str = "bench-token-0123456789abcdef";

/// Sends a whole request; returns (status, headers, body).
fn send(port: u16, request: &str) -> (u16, String, Vec<u8>) {
    let mut s = TcpStream::connect(("127.0.0.1", port)).expect("connect");
    s.write_all(request.as_bytes()).unwrap();
    let mut buf = Vec::new();
    s.read_to_end(&mut buf).unwrap();
    let split = buf
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .expect("HTTP response");
    let head = String::from_utf8_lossy(&buf[..split]).to_string();
    let status = head
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or(0);
    (status, head, buf[split + 4..].to_vec())
}

/// GET `path`; returns (status, headers, body).
fn get(port: u16, path: &str) -> (u16, String, Vec<u8>) {
    send(
        port,
        &format!("GET {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nX-PrefView-Token: {TOKEN}\r\nConnection: close\r\n\r\n"),
    )
}

/// POST a JSON body to `path`; returns (status, headers, body).
fn post(port: u16, path: &str, body: &str) -> (u16, String, Vec<u8>) {
    send(
        port,
        &format!(
            "POST {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nX-PrefView-Token: {TOKEN}\r\nContent-Type: application/json\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
            body.len()
        ),
    )
}

/// The marking step over HTTP: one click per damage site (the middle of each
/// ground-truth region), one overlay per click; then each image saved and marking done.
fn mark_over_http(port: u16, dir: &std::path::Path) {
    let (mut total, mut server, mut clicks_per_image) = (vec![], vec![], vec![]);
    let started = Instant::now();
    let images: Vec<u64> = loop {
        std::thread::sleep(Duration::from_millis(300));
        assert!(
            started.elapsed() < Duration::from_secs(900),
            "no image to mark in 15 min"
        );
        if TcpStream::connect(("127.0.0.1", port)).is_err() {
            continue;
        }
        let (code, _, body) = get(port, "/api/marks");
        if code != 200 {
            continue;
        }
        let m: serde_json::Value = serde_json::from_slice(&body).unwrap();
        let ids: Vec<u64> = m["images"]
            .as_array()
            .unwrap()
            .iter()
            .map(|i| i["viewpoint"].as_u64().unwrap())
            .collect();
        if !ids.is_empty() {
            break ids;
        }
    };
    eprintln!(
        "images to mark after {:.0} s: {images:?}",
        started.elapsed().as_secs_f64()
    );
    for vp in &images {
        let (w, _, _, truth) =
            learner_node::imageio::read_png(&dir.join("captures").join(format!("vp{vp}-roi.png")))
                .unwrap();
        let mut clicks = vec![];
        for c in learner_node::roi::marker::components(&truth, w as usize, truth.len() / w as usize)
        {
            if c.len() < 12 {
                continue;
            }
            let i = c[c.len() / 2];
            clicks.push(serde_json::json!({"x": (i % w as usize) as f64 + 0.5, "y": (i / w as usize) as f64 + 0.5, "positive": true}));
            let body = serde_json::json!({"viewpoint": vp, "clicks": clicks}).to_string();
            let t = Instant::now();
            let (code, head, png) = post(port, "/api/marks/preview", &body);
            total.push(t.elapsed().as_secs_f64() * 1e3);
            assert_eq!(code, 200, "{head}");
            assert!(png.starts_with(b"\x89PNG"));
            server.push(
                head.lines()
                    .find_map(|l| l.strip_prefix("X-Segment-Ms: "))
                    .and_then(|v| v.trim().parse::<f64>().ok())
                    .unwrap_or(f64::NAN),
            );
        }
        clicks_per_image.push(clicks.len());
        let body =
            serde_json::json!({"viewpoint": vp, "clicks": clicks, "key": format!("bench-{vp}")})
                .to_string();
        let (code, head, _) = post(port, "/api/marks", &body);
        assert_eq!(code, 200, "{head}");
    }
    let (code, head, _) = post(port, "/api/marks/done", r#"{"done": true}"#);
    assert_eq!(code, 200, "{head}");
    println!(
        "{}",
        serde_json::json!({"case": "mask overlay after a click, 320x240", "requests": total.len(),
            "images": images.len(), "clicks_per_image": clicks_per_image,
            "p50_ms": (pct(&mut total, 0.5) * 10.0).round() / 10.0,
            "p95_ms": (pct(&mut total, 0.95) * 10.0).round() / 10.0,
            "segment_p50_ms": (pct(&mut server, 0.5) * 10.0).round() / 10.0})
    );
}

fn pct(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

fn main() {
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let mut cfg = Config::parse(DEMO_CONFIG, std::path::Path::new("demo.toml")).unwrap();
    cfg.operator.kind = learner_node::operator::OperatorKind::Web;
    // `PREFVIEW_BENCH_BACKEND=gaussians`: the page serving the Gaussian
    // backend's models (fitted with fewer steps than the default, to reach the
    // questions sooner; rendering cost depends on the number of Gaussians,
    // which the initialisation sets).
    if let Ok(b) = std::env::var("PREFVIEW_BENCH_BACKEND") {
        cfg.recon.backend = b.parse().expect("PREFVIEW_BENCH_BACKEND");
        cfg.recon.gaussians.iterations = 60;
        cfg.recon.gaussians.densify_until = 0;
    }
    eprintln!("backend {}", cfg.recon.backend);
    let marks = std::env::var("PREFVIEW_BENCH_MARKS").is_ok();
    if marks {
        cfg.roi.source = learner_node::roi::RoiSource::Operator;
    }
    cfg.ui.port = port;
    cfg.ui.token = TOKEN.into();
    let control = control_node::config::Config::parse(
        DEMO_CONTROL_CONFIG,
        std::path::Path::new("demo-control.toml"),
    )
    .unwrap();
    let dir = std::env::temp_dir().join(format!("prefview-bench-ui-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let (client_end, server_end) = memory::pair();
    let mut service = control_node::rig::sim_service(&control).expect("simulated arm");
    let server = std::thread::spawn(move || {
        let _ = serve(server_end, &mut service, &ServeOptions::default());
    });
    let stop = Arc::new(AtomicBool::new(false));
    let session = {
        let (stop, dir, cfg) = (stop.clone(), dir.clone(), cfg.clone());
        std::thread::spawn(move || {
            let mut client = ControlClient::new(client_end, Timeouts::default());
            let _ = run_session(&mut client, &cfg, &dir, &stop);
        })
    };
    if marks {
        mark_over_http(port, &dir);
    }
    let started = Instant::now();
    let pair = loop {
        std::thread::sleep(Duration::from_millis(500));
        if started.elapsed() > Duration::from_secs(900) {
            panic!("no question posted in 15 min");
        }
        if TcpStream::connect(("127.0.0.1", port)).is_err() {
            continue;
        }
        let (code, _, body) = get(port, "/api/state");
        if code != 200 {
            continue;
        }
        let state: serde_json::Value = serde_json::from_slice(&body).unwrap();
        if let Some(p) = state["pending"].as_array().and_then(|p| p.first()) {
            break p["pair"].as_str().unwrap().to_string();
        }
    };
    eprintln!(
        "first question after {:.0} s; measuring",
        started.elapsed().as_secs_f64()
    );
    let t = Instant::now();
    let (code, _, _) = get(port, &format!("/api/render?pair={pair}&side=a"));
    assert_eq!(code, 200);
    let cold_ms = t.elapsed().as_secs_f64() * 1e3;
    let _ = get(port, &format!("/api/render?pair={pair}&side=b"));
    for roi in [false, true] {
        let (mut total, mut server) = (vec![], vec![]);
        for i in 0..40 {
            let side = if i % 2 == 0 { "a" } else { "b" };
            let az = -60.0 + 3.0 * i as f64;
            let el = 40.0 + (i % 7) as f64 * 4.0;
            let path = format!(
                "/api/render?pair={pair}&side={side}&az={az}&el={el}&dist=0.5&roi={}",
                roi as u8
            );
            let t = Instant::now();
            let (code, head, body) = get(port, &path);
            total.push(t.elapsed().as_secs_f64() * 1e3);
            assert_eq!(code, 200, "{head}");
            assert!(body.starts_with(b"\x89PNG"));
            if i == 10 {
                let p =
                    std::env::temp_dir().join(format!("prefview-ui-bench-roi{}.png", roi as u8));
                std::fs::write(&p, &body).unwrap();
            }
            let ms = head
                .lines()
                .find_map(|l| l.strip_prefix("X-Render-Ms: "))
                .and_then(|v| v.trim().parse::<f64>().ok())
                .unwrap_or(f64::NAN);
            server.push(ms);
        }
        println!(
            "{}",
            serde_json::json!({"backend": &cfg.recon.backend, "case": if roi {"render 320x240 with ROI"} else {"render 320x240"},
                "requests": total.len(),
                "p50_ms": (pct(&mut total, 0.5) * 10.0).round() / 10.0,
                "p95_ms": (pct(&mut total, 0.95) * 10.0).round() / 10.0,
                "render_p50_ms": (pct(&mut server, 0.5) * 10.0).round() / 10.0,
                "cold_first_ms": cold_ms.round()})
        );
    }
    stop.store(true, Ordering::Relaxed);
    let _ = session.join();
    let _ = server.join();
    let _ = std::fs::remove_dir_all(&dir);
}
