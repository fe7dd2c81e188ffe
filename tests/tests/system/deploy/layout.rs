//! The layout holds: the crates depend on each other only as the crate
//! graph allows, no shipped crate depends on test support, each opens by
//! saying what it owns and may import, and no import circle among the files
//! of any shipped crate; and `recon` is usable alone, its example running.
//!
//! A file's imports are the paths in its code (comments, string and char
//! literals blanked; `#[cfg(test)]` modules cut) that start at `crate::`,
//! `super::`, `self::` or one of its own child modules, each resolved to the
//! file of the longest module prefix that exists. A file naming its own
//! ancestors (a child using its parent's items) is the facade pattern, not an
//! arrow; so a circle between a file and its own `mod.rs` is not looked for.
//! Circles are the strongly connected components of the rest (Tarjan).
//! Standard library only. The same check found the
//! learner's 10-file circle on the tree before it was broken.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

type Module = Vec<String>;

/// The shipped crates, bottom layer first, with the PrefView crates each
/// may depend on (the README's crate graph).
const SHIPPED: [(&str, &str, &[&str]); 9] = [
    ("geometry", "geometry", &[]),
    ("startup", "startup", &[]),
    ("protocol", "protocol", &["geometry"]),
    ("pictures", "pictures", &["protocol"]),
    (
        "recon",
        "learner-node/recon",
        &["geometry", "protocol", "pictures"],
    ),
    ("store", "learner-node/store", &["recon"]),
    (
        "record",
        "learner-node/record",
        &["protocol", "recon", "store"],
    ),
    (
        "control-node",
        "control-node",
        &["geometry", "protocol", "startup", "pictures"],
    ),
    (
        "learner-node",
        "learner-node",
        &[
            "geometry", "protocol", "startup", "pictures", "recon", "store", "record",
        ],
    ),
];

/// Shipped crates whose sources are more than a file or two (the circle
/// check's sanity floor applies to them).
const CRATES: [&str; 4] = [
    "protocol/src",
    "control-node/src",
    "learner-node/src",
    "learner-node/recon/src",
];

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("repository root")
        .to_path_buf()
}

/// Every module file of a crate (crate roots of binaries and test-only files left out).
fn modules(src: &Path) -> BTreeMap<Module, PathBuf> {
    let mut out = BTreeMap::new();
    let mut stack = vec![src.to_path_buf()];
    while let Some(dir) = stack.pop() {
        for e in std::fs::read_dir(&dir).expect("source folder") {
            let p = e.expect("entry").path();
            if p.is_dir() {
                if p.file_name().is_some_and(|n| n != "bin") {
                    stack.push(p);
                }
                continue;
            }
            let rel = p.strip_prefix(src).unwrap();
            let name = rel.file_name().unwrap().to_string_lossy().into_owned();
            if !name.ends_with(".rs")
                || rel == Path::new("main.rs")
                || name == "tests.rs"
                || name == "test_scenes.rs"
            {
                continue;
            }
            let mut m: Module = rel
                .with_extension("")
                .iter()
                .map(|s| s.to_string_lossy().into_owned())
                .collect();
            if matches!(m.last().map(String::as_str), Some("lib" | "mod")) {
                m.pop();
            }
            out.insert(m, p);
        }
    }
    out
}

