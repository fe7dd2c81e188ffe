//! Docker and docker-compose as a user drives them, for the deployment tests.
//!
//! A [`Project`] is one `docker-compose -p <unique> -f <file>` set-up; on drop
//! it runs `down -v` so its containers, networks and volumes go even when the
//! test failed.

use std::path::PathBuf;
use std::process::{Command, Output};
use std::sync::{Mutex, OnceLock};
use std::time::{Duration, Instant};

/// The repository root.
pub fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf()
}

/// `docker compose` (v2 plugin) or `docker-compose` (v1), whichever is installed.
pub fn compose_command() -> Option<Command> {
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

/// Why Docker cannot be used here, or `None` when a daemon answers and a
/// compose tool is installed.
pub fn unavailable() -> Option<String> {
    let info = Command::new("docker")
        .args(["info", "--format", "{{.ServerVersion}}"])
        .output();
    match info {
        Ok(o) if o.status.success() => {}
        Ok(o) => {
            return Some(format!(
                "no Docker daemon answers (`docker info`: {})",
                String::from_utf8_lossy(&o.stderr).trim()
            ))
        }
        Err(e) => return Some(format!("the docker CLI cannot run ({e})")),
    }
    if compose_command().is_none() {
        return Some(
            "neither `docker compose` nor `docker-compose` is installed (run scripts/setup)".into(),
        );
    }
    None
}

/// Makes `prefview:latest` from this build's binaries with
/// `scripts/docker-images` (the base image once per machine), once per test
/// process. Panics with the script's output if it fails.
pub fn build_images() {
    static DONE: OnceLock<Result<(), String>> = OnceLock::new();
    let result = DONE.get_or_init(|| {
        let started = Instant::now();
        let out = Command::new(repo().join("scripts/docker-images"))
            .env("CARGO_TARGET_DIR", crate::bin_dir().parent().unwrap())
            .output()
            .map_err(|e| format!("cannot run scripts/docker-images: {e}"))?;
        let text = format!(
            "{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        print!("{text}");
        println!(
            "images ready after {:.0} s",
            started.elapsed().as_secs_f64()
        );
        if out.status.success() {
            Ok(())
        } else {
            Err(text)
        }
    });
    if let Err(e) = result {
        panic!("scripts/docker-images failed:\n{e}");
    }
}

/// One compose test at a time in a test process: each runs whole sessions on
/// the machine's two cores.
pub fn serial() -> std::sync::MutexGuard<'static, ()> {
    static LOCK: Mutex<()> = Mutex::new(());
    LOCK.lock().unwrap_or_else(|e| e.into_inner())
}

/// Runs `cmd`, returning its output; panics naming the command if it cannot start.
pub fn output(cmd: &mut Command) -> Output {
    cmd.output()
        .unwrap_or_else(|e| panic!("cannot run {cmd:?}: {e}"))
}

/// Stdout of `cmd`, which must succeed.
pub fn checked(cmd: &mut Command) -> String {
    let out = output(cmd);
    assert!(
        out.status.success(),
        "{cmd:?} failed ({}):\n{}{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// `docker <args>`, which must succeed; its stdout, trimmed.
pub fn docker(args: &[&str]) -> String {
    checked(Command::new("docker").args(args))
        .trim()
        .to_string()
}

/// One compose project: a file, a unique project name and its environment.
pub struct Project {
    pub file: PathBuf,
    pub name: String,
    env: Vec<(String, String)>,
}

impl Project {
    /// A project of `file` (relative to the repository) with a name no other
    /// test uses.
    pub fn new(file: &str, tag: &str, env: &[(&str, String)]) -> Self {
        Self {
            file: repo().join(file),
            name: format!("prefview-test-{tag}-{}", std::process::id()),
            env: env
                .iter()
                .map(|(k, v)| (k.to_string(), v.clone()))
                .collect(),
        }
    }

    /// `docker-compose -p <name> -f <file>` with the project's environment.
    pub fn command(&self) -> Command {
        let mut c = compose_command().expect("a compose tool");
        c.arg("-p").arg(&self.name).arg("-f").arg(&self.file);
        for (k, v) in &self.env {
            c.env(k, v);
        }
        c
    }

    /// Compose with `args`, which must succeed; its stdout.
    pub fn run(&self, args: &[&str]) -> String {
        checked(self.command().args(args))
    }

    /// The id of `service`'s container.
    pub fn container(&self, service: &str) -> String {
        let id = self.run(&["ps", "-q", service]).trim().to_string();
        assert!(!id.is_empty(), "{service} has no container");
        id
    }

    /// `docker logs` of `service` (stdout and stderr together).
    pub fn logs(&self, service: &str) -> String {
        let out = output(Command::new("docker").args(["logs", &self.container(service)]));
        format!(
            "{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        )
    }

    /// Waits until `service`'s log holds `needle` `count` times; panics with
    /// the log after `timeout`.
    pub fn wait_for_log(&self, service: &str, needle: &str, count: usize, timeout: Duration) {
        let started = Instant::now();
        loop {
            let log = self.logs(service);
            if log.matches(needle).count() >= count {
                return;
            }
            assert!(
                started.elapsed() < timeout,
                "{service} did not log '{needle}' ({count}×) within {timeout:?}:\n{log}"
            );
            std::thread::sleep(Duration::from_millis(200));
        }
    }

    /// Stdout of `command` run in `service`'s running container (`docker exec`).
    pub fn exec(&self, service: &str, command: &[&str]) -> String {
        let id = self.container(service);
        let mut args = vec!["exec", id.as_str()];
        args.extend_from_slice(command);
        docker(&args)
    }

    /// Waits until the session in `service`'s `session` directory (relative
    /// to /var/lib/prefview) holds `n` colour captures.
    pub fn wait_for_captures(&self, service: &str, session: &str, n: usize, timeout: Duration) {
        let started = Instant::now();
        loop {
            let count = self.captures(service, session);
            if count >= n {
                return;
            }
            assert!(
                started.elapsed() < timeout,
                "{session} has {count} of {n} captures after {timeout:?}:\n{}",
                self.logs(service)
            );
            std::thread::sleep(Duration::from_millis(250));
        }
    }

    /// The colour captures `session` (a path in `service`'s working
    /// directory) holds now.
    pub fn captures(&self, service: &str, session: &str) -> usize {
        let script = format!("ls {session}/captures 2>/dev/null | grep '\\.png$' | grep -vc -- '-roi\\.png$' || true");
        let id = self.container(service);
        let out = output(Command::new("docker").args(["exec", &id, "sh", "-c", &script]));
        if !out.status.success() {
            panic!(
                "cannot count {session}'s captures in {service} ({}; state {}, exit code {}); its log:\n{}",
                String::from_utf8_lossy(&out.stderr).trim(),
                self.inspect(service, "{{.State.Status}}"),
                self.inspect(service, "{{.State.ExitCode}}"),
                self.logs(service)
            );
        }
        String::from_utf8_lossy(&out.stdout)
            .trim()
            .parse()
            .unwrap_or(0)
    }

    /// `docker inspect -f <format>` of `service`'s container.
    pub fn inspect(&self, service: &str, format: &str) -> String {
        docker(&["inspect", "-f", format, &self.container(service)])
    }

    /// Waits for `service`'s container to exit; its exit code.
    pub fn wait_exit(&self, service: &str, timeout: Duration) -> i32 {
        let id = self.container(service);
        let started = Instant::now();
        loop {
            if self.inspect(service, "{{.State.Status}}") == "exited" {
                return self
                    .inspect(service, "{{.State.ExitCode}}")
                    .parse()
                    .unwrap();
            }
            assert!(
                started.elapsed() < timeout,
                "{service} ({id}) still runs after {timeout:?}:\n{}",
                self.logs(service)
            );
            std::thread::sleep(Duration::from_millis(500));
        }
    }

    /// Stdout of `command` run in the `inspect` service (the session volume,
    /// no link), which must succeed.
    pub fn inspect_run(&self, command: &[&str]) -> String {
        // `--profile` is a global option of compose: it goes before `run`.
        let mut args = vec!["--profile", "tools", "run", "--rm", "-T", "inspect"];
        args.extend_from_slice(command);
        self.run(&args)
    }
}

impl Drop for Project {
    fn drop(&mut self) {
        let out = self
            .command()
            .args([
                "--profile",
                "tools",
                "down",
                "-v",
                "--remove-orphans",
                "-t",
                "3",
            ])
            .output();
        match out {
            Ok(o) if o.status.success() => {}
            Ok(o) => eprintln!(
                "cleaning up compose project {} failed: {}",
                self.name,
                String::from_utf8_lossy(&o.stderr)
            ),
            Err(e) => eprintln!("cleaning up compose project {}: {e}", self.name),
        }
    }
}
