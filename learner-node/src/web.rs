//! The operator's web page: two reconstructions side by side, rotatable and
//! zoomable, the ROI highlighted on demand, each segment's viewpoints drawn
//! as a line in their order, and left / right / can't tell.
//!
//! Views are rendered on the server from the reconstruction backend (the
//! models the session saved), so what the operator judges is what the reward
//! is learned from. Questions and answers live in the preference store: the
//! page answers from its own SQLite connections, each answer committed before
//! the page shows it as saved, one answer per pair and per idempotency key:
//! the same key and choice again is a harmless repeat, the same key with
//! another choice or another key for an answered pair is a 409 naming the
//! stored choice, and a key that belongs to another pair is a 422. Answers are
//! final: nothing overwrites a stored one.
//!
//! Security for a LAN tool: a token is required for every request that reads
//! models or writes answers, in the `X-PrefView-Token` header only (never in an
//! address, which browsers keep in histories and servers in logs); the address
//! with the token is shown once on the terminal that started the learner, never
//! in the log or the session's files. The Host header must name this server (no
//! DNS rebinding); writes are POSTs whose Origin, when sent, must be this
//! server. Every response carries `nosniff`, `no-referrer`, `no-store` and a
//! CSP without inline scripts that forbids framing. The HTTP limits (body and
//! header caps, timeouts, connection limits) are in [`server`].
//!
//! This file holds the page's state and routes; beside it: `config` (the
//! `[ui]` table), `access` (the token and the security headers), `views`
//! (a segment's model with its ROI cells and path, rendered on the orbit),
//! `marks` (the marking step), `status` (the session's step and a finished
//! session's report), [`bodies`] (the request inputs, checked) and
//! [`server`].

mod access;
pub mod bodies;
mod config;
mod marks;
pub mod server;
mod status;
mod views;

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::Instant;

use anyhow::Context;
use nalgebra::Point3;
use protocol::{CameraIntrinsics, Description};
use serde::Serialize;

use crate::recon::Reconstructor;
use crate::store::{AnswerOutcome, Store, StoreError};
pub use access::CONTENT_SECURITY_POLICY;
use access::{configured_token, constant_time_eq, random_token, security_headers};
use bodies::query;
pub use config::UiConfig;
pub use server::{Limits, Request, Response};
pub use views::{orbit_pose, Loaded, ViewRequest};

const PAGE: &str = include_str!("../assets/ui/index.html");
const SCRIPT: &str = include_str!("../assets/ui/app.js");
const STYLE: &str = include_str!("../assets/ui/app.css");

/// Shared state of the page's request threads.
pub struct App {
    dir: PathBuf,
    stores: StorePool,
    description: Description,
    backend: Arc<dyn Reconstructor>,
    models: Mutex<Vec<(i64, Arc<Loaded>)>>,
    token: String,
    hosts: Vec<String>,
    k: CameraIntrinsics,
    target: Point3<f64>,
    initial: (f64, f64, f64),
    /// Turns the inspector's clicks into masks (the session's own segmenter).
    segmenter: Box<dyn crate::roi::segment::Segmenter>,
}

#[derive(Debug, Serialize)]
struct SideInfo {
    segment: i64,
    viewpoints: Vec<u32>,
    path_length_m: f64,
    round: u32,
}

#[derive(Debug, Serialize)]
struct PairInfo {
    pair: String,
    a: SideInfo,
    b: SideInfo,
}

#[derive(Debug, Serialize)]
struct State {
    scene: String,
    answered: usize,
    total: usize,
    pending: Vec<PairInfo>,
    initial_view: [f64; 3],
    render_size: [u32; 2],
    /// The session's step, and a finished session's report.
    session: status::SessionStatus,
}

/// The page's name of a stored μ.
/// The Host header values `ui.allowed_hosts`' entry `h` admits: as written,
/// and a name without a port also with this server's (a browser at
/// `http://gpu-server.lab:8765/` sends `gpu-server.lab:8765`).
fn allowed(h: &str, port: u16) -> Vec<String> {
    let has_port = match h.rsplit_once(':') {
        // `[::1]:8765` has one; a bare `[::1]` ends in `]`.
        Some((host, p)) => p.parse::<u16>().is_ok() && (!host.contains(':') || host.ends_with(']')),
        None => false,
    };
    if has_port {
        vec![h.to_string()]
    } else {
        vec![h.to_string(), format!("{h}:{port}")]
    }
}

