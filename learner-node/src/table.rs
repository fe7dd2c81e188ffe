//! `learner-node table`: the paper's Table II over scenes × seeds × backends,
//! with confidence intervals, and RLHF's gain against the number of
//! preference queries.
//!
//! Every run is a whole main job (`learner-node demo`: the simulated control
//! node as a child process, a session over iceoryx2) in its own directory
//! under `<out>/runs/`. A run whose `report.json` exists is read back, not run
//! again, and a killed run resumes where its session stopped, so the table
//! command is resumable like a session. Sessions are bit-reproducible, so the
//! same command gives the same numbers.
//!
//! Pooling: the paired differences with random (and oracle-greedy's) of every
//! evaluation start of every run of a backend are pooled, and the intervals
//! are percentile bootstraps over those starts. Starts of one run share its
//! segments and reward model, so the intervals are somewhat narrower than a
//! bootstrap over runs would give; the per-scene rows show the spread between
//! scenes.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use anyhow::{bail, Context};
use plotters::prelude::*;
use serde::{Deserialize, Serialize};

use crate::config::{Backend, Config};
use crate::demo::{run_demo, DemoOptions};
use crate::files::write_json;
use crate::report::{cell, paired_rows, plain, signed, verdict, ORDER};
use crate::results::{MeanStd, PerStart, Report, VsRandom};
use crate::stats::{wilson, Estimate};

/// What to run.
#[derive(Debug, Clone)]
pub struct TableOptions {
    /// Where the runs, `table.md`, `table.json` and `query_curve.png` go.
    pub out: PathBuf,
    /// The learner configuration every run starts from.
    pub config: Config,
    /// The control node's TOML every run starts from (its `scene` is set per run).
    pub control_config: String,
    /// The control-node executable; next to this one when `None`.
    pub control_bin: Option<PathBuf>,
    /// Shipped scene names or scene files.
    pub scenes: Vec<String>,
    /// Session seeds; the operator's noise seed follows each.
    pub seeds: Vec<u64>,
    /// `recon.backend` of each table.
    pub backends: Vec<Backend>,
    /// Query budgets of the curve, run on the first backend and seed over every
    /// scene (the configuration's own budget comes from the main runs).
    pub queries: Vec<u32>,
}

/// One run of the table.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
pub struct RunKey {
    pub backend: Backend,
    pub scene: String,
    pub seed: u64,
    /// Preference queries the session asks.
    pub queries: u32,
}

impl RunKey {
    fn dir_name(&self) -> String {
        let scene: String = Path::new(&self.scene)
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| self.scene.clone())
            .chars()
            .map(|c| {
                if c.is_ascii_alphanumeric() || c == '-' {
                    c
                } else {
                    '_'
                }
            })
            .collect();
        format!(
            "{}-{scene}-seed{}-q{}",
            self.backend, self.seed, self.queries
        )
    }
}

/// One run's outcome, as the table keeps it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunSummary {
    pub key: RunKey,
    /// Its session directory.
    pub dir: PathBuf,
    /// RLHF against random in this run (none with fewer than 2 starts).
    pub rlhf_vs_random: Option<VsRandom>,
    /// The last round's cross-validated reward-model accuracy and the answers it counts.
    pub reward_holdout_accuracy: Option<f64>,
    pub reward_holdout_pairs: usize,
}

/// One policy's row of a backend's Table II, pooled over its runs' starts.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PooledRow {
    pub path_length_m: MeanStd,
    pub psnr: MeanStd,
    pub ssim: MeanStd,
    pub roi_psnr: Option<MeanStd>,
    pub roi_ssim: Option<MeanStd>,
    /// Paired with random over every start of every run (none for random).
    pub vs_random: Option<VsRandom>,
}

/// RLHF against random in one scene, pooled over its seeds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SceneRow {
    pub scene: String,
    pub runs: usize,
    pub rlhf_vs_random: Option<VsRandom>,
}

/// A backend's table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BackendTable {
    pub runs: usize,
    pub starts: usize,
    pub policies: BTreeMap<String, PooledRow>,
    pub scenes: Vec<SceneRow>,
    /// The final reward models' cross-validated accuracy, pooled over runs, with its Wilson interval.
    pub reward_holdout: Option<Estimate>,
    pub reward_holdout_pairs: usize,
    /// The most preference queries any of its runs asked.
    pub preference_queries: usize,
    /// ROI PSNR by kind of region, pooled over the starts of the runs whose
    /// evaluation views name kinds.
    #[serde(default)]
    pub by_kind: Vec<KindRow>,
}

