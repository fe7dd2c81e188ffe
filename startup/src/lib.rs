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
