//! What the page says of the session behind it: the step it is in (from
//! its `phase.json` and whether a learner holds its folder), and once it is
//! finished its report's Table II and figures.

use std::path::Path;

use serde::Serialize;

use crate::files::{read_phase, session_running, Phase};
use crate::report::{table_ii_rows, FIGURES, TABLE_II_HEADER};
use crate::results::Report;

/// The session's state, as `/api/state` sends it.
#[derive(Debug, Serialize)]
pub struct SessionStatus {
    /// `exploring`, `marking`, `asking`, `learning`, `evaluating` (a learner
    /// runs in the folder), `finished`, `stopped` (no learner runs, no
    /// report), or `starting` (a learner runs and has not said its step).
    pub state: String,
    /// The step it is in, or was in when it stopped.
    pub phase: Option<Phase>,
    /// The RLHF round of that step.
    pub round: u32,
    /// Seconds since it entered that step.
    pub for_s: Option<f64>,
    /// A finished session's report.
    pub report: Option<ReportView>,
}

/// A finished session's Table II and figures.
#[derive(Debug, Serialize)]
pub struct ReportView {
    pub header: [&'static str; 7],
    pub rows: Vec<[String; 7]>,
    /// RLHF against random on the same starts, as a sentence (none without pairs).
    pub rlhf_vs_random: Option<String>,
    /// The figures the folder holds, by name (`/api/figure?name=…`).
    pub figures: Vec<&'static str>,
}

/// A step's name as `phase.json` spells it (its serde name, one spelling).
fn name(p: Phase) -> String {
    serde_json::to_value(p)
        .ok()
        .and_then(|v| v.as_str().map(str::to_string))
        .expect("a phase serialises as its name")
}

/// The report of a finished session in `dir`, if it has one that reads.
fn finished_report(dir: &Path) -> Option<Report> {
    let text = std::fs::read_to_string(dir.join("report.json")).ok()?;
    serde_json::from_str(&text).ok()
}

/// `dir`'s state now.
pub fn session_status(dir: &Path) -> SessionStatus {
    let record = read_phase(dir);
    let phase = record.map(|r| r.phase);
    // Sessions older than phase.json: a report says finished.
    let report = match phase {
        Some(Phase::Finished) | None => finished_report(dir),
        Some(_) => None,
    };
    let state = match (&report, phase) {
        (Some(_), _) => name(Phase::Finished),
        (None, _) if !session_running(dir) => "stopped".into(),
        (None, Some(p)) => name(p),
        (None, None) => "starting".into(),
    };
    SessionStatus {
        state,
        phase,
        round: record.map_or(0, |r| r.round),
        for_s: record.map(|r| (recon::unix_seconds() - r.since_unix_s).max(0.0)),
        report: report.map(|r| ReportView {
            header: TABLE_II_HEADER,
            rows: table_ii_rows(&r),
            rlhf_vs_random: r
                .policies
                .get("rlhf")
                .and_then(|p| p.vs_random.as_ref())
                .map(|v| {
                    let roi = v
                        .roi_psnr_diff
                        .as_ref()
                        .map(|d| {
                            format!(
                                "ROI PSNR {:+.2} dB (95 % CI {:+.2} to {:+.2})",
                                d.mean, d.ci95[0], d.ci95[1]
                            )
                        })
                        .unwrap_or_else(|| "ROI PSNR not known".into());
                    format!(
                        "RLHF against random on the same {} starts: {roi}, path length ×{:.2} (95 % CI {:.2} to {:.2}).",
                        v.starts,
                        v.path_length_ratio.mean,
                        v.path_length_ratio.ci95[0],
                        v.path_length_ratio.ci95[1]
                    )
                }),
            figures: FIGURES
                .into_iter()
                .filter(|f| dir.join(format!("{f}.png")).is_file())
                .collect(),
        }),
    }
}

/// The bytes of figure `name` of `dir`'s report: only the report's own
/// figures are served, by name, never a path.
pub fn figure(dir: &Path, name: &str) -> Option<Vec<u8>> {
    let name = FIGURES.into_iter().find(|f| *f == name)?;
    std::fs::read(dir.join(format!("{name}.png"))).ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_state_follows_the_phase_file_the_lock_and_the_report() {
        let dir = std::env::temp_dir().join(format!("prefview-status-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        // Nothing there: no learner, no report.
        assert_eq!(session_status(&dir).state, "stopped");
        let lock = crate::files::lock_session_dir(&dir).unwrap();
        assert_eq!(session_status(&dir).state, "starting");
        crate::files::write_phase(&dir, Phase::Learning, 2).unwrap();
        let s = session_status(&dir);
        assert_eq!(
            (s.state.as_str(), s.phase, s.round),
            ("learning", Some(Phase::Learning), 2)
        );
        assert!(s.for_s.is_some_and(|t| (0.0..60.0).contains(&t)), "{s:?}");
        drop(lock);
        // The learner is gone mid-step: stopped, in the step it was in.
        let s = session_status(&dir);
        assert_eq!(
            (s.state.as_str(), s.phase),
            ("stopped", Some(Phase::Learning))
        );
        assert!(s.report.is_none());
        // Finished without a readable report is not finished.
        crate::files::write_phase(&dir, Phase::Finished, 2).unwrap();
        std::fs::write(dir.join("report.json"), "{").unwrap();
        assert_eq!(session_status(&dir).state, "stopped");
        // Figures are served by their names only.
        std::fs::write(dir.join("roi_crops.png"), b"\x89PNG").unwrap();
        assert_eq!(figure(&dir, "roi_crops").as_deref(), Some(&b"\x89PNG"[..]));
        for bad in ["../roi_crops", "roi_crops.png", "report", ""] {
            assert!(figure(&dir, bad).is_none(), "{bad}");
        }
        assert!(figure(&dir, "convergence").is_none(), "not written");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
