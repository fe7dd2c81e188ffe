//! The operator: who says which of two reconstructions is better.
//!
//! - [`SyntheticOperator`]: prefers the reconstruction whose renders at the
//!   evaluation viewpoints match the evaluation captures better inside the
//!   ROI, with Boltzmann noise and a mistake rate — as fallible as a person.
//! - [`FileOperator`]: writes each pair as images and a question file and
//!   reads the answer back (a person, or any tool, answers by writing a file).

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::metrics::Scores;

/// One side of a question.
#[derive(Debug, Clone, Serialize)]
pub struct Side {
    /// Segment id in the store.
    pub segment: i64,
    /// Viewpoint ids in order.
    pub viewpoints: Vec<u32>,
    /// End-effector path length, metres.
    pub path_length_m: f64,
    /// Scores of its reconstruction at the evaluation viewpoints.
    #[serde(skip)]
    pub scores: Scores,
    /// Renders of its reconstruction for a person to look at.
    pub images: Vec<PathBuf>,
}

/// A question: which of `a` and `b` is better?
#[derive(Debug, Clone, Serialize)]
pub struct Query {
    /// Idempotency key.
    pub pair: String,
    pub a: Side,
    pub b: Side,
}

/// `operator.kind`: who answers the questions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "lowercase")]
pub enum OperatorKind {
    /// A simulated inspector judging by the scores (Boltzmann-rational).
    Synthetic,
    /// A person (or script) answering through files in `<session>/queries/`.
    File,
    /// A person at the operator's web page.
    Web,
}

/// Operator knobs (config `[operator]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct OperatorConfig {
    /// Who answers: `synthetic`, `file` or `web`.
    pub kind: OperatorKind,
    /// Boltzmann temperature in dB of ROI-PSNR: P(a) = σ((s_a − s_b)/T).
    pub temperature_db: f64,
    /// Chance of answering the opposite of what was meant.
    pub mistake_rate: f64,
    /// Differences below this many dB are answered "can't tell".
    pub indifference_db: f64,
    /// How much the whole image counts beside the ROI, w in
    /// score = (1 − w)·ROI PSNR + w·PSNR: an inspector also wants the
    /// context around the damage (0: the ROI alone, as the paper's operator).
    pub whole_image_weight: f64,
    /// File operator: how long to wait for an answer, seconds.
    pub answer_timeout_s: f64,
    /// Seed of the synthetic operator's noise.
    pub seed: u64,
    /// Asynchronous operators (the web page): answers to wait for before the
    /// first reward model is trained; later rounds train on what is there.
    pub min_answers_before_training: u32,
}

impl Default for OperatorConfig {
    fn default() -> Self {
        Self {
            kind: OperatorKind::Synthetic,
            temperature_db: 0.3,
            mistake_rate: 0.05,
            indifference_db: 0.05,
            whole_image_weight: 0.0,
            answer_timeout_s: 600.0,
            seed: 5,
            min_answers_before_training: 4,
        }
    }
}

/// Answers questions with μ: 1 = a preferred, 0 = b preferred, 0.5 = can't tell.
pub trait Operator {
    /// Name stored with each answer.
    fn name(&self) -> &str;
    /// The answer to `q`.
    fn answer(&mut self, q: &Query) -> anyhow::Result<f64>;
    /// True when questions are posted to the store and answered elsewhere
    /// (the web page) while the session goes on; [`Operator::answer`] is then never called.
    fn asynchronous(&self) -> bool {
        false
    }
}

/// The person at the web page: questions are posted to the store, answers
/// arrive there from the page (see [`crate::web`]).
pub struct WebOperator;

impl Operator for WebOperator {
    fn name(&self) -> &str {
        "web"
    }
    fn answer(&mut self, _q: &Query) -> anyhow::Result<f64> {
        bail!("the web operator answers asynchronously through the page")
    }
    fn asynchronous(&self) -> bool {
        true
    }
}

/// The synthetic operator.
pub struct SyntheticOperator {
    cfg: OperatorConfig,
    rng: ChaCha8Rng,
}

impl SyntheticOperator {
    /// From the config.
    pub fn new(cfg: &OperatorConfig) -> Self {
        Self {
            cfg: cfg.clone(),
            rng: ChaCha8Rng::seed_from_u64(cfg.seed),
        }
    }

    /// What it judges at the evaluation viewpoints: ROI PSNR mixed with
    /// `whole_image_weight` of the whole image's PSNR (the whole image alone
    /// where no ROI is visible).
    pub fn score(s: &Scores, whole_image_weight: f64) -> f64 {
        match s.roi_psnr {
            Some(roi) => (1.0 - whole_image_weight) * roi + whole_image_weight * s.psnr,
            None => s.psnr,
        }
    }
}

impl Operator for SyntheticOperator {
    fn name(&self) -> &str {
        "synthetic"
    }

    fn answer(&mut self, q: &Query) -> anyhow::Result<f64> {
        let w = self.cfg.whole_image_weight;
        let d = Self::score(&q.a.scores, w) - Self::score(&q.b.scores, w);
        if d.abs() < self.cfg.indifference_db {
            return Ok(0.5);
        }
        let p_a = 1.0 / (1.0 + (-d / self.cfg.temperature_db.max(1e-9)).exp());
        let mut a_wins = self.rng.random::<f64>() < p_a;
        if self.rng.random::<f64>() < self.cfg.mistake_rate {
            a_wins = !a_wins;
        }
        Ok(if a_wins { 1.0 } else { 0.0 })
    }
}

