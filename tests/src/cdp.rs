//! Headless Chromium driven over the DevTools protocol (a WebSocket), for
//! the operator page's end-to-end test: navigate, evaluate, real mouse and
//! key events, screenshots.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::{json, Value};
use tungstenite::{stream::MaybeTlsStream, Message, WebSocket};

/// The Chromium executable: `$CHROMIUM`, else Debian's.
pub fn chromium() -> Option<PathBuf> {
    std::env::var_os("CHROMIUM").map(PathBuf::from).or_else(|| {
        ["/usr/bin/chromium", "/usr/bin/chromium-browser"]
            .iter()
            .map(PathBuf::from)
            .find(|p| p.exists())
    })
}

/// A headless browser with one page; killed (and its profile removed) on drop.
pub struct Browser {
    child: Child,
    profile: PathBuf,
    ws: WebSocket<MaybeTlsStream<TcpStream>>,
    next_id: u64,
}

fn http_get(port: u16, path: &str) -> String {
    let mut s = TcpStream::connect(("127.0.0.1", port)).expect("DevTools HTTP");
    write!(
        s,
        "GET {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nConnection: close\r\n\r\n"
    )
    .unwrap();
    // Chromium keeps the connection open: read the body by its Content-Length.
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    let mut buf = Vec::new();
    let mut chunk = [0u8; 4096];
    loop {
        let n = s.read(&mut chunk).expect("DevTools HTTP read");
        if n == 0 {
            break;
        }
        buf.extend_from_slice(&chunk[..n]);
        let text = String::from_utf8_lossy(&buf);
        if let Some((head, body)) = text.split_once("\r\n\r\n") {
            let len = head
                .lines()
                .find_map(|l| {
                    l.to_ascii_lowercase()
                        .strip_prefix("content-length:")
                        .map(|v| v.trim().parse::<usize>().unwrap_or(0))
                })
                .unwrap_or(usize::MAX);
            if body.len() >= len {
                return body[..len].to_string();
            }
        }
    }
    String::from_utf8_lossy(&buf)
        .split_once("\r\n\r\n")
        .map(|(_, b)| b.to_string())
        .unwrap_or_default()
}