/// One kind of region's ROI PSNR, pooled over starts.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct KindRow {
    /// `top`, `side`, `gap`, `bore` or `groove`.
    pub kind: String,
    /// Starts pooled.
    pub starts: usize,
    /// Each policy's mean ROI PSNR over those views.
    pub mean: BTreeMap<String, f64>,
    /// RLHF − random and oracle-greedy − random, paired by start, with 95 % bootstrap intervals.
    pub rlhf_vs_random: Option<Estimate>,
    pub oracle_vs_random: Option<Estimate>,
}

/// ROI PSNR by kind of region over `reports` (every policy's per-start values).
fn by_kind(reports: &[&Report]) -> Vec<KindRow> {
    let mut kinds: std::collections::BTreeSet<String> = Default::default();
    for r in reports {
        for p in r.policies.values() {
            kinds.extend(p.roi_psnr_by_kind_per_start.keys().cloned());
        }
    }
    kinds
        .into_iter()
        .filter_map(|kind| {
            let per = |name: &str| -> Vec<f64> {
                reports
                    .iter()
                    .filter_map(|r| r.policies.get(name))
                    .filter_map(|p| p.roi_psnr_by_kind_per_start.get(&kind))
                    .flatten()
                    .copied()
                    .collect()
            };
            let random = per("random");
            if random.is_empty() {
                return None;
            }
            let vs = |name: &str| {
                let p = per(name);
                crate::stats::paired_differences(&p, &random)
                    .ok()
                    .and_then(|d| crate::stats::bootstrap_mean(&d, 2000, POOL_SEED).ok())
            };
            Some(KindRow {
                starts: random.len(),
                mean: ORDER
                    .iter()
                    .filter_map(|(name, _)| {
                        let v = per(name);
                        (!v.is_empty())
                            .then(|| (name.to_string(), v.iter().sum::<f64>() / v.len() as f64))
                    })
                    .collect(),
                rlhf_vs_random: vs("rlhf"),
                oracle_vs_random: vs("oracle"),
                kind,
            })
        })
        .collect()
}

/// One point of the query curve.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CurvePoint {
    pub queries: u32,
    pub runs: usize,
    pub rlhf_vs_random: Option<VsRandom>,
    pub reward_holdout: Option<Estimate>,
}

/// `table.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Table {
    pub scenes: Vec<String>,
    pub seeds: Vec<u64>,
    pub backends: BTreeMap<String, BackendTable>,
    pub curve: Vec<CurvePoint>,
    pub runs: Vec<RunSummary>,
}

/// Queries a session with `cfg` asks: the first batch plus every round's.
pub fn budget(cfg: &Config) -> u32 {
    cfg.rlhf.initial_queries + cfg.rlhf.rounds * cfg.rlhf.queries_per_round
}

/// `cfg` asking `q` questions: half first, the rest spread over the rounds,
/// with enough exploration segments that the first batch has pairs to ask.
pub fn with_queries(cfg: &Config, q: u32) -> Config {
    let mut c = cfg.clone();
    let rounds = c.rlhf.rounds;
    let first = if rounds == 0 { q } else { q.div_ceil(2) };
    c.rlhf.initial_queries = first;
    c.rlhf.queries_per_round = if rounds == 0 {
        0
    } else {
        (q - first).div_ceil(rounds)
    };
    // n segments give n(n−1)/2 pairs; a fifth spare, for the random first batch to choose from.
    let needed = (1..)
        .find(|&n: &u32| n * (n - 1) / 2 >= first + first / 5)
        .unwrap_or(2);
    c.session.trajectories = c.session.trajectories.max(needed);
    c
}

