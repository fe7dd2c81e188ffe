//! The learner's TOML configuration: serde defaults, unknown keys rejected,
//! errors that name the key and the file.

use std::path::Path;

use anyhow::{bail, Context};
use serde::{Deserialize, Serialize};

/// Everything the learner can be configured with.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// How to reach the control node.
    pub link: LinkSection,
    /// What one session does.
    pub session: SessionSection,
}

/// `[link]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LinkSection {
    /// iceoryx2 service prefix of the control node (ignored by `demo`, which picks its own).
    pub prefix: String,
    /// How long to wait for a control node to appear, seconds.
    pub connect_timeout_s: f64,
    /// Longest a single move-and-capture may take, seconds.
    pub move_timeout_s: f64,
}

impl Default for LinkSection {
    fn default() -> Self {
        Self {
            prefix: "prefview/default".into(),
            connect_timeout_s: 30.0,
            move_timeout_s: 60.0,
        }
    }
}

/// `[session]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SessionSection {
    /// Random exploration trajectories.
    pub trajectories: u32,
    /// Viewpoints per trajectory: the paper's "photos taken per reconstruction" (k).
    pub steps: u32,
    /// Seed of everything random in the session.
    pub seed: u64,
    /// Write every capture as PNG into the session directory.
    pub save_images: bool,
}

impl Default for SessionSection {
    fn default() -> Self {
        Self {
            trajectories: 4,
            steps: 10,
            seed: 1,
            save_images: true,
        }
    }
}

impl Config {
    /// Loads `path`, or the embedded defaults when `path` is `None`.
    pub fn load(path: Option<&Path>) -> anyhow::Result<Self> {
        let Some(path) = path else {
            return Ok(Self::default());
        };
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read config file {}", path.display()))?;
        Self::parse(&text, path)
    }

    /// Parses TOML text that came from `origin` (named in errors).
    pub fn parse(text: &str, origin: &Path) -> anyhow::Result<Self> {
        let config: Config = toml::from_str(text).map_err(|e| {
            anyhow::anyhow!(
                "invalid config file {}: {}",
                origin.display(),
                e.to_string().trim_end()
            )
        })?;
        config
            .validate()
            .with_context(|| format!("invalid config file {}", origin.display()))?;
        Ok(config)
    }

    /// Checks values that parse but make no sense.
    pub fn validate(&self) -> anyhow::Result<()> {
        if self.session.steps < 2 {
            bail!(
                "session.steps must be at least 2 (got {})",
                self.session.steps
            );
        }
        if self.session.trajectories < 1 {
            bail!("session.trajectories must be at least 1 (got 0)");
        }
        for (key, v) in [
            ("link.connect_timeout_s", self.link.connect_timeout_s),
            ("link.move_timeout_s", self.link.move_timeout_s),
        ] {
            if !(v.is_finite() && v > 0.0) {
                bail!("{key} must be a positive number of seconds (got {v})");
            }
        }
        Ok(())
    }

    /// The effective configuration as TOML.
    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("config serialises")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unknown_key_is_named_with_the_file() {
        let e = Config::parse("[session]\nstpes = 3\n", Path::new("l.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("l.toml") && e.contains("stpes"), "{e}");
    }

    #[test]
    fn invalid_value_is_named() {
        let e = format!(
            "{:#}",
            Config::parse("[session]\nsteps = 1\n", Path::new("l.toml")).unwrap_err()
        );
        assert!(e.contains("session.steps"), "{e}");
    }
}
