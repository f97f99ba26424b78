//! The folders of `src/` are layers and imports go down only:
//! `tools -> service -> eval -> filter -> model` (README, "Layout").
//! This test reads every `crate::` path in the library's code (comments,
//! string literals and `#[cfg(test)]` modules left out: a unit test may
//! build its fixture from a higher layer) and fails on one that points up.
//! Two more rules: `filter` never names the file schema
//! (`model::scenario`), and only `service/transport.rs` names zenoh.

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
        if names_zenoh && file != "service/transport.rs" {
            found.push(format!(
                "src/{file}:{}: only service/transport.rs may use zenoh: {}",
                n + 1,
                line.trim()
            ));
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
fn the_check_sees_an_upward_import() {
    let bad = "use crate::model::propagation::Vec3;\nuse crate::service::wire::SampleMsg;\n";
    assert_eq!(violations("filter", "filter/x.rs", bad).len(), 1);
    assert_eq!(violations("tools", "tools/x.rs", bad).len(), 0);
    let schema = "fn f(s: &crate::model::scenario::Scenario) {}\n";
    assert_eq!(violations("filter", "filter/x.rs", schema).len(), 1);
    assert_eq!(violations("eval", "eval/x.rs", schema).len(), 0);
    let z = "use zenoh::Session;\n";
    assert_eq!(violations("service", "service/daemon/mod.rs", z).len(), 1);
    assert_eq!(violations("service", "service/transport.rs", z).len(), 0);
    // comments, strings and unit tests are not imports
    let quiet = "// crate::tools::demo\nconst Q: &str = \"zenoh::net=error\";\n#[cfg(test)]\nmod tests { use crate::tools::bench; }\n";
    assert!(violations("model", "model/x.rs", quiet).is_empty());
}
