//! The report: `report.md` in the layout of the paper's Table II, and the
//! figures — reward-model accuracy and PPO return per round (convergence),
//! the trajectories of random vs RLHF, and ROI crops side by side.

use std::path::Path;

use anyhow::Context;
use plotters::prelude::*;
use protocol::{CameraIntrinsics, Description};

use crate::cache::CaptureCache;
use crate::recon::{JobControl, Reconstructor, View};
use crate::results::{EvalView, MeanStd, Report, VsRandom};
use crate::stats::Estimate;

pub(crate) const ORDER: [(&str, &str); 5] = [
    ("random", "Random"),
    ("coverage", "Coverage NBV"),
    ("roi_nbv", "ROI-aware NBV"),
    ("rlhf", "RLHF (ours)"),
    ("oracle", "Oracle-greedy"),
];

pub(crate) fn cell(m: Option<&MeanStd>, digits: usize) -> String {
    m.map(|m| format!("{:.*} ± {:.*}", digits, m.mean, digits, m.std))
        .unwrap_or_else(|| "N/A".into())
}

/// Table II's columns.
pub const TABLE_II_HEADER: [&str; 7] = [
    "Policy",
    "Path length (m)",
    "PSNR ↑",
    "SSIM ↑",
    "LPIPS ↓",
    "ROI PSNR ↑",
    "ROI SSIM ↑",
];

/// Table II's rows as written: each policy the report holds, in the
/// paper's order, mean ± std.
pub fn table_ii_rows(r: &Report) -> Vec<[String; 7]> {
    ORDER
        .iter()
        .filter_map(|(key, name)| {
            let p = r.policies.get(*key)?;
            Some([
                name.to_string(),
                cell(Some(&p.path_length_m), 2),
                cell(Some(&p.psnr), 2),
                cell(Some(&p.ssim), 3),
                cell(p.lpips.as_ref(), 3),
                cell(p.roi_psnr.as_ref(), 2),
                cell(p.roi_ssim.as_ref(), 3),
            ])
        })
        .collect()
}

/// The report's figures (`<name>.png` in the session folder).
pub const FIGURES: [&str; 3] = ["roi_crops", "convergence", "trajectories"];

/// Table II as Markdown, with the session's facts around it.
pub fn markdown(r: &Report) -> String {
    let mut s = format!(
        "# PrefView session report\n\nScene `{}`, reconstruction backend `{}`, {} viewpoints per trajectory, {} preference queries, reward-model accuracy {}, motion-cost λ = {}.\n\n",
        r.scene,
        r.backend,
        r.steps_per_trajectory,
        r.preference_queries,
        r.reward_model_accuracy.map(|a| format!("{:.0} %", a * 100.0)).unwrap_or_else(|| "N/A".into()),
        r.motion_cost_lambda
    );
    if let Some(f) = &r.fidelity {
        s += &format!(
            "Fidelity: the segments the operator compares and every score below are reconstructed and rendered at {}×{} (full); oracle-greedy searches its candidates with {}-iteration {} reconstructions at {}×{} (quick).\n\n",
            f.full[0], f.full[1], f.quick_iterations, f.quick_backend, f.quick[0], f.quick[1]
        );
    }
    match &r.roi {
        Some(roi) => {
            let iou = |v: &Option<[f64; 2]>| match v {
                Some([mean, min]) => format!("IoU {mean:.2} on average, {min:.2} at worst"),
                None => "not known (the camera sent no masks)".into(),
            };
            s += &format!(
                "Regions of interest: marked by the inspector ({}) on {} images of the first step with {} clicks, segmented by the `{}` segmenter, lifted to `base_link` and projected into every view. Against the camera's ground-truth masks: candidate views {}, evaluation views {}.\n\n",
                roi.operator,
                roi.marked_images,
                roi.clicks,
                roi.segmenter,
                iou(&roi.candidates_iou),
                iou(&roi.evaluation_iou)
            );
        }
        None => s += "Regions of interest: the camera's masks (the scene's ground truth).\n\n",
    }
    s += &format!("| {} |\n", TABLE_II_HEADER.join(" | "));
    s += &format!("|{}\n", "---|".repeat(TABLE_II_HEADER.len()));
    for row in table_ii_rows(r) {
        s += &format!("| {} |\n", row.join(" | "));
    }
    s += "\nMean ± std over the evaluation trajectories; PSNR/SSIM of renders at the held-out evaluation viewpoints against their captures, whole image and inside the ROI mask. LPIPS is N/A: no LPIPS network was supplied, and it is never estimated.\n\n";
    s += &by_kind(r);
    s += &paired(r);
    s += "\n## Rounds\n\n| Round | Preferences | Reward accuracy, cross-validated (95 % CI) | Reward accuracy (train) | Mean PPO return (last rollout) | Segment ROI PSNR |\n|---|---|---|---|---|---|\n";
    for x in &r.rounds {
        s += &format!(
            "| {} | {} | {} | {:.2} | {} | {} |\n",
            x.round,
            x.preferences,
            match (x.reward_holdout_accuracy, x.reward_holdout_ci95) {
                (Some(a), Some([lo, hi])) => format!(
                    "{a:.2} ({lo:.2} to {hi:.2}, {} answers)",
                    x.reward_holdout_pairs
                ),
                (Some(a), None) => format!("{a:.2}"),
                _ => "N/A".into(),
            },
            x.reward_train_accuracy,
            x.ppo_returns
                .last()
                .map(|v| format!("{v:.3}"))
                .unwrap_or_default(),
            x.segment_roi_psnr
                .map(|v| format!("{v:.2}"))
                .unwrap_or_else(|| "N/A".into())
        );
    }
    s += "\nFigures: `convergence.png`, `trajectories.png`, `roi_crops.png`.\n";
    s
}