/// Every run the options ask for, main runs first.
pub fn plan(opts: &TableOptions, base: &Config) -> Vec<RunKey> {
    let main_q = budget(base);
    let mut runs = Vec::new();
    for backend in &opts.backends {
        for scene in &opts.scenes {
            for &seed in &opts.seeds {
                runs.push(RunKey {
                    backend: *backend,
                    scene: scene.clone(),
                    seed,
                    queries: main_q,
                });
            }
        }
    }
    if let (Some(backend), Some(&seed)) = (opts.backends.first(), opts.seeds.first()) {
        let mut qs: Vec<u32> = opts
            .queries
            .iter()
            .copied()
            .filter(|&q| q != main_q)
            .collect();
        qs.sort_unstable();
        qs.dedup();
        for q in qs {
            for scene in &opts.scenes {
                runs.push(RunKey {
                    backend: *backend,
                    scene: scene.clone(),
                    seed,
                    queries: q,
                });
            }
        }
    }
    runs
}

/// The learner configuration of one run.
pub fn run_config(base: &Config, key: &RunKey) -> Config {
    let mut c = if key.queries == budget(base) {
        base.clone()
    } else {
        with_queries(base, key.queries)
    };
    c.recon.backend = key.backend;
    c.session.seed = key.seed;
    c.operator.seed = base
        .operator
        .seed
        .wrapping_add(key.seed.wrapping_mul(1_000_003));
    c
}

/// The control node's TOML of one run: `base` with its `scene` set.
pub fn run_control_config(base: &str, scene: &str) -> anyhow::Result<String> {
    let mut t: toml::Table =
        toml::from_str(base).context("the control-node config of the table is not valid TOML")?;
    t.insert("scene".into(), toml::Value::String(scene.into()));
    Ok(toml::to_string(&t)?)
}

/// "1 scene", "3 scenes".
fn count(n: usize, what: &str) -> String {
    format!("{n} {what}{}", if n == 1 { "" } else { "s" })
}

fn duration(s: f64) -> String {
    if s >= 90.0 {
        format!("{} min {:02} s", (s / 60.0) as u64, (s % 60.0) as u64)
    } else {
        format!("{s:.0} s")
    }
}

/// Runs (or reads back) every run, then writes `table.json`, `table.md` and `query_curve.png`.
pub fn run_table(opts: &TableOptions, stop: &AtomicBool) -> anyhow::Result<Table> {
    if opts.scenes.is_empty() || opts.seeds.is_empty() || opts.backends.is_empty() {
        bail!("the table needs at least one scene, one seed and one backend (--scenes, --seeds, --backends)");
    }
    opts.config
        .validate()
        .context("the table's learner config")?;
    let keys = plan(opts, &opts.config);
    // Each run's own configuration (its backend, its query budget), before
    // the first run: `--backends external` without `[recon.external]` fails
    // here, not hours in.
    for k in &keys {
        run_config(&opts.config, k)
            .validate()
            .with_context(|| format!("the learner config of the table's run {}", k.dir_name()))?;
    }
    let runs_dir = opts.out.join("runs");
    std::fs::create_dir_all(&runs_dir)
        .with_context(|| format!("cannot create {}", runs_dir.display()))?;
    tracing::info!(
        runs = keys.len(),
        out = %opts.out.display(),
        "the table: {} ({} × {} × {}{}); finished runs are read back",
        count(keys.len(), "run"),
        count(opts.scenes.len(), "scene"),
        count(opts.seeds.len(), "seed"),
        count(opts.backends.len(), "backend"),
        if keys.len() > opts.scenes.len() * opts.seeds.len() * opts.backends.len() {
            ", and the query curve"
        } else {
            ""
        }
    );
    let started = Instant::now();
    let mut ran = 0usize;
    let mut reports: Vec<(RunKey, PathBuf, Report)> = Vec::new();
    for (i, key) in keys.iter().enumerate() {
        if stop.load(Ordering::Relaxed) {
            bail!(crate::session::Interrupted);
        }
        let dir = runs_dir.join(key.dir_name());
        let report_path = dir.join("report.json");
        let report: Report = if report_path.exists() {
            read_report(&report_path)?
        } else {
            tracing::info!(
                "run {} of {}: {} on {}, seed {}, {} queries",
                i + 1,
                keys.len(),
                key.backend,
                key.scene,
                key.seed,
                key.queries
            );
            std::fs::create_dir_all(&dir)
                .with_context(|| format!("cannot create {}", dir.display()))?;
            let control = dir.join("control.toml");
            std::fs::write(
                &control,
                run_control_config(&opts.control_config, &key.scene)?,
            )
            .with_context(|| format!("cannot write {}", control.display()))?;
            let t = Instant::now();
            run_demo(
                &DemoOptions {
                    control_bin: opts.control_bin.clone(),
                    control_config: Some(control),
                    session_dir: dir.clone(),
                    config: run_config(&opts.config, key),
                },
                stop,
            )
            .with_context(|| {
                format!(
                    "run {} ({}); run the table again to resume it",
                    i + 1,
                    dir.display()
                )
            })?;
            ran += 1;
            let left = keys.len() - i - 1;
            let per = started.elapsed().as_secs_f64() / ran as f64;
            tracing::info!(
                "run {} of {} finished in {}; {left} to go (about {} at this pace)",
                i + 1,
                keys.len(),
                duration(t.elapsed().as_secs_f64()),
                duration(per * left as f64)
            );
            // Read back like a finished run's, so a resumed table pools the very same numbers.
            read_report(&report_path)?
        };
        reports.push((key.clone(), dir, report));
    }
    let table = aggregate(opts, &reports)?;
    write_json(&opts.out.join("table.json"), &table)?;
    let md = markdown(&table, &opts.config);
    std::fs::write(opts.out.join("table.md"), &md)
        .with_context(|| format!("cannot write {}", opts.out.join("table.md").display()))?;
    query_curve(&opts.out.join("query_curve.png"), &table)?;
    Ok(table)
}