fn choice_name(mu: f64) -> &'static str {
    if mu > 0.75 {
        "left"
    } else if mu < 0.25 {
        "right"
    } else {
        "equal"
    }
}

fn json_response<T: Serialize>(status: u16, body: &T) -> Response {
    match serde_json::to_vec(body) {
        Ok(b) => Response::new(status, "application/json", b),
        Err(e) => Response::error(500, format!("the response could not be encoded: {e}")),
    }
}

fn error(status: u16, message: impl Into<String>) -> Response {
    Response::error(status, message)
}

/// The store's connections: one per request at a time, taken from a small
/// pool, so no lock is held while SQLite waits for a busy database, and a
/// request that panics drops its connection instead of poisoning a shared one.
struct StorePool {
    path: PathBuf,
    idle: Mutex<Vec<Store>>,
}

impl StorePool {
    fn with<T>(
        &self,
        f: impl FnOnce(&mut Store) -> Result<T, StoreError>,
    ) -> Result<T, StoreError> {
        // A Vec's push and pop cannot be left half done: a poisoned lock is safe to use.
        let taken = self
            .idle
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .pop();
        let mut store = match taken {
            Some(s) => s,
            None => Store::connect(&self.path)?,
        };
        let r = f(&mut store);
        let mut idle = self.idle.lock().unwrap_or_else(PoisonError::into_inner);
        if idle.len() < 8 {
            idle.push(store);
        }
        r
    }
}

impl App {
    /// Opens the session directory the page serves (its description and
    /// store); the models are loaded with `parts.backend` and marks segmented
    /// with `parts.segmenter`, both the caller's.
    pub fn open(
        dir: &Path,
        cfg: &UiConfig,
        parts: PageParts,
        token: String,
        port: u16,
    ) -> anyhow::Result<Self> {
        let description: Description = serde_json::from_str(
            &std::fs::read_to_string(dir.join("description.json")).with_context(|| {
                format!(
                    "{} has no description.json: is it a session directory?",
                    dir.display()
                )
            })?,
        )
        .context("description.json")?;
        // Opened once in full (integrity and schema checks); the pool's connections after it.
        let path = dir.join("preferences.sqlite");
        let store = Store::open(&path)?;
        let target = crate::recon::look_at_target(&description);
        let first = description
            .candidates
            .first()
            .context("the session's description has no candidate viewpoints")?;
        let eye = first
            .world_from_camera
            .to_isometry()
            .map_err(anyhow::Error::msg)?
            .translation
            .vector;
        // Farther out than the cameras were, so their path is in front of the view.
        let (az, el, d) = geometry::orbit_of(target, Point3::from(eye));
        let initial = (az, el.max(45.0), d * 2.5);
        let s = cfg.render_width as f64 / description.intrinsics.width as f64;
        let k = CameraIntrinsics {
            width: cfg.render_width,
            height: cfg.render_height,
            fx: description.intrinsics.fx * s,
            fy: description.intrinsics.fy * s,
            cx: cfg.render_width as f64 / 2.0,
            cy: cfg.render_height as f64 / 2.0,
        };
        let mut hosts: Vec<String> = ["127.0.0.1", "localhost", "[::1]"]
            .iter()
            .map(|h| format!("{h}:{port}"))
            .collect();
        hosts.push(format!("{}:{port}", cfg.bind));
        hosts.extend(cfg.allowed_hosts.iter().flat_map(|h| allowed(h, port)));
        Ok(Self {
            dir: dir.into(),
            stores: StorePool {
                path,
                idle: Mutex::new(vec![store]),
            },
            backend: parts.backend,
            description,
            models: Mutex::new(vec![]),
            token,
            hosts,
            k,
            target,
            initial,
            segmenter: parts.segmenter,
        })
    }

    fn segment(&self, id: i64) -> anyhow::Result<crate::store::Segment> {
        self.stores
            .with(|s| s.segments())?
            .into_iter()
            .find(|s| s.id == id)
            .with_context(|| format!("no segment {id}"))
    }

