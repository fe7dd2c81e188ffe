//! Who may use the page, and what every response says about it: the
//! access token (configured, from a private file, or made at start) and its
//! constant-time comparison, and the security headers with the page's CSP.

use anyhow::bail;

use super::UiConfig;

/// The page's scripts and styles are its own files: no inline script or style
/// runs, and no other site may frame it (clickjacking the answer buttons).
pub const CONTENT_SECURITY_POLICY: &str = "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' blob:; connect-src 'self'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'";

/// Headers on every response, refusals included.
pub(super) fn security_headers() -> Vec<(String, String)> {
    [
        ("Content-Security-Policy", CONTENT_SECURITY_POLICY),
        ("X-Content-Type-Options", "nosniff"),
        ("X-Frame-Options", "DENY"),
        ("Referrer-Policy", "no-referrer"),
        ("Cross-Origin-Resource-Policy", "same-origin"),
        // Renders, state and answers are per session and token-gated: no cache keeps them.
        ("Cache-Control", "no-store"),
    ]
    .iter()
    .map(|(n, v)| (n.to_string(), v.to_string()))
    .collect()
}

/// Equal strings, compared in a time that does not depend on where they differ.
pub(super) fn constant_time_eq(a: &str, b: &str) -> bool {
    a.len() == b.len()
        && a.bytes()
            .zip(b.bytes())
            .fold(0u8, |acc, (x, y)| acc | (x ^ y))
            == 0
}

/// The token of `ui.token` or `ui.token_file`, if either is set.
pub(super) fn configured_token(cfg: &UiConfig) -> anyhow::Result<Option<String>> {
    if !cfg.token.is_empty() {
        return Ok(Some(cfg.token.clone()));
    }
    let Some(file) = &cfg.token_file else {
        return Ok(None);
    };
    let f = file.display();
    let text = protocol::auth::read_private(file).map_err(|e| match e {
        protocol::auth::Private::Read(e) => anyhow::anyhow!(
            "ui.token_file {f} cannot be read ({e}); create it with e.g. `(umask 077; openssl rand -hex 16 > {f})`"
        ),
        protocol::auth::Private::Shared { who, mode } => anyhow::anyhow!(
            "ui.token_file {f} can be read by {who} (mode {mode:o}): run `chmod 600 {f}` (whoever reads it may answer for the operator)"
        ),
        protocol::auth::Private::Owner { owner, me } => anyhow::anyhow!(
            "ui.token_file {f} belongs to user {owner}, not to this user ({me}) or root: whoever owns it can change the token; `chown` it to the learner's user"
        ),
    })?;
    let token = text.lines().next().unwrap_or("").trim();
    if token.len() < 16 {
        bail!(
            "ui.token_file {} holds a token of {} characters; it must be at least 16 (e.g. `openssl rand -hex 16`)",
            file.display(),
            token.len()
        );
    }
    Ok(Some(token.to_string()))
}

/// 32 random hex digits (128 bits).
pub(super) fn random_token() -> String {
    use rand::Rng;
    let mut rng = rand::rng();
    (0..32)
        .map(|_| format!("{:x}", rng.random_range(0..16u8)))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::super::bodies::query;
    use super::*;

    #[test]
    fn a_token_file_others_may_read_is_refused_naming_the_fix() {
        use std::os::unix::fs::PermissionsExt;
        let dir = std::env::temp_dir().join(format!("prefview-token-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("ui-token");
        std::fs::write(&file, "0123456789abcdef0123\n").unwrap();
        let cfg = UiConfig {
            token_file: Some(file.clone()),
            ..UiConfig::default()
        };
        for (mode, who) in [(0o644, "everyone"), (0o640, "its group")] {
            std::fs::set_permissions(&file, std::fs::Permissions::from_mode(mode)).unwrap();
            let e = configured_token(&cfg).unwrap_err().to_string();
            assert!(e.contains(who) && e.contains("chmod 600"), "{e}");
        }
        std::fs::set_permissions(&file, std::fs::Permissions::from_mode(0o600)).unwrap();
        assert_eq!(
            configured_token(&cfg).unwrap().as_deref(),
            Some("0123456789abcdef0123")
        );
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_token_file_gives_the_token_and_a_short_or_missing_one_is_named() {
        let d = std::env::temp_dir().join(format!("prefview-web-token-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        let file = d.join("ui-token");
        let cfg = UiConfig {
            token_file: Some(file.clone()),
            ..UiConfig::default()
        };
        let err = configured_token(&cfg).unwrap_err().to_string();
        assert!(
            err.contains("ui.token_file") && err.contains("openssl rand"),
            "{err}"
        );
        std::fs::write(&file, "short\n").unwrap();
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(&file, std::fs::Permissions::from_mode(0o600)).unwrap();
        let err = configured_token(&cfg).unwrap_err().to_string();
        assert!(
            err.contains("5 characters") && err.contains("at least 16"),
            "{err}"
        );
        std::fs::write(&file, "0123456789abcdef0123\nignored\n").unwrap();
        assert_eq!(
            configured_token(&cfg).unwrap().as_deref(),
            Some("0123456789abcdef0123")
        );
        let both = UiConfig {
            token: "x".repeat(16),
            ..cfg
        };
        assert!(both.check().unwrap_err().to_string().contains("keep one"));
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn queries_decode_and_tokens_compare_in_full() {
        let q = query("/api/render?pair=seg1-seg2&az=-12.5&x=a%20b+c");
        assert_eq!(q[0], ("pair".into(), "seg1-seg2".into()));
        assert_eq!(q[2].1, "a b c");
        assert!(constant_time_eq("abc", "abc"));
        assert!(!constant_time_eq("abc", "abd") && !constant_time_eq("abc", "ab"));
        assert_eq!(random_token().len(), 32);
    }
}