fn read_report(path: &Path) -> anyhow::Result<Report> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| {
        format!(
            "{} is not a report this version reads; delete its run directory to run it again",
            path.display()
        )
    })
}

fn concat(parts: &[&PerStart]) -> PerStart {
    let opt = |f: &dyn Fn(&PerStart) -> Option<&Vec<f64>>| -> Option<Vec<f64>> {
        parts
            .iter()
            .map(|p| f(p).cloned())
            .collect::<Option<Vec<_>>>()
            .map(|v| v.concat())
    };
    PerStart {
        path_length_m: parts.iter().flat_map(|p| p.path_length_m.clone()).collect(),
        psnr: parts.iter().flat_map(|p| p.psnr.clone()).collect(),
        ssim: parts.iter().flat_map(|p| p.ssim.clone()).collect(),
        roi_psnr: opt(&|p| p.roi_psnr.as_ref()),
        roi_ssim: opt(&|p| p.roi_ssim.as_ref()),
    }
}

/// Seed of the pooled intervals' resamples: fixed, so the table is reproducible.
const POOL_SEED: u64 = 0x7ab1e;

/// RLHF (or every policy) against random, pooled over `reports`.
fn pooled(reports: &[&Report]) -> anyhow::Result<BTreeMap<String, PooledRow>> {
    let mut out = BTreeMap::new();
    let per = |name: &str| -> Option<PerStart> {
        reports
            .iter()
            .map(|r| r.policies.get(name).map(|p| &p.per_start))
            .collect::<Option<Vec<_>>>()
            .map(|v| concat(&v))
    };
    let (Some(random), oracle) = (per("random"), per("oracle")) else {
        bail!("a run's report has no random policy");
    };
    for (name, _) in ORDER {
        let Some(p) = per(name) else { continue };
        if p.psnr.is_empty() {
            continue;
        }
        let vs_random = (name != "random" && p.psnr.len() >= 2)
            .then(|| {
                VsRandom::of(
                    &p,
                    &random,
                    (name != "oracle").then_some(oracle.as_ref()).flatten(),
                    POOL_SEED,
                )
            })
            .transpose()?;
        out.insert(
            name.to_string(),
            PooledRow {
                path_length_m: MeanStd::of(&p.path_length_m).expect("non-empty"),
                psnr: MeanStd::of(&p.psnr).expect("non-empty"),
                ssim: MeanStd::of(&p.ssim).unwrap_or(MeanStd {
                    mean: 0.0,
                    std: 0.0,
                }),
                roi_psnr: p.roi_psnr.as_deref().and_then(MeanStd::of),
                roi_ssim: p.roi_ssim.as_deref().and_then(MeanStd::of),
                vs_random,
            },
        );
    }
    Ok(out)
}