    fn state(&self) -> anyhow::Result<State> {
        let (segments, questions) = self.stores.with(|s| Ok((s.segments()?, s.questions()?)))?;
        let segs: std::collections::HashMap<i64, crate::store::Segment> =
            segments.into_iter().map(|s| (s.id, s)).collect();
        let side = |id: i64| {
            segs.get(&id).map(|s| SideInfo {
                segment: id,
                viewpoints: s.viewpoints.clone(),
                path_length_m: s.path_length_m,
                round: s.round,
            })
        };
        let mut pending = vec![];
        for (q, _) in questions.iter().filter(|q| !q.1) {
            match (side(q.segment_a), side(q.segment_b)) {
                (Some(a), Some(b)) => pending.push(PairInfo {
                    pair: q.pair.clone(),
                    a,
                    b,
                }),
                // Only a store written without foreign keys can hold one: leave it out, say why.
                _ => {
                    tracing::warn!(pair = %q.pair, segment_a = q.segment_a, segment_b = q.segment_b, "a question names a segment the store does not hold; the page leaves it out")
                }
            }
        }
        Ok(State {
            scene: self.description.scene.clone(),
            answered: questions.iter().filter(|q| q.1).count(),
            total: questions.len(),
            pending,
            initial_view: [self.initial.0, self.initial.1, self.initial.2],
            render_size: [self.k.width, self.k.height],
            session: status::session_status(&self.dir),
        })
    }

    fn pair_segments(&self, pair: &str) -> anyhow::Result<Option<(i64, i64)>> {
        Ok(self
            .stores
            .with(|s| s.questions())?
            .into_iter()
            .find(|(q, _)| q.pair == pair)
            .map(|(q, _)| (q.segment_a, q.segment_b)))
    }

    /// Answers one HTTP request.
    pub fn handle(&self, req: &Request) -> Response {
        let Some(host) = req
            .header("Host")
            .filter(|h| self.hosts.iter().any(|a| a.eq_ignore_ascii_case(h)))
        else {
            return error(403, "the Host header does not name this server; add the name you use to ui.allowed_hosts");
        };
        let path = req.path();
        let q = query(&req.target);
        let get = |k: &str| q.iter().find(|(n, _)| n == k).map(|(_, v)| v.as_str());
        if path.starts_with("/api/") && get("token").is_some() {
            return error(
                403,
                "the token goes in the X-PrefView-Token header, never in the address (browsers keep addresses in their history); open the page from the address the learner showed",
            );
        }
        let authorised = req
            .header("X-PrefView-Token")
            .is_some_and(|t| constant_time_eq(t, &self.token));
        match (req.method.as_str(), path) {
            ("GET", "/" | "/index.html") => {
                Response::new(200, "text/html; charset=utf-8", PAGE)
            }
            ("GET", "/app.js") => Response::new(200, "text/javascript; charset=utf-8", SCRIPT),
            ("GET", "/app.css") => Response::new(200, "text/css; charset=utf-8", STYLE),
            (
                _,
                "/api/state" | "/api/render" | "/api/figure" | "/api/answer" | "/api/marks"
                | "/api/marks/preview" | "/api/marks/done",
            ) if !authorised => error(
                403,
                "missing or wrong token: open the address with the token that the learner showed on its terminal (…/#token=…), or the ui.token of its config",
            ),
            ("GET", "/api/state") => match self.state() {
                Ok(s) => json_response(200, &s),
                Err(e) => store_error(e, "the questions could not be read"),
            },
            ("GET", "/api/figure") => {
                let name = get("name").unwrap_or("");
                match status::figure(&self.dir, name) {
                    Some(png) => Response::new(200, "image/png", png),
                    None => error(
                        404,
                        format!("no figure {name:?}: the figures are {}, once the session's report is written", crate::report::FIGURES.join(", ")),
                    ),
                }
            }
            ("GET", "/api/render") => {
                let num = |k: &str, d: f64| {
                    get(k)
                        .and_then(|v| v.parse::<f64>().ok())
                        .filter(|v| v.is_finite())
                        .unwrap_or(d)
                };
                let Some(pair) = get("pair") else {
                    return error(400, "render needs ?pair=");
                };
                let side = get("side").unwrap_or("");
                let segs = match self.pair_segments(pair) {
                    Ok(Some(s)) => s,
                    Ok(None) => return error(404, format!("unknown pair {pair:?}")),
                    Err(e) => return store_error(e, "the question could not be read"),
                };
                let seg = match side {
                    "a" => segs.0,
                    "b" => segs.1,
                    _ => return error(400, "side must be \"a\" or \"b\""),
                };
                let v = ViewRequest {
                    az_deg: num("az", self.initial.0),
                    el_deg: num("el", self.initial.1).clamp(-89.0, 89.0),
                    dist_m: num("dist", self.initial.2).clamp(0.05, 5.0),
                    roi: get("roi") == Some("1"),
                };
                let t = Instant::now();
                let l = match self.loaded(seg) {
                    Ok(l) => l,
                    Err(e) => return error(409, format!("{e:#}")),
                };
                let rgb = self.render(&l, &v);
                match crate::imageio::encode_png(self.k.width, self.k.height, 3, &rgb) {
                    Ok(png) => Response::new(200, "image/png", png).with_header(
                        "X-Render-Ms",
                        &format!("{:.1}", t.elapsed().as_secs_f64() * 1e3),
                    ),
                    Err(e) => error(500, format!("{e:#}")),
                }
            }
            ("POST", "/api/answer") => self.answer(req, host),
            ("GET", "/api/marks") => self.marks_state(),
            ("POST", "/api/marks/preview") => self.mark_preview(req, host),
            ("POST", "/api/marks") => self.mark_commit(req, host),
            ("POST", "/api/marks/done") => self.marks_finished(req, host),
            (_, "/api/marks" | "/api/marks/preview" | "/api/marks/done") => {
                error(405, "marks are POSTs (GET /api/marks reads them)").with_header("Allow", "GET, POST")
            }
            (
                _,
                "/" | "/index.html" | "/app.js" | "/app.css" | "/api/state" | "/api/render"
                | "/api/figure",
            ) => {
                error(405, "use GET").with_header("Allow", "GET")
            }
            (_, "/api/answer") => error(405, "answers are POSTs").with_header("Allow", "POST"),
            _ => error(404, format!("no such page {path}")),
        }
    }

