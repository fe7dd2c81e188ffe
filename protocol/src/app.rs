//! Start-up shared by the two node binaries: TOML configuration files and
//! logging. Not part of the wire protocol; it lives here because this is the
//! one crate both nodes depend on.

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

/// Logs to stderr: `info` by default, `-v` debug, `-vv` trace; `RUST_LOG` overrides.
pub fn init_logging(verbose: u8) {
    let default = match verbose {
        0 => "info",
        1 => "debug",
        _ => "trace",
    };
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_target(false)
        .init();
}
