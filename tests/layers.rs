//! The folders of `src/` are layers and imports go down only:
//! `tools -> service -> eval -> filter -> model` (README, "Layout").
//! This test reads every `crate::` path in the library's code (comments,
//! string literals and `#[cfg(test)]` modules left out: a unit test may
//! build its fixture from a higher layer) and fails on one that points up.
//! Two more rules: `filter` never names the file schema
//! (`model::scenario`), and only `service/transport/` names zenoh. And
//! no two modules import each other (a folder's `mod.rs` and the files
//! inside it may, as parent and child).

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

const LAYERS: [&str; 5] = ["model", "filter", "eval", "service", "tools"];

fn rank(layer: &str) -> Option<usize> {
    LAYERS.iter().position(|l| *l == layer)
}

/// The code of a source file without comments, string literals and the
/// `#[cfg(test)]` module at its end.
fn code_of(text: &str) -> String {
    let body = text.split("#[cfg(test)]").next().unwrap_or("");
    let mut out = String::new();
    for line in body.lines() {
        let line = line.split("//").next().unwrap_or("");
        // drop "..." literals (no escaped quotes in our import lines)
        let mut in_str = false;
        for c in line.chars() {
            if c == '"' {
                in_str = !in_str;
            } else if !in_str {
                out.push(c);
            }
        }
        out.push('\n');
    }
    out
}

/// Every violation in the code of a file of layer `layer` (`file` is its
/// path under `src/`, for the zenoh rule and the messages).
fn violations(layer: &str, file: &str, text: &str) -> Vec<String> {
    let own = rank(layer).expect("a known layer");
    let code = code_of(text);
    let mut found = Vec::new();
    for (n, line) in code.lines().enumerate() {
        let mut rest = line;
        while let Some(i) = rest.find("crate::") {
            rest = &rest[i + "crate::".len()..];
            let head: String = rest.chars().take_while(|c| c.is_alphanumeric() || *c == '_').collect();
            if let Some(r) = rank(&head) {
                if r > own {
                    found.push(format!("src/{file}:{}: {layer} imports {head}: {}", n + 1, line.trim()));
                }
            }
            if layer == "filter" && rest.starts_with("model::scenario") {
                found.push(format!(
                    "src/{file}:{}: filter names the file schema: {}",
                    n + 1,
                    line.trim()
                ));
            }
        }
        let names_zenoh = line.contains("zenoh::") || line.trim_start().starts_with("use zenoh");
        if names_zenoh && !file.starts_with("service/transport/") {
            found.push(format!(
                "src/{file}:{}: only service/transport/ may use zenoh: {}",
                n + 1,
                line.trim()
            ));
        }
    }
    found
}

/// The module a file under `src/` is: `service/daemon/mod.rs` is
/// `service::daemon`, `eval/twin.rs` is `eval::twin`.
fn module_of(rel: &str) -> String {
    let path = rel.strip_suffix(".rs").unwrap_or(rel);
    let path = path.strip_suffix("/mod").unwrap_or(path);
    path.replace('/', "::")
}

fn ident_at(s: &str) -> &str {
    let end = s.find(|c: char| !(c.is_alphanumeric() || c == '_')).unwrap_or(s.len());
    &s[..end]
}

/// The paths that start at `s` (just after `crate::`, `super::` or
/// `self::`), as segments after `base`: `a::b::C` is one, `a::{b, c::D}`
/// is two.
fn paths_at(base: &[String], s: &str) -> Vec<Vec<String>> {
    let mut segs = base.to_vec();
    let mut rest = s;
    loop {
        let id = ident_at(rest);
        if id.is_empty() {
            break;
        }
        segs.push(id.to_string());
        rest = &rest[id.len()..];
        match rest.strip_prefix("::") {
            Some(r) => rest = r,
            None => return vec![segs],
        }
    }
    let Some(group) = rest.strip_prefix('{') else {
        return vec![segs];
    };
    let mut out = Vec::new();
    let (mut depth, mut start) = (0usize, 0usize);
    for (i, c) in group.char_indices() {
        match c {
            '{' => depth += 1,
            '}' if depth == 0 => {
                out.extend(paths_at(&segs, group[start..i].trim_start()));
                break;
            }
            '}' => depth -= 1,
            ',' if depth == 0 => {
                out.extend(paths_at(&segs, group[start..i].trim_start()));
                start = i + 1;
            }
            _ => {}
        }
    }
    out
}

/// The other modules of `modules` that the code of `module` names through
/// `crate::`, `super::` or `self::` paths (each resolved to the longest
/// prefix that is a module).
fn imported_modules(module: &str, code: &str, modules: &BTreeSet<String>) -> BTreeSet<String> {
    let own: Vec<String> = module.split("::").map(str::to_string).collect();
    let parent = &own[..own.len() - 1];
    let mut out = BTreeSet::new();
    for (word, base) in [("crate::", &[][..]), ("super::", parent), ("self::", &own[..])] {
        let mut rest = code;
        while let Some(i) = rest.find(word) {
            let before = rest[..i].chars().last();
            rest = &rest[i + word.len()..];
            if before.is_some_and(|c| c.is_alphanumeric() || c == '_' || c == ':') {
                continue;
            }
            for path in paths_at(base, rest) {
                let found = (1..=path.len())
                    .rev()
                    .map(|k| path[..k].join("::"))
                    .find(|m| modules.contains(m));
                if let Some(m) = found {
                    if m != module {
                        out.insert(m);
                    }
                }
            }
        }
    }
    out
}