/// ROI PSNR by kind of region (the evaluation views' `roi_kind`), each policy
/// and its mean paired difference to random; empty without kinds.
fn by_kind(r: &Report) -> String {
    let kinds: std::collections::BTreeSet<&String> = r
        .policies
        .values()
        .flat_map(|p| p.roi_psnr_by_kind.keys())
        .collect();
    if kinds.is_empty() {
        return String::new();
    }
    let mut s = String::from("ROI PSNR by kind of region (the evaluation views of each kind), mean ± std over the starts; in brackets the mean paired difference to random:\n\n| Policy |");
    for k in &kinds {
        s += &format!(" `{k}` |");
    }
    s += "\n|---|";
    s += &"---|".repeat(kinds.len());
    s += "\n";
    let random = r.policies.get("random");
    for (key, name) in ORDER {
        let Some(p) = r.policies.get(key) else {
            continue;
        };
        s += &format!("| {name} |");
        for k in &kinds {
            let diff = match (
                p.roi_psnr_by_kind_per_start.get(*k),
                random.and_then(|r| r.roi_psnr_by_kind_per_start.get(*k)),
            ) {
                (Some(a), Some(b)) if key != "random" && a.len() == b.len() && !a.is_empty() => {
                    let d = a.iter().zip(b).map(|(x, y)| x - y).sum::<f64>() / a.len() as f64;
                    format!(" ({d:+.2})")
                }
                _ => String::new(),
            };
            s += &format!(" {}{diff} |", cell(p.roi_psnr_by_kind.get(*k), 2));
        }
        s += "\n";
    }
    s + "\n"
}

pub(crate) fn signed(e: &Estimate, digits: usize) -> String {
    format!(
        "{:+.*} ({:+.*} to {:+.*})",
        digits, e.mean, digits, e.ci95[0], digits, e.ci95[1]
    )
}

pub(crate) fn plain(mean: f64, ci95: Option<[f64; 2]>) -> String {
    match ci95 {
        Some([lo, hi]) => format!("{mean:.2} ({lo:.2} to {hi:.2})"),
        None => format!("{mean:.2} (unbounded)"),
    }
}

/// The paired comparison with random as a table, and one line on whether RLHF beat random.
fn paired(r: &Report) -> String {
    let mut s = "## Paired with random

"
    .to_string();
    let Some(v) = r.policies.get("rlhf").and_then(|p| p.vs_random.as_ref()) else {
        let starts = r.policies.get("random").map_or(0, |p| p.trajectories.len());
        return s
            + &if starts < 2 {
                format!("No confidence intervals: they need at least 2 paired evaluation starts (evaluation.trajectories = {starts}).\n")
            } else {
                "No confidence intervals: the paired comparison of RLHF with random could not be computed (the session log says why).\n".to_string()
            };
    };
    s += &format!(
        "Each policy against random from the same {} starts: the difference at each start (policy − random), the path lengths as a ratio of means (policy ÷ random), and the ROI gain as a share of oracle-greedy's, each with its 95 % percentile-bootstrap interval ({} resamples of the starts).\n\n",
        v.starts,
        crate::stats::RESAMPLES
    );
    s += &paired_rows(|key| r.policies.get(key).and_then(|p| p.vs_random.as_ref()));
    s + "\n" + &verdict(v) + "\n"
}

