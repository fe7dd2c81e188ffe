//! The link's soak: a real `control-node serve` (simulated arm, 640×480
//! camera, no motion time) answering move-and-capture back to back for a
//! set time over iceoryx2 or ROS 2 (loopback), while this process, the
//! learner's end, samples every few seconds:
//!
//! - resident memory (VmRSS, the lowest read after each capture since the
//!   last sample: the floor that a leak raises, not the frames in flight)
//!   and open file descriptors of both processes;
//! - iceoryx2's use of /dev/shm (blocks of its `iox2*` files).
//!
//! The warm-up lasts `--warmup-s` and at least `--warmup-captures` (8:
//! RustDDS's keep-last caches are full after 8 captures). A leak is told by
//! captures, not seconds, so the run goes on past `--seconds` until
//! `--min-captures` (20) have followed the warm-up, up to twice `--seconds`,
//! and fails naming the count when a slow machine gave fewer.
//!
//! It writes `<out>/soak-<transport>.csv` and `.png` and prints one JSON line
//! per transport. Each series' growth is its trend after the warm-up: the
//! median slope between every two samples against the captures (Theil–Sen),
//! over the window's captures, as a share of the series' lowest value. The
//! frames in flight (±3 MB at 640×480) and RustDDS's 6-s cache saw-tooth do
//! not move it, as they move a last-over-first comparison or the halves'
//! lowest values. Exit 1 when a growth is over `--max-growth` (5 %).
//!
//! `soak-link --transport shm --seconds 3600 --out DIR` (scripts/soak-link
//! runs both transports for an hour; a test runs them for 100 s).

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use protocol::ros2::{Ros2Client, Ros2Config};
use protocol::shm::{ShmClient, ShmConfig};
use protocol::{ClientTransport, ControlClient, Timeouts};

struct Args {
    transport: String,
    seconds: f64,
    sample_s: f64,
    warmup_s: f64,
    warmup_captures: u64,
    min_captures: u64,
    max_growth: f64,
    out: PathBuf,
}

fn args() -> Args {
    let mut a = Args {
        transport: "shm".into(),
        seconds: 600.0,
        sample_s: 10.0,
        warmup_s: 60.0,
        warmup_captures: 8,
        min_captures: 20,
        max_growth: 0.05,
        out: PathBuf::from("."),
    };
    let mut it = std::env::args().skip(1);
    while let Some(k) = it.next() {
        let mut v = || {
            it.next()
                .unwrap_or_else(|| fail(&format!("{k} needs a value (see --help)")))
        };
        let num = |s: String| {
            s.parse::<f64>()
                .ok()
                .filter(|x| x.is_finite() && *x >= 0.0)
                .unwrap_or_else(|| fail(&format!("{k} {s}: give a number of seconds")))
        };
        let count = |s: String| {
            s.parse::<u64>()
                .unwrap_or_else(|_| fail(&format!("{k} {s}: give a whole number of captures")))
        };
        match k.as_str() {
            "--transport" => a.transport = v(),
            "--seconds" => a.seconds = num(v()),
            "--sample-s" => a.sample_s = num(v()).max(0.5),
            "--warmup-s" => a.warmup_s = num(v()),
            "--warmup-captures" => a.warmup_captures = count(v()),
            "--min-captures" => a.min_captures = count(v()),
            "--max-growth" => a.max_growth = num(v()),
            "--out" => a.out = v().into(),
            "-h" | "--help" => {
                println!("soak-link [--transport shm|ros2] [--seconds 600] [--sample-s 10] [--warmup-s 60] [--warmup-captures 8] [--min-captures 20] [--max-growth 0.05] [--out DIR]");
                std::process::exit(0);
            }
            other => fail(&format!("unknown argument {other} (see --help)")),
        }
    }
    if !matches!(a.transport.as_str(), "shm" | "ros2") {
        fail(&format!("--transport {}: use shm or ros2", a.transport));
    }
    if a.warmup_s + 2.0 * a.sample_s > a.seconds {
        fail("--seconds must leave room for the warm-up and two samples after it");
    }
    a
}

