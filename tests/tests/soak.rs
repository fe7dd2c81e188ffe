//! The link's soak (`soak-link`): continuous 640×480 move-and-capture over
//! iceoryx2 and over ROS 2, with memory, file descriptors and /dev/shm
//! sampled; flat within 5 % after the warm-up. 100 s per transport here,
//! sampled every 2 s after 30 s of warm-up (RustDDS's 8-sample caches are
//! full after 8 captures, 15 s at CI's 0.8 captures a second);
//! `cargo test -p tests --test soak -- --ignored` runs the 10-minute version
//! and `scripts/soak-link` the hour.

use std::process::Command;
use std::time::Duration;

use tests::{bin, tempdir, Proc};

fn soak(transport: &str, seconds: u32, warmup: u32, sample: u32) {
    let dir = tempdir(&format!("soak-{transport}"));
    let mut c = Command::new(bin("soak-link"));
    c.args(["--transport", transport, "--seconds", &seconds.to_string()])
        .args([
            "--warmup-s",
            &warmup.to_string(),
            "--sample-s",
            &sample.to_string(),
        ])
        .arg("--out")
        .arg(&dir);
    let (status, out) = Proc::spawn(c).finish(Duration::from_secs(seconds as u64 + 120));
    let line = out
        .lines()
        .find(|l| l.starts_with('{'))
        .unwrap_or_else(|| panic!("no summary:\n{out}"));
    println!("{line}");
    assert!(status.success(), "{out}");
    let v: serde_json::Value = serde_json::from_str(line).unwrap();
    assert!(v["captures"].as_u64().unwrap() > 50, "{v}");
    let csv = std::fs::read_to_string(dir.join(format!("soak-{transport}.csv"))).unwrap();
    let rows = csv.lines().count() - 1;
    assert!(rows as u32 >= seconds / sample, "{rows} samples:\n{csv}");
    assert!(dir.join(format!("soak-{transport}.png")).is_file());
    for (k, g) in v["growth_after_warmup_pct"].as_object().unwrap() {
        assert!(
            g.as_f64().unwrap() <= 5.0,
            "{k} grew {g} % after the warm-up: {v}"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn captures_over_iceoryx2_for_100_s_leak_nothing() {
    soak("shm", 100, 30, 2);
}

#[test]
fn captures_over_ros2_for_100_s_leak_nothing() {
    soak("ros2", 100, 30, 2);
}

#[test]
#[ignore = "long: 10 minutes per transport"]
fn ten_minutes_of_captures_leak_nothing() {
    soak("shm", 600, 60, 10);
    soak("ros2", 600, 60, 10);
}