/// Each pair of modules that import each other where neither is inside the
/// other, as "a <-> b".
fn circles(code: &BTreeMap<String, String>) -> Vec<String> {
    let modules: BTreeSet<String> = code.keys().cloned().collect();
    let edges: BTreeMap<&String, BTreeSet<String>> = code
        .iter()
        .map(|(m, c)| (m, imported_modules(m, c, &modules)))
        .collect();
    let inside = |a: &str, b: &str| a.starts_with(&format!("{b}::"));
    let mut found = Vec::new();
    for (a, uses) in &edges {
        for b in uses {
            if a.as_str() < b.as_str()
                && !inside(a, b)
                && !inside(b, a)
                && edges.get(b).is_some_and(|u| u.contains(a.as_str()))
            {
                found.push(format!("{a} <-> {b}"));
            }
        }
    }
    found
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).expect("readable src/") {
        let p = entry.expect("a directory entry").path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|e| e == "rs") {
            out.push(p);
        }
    }
}

#[test]
fn imports_go_down_the_layers_only() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    rust_files(&src, &mut files);
    let mut checked = 0;
    let mut found = Vec::new();
    for p in &files {
        let rel = p.strip_prefix(&src).unwrap().to_string_lossy().replace('\\', "/");
        let Some((layer, _)) = rel.split_once('/') else {
            assert_eq!(rel, "lib.rs", "a source file outside the layer folders: src/{rel}");
            continue;
        };
        assert!(rank(layer).is_some(), "src/{layer}/ is not a layer: {LAYERS:?}");
        found.extend(violations(layer, &rel, &std::fs::read_to_string(p).unwrap()));
        checked += 1;
    }
    assert!(checked >= 30, "only {checked} files found under src/");
    assert!(found.is_empty(), "imports against the layers:\n{}", found.join("\n"));
}

#[test]
fn no_two_modules_import_each_other() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    rust_files(&src, &mut files);
    let code: BTreeMap<String, String> = files
        .iter()
        .filter_map(|p| {
            let rel = p.strip_prefix(&src).unwrap().to_string_lossy().replace('\\', "/");
            (rel != "lib.rs").then(|| (module_of(&rel), code_of(&std::fs::read_to_string(p).unwrap())))
        })
        .collect();
    assert!(code.contains_key("service::daemon") && code.contains_key("eval::twin"));
    let found = circles(&code);
    assert!(
        found.is_empty(),
        "modules that import each other:\n{}",
        found.join("\n")
    );
}

#[test]
fn the_circle_check_sees_a_circle_and_leaves_parent_and_child() {
    let code = |pairs: &[(&str, &str)]| -> BTreeMap<String, String> {
        pairs.iter().map(|(m, c)| (m.to_string(), c.to_string())).collect()
    };
    let two = code(&[
        ("tools::a", "use super::b::run;"),
        ("tools::b", "use crate::tools::{a::Args, c};"),
        ("tools::c", ""),
        ("tools", ""),
    ]);
    assert_eq!(circles(&two), vec!["tools::a <-> tools::b".to_string()]);
    let family = code(&[
        ("service::daemon", "pub use run::Report; use self::run::x;"),
        ("service::daemon::run", "use super::Assimilator;"),
    ]);
    assert!(circles(&family).is_empty());
    assert_eq!(module_of("service/daemon/mod.rs"), "service::daemon");
    assert_eq!(module_of("eval/twin.rs"), "eval::twin");
}

#[test]
fn the_check_sees_an_upward_import() {
    let bad = "use crate::model::propagation::Vec3;\nuse crate::service::wire::SampleMsg;\n";
    assert_eq!(violations("filter", "filter/x.rs", bad).len(), 1);
    assert_eq!(violations("tools", "tools/x.rs", bad).len(), 0);
    let schema = "fn f(s: &crate::model::scenario::Scenario) {}\n";
    assert_eq!(violations("filter", "filter/x.rs", schema).len(), 1);
    assert_eq!(violations("eval", "eval/x.rs", schema).len(), 0);
    let z = "use zenoh::Session;\n";
    assert_eq!(violations("service", "service/daemon/mod.rs", z).len(), 1);
    assert_eq!(violations("service", "service/transport/mod.rs", z).len(), 0);
    // comments, strings and unit tests are not imports
    let quiet = "// crate::tools::demo\nconst Q: &str = \"zenoh::net=error\";\n#[cfg(test)]\nmod tests { use crate::tools::bench; }\n";
    assert!(violations("model", "model/x.rs", quiet).is_empty());
}