/// Comments, string and char literals blanked out (newlines kept).
fn strip(text: &str) -> String {
    let c: Vec<char> = text.chars().collect();
    let mut out = String::with_capacity(text.len());
    let mut i = 0;
    let blank = |out: &mut String, ch: char| out.push(if ch == '\n' { '\n' } else { ' ' });
    while i < c.len() {
        let next = c.get(i + 1).copied();
        if c[i] == '/' && next == Some('/') {
            while i < c.len() && c[i] != '\n' {
                i += 1;
            }
        } else if c[i] == '/' && next == Some('*') {
            let mut depth = 0;
            while i < c.len() {
                if c[i] == '/' && c.get(i + 1) == Some(&'*') {
                    depth += 1;
                    i += 2;
                } else if c[i] == '*' && c.get(i + 1) == Some(&'/') {
                    depth -= 1;
                    i += 2;
                    if depth == 0 {
                        break;
                    }
                } else {
                    blank(&mut out, c[i]);
                    i += 1;
                }
            }
        } else if c[i] == 'r'
            && (next == Some('"') || next == Some('#'))
            && !(i > 0 && is_ident(c[i - 1]))
        {
            // A raw string r"…", r#"…"#.
            let mut j = i + 1;
            let mut hashes = 0;
            while c.get(j) == Some(&'#') {
                hashes += 1;
                j += 1;
            }
            if c.get(j) != Some(&'"') {
                out.push(c[i]);
                i += 1;
                continue;
            }
            j += 1;
            while j < c.len() {
                if c[j] == '"' && (0..hashes).all(|h| c.get(j + 1 + h) == Some(&'#')) {
                    j += 1 + hashes;
                    break;
                }
                blank(&mut out, c[j]);
                j += 1;
            }
            i = j;
        } else if c[i] == '"' {
            i += 1;
            while i < c.len() && c[i] != '"' {
                if c[i] == '\\' {
                    i += 1;
                }
                if let Some(&ch) = c.get(i) {
                    blank(&mut out, ch);
                }
                i += 1;
            }
            i += 1;
        } else if c[i] == '\'' && (c.get(i + 2) == Some(&'\'') || next == Some('\\')) {
            // A char literal ('x', '\n', '\u{..}'); a lifetime has no closing quote.
            i += 1;
            while i < c.len() && c[i] != '\'' {
                if c[i] == '\\' {
                    i += 1;
                }
                i += 1;
            }
            i += 1;
        } else {
            out.push(c[i]);
            i += 1;
        }
    }
    out
}

/// The end of the `{ … }` block opening at `open` (an index of `{`).
fn block_end(s: &str, open: usize) -> usize {
    let mut depth = 0;
    for (i, ch) in s[open..].char_indices() {
        match ch {
            '{' => depth += 1,
            '}' => {
                depth -= 1;
                if depth == 0 {
                    return open + i + 1;
                }
            }
            _ => {}
        }
    }
    s.len()
}

/// The code of a file: comments and literals blanked, `#[cfg(test)]` modules
/// (`mod tests { … }`, `pub(crate) mod job_tests { … }`) cut out.
fn code(path: &Path) -> String {
    let mut s = strip(&std::fs::read_to_string(path).expect("source file"));
    let mut from = 0;
    while let Some(i) = s[from..].find("#[cfg(test)]") {
        let at = from + i;
        let mut rest = s[at + "#[cfg(test)]".len()..].trim_start();
        // Further attributes, then a visibility.
        while rest.starts_with("#[") {
            rest = rest[rest.find(']').map_or(rest.len(), |e| e + 1)..].trim_start();
        }
        if let Some(r) = rest.strip_prefix("pub") {
            rest = r.trim_start();
            if rest.starts_with('(') {
                rest = rest[rest.find(')').map_or(rest.len(), |e| e + 1)..].trim_start();
            }
        }
        let item_start = s.len() - rest.len();
        let is_mod_block = rest.strip_prefix("mod ").is_some_and(|r| {
            let (name, end) = segments(r.trim_start());
            let after = r.trim_start()[end..].trim_start();
            !name.is_empty() && after.starts_with('{')
        });
        if is_mod_block {
            let open = item_start + rest.find('{').unwrap();
            let end = block_end(&s, open);
            s.replace_range(at..end, "");
            from = at;
        } else {
            from = at + 1;
        }
    }
    s
}

fn is_ident(c: char) -> bool {
    c.is_alphanumeric() || c == '_'
}

/// The `::`-separated identifiers at the start of `s` (raw ones by their
/// names), and where they end.
fn segments(s: &str) -> (Vec<String>, usize) {
    let ident_next = |t: &str| t.starts_with(is_ident) || t.starts_with("r#");
    let mut segs = Vec::new();
    let mut i = 0;
    loop {
        let start = if s[i..].starts_with("r#") { i + 2 } else { i };
        let end = s[start..]
            .find(|c: char| !is_ident(c))
            .map_or(s.len(), |e| start + e);
        if end == start {
            break;
        }
        segs.push(s[start..end].to_string());
        if s[end..].starts_with("::") && ident_next(&s[end + 2..]) {
            i = end + 2;
        } else {
            i = end;
            break;
        }
    }
    (segs, i)
}

