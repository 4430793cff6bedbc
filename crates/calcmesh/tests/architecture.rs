//! The house rules of ARCHITECTURE.md, checked on the sources of every crate (issue 21):
//!
//! - no module cycle in any crate: module A uses module B (a `crate::B` path outside
//!   `#[cfg(test)]` code and comments) and B, directly or not, uses A;
//! - a pipeline stage uses only `calcmesh-mesh` and the stages before it;
//! - no function longer than [`MAX_FN_LINES`] lines outside tests, except those listed in
//!   [`LONG_FN_ALLOWED`] with the reason.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// The longest function body, in lines (signature to closing brace), outside tests.
const MAX_FN_LINES: usize = 120;

/// Functions allowed to be longer, with why: `(file relative to crates/, fn name, reason)`.
const LONG_FN_ALLOWED: &[(&str, &str, &str)] = &[];

fn crates_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// Every `.rs` file under `dir`, sorted.
fn rust_files(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let Ok(entries) = std::fs::read_dir(dir) else { return out };
    for e in entries.flatten() {
        let p = e.path();
        if p.is_dir() {
            out.extend(rust_files(&p));
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
    out.sort();
    out
}

/// The source without string literals and `#[cfg(test)]` items. Comments stay: a doc
/// link to `crate::x` is a reference to `x` like a path in code (the issue counts both).
fn code_of(src: &str) -> String {
    // drop #[cfg(test)] items: from the attribute to the end of the item it annotates
    let mut kept = String::new();
    let lines: Vec<&str> = src.lines().collect();
    let mut i = 0;
    while i < lines.len() {
        let l = lines[i];
        if l.trim_start().starts_with("#[cfg(test)]") {
            let indent = l.len() - l.trim_start().len();
            // skip to the line that closes the item at this indentation
            i += 1;
            while i < lines.len() {
                let t = lines[i];
                let ind = t.len() - t.trim_start().len();
                if ind == indent && (t.trim_start().starts_with('}') || t.trim_end().ends_with(';')) {
                    break;
                }
                i += 1;
            }
            i += 1;
            continue;
        }
        kept.push_str(l);
        kept.push('\n');
        i += 1;
    }
    // drop string contents (comments stay: a doc link `crate::x` is a reference too)
    let b = kept.as_bytes();
    let mut out = String::with_capacity(b.len());
    let mut k = 0;
    while k < b.len() {
        if b[k] == b'/' && b.get(k + 1) == Some(&b'/') {
            // a comment: kept as it is (quotes in it are not strings)
            while k < b.len() && b[k] != b'\n' {
                out.push(b[k] as char);
                k += 1;
            }
        } else if b[k] == b'"' {
            k += 1;
            while k < b.len() && b[k] != b'"' {
                if b[k] == b'\\' {
                    k += 1;
                }
                k += 1;
            }
            k += 1;
            out.push_str("\"\"");
        } else if b[k] == b'\'' && b.get(k + 2) == Some(&b'\'') {
            // a char literal like 'x' (not a lifetime)
            out.push_str("' '");
            k += 3;
        } else {
            out.push(b[k] as char);
            k += 1;
        }
    }
    out
}

/// The top-level module a file of `src/` belongs to (`lib`/`main` for the root).
fn module_of(src_dir: &Path, file: &Path) -> String {
    let rel = file.strip_prefix(src_dir).unwrap();
    let first = rel.components().next().unwrap().as_os_str().to_string_lossy().into_owned();
    first.trim_end_matches(".rs").to_string()
}

/// The top-level modules `code` names through `crate::` paths, including `use crate::{a,
/// b::c}` groups.
fn crate_refs(code: &str) -> BTreeSet<String> {
    let mut out = BTreeSet::new();
    let mut rest = code;
    while let Some(p) = rest.find("crate::") {
        let before = rest[..p].chars().last();
        rest = &rest[p + 7..];
        if before.is_some_and(|c| c.is_alphanumeric() || c == '_') {
            continue; // `calcmesh_crate::` or the like
        }
        if let Some(group) = rest.strip_prefix('{') {
            // use crate::{a, b::{c, d}, e};
            let mut depth = 1;
            let mut item = String::new();
            let mut at_start = true;
            for ch in group.chars() {
                match ch {
                    '{' => {
                        depth += 1;
                        at_start = false;
                    }
                    '}' => {
                        depth -= 1;
                        if depth == 0 {
                            break;
                        }
                    }
                    ',' if depth == 1 => {
                        if !item.is_empty() {
                            out.insert(std::mem::take(&mut item));
                        }
                        at_start = true;
                    }
                    c if depth == 1 && at_start && (c.is_alphanumeric() || c == '_') => item.push(c),
                    c if depth == 1 && at_start && !c.is_whitespace() => at_start = false,
                    _ => {}
                }
            }
            if !item.is_empty() {
                out.insert(item);
            }
            continue;
        }
        let name: String = rest.chars().take_while(|c| c.is_alphanumeric() || *c == '_').collect();
        if !name.is_empty() {
            out.insert(name);
        }
    }
    out
}

/// The module graph of one crate: module → the modules it uses.
fn module_graph(krate: &Path) -> BTreeMap<String, BTreeSet<String>> {
    let src = krate.join("src");
    let files = rust_files(&src);
    let modules: BTreeSet<String> = files.iter().map(|f| module_of(&src, f)).collect();
    let mut g: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for f in &files {
        let m = module_of(&src, f);
        if m == "lib" || m == "main" {
            continue;
        }
        let code = code_of(&std::fs::read_to_string(f).unwrap());
        let refs: Vec<String> = crate_refs(&code)
            .into_iter()
            .filter(|r| *r != m && modules.contains(r) && r != "lib" && r != "main")
            .collect();
        g.entry(m).or_default().extend(refs);
    }
    g
}

/// The strongly connected components with more than one module (Tarjan).
fn cycles(g: &BTreeMap<String, BTreeSet<String>>) -> Vec<Vec<String>> {
    struct T<'a> {
        g: &'a BTreeMap<String, BTreeSet<String>>,
        index: BTreeMap<&'a str, usize>,
        low: BTreeMap<&'a str, usize>,
        stack: Vec<&'a str>,
        on: BTreeSet<&'a str>,
        next: usize,
        out: Vec<Vec<String>>,
    }
    fn visit<'a>(t: &mut T<'a>, v: &'a str) {
        t.index.insert(v, t.next);
        t.low.insert(v, t.next);
        t.next += 1;
        t.stack.push(v);
        t.on.insert(v);
        if let Some(ws) = t.g.get(v) {
            for w in ws {
                let w = w.as_str();
                if !t.index.contains_key(w) {
                    visit(t, w);
                    let lw = t.low[w];
                    let lv = t.low.get_mut(v).unwrap();
                    *lv = (*lv).min(lw);
                } else if t.on.contains(w) {
                    let iw = t.index[w];
                    let lv = t.low.get_mut(v).unwrap();
                    *lv = (*lv).min(iw);
                }
            }
        }
        if t.low[v] == t.index[v] {
            let mut comp = Vec::new();
            loop {
                let w = t.stack.pop().unwrap();
                t.on.remove(w);
                comp.push(w.to_string());
                if w == v {
                    break;
                }
            }
            if comp.len() > 1 {
                comp.sort();
                t.out.push(comp);
            }
        }
    }
    let mut t = T {
        g,
        index: BTreeMap::new(),
        low: BTreeMap::new(),
        stack: Vec::new(),
        on: BTreeSet::new(),
        next: 0,
        out: Vec::new(),
    };
    for v in g.keys() {
        if !t.index.contains_key(v.as_str()) {
            visit(&mut t, v);
        }
    }
    t.out
}

