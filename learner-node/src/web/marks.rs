//! The marking step on the operator page: the first step's captures, the
//! inspector's clicks, the mask overlaid at once, committed like answers
//! (to the store, under an idempotency key, same-origin only).

use super::bodies::{self, check_clicks};
use super::{error, json_response, store_error, App};
use crate::roi::Click;
use crate::store::MarkOutcome;
use crate::web::server::{Request, Response};

impl App {
    /// A write from another origin is refused (the page's own has none or its own).
    fn cross_origin(req: &Request, host: &str) -> Option<Response> {
        let o = req.header("Origin")?;
        (!o.eq_ignore_ascii_case(&format!("http://{host}")))
            .then(|| error(403, format!("cross-origin write from {o} refused")))
    }

    /// The capture of an image the session asked to be marked: rgb8 with its size.
    fn capture_to_mark(&self, viewpoint: u32) -> Result<(u32, u32, Vec<u8>), Response> {
        let asked = self
            .stores
            .with(|s| s.mark_images())
            .map_err(|e| store_error(e.into(), "the images to mark could not be read"))?;
        if !asked.contains(&viewpoint) {
            return Err(error(
                404,
                format!("viewpoint {viewpoint} is not one of the images to mark ({asked:?})"),
            ));
        }
        let path = self.dir.join("captures").join(format!("vp{viewpoint}.png"));
        match crate::imageio::read_png(&path) {
            Ok((w, h, 3, rgb)) => Ok((w, h, rgb)),
            Ok(_) => Err(error(
                500,
                format!("{} is not an rgb8 capture", path.display()),
            )),
            Err(e) => Err(error(500, format!("the capture could not be read: {e:#}"))),
        }
    }

    /// `GET /api/marks`: the images to mark, their stored clicks, whether marking is done.
    pub(super) fn marks_state(&self) -> Response {
        let read = self
            .stores
            .with(|s| Ok((s.mark_images()?, s.marks()?, s.marks_done()?)));
        match read {
            Ok((images, marks, done)) => {
                let images: Vec<serde_json::Value> = images
                    .iter()
                    .map(|v| {
                        let m = marks.iter().find(|m| m.viewpoint == *v);
                        serde_json::json!({"viewpoint": v, "marked": m.is_some(),
                            "clicks": m.map(|m| m.clicks.clone()).unwrap_or_default()})
                    })
                    .collect();
                json_response(
                    200,
                    &serde_json::json!({"images": images, "done": done,
                        "segmenter": self.segmenter.name(),
                        "size": [self.description.intrinsics.width, self.description.intrinsics.height]}),
                )
            }
            Err(e) => store_error(e.into(), "the marks could not be read"),
        }
    }

    /// `POST /api/marks/preview {viewpoint, clicks}`: the capture with the
    /// mask those clicks give tinted over it and the clicks drawn, as PNG (no
    /// clicks: the capture itself, which is how the page shows an image to
    /// mark). Nothing is stored.
    pub(super) fn mark_preview(&self, req: &Request, host: &str) -> Response {
        if let Some(r) = Self::cross_origin(req, host) {
            return r;
        }
        let b = match bodies::marks(&req.body, false) {
            Ok(b) => b,
            Err(r) => return r,
        };
        let t = std::time::Instant::now();
        let (w, h, rgb) = match self.capture_to_mark(b.viewpoint) {
            Ok(c) => c,
            Err(r) => return r,
        };
        if let Err(r) = check_clicks(&b.clicks, w, h) {
            return r;
        }
        let mask = match self
            .segmenter
            .segment(&rgb, w as usize, h as usize, &b.clicks)
        {
            Ok(m) => m,
            Err(e) => return error(500, format!("the segmenter failed: {e:#}")),
        };
        let pixels = mask.iter().filter(|m| **m > 0).count();
        let overlay = overlay(&rgb, &mask, &b.clicks, w as usize, h as usize);
        match crate::imageio::encode_png(w, h, 3, &overlay) {
            Ok(png) => Response::new(200, "image/png", png)
                .with_header("X-Mask-Pixels", &pixels.to_string())
                .with_header(
                    "X-Segment-Ms",
                    &format!("{:.1}", t.elapsed().as_secs_f64() * 1e3),
                ),
            Err(e) => error(500, format!("{e:#}")),
        }
    }

