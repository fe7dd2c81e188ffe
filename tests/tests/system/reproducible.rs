//! The same configuration, seeds and machine give the same report, byte for
//! byte apart from its wall-clock fields (issue 14).
//!
//! Two short sessions, each against its own simulated arm in this process
//! over the memory transport; they share nothing but the configuration.

use std::path::Path;
use std::sync::atomic::AtomicBool;

use protocol::{memory, serve, ControlClient, ServeOptions, Timeouts};

/// Runs one session in `dir`; returns `report.json` without its wall-clock
/// field, and `report.md`.
fn session(dir: &Path) -> (String, String) {
    // The small session, with three paired evaluation starts so that the
    // bootstrap intervals are in the report too.
    let mut cfg = tests::small_learner(4);
    cfg.session.save_images = false;
    cfg.evaluation.trajectories = 3;
    cfg.validate().unwrap();
    let control = tests::small_control(0.0);
    let (client_end, server_end) = memory::pair();
    let mut service = control_node::rig::sim_service(&control).expect("simulated arm");
    let server = std::thread::spawn(move || {
        let _ = serve(server_end, &mut service, &ServeOptions::default());
    });
    let stop = AtomicBool::new(false);
    {
        let mut client = ControlClient::new(client_end, Timeouts::default());
        learner_node::session::run_session(&mut client, &cfg, dir, &stop)
            .expect("the session runs to its report");
    }
    // The client is gone, so the server sees its peer leave and returns.
    let _ = server.join();
    let mut report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("report.json")).unwrap()).unwrap();
    assert!(report["wall_s"].as_f64().unwrap() > 0.0, "{report}");
    report.as_object_mut().unwrap().remove("wall_s");
    (
        serde_json::to_string_pretty(&report).unwrap(),
        std::fs::read_to_string(dir.join("report.md")).unwrap(),
    )
}

#[test]
fn same_config_and_seeds_give_byte_identical_reports() {
    let root = std::env::temp_dir().join(format!("prefview-reproducible-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let (json_a, md_a) = session(&root.join("a"));
    let (json_b, md_b) = session(&root.join("b"));
    // The learnt rows are the ones that used to differ: say where, not just that.
    let (a, b): (serde_json::Value, serde_json::Value) = (
        serde_json::from_str(&json_a).unwrap(),
        serde_json::from_str(&json_b).unwrap(),
    );
    assert_eq!(a["rounds"], b["rounds"], "reward model or PPO differ");
    assert_eq!(
        a["policies"]["rlhf"], b["policies"]["rlhf"],
        "the RLHF evaluation differs"
    );
    assert_eq!(json_a, json_b, "report.json differs");
    assert_eq!(md_a, md_b, "report.md differs");
    // What is reproduced includes the paired comparison with random.
    for policy in ["coverage", "rlhf", "oracle"] {
        let v = &a["policies"][policy]["vs_random"];
        assert_eq!(v["starts"], 3, "{policy}: {v}");
        for key in ["roi_psnr_diff", "psnr_diff", "path_length_ratio"] {
            let (lo, hi) = (v[key]["ci95"][0].as_f64(), v[key]["ci95"][1].as_f64());
            assert!(
                v[key]["mean"].is_number() && lo.unwrap() <= hi.unwrap(),
                "{policy}.{key}: {v}"
            );
        }
    }
    assert!(a["policies"]["random"]["vs_random"].is_null());
    assert!(
        md_a.contains("| Policy | ROI PSNR − random (dB) |"),
        "{md_a}"
    );
    let verdict = md_a
        .lines()
        .find(|l| l.starts_with("RLHF ") && l.contains("over 3 paired starts"))
        .unwrap_or_else(|| panic!("no line on RLHF against random:\n{md_a}"));
    assert!(
        verdict.ends_with("significant.") || verdict.ends_with("significantly."),
        "{verdict}"
    );
    let _ = std::fs::remove_dir_all(&root);
}