fn workspace_crates() -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(crates_dir())
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.join("Cargo.toml").exists() && p.join("src").exists())
        .collect();
    v.sort();
    v
}

#[test]
fn no_crate_has_a_module_cycle() {
    let mut found = Vec::new();
    for krate in workspace_crates() {
        for c in cycles(&module_graph(&krate)) {
            found.push(format!("{}: {}", krate.file_name().unwrap().to_string_lossy(), c.join(" <-> ")));
        }
    }
    assert!(found.is_empty(), "module cycles (a module uses one that uses it back):\n  {}", found.join("\n  "));
}

#[test]
fn the_cycle_finder_finds_cycles_and_reads_use_groups() {
    let refs = crate_refs("use crate::{a::X, b, c::{d, e}};\nlet x = crate::f::g();\n/// [`crate::h`]\n");
    assert_eq!(refs.into_iter().collect::<Vec<_>>(), ["a", "b", "c", "f", "h"]);
    let code = code_of("use crate::x;\n#[cfg(test)]\nmod tests {\n    use crate::y;\n}\nfn f() { \"crate::z\"; }\n");
    assert_eq!(crate_refs(&code).into_iter().collect::<Vec<_>>(), ["x"]);
    let g: BTreeMap<String, BTreeSet<String>> =
        [("a", vec!["b"]), ("b", vec!["c"]), ("c", vec!["a"]), ("d", vec!["a"])]
            .into_iter()
            .map(|(k, v)| (k.to_string(), v.into_iter().map(String::from).collect()))
            .collect();
    assert_eq!(cycles(&g), vec![vec!["a".to_string(), "b".into(), "c".into()]]);
}

/// `(file, fn name, first line, lines)` of every function of `code` longer than `max`.
fn long_functions(file: &str, src: &str, max: usize) -> Vec<(String, String, usize, usize)> {
    let lines: Vec<&str> = src.lines().collect();
    let mut out = Vec::new();
    let mut in_test = None::<usize>;
    for (i, l) in lines.iter().enumerate() {
        let t = l.trim_start();
        let indent = l.len() - t.len();
        if let Some(ti) = in_test {
            if indent <= ti && t.starts_with('}') {
                in_test = None;
            }
            continue;
        }
        if t.starts_with("#[cfg(test)]") {
            in_test = Some(indent);
            continue;
        }
        let is_fn = ["fn ", "pub fn ", "pub(crate) fn ", "pub(super) fn ", "const fn ", "pub const fn ", "unsafe fn "]
            .iter()
            .any(|p| t.starts_with(p));
        if !is_fn || t.ends_with(';') {
            continue;
        }
        let name: String =
            t[t.find("fn ").unwrap() + 3..].chars().take_while(|c| c.is_alphanumeric() || *c == '_').collect();
        // the closing brace at the signature's indentation
        let close = " ".repeat(indent) + "}";
        if let Some(end) = lines[i..].iter().position(|x| {
            x.starts_with(&close) && x.trim_end() == close.as_str() || x.trim_end() == format!("{close};")
        }) {
            let n = end + 1;
            if n > max {
                out.push((file.to_string(), name, i + 1, n));
            }
        }
    }
    out
}

