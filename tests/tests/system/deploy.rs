//! The deployment files are accepted by the tools that will read them; the
//! source tree's layout holds (module `layout`).

#[path = "deploy/layout.rs"]
mod layout;

use std::path::PathBuf;
use std::process::Command;
use std::time::Duration;

use tests::docker::repo;
use tests::{bin, Proc};

#[test]
fn compose_files_are_valid_and_share_only_what_iceoryx2_needs() {
    let Some(_) = tests::docker::compose_command() else {
        // scripts/setup installs docker-compose; only a bare `cargo test` lands here.
        tests::skip_or_fail(
            "docker",
            "neither `docker compose` nor `docker-compose` is installed (run scripts/setup)",
        );
        return;
    };
    let config = |file: &str| {
        let out = tests::docker::compose_command()
            .unwrap()
            .arg("-f")
            .arg(repo().join(file))
            .arg("config")
            .output()
            .expect("compose config");
        let text = String::from_utf8_lossy(&out.stdout).into_owned();
        assert!(
            out.status.success(),
            "compose rejected {file}:\n{}{}",
            text,
            String::from_utf8_lossy(&out.stderr)
        );
        text
    };
    let one = config("deploy/docker-compose.yml");
    for service in ["ipc:", "control-node:", "learner-node:"] {
        assert!(one.contains(service), "{service} missing:\n{one}");
    }
    assert!(!one.contains("ipc: host"), "{one}");
    assert!(!one.contains("/dev/shm:"), "{one}");
    assert_eq!(one.matches("ipc: shareable").count(), 1, "{one}");
    assert_eq!(one.matches("ipc: service:ipc").count(), 2, "{one}");
    // iceoryx2's directory: one named volume, in both nodes (compose v1 and
    // v2 print volumes differently).
    let shared = one.matches("iceoryx2:/tmp/iceoryx2").count()
        + one.matches("target: /tmp/iceoryx2").count();
    assert_eq!(shared, 2, "{one}");
    let two = config("deploy/docker-compose.two-host.yml");
    assert_eq!(two.matches("ipv4_address:").count(), 2, "{two}");
    assert!(two.contains("--interface"), "{two}");
    assert!(!two.contains("ipc:"), "{two}");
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

#[test]
fn the_one_host_compose_session_is_the_demos() {
    let show = |binary: &str, file: PathBuf| {
        let mut c = Command::new(bin(binary));
        c.args(["config", "show", "--config"]).arg(&file);
        let (status, out) = Proc::spawn(c).finish(Duration::from_secs(10));
        assert!(
            status.success(),
            "{binary} rejects {}:\n{out}",
            file.display()
        );
        out
    };
    // Everything but the link's and the page's settings.
    let strip = |text: String, tables: &[&str]| -> String {
        let mut keep = true;
        let mut out = vec![];
        for line in text.lines() {
            if line.starts_with('[') {
                keep = !tables.contains(&line.trim());
            }
            if keep {
                out.push(line.to_string());
            }
        }
        out.join("\n")
    };
    let learner = |f: &str| strip(show("learner-node", repo().join(f)), &["[link]", "[ui]"]);
    assert_eq!(
        learner("deploy/config/one-host/learner.toml"),
        learner("learner-node/assets/demo.toml")
    );
    let control = |f: &str| strip(show("control-node", repo().join(f)), &["[shm]"]);
    assert_eq!(
        control("deploy/config/one-host/control.toml"),
        control("learner-node/assets/demo-control.toml")
    );
}

#[test]
fn shipped_two_host_configs_load_speak_ros2_and_agree_on_the_namespace() {
    let dir = repo().join("deploy/config/two-host");
    let show = |binary: &str, file: &str| {
        let mut c = Command::new(bin(binary));
        c.args(["config", "show", "--config"]).arg(dir.join(file));
        c.env("ROS_DOMAIN_ID", "42");
        let (status, out) = Proc::spawn(c).finish(Duration::from_secs(10));
        assert!(status.success(), "{binary} rejects {file}:\n{out}");
        out
    };
    for (binary, file) in [
        ("control-node", "control.toml"),
        ("learner-node", "learner.toml"),
    ] {
        let out = show(binary, file);
        assert!(out.contains("transport = \"ros2\""), "{file}: {out}");
        assert!(out.contains("namespace = \"/prefview\""), "{file}: {out}");
    }
    assert!(show("control-node", "control.toml").contains("backend = \"ur\""));
}

#[test]
fn shipped_two_host_compose_configs_load_and_speak_ros2() {
    let dir = repo().join("deploy/config/two-host-compose");
    for (binary, file) in [
        ("control-node", "control.toml"),
        ("learner-node", "learner.toml"),
    ] {
        let mut c = Command::new(bin(binary));
        c.args(["config", "show", "--config"]).arg(dir.join(file));
        c.env("ROS_DOMAIN_ID", "42");
        let (status, out) = Proc::spawn(c).finish(Duration::from_secs(10));
        assert!(status.success(), "{binary} rejects {file}:\n{out}");
        assert!(out.contains("transport = \"ros2\""), "{file}: {out}");
        assert!(out.contains("namespace = \"/prefview\""), "{file}: {out}");
        if binary == "control-node" {
            assert!(out.contains("backend = \"sim\""), "{file}: {out}");
        }
    }
}

#[test]
fn systemd_units_restart_on_failure_and_start_the_shipped_configs() {
    let dir = repo().join("deploy/systemd");
    for (unit, binary, config) in [
        (
            "prefview-control.service",
            "control-node serve",
            "/etc/prefview/control.toml",
        ),
        (
            "prefview-learner.service",
            "learner-node session",
            "/etc/prefview/learner.toml",
        ),
    ] {
        let text = std::fs::read_to_string(dir.join(unit)).unwrap();
        assert!(text.contains("\nRestart=on-failure\n"), "{unit}");
        // Hardened: no privilege to gain, the file system read-only.
        for line in [
            "NoNewPrivileges=yes",
            "CapabilityBoundingSet=",
            "ProtectSystem=strict",
            "LimitNOFILE=65536",
        ] {
            assert!(text.lines().any(|l| l == line), "{unit} lacks {line}");
        }
        assert!(text.contains("Environment=ROS_DOMAIN_ID="), "{unit}");
        let exec = text
            .lines()
            .find(|l| l.starts_with("ExecStart="))
            .unwrap_or_else(|| panic!("{unit} has no ExecStart"));
        assert!(
            exec.contains(binary) && exec.contains(config),
            "{unit}: {exec}"
        );
    }
    // The learner writes its sessions: the one writable path.
    let learner = std::fs::read_to_string(dir.join("prefview-learner.service")).unwrap();
    assert!(
        learner.contains("\nReadWritePaths=/var/lib/prefview\n")
            && learner.contains("--session-dir /var/lib/prefview/sessions/"),
        "{learner}"
    );
    let sysctl = std::fs::read_to_string(dir.join("60-prefview-dds.conf")).unwrap();
    for key in [
        "net.core.rmem_max",
        "net.ipv4.ipfrag_time",
        "net.ipv4.ipfrag_high_thresh",
    ] {
        assert!(sysctl.contains(key), "{key} missing");
    }
}

/// Field names of a .msg/.srv section, in order (comments and blank lines skipped).
fn fields(section: &str) -> Vec<String> {
    section
        .lines()
        .map(|l| l.split('#').next().unwrap().trim())
        .filter(|l| !l.is_empty())
        .map(|l| l.split_whitespace().nth(1).unwrap().to_string())
        .collect()
}

/// Top-level keys of a struct in declaration order, as serde_json writes them.
fn keys<T: serde::Serialize>(v: &T) -> Vec<String> {
    let text = serde_json::to_string(v).unwrap();
    let mut out = vec![];
    let mut depth = 0;
    let mut chars = text.char_indices().peekable();
    while let Some((i, c)) = chars.next() {
        match c {
            '{' | '[' => depth += 1,
            '}' | ']' => depth -= 1,
            '"' => {
                let end = text[i + 1..].find('"').unwrap() + i + 1;
                if depth == 1 && text[end + 1..].starts_with(':') {
                    out.push(text[i + 1..end].to_string());
                }
                for _ in i + 1..=end {
                    chars.next();
                }
            }
            _ => {}
        }
    }
    out
}

#[test]
fn ros2_interface_package_matches_the_wire_structs_field_for_field() {
    use protocol::ros2::{ControlRequest, ControlResponse, Heartbeat};
    let pkg = repo().join("deploy/ros2/prefview_interfaces");
    let srv = std::fs::read_to_string(pkg.join("srv/Control.srv")).unwrap();
    let (req, resp) = srv.split_once("\n---\n").expect("request --- response");
    let request = ControlRequest {
        client_id: 1,
        request_id: 2,
        request: "ping".into(),
        viewpoint_id: 0,
        timeout_ms: 0,
        auth: vec![],
    };
    assert_eq!(fields(req), keys(&request));
    let image = protocol::ros::RosImage {
        header: Default::default(),
        height: 0,
        width: 0,
        encoding: String::new(),
        is_bigendian: 0,
        step: 0,
        data: vec![],
    };
    let response = ControlResponse {
        client_id: 1,
        request_id: 2,
        ok: true,
        text: String::new(),
        reply: vec![],
        image: image.clone(),
        roi_mask: image,
        auth: vec![],
    };
    assert_eq!(fields(resp), keys(&response));
    let beat = Heartbeat {
        stamp: Default::default(),
        node: String::new(),
        instance_id: 0,
        period_ms: 0,
        last_client_id: 0,
        last_request_id: 0,
        requests_received: 0,
        auth: vec![],
    };
    let msg = std::fs::read_to_string(pkg.join("msg/Heartbeat.msg")).unwrap();
    assert_eq!(fields(&msg), keys(&beat));
    let xml = std::fs::read_to_string(pkg.join("package.xml")).unwrap();
    assert!(xml.contains("<name>prefview_interfaces</name>"));
    assert_eq!(protocol::ros2::INTERFACE_PACKAGE, "prefview_interfaces");
}