/// The file operator: `<dir>/<pair>/question.json` (+ the images it names) out,
/// `<dir>/<pair>/answer.json` with `{"choice": "a" | "b" | "equal"}` back.
pub struct FileOperator {
    dir: PathBuf,
    timeout: Duration,
}

#[derive(Deserialize)]
struct FileAnswer {
    choice: String,
}

impl FileOperator {
    /// Questions go under `dir`.
    pub fn new(dir: &Path, timeout: Duration) -> Self {
        Self {
            dir: dir.into(),
            timeout,
        }
    }
}

impl Operator for FileOperator {
    fn name(&self) -> &str {
        "file"
    }

    fn answer(&mut self, q: &Query) -> anyhow::Result<f64> {
        let dir = self.dir.join(&q.pair);
        std::fs::create_dir_all(&dir)
            .with_context(|| format!("cannot create {}", dir.display()))?;
        let question = dir.join("question.json");
        if !question.exists() {
            crate::files::write_json(&question, q)?;
            eprintln!("question {}: compare the images named in {} and write {{\"choice\": \"a\"|\"b\"|\"equal\"}} to {}", q.pair, question.display(), dir.join("answer.json").display());
        }
        let answer = dir.join("answer.json");
        let started = Instant::now();
        loop {
            if let Ok(text) = std::fs::read_to_string(&answer) {
                let a: FileAnswer = serde_json::from_str(&text).with_context(|| {
                    format!(
                        "{} is not {{\"choice\": \"a\"|\"b\"|\"equal\"}}",
                        answer.display()
                    )
                })?;
                return match a.choice.as_str() {
                    "a" | "left" => Ok(1.0),
                    "b" | "right" => Ok(0.0),
                    "equal" | "cant_tell" => Ok(0.5),
                    other => bail!(
                        "{}: choice must be \"a\", \"b\" or \"equal\", got {other:?}",
                        answer.display()
                    ),
                };
            }
            if started.elapsed() > self.timeout {
                bail!(
                    "no answer in {} after {:.0} s (operator.answer_timeout_s)",
                    answer.display(),
                    self.timeout.as_secs_f64()
                );
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn side(id: i64, roi: f64) -> Side {
        Side {
            segment: id,
            viewpoints: vec![1, 2],
            path_length_m: 0.3,
            scores: Scores {
                psnr: 20.0,
                ssim: 0.5,
                roi_psnr: Some(roi),
                roi_ssim: Some(0.5),
                lpips: None,
            },
            images: vec![],
        }
    }

    #[test]
    fn synthetic_operator_prefers_better_roi_and_errs_at_its_rate() {
        let cfg = OperatorConfig {
            mistake_rate: 0.1,
            temperature_db: 0.01,
            ..Default::default()
        };
        let mut op = SyntheticOperator::new(&cfg);
        let q = Query {
            pair: "p".into(),
            a: side(1, 25.0),
            b: side(2, 22.0),
        };
        let n = 2000;
        let wins: f64 = (0..n).map(|_| op.answer(&q).unwrap()).sum();
        let rate = wins / n as f64;
        assert!((rate - 0.9).abs() < 0.03, "a chosen {rate}");
        let tie = Query {
            pair: "t".into(),
            a: side(1, 25.0),
            b: side(2, 25.01),
        };
        assert_eq!(op.answer(&tie).unwrap(), 0.5);
    }

    #[test]
    fn the_whole_image_weight_lets_context_outweigh_a_small_roi_gain() {
        // a: ROI 1 dB better, whole image 6 dB worse.
        let mut a = side(1, 25.0);
        a.scores.psnr = 16.0;
        let q = Query {
            pair: "w".into(),
            a,
            b: side(2, 24.0),
        };
        let answer = |w: f64| {
            SyntheticOperator::new(&OperatorConfig {
                mistake_rate: 0.0,
                temperature_db: 0.01,
                whole_image_weight: w,
                ..Default::default()
            })
            .answer(&q)
            .unwrap()
        };
        assert_eq!(answer(0.0), 1.0, "the ROI alone prefers a");
        // 0.75·25 + 0.25·16 = 22.75 against 0.75·24 + 0.25·20 = 23.
        assert_eq!(answer(0.25), 0.0, "with context, b");
        assert_eq!(SyntheticOperator::score(&q.a.scores, 1.0), 16.0);
    }

    #[test]
    fn file_operator_reads_the_written_answer() {
        let dir = std::env::temp_dir().join(format!("prefview-fileop-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let mut op = FileOperator::new(&dir, Duration::from_secs(10));
        let q = Query {
            pair: "pair-7".into(),
            a: side(1, 25.0),
            b: side(2, 22.0),
        };
        let d2 = dir.clone();
        let answerer = std::thread::spawn(move || {
            let qf = d2.join("pair-7/question.json");
            while !qf.exists() {
                std::thread::sleep(Duration::from_millis(20));
            }
            let q: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(&qf).unwrap()).unwrap();
            assert_eq!(q["a"]["segment"], 1);
            std::fs::write(d2.join("pair-7/answer.json"), r#"{"choice": "b"}"#).unwrap();
        });
        assert_eq!(op.answer(&q).unwrap(), 0.0);
        answerer.join().unwrap();
        let _ = std::fs::remove_dir_all(&dir);
    }
}
