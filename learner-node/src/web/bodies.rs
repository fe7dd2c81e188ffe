//! The page's request inputs, read and checked before anything touches the
//! store: the query string; the bodies' UTF-8, JSON shape, choice,
//! idempotency key and clicks.
//! Each error is the 400 the client gets, naming what was wrong. Pure
//! functions of the bytes, so the fuzz target `web_bodies` drives exactly
//! what a hostile client reaches.

use serde::Deserialize;

use super::error;
use super::server::Response;
use crate::roi::Click;

/// The query string's `key=value` pairs, percent-decoded (`+` is a space).
pub(super) fn query(url: &str) -> Vec<(String, String)> {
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

/// Clicks one image may carry: more is a client's mistake, not marking.
pub const MAX_CLICKS: usize = 64;
/// The longest idempotency key accepted.
pub const MAX_KEY: usize = 200;

/// `POST /api/answer {pair, choice, key}`.
#[derive(Debug, Deserialize)]
pub struct AnswerBody {
    pub pair: String,
    /// `left` (= a), `right` (= b) or `equal`.
    pub choice: String,
    /// Idempotency key: the page makes one per pair and resends it on retry.
    pub key: String,
}

/// An answer as the store takes it.
#[derive(Debug)]
pub struct Answer {
    pub pair: String,
    /// Probability that the left (a) reconstruction is preferred.
    pub mu: f64,
    pub choice: String,
    pub key: String,
}

/// `POST /api/marks {viewpoint, clicks, key}` and `/api/marks/preview {viewpoint, clicks}`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MarksBody {
    pub viewpoint: u32,
    pub clicks: Vec<Click>,
    /// Idempotency key (commits only): the page makes one per version of an image's marks.
    #[serde(default)]
    pub key: String,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct DoneBody {
    done: bool,
}

/// A JSON body of the given shape (named in the error).
pub fn json<T: serde::de::DeserializeOwned>(body: &[u8], shape: &str) -> Result<T, Response> {
    let text = std::str::from_utf8(body).map_err(|_| error(400, "the body is not UTF-8 text"))?;
    serde_json::from_str(text)
        .map_err(|e| error(400, format!("the body must be JSON {shape}: {e}")))
}

fn check_key(key: &str) -> Result<(), Response> {
    if key.is_empty() || key.len() > MAX_KEY {
        return Err(error(
            400,
            format!("key (the idempotency key) must be 1 to {MAX_KEY} characters"),
        ));
    }
    Ok(())
}

/// An answer's body, checked.
pub fn answer(body: &[u8]) -> Result<Answer, Response> {
    let a: AnswerBody = json(body, "{\"pair\", \"choice\", \"key\"}")?;
    let mu = match a.choice.as_str() {
        "left" | "a" => 1.0,
        "right" | "b" => 0.0,
        "equal" => 0.5,
        other => {
            return Err(error(
                400,
                format!("choice must be \"left\", \"right\" or \"equal\" (got {other:?})"),
            ))
        }
    };
    check_key(&a.key)?;
    Ok(Answer {
        pair: a.pair,
        mu,
        choice: a.choice,
        key: a.key,
    })
}

/// A marks body; a commit must carry a key.
pub fn marks(body: &[u8], commit: bool) -> Result<MarksBody, Response> {
    let shape = if commit {
        "{\"viewpoint\", \"clicks\", \"key\"}"
    } else {
        "{\"viewpoint\", \"clicks\"}"
    };
    let b: MarksBody = json(body, shape)?;
    if commit {
        check_key(&b.key)?;
    }
    if b.clicks.len() > MAX_CLICKS {
        return Err(error(
            400,
            format!(
                "{} clicks on one image; at most {MAX_CLICKS}",
                b.clicks.len()
            ),
        ));
    }
    Ok(b)
}

/// `POST /api/marks/done {done}`.
pub fn done(body: &[u8]) -> Result<bool, Response> {
    json::<DoneBody>(body, "{\"done\": true}").map(|b| b.done)
}

/// Checks clicks against the image: finite, inside, not too many.
pub fn check_clicks(clicks: &[Click], w: u32, h: u32) -> Result<(), Response> {
    if clicks.len() > MAX_CLICKS {
        return Err(error(
            400,
            format!("{} clicks on one image; at most {MAX_CLICKS}", clicks.len()),
        ));
    }
    if let Some(c) = clicks.iter().find(|c| {
        !(c.x.is_finite() && c.y.is_finite())
            || c.x < 0.0
            || c.y < 0.0
            || c.x >= w as f64
            || c.y >= h as f64
    }) {
        return Err(error(
            400,
            format!(
                "click ({}, {}) is outside the {w}×{h} image (pixel coordinates, corner at 0)",
                c.x, c.y
            ),
        ));
    }
    Ok(())
}
