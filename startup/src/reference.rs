//! The configuration reference, generated from the config structs: every
//! key of a node's TOML file with its effective default and the doc comment
//! of its field, as a Markdown table (`docs/configuration.md` holds it; a
//! unit test of each node fails when that file is stale). The same schema,
//! as JSON Schema, lets an editor check a config file as it is typed.

use serde::Serialize;
use serde_json::{Map, Value};

/// The JSON Schema of a config type (draft 2020-12, doc comments as
/// descriptions).
pub fn schema<T: schemars::JsonSchema>() -> Value {
    schemars::schema_for!(T).to_value()
}

/// The reference of config type `T` as Markdown table rows under a
/// `| key | default | meaning |` header: one row per key, in alphabetical
/// order of the dotted keys, the default from `T::default()` (what `config show`
/// prints), the meaning from the field's doc comment, and an enum's choices
/// with their own doc comments.
pub fn markdown<T: schemars::JsonSchema + Serialize + Default>() -> String {
    let root = schema::<T>();
    let defaults = serde_json::to_value(T::default()).expect("a config serialises");
    let mut rows = Vec::new();
    walk(&root, &root, "", &defaults, None, false, &mut rows);
    rows.sort_by(|a, b| a.0.cmp(&b.0));
    let mut out = String::from("| key | default | meaning |\n|---|---|---|\n");
    for (key, default, meaning) in rows {
        out.push_str(&format!("| `{key}` | {default} | {meaning} |\n"));
    }
    out
}

/// Follows `$ref`s into `$defs`.
fn resolve<'a>(root: &'a Value, s: &'a Value) -> &'a Value {
    match s.get("$ref").and_then(Value::as_str) {
        Some(r) => {
            let name = r.rsplit('/').next().unwrap_or(r);
            root.get("$defs")
                .and_then(|d| d.get(name))
                .map(|d| resolve(root, d))
                .unwrap_or(s)
        }
        None => s,
    }
}

/// The non-null branch of an `Option<T>` (`anyOf: [T, null]` or
/// `type: [T, "null"]`), or `s` itself.
fn unwrap_option<'a>(root: &'a Value, s: &'a Value) -> &'a Value {
    let s = resolve(root, s);
    if let Some(any) = s.get("anyOf").and_then(Value::as_array) {
        let some: Vec<&Value> = any
            .iter()
            .filter(|b| b.get("type").and_then(Value::as_str) != Some("null"))
            .collect();
        if some.len() == 1 {
            return resolve(root, some[0]);
        }
    }
    s
}

fn is_section(s: &Value) -> bool {
    s.get("properties").is_some_and(Value::is_object)
}

/// One row per leaf key; `required`: the key has no default inside its
/// section (an optional table whose keys must all be given when it is).
fn walk(
    root: &Value,
    s: &Value,
    prefix: &str,
    value: &Value,
    description: Option<&str>,
    required: bool,
    rows: &mut Vec<(String, String, String)>,
) {
    let s = unwrap_option(root, s);
    if !is_section(s) {
        let key = prefix.trim_end_matches('.').to_string();
        let meaning = meaning(root, s, description);
        let default = match value {
            Value::Null if required => "required in its table".to_string(),
            v => format_default(v),
        };
        rows.push((key, default, meaning));
        return;
    }
    let empty = Map::new();
    let props = s["properties"].as_object().unwrap_or(&empty);
    let needed: Vec<&str> = s
        .get("required")
        .and_then(Value::as_array)
        .map(|r| r.iter().filter_map(Value::as_str).collect())
        .unwrap_or_default();
    for (name, p) in props {
        let v = value
            .get(name)
            .or_else(|| p.get("default"))
            .cloned()
            .unwrap_or(Value::Null);
        let d = p.get("description").and_then(Value::as_str);
        let req = needed.contains(&name.as_str());
        walk(root, p, &format!("{prefix}{name}."), &v, d, req, rows);
    }
}

/// A field's doc comment (or its type's), one line, with an enum's choices.
fn meaning(root: &Value, s: &Value, description: Option<&str>) -> String {
    let mut text = description
        .or_else(|| s.get("description").and_then(Value::as_str))
        .unwrap_or("")
        .to_string();
    let choices = choices(root, s);
    // A doc comment that already names every choice needs no list.
    let named = choices
        .iter()
        .all(|c| text.contains(c.split(' ').next().unwrap_or(c)));
    if !choices.is_empty() && !named {
        if !text.is_empty() {
            text.push(' ');
        }
        text.push_str("One of: ");
        text.push_str(&choices.join("; "));
        text.push('.');
    }
    one_line(&text)
}