    /// `(answered, total)`, for the page's progress line.
    fn progress(&self) -> (usize, usize) {
        self.stores
            .with(|s| s.questions())
            .map(|q| (q.iter().filter(|q| q.1).count(), q.len()))
            .unwrap_or((0, 0))
    }

    fn answer(&self, req: &Request, host: &str) -> Response {
        if let Some(o) = req.header("Origin") {
            if !o.eq_ignore_ascii_case(&format!("http://{host}")) {
                return error(403, format!("cross-origin write from {o} refused"));
            }
        }
        let a = match bodies::answer(&req.body) {
            Ok(a) => a,
            Err(r) => return r,
        };
        let mu = a.mu;
        let outcome = self.stores.with(|s| s.answer(&a.pair, mu, "web", &a.key));
        let saved = |repeat: bool, mu: f64| {
            let (answered, total) = self.progress();
            json_response(
                200,
                &serde_json::json!({"stored": true, "repeat": repeat, "choice": choice_name(mu), "answered": answered, "total": total}),
            )
        };
        match outcome {
            Ok(AnswerOutcome::Stored) => {
                tracing::info!(pair = %a.pair, choice = %choice_name(mu), "answer stored");
                saved(false, mu)
            }
            Ok(AnswerOutcome::Repeat) => saved(true, mu),
            Ok(AnswerOutcome::KeyUsedWithOtherChoice { stored_mu }) => json_response(
                409,
                &serde_json::json!({
                    "error": format!("this key already answered pair {} with {:?}; that stored answer was kept, {:?} was not stored (answers are final)", a.pair, choice_name(stored_mu), a.choice),
                    "stored_choice": choice_name(stored_mu),
                }),
            ),
            Ok(AnswerOutcome::AlreadyAnswered { stored_mu }) => json_response(
                409,
                &serde_json::json!({
                    "error": format!("pair {} already has an answer, {:?}, stored under another key; it was kept (answers are final)", a.pair, choice_name(stored_mu)),
                    "stored_choice": choice_name(stored_mu),
                }),
            ),
            Ok(AnswerOutcome::KeyOfAnotherPair { pair }) => error(
                422,
                format!("key {:?} belongs to pair {pair}, not {}; nothing was stored: send this pair's answer with a new key", a.key, a.pair),
            ),
            Ok(AnswerOutcome::UnknownPair) => error(404, format!("unknown pair {:?}", a.pair)),
            Err(e) => store_error(e.into(), "the answer was NOT stored"),
        }
    }
}