/// The paired comparison with random as table rows, one per policy `of` has one for.
pub(crate) fn paired_rows<'a>(of: impl Fn(&str) -> Option<&'a VsRandom>) -> String {
    let mut s = "| Policy | ROI PSNR − random (dB) | PSNR − random (dB) | Path length ÷ random | Share of oracle's ROI gain |\n|---|---|---|---|---|\n".to_string();
    for (key, name) in ORDER {
        if let Some(v) = of(key) {
            s += &format!(
                "| {name} | {} | {} | {} | {} |\n",
                v.roi_psnr_diff
                    .map(|e| signed(&e, 2))
                    .unwrap_or_else(|| "N/A".into()),
                signed(&v.psnr_diff, 2),
                plain(v.path_length_ratio.mean, Some(v.path_length_ratio.ci95)),
                match (key, v.headroom_fraction) {
                    ("oracle", _) => "1 (by definition)".into(),
                    (_, Some(h)) => plain(h.mean, h.ci95),
                    (_, None) => "N/A (oracle-greedy did not beat random)".into(),
                }
            );
        }
    }
    s
}

/// One sentence: did RLHF beat random on ROI PSNR, significantly?
pub fn verdict(v: &VsRandom) -> String {
    let Some(e) = v.roi_psnr_diff else {
        return format!("RLHF against random: no ROI was visible at the evaluation viewpoints, so there is no ROI-PSNR comparison (PSNR {} dB over {} paired starts).", signed(&v.psnr_diff, 1), v.starts);
    };
    // Two decimals: a bound of +0.004 must not read as "+0.0 … significant".
    let ci = format!(
        "95 % CI {:+.2} to {:+.2} over {} paired starts",
        e.ci95[0], e.ci95[1], v.starts
    );
    let m = e.mean;
    if e.above(0.0) {
        format!("RLHF beat random on ROI PSNR by {m:+.2} dB ({ci}): significant.")
    } else if e.below(0.0) {
        format!("RLHF was worse than random on ROI PSNR: {m:+.2} dB ({ci}), significantly.")
    } else if m > 0.0 {
        format!("RLHF beat random on ROI PSNR by {m:+.2} dB ({ci}): not significant.")
    } else {
        format!("RLHF did not beat random on ROI PSNR: {m:+.2} dB ({ci}), not significant.")
    }
}

fn convergence(path: &Path, r: &Report) -> anyhow::Result<()> {
    pictures::plot(path, (1200, 450), |root| {
        root.fill(&WHITE)?;
        let (left, right) = root.split_horizontally(600);
        let acc: Vec<(f64, f64)> = r
            .rounds
            .iter()
            .map(|x| {
                (
                    x.round as f64,
                    x.reward_holdout_accuracy.unwrap_or(x.reward_train_accuracy),
                )
            })
            .collect();
        let max_round = r.rounds.iter().map(|x| x.round).max().unwrap_or(0) as f64 + 0.5;
        let mut c = ChartBuilder::on(&left)
            .caption("reward-model accuracy per round", ("sans-serif", 20))
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(45)
            .build_cartesian_2d(-0.5..max_round, 0.0..1.05)?;
        c.configure_mesh()
            .x_desc("round")
            .y_desc("accuracy")
            .label_style(("sans-serif", 13))
            .draw()?;
        c.draw_series(LineSeries::new(acc.clone(), BLUE.stroke_width(2)))?;
        c.draw_series(acc.iter().map(|&p| Circle::new(p, 5, BLUE.filled())))?;
        let rets: Vec<(f64, f64)> = r
            .rounds
            .iter()
            .flat_map(|x| x.ppo_returns.iter().copied())
            .enumerate()
            .map(|(i, v)| (i as f64, v))
            .collect();
        let (lo, hi) = rets
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |a, p| {
                (a.0.min(p.1), a.1.max(p.1))
            });
        let (lo, hi) = if lo.is_finite() {
            (
                lo - 0.1 * (hi - lo).abs() - 1e-3,
                hi + 0.1 * (hi - lo).abs() + 1e-3,
            )
        } else {
            (0.0, 1.0)
        };
        let mut c = ChartBuilder::on(&right)
            .caption("PPO mean episode return", ("sans-serif", 20))
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(55)
            .build_cartesian_2d(0.0..(rets.len().max(2) as f64), lo..hi)?;
        c.configure_mesh()
            .x_desc("PPO update (all rounds)")
            .y_desc("return (r̂)")
            .label_style(("sans-serif", 13))
            .draw()?;
        c.draw_series(LineSeries::new(rets, RED.stroke_width(2)))?;
        Ok(())
    })
}