/// An enum's values with their doc comments: `` `sim` (a simulated UR3e) ``.
fn choices(root: &Value, s: &Value) -> Vec<String> {
    let s = unwrap_option(root, s);
    let mut out = Vec::new();
    if let Some(values) = s.get("enum").and_then(Value::as_array) {
        out.extend(values.iter().map(|v| format!("`{}`", plain(v))));
    }
    for key in ["oneOf", "anyOf"] {
        for branch in s.get(key).and_then(Value::as_array).into_iter().flatten() {
            let b = resolve(root, branch);
            let values: Vec<String> = b
                .get("const")
                .map(|c| vec![plain(c)])
                .or_else(|| {
                    b.get("enum")
                        .and_then(Value::as_array)
                        .map(|e| e.iter().map(plain).collect())
                })
                .unwrap_or_default();
            for v in values {
                match b.get("description").and_then(Value::as_str) {
                    Some(d) => out.push(format!("`{v}` ({})", one_line(d).trim_end_matches('.'))),
                    None => out.push(format!("`{v}`")),
                }
            }
        }
    }
    out
}

fn plain(v: &Value) -> String {
    match v {
        Value::String(s) => s.clone(),
        other => other.to_string(),
    }
}

/// A default as TOML writes it, in backticks; unset for `None`.
fn format_default(v: &Value) -> String {
    match v {
        Value::Null => "unset".into(),
        Value::String(s) if s.is_empty() => "`\"\"`".into(),
        Value::String(s) => format!("`\"{s}\"`"),
        other => format!("`{}`", compact(other)),
    }
}

fn compact(v: &Value) -> String {
    match v {
        Value::Array(a) => format!("[{}]", a.iter().map(compact).collect::<Vec<_>>().join(", ")),
        Value::Object(o) => format!(
            "{{ {} }}",
            o.iter()
                .map(|(k, v)| format!("{k} = {}", compact(v)))
                .collect::<Vec<_>>()
                .join(", ")
        ),
        Value::String(s) => format!("\"{s}\""),
        Value::Null => "unset".into(),
        Value::Number(n) => match n.as_f64() {
            // An f32 field arrives widened (0.0002 as 0.00019999999494757503):
            // print the shortest decimal that reads back as the same f32.
            Some(x) if n.is_f64() && (x as f32) as f64 == x => {
                let s = format!("{}", x as f32);
                if s.contains(['.', 'e', 'N', 'i']) {
                    s
                } else {
                    format!("{s}.0")
                }
            }
            _ => n.to_string(),
        },
        other => other.to_string(),
    }
}

/// Paragraphs joined into one line, `|` escaped for a Markdown table cell.
fn one_line(s: &str) -> String {
    s.split_whitespace()
        .collect::<Vec<_>>()
        .join(" ")
        .replace('|', "\\|")
}

/// Replaces the block between `<!-- begin NAME -->` and `<!-- end NAME -->`
/// of `doc` with `body`; `None` when the markers are missing.
pub fn splice(doc: &str, name: &str, body: &str) -> Option<String> {
    let (begin, end) = (
        format!("<!-- begin {name} -->\n"),
        format!("<!-- end {name} -->"),
    );
    let a = doc.find(&begin)? + begin.len();
    let b = a + doc[a..].find(&end)?;
    Some(format!("{}{}{}", &doc[..a], body, &doc[b..]))
}

