//! The marking step on the operator page, end to end: a session with the
//! inspector's ROI and the web operator; headless Chromium clicks on the
//! damage of the first step's captures (where the test sees it, from the
//! simulated camera's ground truth), undoes a click, saves each image and
//! says it is done; the marks are then in the store and the recording, and
//! the comparisons that follow highlight an ROI made from those marks.

use std::path::Path;
use std::time::Duration;

use tests::cdp::{chromium, Browser};
use tests::{demo_command, page_address, tempdir, Proc};

fn artifacts() -> std::path::PathBuf {
    let d = tests::bin_dir()
        .parent()
        .unwrap()
        .join("test-artifacts/web");
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Image pixels to click on: the middle of each ground-truth region (the pixel nearest its centroid).
fn damage_in(mask_png: &Path) -> (u32, u32, Vec<(f64, f64)>) {
    let (w, h, _, mask) = learner_node::imageio::read_png(mask_png).unwrap();
    let mut out = vec![];
    for c in learner_node::roi::marker::components(&mask, w as usize, h as usize) {
        if c.len() < 12 {
            continue;
        }
        let (sx, sy) = c.iter().fold((0.0, 0.0), |a, &i| {
            (a.0 + (i % w as usize) as f64, a.1 + (i / w as usize) as f64)
        });
        let (mx, my) = (sx / c.len() as f64, sy / c.len() as f64);
        let &best = c
            .iter()
            .min_by(|a, b| {
                let d = |i: usize| {
                    ((i % w as usize) as f64 - mx).powi(2) + ((i / w as usize) as f64 - my).powi(2)
                };
                d(**a).total_cmp(&d(**b))
            })
            .unwrap();
        out.push((
            (best % w as usize) as f64 + 0.5,
            (best / w as usize) as f64 + 0.5,
        ));
    }
    (w, h, out)
}

#[test]
fn an_inspector_marks_damage_on_the_page_and_the_comparisons_highlight_it() {
    let Some(exe) = chromium() else {
        panic!("Chromium is missing: run scripts/setup (it installs Debian's chromium)");
    };
    let dir = tempdir("web-marks");
    let token = "marks-token-0123456789abcdef";
    let mut config = tests::small_learner(4);
    tests::web_operator(&mut config);
    config.ui.token = token.into();
    config.roi.source = learner_node::roi::RoiSource::Operator;
    config.roi.images = 3;
    let learner_cfg = tests::write_config(&dir.join("learner.toml"), &config);
    // A camera big enough to see the damage (160x120).
    let mut camera = tests::small_control(0.0);
    (camera.camera.width, camera.camera.height) = (160, 120);
    let control = tests::write_config(&dir.join("control.toml"), &camera);
    let session = dir.join("s");
    let mut learner = Proc::spawn(demo_command(&session, &learner_cfg, &control));
    let line = learner.wait_for_line("operator page: http", Duration::from_secs(120));
    let url = page_address(&line);
    learner.wait_for_line("mark the regions of interest", Duration::from_secs(180));
    let shots = artifacts();
    let mut b = Browser::launch(&exe, &dir.join("chromium-profile"));
    b.navigate(&format!("{url}#token={token}"));
    b.wait_for(
        "!document.querySelector('#marking').hidden && window.prefview.markLatencies.length >= 1",
        Duration::from_secs(60),
        "the first image to mark",
    );
    let images = b.eval("marking.images.map(i => i.viewpoint)");
    let images: Vec<u64> = images
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap())
        .collect();
    assert_eq!(images.len(), 3, "{images:?}");
    let mut clicked = 0;
    for (n, vp) in images.iter().enumerate() {
        let shown = b.eval("markImage().viewpoint").as_u64().unwrap();
        assert_eq!(shown, *vp);
        let (w, h, sites) = damage_in(&session.join("captures").join(format!("vp{vp}-roi.png")));
        let rect = b.eval("(() => { const r = document.querySelector('#mark-img').getBoundingClientRect(); return [r.x, r.y, r.width, r.height]; })()");
        let r: Vec<f64> = rect
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        let to_css = |(x, y): (f64, f64)| (r[0] + x / w as f64 * r[2], r[1] + y / h as f64 * r[3]);
        let before = b
            .eval("window.prefview.markLatencies.length")
            .as_u64()
            .unwrap();
        if n == 0 {
            // A stray click on plain tile, taken back with the U key.
            let (x, y) = to_css((5.0, 5.0));
            b.click_at(x, y);
            b.key("u", "KeyU", 85);
        }
        for s in &sites {
            let (x, y) = to_css(*s);
            b.click_at(x, y);
            clicked += 1;
        }
        b.wait_for(
            &format!(
                "window.prefview.markLatencies.length >= {} && !marking.inflight",
                before + 1
            ),
            Duration::from_secs(30),
            "the overlay after the clicks",
        );
        assert_eq!(
            b.eval(&format!("markClicks({vp}).length"))
                .as_u64()
                .unwrap(),
            sites.len() as u64,
            "the undone click is still there"
        );
        if n == 0 {
            std::thread::sleep(Duration::from_millis(300));
            b.screenshot(&shots.join("06-marking.png"));
        }
        b.key("Enter", "Enter", 13);
        b.wait_for(
            &format!("window.prefview.marksSaved.length >= {}", n + 1),
            Duration::from_secs(30),
            "the image's marks saved",
        );
        if n + 1 < images.len() {
            b.key("ArrowRight", "ArrowRight", 39);
        }
    }
    assert!(clicked >= 1, "no damage in the first step's images");
    b.key("d", "KeyD", 68);
    // The comparisons follow; their ROI highlight comes from the marks.
    b.wait_for(
        "document.querySelector('#marking').hidden && window.prefview.renders >= 2",
        Duration::from_secs(180),
        "the first comparison",
    );
    assert!(session.join("roi/roi.json").exists());
    b.key("r", "KeyR", 82);
    std::thread::sleep(Duration::from_millis(800));
    b.screenshot(&shots.join("07-roi-from-marks.png"));
    let (n, p50, max) = tests::latency_summary(&b.eval("window.prefview.markLatencies"));
    eprintln!(
        "mask overlays: {n} after clicks, p50 {p50:.0} ms, max {max:.0} ms (debug build, 160x120)"
    );
    // Answer whatever is asked until the session ends.
    let mut answered = 0;
    let deadline = std::time::Instant::now() + Duration::from_secs(300);
    while answered < 6 && std::time::Instant::now() < deadline {
        let ready = b.eval("!document.querySelector('#left').disabled");
        if ready.as_bool() == Some(true) {
            b.key("1", "Digit1", 49);
            answered += 1;
            b.wait_for(
                &format!("window.prefview.answered.length >= {answered}"),
                Duration::from_secs(60),
                "an answer saved",
            );
        } else if learner.child.try_wait().unwrap().is_some() {
            break;
        } else {
            std::thread::sleep(Duration::from_millis(300));
        }
    }
    drop(b);
    let (status, out) = learner.finish(Duration::from_secs(300));
    assert!(status.success(), "{out}");
    let store = learner_node::store::Store::open(&session.join("preferences.sqlite")).unwrap();
    let marks = store.marks().unwrap();
    assert_eq!(marks.len(), 3, "{marks:?}");
    assert!(marks.iter().all(|m| m.operator == "web"));
    assert_eq!(
        marks.iter().map(|m| m.clicks.len()).sum::<usize>(),
        clicked,
        "the store holds the clicks the inspector made"
    );
    let rec = learner_node::record::read(&session.join("session.mcap")).unwrap();
    let recorded = rec
        .messages
        .iter()
        .filter(|m| m.channel.topic == learner_node::record::ROI_MARKS_TOPIC)
        .count();
    assert_eq!(recorded, 3);
    let report = tests::report(&session);
    let roi = report
        .roi
        .as_ref()
        .expect("the report says where the ROI came from");
    assert_eq!(roi.operator, "web", "{roi:?}");
    let _ = std::fs::remove_dir_all(&dir);
}