#[test]
fn no_function_is_longer_than_120_lines_outside_tests() {
    let mut found = Vec::new();
    for krate in workspace_crates() {
        for f in rust_files(&krate.join("src")) {
            let rel = f.strip_prefix(crates_dir()).unwrap().to_string_lossy().into_owned();
            let src = std::fs::read_to_string(&f).unwrap();
            for (file, name, line, n) in long_functions(&rel, &src, MAX_FN_LINES) {
                if LONG_FN_ALLOWED.iter().any(|(af, an, _)| *af == file && *an == name) {
                    continue;
                }
                found.push(format!("{file}:{line} fn {name}: {n} lines"));
            }
        }
    }
    assert!(
        found.is_empty(),
        "functions over {MAX_FN_LINES} lines (split them into named phases, or list them in LONG_FN_ALLOWED with \
         the reason):\n  {}",
        found.join("\n  ")
    );
}

/// The pipeline's modules in dependency order: each may use the support modules and the
/// stages before it, never one after it. The order is Algorithm 1's, except that
/// `improve` and `tetrahedralize` come before `remesh`: ConstrainedRemesh (Alg. 5)
/// tetrahedralises every candidate surface to choose one, so it calls them.
const PIPELINE_STAGES: &[&str] = &[
    "segment",
    "postprocess",
    "background",
    "dmtet",
    "dmtet_opt",
    "improve",
    "tetrahedralize",
    "remesh",
    "assemble",
    "mesh_stage",
    "deck",
    "config",
    "calcify",
];

/// Modules below every stage: shared types and measurements, no stage logic.
const PIPELINE_SUPPORT: &[&str] =
    &["params", "parts", "report", "morphology", "metrics", "seg_metrics", "heart_check", "side"];

/// The uses that break [`PIPELINE_STAGES`]' order: `stage -> module` for a support module
/// that uses a stage, a stage that uses a later one, or a module in neither list.
fn stage_order_violations(g: &BTreeMap<String, BTreeSet<String>>) -> Vec<String> {
    let rank = |m: &str| PIPELINE_STAGES.iter().position(|s| *s == m);
    let mut bad = Vec::new();
    for (m, uses) in g {
        let support = PIPELINE_SUPPORT.contains(&m.as_str());
        let Some(r) = rank(m).or(if support { Some(0) } else { None }) else {
            bad.push(format!("{m}: neither a stage nor a support module (add it to PIPELINE_STAGES or _SUPPORT)"));
            continue;
        };
        for u in uses {
            let ok = PIPELINE_SUPPORT.contains(&u.as_str()) || (!support && rank(u).is_some_and(|ru| ru < r));
            if !ok {
                bad.push(format!("{m} -> {u}"));
            }
        }
    }
    bad
}

#[test]
fn a_pipeline_stage_uses_only_support_modules_and_earlier_stages() {
    let g = module_graph(&crates_dir().join("calcmesh-pipeline"));
    let bad = stage_order_violations(&g);
    assert!(
        bad.is_empty(),
        "pipeline uses against the stage order (see PIPELINE_STAGES in this file and ARCHITECTURE.md):\n  {}",
        bad.join("\n  ")
    );
    // the pipeline depends on calcmesh-mesh and the TetGen wrapper only, of the workspace
    let manifest = std::fs::read_to_string(crates_dir().join("calcmesh-pipeline/Cargo.toml")).unwrap();
    let deps = manifest.split("[dev-dependencies]").next().unwrap();
    let ours: Vec<&str> =
        deps.lines().filter_map(|l| l.trim().split('.').next()).filter(|n| n.starts_with("calcmesh-")).collect();
    assert_eq!(ours, ["calcmesh-mesh", "calcmesh-tetgen"], "{deps}");
}

#[test]
fn the_stage_order_check_finds_a_use_of_a_later_stage() {
    let g = |edges: &[(&str, &str)]| {
        let mut g: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
        for (a, b) in edges {
            g.entry(a.to_string()).or_default().insert(b.to_string());
            g.entry(b.to_string()).or_default();
        }
        g
    };
    assert!(stage_order_violations(&g(&[("dmtet", "background"), ("dmtet", "report")])).is_empty());
    assert_eq!(stage_order_violations(&g(&[("background", "dmtet")])), ["background -> dmtet"]);
    assert_eq!(stage_order_violations(&g(&[("report", "segment")])), ["report -> segment"]);
    assert_eq!(stage_order_violations(&g(&[("newstage", "report")])).len(), 1);
}