fn fail(why: &str) -> ! {
    eprintln!("soak-link: {why}");
    std::process::exit(2)
}

/// (VmRSS in kB, open fds) of `pid`.
fn usage(pid: u32) -> (u64, u64) {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    let rss = status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.split_whitespace().next()?.parse().ok())
        .unwrap_or(0);
    let fds = std::fs::read_dir(format!("/proc/{pid}/fd"))
        .map(|d| d.count() as u64)
        .unwrap_or(0);
    (rss, fds)
}

/// Bytes of /dev/shm that iceoryx2's files occupy.
fn shm_bytes() -> u64 {
    use std::os::unix::fs::MetadataExt;
    std::fs::read_dir("/dev/shm")
        .map(|d| {
            d.flatten()
                .filter(|e| e.file_name().to_string_lossy().starts_with("iox2"))
                .filter_map(|e| e.metadata().ok())
                .map(|m| m.blocks() * 512)
                .sum()
        })
        .unwrap_or(0)
}

struct Sample {
    t_s: f64,
    captures: u64,
    control: (u64, u64),
    learner: (u64, u64),
    shm: u64,
}

/// What one soak gave: its samples and where the warm-up ended.
struct Run {
    samples: Vec<Sample>,
    /// (seconds, captures) at the end of the warm-up; None when the run
    /// never left it.
    warm: Option<(f64, u64)>,
}

impl Run {
    /// Captures after the warm-up (0 when it never ended).
    fn captures_after_warmup(&self) -> u64 {
        let last = self.samples.last().map_or(0, |s| s.captures);
        last - self.warm.map_or(last, |w| w.1)
    }
}

fn main() {
    startup::tune_allocator();
    let a = args();
    std::fs::create_dir_all(&a.out)
        .unwrap_or_else(|e| fail(&format!("cannot create {}: {e}", a.out.display())));
    let tag = format!("soak_{}_{}", a.transport, std::process::id());
    let domain = 100 + (std::process::id() % 100) as u16;
    let cfg = a.out.join(format!("soak-{}-control.toml", a.transport));
    std::fs::write(
        &cfg,
        format!(
            "[arm]\nsim_time_scale = 0.0\n\n[camera]\nwidth = 640\nheight = 480\n\n[viewpoints]\ncount = 24\nevaluation_count = 2\n\n\
             [shm]\nprefix = \"prefview/{tag}\"\n\n[ros2]\ndomain_id = {domain}\nnamespace = \"/{tag}\"\ninterfaces = [\"127.0.0.1\"]\n"
        ),
    )
    .unwrap();
    let exe = std::env::current_exe().unwrap();
    let control_bin = exe.with_file_name("control-node");
    let mut control = Command::new(&control_bin)
        .args(["serve", "--transport", &a.transport, "--config"])
        .arg(&cfg)
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap_or_else(|e| {
            fail(&format!(
                "cannot start {}: {e} (build it: cargo build --bins)",
                control_bin.display()
            ))
        });
    let wait = Duration::from_secs(30);
    let timeouts = Timeouts::default();
    let run = match a.transport.as_str() {
        "shm" => {
            let t = ShmClient::connect(&ShmConfig::new(format!("prefview/{tag}")), wait)
                .unwrap_or_else(|e| fail(&format!("no control node: {e}")));
            soak(ControlClient::new(t, timeouts), control.id(), &a)
        }
        _ => {
            let t = Ros2Client::connect(&Ros2Config::loopback(domain, format!("/{tag}")), wait)
                .unwrap_or_else(|e| fail(&format!("no control node: {e}")));
            soak(ControlClient::new(t, timeouts), control.id(), &a)
        }
    };
    unsafe {
        libc::kill(control.id() as i32, libc::SIGTERM);
    }
    let _ = control.wait();
    let _ = std::fs::remove_file(&cfg);
    let growth = report(&run, &a);
    let after = run.captures_after_warmup();
    if after < a.min_captures {
        eprintln!(
            "soak-link: only {after} captures after the warm-up in {:.0} s, fewer than the {} \
             needed to tell a leak: the machine is slow or loaded; give it more --seconds",
            run.samples.last().map_or(0.0, |s| s.t_s),
            a.min_captures
        );
        std::process::exit(1);
    }
    let over: Vec<_> = growth.iter().filter(|(_, g)| *g > a.max_growth).collect();
    if !over.is_empty() {
        eprintln!(
            "soak-link: growth after the warm-up over {:.0} %: {over:?}",
            a.max_growth * 100.0
        );
        std::process::exit(1);
    }
}