/// Prints the reference of `T`, or writes it into the `<!-- begin NAME -->`
/// block of the Markdown file `into` (atomically: a temporary file renamed
/// over it).
pub fn print_or_splice<T: schemars::JsonSchema + Serialize + Default>(
    name: &str,
    into: Option<&std::path::Path>,
) -> anyhow::Result<()> {
    use anyhow::Context;
    let body = markdown::<T>();
    let Some(path) = into else {
        print!("{body}");
        return Ok(());
    };
    let doc =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let new = splice(&doc, name, &body).with_context(|| {
        format!(
            "{} has no `<!-- begin {name} -->` ... `<!-- end {name} -->` block to write the reference into",
            path.display()
        )
    })?;
    let tmp = path.with_extension("md.tmp");
    std::fs::write(&tmp, new).with_context(|| format!("cannot write {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("cannot replace {}", path.display()))?;
    eprintln!("wrote the {name} reference into {}", path.display());
    Ok(())
}

/// Checks that the Markdown file `path` holds the reference of `T` in its
/// block `name`, and that every key of `shown` (the TOML `config show`
/// prints) has a row in it.
pub fn check_file<T: schemars::JsonSchema + Serialize + Default>(
    path: &std::path::Path,
    name: &str,
    shown: &str,
) -> Result<(), String> {
    let body = markdown::<T>();
    let shown: toml::Table = toml::from_str(shown).map_err(|e| format!("the shown config: {e}"))?;
    fn keys(t: &toml::Table, prefix: &str, out: &mut Vec<String>) {
        for (k, v) in t {
            match v.as_table() {
                Some(sub) => keys(sub, &format!("{prefix}{k}."), out),
                None => out.push(format!("{prefix}{k}")),
            }
        }
    }
    let mut all = Vec::new();
    keys(&shown, "", &mut all);
    if let Some(k) = all.iter().find(|k| !body.contains(&format!("| `{k}` |"))) {
        return Err(format!(
            "the reference has no row for {k}, which `config show` prints"
        ));
    }
    let doc = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    check_block(&doc, &path.display().to_string(), name, &body)
}

/// Checks that `doc` (the file at `path`) holds `body` between the markers
/// of block `name`, or says what to run.
pub fn check_block(doc: &str, path: &str, name: &str, body: &str) -> Result<(), String> {
    let fixed = splice(doc, name, body).ok_or_else(|| {
        format!("{path} has no <!-- begin {name} --> ... <!-- end {name} --> block")
    })?;
    if fixed == doc {
        return Ok(());
    }
    let stale = doc
        .lines()
        .zip(fixed.lines())
        .find(|(a, b)| a != b)
        .map(|(a, b)| format!("\n  the file has: {a}\n  the structs say: {b}"))
        .unwrap_or_default();
    Err(format!(
        "{path} is stale for {name}: run scripts/config-reference to regenerate it from the config structs' doc comments{stale}"
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde::Deserialize;

    /// A section.
    #[derive(Serialize, Deserialize, schemars::JsonSchema)]
    #[serde(default, deny_unknown_fields)]
    struct Inner {
        /// Metres | and more,
        /// on two lines.
        distance_m: [f64; 2],
        /// The file, if any.
        file: Option<String>,
        /// A rate.
        rate: f32,
    }
    impl Default for Inner {
        fn default() -> Self {
            Inner {
                distance_m: [0.1, 0.2],
                file: None,
                rate: 0.0002,
            }
        }
    }

    /// Which arm.
    #[derive(Serialize, Deserialize, schemars::JsonSchema, Default)]
    #[serde(rename_all = "lowercase")]
    enum Kind {
        /// The simulated one.
        #[default]
        Sim,
        /// The real one.
        Ur,
    }

    /// An optional table whose keys must all be given when it is.
    #[derive(Serialize, Deserialize, schemars::JsonSchema)]
    #[serde(deny_unknown_fields)]
    struct Extra {
        /// Its command.
        command: Vec<String>,
    }

    #[derive(Serialize, Deserialize, schemars::JsonSchema, Default)]
    #[serde(default, deny_unknown_fields)]
    struct Top {
        /// Which backend.
        kind: Kind,
        /// Absent unless given.
        extra: Option<Extra>,
        /// The inner section.
        inner: Inner,
        /// A name.
        name: String,
    }

    #[test]
    fn every_key_gets_its_default_its_doc_and_an_enums_choices() {
        let md = markdown::<Top>();
        let rows: Vec<&str> = md.lines().skip(2).collect();
        assert_eq!(
            rows,
            [
                "| `extra.command` | required in its table | Its command. |",
                "| `inner.distance_m` | `[0.1, 0.2]` | Metres \\| and more, on two lines. |",
                "| `inner.file` | unset | The file, if any. |",
                "| `inner.rate` | `0.0002` | A rate. |",
                "| `kind` | `\"sim\"` | Which backend. One of: `sim` (The simulated one); `ur` (The real one). |",
                "| `name` | `\"\"` | A name. |",
            ],
            "{md}"
        );
    }

    #[test]
    fn a_stale_block_is_named_with_the_first_difference_and_the_command() {
        let doc = "intro\n<!-- begin t -->\n| old |\n<!-- end t -->\nafter\n";
        assert!(check_block(doc, "d.md", "t", "| old |\n").is_ok());
        let e = check_block(doc, "d.md", "t", "| new |\n").unwrap_err();
        assert!(
            e.contains("scripts/config-reference")
                && e.contains("| old |")
                && e.contains("| new |"),
            "{e}"
        );
        assert_eq!(
            splice(doc, "t", "x\n").unwrap(),
            "intro\n<!-- begin t -->\nx\n<!-- end t -->\nafter\n"
        );
        assert!(check_block("no block", "d.md", "t", "")
            .unwrap_err()
            .contains("no <!-- begin t -->"));
    }
}