/// The paths a `{ … }` use-group names, nested groups expanded (`s` starts
/// after the opening brace).
fn group(s: &str) -> Vec<Vec<String>> {
    let (mut depth, mut start, mut items) = (0usize, 0usize, Vec::new());
    for (i, c) in s.char_indices() {
        match c {
            '{' => depth += 1,
            '}' if depth == 0 => {
                items.push(&s[start..i]);
                break;
            }
            '}' => depth -= 1,
            ',' if depth == 0 => {
                items.push(&s[start..i]);
                start = i + 1;
            }
            _ => {}
        }
    }
    let mut out = Vec::new();
    for it in items {
        let it = it.trim();
        let (p, end) = segments(it);
        if p.is_empty() {
            continue;
        }
        // `self` in a group names the group's own module.
        let p = if p == ["self"] { vec![] } else { p };
        match it[end..].strip_prefix("::{") {
            Some(inner) => out.extend(group(inner).into_iter().map(|q| [p.clone(), q].concat())),
            None => out.push(p),
        }
    }
    out
}

/// The module paths a file names: `crate::…`, `super::…`, and its own
/// child modules (`self::kid::…` or `kid::…`), as paths from the crate root.
fn named(code: &str, me: &Module, children: &[String]) -> Vec<Module> {
    let mut out = Vec::new();
    let mut at = 0;
    while at < code.len() {
        let Some(i) = code[at..].find(|c: char| is_ident(c)).map(|i| at + i) else {
            break;
        };
        let word_end = code[i..]
            .find(|c: char| !is_ident(c))
            .map_or(code.len(), |e| i + e);
        // Only a path's first segment starts a path: not `x::crate`, not `a.kid`.
        let starts_path = !code[..i].ends_with("::") && !code[..i].ends_with('.');
        let word = &code[i..word_end];
        let (segs, end) = segments(&code[i..]);
        at = i + end.max(word_end - i);
        if !starts_path || segs.len() < 2 && !code[i + end..].starts_with("::{") {
            continue;
        }
        let mut base: Module = match word {
            "crate" => vec![],
            "super" => me[..me.len().saturating_sub(1)].to_vec(),
            "self" => me.clone(),
            w if children.iter().any(|c| c == w) => me.clone(),
            _ => continue,
        };
        let mut segs = segs;
        if word != "crate" && word != "super" && word != "self" {
            // A child's name: the path starts at this module.
        } else {
            segs.remove(0);
        }
        while word == "super" && segs.first().is_some_and(|s| s == "super") {
            segs.remove(0);
            base.pop();
        }
        let prefix: Module = base.into_iter().chain(segs).collect();
        match code[i + end..].strip_prefix("::{") {
            Some(inner) => {
                for p in group(inner) {
                    out.push([prefix.clone(), p].concat());
                }
                at = block_end(code, i + end + 2);
            }
            None => out.push(prefix),
        }
    }
    out
}

/// The import arrows between a crate's files.
fn arrows(src: &Path) -> BTreeMap<Module, BTreeSet<Module>> {
    let files = modules(src);
    let resolve = |p: &Module| -> Module {
        (0..=p.len())
            .rev()
            .map(|n| p[..n].to_vec())
            .find(|m| files.contains_key(m))
            .unwrap_or_default()
    };
    files
        .iter()
        .map(|(m, path)| {
            let children: Vec<String> = files
                .keys()
                .filter(|k| k.len() == m.len() + 1 && k.starts_with(m))
                .map(|k| k[m.len()].clone())
                .collect();
            let to = named(&code(path), m, &children)
                .iter()
                .map(resolve)
                // Itself, or an ancestor: not an arrow.
                .filter(|t| !m.starts_with(t))
                .collect();
            (m.clone(), to)
        })
        .collect()
}