impl Browser {
    /// Starts Chromium headless on `about:blank` and attaches to its page.
    pub fn launch(exe: &Path, profile: &Path) -> Browser {
        let _ = std::fs::remove_dir_all(profile);
        std::fs::create_dir_all(profile).unwrap();
        let mut child = Command::new(exe)
            .args([
                "--headless=new",
                "--no-sandbox",
                "--disable-gpu",
                "--disable-dev-shm-usage",
                "--no-first-run",
                "--no-default-browser-check",
                "--disable-extensions",
                "--disable-background-networking",
                "--window-size=1280,900",
                "--remote-debugging-address=127.0.0.1",
                "--remote-debugging-port=0",
            ])
            .arg(format!("--user-data-dir={}", profile.display()))
            .arg("about:blank")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {}: {e}", exe.display()));
        let stderr = child.stderr.take().unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                let _ = tx.send(line);
            }
        });
        let deadline = Instant::now() + Duration::from_secs(30);
        let mut seen = vec![];
        let port: u16 = loop {
            let line = rx
                .recv_timeout(deadline.saturating_duration_since(Instant::now()))
                .unwrap_or_else(|_| {
                    panic!("Chromium printed no DevTools address:\n{}", seen.join("\n"))
                });
            if let Some(rest) = line.split("ws://127.0.0.1:").nth(1) {
                break rest.split('/').next().unwrap().parse().unwrap();
            }
            seen.push(line);
        };
        let list: Value = serde_json::from_str(&http_get(port, "/json/list")).unwrap();
        let page = list
            .as_array()
            .unwrap()
            .iter()
            .find(|t| t["type"] == "page")
            .expect("a page target");
        let url = page["webSocketDebuggerUrl"].as_str().unwrap().to_string();
        let (ws, _) = tungstenite::connect(url.as_str()).expect("DevTools WebSocket");
        if let MaybeTlsStream::Plain(s) = ws.get_ref() {
            // A command Chromium never answers fails the test instead of hanging it.
            s.set_read_timeout(Some(Duration::from_secs(60))).unwrap();
        }
        let mut b = Browser {
            child,
            profile: profile.into(),
            ws,
            next_id: 1,
        };
        b.call("Page.enable", json!({}));
        b.call("Runtime.enable", json!({}));
        b
    }

    /// One DevTools command; returns its `result` (panics on a protocol error).
    pub fn call(&mut self, method: &str, params: Value) -> Value {
        let id = self.next_id;
        self.next_id += 1;
        self.ws
            .send(Message::text(
                json!({"id": id, "method": method, "params": params}).to_string(),
            ))
            .unwrap();
        loop {
            let msg = self
                .ws
                .read()
                .unwrap_or_else(|e| panic!("{method}: no answer from Chromium ({e})"));
            let Message::Text(t) = msg else { continue };
            let v: Value = serde_json::from_str(t.as_str()).unwrap();
            if v["id"] == id {
                if let Some(e) = v.get("error") {
                    panic!("{method}: {e}");
                }
                return v["result"].clone();
            }
        }
    }

    /// Evaluates `js` (awaiting a promise) and returns its value.
    pub fn eval(&mut self, js: &str) -> Value {
        let r = self.call(
            "Runtime.evaluate",
            json!({"expression": js, "awaitPromise": true, "returnByValue": true}),
        );
        if let Some(e) = r.get("exceptionDetails") {
            panic!("{js}: {e}");
        }
        r["result"]["value"].clone()
    }

    /// Polls `js` until it is true; panics with `what` after `timeout`.
    pub fn wait_for(&mut self, js: &str, timeout: Duration, what: &str) {
        let deadline = Instant::now() + timeout;
        while Instant::now() < deadline {
            if self.eval(js) == Value::Bool(true) {
                return;
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        let status = self.eval("document.querySelector('#status')?.textContent");
        panic!("timed out waiting for {what} ({js}); page status: {status}");
    }

    /// Opens `url` and waits for the load event.
    pub fn navigate(&mut self, url: &str) {
        self.call("Page.navigate", json!({ "url": url }));
        self.wait_for(
            "document.readyState === 'complete'",
            Duration::from_secs(20),
            "page load",
        );
    }

    /// Centre of the element `selector`, in CSS pixels.
    pub fn centre(&mut self, selector: &str) -> (f64, f64) {
        let v = self.eval(&format!(
            "(() => {{ const r = document.querySelector({selector:?}).getBoundingClientRect(); return [r.x + r.width / 2, r.y + r.height / 2]; }})()"
        ));
        (v[0].as_f64().unwrap(), v[1].as_f64().unwrap())
    }

    fn mouse(&mut self, kind: &str, x: f64, y: f64, buttons: u32, clicks: u32) {
        self.call(
            "Input.dispatchMouseEvent",
            json!({"type": kind, "x": x, "y": y, "button": if kind == "mouseMoved" && buttons == 0 { "none" } else { "left" },
                   "buttons": buttons, "clickCount": clicks}),
        );
    }

    /// A left click at the centre of `selector`.
    pub fn click(&mut self, selector: &str) {
        let (x, y) = self.centre(selector);
        self.mouse("mouseMoved", x, y, 0, 0);
        self.mouse("mousePressed", x, y, 1, 1);
        self.mouse("mouseReleased", x, y, 0, 1);
    }

    /// A left click at (x, y) in CSS pixels of the viewport.
    pub fn click_at(&mut self, x: f64, y: f64) {
        self.mouse("mouseMoved", x, y, 0, 0);
        self.mouse("mousePressed", x, y, 1, 1);
        self.mouse("mouseReleased", x, y, 0, 1);
    }

    /// A mouse drag from the centre of `selector` by (dx, dy) in `steps` moves.
    pub fn drag(&mut self, selector: &str, dx: f64, dy: f64, steps: u32) {
        let (x, y) = self.centre(selector);
        self.mouse("mouseMoved", x, y, 0, 0);
        self.mouse("mousePressed", x, y, 1, 1);
        for i in 1..=steps {
            let t = i as f64 / steps as f64;
            self.mouse("mouseMoved", x + dx * t, y + dy * t, 1, 0);
            std::thread::sleep(Duration::from_millis(30));
        }
        self.mouse("mouseReleased", x + dx, y + dy, 0, 1);
    }

    /// Touch: fingers start at the centre of `selector` offset by `from`,
    /// and move to `to` (one entry per finger) in `steps` moves.
    pub fn touch(&mut self, selector: &str, from: &[(f64, f64)], to: &[(f64, f64)], steps: u32) {
        let (x, y) = self.centre(selector);
        self.call(
            "Emulation.setTouchEmulationEnabled",
            json!({"enabled": true, "maxTouchPoints": 2}),
        );
        let points = |p: &[(f64, f64)]| -> Value {
            p.iter()
                .enumerate()
                .map(|(i, (dx, dy))| json!({"x": x + dx, "y": y + dy, "id": i}))
                .collect()
        };
        self.call(
            "Input.dispatchTouchEvent",
            json!({"type": "touchStart", "touchPoints": points(from)}),
        );
        for s in 1..=steps {
            let t = s as f64 / steps as f64;
            let now: Vec<(f64, f64)> = from
                .iter()
                .zip(to)
                .map(|(a, b)| (a.0 + (b.0 - a.0) * t, a.1 + (b.1 - a.1) * t))
                .collect();
            self.call(
                "Input.dispatchTouchEvent",
                json!({"type": "touchMove", "touchPoints": points(&now)}),
            );
            std::thread::sleep(Duration::from_millis(30));
        }
        self.call(
            "Input.dispatchTouchEvent",
            json!({"type": "touchEnd", "touchPoints": []}),
        );
    }

    /// Presses and releases a key (`key` as in KeyboardEvent.key, with its code and key code).
    pub fn key(&mut self, key: &str, code: &str, key_code: u32) {
        for kind in ["keyDown", "keyUp"] {
            self.call(
                "Input.dispatchKeyEvent",
                json!({"type": kind, "key": key, "code": code, "windowsVirtualKeyCode": key_code,
                       "text": if kind == "keyDown" && key.len() == 1 { key } else { "" }}),
            );
        }
    }

    /// A PNG screenshot of the viewport, written to `path`.
    pub fn screenshot(&mut self, path: &Path) -> Vec<u8> {
        let r = self.call("Page.captureScreenshot", json!({"format": "png"}));
        let png = data_encoding::BASE64
            .decode(r["data"].as_str().unwrap().as_bytes())
            .unwrap();
        std::fs::write(path, &png).unwrap();
        png
    }
}

impl Drop for Browser {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
        let _ = std::fs::remove_dir_all(&self.profile);
    }
}