    /// `POST /api/marks {viewpoint, clicks, key}`: commits an image's clicks.
    pub(super) fn mark_commit(&self, req: &Request, host: &str) -> Response {
        if let Some(r) = Self::cross_origin(req, host) {
            return r;
        }
        let b = match bodies::marks(&req.body, true) {
            Ok(b) => b,
            Err(r) => return r,
        };
        let (w, h, _) = match self.capture_to_mark(b.viewpoint) {
            Ok(c) => c,
            Err(r) => return r,
        };
        if let Err(r) = check_clicks(&b.clicks, w, h) {
            return r;
        }
        let outcome = self
            .stores
            .with(|s| s.put_mark(b.viewpoint, &b.clicks, "web", &b.key));
        let saved = |repeat: bool| {
            let marked = self
                .stores
                .with(|s| Ok((s.marks()?.len(), s.mark_images()?.len())))
                .unwrap_or((0, 0));
            json_response(
                200,
                &serde_json::json!({"stored": true, "repeat": repeat, "viewpoint": b.viewpoint,
                    "clicks": b.clicks.len(), "marked": marked.0, "total": marked.1}),
            )
        };
        match outcome {
            Ok(MarkOutcome::Stored) => {
                tracing::info!(
                    viewpoint = b.viewpoint,
                    clicks = b.clicks.len(),
                    "marks stored"
                );
                saved(false)
            }
            Ok(MarkOutcome::Repeat) => saved(true),
            Ok(MarkOutcome::KeyUsedOtherwise) => error(
                409,
                format!("key {:?} already stored other marks; nothing was changed: send these marks with a new key", b.key),
            ),
            Ok(MarkOutcome::UnknownImage) => error(
                404,
                format!("viewpoint {} is not one of the images to mark", b.viewpoint),
            ),
            Err(e) => store_error(e.into(), "the marks were NOT stored"),
        }
    }

    /// `POST /api/marks/done {done}`: the inspector has finished (or reopens) marking.
    pub(super) fn marks_finished(&self, req: &Request, host: &str) -> Response {
        if let Some(r) = Self::cross_origin(req, host) {
            return r;
        }
        let done = match bodies::done(&req.body) {
            Ok(d) => d,
            Err(r) => return r,
        };
        let marked = match self.stores.with(|s| s.marks()) {
            Ok(m) => m.len(),
            Err(e) => return store_error(e.into(), "the marks could not be read"),
        };
        if done && marked == 0 {
            return error(
                409,
                "no image is marked yet: click on the damage in at least one image and save it first",
            );
        }
        match self.stores.with(|s| s.set_marks_done(done)) {
            Ok(()) => json_response(200, &serde_json::json!({"done": done, "marked": marked})),
            Err(e) => store_error(e.into(), "marking's end was NOT stored"),
        }
    }
}

/// The capture with the mask tinted magenta and the clicks drawn (green: damage, red: not).
fn overlay(rgb: &[u8], mask: &[u8], clicks: &[Click], w: usize, h: usize) -> Vec<u8> {
    let mut out = rgb.to_vec();
    for (j, m) in mask.iter().enumerate() {
        if *m > 0 {
            let p = &mut out[j * 3..j * 3 + 3];
            p[0] = ((p[0] as u16 + 255) / 2) as u8;
            p[1] = (p[1] as u16 / 3) as u8;
            p[2] = ((p[2] as u16 + 255) / 2) as u8;
        }
    }
    for c in clicks {
        let colour = if c.positive {
            [0, 230, 0]
        } else {
            [255, 40, 40]
        };
        let (cx, cy) = (c.x as isize, c.y as isize);
        for dy in -2isize..=2 {
            for dx in -2isize..=2 {
                let (x, y) = (cx + dx, cy + dy);
                if dx * dx + dy * dy <= 5
                    && x >= 0
                    && y >= 0
                    && (x as usize) < w
                    && (y as usize) < h
                {
                    out[(y as usize * w + x as usize) * 3..][..3].copy_from_slice(&colour);
                }
            }
        }
    }
    out
}