fn final_accuracy(r: &Report) -> (Option<f64>, usize) {
    r.rounds
        .iter()
        .max_by_key(|x| x.round)
        .map_or((None, 0), |x| {
            (x.reward_holdout_accuracy, x.reward_holdout_pairs)
        })
}

/// Pools accuracies of several runs: right answers over decisive pairs, with the Wilson interval.
fn pooled_accuracy(reports: &[&Report]) -> (Option<Estimate>, usize) {
    let (mut right, mut n) = (0usize, 0usize);
    for r in reports {
        if let (Some(a), pairs) = final_accuracy(r) {
            right += (a * pairs as f64).round() as usize;
            n += pairs;
        }
    }
    (wilson(right, n), n)
}

/// The tables and the curve from the runs' reports.
pub fn aggregate(
    opts: &TableOptions,
    reports: &[(RunKey, PathBuf, Report)],
) -> anyhow::Result<Table> {
    let main_q = budget(&opts.config);
    let mut backends = BTreeMap::new();
    for b in &opts.backends {
        let mine: Vec<&(RunKey, PathBuf, Report)> = reports
            .iter()
            .filter(|(k, _, _)| &k.backend == b && k.queries == main_q)
            .collect();
        if mine.is_empty() {
            continue;
        }
        let all: Vec<&Report> = mine.iter().map(|x| &x.2).collect();
        let policies = pooled(&all)?;
        let scenes = opts
            .scenes
            .iter()
            .map(|scene| {
                let of: Vec<&Report> = mine
                    .iter()
                    .filter(|x| &x.0.scene == scene)
                    .map(|x| &x.2)
                    .collect();
                Ok(SceneRow {
                    scene: scene.clone(),
                    runs: of.len(),
                    rlhf_vs_random: pooled(&of)?.get("rlhf").and_then(|p| p.vs_random.clone()),
                })
            })
            .collect::<anyhow::Result<Vec<_>>>()?;
        let (reward_holdout, reward_holdout_pairs) = pooled_accuracy(&all);
        backends.insert(
            b.to_string(),
            BackendTable {
                runs: all.len(),
                starts: all
                    .iter()
                    .map(|r| {
                        r.policies
                            .get("random")
                            .map_or(0, |p| p.per_start.psnr.len())
                    })
                    .sum(),
                policies,
                scenes,
                reward_holdout,
                reward_holdout_pairs,
                preference_queries: all.iter().map(|r| r.preference_queries).max().unwrap_or(0),
                by_kind: by_kind(&all),
            },
        );
    }
    let mut curve = Vec::new();
    if let (Some(b), Some(&seed)) = (opts.backends.first(), opts.seeds.first()) {
        let mut qs: Vec<u32> = opts.queries.clone();
        qs.push(main_q);
        qs.sort_unstable();
        qs.dedup();
        if qs.len() > 1 {
            for q in qs {
                let of: Vec<&Report> = reports
                    .iter()
                    .filter(|(k, _, _)| &k.backend == b && k.seed == seed && k.queries == q)
                    .map(|x| &x.2)
                    .collect();
                if of.is_empty() {
                    continue;
                }
                let (reward_holdout, _) = pooled_accuracy(&of);
                curve.push(CurvePoint {
                    queries: q,
                    runs: of.len(),
                    rlhf_vs_random: pooled(&of)?.get("rlhf").and_then(|p| p.vs_random.clone()),
                    reward_holdout,
                });
            }
        }
    }
    let runs = reports
        .iter()
        .map(|(key, dir, r)| {
            let (acc, pairs) = final_accuracy(r);
            RunSummary {
                key: key.clone(),
                dir: dir.clone(),
                rlhf_vs_random: r.policies.get("rlhf").and_then(|p| p.vs_random.clone()),
                reward_holdout_accuracy: acc,
                reward_holdout_pairs: pairs,
            }
        })
        .collect();
    Ok(Table {
        scenes: opts.scenes.clone(),
        seeds: opts.seeds.clone(),
        backends,
        curve,
        runs,
    })
}

fn ci_or_na(e: Option<&Estimate>) -> String {
    e.map(|e| signed(e, 2)).unwrap_or_else(|| "N/A".into())
}

