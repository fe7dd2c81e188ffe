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

pub mod bodies;
mod marks;
pub mod server;

use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::Instant;

use anyhow::{bail, Context};
use nalgebra::{Isometry3, Point3};
use protocol::{CameraIntrinsics, Description};
use serde::{Deserialize, Serialize};

use crate::recon::{Reconstructor, SceneModel};
use crate::store::{AnswerOutcome, Store, StoreError};
pub use server::{Limits, Request, Response};

const PAGE: &str = include_str!("../assets/ui/index.html");
const SCRIPT: &str = include_str!("../assets/ui/app.js");
const STYLE: &str = include_str!("../assets/ui/app.css");

/// The page's scripts and styles are its own files: no inline script or style
/// runs, and no other site may frame it (clickjacking the answer buttons).
pub const CONTENT_SECURITY_POLICY: &str = "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' blob:; connect-src 'self'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'";

/// Headers on every response, refusals included.
fn security_headers() -> Vec<(String, String)> {
    [
        ("Content-Security-Policy", CONTENT_SECURITY_POLICY),
        ("X-Content-Type-Options", "nosniff"),
        ("X-Frame-Options", "DENY"),
        ("Referrer-Policy", "no-referrer"),
        ("Cross-Origin-Resource-Policy", "same-origin"),
        // Renders, state and answers are per session and token-gated: no cache keeps them.
        ("Cache-Control", "no-store"),
    ]
    .iter()
    .map(|(n, v)| (n.to_string(), v.to_string()))
    .collect()
}

/// `[ui]`: where the page is served and how it renders.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct UiConfig {
    /// Address to bind; 127.0.0.1 keeps the page on this host. For the lab LAN
    /// bind 0.0.0.0 and list the names the operator's browser uses in `allowed_hosts`.
    pub bind: String,
    /// TCP port; 0 picks a free one (printed at start).
    pub port: u16,
    /// The access token; a random one is made at start when empty. Never
    /// written out: not to config.json, the recording or `config show`.
    #[serde(skip_serializing)]
    pub token: String,
    /// A file whose first line is the token, for a learner with no terminal to
    /// show a random one on (systemd, docker): e.g. made by
    /// `openssl rand -hex 16 > /etc/prefview/ui-token`, mode 600.
    pub token_file: Option<PathBuf>,
    /// Extra `host[:port]` values accepted in the Host header (e.g. `inspect-pc.lab:8765`).
    pub allowed_hosts: Vec<String>,
    /// Width of the rendered views, pixels.
    pub render_width: u32,
    /// Height of the rendered views, pixels.
    pub render_height: u32,
    /// Request threads (renders run on rayon inside each).
    pub workers: usize,
}

impl Default for UiConfig {
    fn default() -> Self {
        Self {
            bind: "127.0.0.1".into(),
            port: 8765,
            token: String::new(),
            token_file: None,
            allowed_hosts: vec![],
            render_width: 320,
            render_height: 240,
            workers: 4,
        }
    }
}

impl UiConfig {
    /// Checks the values, naming the key.
    pub fn check(&self) -> anyhow::Result<()> {
        if self.bind.parse::<std::net::IpAddr>().is_err() {
            bail!(
                "ui.bind must be an IP address such as \"127.0.0.1\" or \"0.0.0.0\" (got {:?})",
                self.bind
            );
        }
        if !(16..=2048).contains(&self.render_width) || !(16..=2048).contains(&self.render_height) {
            bail!("ui.render_width and ui.render_height must be within 16..=2048 pixels");
        }
        if self.workers == 0 {
            bail!("ui.workers must be at least 1");
        }
        if !self.token.is_empty() && self.token.len() < 16 {
            bail!("ui.token must be at least 16 characters (or empty for a random one)");
        }
        if !self.token.is_empty() && self.token_file.is_some() {
            bail!("ui.token and ui.token_file are both set: keep one of them");
        }
        Ok(())
    }
}

/// A camera on an orbit around `target` in the cell's one convention
/// ([`geometry::orbit_eye`]): azimuth/elevation in degrees, distance in metres.
pub fn orbit_pose(target: Point3<f64>, az_deg: f64, el_deg: f64, dist: f64) -> Isometry3<f64> {
    geometry::look_at(geometry::orbit_eye(target, dist, az_deg, el_deg), target)
}