/// 503 when the store stayed busy past its wait (try again), 500 otherwise; both say what failed.
fn store_error(e: anyhow::Error, what: &str) -> Response {
    let busy = e.chain().any(|c| {
        c.downcast_ref::<StoreError>()
            .is_some_and(StoreError::is_busy)
    });
    if busy {
        error(503, format!("{what}: the preference store stayed busy (another process is writing to it); try again in a moment ({e:#})")).with_header("Retry-After", "2")
    } else {
        error(500, format!("{what}: {e:#}"))
    }
}

impl server::Handler for App {
    fn handle(&self, req: &Request) -> Response {
        App::handle(self, req)
    }

    fn panicked(&self, req: &Request, message: &str) -> Response {
        if req.path() != "/api/answer" {
            return error(500, format!("the server failed on this request: {message}"));
        }
        // Whether the answer made it is the store's to say, by its key.
        let key = serde_json::from_slice::<bodies::AnswerBody>(&req.body).map(|a| a.key);
        match key.map(|k| self.stores.with(|s| s.answer_for_key(&k))) {
            Ok(Ok(Some((_pair, mu)))) => json_response(
                200,
                &serde_json::json!({"stored": true, "repeat": true, "choice": choice_name(mu),
                    "note": format!("the server failed after storing this answer: {message}")}),
            ),
            _ => error(
                500,
                format!("the answer was NOT stored: the server failed while handling it ({message}); press again to retry"),
            ),
        }
    }
}

/// What the page works with that its session decided: the backend its
/// segments' models were fitted with, and the segmenter for the inspector's
/// marks. The caller builds them from the configuration; the page never
/// reads one.
pub struct PageParts {
    pub backend: Arc<dyn Reconstructor>,
    pub segmenter: Box<dyn crate::roi::segment::Segmenter>,
}

/// The running page.
pub struct UiServer {
    /// `http://host:port/`: the page's address without its token.
    pub address: String,
    pub token: String,
    pub port: u16,
    /// The token came from `ui.token` (so the operator has it) rather than chance.
    configured: bool,
    server: server::HttpServer,
}

impl UiServer {
    /// Binds and serves `dir` until [`UiServer::stop`], loading its models
    /// with `parts.backend`.
    pub fn start(cfg: &UiConfig, dir: &Path, parts: PageParts) -> anyhow::Result<Self> {
        cfg.check()?;
        let addr = format!("{}:{}", cfg.bind, cfg.port);
        let listener = std::net::TcpListener::bind(&addr).map_err(|e| {
            anyhow::anyhow!("cannot serve the operator page on {addr}: {e} (another program on the port? set ui.port, or 0 for a free one)")
        })?;
        let port = listener.local_addr().map(|a| a.port()).unwrap_or(cfg.port);
        let configured = configured_token(cfg)?;
        let token = configured.clone().unwrap_or_else(random_token);
        let app = Arc::new(App::open(dir, cfg, parts, token.clone(), port)?);
        let limits = Limits {
            workers: cfg.workers,
            ..Limits::default()
        };
        let server = server::HttpServer::serve(listener, limits, security_headers(), app)
            .context("cannot start the operator page's server")?;
        let shown = if cfg.bind == "0.0.0.0" {
            "127.0.0.1"
        } else {
            &cfg.bind
        };
        Ok(Self {
            address: format!("http://{shown}:{port}/"),
            token,
            port,
            configured: configured.is_some(),
            server,
        })
    }

    /// The address with its token, what the operator opens. In the fragment:
    /// browsers never send it to a server, and the page removes it at load.
    pub fn address_with_token(&self) -> String {
        format!("{}#token={}", self.address, self.token)
    }