fn trajectories(path: &Path, r: &Report, d: &Description) -> anyhow::Result<()> {
    pictures::plot(path, (700, 650), |root| {
        root.fill(&WHITE)?;
        let pos = |id: u32| {
            d.viewpoint(id)
                .map(|v| {
                    (
                        v.0.world_from_camera.translation[0],
                        v.0.world_from_camera.translation[1],
                    )
                })
                .unwrap_or((0.0, 0.0))
        };
        let all: Vec<(f64, f64)> = d.candidates.iter().map(|v| pos(v.id)).collect();
        let (x0, x1) = all.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |a, p| {
            (a.0.min(p.0), a.1.max(p.0))
        });
        let (y0, y1) = all.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |a, p| {
            (a.0.min(p.1), a.1.max(p.1))
        });
        let mut c = ChartBuilder::on(root)
            .caption(
                "camera trajectories, top view (x, y) [m]",
                ("sans-serif", 20),
            )
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(50)
            .build_cartesian_2d(x0 - 0.03..x1 + 0.03, y0 - 0.03..y1 + 0.03)?;
        c.configure_mesh().label_style(("sans-serif", 13)).draw()?;
        c.draw_series(
            all.iter()
                .map(|&p| Circle::new(p, 3, BLACK.mix(0.3).filled())),
        )?;
        for (key, color) in [("random", RED), ("rlhf", BLUE)] {
            if let Some(t) = r.policies.get(key).and_then(|p| p.trajectories.first()) {
                let pts: Vec<(f64, f64)> = t.iter().map(|&id| pos(id)).collect();
                let len = r.policies[key].path_length_m.mean;
                c.draw_series(LineSeries::new(pts.clone(), color.stroke_width(2)))?
                    .label(format!("{key} (mean {len:.2} m)"))
                    .legend(move |(x, y)| {
                        PathElement::new(vec![(x, y), (x + 18, y)], color.stroke_width(2))
                    });
                c.draw_series(pts.iter().map(|&p| Circle::new(p, 5, color.filled())))?;
            }
        }
        pictures::legend(&mut c)?;
        Ok(())
    })
}