fn soak<T: ClientTransport>(mut client: ControlClient<T>, control_pid: u32, a: &Args) -> Run {
    let description = client
        .describe()
        .unwrap_or_else(|e| fail(&format!("describe: {e}")));
    let ids: Vec<u32> = description.candidates.iter().map(|c| c.id).collect();
    let started = Instant::now();
    let mut next = Duration::ZERO;
    let mut samples = vec![];
    let mut captures = 0u64;
    let me = std::process::id();
    // The lowest RSS of each process since the last sample, read after every
    // capture: the floor a leak raises, without the frames in flight.
    let mut floor = (u64::MAX, u64::MAX);
    let mut warm: Option<(f64, u64)> = None;
    loop {
        let t = started.elapsed();
        if warm.is_none() && t.as_secs_f64() >= a.warmup_s && captures >= a.warmup_captures {
            warm = Some((t.as_secs_f64(), captures));
        }
        let (control, learner) = (usage(control_pid), usage(me));
        floor = (floor.0.min(control.0), floor.1.min(learner.0));
        if t >= next {
            samples.push(Sample {
                t_s: t.as_secs_f64(),
                captures,
                control: (floor.0, control.1),
                learner: (floor.1, learner.1),
                shm: shm_bytes(),
            });
            floor = (u64::MAX, u64::MAX);
            next += Duration::from_secs_f64(a.sample_s);
        }
        let enough = warm.is_some_and(|w| captures - w.1 >= a.min_captures);
        if (t.as_secs_f64() >= a.seconds && enough) || t.as_secs_f64() >= 2.0 * a.seconds {
            break;
        }
        let id = ids[captures as usize % ids.len()];
        match client.move_and_capture(id) {
            Ok(c) => {
                assert_eq!(c.image.data.len(), 640 * 480 * 3, "a short capture");
                captures += 1;
            }
            Err(e) => fail(&format!(
                "move_and_capture {id} after {captures} captures: {e}"
            )),
        }
    }
    Run { samples, warm }
}