/// `table.md`: Table II per backend, the per-scene gains, the targets, the curve.
pub fn markdown(t: &Table, base: &Config) -> String {
    let mut s = format!(
        "# PrefView: Table II over scenes, seeds and backends\n\n{} {}; {} {}; {} viewpoints per trajectory; {} evaluation starts per policy and run, the same for every policy.\n\n",
        if t.scenes.len() == 1 { "Scene" } else { "Scenes" },
        t.scenes.iter().map(|x| format!("`{x}`")).collect::<Vec<_>>().join(", "),
        if t.seeds.len() == 1 { "seed" } else { "seeds" },
        t.seeds.iter().map(|x| x.to_string()).collect::<Vec<_>>().join(", "),
        base.session.steps,
        base.evaluation.trajectories,
    );
    for (backend, b) in &t.backends {
        s += &format!(
            "## Backend `{backend}`\n\n{}, {} paired starts in all, {} preference queries a run. Mean ± std over every start of every run.\n\n",
            count(b.runs, "run"), b.starts, b.preference_queries
        );
        s += "| Policy | Path length (m) | PSNR ↑ | SSIM ↑ | ROI PSNR ↑ | ROI SSIM ↑ |\n|---|---|---|---|---|---|\n";
        for (key, name) in ORDER {
            if let Some(p) = b.policies.get(key) {
                s += &format!(
                    "| {name} | {} | {} | {} | {} | {} |\n",
                    cell(Some(&p.path_length_m), 2),
                    cell(Some(&p.psnr), 2),
                    cell(Some(&p.ssim), 3),
                    cell(p.roi_psnr.as_ref(), 2),
                    cell(p.roi_ssim.as_ref(), 3)
                );
            }
        }
        s += "\nPaired with random at the same starts, 95 % percentile-bootstrap intervals over the pooled starts:\n\n";
        s += &paired_rows(|key| b.policies.get(key).and_then(|p| p.vs_random.as_ref()));
        if let Some(v) = b.policies.get("rlhf").and_then(|p| p.vs_random.as_ref()) {
            s += &format!("\n{}\n", verdict(v));
        }
        s += "\nRLHF − random per scene (ROI PSNR, dB, pooled over its seeds):\n\n| Scene | Runs | ROI PSNR − random | Path ÷ random | Share of oracle's gain |\n|---|---|---|---|---|\n";
        for row in &b.scenes {
            let v = row.rlhf_vs_random.as_ref();
            s += &format!(
                "| `{}` | {} | {} | {} | {} |\n",
                row.scene,
                row.runs,
                ci_or_na(v.and_then(|v| v.roi_psnr_diff.as_ref())),
                v.map(|v| plain(v.path_length_ratio.mean, Some(v.path_length_ratio.ci95)))
                    .unwrap_or_else(|| "N/A".into()),
                v.and_then(|v| v.headroom_fraction)
                    .map(|h| plain(h.mean, h.ci95))
                    .unwrap_or_else(|| "N/A".into())
            );
        }
        if !b.by_kind.is_empty() {
            s += "\nROI PSNR by kind of region (the evaluation views of each kind), pooled over the starts; paired differences with 95 % bootstrap intervals:\n\n| Region | Starts | Random | Coverage NBV | ROI-aware NBV | RLHF (ours) | Oracle-greedy | RLHF − random | Oracle − random |\n|---|---|---|---|---|---|---|---|---|\n";
            for k in &b.by_kind {
                let m = |name: &str| {
                    k.mean
                        .get(name)
                        .map(|v| format!("{v:.2}"))
                        .unwrap_or_else(|| "N/A".into())
                };
                s += &format!(
                    "| `{}` | {} | {} | {} | {} | {} | {} | {} | {} |\n",
                    k.kind,
                    k.starts,
                    m("random"),
                    m("coverage"),
                    m("roi_nbv"),
                    m("rlhf"),
                    m("oracle"),
                    ci_or_na(k.rlhf_vs_random.as_ref()),
                    ci_or_na(k.oracle_vs_random.as_ref())
                );
            }
        }
        s += &format!(
            "\nReward model (last round of each run), cross-validated accuracy on the operator's decisive answers: {}.\n\n",
            b.reward_holdout
                .map(|e| format!(
                    "{:.2} (95 % CI {:.2} to {:.2}, {} answers)",
                    e.mean, e.ci95[0], e.ci95[1], b.reward_holdout_pairs
                ))
                .unwrap_or_else(|| "N/A".into())
        );
        s += &targets(b);
    }
    if !t.curve.is_empty() {
        s += "## RLHF's gain against the number of preference queries\n\nFirst backend and seed, every scene. `query_curve.png` plots it.\n\n| Queries | Runs | ROI PSNR − random (dB) | Share of oracle's gain | Reward accuracy (cross-validated) |\n|---|---|---|---|---|\n";
        for p in &t.curve {
            let v = p.rlhf_vs_random.as_ref();
            s += &format!(
                "| {} | {} | {} | {} | {} |\n",
                p.queries,
                p.runs,
                ci_or_na(v.and_then(|v| v.roi_psnr_diff.as_ref())),
                v.and_then(|v| v.headroom_fraction)
                    .map(|h| plain(h.mean, h.ci95))
                    .unwrap_or_else(|| "N/A".into()),
                p.reward_holdout
                    .map(|e| plain(e.mean, Some(e.ci95)))
                    .unwrap_or_else(|| "N/A".into())
            );
        }
    }
    s
}

