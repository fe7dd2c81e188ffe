//! The link's soak (`soak-link`): continuous 640×480 move-and-capture over
//! iceoryx2 and over ROS 2, with memory, file descriptors and /dev/shm
//! sampled; flat within 5 % after the warm-up. 100 s per transport here,
//! sampled every 2 s after a warm-up of 30 s and at least 8 captures
//! (RustDDS's 8-sample caches are full then). A leak shows per capture, so
//! `soak-link` goes on past 100 s (up to 200 s) until 20 captures have
//! followed the warm-up: CI's 2 cores have given 0.4–0.8 captures a second;
//! `cargo test -p tests --test system soak:: -- --ignored` runs the 10-minute version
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
    // soak-link may run up to twice `seconds` to have its captures.
    let (status, out) = Proc::spawn(c).finish(Duration::from_secs(2 * seconds as u64 + 60));
    let line = out
        .lines()
        .find(|l| l.starts_with('{'))
        .unwrap_or_else(|| panic!("no summary:\n{out}"));
    println!("{line}");
    assert!(status.success(), "{out}");
    let v: serde_json::Value = serde_json::from_str(line).unwrap();
    // Enough captures after the warm-up that a frame (0.9 MB) kept per
    // capture would be 18 MB over a floor of 7–30 MB.
    assert!(v["captures_after_warmup"].as_u64().unwrap() >= 20, "{v}");
    assert!(v["warmup_s"].as_f64().unwrap() >= warmup as f64, "{v}");
    let series = v["growth_after_warmup_pct"].as_object().unwrap();
    assert_eq!(series.contains_key("shm"), transport == "shm", "{v}");
    assert!(series.len() >= 4, "{v}");
    let csv = std::fs::read_to_string(dir.join(format!("soak-{transport}.csv"))).unwrap();
    let rows = csv.lines().count() - 1;
    // One sample a period, taken between captures: where a capture takes
    // longer than the period (0.47 a second on a loaded 2-core machine),
    // one a capture. Not a rate: the checks above say whether it was enough.
    let captures = v["captures"].as_u64().unwrap() as u32;
    assert!(
        rows as u32 >= (seconds / sample).min(captures),
        "{rows} samples of {captures} captures:\n{csv}"
    );
    assert!(dir.join(format!("soak-{transport}.png")).is_file());
    for (k, g) in v["growth_after_warmup_pct"].as_object().unwrap() {
        // The samples go with a failure: a growth alone does not say whether
        // it was a line (a leak), a step or a saw-tooth.
        assert!(
            g.as_f64().unwrap() <= 5.0,
            "{k} grew {g} % after the warm-up: {v}\n{csv}"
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

#[test]
fn a_soak_with_too_few_captures_to_tell_a_leak_fails_and_says_so() {
    // 10⁶ captures cannot follow the warm-up within twice 6 s: soak-link
    // stops at 12 s and fails, naming the count, instead of passing a soak
    // that could not have seen a leak.
    let dir = tempdir("soak-short");
    let mut c = Command::new(bin("soak-link"));
    c.args(["--transport", "shm", "--seconds", "6", "--warmup-s", "1"])
        .args(["--sample-s", "1", "--min-captures", "1000000", "--out"])
        .arg(&dir);
    let t = std::time::Instant::now();
    let (status, out) = Proc::spawn(c).finish(Duration::from_secs(60));
    assert_eq!(status.code(), Some(1), "{out}");
    assert!(
        out.contains("captures after the warm-up") && out.contains("give it more --seconds"),
        "{out}"
    );
    assert!(t.elapsed() >= Duration::from_secs(12), "{out}");
    let _ = std::fs::remove_dir_all(&dir);
}