/// Writes the CSV and the plot; each series' growth after the warm-up.
fn report(run: &Run, a: &Args) -> Vec<(&'static str, f64)> {
    let samples = &run.samples[..];
    let csv = a.out.join(format!("soak-{}.csv", a.transport));
    let mut f = std::fs::File::create(&csv).unwrap();
    writeln!(
        f,
        "t_s,captures,control_rss_min_kb,control_fds,learner_rss_min_kb,learner_fds,shm_bytes"
    )
    .unwrap();
    for s in samples {
        writeln!(
            f,
            "{:.1},{},{},{},{},{},{}",
            s.t_s, s.captures, s.control.0, s.control.1, s.learner.0, s.learner.1, s.shm
        )
        .unwrap();
    }
    type Series = (&'static str, fn(&Sample) -> u64);
    let mut series: Vec<Series> = vec![
        ("control_rss", |s| s.control.0),
        ("control_fds", |s| s.control.1),
        ("learner_rss", |s| s.learner.0),
        ("learner_fds", |s| s.learner.1),
    ];
    // Over ROS 2 iceoryx2 is not used: /dev/shm holds other programs'
    // files (the iceoryx2 soak beside it), not this link's.
    if a.transport == "shm" {
        series.push(("shm", |s| s.shm));
    }
    let warm_t = run.warm.map_or(f64::INFINITY, |w| w.0);
    let after: Vec<&Sample> = samples.iter().filter(|s| s.t_s >= warm_t).collect();
    let captures: Vec<f64> = after.iter().map(|s| s.captures as f64).collect();
    let growth: Vec<(&'static str, f64)> = series
        .iter()
        .map(|(name, get)| {
            let values: Vec<f64> = after.iter().map(|s| get(s) as f64).collect();
            (*name, trend_growth(&captures, &values))
        })
        .collect();
    let last = samples.last().unwrap();
    let json = serde_json::json!({
        "transport": a.transport, "seconds": (last.t_s * 10.0).round() / 10.0, "captures": last.captures,
        "captures_per_s": (last.captures as f64 / last.t_s * 10.0).round() / 10.0,
        "warmup_s": run.warm.map(|w| (w.0 * 10.0).round() / 10.0),
        "captures_after_warmup": run.captures_after_warmup(),
        "growth_after_warmup_pct": growth.iter().map(|(n, g)| (n.to_string(), serde_json::json!((g * 1000.0).round() / 10.0))).collect::<serde_json::Map<_, _>>(),
        "control_rss_mb": last.control.0 / 1024, "learner_rss_mb": last.learner.0 / 1024,
        "fds": [last.control.1, last.learner.1], "shm_mb": (a.transport == "shm").then_some(last.shm >> 20),
        "csv": csv.display().to_string(),
    });
    println!("{json}");
    if let Err(e) = plot(&a.out.join(format!("soak-{}.png", a.transport)), samples, a) {
        eprintln!("soak-link: no plot: {e:#}");
    }
    growth
}

/// Growth of a series over the window: its trend per capture, the median of
/// the slopes between every two samples (Theil–Sen), times the captures the
/// window spans, over the series' lowest value. 0.05 is 5 %.
///
/// Each value is a floor already (the lowest read since the last sample),
/// but over ROS 2 the floor is a saw-tooth: RustDDS's reply writer keeps
/// every reply it sent until its cache cleaning, every 6 s (a constant in
/// rustdds 0.15's writer), so the control node's RSS climbs by 6 s of
/// frames and drops (28 → 37 MB at 2.1 captures a second, measured). The
/// lowest value of each half, compared and doubled (this function before),
/// turned one half whose troughs were caught high into twice that: 9.3 %
/// on CI's 2 cores, 0.3 % here on the same code. The median slope is not
/// moved by a peak or a trough caught anywhere, and is a leak's slope where
/// there is one.
fn trend_growth(captures: &[f64], values: &[f64]) -> f64 {
    let n = values.len();
    let low = values.iter().copied().fold(f64::INFINITY, f64::min);
    if n < 2 || low <= 0.0 || !low.is_finite() {
        return 0.0;
    }
    let mut slopes = Vec::with_capacity(n * (n - 1) / 2);
    for i in 0..n {
        for j in i + 1..n {
            let dc = captures[j] - captures[i];
            if dc > 0.0 {
                slopes.push((values[j] - values[i]) / dc);
            }
        }
    }
    if slopes.is_empty() {
        return 0.0;
    }
    slopes.sort_by(f64::total_cmp);
    let m = slopes.len();
    let median = if m % 2 == 1 {
        slopes[m / 2]
    } else {
        (slopes[m / 2 - 1] + slopes[m / 2]) / 2.0
    };
    median * (captures[n - 1] - captures[0]) / low
}

fn plot(path: &Path, samples: &[Sample], a: &Args) -> anyhow::Result<()> {
    use plotters::prelude::*;
    pictures::plot(path, (1000, 600), |root| {
        root.fill(&WHITE)?;
        let (top, bottom) = root.split_vertically(300);
        let t_max = samples.last().map_or(1.0, |s| s.t_s).max(1.0);
        let mb = |kb: u64| kb as f64 / 1024.0;
        let y_max = samples
            .iter()
            .map(|s| {
                mb(s.control.0)
                    .max(mb(s.learner.0))
                    .max(if a.transport == "shm" {
                        s.shm as f64 / 1048576.0
                    } else {
                        0.0
                    })
            })
            .fold(1.0, f64::max)
            * 1.15;
        let mut c = ChartBuilder::on(&top)
            .caption(
                format!("soak over {}: memory", a.transport),
                ("sans-serif", 18),
            )
            .margin(10)
            .x_label_area_size(30)
            .y_label_area_size(50)
            .build_cartesian_2d(0.0..t_max, 0.0..y_max)?;
        c.configure_mesh().x_desc("s").y_desc("MiB").draw()?;
        for (name, colour, get) in [
            (
                "control-node RSS",
                RED,
                (|s: &Sample| s.control.0 as f64 / 1024.0) as fn(&Sample) -> f64,
            ),
            ("learner RSS", BLUE, |s: &Sample| {
                s.learner.0 as f64 / 1024.0
            }),
            ("iceoryx2 /dev/shm", GREEN, |s: &Sample| {
                s.shm as f64 / 1048576.0
            }),
        ] {
            if name.starts_with("iceoryx2") && a.transport != "shm" {
                continue;
            }
            c.draw_series(LineSeries::new(
                samples.iter().map(|s| (s.t_s, get(s))),
                colour,
            ))?
            .label(name)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], colour));
        }
        pictures::legend(&mut c)?;
        let fd_max = samples
            .iter()
            .map(|s| s.control.1.max(s.learner.1))
            .max()
            .unwrap_or(1) as f64
            * 1.2;
        let mut c = ChartBuilder::on(&bottom)
            .caption("open file descriptors", ("sans-serif", 18))
            .margin(10)
            .x_label_area_size(30)
            .y_label_area_size(50)
            .build_cartesian_2d(0.0..t_max, 0.0..fd_max)?;
        c.configure_mesh().x_desc("s").draw()?;
        for (name, colour, get) in [
            (
                "control-node",
                RED,
                (|s: &Sample| s.control.1 as f64) as fn(&Sample) -> f64,
            ),
            ("learner", BLUE, |s: &Sample| s.learner.1 as f64),
        ] {
            c.draw_series(LineSeries::new(
                samples.iter().map(|s| (s.t_s, get(s))),
                colour,
            ))?
            .label(name)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], colour));
        }
        pictures::legend(&mut c)?;
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::trend_growth;

    #[test]
    fn frames_in_flight_and_the_cache_saw_tooth_are_flat_and_a_ramp_is_growth() {
        let captures: Vec<f64> = (0..=20).map(|i| 3.0 * i as f64).collect();
        // A floor of 28 with frames on top at random samples, the last one
        // high: its last over its first would say 8 %.
        let saw: Vec<f64> = (0..=20)
            .map(|i| if i % 3 == 2 || i == 20 { 30.3 } else { 28.0 })
            .collect();
        assert!(
            trend_growth(&captures, &saw).abs() < 0.005,
            "{}",
            trend_growth(&captures, &saw)
        );
        // The writer's cache: a saw-tooth 28 → 37 every three samples, its
        // first half's troughs caught low and its second's high (the halves
        // said 2 × 1.4 / 28 = 10 %).
        let cache: Vec<f64> = (0..=20)
            .map(|i| {
                let trough = if i <= 10 { 28.0 } else { 29.4 };
                [trough, 31.0, 37.0][i % 3]
            })
            .collect();
        let g = trend_growth(&captures, &cache);
        assert!(g < 0.05, "{g}");
        // 40 → 44 over the window, sampled evenly: 10 % (of the lowest, 40).
        let ramp: Vec<f64> = (0..=20).map(|i| 40.0 + 0.2 * i as f64).collect();
        let g = trend_growth(&captures, &ramp);
        assert!((g - 0.10).abs() < 1e-9, "{g}");
        // A frame (0.9 MB) kept per capture over a floor of 30 MB: far over.
        let leak: Vec<f64> = captures.iter().map(|c| 30.0 + 0.9 * c).collect();
        assert!(trend_growth(&captures, &leak) > 1.0);
        assert_eq!(trend_growth(&[0.0, 1.0], &[0.0, 0.0]), 0.0);
        assert_eq!(
            trend_growth(&[5.0, 5.0], &[1.0, 2.0]),
            0.0,
            "no captures between"
        );
    }
}
