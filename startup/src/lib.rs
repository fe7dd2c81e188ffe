//! Start-up shared by PrefView's binaries: TOML configuration files with
//! defaults that fail naming the key and the file ([`TomlConfig`]), logging
//! that reads as sentences on stderr ([`init_logging`]), and the allocator
//! setting frames need ([`tune_allocator`]); the configuration reference
//! generated from the config structs ([`reference`]).
//!
//! It imports no PrefView crate; the nodes, their tools and the tests use it.

pub mod reference;

use std::path::Path;

use anyhow::Context;
use serde::de::DeserializeOwned;

/// A TOML configuration with serde defaults: unknown keys and invalid values
/// fail naming the key and the file.
pub trait TomlConfig: DeserializeOwned + Default {
    /// Checks values that parse but make no sense, naming the key.
    fn check(&self) -> anyhow::Result<()>;

    /// Parses TOML text that came from `origin` (named in errors).
    fn parse(text: &str, origin: &Path) -> anyhow::Result<Self> {
        let config: Self = toml::from_str(text).map_err(|e| {
            anyhow::anyhow!(
                "invalid config file {}: {}",
                origin.display(),
                e.to_string().trim_end()
            )
        })?;
        config
            .check()
            .with_context(|| format!("invalid config file {}", origin.display()))?;
        Ok(config)
    }

    /// Loads `path`, or the embedded defaults when `path` is `None`.
    fn load(path: Option<&Path>) -> anyhow::Result<Self> {
        let Some(path) = path else {
            return Ok(Self::default());
        };
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read config file {}", path.display()))?;
        Self::parse(&text, path)
    }
}

/// Frames (a 640×480 capture is 0.9 MB, a 1280×720 one 2.8 MB) are made
/// and freed by the thousand in a session. glibc's malloc raises its mmap
/// threshold to the size of the last large block freed (up to 32 MB), after
/// which every frame comes from the heap arenas of whichever thread made it,
/// and the arenas fragment: `soak-link` over ROS 2 saw the control node creep
/// from 46 to 50 MB in 160 s and keep climbing. A fixed threshold keeps every
/// block over 256 KiB in its own mapping, returned to the system when freed:
/// the same soak then held flat at 28 to 33 MB. Call it first in `main`.
pub fn tune_allocator() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets a malloc parameter; called before any thread starts.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 256 << 10);
    }
}

/// Raises the soft limit on open files to the hard one, and returns both
/// (soft before, soft now), or `None` where the limit cannot be read.
///
/// A node holds a descriptor per iceoryx2 port and event, per DDS socket,
/// per page connection and per open recording; many systems start
/// processes with a soft limit of 1,024 under a hard one of 524,288, so a
/// busy page or a long soak would meet "too many open files" long before
/// the system's limit. The hard limit stays what the administrator set
/// (`LimitNOFILE=` in the systemd units, `ulimits` in compose). Call it at
/// the start of `main`.
pub fn raise_open_file_limit() -> Option<(u64, u64)> {
    let mut lim = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: getrlimit/setrlimit read and write the struct passed; no other preconditions.
    unsafe {
        if libc::getrlimit(libc::RLIMIT_NOFILE, &mut lim) != 0 {
            return None;
        }
        let before = lim.rlim_cur;
        if lim.rlim_cur < lim.rlim_max {
            lim.rlim_cur = lim.rlim_max;
            if libc::setrlimit(libc::RLIMIT_NOFILE, &lim) != 0 {
                return Some((before, before));
            }
        }
        Some((before, lim.rlim_cur))
    }
}

/// Logs to stderr: `info` by default, `-v` debug, `-vv` trace; `RUST_LOG` overrides.
pub fn init_logging(verbose: u8) {
    let default = match verbose {
        0 => "info",
        1 => "debug",
        _ => "trace",
    };
    // RustDDS narrates discovery at info and warns on every datagram the
    // kernel defers: keep its errors only, unless RUST_LOG asks for more.
    // Foxglove's server logs each client at info: the learner says what matters.
    let default = format!("{default},rustdds=error,ros2_client=error,foxglove=warn");
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default));
    // Colours only on a terminal: not in a journal, a container's log or a file.
    use std::io::IsTerminal;
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_ansi(std::io::stderr().is_terminal())
        .with_writer(std::io::stderr)
        .with_target(false)
        .init();
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_open_file_limit_is_raised_to_the_hard_one() {
        let mut lim = libc::rlimit {
            rlim_cur: 0,
            rlim_max: 0,
        };
        // SAFETY: reads and writes the struct passed.
        unsafe {
            assert_eq!(libc::getrlimit(libc::RLIMIT_NOFILE, &mut lim), 0);
            // Start from a low soft limit, as many systems do.
            let low = libc::rlimit {
                rlim_cur: lim.rlim_max.min(256),
                rlim_max: lim.rlim_max,
            };
            assert_eq!(libc::setrlimit(libc::RLIMIT_NOFILE, &low), 0);
        }
        let (before, after) = super::raise_open_file_limit().expect("the limit reads");
        assert_eq!(before, lim.rlim_max.min(256));
        assert_eq!(after, lim.rlim_max, "raised to the hard limit");
        // Raising again changes nothing.
        assert_eq!(super::raise_open_file_limit(), Some((after, after)));
    }
}