/// The targets, each met or missed, with the figure.
fn targets(b: &BackendTable) -> String {
    let mut s = "| Target | Measured | Met |\n|---|---|---|\n".to_string();
    let yes = |ok: bool| if ok { "yes" } else { "no" };
    let rlhf = b.policies.get("rlhf");
    let v = rlhf.and_then(|p| p.vs_random.as_ref());
    if let Some(e) = v.and_then(|v| v.roi_psnr_diff) {
        s += &format!(
            "| RLHF ROI PSNR ≥ random + 3 dB, CI above 0 | {} | {} |\n",
            signed(&e, 2),
            yes(e.mean >= 3.0 && e.above(0.0))
        );
    }
    if let Some(h) = v.and_then(|v| v.headroom_fraction) {
        s += &format!(
            "| ≥ 70 % of oracle-greedy's gain | {} | {} |\n",
            plain(h.mean, h.ci95),
            yes(h.mean >= 0.7)
        );
    }
    if let (Some(r), Some(c)) = (
        rlhf.and_then(|p| p.roi_psnr),
        b.policies.get("roi_nbv").and_then(|p| p.roi_psnr),
    ) {
        s += &format!(
            "| RLHF within 1 dB of the ROI-aware NBV (ROI PSNR) | {:.2} vs {:.2} | {} |\n",
            r.mean,
            c.mean,
            yes(r.mean >= c.mean - 1.0)
        );
    }
    if let Some(v) = v {
        let p = v.path_length_ratio;
        s += &format!(
            "| Path ≤ 0.69 × random, CI below 1 | {} | {} |\n",
            plain(p.mean, Some(p.ci95)),
            yes(p.mean <= 0.69 && p.below(1.0))
        );
        s += &format!(
            "| Whole-image PSNR ≥ random − 1 dB | {} | {} |\n",
            signed(&v.psnr_diff, 2),
            yes(v.psnr_diff.mean >= -1.0)
        );
    }
    s += &format!(
        "| ≤ 60 preference queries | {} | {} |\n\n",
        b.preference_queries,
        yes(b.preference_queries <= 60)
    );
    s
}

