//! The deployment files are accepted by the tools that will read them.

use std::path::PathBuf;
use std::process::Command;
use std::time::Duration;

use tests::{bin, Proc};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf()
}

/// `docker compose` (v2 plugin) or `docker-compose` (v1), whichever is installed.
fn compose() -> Option<Command> {
    let ok = |c: &mut Command| {
        c.arg("version")
            .output()
            .map(|o| o.status.success())
            .unwrap_or(false)
    };
    if ok(Command::new("docker").arg("compose")) {
        let mut c = Command::new("docker");
        c.arg("compose");
        return Some(c);
    }
    if ok(&mut Command::new("docker-compose")) {
        return Some(Command::new("docker-compose"));
    }
    None
}

#[test]
fn compose_file_is_valid_and_shares_iceoryx2_state() {
    let Some(mut c) = compose() else {
        // scripts/setup installs docker-compose; only a bare `cargo test` lands here.
        eprintln!("SKIPPED: neither `docker compose` nor `docker-compose` is installed (run scripts/setup)");
        return;
    };
    let out = c
        .arg("-f")
        .arg(repo().join("deploy/docker-compose.yml"))
        .arg("config")
        .output()
        .expect("compose config");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "compose rejected the file:\n{}{}",
        text,
        String::from_utf8_lossy(&out.stderr)
    );
    for service in ["control-node:", "learner-node:"] {
        assert!(text.contains(service), "{service} missing:\n{text}");
    }
    assert_eq!(text.matches("ipc: host").count(), 2, "{text}");
    assert_eq!(text.matches("/dev/shm:/dev/shm").count(), 2, "{text}");
    assert_eq!(
        text.matches("/tmp/iceoryx2:/tmp/iceoryx2").count(),
        2,
        "{text}"
    );
}

#[test]
fn shipped_one_host_configs_load_and_agree_on_the_prefix() {
    let dir = repo().join("deploy/config/one-host");
    let show = |binary: &str, file: &str| {
        let mut c = Command::new(bin(binary));
        c.args(["config", "show", "--config"]).arg(dir.join(file));
        let (status, out) = Proc::spawn(c).finish(Duration::from_secs(10));
        assert!(status.success(), "{binary} rejects {file}:\n{out}");
        out
    };
    let control = show("control-node", "control.toml");
    let learner = show("learner-node", "learner.toml");
    assert!(
        control.contains("prefix = \"prefview/compose\""),
        "{control}"
    );
    assert!(
        learner.contains("prefix = \"prefview/compose\""),
        "{learner}"
    );
}