const ROI_CELL_M: f64 = 0.006;

fn cell(p: &Point3<f64>) -> (i32, i32, i32) {
    (
        (p.x / ROI_CELL_M).floor() as i32,
        (p.y / ROI_CELL_M).floor() as i32,
        (p.z / ROI_CELL_M).floor() as i32,
    )
}

/// One side's model with what the page draws over it.
pub struct Loaded {
    model: Box<dyn SceneModel>,
    /// Surface cells inside the ROI: masked pixels of the segment's captures
    /// lifted to 3D with the model's own depth.
    roi: HashSet<(i32, i32, i32)>,
    /// Camera centres of the segment's viewpoints, in order.
    path: Vec<Point3<f64>>,
}

/// What a render request asks for.
#[derive(Debug, Clone, Copy)]
pub struct ViewRequest {
    pub az_deg: f64,
    pub el_deg: f64,
    pub dist_m: f64,
    pub roi: bool,
}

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
}

/// The page's name of a stored μ.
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

fn query(url: &str) -> Vec<(String, String)> {
    url.split_once('?')
        .map(|(_, q)| {
            q.split('&')
                .map(|kv| {
                    let (k, v) = kv.split_once('=').unwrap_or((kv, ""));
                    (k.to_string(), percent_decode(v))
                })
                .collect()
        })
        .unwrap_or_default()
}

fn percent_decode(s: &str) -> String {
    let b = s.as_bytes();
    let mut out = Vec::with_capacity(b.len());
    let mut i = 0;
    while i < b.len() {
        match b[i] {
            b'%' if i + 2 < b.len() => match u8::from_str_radix(&s[i + 1..i + 3], 16) {
                Ok(v) => {
                    out.push(v);
                    i += 3;
                    continue;
                }
                Err(_) => out.push(b'%'),
            },
            b'+' => out.push(b' '),
            c => out.push(c),
        }
        i += 1;
    }
    String::from_utf8_lossy(&out).into_owned()
}

fn constant_time_eq(a: &str, b: &str) -> bool {
    a.len() == b.len()
        && a.bytes()
            .zip(b.bytes())
            .fold(0u8, |acc, (x, y)| acc | (x ^ y))
            == 0
}

/// The token of `ui.token` or `ui.token_file`, if either is set.
fn configured_token(cfg: &UiConfig) -> anyhow::Result<Option<String>> {
    if !cfg.token.is_empty() {
        return Ok(Some(cfg.token.clone()));
    }
    let Some(file) = &cfg.token_file else {
        return Ok(None);
    };
    let f = file.display();
    let text = protocol::auth::read_private(file).map_err(|e| match e {
        protocol::auth::Private::Read(e) => anyhow::anyhow!(
            "ui.token_file {f} cannot be read ({e}); create it with e.g. `(umask 077; openssl rand -hex 16 > {f})`"
        ),
        protocol::auth::Private::Shared { who, mode } => anyhow::anyhow!(
            "ui.token_file {f} can be read by {who} (mode {mode:o}): run `chmod 600 {f}` (whoever reads it may answer for the operator)"
        ),
        protocol::auth::Private::Owner { owner, me } => anyhow::anyhow!(
            "ui.token_file {f} belongs to user {owner}, not to this user ({me}) or root: whoever owns it can change the token; `chown` it to the learner's user"
        ),
    })?;
    let token = text.lines().next().unwrap_or("").trim();
    if token.len() < 16 {
        bail!(
            "ui.token_file {} holds a token of {} characters; it must be at least 16 (e.g. `openssl rand -hex 16`)",
            file.display(),
            token.len()
        );
    }
    Ok(Some(token.to_string()))
}