/// `query_curve.png`: RLHF − random (ROI PSNR) with its interval, and the
/// reward model's accuracy, against the number of queries.
fn query_curve(path: &Path, t: &Table) -> anyhow::Result<()> {
    let pts: Vec<(f64, Estimate)> = t
        .curve
        .iter()
        .filter_map(|p| {
            p.rlhf_vs_random
                .as_ref()
                .and_then(|v| v.roi_psnr_diff)
                .map(|e| (p.queries as f64, e))
        })
        .collect();
    if pts.is_empty() {
        return Ok(());
    }
    pictures::plot(path, (1200, 450), |root| {
        root.fill(&WHITE)?;
        let (left, right) = root.split_horizontally(600);
        let x_max = pts.iter().map(|p| p.0).fold(0.0, f64::max) * 1.1 + 1.0;
        let lo = pts.iter().map(|p| p.1.ci95[0]).fold(0.0, f64::min) - 0.2;
        let hi = pts.iter().map(|p| p.1.ci95[1]).fold(0.0, f64::max) + 0.2;
        let mut c = ChartBuilder::on(&left)
            .caption("RLHF − random, ROI PSNR (dB, 95 % CI)", ("sans-serif", 20))
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(45)
            .build_cartesian_2d(0.0..x_max, lo..hi)?;
        c.configure_mesh().x_desc("preference queries").draw()?;
        c.draw_series(LineSeries::new(
            [(0.0, 0.0), (x_max, 0.0)],
            BLACK.mix(0.4).stroke_width(1),
        ))?;
        estimates(&mut c, &pts, BLUE)?;
        let acc: Vec<(f64, Estimate)> = t
            .curve
            .iter()
            .filter_map(|p| p.reward_holdout.map(|e| (p.queries as f64, e)))
            .collect();
        let mut c = ChartBuilder::on(&right)
            .caption("reward model, cross-validated accuracy", ("sans-serif", 20))
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(45)
            .build_cartesian_2d(0.0..x_max, 0.0..1.05)?;
        c.configure_mesh().x_desc("preference queries").draw()?;
        estimates(&mut c, &acc, RED)?;
        Ok(())
    })
}

/// Estimates against the number of queries: the means joined by a line,
/// each with its 95 % interval as a bar and a dot.
fn estimates<'a>(
    c: &mut ChartContext<
        'a,
        BitMapBackend<'a>,
        Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
    >,
    pts: &[(f64, Estimate)],
    colour: RGBColor,
) -> anyhow::Result<()> {
    c.draw_series(LineSeries::new(
        pts.iter().map(|p| (p.0, p.1.mean)),
        colour.stroke_width(2),
    ))?;
    c.draw_series(pts.iter().map(|p| {
        PathElement::new(
            vec![(p.0, p.1.ci95[0]), (p.0, p.1.ci95[1])],
            colour.stroke_width(2),
        )
    }))?;
    c.draw_series(
        pts.iter()
            .map(|p| Circle::new((p.0, p.1.mean), 4, colour.filled())),
    )?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn opts() -> TableOptions {
        TableOptions {
            out: PathBuf::from("t"),
            config: Config::default(),
            control_config: String::new(),
            control_bin: None,
            scenes: vec!["tiles-3x3".into(), "tiles-2x4".into()],
            seeds: vec![1, 2],
            backends: vec![Backend::Grid],
            queries: vec![24, 200],
        }
    }

    #[test]
    fn the_plan_has_every_main_run_and_the_curve_on_the_first_seed() {
        let o = opts();
        let main_q = budget(&o.config);
        let keys = plan(&o, &o.config);
        assert_eq!(keys.iter().filter(|k| k.queries == main_q).count(), 4);
        let curve: Vec<&RunKey> = keys.iter().filter(|k| k.queries != main_q).collect();
        assert_eq!(curve.len(), 4, "{curve:?}");
        assert!(curve.iter().all(|k| k.seed == 1));
        // Distinct directories.
        let mut dirs: Vec<String> = keys.iter().map(|k| k.dir_name()).collect();
        dirs.sort();
        dirs.dedup();
        assert_eq!(dirs.len(), keys.len());
    }

    #[test]
    fn a_query_budget_is_asked_exactly_and_has_pairs_to_ask_from() {
        let base = Config::default();
        for q in [24, 48, 96, 200, 7] {
            let c = with_queries(&base, q);
            assert!(
                budget(&c) >= q && budget(&c) < q + c.rlhf.rounds.max(1),
                "{q}: {}",
                budget(&c)
            );
            let n = c.session.trajectories;
            assert!(
                n * (n - 1) / 2 >= c.rlhf.initial_queries,
                "{q}: {n} segments"
            );
        }
    }

    #[test]
    fn the_control_config_gets_the_scene_and_keeps_the_rest() {
        let t = run_control_config("[camera]\nwidth = 320\n", "tiles-2x4").unwrap();
        let v: toml::Table = toml::from_str(&t).unwrap();
        assert_eq!(v["scene"].as_str(), Some("tiles-2x4"));
        assert_eq!(v["camera"]["width"].as_integer(), Some(320));
        assert!(run_control_config("[camera", "x").is_err());
    }
}
