//! `[ui]`: where the operator's page is served, who may reach it, how it renders.

use std::path::PathBuf;

use anyhow::bail;
use serde::{Deserialize, Serialize};

/// `[ui]`: where the page is served and how it renders.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct UiConfig {
    /// Address to bind; 127.0.0.1 keeps the page on this host. For the lab LAN
    /// bind 0.0.0.0 and list the names the operator's browser uses in `allowed_hosts`.
    pub bind: String,
    /// TCP port; 0 picks a free one (printed at start).
    pub port: u16,
    /// The access token; a random one is made at start when empty. Never
    /// written out: not to config.json, the recording or `config show`.
    #[serde(skip_serializing)]
    pub token: String,
    /// A file whose first line is the token, for a learner with no terminal to
    /// show a random one on (systemd, docker): e.g. made by
    /// `openssl rand -hex 16 > /etc/prefview/ui-token`, mode 600.
    pub token_file: Option<PathBuf>,
    /// Extra `host[:port]` values accepted in the Host header (e.g.
    /// `gpu-server.lab`); a name without a port is accepted with the page's
    /// port too, as a browser sends it.
    pub allowed_hosts: Vec<String>,
    /// Width of the rendered views, pixels.
    pub render_width: u32,
    /// Height of the rendered views, pixels.
    pub render_height: u32,
    /// Request threads (renders run on rayon inside each).
    pub workers: usize,
}

impl Default for UiConfig {
    fn default() -> Self {
        Self {
            bind: "127.0.0.1".into(),
            port: 8765,
            token: String::new(),
            token_file: None,
            allowed_hosts: vec![],
            render_width: 320,
            render_height: 240,
            workers: 4,
        }
    }
}

impl UiConfig {
    /// Checks the values, naming the key.
    pub fn check(&self) -> anyhow::Result<()> {
        if self.bind.parse::<std::net::IpAddr>().is_err() {
            bail!(
                "ui.bind must be an IP address such as \"127.0.0.1\" or \"0.0.0.0\" (got {:?})",
                self.bind
            );
        }
        if !(16..=2048).contains(&self.render_width) || !(16..=2048).contains(&self.render_height) {
            bail!("ui.render_width and ui.render_height must be within 16..=2048 pixels");
        }
        if self.workers == 0 {
            bail!("ui.workers must be at least 1");
        }
        if !self.token.is_empty() && self.token.len() < 16 {
            bail!("ui.token must be at least 16 characters (or empty for a random one)");
        }
        if !self.token.is_empty() && self.token_file.is_some() {
            bail!("ui.token and ui.token_file are both set: keep one of them");
        }
        Ok(())
    }
}