/// Crops around the ROI of the evaluation view with most ROI: ground truth | random | RLHF, 3× enlarged.
fn roi_crops(
    path: &Path,
    r: &Report,
    k: &CameraIntrinsics,
    cache: &CaptureCache,
    backend: &dyn Reconstructor,
    eval: &[EvalView],
) -> anyhow::Result<()> {
    let Some(EvalView {
        pose,
        rgb: truth,
        mask: Some(mask),
        ..
    }) = eval.iter().max_by_key(|e| {
        e.mask
            .as_ref()
            .map(|m| m.iter().filter(|&&v| v > 0).count())
            .unwrap_or(0)
    })
    else {
        return Ok(());
    };
    let (w, h) = (k.width as usize, k.height as usize);
    let inside: Vec<(usize, usize)> = (0..w * h)
        .filter(|&i| mask[i] > 0)
        .map(|i| (i % w, i / w))
        .collect();
    if inside.is_empty() {
        return Ok(());
    }
    let (cx, cy) = (
        inside.iter().map(|p| p.0).sum::<usize>() / inside.len(),
        inside.iter().map(|p| p.1).sum::<usize>() / inside.len(),
    );
    let half = (w.min(h) / 4).max(8);
    let (x0, y0) = (
        cx.saturating_sub(half).min(w - 2 * half),
        cy.saturating_sub(half).min(h - 2 * half),
    );
    let mut panels = vec![("Truth".to_string(), truth.clone())];
    for (key, name) in [
        ("random", "Random"),
        ("rlhf", "RLHF"),
        ("oracle", "Oracle-greedy"),
    ] {
        let Some(t) = r.policies.get(key).and_then(|p| p.trajectories.first()) else {
            continue;
        };
        let views: Vec<View> = t
            .iter()
            .filter_map(|id| cache.get(*id))
            .map(|c| View {
                rgb: c.rgb.clone(),
                mask: c.mask.clone(),
                world_from_camera: c.meta.world_from_camera.to_isometry().expect("pose"),
                intrinsics: *k,
            })
            .collect();
        panels.push((
            name.to_string(),
            backend
                .fit(&views, &JobControl::default())?
                .render(pose, k)
                .rgb,
        ));
    }
    // Each crop magnified to about 240 pixels, nearest neighbour, under its label.
    let side = 2 * half;
    let s = (240 / side).max(1);
    let (cell, label, gap) = (side * s, 28usize, 6usize);
    let (ow, oh) = (panels.len() * (cell + gap), cell + label + 22);
    pictures::plot(path, (ow as u32, oh as u32), |root| {
        root.fill(&WHITE)?;
        let style = ("sans-serif", 18).into_font().color(&BLACK);
        for (p, (name, img)) in panels.iter().enumerate() {
            let mut buf = vec![0u8; cell * cell * 3];
            for y in 0..cell {
                for x in 0..cell {
                    let src = ((y0 + y / s) * w + x0 + x / s) * 3;
                    buf[(y * cell + x) * 3..(y * cell + x) * 3 + 3]
                        .copy_from_slice(&img[src..src + 3]);
                }
            }
            let left = (p * (cell + gap)) as i32;
            root.draw_text(name, &style, (left + 4, 5))?;
            let bitmap = BitMapElement::with_owned_buffer(
                (left, label as i32),
                (cell as u32, cell as u32),
                buf,
            )
            .context("ROI crop buffer")?;
            root.draw(&bitmap)?;
        }
        root.draw_text(
            &format!(
                "{}×{} render, {} backend, first evaluation trajectory of each policy",
                w, h, r.backend
            ),
            &("sans-serif", 14).into_font().color(&BLACK),
            (4, (cell + label + 3) as i32),
        )?;
        Ok(())
    })
}

/// Writes the figures into `dir`.
pub fn plots(
    dir: &Path,
    r: &Report,
    d: &Description,
    k: &CameraIntrinsics,
    cache: &CaptureCache,
    backend: &dyn Reconstructor,
    eval: &[EvalView],
) -> anyhow::Result<()> {
    convergence(&dir.join("convergence.png"), r)?;
    trajectories(&dir.join("trajectories.png"), r, d)?;
    roi_crops(&dir.join("roi_crops.png"), r, k, cache, backend, eval)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn vs(roi: Option<[f64; 3]>) -> VsRandom {
        let e = |[mean, lo, hi]: [f64; 3]| Estimate {
            mean,
            ci95: [lo, hi],
        };
        VsRandom {
            starts: 16,
            roi_psnr_diff: roi.map(e),
            psnr_diff: e([-0.4, -0.9, 0.1]),
            path_length_ratio: e([0.8, 0.7, 0.9]),
            headroom_fraction: None,
        }
    }

    #[test]
    fn the_verdict_says_significant_only_when_the_interval_is_above_zero() {
        assert_eq!(
            verdict(&vs(Some([1.23, 0.41, 2.04]))),
            "RLHF beat random on ROI PSNR by +1.23 dB (95 % CI +0.41 to +2.04 over 16 paired starts): significant."
        );
        assert_eq!(
            verdict(&vs(Some([0.3, -0.2, 0.8]))),
            "RLHF beat random on ROI PSNR by +0.30 dB (95 % CI -0.20 to +0.80 over 16 paired starts): not significant."
        );
        assert_eq!(
            verdict(&vs(Some([-0.17, -0.48, 0.14]))),
            "RLHF did not beat random on ROI PSNR: -0.17 dB (95 % CI -0.48 to +0.14 over 16 paired starts), not significant."
        );
        assert!(verdict(&vs(Some([-1.0, -1.5, -0.5]))).ends_with("), significantly."));
        // A lower bound just above zero reads as above zero.
        assert!(verdict(&vs(Some([0.2, 0.004, 0.46]))).contains("CI +0.00 to +0.46"));
        assert!(verdict(&vs(None)).contains("no ROI-PSNR comparison"));
    }
}
