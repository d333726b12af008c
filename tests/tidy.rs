//! Tidy checks: file headers, the module dependency direction and the purity of the domain core.

use std::fs;
use std::path::{Path, PathBuf};

/// Layers from the bottom up; a module may use only modules of a lower rank (or its own).
/// `cli` lives in the binary and may use everything.
const LAYERS: &[(&str, u32)] = &[
    ("core", 0),
    ("control", 1),
    ("routing", 2),
    ("gnn", 2),
    ("clock", 3),
    ("registry", 4),
    ("eval", 5),
    ("service", 5),
    ("train", 6),
    ("decoders", 6),
    ("cli", 7),
];

/// Pairs that the ranks allow but the architecture forbids: `service` never depends on `train` or `eval`.
const FORBIDDEN: &[(&str, &str)] =
    &[("service", "train"), ("service", "eval"), ("eval", "service"), ("train", "service")];

/// Things the pure core, controllers and planner never touch (ARCHITECTURE.md, invariant 1).
const IMPURE: &[&str] = &[
    "std::fs",
    "std::net",
    "std::thread::spawn",
    "std::time::Instant",
    "std::time::SystemTime",
    "Instant::now",
    "SystemTime::now",
    "tokio",
    "rand::rng()",
    "thread_rng",
    "std::env",
    "println!",
    "eprintln!",
];

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    let Ok(entries) = fs::read_dir(dir) else { return };
    for entry in entries.flatten() {
        let path = entry.path();
        if path.is_dir() {
            rust_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn all_sources() -> Vec<PathBuf> {
    let mut files = Vec::new();
    for dir in ["src", "tests", "benches"] {
        rust_files(&root().join(dir), &mut files);
    }
    files.sort();
    files
}

/// The top-level module a file under `src/` belongs to.
fn module_of(path: &Path) -> Option<String> {
    let rel = path.strip_prefix(root().join("src")).ok()?;
    let first = rel.components().next()?.as_os_str().to_str()?.to_string();
    Some(first.trim_end_matches(".rs").to_string())
}

fn rank(module: &str) -> Option<u32> {
    LAYERS.iter().find(|(m, _)| *m == module).map(|&(_, r)| r)
}

/// Lines of code outside `#[cfg(test)]` modules (tests may use anything).
fn non_test_code(text: &str) -> String {
    match text.find("#[cfg(test)]") {
        Some(i) => text[..i].to_string(),
        None => text.to_string(),
    }
}

#[test]
fn every_file_starts_with_a_module_doc_line() {
    let offenders: Vec<String> = all_sources()
        .into_iter()
        .filter(|p| !fs::read_to_string(p).unwrap_or_default().starts_with("//! "))
        .map(|p| p.display().to_string())
        .collect();
    assert!(offenders.is_empty(), "files without a leading `//!` line: {offenders:#?}");
}

/// Every `use` declaration of `code`, its trees expanded into full paths: `use crate::{a, b::{c, d as
/// e}};` gives `crate::a`, `crate::b::c` and `crate::b::d`, so grouped imports count like single ones.
fn use_paths(code: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut rest = code;
    while let Some(at) = find_use(rest) {
        let after = &rest[at..];
        let Some(end) = after.find(';') else { break };
        let tree: String = after["use".len()..end].split_whitespace().collect::<Vec<_>>().join(" ");
        expand_tree("", &tree, &mut out);
        rest = &after[end..];
    }
    out
}

/// The offset of the next `use` keyword that starts a declaration (at a line start, maybe after `pub`).
fn find_use(code: &str) -> Option<usize> {
    let mut offset = 0;
    for line in code.split_inclusive('\n') {
        let trimmed = line.trim_start();
        let indent = line.len() - trimmed.len();
        let decl = trimmed
            .strip_prefix("pub(crate) ")
            .or_else(|| trimmed.strip_prefix("pub(super) "))
            .or_else(|| trimmed.strip_prefix("pub "))
            .unwrap_or(trimmed);
        if decl.starts_with("use ") {
            return Some(offset + indent + (trimmed.len() - decl.len()));
        }
        offset += line.len();
    }
    None
}

fn join_path(prefix: &str, path: &str) -> String {
    match (prefix.is_empty(), path.is_empty()) {
        (true, _) => path.to_string(),
        (_, true) => prefix.to_string(),
        _ => format!("{prefix}::{path}"),
    }
}

fn expand_tree(prefix: &str, tree: &str, out: &mut Vec<String>) {
    let tree = tree.trim();
    match (tree.find('{'), tree.rfind('}')) {
        (Some(open), Some(close)) if open < close => {
            let head = tree[..open].trim().trim_end_matches("::");
            let base = join_path(prefix, head);
            let inner = &tree[open + 1..close];
            let (mut depth, mut start) = (0, 0);
            for (i, c) in inner.char_indices() {
                match c {
                    '{' => depth += 1,
                    '}' => depth -= 1,
                    ',' if depth == 0 => {
                        expand_tree(&base, &inner[start..i], out);
                        start = i + 1;
                    }
                    _ => {}
                }
            }
            expand_tree(&base, &inner[start..], out);
        }
        _ if tree.is_empty() => {}
        _ => {
            let path = tree.split(" as ").next().unwrap_or(tree).trim();
            let full = join_path(prefix, path);
            out.push(full.strip_suffix("::self").unwrap_or(&full).to_string());
        }
    }
}

/// The paths `code` names: its `use` trees expanded, and paths written inline (`crate::x::f()`).
fn named_paths(code: &str) -> Vec<String> {
    let mut paths = use_paths(code);
    for root in ["crate::", "covplan::", "super::"] {
        let mut rest = code;
        while let Some(i) = rest.find(root) {
            let before = rest[..i].chars().last();
            let tail = &rest[i..];
            let end =
                tail.find(|c: char| !(c.is_alphanumeric() || c == '_' || c == ':')).unwrap_or(tail.len());
            if !before.is_some_and(|c| c.is_alphanumeric() || c == '_' || c == ':') {
                paths.push(tail[..end].trim_end_matches(':').to_string());
            }
            rest = &tail[root.len()..];
        }
    }
    paths
}

/// The top-level module a path names (`crate::gnn::Kernel` -> `gnn`), for paths from the crate root.
fn top_module(path: &str) -> Option<&str> {
    let rest = path.strip_prefix("crate::").or_else(|| path.strip_prefix("covplan::"))?;
    rest.split("::").next()
}

#[test]
fn modules_depend_only_downwards() {
    let mut violations = Vec::new();
    for path in all_sources() {
        let Some(module) = module_of(&path) else { continue };
        let Some(own_rank) = rank(&module) else { continue };
        let code = non_test_code(&fs::read_to_string(&path).unwrap_or_default());
        let used: std::collections::BTreeSet<String> =
            named_paths(&code).iter().filter_map(|p| top_module(p).map(str::to_string)).collect();
        for &(other, other_rank) in LAYERS {
            if other == module || !used.contains(other) {
                continue;
            }
            let forbidden = FORBIDDEN.contains(&(module.as_str(), other));
            if other_rank >= own_rank || forbidden {
                violations.push(format!("{} ({module}) uses {other}", path.display()));
            }
        }
    }
    assert!(violations.is_empty(), "dependency direction broken: {violations:#?}");
}

/// The files of `src/service` and the sibling files each one names (`mod` for `mod.rs` and the items it
/// defines or re-exports).
type Graph = std::collections::BTreeMap<String, std::collections::BTreeSet<String>>;

fn service_imports() -> Graph {
    let dir = root().join("src/service");
    let mut files = Vec::new();
    rust_files(&dir, &mut files);
    let sources: Vec<(String, String)> = files
        .iter()
        .map(|p| {
            let stem = p.file_stem().unwrap().to_string_lossy().to_string();
            (stem, non_test_code(&fs::read_to_string(p).unwrap_or_default()))
        })
        .collect();
    imports_of(&sources)
}

/// The import graph of sibling files given as `(file stem, code)`.
fn imports_of(sources: &[(String, String)]) -> Graph {
    let stems: Vec<String> = sources.iter().map(|(s, _)| s.clone()).collect();
    let mut graph = Graph::new();
    for (stem, code) in sources {
        let code = code.as_str();
        let mut edges = std::collections::BTreeSet::new();
        for p in named_paths(code) {
            let sibling = if stem == "mod" {
                // mod.rs names its children directly (`api::Planner`) or through `self::`.
                let p = p.strip_prefix("self::").unwrap_or(&p);
                p.split("::").next().filter(|first| stems.iter().any(|s| s == first && s != "mod"))
            } else if let Some(rest) =
                p.strip_prefix("super::").or_else(|| p.strip_prefix("crate::service::"))
            {
                let first = rest.split("::").next().unwrap_or("");
                Some(if stems.iter().any(|s| s == first && s != "mod") { first } else { "mod" })
            } else {
                None
            };
            if let Some(s) = sibling.filter(|s| s != stem) {
                edges.insert(s.to_string());
            }
        }
        if stem == "mod" {
            // mod.rs also names its children inline: `http::router(..)`.
            for child in stems.iter().filter(|s| *s != "mod") {
                let needle = format!("{child}::");
                let named = code.match_indices(&needle).any(|(i, _)| {
                    !code[..i].chars().last().is_some_and(|c| c.is_alphanumeric() || c == '_' || c == ':')
                });
                if named {
                    edges.insert(child.clone());
                }
            }
        }
        graph.insert(stem.clone(), edges);
    }
    graph
}

/// A cycle of `graph`, if it has one, as the files along it.
fn find_cycle(graph: &Graph) -> Option<Vec<String>> {
    fn visit<'a>(
        node: &'a str,
        graph: &'a Graph,
        path: &mut Vec<&'a str>,
        done: &mut std::collections::BTreeSet<&'a str>,
    ) -> Option<Vec<String>> {
        if let Some(i) = path.iter().position(|n| *n == node) {
            let mut cycle: Vec<String> = path[i..].iter().map(|s| s.to_string()).collect();
            cycle.push(node.to_string());
            return Some(cycle);
        }
        if !done.insert(node) {
            return None;
        }
        path.push(node);
        for next in graph.get(node).into_iter().flatten() {
            if let Some(cycle) = visit(next, graph, path, done) {
                return Some(cycle);
            }
        }
        path.pop();
        None
    }
    let mut done = std::collections::BTreeSet::new();
    graph.keys().find_map(|node| visit(node, graph, &mut Vec::new(), &mut done))
}

#[test]
fn the_service_files_import_each_other_without_a_cycle() {
    let graph = service_imports();
    assert!(graph["http"].contains("api") && graph["mod"].contains("http"), "{graph:#?}");
    if let Some(cycle) = find_cycle(&graph) {
        panic!("import cycle in src/service: {}", cycle.join(" -> "));
    }
    // The check finds a cycle through a grouped import and through an item of mod.rs.
    let files = |engine: &str| {
        vec![
            ("mod".to_string(), "pub mod api;\npub mod engine;\npub use api::Planner;\n".to_string()),
            ("api".to_string(), "use super::{engine::Engine, error::E};\n".to_string()),
            ("engine".to_string(), engine.to_string()),
            ("error".to_string(), String::new()),
            ("limits".to_string(), String::new()),
        ]
    };
    assert!(find_cycle(&imports_of(&files("use super::limits::Limits;\n"))).is_none());
    assert!(find_cycle(&imports_of(&files("use super::{api::Planner};\n"))).is_some());
    assert!(find_cycle(&imports_of(&files("use super::Limits;\n"))).is_some());
}

#[test]
fn the_planner_is_implemented_in_its_own_file_only() {
    let own = root().join("src/service/api.rs");
    for path in all_sources().into_iter().filter(|p| p.starts_with(root().join("src")) && *p != own) {
        let code = fs::read_to_string(&path).unwrap_or_default();
        assert!(
            !code.contains("impl Planner") && !code.contains("for Planner {"),
            "{} implements Planner",
            path.display()
        );
    }
}

#[test]
fn the_core_and_controllers_are_pure() {
    let mut violations = Vec::new();
    for path in all_sources() {
        let Some(module) = module_of(&path) else { continue };
        if !matches!(module.as_str(), "core" | "control" | "routing") {
            continue;
        }
        let code = non_test_code(&fs::read_to_string(&path).unwrap_or_default());
        for needle in IMPURE {
            if code.contains(needle) {
                violations.push(format!("{} uses {needle}", path.display()));
            }
        }
    }
    assert!(violations.is_empty(), "impure code in the domain core: {violations:#?}");
}

#[test]
fn the_tidy_rules_can_fail() {
    // Guard against a tidy check that silently checks nothing.
    assert!(all_sources().len() > 10);
    assert_eq!(module_of(&root().join("src/core/graph.rs")).as_deref(), Some("core"));
    assert!(non_test_code("a\n#[cfg(test)]\nuse std::fs;").find("std::fs").is_none());
    assert_eq!(
        use_paths("use crate::{a, b::{c, d as e}};\npub use crate::f::self;\nuse std::x;"),
        ["crate::a", "crate::b::c", "crate::b::d", "crate::f", "std::x"]
    );
    assert_eq!(top_module("crate::gnn::Kernel"), Some("gnn"));
    assert!(named_paths("let k = crate::gnn::decide(x);").contains(&"crate::gnn::decide".to_string()));
}