/// Strongly connected components of more than one file (Tarjan).
fn circles(g: &BTreeMap<Module, BTreeSet<Module>>) -> Vec<Vec<Module>> {
    struct T<'a> {
        g: &'a BTreeMap<Module, BTreeSet<Module>>,
        index: BTreeMap<&'a Module, (usize, usize)>,
        stack: Vec<&'a Module>,
        next: usize,
        out: Vec<Vec<Module>>,
    }
    fn visit<'a>(t: &mut T<'a>, v: &'a Module) {
        t.index.insert(v, (t.next, t.next));
        t.next += 1;
        t.stack.push(v);
        let g = t.g;
        for w in &g[v] {
            if !t.index.contains_key(w) {
                visit(t, w);
                let lw = t.index[w].1;
                let e = t.index.get_mut(v).unwrap();
                e.1 = e.1.min(lw);
            } else if t.stack.contains(&w) {
                let iw = t.index[w].0;
                let e = t.index.get_mut(v).unwrap();
                e.1 = e.1.min(iw);
            }
        }
        let (i, low) = t.index[v];
        if i == low {
            let mut comp = Vec::new();
            while let Some(w) = t.stack.pop() {
                comp.push(w.clone());
                if w == v {
                    break;
                }
            }
            if comp.len() > 1 {
                t.out.push(comp);
            }
        }
    }
    let mut t = T {
        g,
        index: BTreeMap::new(),
        stack: vec![],
        next: 0,
        out: vec![],
    };
    for v in g.keys() {
        if !t.index.contains_key(v) {
            visit(&mut t, v);
        }
    }
    t.out
}

#[test]
fn no_shipped_crate_has_an_import_circle() {
    let mut found = Vec::new();
    for c in CRATES {
        let g = arrows(&repo().join(c));
        assert!(g.len() > 5, "{c}: only {} module files found", g.len());
        for comp in circles(&g) {
            let names: Vec<String> = comp
                .iter()
                .map(|m| format!("{c}/{}", m.join("/")))
                .collect();
            found.push(names.join(" <-> "));
        }
    }
    assert!(
        found.is_empty(),
        "import circles (files that import each other in a loop; move the shared items to a leaf module):\n{}",
        found.join("\n")
    );
}

#[test]
fn the_checker_sees_a_circle_and_a_use_group() {
    let me: Module = vec!["a".into()];
    let n = named(
        &strip(
            "use crate::{b::X, c::{self, Y}, h::{i::{J, K}}};\nuse super::d;\n\
             fn f() { crate::e::g(); kid::z(); } // crate::no\n\
             const S: &str = \"crate::no2\"; /* super::no3 */ use crate::r#type::T;",
        ),
        &me,
        &["kid".to_string()],
    );
    assert!(
        !n.iter().any(|p| p.iter().any(|s| s.starts_with("no"))),
        "comments or strings read as paths: {n:?}"
    );
    let want: Vec<Module> = [
        vec!["b", "X"],
        vec!["c"],
        vec!["c", "Y"],
        vec!["h", "i", "J"],
        vec!["h", "i", "K"],
        vec!["e", "g"],
        vec!["d"],
        vec!["a", "kid", "z"],
        vec!["type", "T"],
    ]
    .iter()
    .map(|p| p.iter().map(|s| s.to_string()).collect())
    .collect();
    for w in &want {
        assert!(n.contains(w), "{w:?} not in {n:?}");
    }
    let m = |s: &str| -> Module { s.split('/').map(String::from).collect() };
    let mut g = BTreeMap::new();
    g.insert(m("a"), BTreeSet::from([m("b")]));
    g.insert(m("b"), BTreeSet::from([m("c")]));
    g.insert(m("c"), BTreeSet::from([m("a")]));
    g.insert(m("d"), BTreeSet::from([m("a")]));
    let c = circles(&g);
    assert_eq!(c.len(), 1, "{c:?}");
    assert_eq!(c[0].len(), 3);
}