fn random_token() -> String {
    use rand::Rng;
    let mut rng = rand::rng();
    (0..32)
        .map(|_| format!("{:x}", rng.random_range(0..16u8)))
        .collect()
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
        hosts.extend(cfg.allowed_hosts.iter().cloned());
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

    /// The model of a segment, loaded once (the last few are kept).
    pub fn loaded(&self, segment: i64) -> anyhow::Result<Arc<Loaded>> {
        // The cache is a Vec of finished entries: a poisoned lock still guards a whole one.
        if let Some((_, l)) = self
            .models
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .iter()
            .find(|(s, _)| *s == segment)
        {
            return Ok(l.clone());
        }
        let seg = self.segment(segment)?;
        let path = seg
            .model_path
            .clone()
            .with_context(|| format!("segment {segment} has no reconstruction yet"))?;
        let model = self
            .backend
            .load(Path::new(&path))
            .with_context(|| format!("loading the reconstruction of segment {segment}"))?;
        let mut roi = HashSet::new();
        let mut path_points = vec![];
        for vp in &seg.viewpoints {
            let Some((v, _)) = self.description.viewpoint(*vp) else {
                continue;
            };
            let pose = v
                .world_from_camera
                .to_isometry()
                .map_err(anyhow::Error::msg)?;
            path_points.push(Point3::from(pose.translation.vector));
            let Ok((mw, mh, 1, mask)) =
                crate::imageio::read_png(&crate::roi::mask_file(&self.dir, *vp))
            else {
                continue;
            };
            let kk = self.description.intrinsics;
            if (mw, mh) != (kk.width, kk.height) {
                continue;
            }
            let r = model.render(&pose, &kk);
            for y in 0..mh as usize {
                for x in 0..mw as usize {
                    let j = y * mw as usize + x;
                    if mask[j] > 127 && r.opacity[j] > 0.5 {
                        let (o, d) = kk.ray(&pose, x as f64 + 0.5, y as f64 + 0.5);
                        roi.insert(cell(&(o + d * (r.depth[j] / r.opacity[j]) as f64)));
                    }
                }
            }
        }
        let l = Arc::new(Loaded {
            model,
            roi,
            path: path_points,
        });
        let mut models = self.models.lock().unwrap_or_else(PoisonError::into_inner);
        models.retain(|(s, _)| *s != segment);
        models.push((segment, l.clone()));
        if models.len() > 8 {
            models.remove(0);
        }
        Ok(l)
    }

    /// Renders one side: the reconstruction, the ROI tint, the viewpoint path. Returns rgb8.
    pub fn render(&self, l: &Loaded, v: &ViewRequest) -> Vec<u8> {
        let pose = orbit_pose(self.target, v.az_deg, v.el_deg, v.dist_m);
        let k = &self.k;
        let r = l.model.render(&pose, k);
        let (w, h) = (k.width as usize, k.height as usize);
        let mut rgb = r.rgb;
        if v.roi && !l.roi.is_empty() {
            for y in 0..h {
                for x in 0..w {
                    let j = y * w + x;
                    if r.opacity[j] < 0.5 {
                        continue;
                    }
                    let (o, d) = k.ray(&pose, x as f64 + 0.5, y as f64 + 0.5);
                    // Σ weight·t over the opacity: the surface, not a point pulled towards the camera.
                    let (cx, cy, cz) = cell(&(o + d * (r.depth[j] / r.opacity[j]) as f64));
                    // One cell of slack: two models' surfaces differ by millimetres.
                    let near = (-1..=1).any(|i| {
                        (-1..=1)
                            .any(|k| (-1..=1).any(|m| l.roi.contains(&(cx + i, cy + k, cz + m))))
                    });
                    if near {
                        let p = &mut rgb[j * 3..j * 3 + 3];
                        p[0] = ((p[0] as u16 + 255) / 2) as u8;
                        p[1] = (p[1] as u16 / 3) as u8;
                        p[2] = ((p[2] as u16 + 255) / 2) as u8;
                    }
                }
            }
        }
        // The viewpoints in their order: a yellow line, green start, red end.
        let camera_from_world = pose.inverse();
        let px: Vec<Option<(f64, f64)>> = l
            .path
            .iter()
            .map(|p| {
                let c = camera_from_world * p;
                k.project(&c)
                    .filter(|&(_, _, z)| z > 1e-3)
                    .map(|(u, v, _)| (u, v))
            })
            .collect();
        let mut put = |x: i64, y: i64, c: [u8; 3]| {
            if x >= 0 && y >= 0 && (x as usize) < w && (y as usize) < h {
                let j = (y as usize * w + x as usize) * 3;
                rgb[j..j + 3].copy_from_slice(&c);
            }
        };
        for pair in px.windows(2) {
            if let (Some(a), Some(b)) = (pair[0], pair[1]) {
                let n = ((b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil() as usize).clamp(1, 4096);
                for s in 0..=n {
                    let t = s as f64 / n as f64;
                    let (x, y) = (a.0 + (b.0 - a.0) * t, a.1 + (b.1 - a.1) * t);
                    put(x as i64, y as i64, [255, 220, 0]);
                    put(x as i64 + 1, y as i64, [255, 220, 0]);
                }
            }
        }
        let last = px.len().saturating_sub(1);
        for (i, p) in px.iter().enumerate() {
            if let Some((x, y)) = p {
                let c = match i {
                    0 => [0, 230, 0],
                    i if i == last => [255, 40, 40],
                    _ => [255, 220, 0],
                };
                for dy in -3i64..=3 {
                    for dx in -3i64..=3 {
                        if dx * dx + dy * dy <= 9 {
                            put(*x as i64 + dx, *y as i64 + dy, c);
                        }
                    }
                }
            }
        }
        rgb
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
                "/api/state" | "/api/render" | "/api/answer" | "/api/marks" | "/api/marks/preview"
                | "/api/marks/done",
            ) if !authorised => error(
                403,
                "missing or wrong token: open the address with the token that the learner showed on its terminal (…/#token=…), or the ui.token of its config",
            ),
            ("GET", "/api/state") => match self.state() {
                Ok(s) => json_response(200, &s),
                Err(e) => store_error(e, "the questions could not be read"),
            },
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
            (_, "/" | "/index.html" | "/app.js" | "/app.css" | "/api/state" | "/api/render") => {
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
    use super::*;
    use nalgebra::Vector3;

    #[test]
    fn a_token_file_others_may_read_is_refused_naming_the_fix() {
        use std::os::unix::fs::PermissionsExt;
        let dir = std::env::temp_dir().join(format!("prefview-token-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("ui-token");
        std::fs::write(&file, "0123456789abcdef0123\n").unwrap();
        let cfg = UiConfig {
            token_file: Some(file.clone()),
            ..UiConfig::default()
        };
        for (mode, who) in [(0o644, "everyone"), (0o640, "its group")] {
            std::fs::set_permissions(&file, std::fs::Permissions::from_mode(mode)).unwrap();
            let e = configured_token(&cfg).unwrap_err().to_string();
            assert!(e.contains(who) && e.contains("chmod 600"), "{e}");
        }
        std::fs::set_permissions(&file, std::fs::Permissions::from_mode(0o600)).unwrap();
        assert_eq!(
            configured_token(&cfg).unwrap().as_deref(),
            Some("0123456789abcdef0123")
        );
        let _ = std::fs::remove_dir_all(&dir);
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

    #[test]
    fn a_token_file_gives_the_token_and_a_short_or_missing_one_is_named() {
        let d = std::env::temp_dir().join(format!("prefview-web-token-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        let file = d.join("ui-token");
        let cfg = UiConfig {
            token_file: Some(file.clone()),
            ..UiConfig::default()
        };
        let err = configured_token(&cfg).unwrap_err().to_string();
        assert!(
            err.contains("ui.token_file") && err.contains("openssl rand"),
            "{err}"
        );
        std::fs::write(&file, "short\n").unwrap();
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(&file, std::fs::Permissions::from_mode(0o600)).unwrap();
        let err = configured_token(&cfg).unwrap_err().to_string();
        assert!(
            err.contains("5 characters") && err.contains("at least 16"),
            "{err}"
        );
        std::fs::write(&file, "0123456789abcdef0123\nignored\n").unwrap();
        assert_eq!(
            configured_token(&cfg).unwrap().as_deref(),
            Some("0123456789abcdef0123")
        );
        let both = UiConfig {
            token: "x".repeat(16),
            ..cfg
        };
        assert!(both.check().unwrap_err().to_string().contains("keep one"));
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn queries_decode_and_tokens_compare_in_full() {
        let q = query("/api/render?pair=seg1-seg2&az=-12.5&x=a%20b+c");
        assert_eq!(q[0], ("pair".into(), "seg1-seg2".into()));
        assert_eq!(q[2].1, "a b c");
        assert!(constant_time_eq("abc", "abc"));
        assert!(!constant_time_eq("abc", "abd") && !constant_time_eq("abc", "ab"));
        assert_eq!(random_token().len(), 32);
    }
}