    /// Tells the operator where the page is. The log (stderr, which journald,
    /// docker and redirections keep) gets the address without the token; the
    /// controlling terminal, if the learner has one, gets it with the token, once.
    pub fn announce(&self) {
        let on_terminal = std::fs::OpenOptions::new()
            .write(true)
            .open("/dev/tty")
            .and_then(|mut tty| {
                use std::io::Write;
                writeln!(
                    tty,
                    "open the operator page at {} (the token is shown here only, never logged)",
                    self.address_with_token()
                )
            })
            .is_ok();
        let how = match (on_terminal, self.configured) {
            (true, _) => "its address with the token is on the terminal that started the learner",
            (false, true) => "open it with #token= and the configured token (ui.token or ui.token_file) after the address",
            (false, false) => "there is no terminal to show its random token on, so nobody can answer: set ui.token_file (or ui.token) in the config to a secret of 16 or more characters and give it to the operator",
        };
        eprintln!("operator page: {} ({how})", self.address);
    }

    /// Stops serving and waits for the requests being handled.
    pub fn stop(self) {
        self.server.stop();
    }
}

#[cfg(test)]
mod tests {
    use super::views::cell;
    use super::*;
    use crate::recon::SceneModel;
    use nalgebra::{Isometry3, Vector3};
    use std::collections::HashSet;

    #[test]
    fn an_allowed_host_without_a_port_is_allowed_with_the_pages() {
        assert_eq!(
            allowed("gpu-server.lab", 8765),
            ["gpu-server.lab", "gpu-server.lab:8765"]
        );
        assert_eq!(
            allowed("192.168.56.20", 80),
            ["192.168.56.20", "192.168.56.20:80"]
        );
        assert_eq!(
            allowed("inspect-pc.lab:9000", 8765),
            ["inspect-pc.lab:9000"]
        );
        assert_eq!(allowed("[fe80::1]", 8765), ["[fe80::1]", "[fe80::1]:8765"]);
        assert_eq!(allowed("[fe80::1]:8765", 8765), ["[fe80::1]:8765"]);
    }

    #[test]
    fn orbit_round_trips_and_looks_at_the_target() {
        let target = Point3::new(0.4, 0.1, 0.05);
        let pose = orbit_pose(target, 30.0, 50.0, 0.35);
        let (az, el, d) = geometry::orbit_of(target, Point3::from(pose.translation.vector));
        assert!((az - 30.0).abs() < 1e-9 && (el - 50.0).abs() < 1e-9 && (d - 0.35).abs() < 1e-12);
        // Optical z points at the target.
        let fwd = pose.rotation * Vector3::z();
        let to = (target - Point3::from(pose.translation.vector)).normalize();
        assert!((fwd - to).norm() < 1e-9);
    }

    /// The plane z = 0, grey, fully opaque.
    struct Plane;
    impl SceneModel for Plane {
        fn backend(&self) -> &str {
            "plane"
        }
        fn render(&self, pose: &Isometry3<f64>, k: &CameraIntrinsics) -> crate::recon::Rendered {
            let n = (k.width * k.height) as usize;
            let mut depth = vec![0f32; n];
            for y in 0..k.height as usize {
                for x in 0..k.width as usize {
                    let (o, d) = k.ray(pose, x as f64 + 0.5, y as f64 + 0.5);
                    depth[y * k.width as usize + x] = (-o.z / d.z) as f32;
                }
            }
            crate::recon::Rendered {
                width: k.width,
                height: k.height,
                rgb: vec![100; n * 3],
                depth,
                opacity: vec![1.0; n],
            }
        }
        fn save(&self, _: &Path) -> Result<(), crate::recon::ReconError> {
            Ok(())
        }
    }

    /// A page over `d` (its store `d/p.sqlite`) and the pattern service's description.
    fn app_in(d: &Path) -> App {
        use protocol::ControlService;
        let description = test_support::PatternService::default().describe().unwrap();
        let k = CameraIntrinsics {
            width: 64,
            height: 48,
            fx: 60.0,
            fy: 60.0,
            cx: 32.0,
            cy: 24.0,
        };
        App {
            dir: d.to_path_buf(),
            stores: StorePool {
                path: d.join("p.sqlite"),
                idle: Mutex::new(vec![]),
            },
            description,
            backend: Arc::new(crate::recon::grid::GridReconstructor::default()),
            models: Mutex::new(vec![]),
            token: "t".repeat(16),
            hosts: vec![],
            k,
            target: Point3::new(0.3, 0.0, 0.0),
            initial: (0.0, 60.0, 0.5),
            segmenter: Box::new(crate::roi::segment::ClickSegmenter::default()),
        }
    }