fn manifest(dir: &str) -> toml::Table {
    let path = repo().join(dir).join("Cargo.toml");
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    text.parse()
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// The workspace's members, as the root Cargo.toml lists them.
fn members() -> Vec<String> {
    let root = manifest(".");
    root["workspace"]["members"]
        .as_array()
        .expect("workspace.members")
        .iter()
        .map(|m| m.as_str().expect("a member path").to_string())
        .collect()
}

#[test]
fn crates_depend_only_down_the_crate_graph_and_never_on_test_support() {
    let ours: Vec<String> = members()
        .iter()
        .map(|m| manifest(m)["package"]["name"].as_str().unwrap().to_string())
        .collect();
    for (name, dir, allowed) in SHIPPED {
        assert!(
            ours.contains(&name.to_string()),
            "{name} is not a workspace member"
        );
        let m = manifest(dir);
        assert_eq!(
            m["package"]["name"].as_str(),
            Some(name),
            "{dir}/Cargo.toml"
        );
        for section in ["dependencies", "build-dependencies"] {
            let Some(deps) = m.get(section).and_then(|d| d.as_table()) else {
                continue;
            };
            for dep in deps.keys().filter(|d| ours.contains(d)) {
                assert!(
                    allowed.contains(&dep.as_str()),
                    "{dir}/Cargo.toml [{section}] names {dep}: {name} may depend on {allowed:?} \
                     only (test support belongs in [dev-dependencies]; see the README's crate graph)"
                );
            }
        }
    }
    // Every member is either shipped or test support (tests, test-support).
    for n in &ours {
        assert!(
            SHIPPED.iter().any(|(s, _, _)| s == n) || n == "tests" || n == "test-support",
            "workspace member {n} has no place in the crate graph: add it to SHIPPED"
        );
    }
}

#[test]
fn each_crate_opens_saying_what_it_owns_and_may_import_and_the_readme_draws_it() {
    let readme = std::fs::read_to_string(repo().join("README.md")).expect("README.md");
    let graph = readme
        .split("<!-- crate-graph -->")
        .nth(1)
        .and_then(|s| s.split("<!-- /crate-graph -->").next())
        .expect("the README's <!-- crate-graph --> block");
    for member in members() {
        let lib = repo().join(&member).join("src/lib.rs");
        let text =
            std::fs::read_to_string(&lib).unwrap_or_else(|e| panic!("{}: {e}", lib.display()));
        let opening: String = text
            .lines()
            .take_while(|l| l.starts_with("//!"))
            .collect::<Vec<_>>()
            .join(" ");
        assert!(
            opening.len() > 80 && opening.contains("import"),
            "{}: the crate's doc comment must open by saying what it owns and what it may import",
            lib.display()
        );
        assert!(
            graph.contains(&format!("{member}/")),
            "the README's crate graph does not show {member}/"
        );
    }
}

/// `recon` is a library usable alone: its example (built by `cargo test`
/// with every crate's examples) fits eight views of a scene it ray-traces
/// itself, renders a pose none of them saw, and loads the saved model back.
#[test]
fn recon_is_usable_alone_and_its_example_fits_renders_and_reloads() {
    let exe = tests::bin_dir().join("examples/fit_and_render");
    assert!(
        exe.exists(),
        "{} is missing: build it with `cargo build -p recon --example fit_and_render` (cargo test builds it)",
        exe.display()
    );
    let out = std::env::temp_dir().join(format!("prefview-recon-example-{}", std::process::id()));
    let run = std::process::Command::new(&exe).arg(&out).output().unwrap();
    let text =
        String::from_utf8_lossy(&run.stdout).to_string() + &String::from_utf8_lossy(&run.stderr);
    assert!(run.status.success(), "{text}");
    let psnr: f64 = text
        .split("PSNR ")
        .nth(1)
        .and_then(|t| t.split(' ').next())
        .and_then(|t| t.parse().ok())
        .unwrap_or_else(|| panic!("no held-out PSNR in {text}"));
    // The grid on 96x72 views of a 10 mm checker: 22.8 dB when written.
    assert!(psnr > 20.0, "held-out PSNR {psnr} dB: {text}");
    assert!(text.contains("loaded it back: the same render"), "{text}");
    for f in ["model.safetensors", "truth.png", "render.png"] {
        assert!(out.join(f).exists(), "{f} not written: {text}");
    }
    let _ = std::fs::remove_dir_all(&out);
}
