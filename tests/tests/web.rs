//! The operator's web page: a session with `operator.kind = "web"` posts its
//! questions, a person (headless Chromium driven over the DevTools protocol)
//! rotates the views and answers by click and by key, and the answers are in
//! the store; and the page's HTTP rules (token, Host, Origin, idempotency).

use std::io::{Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::time::Duration;

use tests::cdp::{chromium, Browser};
use tests::{demo_command, small_control_config, small_learner_config, tempdir, Proc};

/// The learner config of the small session, with the web operator on a free port.
fn web_config(dir: &Path, token: Option<&str>) -> PathBuf {
    let p = small_learner_config(dir, 4);
    let mut t = std::fs::read_to_string(&p).unwrap();
    t.push_str("\n[operator]\nkind = \"web\"\nanswer_timeout_s = 240\nmin_answers_before_training = 4\n\n[ui]\nport = 0\n");
    if let Some(tok) = token {
        t.push_str(&format!("token = \"{tok}\"\n"));
    }
    std::fs::write(&p, t).unwrap();
    p
}

/// The address in an "operator page: URL" line.
fn page_address(line: &str) -> String {
    line.split("operator page: ")
        .nth(1)
        .unwrap()
        .trim()
        .to_string()
}

/// The port of `http://host:port/...`.
fn port_of(url: &str) -> u16 {
    url.split(':')
        .nth(2)
        .unwrap()
        .split('/')
        .next()
        .unwrap()
        .parse()
        .unwrap()
}

/// Starts the session and returns it with the page address it printed.
fn start(dir: &Path, token: Option<&str>) -> (Proc, String, PathBuf) {
    let session = dir.join("s");
    let mut p = Proc::spawn(demo_command(
        &session,
        &web_config(dir, token),
        &small_control_config(dir, 0.0),
    ));
    let line = p.wait_for_line("operator page: http", Duration::from_secs(120));
    let url = page_address(&line);
    p.wait_for_line(
        "waiting for the operator's answers",
        Duration::from_secs(180),
    );
    (p, url, session)
}

fn artifacts() -> PathBuf {
    let d = tests::bin_dir()
        .parent()
        .unwrap()
        .join("test-artifacts/web");
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn an_operator_rotates_the_views_and_answers_by_click_and_key() {
    let Some(exe) = chromium() else {
        panic!("Chromium is missing: run scripts/setup (it installs Debian's chromium)");
    };
    let dir = tempdir("web-e2e");
    let (learner, url, session) = start(&dir, None);
    let shots = artifacts();
    let mut b = Browser::launch(&exe, &dir.join("chromium-profile"));
    b.navigate(&url);
    b.wait_for(
        "window.prefview && window.prefview.renders >= 2",
        Duration::from_secs(60),
        "the first two views",
    );
    assert_eq!(
        b.eval("document.querySelector('#progress').textContent"),
        "0 of 4 answered"
    );
    let meta = b.eval("document.querySelector('#side-a .meta').textContent");
    assert!(meta.as_str().unwrap().contains("path length"), "{meta}");
    let first = b.screenshot(&shots.join("01-pair.png"));

    // Rotate with a mouse drag: both views re-render, the picture changes.
    let before = b.eval("window.prefview.renders").as_u64().unwrap();
    b.drag(".view[data-side=a]", 120.0, 40.0, 8);
    b.wait_for(
        &format!("window.prefview.renders >= {} && !document.querySelector('#status').classList.contains('error')", before + 2),
        Duration::from_secs(30),
        "renders after the drag",
    );
    std::thread::sleep(Duration::from_millis(500));
    let rotated = b.screenshot(&shots.join("02-rotated.png"));
    assert_ne!(first, rotated, "the view did not change when dragged");
    // Touch: one finger rotates, two fingers spread apart zoom in.
    let az = b.eval("window.prefview.view.az").as_f64().unwrap();
    b.touch(".view[data-side=b]", &[(0.0, 0.0)], &[(-90.0, 0.0)], 6);
    let az2 = b.eval("window.prefview.view.az").as_f64().unwrap();
    assert!(
        az2 > az + 20.0,
        "a touch drag did not rotate: {az} -> {az2}"
    );
    let dist = b.eval("window.prefview.view.dist").as_f64().unwrap();
    b.touch(
        ".view[data-side=b]",
        &[(-20.0, 0.0), (20.0, 0.0)],
        &[(-80.0, 0.0), (80.0, 0.0)],
        6,
    );
    let dist2 = b.eval("window.prefview.view.dist").as_f64().unwrap();
    assert!(
        dist2 < dist * 0.6,
        "a pinch did not zoom in: {dist} -> {dist2}"
    );
    // The ROI highlight, by key.
    b.key("r", "KeyR", 82);
    assert_eq!(
        b.eval("document.querySelector('#roi').getAttribute('aria-pressed')"),
        "true"
    );
    std::thread::sleep(Duration::from_millis(800));
    b.screenshot(&shots.join("03-roi.png"));

    // Four answers: click, key, key, click; each saved before the next.
    let answer = |b: &mut Browser, n: usize, how: &dyn Fn(&mut Browser)| {
        b.wait_for(
            "!document.querySelector('#left').disabled",
            Duration::from_secs(120),
            "a question",
        );
        how(b);
        b.wait_for(
            &format!("window.prefview.answered.length >= {n} && document.querySelector('#status').textContent.startsWith('saved')"),
            Duration::from_secs(30),
            &format!("answer {n} saved"),
        );
    };
    answer(&mut b, 1, &|b| b.click("#left"));
    answer(&mut b, 2, &|b| b.key("ArrowRight", "ArrowRight", 39));
    answer(&mut b, 3, &|b| b.key("0", "Digit0", 48));
    answer(&mut b, 4, &|b| b.click("#right"));
    b.screenshot(&shots.join("04-after-four.png"));
    // The session trains, runs its online round on the arm and posts two more.
    answer(&mut b, 5, &|b| b.key("1", "Digit1", 49));
    answer(&mut b, 6, &|b| b.click("#equal"));
    b.screenshot(&shots.join("05-done.png"));
    let latencies = b.eval("window.prefview.latencies");
    let mut l: Vec<f64> = latencies
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    l.sort_by(f64::total_cmp);
    eprintln!(
        "page view changes: {} renders, p50 {:.0} ms, max {:.0} ms (debug build, {}x{})",
        l.len(),
        l[l.len() / 2],
        l[l.len() - 1],
        256,
        192
    );
    let answered = b.eval("window.prefview.answered");
    drop(b);

    let (status, out) = learner.finish(Duration::from_secs(300));
    assert!(status.success(), "{out}");
    // Every answer is in the store, once, as the page sent it.
    let store = learner_node::store::Store::open(&session.join("preferences.sqlite")).unwrap();
    let prefs = store.preferences().unwrap();
    assert_eq!(prefs.len(), 6, "{prefs:?}");
    for a in answered.as_array().unwrap() {
        let p = prefs
            .iter()
            .find(|p| p.pair == a["pair"].as_str().unwrap())
            .unwrap_or_else(|| panic!("{a} not in the store"));
        let mu = match a["choice"].as_str().unwrap() {
            "left" => 1.0,
            "right" => 0.0,
            _ => 0.5,
        };
        assert_eq!(p.mu, mu, "{a}");
        assert_eq!(p.operator, "web");
    }
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(session.join("report.json")).unwrap())
            .unwrap();
    assert_eq!(report["preference_queries"], 6);
    let _ = std::fs::remove_dir_all(&dir);
}

/// One HTTP request; returns (status, body).
fn http(
    port: u16,
    method: &str,
    path: &str,
    headers: &[(&str, &str)],
    body: &str,
) -> (u16, String) {
    let mut s = TcpStream::connect(("127.0.0.1", port)).unwrap();
    let mut req = format!(
        "{method} {path} HTTP/1.1\r\nConnection: close\r\nContent-Length: {}\r\n",
        body.len()
    );
    if !headers.iter().any(|(k, _)| *k == "Host") {
        req.push_str(&format!("Host: 127.0.0.1:{port}\r\n"));
    }
    for (k, v) in headers {
        req.push_str(&format!("{k}: {v}\r\n"));
    }
    req.push_str("\r\n");
    req.push_str(body);
    s.write_all(req.as_bytes()).unwrap();
    let mut out = Vec::new();
    s.read_to_end(&mut out).unwrap();
    let text = String::from_utf8_lossy(&out).to_string();
    let code = text.split_whitespace().nth(1).unwrap().parse().unwrap();
    (
        code,
        text.split_once("\r\n\r\n")
            .map(|x| x.1.to_string())
            .unwrap_or_default(),
    )
}

#[test]
fn the_page_refuses_what_it_must_and_stores_each_answer_once() {
    let dir = tempdir("web-http");
    let token = "test-token-0123456789abcdef";
    let (learner, url, session) = start(&dir, Some(token));
    let port = port_of(&url);
    let t = ("X-PrefView-Token", token);
    // The page itself needs no token; models and answers do.
    assert_eq!(http(port, "GET", "/", &[], "").0, 200);
    let (code, body) = http(port, "GET", "/api/state", &[], "");
    assert_eq!(code, 403, "{body}");
    assert!(body.contains("token"), "{body}");
    assert_eq!(
        http(
            port,
            "GET",
            "/api/state",
            &[("X-PrefView-Token", "wrong-token-0123456789")],
            ""
        )
        .0,
        403
    );
    assert_eq!(http(port, "GET", "/api/state?token=wrong", &[], "").0, 403);
    // DNS rebinding: a Host that is not this server.
    let (code, body) = http(
        port,
        "GET",
        "/api/state",
        &[t, ("Host", "attacker.example:80")],
        "",
    );
    assert_eq!(code, 403, "{body}");
    let (code, body) = http(port, "GET", "/api/state", &[t], "");
    assert_eq!(code, 200, "{body}");
    let state: serde_json::Value = serde_json::from_str(&body).unwrap();
    let pair = state["pending"][0]["pair"].as_str().unwrap().to_string();
    let other = state["pending"][1]["pair"].as_str().unwrap().to_string();
    // Renders need the token too, and a known pair and side.
    assert_eq!(
        http(
            port,
            "GET",
            &format!("/api/render?pair={pair}&side=a"),
            &[],
            ""
        )
        .0,
        403
    );
    assert_eq!(
        http(
            port,
            "GET",
            &format!("/api/render?pair={pair}&side=a"),
            &[t],
            ""
        )
        .0,
        200
    );
    assert_eq!(
        http(
            port,
            "GET",
            &format!("/api/render?pair={pair}&side=c"),
            &[t],
            ""
        )
        .0,
        400
    );
    assert_eq!(
        http(port, "GET", "/api/render?pair=seg98-seg99&side=a", &[t], "").0,
        404
    );
    let post =
        |headers: &[(&str, &str)], body: &str| http(port, "POST", "/api/answer", headers, body);
    let body = |choice: &str, key: &str, p: &str| {
        format!(r#"{{"pair":"{p}","choice":"{choice}","key":"{key}"}}"#)
    };
    // Writes: POST only, same-origin only, token required.
    assert_eq!(http(port, "GET", "/api/answer", &[t], "").0, 405);
    let (code, b) = post(
        &[t, ("Origin", "http://attacker.example")],
        &body("left", "k1", &pair),
    );
    assert_eq!(code, 403, "{b}");
    assert_eq!(post(&[], &body("left", "k1", &pair)).0, 403);
    assert_eq!(post(&[t], "{not json").0, 400);
    assert_eq!(post(&[t], &body("up", "k1", &pair)).0, 400);
    assert_eq!(post(&[t], &body("left", "k1", "seg98-seg99")).0, 404);
    // Stored once: the same key again is a harmless repeat, another key for the pair a conflict.
    let origin = format!("http://127.0.0.1:{port}");
    let (code, b) = post(&[t, ("Origin", &origin)], &body("left", "k1", &pair));
    assert_eq!(code, 200, "{b}");
    assert!(b.contains("\"repeat\":false"), "{b}");
    let (code, b) = post(&[t], &body("left", "k1", &pair));
    assert_eq!(code, 200, "{b}");
    assert!(b.contains("\"repeat\":true"), "{b}");
    let (code, b) = post(&[t], &body("right", "k2", &pair));
    assert_eq!(code, 409, "{b}");
    // A key already used for another pair is refused too.
    assert_eq!(post(&[t], &body("right", "k1", &other)).0, 409);
    let store = learner_node::store::Store::open(&session.join("preferences.sqlite")).unwrap();
    let prefs = store.preferences().unwrap();
    assert_eq!(prefs.len(), 1, "{prefs:?}");
    assert_eq!((prefs[0].pair.as_str(), prefs[0].mu), (pair.as_str(), 1.0));
    drop(learner);

    // Questions survive a restart of the learner: the page serves them again.
    let mut ui = Proc::spawn({
        let mut c = std::process::Command::new(tests::bin("learner-node"));
        c.args(["serve-ui", "--port", "0", "--session-dir"])
            .arg(&session);
        c
    });
    let line = ui.wait_for_line("operator page: http", Duration::from_secs(30));
    let url = page_address(&line);
    let port = port_of(&url);
    let tok = url.split("token=").nth(1).unwrap().to_string();
    let (code, b) = http(port, "GET", &format!("/api/state?token={tok}"), &[], "");
    assert_eq!(code, 200, "{b}");
    let state: serde_json::Value = serde_json::from_str(&b).unwrap();
    assert_eq!(state["answered"], 1, "{state}");
    assert_eq!(state["total"], 4, "{state}");
    assert_eq!(state["pending"].as_array().unwrap().len(), 3, "{state}");
    drop(ui);

    // A resumed session asks its remaining questions again, and no new ones.
    let (_learner, url, _) = start(&dir, Some(token));
    let (code, b) = http(
        port_of(&url),
        "GET",
        &format!("/api/state?token={token}"),
        &[],
        "",
    );
    assert_eq!(code, 200, "{b}");
    let state: serde_json::Value = serde_json::from_str(&b).unwrap();
    assert_eq!(
        (state["answered"].as_u64(), state["total"].as_u64()),
        (Some(1), Some(4)),
        "{state}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
