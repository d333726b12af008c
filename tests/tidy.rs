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
    ("eval", 4),
    ("service", 4),
    ("train", 5),
    ("decoders", 5),
    ("cli", 6),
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

#[test]
fn modules_depend_only_downwards() {
    let mut violations = Vec::new();
    for path in all_sources() {
        let Some(module) = module_of(&path) else { continue };
        let Some(own_rank) = rank(&module) else { continue };
        let code = non_test_code(&fs::read_to_string(&path).unwrap_or_default());
        for &(other, other_rank) in LAYERS {
            if other == module {
                continue;
            }
            let uses =
                code.contains(&format!("crate::{other}::")) || code.contains(&format!("covplan::{other}::"));
            let forbidden = FORBIDDEN.contains(&(module.as_str(), other));
            if uses && (other_rank >= own_rank || forbidden) {
                violations.push(format!("{} ({module}) uses {other}", path.display()));
            }
        }
    }
    assert!(violations.is_empty(), "dependency direction broken: {violations:#?}");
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
}
