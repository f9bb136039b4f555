//! The workspace's structural rules, checked on its source files: no import cycles between
//! the modules of a crate, no source file over 700 lines outside its test module, a thin
//! `src/main.rs`, and the closed loop's logic in one place.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// The workspace's root: the `rats` package's folder.
fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).to_path_buf()
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display())) {
        let p = e.unwrap().path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// The lines of `text` before its inline `#[cfg(test)] mod … {` block (a `#[cfg(test)]
/// mod x;` declaration is skipped, the code after it kept).
fn before_tests(text: &str) -> Vec<&str> {
    let lines: Vec<&str> = text.lines().collect();
    let mut out = Vec::new();
    let mut k = 0;
    while k < lines.len() {
        let l = lines[k].trim();
        let next = lines.get(k + 1).map_or("", |n| n.trim());
        if l == "#[cfg(test)]" && next.contains("mod ") {
            if next.ends_with('{') {
                break;
            }
            k += 2;
            continue;
        }
        out.push(lines[k]);
        k += 1;
    }
    out
}

/// The file's code before its test module, without comment lines.
fn code(path: &Path) -> String {
    let text = std::fs::read_to_string(path).unwrap();
    before_tests(&text)
        .into_iter()
        .filter(|l| !l.trim_start().starts_with("//"))
        .collect::<Vec<_>>()
        .join("\n")
}

/// Module → the crate modules it uses (`crate::x`), for the top-level modules of `src`.
fn imports(src: &Path) -> BTreeMap<String, BTreeSet<String>> {
    let mut files = Vec::new();
    rust_files(src, &mut files);
    let mut g: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for f in files {
        let rel = f.strip_prefix(src).unwrap();
        let top = rel
            .iter()
            .next()
            .unwrap()
            .to_string_lossy()
            .trim_end_matches(".rs")
            .to_string();
        // Test-only files (`tests.rs`, `*_tests.rs`) may build fixtures from any layer.
        let test_file = f
            .file_stem()
            .is_some_and(|s| s == "tests" || s.to_string_lossy().ends_with("_tests"));
        if top == "lib" || top == "main" || test_file {
            continue;
        }
        let c = code(&f);
        let deps = g.entry(top.clone()).or_default();
        for part in c.split("crate::").skip(1) {
            // `crate::a::…`, or a group `crate::{a::…, b}`: its top-level names.
            let names: Vec<String> = match part.strip_prefix('{') {
                Some(group) => {
                    let (mut depth, mut end) = (1, group.len());
                    for (i, ch) in group.char_indices() {
                        depth += match ch {
                            '{' => 1,
                            '}' => -1,
                            _ => 0,
                        };
                        if depth == 0 {
                            end = i;
                            break;
                        }
                    }
                    let (mut items, mut depth, mut start) = (vec![], 0, 0);
                    for (i, ch) in group[..end].char_indices() {
                        match ch {
                            '{' => depth += 1,
                            '}' => depth -= 1,
                            ',' if depth == 0 => {
                                items.push(&group[start..i]);
                                start = i + 1;
                            }
                            _ => {}
                        }
                    }
                    items.push(&group[start..end]);
                    items.iter().map(|s| s.trim().to_string()).collect()
                }
                None => vec![part.to_string()],
            };
            for n in names {
                let name: String = n
                    .chars()
                    .take_while(|ch| ch.is_ascii_lowercase() || ch.is_ascii_digit() || *ch == '_')
                    .collect();
                if !name.is_empty() && name != top {
                    deps.insert(name);
                }
            }
        }
    }
    g
}

fn find_cycle(g: &BTreeMap<String, BTreeSet<String>>) -> Option<Vec<String>> {
    fn visit(
        n: &str,
        g: &BTreeMap<String, BTreeSet<String>>,
        stack: &mut Vec<String>,
        done: &mut BTreeSet<String>,
    ) -> Option<Vec<String>> {
        if let Some(i) = stack.iter().position(|s| s == n) {
            let mut c = stack[i..].to_vec();
            c.push(n.to_string());
            return Some(c);
        }
        if done.contains(n) {
            return None;
        }
        stack.push(n.to_string());
        for d in g.get(n).into_iter().flatten() {
            if let Some(c) = visit(d, g, stack, done) {
                return Some(c);
            }
        }
        stack.pop();
        done.insert(n.to_string());
        None
    }
    let mut done = BTreeSet::new();
    for n in g.keys() {
        if let Some(c) = visit(n, g, &mut Vec::new(), &mut done) {
            return Some(c);
        }
    }
    None
}

#[test]
fn no_crate_has_an_import_cycle_between_its_modules() {
    for (krate, at_least) in [("engine/src", 6), ("hardware/src", 6), ("python/src", 2)] {
        let g = imports(&workspace().join(krate));
        assert!(g.len() >= at_least, "{krate}: found only {} modules", g.len());
        if let Some(c) = find_cycle(&g) {
            panic!("{krate}: import cycle {}", c.join(" -> "));
        }
    }
}

/// The engine's layers as its crate docs list them (`engine/src/lib.rs`, the table under
/// "# Layers"): one row per layer, the modules of a row in backticked links.
fn engine_layers() -> Vec<Vec<String>> {
    let lib = std::fs::read_to_string(workspace().join("engine/src/lib.rs")).unwrap();
    let table = lib
        .split("//! # Layers")
        .nth(1)
        .expect("engine/src/lib.rs has a # Layers section");
    table
        .lines()
        .skip(1)
        .take_while(|l| l.starts_with("//!"))
        .filter(|l| l.starts_with("//! | [`"))
        .map(|l| {
            let first = l.trim_start_matches("//! | ").split(" | ").next().unwrap_or("");
            first.split('`').skip(1).step_by(2).map(str::to_string).collect()
        })
        .collect()
}

#[test]
fn each_engine_layer_uses_only_the_layers_its_docs_list_before_it() {
    let layers = engine_layers();
    assert!(layers.len() >= 6, "{layers:?}");
    let row = |m: &str| layers.iter().position(|r| r.iter().any(|n| n == m));
    let g = imports(&workspace().join("engine/src"));
    for (m, deps) in &g {
        if m == "proptests" {
            continue;
        }
        let at = row(m).unwrap_or_else(|| panic!("engine/src/lib.rs's layer table misses `{m}`"));
        for d in deps {
            let dat = row(d).unwrap_or_else(|| panic!("`{m}` uses `{d}`, which the layer table misses"));
            assert!(
                dat <= at,
                "`{m}` (layer {at}) uses `{d}` (layer {dat}), listed after it"
            );
        }
    }
}

#[test]
fn the_import_scan_reads_grouped_imports() {
    let dir = std::env::temp_dir().join(format!("rats-house-rules-{}", std::process::id()));
    std::fs::create_dir_all(dir.join("b")).unwrap();
    std::fs::write(dir.join("a.rs"), "use crate::{b::{x, y}, c::Z};\n").unwrap();
    std::fs::write(dir.join("b/mod.rs"), "use crate::a::W;\n").unwrap();
    std::fs::write(dir.join("b/tests.rs"), "use crate::d;\n").unwrap();
    let g = imports(&dir);
    std::fs::remove_dir_all(&dir).ok();
    assert_eq!(g["a"], BTreeSet::from(["b".to_string(), "c".to_string()]));
    assert_eq!(g["b"], BTreeSet::from(["a".to_string()]), "a tests.rs file is skipped");
    assert!(find_cycle(&g).is_some());
}

#[test]
fn the_cycle_check_finds_a_cycle() {
    let mut g = BTreeMap::new();
    g.insert("a".to_string(), BTreeSet::from(["b".to_string()]));
    g.insert("b".to_string(), BTreeSet::from(["c".to_string()]));
    g.insert("c".to_string(), BTreeSet::from(["a".to_string()]));
    assert_eq!(find_cycle(&g).map(|c| c.len()), Some(4));
    g.insert("c".to_string(), BTreeSet::new());
    assert_eq!(find_cycle(&g), None);
}

#[test]
fn no_source_file_is_over_700_lines_outside_its_tests_and_main_is_thin() {
    let ws = workspace();
    let mut files = Vec::new();
    for d in ["engine/src", "hardware/src", "python/src", "src"] {
        rust_files(&ws.join(d), &mut files);
    }
    for f in &files {
        let n = before_tests(&std::fs::read_to_string(f).unwrap()).len();
        let is_test_file = f.file_name().is_some_and(|n| n == "tests.rs");
        assert!(is_test_file || n <= 700, "{}: {n} lines outside its tests", f.display());
    }
    let main = std::fs::read_to_string(ws.join("src/main.rs")).unwrap().lines().count();
    assert!(main <= 250, "src/main.rs has {main} lines");
}

#[test]
fn the_closed_loop_logic_is_written_once() {
    // The stall regrowth's seed stream and the rescan rule are the loop's; they appear in
    // exactly one non-test source file of the workspace.
    let ws = workspace();
    let mut files = Vec::new();
    for d in ["engine/src", "hardware/src", "src"] {
        rust_files(&ws.join(d), &mut files);
    }
    for needle in ["\"plan-retry\"", "since_scan >= cfg.rescan_every"] {
        let hits: Vec<_> = files
            .iter()
            .filter(|f| !f.ends_with("house_rules.rs") && code(f).contains(needle))
            .collect();
        assert_eq!(hits.len(), 1, "{needle}: {hits:?}");
        assert!(hits[0].starts_with(ws.join("engine/src/closed_loop")), "{:?}", hits[0]);
    }
}

/// The paths the README's layout table names: first-column backticked paths; the names
/// after the first are relative to the folder holding the first; `{a,b}` expands.
fn layout_paths(readme: &str) -> Vec<String> {
    let table = readme
        .split("### Layout")
        .nth(1)
        .and_then(|t| t.split("\n### ").next())
        .expect("the README has a ### Layout section");
    let mut out = Vec::new();
    for row in table.lines().filter(|l| l.starts_with("| `")) {
        let first = row.split(" | ").next().unwrap_or("");
        let names: Vec<&str> = first.split('`').skip(1).step_by(2).collect();
        let Some(head) = names.first() else { continue };
        // The folder that holds the first path (for a folder, its parent).
        let trimmed = head.trim_end_matches('/');
        let dir = trimmed.rfind('/').map(|i| &trimmed[..=i]).unwrap_or("").to_string();
        for (k, n) in names.iter().enumerate() {
            let path = if k == 0 { n.to_string() } else { format!("{dir}{n}") };
            match (path.find('{'), path.find('}')) {
                (Some(a), Some(b)) if a < b => {
                    for alt in path[a + 1..b].split(',') {
                        out.push(format!("{}{}{}", &path[..a], alt, &path[b + 1..]));
                    }
                }
                _ => out.push(path),
            }
        }
    }
    out
}

#[test]
fn the_readmes_layout_table_matches_the_tree() {
    let ws = workspace();
    let readme = std::fs::read_to_string(ws.join("README.md")).expect("README.md");
    let named = layout_paths(&readme);
    let layout = readme
        .split("### Layout")
        .nth(1)
        .and_then(|t| t.split("\n### ").next())
        .unwrap_or("");
    for p in &named {
        assert!(
            ws.join(p).exists(),
            "the README's layout table names {p}, which does not exist"
        );
    }
    // Every source folder is named, itself or through a file or folder inside it.
    let mut folders = vec![];
    for top in [
        "engine/src",
        "hardware/src",
        "src",
        "python",
        "shaders",
        "scenarios",
        "tests",
        "scripts",
        "docs",
    ] {
        folders.push(top.to_string());
        if let Ok(rd) = std::fs::read_dir(ws.join(top)) {
            for e in rd.flatten() {
                if e.path().is_dir() && top.ends_with("src") {
                    folders.push(format!("{top}/{}", e.file_name().to_string_lossy()));
                }
            }
        }
    }
    for f in folders {
        // Named itself, or through a path inside it, or (a crate's inner folder) by its
        // name in the table's description column.
        let covered = named
            .iter()
            .any(|p| p.trim_end_matches('/') == f || p.starts_with(&format!("{f}/")));
        let mentioned = layout.contains(&format!("`{}/`", f.rsplit('/').next().unwrap_or(&f)));
        assert!(covered || mentioned, "the README's layout table misses the folder {f}");
    }
}

#[test]
fn the_layout_check_catches_a_missing_path() {
    let fake =
        "### Layout\n\n| path | what |\n|---|---|\n| `engine/src/model/shot.rs`, `no_such.rs` | x |\n\n### Next\n";
    let named = layout_paths(fake);
    assert_eq!(named, ["engine/src/model/shot.rs", "engine/src/model/no_such.rs"]);
    assert!(!workspace().join(&named[1]).exists());
    let braces = layout_paths("### Layout\n| `src/{run,plan}_cmd.rs` | x |\n");
    assert_eq!(braces, ["src/run_cmd.rs", "src/plan_cmd.rs"]);
}
