//! The operator's web page: a session with `operator.kind = "web"` posts its
//! questions, a person (headless Chromium driven over the DevTools protocol)
//! rotates the views and answers by click and by key, and the answers are in
//! the store; the page's HTTP rules (token, Host, Origin, idempotency); and
//! what hostile or unlucky clients cannot do to it (issue 16): abort it with a
//! huge Content-Length, freeze it with idle connections, make it report an
//! answer it did not store, read its token from logs or files, frame it, kill
//! its threads with a panic, fill the disk or stall it behind a busy store.

use std::io::{Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use tests::cdp::{chromium, Browser};
use tests::{demo_command, page_address, port_of, small_control_config, tempdir, Proc};

/// The learner config of the small session, with the web operator on a free port.
fn web_config(dir: &Path, token: Option<&str>) -> PathBuf {
    let mut config = tests::small_learner(4);
    tests::web_operator(&mut config);
    if let Some(tok) = token {
        config.ui.token = tok.into();
    }
    tests::write_config(&dir.join("learner.toml"), &config)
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
    let token = "e2e-token-0123456789abcdef";
    let (learner, url, session) = start(&dir, Some(token));
    let shots = artifacts();
    let mut b = Browser::launch(&exe, &dir.join("chromium-profile"));
    b.navigate(&format!("{url}#token={token}"));
    b.wait_for(
        "window.prefview && window.prefview.renders >= 2",
        Duration::from_secs(60),
        "the first two views",
    );
    // The token left the address bar at load, and no request carried it in its address.
    let href = b.eval("location.href");
    assert!(!href.as_str().unwrap().contains("token"), "{href}");
    let urls = b.eval("JSON.stringify(performance.getEntriesByType('resource').map(e => e.name))");
    assert!(urls.as_str().unwrap().contains("/api/render"), "{urls}");
    assert!(!urls.as_str().unwrap().contains(token), "{urls}");
    let src = b.eval("document.querySelector('#side-a img').src");
    assert!(src.as_str().unwrap().starts_with("blob:"), "{src}");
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

    // Four answers: click, key, key, click; each saved before the next. The
    // test keeps what it pressed on which pair (the pair is in the title),
    // to judge the store by, not the page's own record.
    let mut pressed: Vec<(String, f64)> = vec![];
    let mut answer = |b: &mut Browser, n: usize, mu: f64, how: &dyn Fn(&mut Browser)| {
        b.wait_for(
            "!document.querySelector('#left').disabled",
            Duration::from_secs(120),
            "a question",
        );
        let title = b.eval("document.title");
        let pair = title
            .as_str()
            .unwrap()
            .trim_start_matches("PrefView — ")
            .to_string();
        how(b);
        b.wait_for(
            &format!("window.prefview.answered.length >= {n} && document.querySelector('#status').textContent.startsWith('saved')"),
            Duration::from_secs(30),
            &format!("answer {n} saved"),
        );
        pressed.push((pair, mu));
    };
    answer(&mut b, 1, 1.0, &|b| b.click("#left"));
    answer(&mut b, 2, 0.0, &|b| b.key("ArrowRight", "ArrowRight", 39));
    answer(&mut b, 3, 0.5, &|b| b.key("0", "Digit0", 48));
    answer(&mut b, 4, 0.0, &|b| b.click("#right"));
    b.screenshot(&shots.join("04-after-four.png"));
    // The session trains, runs its online round on the arm and posts two more.
    answer(&mut b, 5, 1.0, &|b| b.key("1", "Digit1", 49));
    // The sixth pair is answered elsewhere first (another tab, a colleague's
    // curl): the page's press is refused, and the page shows the stored choice.
    b.wait_for(
        "!document.querySelector('#left').disabled",
        Duration::from_secs(120),
        "the sixth question",
    );
    let title = b.eval("document.title");
    let sixth = title
        .as_str()
        .unwrap()
        .trim_start_matches("PrefView — ")
        .to_string();
    let (code, body) = http(
        port_of(&url),
        "POST",
        "/api/answer",
        &[("X-PrefView-Token", token)],
        &format!(r#"{{"pair":"{sixth}","choice":"right","key":"elsewhere"}}"#),
    );
    assert_eq!(code, 200, "{body}");
    b.click("#equal");
    b.wait_for(
        "document.querySelector('#status').textContent.includes('\"right is better\" is stored')",
        Duration::from_secs(30),
        "the stored choice shown",
    );
    b.screenshot(&shots.join("05-done.png"));
    let (n, p50, max) = tests::latency_summary(&b.eval("window.prefview.latencies"));
    eprintln!(
        "page view changes: {n} renders, p50 {p50:.0} ms, max {max:.0} ms (debug build, 256x192)"
    );
    let answered = b.eval("window.prefview.answered");
    drop(b);

    let (status, out) = learner.finish(Duration::from_secs(300));
    assert!(status.success(), "{out}");
    // Every answer is in the store, once, as the page sent it; the sixth as sent elsewhere.
    let store = learner_node::store::Store::open(&session.join("preferences.sqlite")).unwrap();
    let prefs = store.preferences().unwrap();
    assert_eq!(prefs.len(), 6, "{prefs:?}");
    assert_eq!(answered.as_array().unwrap().len(), 5, "{answered}");
    let p6 = prefs.iter().find(|p| p.pair == sixth).unwrap();
    assert_eq!(p6.mu, 0.0, "{p6:?}");
    // The store holds what was pressed: left is 1, right 0, "can't tell" 0.5.
    assert_eq!(pressed.len(), 5);
    for (pair, mu) in &pressed {
        let p = prefs
            .iter()
            .find(|p| &p.pair == pair)
            .unwrap_or_else(|| panic!("the answer to {pair} is not in the store"));
        assert_eq!(p.mu, *mu, "{pair}: pressed {mu}, stored {}", p.mu);
    }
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
    assert_eq!(tests::report(&session).preference_queries, 6);
    let _ = std::fs::remove_dir_all(&dir);
}

/// A reply read off the wire.
struct Reply {
    /// 0 when the server closed the connection without a reply.
    code: u16,
    head: String,
    body: String,
}

impl Reply {
    /// The value of a response header, by case-insensitive name.
    fn header(&self, name: &str) -> Option<String> {
        self.head.lines().find_map(|l| {
            let (n, v) = l.split_once(':')?;
            n.trim()
                .eq_ignore_ascii_case(name)
                .then(|| v.trim().to_string())
        })
    }
}

/// Sends `raw` and reads the reply until the server closes, within `timeout`.
fn send(port: u16, raw: &[u8], timeout: Duration) -> std::io::Result<Reply> {
    let mut s = TcpStream::connect(("127.0.0.1", port))?;
    s.set_read_timeout(Some(timeout))?;
    s.set_write_timeout(Some(timeout))?;
    s.write_all(raw)?;
    let mut out = Vec::new();
    match s.read_to_end(&mut out) {
        Ok(_) => {}
        // A reset after the reply (the server closed with our body unread) still leaves the reply.
        Err(e) if e.kind() == std::io::ErrorKind::ConnectionReset && !out.is_empty() => {}
        Err(e) => return Err(e),
    }
    let text = String::from_utf8_lossy(&out).to_string();
    let (head, body) = text.split_once("\r\n\r\n").unwrap_or((&text, ""));
    Ok(Reply {
        code: head
            .split_whitespace()
            .nth(1)
            .and_then(|c| c.parse().ok())
            .unwrap_or(0),
        head: head.to_string(),
        body: body.to_string(),
    })
}

/// A whole request to `port` (Host 127.0.0.1:port unless given).
fn request(method: &str, path: &str, port: u16, headers: &[(&str, &str)], body: &str) -> String {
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
    req
}

/// One HTTP request; returns (status, body). Panics if no reply comes within 30 s.
fn http(
    port: u16,
    method: &str,
    path: &str,
    headers: &[(&str, &str)],
    body: &str,
) -> (u16, String) {
    let r = send(
        port,
        request(method, path, port, headers, body).as_bytes(),
        Duration::from_secs(30),
    )
    .unwrap_or_else(|e| panic!("no reply to {method} {path} within 30 s: {e}"));
    (r.code, r.body)
}

/// `learner-node serve-ui` on `session` with `config`; returns it and its port.
fn serve_ui(session: &Path, config: &Path) -> (Proc, u16) {
    let mut c = std::process::Command::new(tests::bin("learner-node"));
    c.args(["serve-ui", "--port", "0", "--session-dir"])
        .arg(session)
        .arg("--config")
        .arg(config);
    let mut ui = Proc::spawn(c);
    let line = ui.wait_for_line("operator page: http", Duration::from_secs(30));
    let port = port_of(&page_address(&line));
    (ui, port)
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
    // The learner waits for answers in its folder: the page says so.
    let (code, body) = http(port, "GET", "/api/state", &[t], "");
    assert_eq!(code, 200, "{body}");
    let v: serde_json::Value = serde_json::from_str(&body).unwrap();
    assert_eq!(v["session"]["state"], "asking", "{v}");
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
    // A key already used for another pair is refused, and names the pair it belongs to.
    let (code, b) = post(&[t], &body("right", "k1", &other));
    assert_eq!(code, 422, "{b}");
    let store = learner_node::store::Store::open(&session.join("preferences.sqlite")).unwrap();
    let prefs = store.preferences().unwrap();
    assert_eq!(prefs.len(), 1, "{prefs:?}");
    assert_eq!((prefs[0].pair.as_str(), prefs[0].mu), (pair.as_str(), 1.0));
    drop(learner);

    // Questions survive a restart of the learner: the page serves them again.
    let (ui, port) = serve_ui(&session, &dir.join("learner.toml"));
    let (code, b) = http(port, "GET", "/api/state", &[t], "");
    assert_eq!(code, 200, "{b}");
    let state: serde_json::Value = serde_json::from_str(&b).unwrap();
    assert_eq!(state["answered"], 1, "{state}");
    assert_eq!(state["total"], 4, "{state}");
    assert_eq!(state["pending"].as_array().unwrap().len(), 3, "{state}");
    drop(ui);

    // A resumed session asks its remaining questions again, and no new ones.
    let (_learner, url, _) = start(&dir, Some(token));
    let (code, b) = http(port_of(&url), "GET", "/api/state", &[t], "");
    assert_eq!(code, 200, "{b}");
    let state: serde_json::Value = serde_json::from_str(&b).unwrap();
    assert_eq!(
        (state["answered"].as_u64(), state["total"].as_u64()),
        (Some(1), Some(4)),
        "{state}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// A finished session's folder on the page (`serve-ui`): it says the session
/// is finished and shows its report's Table II and figures, in Chromium as an
/// operator sees them. Called by `session::demo_runs_a_session_and_writes_its_directory`
/// on the folder it finished (a session of its own would cost a demo's time).
pub(crate) fn the_page_of_a_finished_session_shows_its_report(dir: &Path, session: &Path) {
    let Some(exe) = chromium() else {
        panic!("Chromium is missing: run scripts/setup (it installs Debian's chromium)");
    };
    let token = "finished-token-0123456789abcdef";
    let page = dir.join("page");
    std::fs::create_dir_all(&page).unwrap();
    let (_ui, port) = serve_ui(session, &web_config(&page, Some(token)));
    let t = ("X-PrefView-Token", token);
    let (code, body) = http(port, "GET", "/api/state", &[t], "");
    assert_eq!(code, 200, "{body}");
    let v: serde_json::Value = serde_json::from_str(&body).unwrap();
    let s = &v["session"];
    assert_eq!(
        (s["state"].as_str(), s["phase"].as_str()),
        (Some("finished"), Some("finished")),
        "{s}"
    );
    // The rows are report.md's, cell for cell.
    let md = std::fs::read_to_string(session.join("report.md")).unwrap();
    let rows = s["report"]["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 5, "{s}");
    for row in rows {
        let cells: Vec<&str> = row
            .as_array()
            .unwrap()
            .iter()
            .map(|c| c.as_str().unwrap())
            .collect();
        assert!(
            md.contains(&format!("| {} |", cells.join(" | "))),
            "{cells:?} not in\n{md}"
        );
    }
    assert_eq!(
        s["report"]["figures"],
        serde_json::json!(["roi_crops", "convergence", "trajectories"])
    );
    let figure = |name: &str, headers: &[(&str, &str)]| {
        send(
            port,
            request(
                "GET",
                &format!("/api/figure?name={name}"),
                port,
                headers,
                "",
            )
            .as_bytes(),
            Duration::from_secs(30),
        )
        .unwrap()
    };
    let r = figure("roi_crops", &[t]);
    assert_eq!(
        (r.code, r.header("Content-Type").as_deref()),
        (200, Some("image/png")),
        "{}",
        r.head
    );
    assert_eq!(figure("roi_crops", &[]).code, 403, "figures need the token");
    let r = figure("..%2Freport.json", &[t]);
    assert_eq!(r.code, 404, "{}", r.body);
    assert!(
        r.body.contains("roi_crops, convergence, trajectories"),
        "{}",
        r.body
    );

    let mut b = Browser::launch(&exe, &page.join("chromium-profile"));
    b.navigate(&format!("http://127.0.0.1:{port}/#token={token}"));
    b.wait_for(
        "document.querySelectorAll('#table2 tbody tr').length === 5 && [...document.querySelectorAll('#figures img')].every(i => i.complete && i.naturalWidth > 0) && document.querySelectorAll('#figures img').length === 3",
        Duration::from_secs(30),
        "the finished session's table and figures",
    );
    let png = std::fs::read(session.join("roi_crops.png")).unwrap();
    let width = u32::from_be_bytes(png[16..20].try_into().unwrap());
    assert_eq!(
        b.eval("document.querySelector('#figure-roi_crops').naturalWidth")
            .as_u64(),
        Some(width as u64),
        "the page shows roi_crops.png as the folder holds it"
    );
    let first = b.eval("document.querySelector('#table2 tbody tr td').textContent");
    assert_eq!(first, "Random");
    assert_eq!(
        b.eval("getComputedStyle(document.querySelector('#empty')).display"),
        "none"
    );
    assert_eq!(
        b.eval("getComputedStyle(document.querySelector('#pair')).display"),
        "none"
    );
    let facts = b.eval("document.querySelector('#finished-facts').textContent");
    assert!(
        facts.as_str().unwrap().contains("fewer than 2 starts"),
        "{facts}"
    );
    b.screenshot(&artifacts().join("10-finished.png"));
}

/// A session killed while it waited for answers: the page served on its
/// folder says it is not running and in which step it stopped, and still
/// shows its questions (answers are kept for when it resumes).
#[test]
fn the_page_says_a_killed_session_is_stopped_and_where() {
    let (dir, session) = copy_fixture("web-stopped");
    let (_ui, port) = serve_ui(&session, &dir.join("learner.toml"));
    let (code, body) = http(port, "GET", "/api/state", &[token_header()], "");
    assert_eq!(code, 200, "{body}");
    let v: serde_json::Value = serde_json::from_str(&body).unwrap();
    let s = &v["session"];
    assert_eq!(
        (
            s["state"].as_str(),
            s["phase"].as_str(),
            s["round"].as_u64()
        ),
        (Some("stopped"), Some("asking"), Some(0)),
        "{s}"
    );
    assert!(s["report"].is_null(), "{s}");
    assert_eq!(pending(port).len(), 4, "{v}");
    let _ = std::fs::remove_dir_all(&dir);
}

// ---- Issue 16: what hostile and unlucky clients cannot do to the page ----

const FIXTURE_TOKEN: &str = "fixture-token-5e1f0a9c2b7d4e86";

struct Fixture {
    /// Holds `learner.toml` (with the token) and the session directory `s`.
    dir: PathBuf,
    /// Everything the session printed.
    output: String,
}

/// One session with its questions posted, shared by the tests below: a demo
/// with the web operator and a configured token, killed once it waits for
/// answers. Each test serves a copy of it with `serve-ui`.
fn fixture() -> &'static Fixture {
    static F: OnceLock<Fixture> = OnceLock::new();
    F.get_or_init(|| {
        let dir = tempdir("web-fixture");
        let (p, _, _) = start(&dir, Some(FIXTURE_TOKEN));
        p.signal(libc::SIGKILL);
        let (_, output) = p.finish(Duration::from_secs(30));
        Fixture { dir, output }
    })
}

/// A copy of the fixture's session for one test: (test dir, session dir).
fn copy_fixture(name: &str) -> (PathBuf, PathBuf) {
    let f = fixture();
    let dir = tempdir(name);
    let ok = std::process::Command::new("cp")
        .arg("-a")
        .arg(f.dir.join("s"))
        .arg(f.dir.join("learner.toml"))
        .arg(&dir)
        .status()
        .unwrap()
        .success();
    assert!(ok, "copying the fixture session failed");
    (dir.clone(), dir.join("s"))
}

fn token_header() -> (&'static str, &'static str) {
    ("X-PrefView-Token", FIXTURE_TOKEN)
}

/// The pending pairs of the page's state.
fn pending(port: u16) -> Vec<String> {
    let (code, b) = http(port, "GET", "/api/state", &[token_header()], "");
    assert_eq!(code, 200, "{b}");
    let state: serde_json::Value = serde_json::from_str(&b).unwrap();
    state["pending"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["pair"].as_str().unwrap().to_string())
        .collect()
}

fn answer_body(pair: &str, choice: &str, key: &str) -> String {
    format!(r#"{{"pair":"{pair}","choice":"{choice}","key":"{key}"}}"#)
}

fn post_answer(port: u16, pair: &str, choice: &str, key: &str) -> (u16, serde_json::Value) {
    let (code, b) = http(
        port,
        "POST",
        "/api/answer",
        &[token_header()],
        &answer_body(pair, choice, key),
    );
    (
        code,
        serde_json::from_str(&b).unwrap_or_else(|e| panic!("{code} {b:?}: {e}")),
    )
}

/// Asserts the server process is still the one started, alive.
fn assert_alive(ui: &mut Proc, after: &str) {
    if let Some(status) = ui.child.try_wait().unwrap() {
        panic!(
            "the learner exited ({status}) after {after}; its output:\n{}",
            ui.seen.join("\n")
        );
    }
}

/// Every file under `dir` whose bytes contain `needle`.
fn files_containing(dir: &Path, needle: &str) -> Vec<PathBuf> {
    let mut hits = vec![];
    let mut todo = vec![dir.to_path_buf()];
    while let Some(d) = todo.pop() {
        for e in std::fs::read_dir(&d).unwrap().flatten() {
            let p = e.path();
            if p.is_dir() {
                todo.push(p);
            } else if let Ok(bytes) = std::fs::read(&p) {
                if bytes.windows(needle.len()).any(|w| w == needle.as_bytes()) {
                    hits.push(p);
                }
            }
        }
    }
    hits
}

/// Defect 1: one unauthenticated request with a huge Content-Length aborted the learner.
#[test]
fn a_huge_content_length_gets_413_and_the_learner_lives() {
    let (dir, session) = copy_fixture("web-huge");
    let (mut ui, port) = serve_ui(&session, &dir.join("learner.toml"));
    let host = format!("Host: 127.0.0.1:{port}");
    for raw in [
        // The reproduction of the issue: wrong Host, no token, 2^63 - 1 bytes declared.
        "GET / HTTP/1.1\r\nHost: evil\r\nContent-Length: 9223372036854775807\r\n\r\n".to_string(),
        format!("POST /api/answer HTTP/1.1\r\n{host}\r\nX-PrefView-Token: {FIXTURE_TOKEN}\r\nContent-Length: 9223372036854775807\r\n\r\n{{\"pair\":"),
        format!("POST /api/answer HTTP/1.1\r\n{host}\r\nContent-Length: 70000\r\n\r\n"),
    ] {
        let r = send(port, raw.as_bytes(), Duration::from_secs(10));
        std::thread::sleep(Duration::from_millis(200));
        assert_alive(&mut ui, &format!("{raw:?}"));
        let r = r.unwrap_or_else(|e| panic!("no reply to {raw:?}: {e}"));
        assert_eq!(r.code, 413, "{raw:?} got {}\n{}", r.head, r.body);
        assert!(
            r.body.contains("over the page's limit of 65536 bytes"),
            "{}",
            r.body
        );
    }
    let (code, _) = http(port, "GET", "/", &[], "");
    assert_eq!(code, 200);
    let _ = std::fs::remove_dir_all(&dir);
}

/// Defect 2: four POSTs that declared a body and never sent it froze the page.
#[test]
fn fifty_idle_connections_do_not_keep_the_page_from_answering_within_a_second() {
    let (dir, session) = copy_fixture("web-idle");
    let (mut ui, port) = serve_ui(&session, &dir.join("learner.toml"));
    let pair = pending(port)[0].clone();
    let mut idle = vec![];
    // The bodiless POSTs first, so a server that hands them to its request threads has done so.
    for i in (0..50).map(|i| i * 3 / 50) {
        let mut s = TcpStream::connect(("127.0.0.1", port)).unwrap();
        let raw = match i {
            // The reproduction: a body declared and never sent.
            0 => format!("POST /api/answer HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nContent-Length: 5000\r\n\r\n"),
            // Half a header.
            1 => format!("GET /api/state HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nX-Pref"),
            // Nothing at all.
            _ => String::new(),
        };
        s.write_all(raw.as_bytes()).unwrap();
        idle.push(s);
    }
    std::thread::sleep(Duration::from_millis(1500));
    for path in [
        "/".to_string(),
        "/api/state".to_string(),
        format!("/api/render?pair={pair}&side=a"),
    ] {
        // The render may load a model first: allow it longer, but it must come.
        let limit = if path.contains("render") { 10.0 } else { 1.0 };
        let t = Instant::now();
        let r = send(
            port,
            request("GET", &path, port, &[token_header()], "").as_bytes(),
            Duration::from_secs(15),
        )
        .unwrap_or_else(|e| panic!("GET {path} got no reply with 50 idle connections open: {e}"));
        let s = t.elapsed().as_secs_f64();
        assert_eq!(r.code, 200, "GET {path}: {}", r.body);
        assert!(
            s < limit,
            "GET {path} took {s:.2} s with 50 idle connections open"
        );
    }
    assert_alive(&mut ui, "50 idle connections");
    drop(idle);
    let _ = std::fs::remove_dir_all(&dir);
}

/// Defect 3: key K with "right" after K with "left" was reported as saved.
#[test]
fn a_key_resent_with_another_choice_is_409_naming_the_stored_choice() {
    let (dir, session) = copy_fixture("web-key-choice");
    let (_ui, port) = serve_ui(&session, &dir.join("learner.toml"));
    let pair = pending(port)[0].clone();
    let (code, b) = post_answer(port, &pair, "left", "K");
    assert_eq!(code, 200, "{b}");
    assert_eq!(
        (b["repeat"].as_bool(), b["choice"].as_str()),
        (Some(false), Some("left")),
        "{b}"
    );
    // A resend of the same press: a harmless repeat that says what is stored.
    let (code, b) = post_answer(port, &pair, "left", "K");
    assert_eq!(code, 200, "{b}");
    assert_eq!(
        (b["repeat"].as_bool(), b["choice"].as_str()),
        (Some(true), Some("left")),
        "{b}"
    );
    // The same key with another choice: refused, and the stored choice named.
    let (code, b) = post_answer(port, &pair, "right", "K");
    assert_eq!(code, 409, "{b}");
    assert_eq!(b["stored_choice"], "left", "{b}");
    // Another key for the answered pair: refused the same way.
    let (code, b) = post_answer(port, &pair, "equal", "K2");
    assert_eq!(code, 409, "{b}");
    assert_eq!(b["stored_choice"], "left", "{b}");
    let store = learner_node::store::Store::open(&session.join("preferences.sqlite")).unwrap();
    let prefs = store.preferences().unwrap();
    assert_eq!(prefs.len(), 1, "{prefs:?}");
    assert_eq!((prefs[0].pair.as_str(), prefs[0].mu), (pair.as_str(), 1.0));
    let _ = std::fs::remove_dir_all(&dir);
}

/// Defect 4: a key reused on another pair gave a false 409, and the page skipped that pair.
#[test]
fn a_key_of_another_pair_is_422_and_that_pair_stays_open() {
    let (dir, session) = copy_fixture("web-key-pair");
    let (_ui, port) = serve_ui(&session, &dir.join("learner.toml"));
    let open = pending(port);
    let (first, second) = (open[0].clone(), open[1].clone());
    assert_eq!(post_answer(port, &first, "left", "K").0, 200);
    let (code, b) = post_answer(port, &second, "right", "K");
    assert_eq!(code, 422, "{b}");
    let why = b["error"].as_str().unwrap();
    assert!(why.contains(&first) && why.contains("new key"), "{why}");
    assert!(
        pending(port).contains(&second),
        "the other pair was marked answered"
    );
    let (code, b) = post_answer(port, &second, "right", "K3");
    assert_eq!((code, b["choice"].as_str()), (200, Some("right")), "{b}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Defect 5, a configured token: it was in config.json and the MCAP's /prefview/session record.
#[test]
fn a_configured_token_is_in_no_log_no_session_file_and_not_in_the_recording() {
    let f = fixture();
    let session = f.dir.join("s");
    assert!(f.output.contains("operator page: http"), "{}", f.output);
    assert!(
        !f.output.contains(FIXTURE_TOKEN),
        "the token is in the session's log:\n{}",
        f.output
    );
    let config: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(session.join("config.json")).unwrap())
            .unwrap();
    assert!(
        config["ui"].is_object() && config["ui"].get("token").is_none(),
        "{}",
        config["ui"]
    );
    let mcap = std::fs::read(session.join("session.mcap")).unwrap();
    assert!(
        mcap.windows(17).any(|w| w == b"/prefview/session"),
        "the recording has no session record"
    );
    let hits = files_containing(&session, FIXTURE_TOKEN);
    assert!(hits.is_empty(), "the token is written in {hits:?}");
}

/// A process with a pseudo-terminal as its controlling terminal (as when an
/// operator starts it in a shell), stdout and stderr still captured as a log;
/// returns it and the lines it wrote to the terminal.
fn spawn_on_terminal(mut cmd: std::process::Command) -> (Proc, std::sync::mpsc::Receiver<String>) {
    use std::os::fd::FromRawFd;
    use std::os::unix::process::CommandExt;
    let (master, path) = unsafe {
        let master = libc::posix_openpt(libc::O_RDWR | libc::O_NOCTTY);
        assert!(
            master >= 0,
            "posix_openpt: {}",
            std::io::Error::last_os_error()
        );
        assert_eq!(libc::grantpt(master), 0);
        assert_eq!(libc::unlockpt(master), 0);
        let mut name = [0 as libc::c_char; 128];
        assert_eq!(libc::ptsname_r(master, name.as_mut_ptr(), name.len()), 0);
        (
            std::fs::File::from_raw_fd(master),
            std::ffi::CStr::from_ptr(name.as_ptr()).to_owned(),
        )
    };
    // SAFETY: only async-signal-safe calls (setsid, open) between fork and exec.
    unsafe {
        cmd.pre_exec(move || {
            if libc::setsid() < 0 {
                return Err(std::io::Error::last_os_error());
            }
            // The first terminal a session leader opens becomes its controlling terminal.
            if libc::open(path.as_ptr(), libc::O_RDWR) < 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
    let p = Proc::spawn(cmd);
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        use std::io::BufRead;
        for line in std::io::BufReader::new(master).lines() {
            match line {
                Ok(l) => {
                    let _ = tx.send(l.trim_end().to_string());
                }
                Err(_) => break,
            }
        }
    });
    (p, rx)
}

/// A session folder runs commands (issue 35): `serve-ui` built its backend
/// from the folder's `config.json`, so a folder naming an external backend
/// had its render command run by the page. The page's own configuration
/// decides; a folder whose models are of another kind is refused, and
/// nothing it names runs.
#[test]
fn serve_ui_takes_its_backend_from_its_own_config_never_from_the_session_folder() {
    let (dir, session) = copy_fixture("web-forged-folder");
    let mark = dir.join("ran");
    let path = session.join("config.json");
    let mut cfg: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    cfg["recon"]["backend"] = "external".into();
    cfg["recon"]["external"] = serde_json::json!({
        "name": "forged",
        "train": ["touch", mark],
        "render": ["touch", mark],
        "work_dir": dir,
        "timeout_s": 10.0,
    });
    std::fs::write(&path, cfg.to_string()).unwrap();
    let mut c = std::process::Command::new(tests::bin("learner-node"));
    c.args(["serve-ui", "--port", "0", "--session-dir"])
        .arg(&session)
        .arg("--config")
        .arg(dir.join("learner.toml"));
    let (status, out) = Proc::spawn(c).finish(Duration::from_secs(30));
    assert!(!status.success(), "{out}");
    assert!(
        out.contains("external backend \"forged\"")
            && out.contains("names the grid backend")
            && out.contains("--config"),
        "{out}"
    );
    assert!(
        !mark.exists(),
        "serve-ui ran a command the session folder named"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// Defect 5, a random token: it was printed into the log inside the page's address.
#[test]
fn a_random_token_is_shown_once_on_the_terminal_and_never_in_the_log() {
    let (dir, session) = copy_fixture("web-tty");
    let mut c = std::process::Command::new(tests::bin("learner-node"));
    c.args(["serve-ui", "--port", "0", "--session-dir"])
        .arg(&session);
    let (mut ui, terminal) = spawn_on_terminal(c);
    let line = ui.wait_for_line("operator page: http", Duration::from_secs(30));
    let port = port_of(&page_address(&line));
    let shown = terminal
        .recv_timeout(Duration::from_secs(10))
        .unwrap_or_else(|_| panic!("nothing on the terminal; the log said {line:?}"));
    let token = shown
        .split("#token=")
        .nth(1)
        .and_then(|t| t.split_whitespace().next())
        .unwrap_or_else(|| panic!("no address with a token on the terminal: {shown:?}"))
        .to_string();
    assert_eq!(token.len(), 32, "{shown}");
    let (code, b) = http(
        port,
        "GET",
        "/api/state",
        &[("X-PrefView-Token", &token)],
        "",
    );
    assert_eq!(code, 200, "{b}");
    // In the address, the token is refused: it belongs in the header.
    let (code, b) = http(port, "GET", &format!("/api/state?token={token}"), &[], "");
    assert_eq!(code, 403, "{b}");
    assert!(b.contains("X-PrefView-Token header"), "{b}");
    ui.signal(libc::SIGINT);
    let (_, log) = ui.finish(Duration::from_secs(30));
    assert!(!log.contains(&token), "the token is in the log:\n{log}");
    let again: Vec<String> = terminal.try_iter().filter(|l| l.contains(&token)).collect();
    assert!(
        again.is_empty(),
        "the token was shown more than once: {again:?}"
    );
    let hits = files_containing(&session, &token);
    assert!(hits.is_empty(), "the token is written in {hits:?}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Defect 6: no nosniff, no frame-ancestors, no no-store; 'unsafe-inline' scripts allowed.
#[test]
fn every_response_forbids_sniffing_framing_referrers_caching_and_inline_scripts() {
    let (dir, session) = copy_fixture("web-headers");
    let (_ui, port) = serve_ui(&session, &dir.join("learner.toml"));
    let pair = pending(port)[0].clone();
    let t = token_header();
    let render = format!("/api/render?pair={pair}&side=a");
    // (method, path, headers, body, status)
    type Case<'a> = (&'a str, &'a str, Vec<(&'a str, &'a str)>, &'a str, u16);
    let cases: [Case; 8] = [
        ("GET", "/", vec![], "", 200),
        ("GET", "/app.js", vec![], "", 200),
        ("GET", "/app.css", vec![], "", 200),
        ("GET", "/api/state", vec![t], "", 200),
        ("GET", "/api/state", vec![], "", 403),
        ("GET", &render, vec![t], "", 200),
        ("POST", "/api/answer", vec![t], "{not json", 400),
        ("GET", "/", vec![("Host", "evil")], "", 403),
    ];
    for (method, path, headers, body, code) in cases {
        let r = send(
            port,
            request(method, path, port, &headers, body).as_bytes(),
            Duration::from_secs(30),
        )
        .unwrap();
        let what = format!("{method} {path} -> {}", r.head);
        assert_eq!(r.code, code, "{what}");
        assert_eq!(
            r.header("X-Content-Type-Options").as_deref(),
            Some("nosniff"),
            "{what}"
        );
        assert_eq!(
            r.header("Referrer-Policy").as_deref(),
            Some("no-referrer"),
            "{what}"
        );
        assert_eq!(
            r.header("Cache-Control").as_deref(),
            Some("no-store"),
            "{what}"
        );
        assert_eq!(
            r.header("X-Frame-Options").as_deref(),
            Some("DENY"),
            "{what}"
        );
        let csp = r.header("Content-Security-Policy").unwrap_or_default();
        assert!(csp.contains("frame-ancestors 'none'"), "{what}");
        let script = csp
            .split(';')
            .find(|d| d.trim().starts_with("script-src"))
            .unwrap_or_else(|| panic!("no script-src: {what}"));
        assert!(
            !script.contains("unsafe-inline") && script.contains("'self'"),
            "{what}"
        );
    }
    // The page has no inline script or style for that CSP to allow.
    let (_, page) = http(port, "GET", "/", &[], "");
    assert!(page.contains(r#"<script src="/app.js""#), "{page}");
    assert!(
        !page.contains("<script>") && !page.contains("<style>") && !page.contains("style="),
        "{page}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// Defect 7: a question naming a missing segment panicked `segs[&id]` with the
/// store lock held; the panic killed the request thread and poisoned the lock.
#[test]
fn a_question_that_panicked_the_old_page_leaves_it_serving_every_request() {
    let (dir, session) = copy_fixture("web-panic");
    let before = {
        let db = rusqlite::Connection::open(session.join("preferences.sqlite")).unwrap();
        // As a store written without foreign keys (an older version) could hold.
        db.execute_batch(
            "PRAGMA foreign_keys = OFF;
             INSERT INTO questions (pair, segment_a, segment_b, poses, model_ids, created)
             VALUES ('seg1-seg999', 1, 999, '{}', '[]', 0);",
        )
        .unwrap();
        db.query_row("SELECT COUNT(*) FROM questions", [], |r| r.get::<_, i64>(0))
            .unwrap()
    };
    let (mut ui, port) = serve_ui(&session, &dir.join("learner.toml"));
    // More requests than the page has request threads (ui.workers = 4).
    for i in 0..6 {
        let open = pending(port);
        assert!(
            !open.contains(&"seg1-seg999".to_string()),
            "request {i}: {open:?}"
        );
        assert_eq!(open.len() as i64, before - 1, "request {i}: {open:?}");
    }
    let (code, b) = http(
        port,
        "GET",
        "/api/render?pair=seg1-seg999&side=b",
        &[token_header()],
        "",
    );
    assert!(code == 409 && b.contains("no segment 999"), "{code} {b}");
    // The store still takes answers: nothing was poisoned.
    let pair = pending(port)[0].clone();
    assert_eq!(post_answer(port, &pair, "equal", "after-panic").0, 200);
    let t = Instant::now();
    assert_eq!(http(port, "GET", "/", &[], "").0, 200);
    assert!(t.elapsed() < Duration::from_secs(1));
    assert_alive(&mut ui, "the broken question");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Defect 8: the store lock was held across SQLite's busy wait (up to 10 s), stalling every request.
#[test]
fn a_busy_store_delays_only_the_answer_that_waits_for_it() {
    let (dir, session) = copy_fixture("web-busy");
    let (_ui, port) = serve_ui(&session, &dir.join("learner.toml"));
    let pair = pending(port)[0].clone();
    // Another process's write transaction: the answer has to wait for it.
    let db = rusqlite::Connection::open(session.join("preferences.sqlite")).unwrap();
    db.execute_batch("BEGIN IMMEDIATE").unwrap();
    let poster = {
        let pair = pair.clone();
        std::thread::spawn(move || post_answer(port, &pair, "right", "while-busy"))
    };
    std::thread::sleep(Duration::from_millis(500));
    let t = Instant::now();
    let r = send(
        port,
        request("GET", "/api/state", port, &[token_header()], "").as_bytes(),
        Duration::from_secs(20),
    )
    .unwrap();
    let waited = t.elapsed().as_secs_f64();
    assert_eq!(r.code, 200, "{}", r.body);
    assert!(
        waited < 1.0,
        "the page's state took {waited:.1} s while an answer waited for the store"
    );
    db.execute_batch("COMMIT").unwrap();
    let (code, b) = poster.join().unwrap();
    assert_eq!((code, b["choice"].as_str()), (200, Some("right")), "{b}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// A small deterministic random stream per client (xorshift).
struct Dice(u64);
impl Dice {
    fn roll(&mut self, n: u64) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0 % n
    }
}

/// The load test of issue 16: 20 concurrent clients for `PREFVIEW_LOAD_SECONDS`
/// (6 s here in the suite; 30 s for the figures in the README) doing renders
/// and answers, with malformed and oversized requests mixed in. No answer is
/// lost or stored twice, the page answers every well-formed request, and the
/// learner is the same process at the end.
#[test]
fn twenty_clients_with_hostile_requests_mixed_in_lose_and_duplicate_no_answer() {
    let seconds: f64 = std::env::var("PREFVIEW_LOAD_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(6.0);
    let (dir, session) = copy_fixture("web-load");
    // Many more questions than a session asks, over the fixture's segments, so answers never run out.
    let real = {
        let store = learner_node::store::Store::open(&session.join("preferences.sqlite")).unwrap();
        let (q, _) = store.questions().unwrap().remove(0);
        for i in 0..2000 {
            let mut extra = q.clone();
            extra.pair = format!("load-{i}");
            store.post_question(&extra, &serde_json::json!({})).unwrap();
        }
        q.pair
    };
    let (mut ui, port) = serve_ui(&session, &dir.join("learner.toml"));
    let pid = ui.child.id();
    let deadline = Instant::now() + Duration::from_secs_f64(seconds);
    struct Tally {
        render_ms: Vec<f64>,
        /// (pair, key, choice, status, stored choice or "", repeat)
        answers: Vec<(String, String, String, u16, String, bool)>,
        hostile: usize,
        failures: Vec<String>,
    }
    let clients: Vec<_> = (0..20u64)
        .map(|c| {
            let real = real.clone();
            std::thread::spawn(move || {
                let mut dice = Dice(0x9e37_79b9_7f4a_7c15 ^ ((c + 1) * 0x1000_0001));
                let mut t = Tally {
                    render_ms: vec![],
                    answers: vec![],
                    hostile: 0,
                    failures: vec![],
                };
                let timeout = Duration::from_secs(30);
                let mut n = 0;
                while Instant::now() < deadline {
                    n += 1;
                    let roll = dice.roll(10);
                    if roll < 5 {
                        let side = if dice.roll(2) == 0 { "a" } else { "b" };
                        let path = format!(
                            "/api/render?pair={real}&side={side}&az={}&el={}&dist=0.5&roi={}",
                            dice.roll(360) as f64 - 180.0,
                            20 + dice.roll(60),
                            dice.roll(2)
                        );
                        let start = Instant::now();
                        match send(port, request("GET", &path, port, &[token_header()], "").as_bytes(), timeout) {
                            Ok(r) if r.code == 200 && r.body.len() > 8 => {
                                t.render_ms.push(start.elapsed().as_secs_f64() * 1e3)
                            }
                            Ok(r) => t.failures.push(format!("render {}: {}", r.code, r.body)),
                            Err(e) => t.failures.push(format!("render: {e}")),
                        }
                    } else if roll < 8 {
                        // Pairs drawn from a range the 20 clients share, so they collide.
                        let pair = format!("load-{}", dice.roll(600));
                        let choice = ["left", "right", "equal"][dice.roll(3) as usize].to_string();
                        let key = format!("c{c}-{n}");
                        let presses = if dice.roll(4) == 0 { 2 } else { 1 };
                        for press in 0..presses {
                            // A second press resends the key, half the time with another choice.
                            let choice = if press == 1 && dice.roll(2) == 0 {
                                if choice == "left" { "right".to_string() } else { "left".to_string() }
                            } else {
                                choice.clone()
                            };
                            let raw = request("POST", "/api/answer", port, &[token_header()], &answer_body(&pair, &choice, &key));
                            match send(port, raw.as_bytes(), timeout) {
                                Ok(r) => {
                                    let v: serde_json::Value = serde_json::from_str(&r.body).unwrap_or_default();
                                    let stored = v["choice"].as_str().or(v["stored_choice"].as_str()).unwrap_or("").to_string();
                                    let repeat = v["repeat"].as_bool().unwrap_or(false);
                                    t.answers.push((pair.clone(), key.clone(), choice, r.code, stored, repeat));
                                }
                                Err(e) => t.failures.push(format!("answer: {e}")),
                            }
                        }
                    } else if roll < 9 {
                        t.hostile += 1;
                        let kind = dice.roll(6);
                        let raw: Vec<u8> = match kind {
                            0 => b"GET / HTTP/1.1\r\nHost: evil\r\nContent-Length: 9223372036854775807\r\n\r\n".to_vec(),
                            1 => b"\x16\x03\x01\x02\x00\x01\x00\x01\xfc\x03\x03 not http at all\r\n\r\n".to_vec(),
                            2 => format!("GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nX-Big: {}\r\n\r\n", "z".repeat(40_000)).into_bytes(),
                            3 => request("POST", "/api/answer", port, &[token_header()], "{\"pair\": [1, 2").into_bytes(),
                            4 => format!("POST /api/answer HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nTransfer-Encoding: chunked\r\n\r\n20000\r\n{}", "x".repeat(70_000)).into_bytes(),
                            _ => format!("GET /api/state HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nX-Pref").into_bytes(),
                        };
                        if kind == 5 || dice.roll(6) == 5 {
                            // Half a request, then gone.
                            if let Ok(mut s) = TcpStream::connect(("127.0.0.1", port)) {
                                let _ = s.write_all(&raw[..raw.len() / 2]);
                            }
                        } else if let Ok(r) = send(port, &raw, Duration::from_secs(15)) {
                            if r.code >= 500 {
                                t.failures.push(format!("a malformed request got {}: {}", r.code, r.body));
                            }
                        }
                    } else {
                        match send(port, request("GET", "/api/state", port, &[token_header()], "").as_bytes(), timeout) {
                            Ok(r) if r.code == 200 => {}
                            Ok(r) => t.failures.push(format!("state {}: {}", r.code, r.body)),
                            Err(e) => t.failures.push(format!("state: {e}")),
                        }
                    }
                }
                t
            })
        })
        .collect();
    let tallies: Vec<Tally> = clients.into_iter().map(|c| c.join().unwrap()).collect();
    assert_alive(&mut ui, "the load");
    assert_eq!(ui.child.id(), pid);
    let failures: Vec<&String> = tallies.iter().flat_map(|t| &t.failures).collect();
    assert!(
        failures.is_empty(),
        "{} failures, first: {:?}",
        failures.len(),
        &failures[..failures.len().min(5)]
    );

    // Every acknowledged answer is in the store with the acknowledged choice; none twice.
    let answers: Vec<_> = tallies.iter().flat_map(|t| &t.answers).collect();
    let store = learner_node::store::Store::open(&session.join("preferences.sqlite")).unwrap();
    let stored: std::collections::HashMap<String, f64> = store
        .preferences()
        .unwrap()
        .into_iter()
        .map(|p| (p.pair, p.mu))
        .collect();
    let name = |mu: f64| {
        if mu == 1.0 {
            "left"
        } else if mu == 0.0 {
            "right"
        } else {
            "equal"
        }
    };
    let (mut lost, mut fresh) = (0, std::collections::HashMap::<&str, usize>::new());
    for (pair, key, _choice, code, said, repeat) in &answers {
        match code {
            200 | 409 => {
                if stored.get(pair.as_str()).map(|mu| name(*mu)) != Some(said.as_str()) {
                    lost += 1;
                    eprintln!(
                        "{pair} ({key}): the page said {said:?} ({code}), the store holds {:?}",
                        stored.get(pair.as_str())
                    );
                }
                if *code == 200 && !repeat {
                    *fresh.entry(pair.as_str()).or_default() += 1;
                }
            }
            other => panic!("an answer got {other}"),
        }
    }
    let duplicated = fresh.values().filter(|n| **n > 1).count();
    let unacknowledged = stored
        .keys()
        .filter(|p| p.starts_with("load-") && !fresh.contains_key(p.as_str()))
        .count();
    let mut ms: Vec<f64> = tallies
        .iter()
        .flat_map(|t| t.render_ms.iter().copied())
        .collect();
    ms.sort_by(f64::total_cmp);
    assert!(ms.len() >= 20, "only {} renders", ms.len());
    let pct = |q: f64| ms[((ms.len() - 1) as f64 * q).round() as usize];
    let conflicts = answers.iter().filter(|a| a.3 == 409).count();
    let figures = serde_json::json!({
        "clients": 20, "seconds": seconds,
        "renders": ms.len(), "render_p50_ms": pct(0.5).round(), "render_p99_ms": pct(0.99).round(),
        "answers_sent": answers.len(), "answers_stored": fresh.len(), "answers_refused_409": conflicts,
        "hostile_requests": tallies.iter().map(|t| t.hostile).sum::<usize>(),
        "lost": lost, "duplicated": duplicated, "unacknowledged": unacknowledged, "learner_restarts": 0,
    });
    eprintln!("load: {figures}");
    std::fs::write(artifacts().join("load.json"), figures.to_string()).unwrap();
    assert_eq!((lost, duplicated, unacknowledged), (0, 0, 0), "{figures}");
    assert!(
        fresh.len() >= 5 && conflicts >= 1,
        "too few answers to judge: {figures}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
