//! `learner-node table` as a user runs it: every run a whole demo (the control
//! node as a child process, the session over iceoryx2), the table pooled
//! from their reports, and the same command again reading the runs back.

use std::process::Command;
use std::time::Duration;

use tests::{bin, small_control_config, small_learner_config, tempdir, Proc};

fn table_command(
    out: &std::path::Path,
    learner: &std::path::Path,
    control: &std::path::Path,
    scenes: &str,
) -> Command {
    let mut cmd = Command::new(bin("learner-node"));
    cmd.args([
        "table",
        "--scenes",
        scenes,
        "--seeds",
        "1,2",
        "--queries",
        "4",
        "--out",
    ])
    .arg(out)
    .arg("--config")
    .arg(learner)
    .arg("--control-config")
    .arg(control)
    .arg("--control-bin")
    .arg(bin("control-node"));
    cmd
}

#[test]
fn the_table_pools_every_run_with_intervals_and_reads_finished_runs_back() {
    let dir = tempdir("table");
    let mut config = tests::small_learner(4);
    // Two paired starts a run, so every run has its intervals too.
    config.evaluation.trajectories = 2;
    let learner = tests::write_config(&dir.join("learner.toml"), &config);
    let control = small_control_config(&dir, 0.0);
    let out = dir.join("table");

    let (status, log) = Proc::spawn(table_command(&out, &learner, &control, "tiles-2x4"))
        .finish(Duration::from_secs(600));
    assert!(status.success(), "table failed:\n{log}");
    // Two main runs (6 queries each: 4 first, 2 in the round) and one curve run at 4.
    assert!(
        log.contains("run 3 of 3: grid on tiles-2x4, seed 1, 4 queries"),
        "{log}"
    );
    let t: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("table.json")).unwrap()).unwrap();
    let g = &t["backends"]["grid"];
    assert_eq!(g["runs"], 2, "{g}");
    assert_eq!(g["starts"], 4, "{g}");
    assert_eq!(g["preference_queries"], 6, "{g}");
    let v = &g["policies"]["rlhf"]["vs_random"];
    assert_eq!(v["starts"], 4, "{v}");
    let roi = &v["roi_psnr_diff"];
    let (lo, mean, hi) = (
        roi["ci95"][0].as_f64().unwrap(),
        roi["mean"].as_f64().unwrap(),
        roi["ci95"][1].as_f64().unwrap(),
    );
    assert!(lo <= mean && mean <= hi, "{roi}");
    // The pooled difference is the mean of the runs' differences (equal starts per run).
    let runs = t["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 3);
    let main: Vec<f64> = runs
        .iter()
        .filter(|r| r["key"]["queries"] == 6)
        .map(|r| {
            r["rlhf_vs_random"]["roi_psnr_diff"]["mean"]
                .as_f64()
                .unwrap()
        })
        .collect();
    assert_eq!(main.len(), 2);
    assert!(
        ((main[0] + main[1]) / 2.0 - mean).abs() < 1e-9,
        "{main:?} vs {mean}"
    );
    // The scene by its shipped name reached the control node.
    for r in runs {
        let dir = std::path::PathBuf::from(r["dir"].as_str().unwrap());
        assert_eq!(tests::report(&dir).scene, "tiles-2x4");
    }
    let curve = t["curve"].as_array().unwrap();
    assert_eq!(
        curve
            .iter()
            .map(|p| p["queries"].as_u64().unwrap())
            .collect::<Vec<_>>(),
        vec![4, 6]
    );
    let md = std::fs::read_to_string(out.join("table.md")).unwrap();
    for needle in [
        "## Backend `grid`",
        "| RLHF (ours) |",
        "| Target | Measured | Met |",
        "## RLHF's gain against the number of preference queries",
        "| `tiles-2x4` | 2 |",
    ] {
        assert!(md.contains(needle), "{needle:?} missing:\n{md}");
    }
    assert_eq!(
        &std::fs::read(out.join("query_curve.png")).unwrap()[1..4],
        b"PNG"
    );

    // Again: every run is read back, and the numbers are the same, byte for byte.
    let before = std::fs::read_to_string(out.join("table.json")).unwrap();
    let (status, log) = Proc::spawn(table_command(&out, &learner, &control, "tiles-2x4"))
        .finish(Duration::from_secs(60));
    assert!(status.success(), "{log}");
    assert!(
        !log.contains("run 1 of 3:"),
        "a finished run was run again:\n{log}"
    );
    assert_eq!(
        before,
        std::fs::read_to_string(out.join("table.json")).unwrap()
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn an_unknown_scene_is_named_with_the_shipped_ones() {
    let dir = tempdir("table-scene");
    let learner = small_learner_config(&dir, 4);
    let control = small_control_config(&dir, 0.0);
    let (status, log) = Proc::spawn(table_command(
        &dir.join("t"),
        &learner,
        &control,
        "tiles-9x9",
    ))
    .finish(Duration::from_secs(60));
    assert!(!status.success());
    assert!(
        log.contains("scene tiles-9x9 is neither a file nor a shipped scene (tiles-3x3, tiles-2x4, tiles-4x4-sparse, castellated-2x2, bricks-bored-2x3, tiles-gaps-3x3)"),
        "{log}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
