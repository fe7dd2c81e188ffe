//! Test and bench support: two "hosts" on one machine, two network namespaces
//! joined by a veth pair, created by a test and removed when it drops. Nothing
//! is routed outside them. Needs root and iproute2's `ip`.

use std::process::Command;

/// Two namespaces `a` and `b` with addresses `10.231.N.1` and `10.231.N.2` on a veth pair.
pub struct NetPair {
    pub a: String,
    pub b: String,
    pub addr_a: String,
    pub addr_b: String,
    link_a: String,
}

fn ip(args: &[&str]) -> Result<(), String> {
    let out = Command::new("ip")
        .args(args)
        .output()
        .map_err(|e| format!("cannot run `ip`: {e} (install iproute2)"))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(format!(
            "`ip {}` failed: {}",
            args.join(" "),
            String::from_utf8_lossy(&out.stderr).trim()
        ))
    }
}

impl NetPair {
    /// Creates the pair, or says why it cannot be made here (not root, no `ip`).
    pub fn create(tag: &str) -> Result<NetPair, String> {
        let n = (std::process::id() % 200) as u8 + 20;
        static N: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
        let k = N
            .fetch_add(1, std::sync::atomic::Ordering::Relaxed)
            .to_string();
        let a = format!("pv{tag}{n}{k}a");
        let b = format!("pv{tag}{n}{k}b");
        let subnet = format!(
            "10.231.{}",
            (n as u32 * 7 + k.parse::<u32>().unwrap_or(0)) % 250
        );
        let pair = NetPair {
            addr_a: format!("{subnet}.1"),
            addr_b: format!("{subnet}.2"),
            link_a: format!("v{n}{k}a"),
            a,
            b,
        };
        ip(&["netns", "add", &pair.a])?;
        // From here Drop removes whatever was made.
        ip(&["netns", "add", &pair.b])?;
        let link_b = pair.link_a.replace('a', "b");
        ip(&[
            "link",
            "add",
            &pair.link_a,
            "type",
            "veth",
            "peer",
            "name",
            &link_b,
        ])?;
        ip(&["link", "set", &pair.link_a, "netns", &pair.a])?;
        ip(&["link", "set", &link_b, "netns", &pair.b])?;
        for (ns, link, addr) in [
            (&pair.a, &pair.link_a, &pair.addr_a),
            (&pair.b, &link_b, &pair.addr_b),
        ] {
            ip(&["-n", ns, "addr", "add", &format!("{addr}/24"), "dev", link])?;
            ip(&["-n", ns, "link", "set", link, "up", "multicast", "on"])?;
            ip(&["-n", ns, "link", "set", "lo", "up"])?;
            // DDS discovery multicasts to 239.255.0.1: route it onto the veth.
            ip(&["-n", ns, "route", "add", "224.0.0.0/4", "dev", link])?;
        }
        Ok(pair)
    }

    /// `cmd` run inside namespace `ns`.
    pub fn exec(ns: &str, cmd: &Command) -> Command {
        let mut c = Command::new("ip");
        c.args(["netns", "exec", ns]).arg(cmd.get_program());
        c.args(cmd.get_args());
        for (k, v) in cmd.get_envs() {
            match v {
                Some(v) => c.env(k, v),
                None => c.env_remove(k),
            };
        }
        c
    }

    /// Takes namespace `a`'s end of the link down (a cut cable) or up again.
    pub fn set_link_a(&self, up: bool) -> Result<(), String> {
        ip(&[
            "-n",
            &self.a,
            "link",
            "set",
            &self.link_a,
            if up { "up" } else { "down" },
        ])
    }
}

impl Drop for NetPair {
    fn drop(&mut self) {
        // Deleting a namespace deletes the veth end in it, and so the pair.
        let _ = ip(&["netns", "del", &self.a]);
        let _ = ip(&["netns", "del", &self.b]);
    }
}