    #[test]
    fn a_panic_while_answering_says_not_stored_unless_its_key_was_stored() {
        use server::Handler;
        let d = std::env::temp_dir().join(format!("prefview-web-panic-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        let mut store = Store::open(&d.join("p.sqlite")).unwrap();
        let a = store.add_segment(0, &[1], 0.0).unwrap();
        let b = store.add_segment(0, &[2], 0.0).unwrap();
        let q = crate::store::Question {
            pair: "p1".into(),
            segment_a: a,
            segment_b: b,
            model_ids: vec![],
            created: 0.0,
        };
        store.post_question(&q, &serde_json::json!({})).unwrap();
        let app = app_in(&d);
        let req = |target: &str| Request {
            method: "POST".into(),
            target: target.into(),
            headers: vec![],
            body: br#"{"pair":"p1","choice":"right","key":"K"}"#.to_vec(),
            peer: std::net::Ipv4Addr::LOCALHOST.into(),
        };
        let r = app.panicked(&req("/api/answer"), "boom");
        let body = String::from_utf8_lossy(&r.body).to_string();
        assert_eq!(r.status, 500, "{body}");
        assert!(
            body.contains("NOT stored") && body.contains("boom"),
            "{body}"
        );
        // Had the failure come after the commit, the page is told it is stored, and what.
        store.answer("p1", 0.0, "web", "K").unwrap();
        let r = app.panicked(&req("/api/answer"), "boom");
        let body = String::from_utf8_lossy(&r.body).to_string();
        assert_eq!(r.status, 200, "{body}");
        assert!(
            body.contains(r#""stored":true"#) && body.contains(r#""choice":"right""#),
            "{body}"
        );
        let r = app.panicked(&req("/api/state"), "boom");
        assert_eq!(r.status, 500);
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn the_roi_is_tinted_on_demand_and_the_path_is_drawn_in_order() {
        let d = std::env::temp_dir().join(format!("prefview-web-unit-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        let app = app_in(&d);
        // ROI: a 3 cm square of the plane around the target.
        let mut roi = HashSet::new();
        for i in -5..5 {
            for j in -5..5 {
                roi.insert(cell(&Point3::new(
                    0.3 + i as f64 * 0.003,
                    j as f64 * 0.003,
                    0.0,
                )));
            }
        }
        let l = Loaded {
            model: Box::new(Plane),
            roi,
            // Two camera centres in front of the orbit camera: a start and an end.
            path: vec![
                Point3::new(0.25, -0.05, 0.05),
                Point3::new(0.35, 0.05, 0.05),
            ],
        };
        let v = |roi| ViewRequest {
            az_deg: 0.0,
            el_deg: 60.0,
            dist_m: 0.5,
            roi,
        };
        let count = |img: &[u8], c: [u8; 3]| img.chunks(3).filter(|p| *p == c).count();
        let plain = app.render(&l, &v(false));
        let tinted = app.render(&l, &v(true));
        let magenta = [177, 33, 177];
        assert_eq!(count(&plain, magenta), 0);
        let t = count(&tinted, magenta);
        assert!(t > 20 && t < 64 * 48 / 4, "{t} tinted pixels");
        // The target (image centre) is in the ROI; a far corner is not.
        let at = |img: &[u8], x: usize, y: usize| {
            [
                img[(y * 64 + x) * 3],
                img[(y * 64 + x) * 3 + 1],
                img[(y * 64 + x) * 3 + 2],
            ]
        };
        assert_eq!(at(&tinted, 32, 24), magenta);
        assert_eq!(at(&tinted, 2, 2), [100, 100, 100]);
        // Start green, end red, a yellow line between.
        assert!(count(&plain, [0, 230, 0]) > 5);
        assert!(count(&plain, [255, 40, 40]) > 5);
        assert!(count(&plain, [255, 220, 0]) > 5);
        let _ = std::fs::remove_dir_all(&d);
    }
}
