//! The module layering of docs/ARCHITECTURE.md holds: every `crate::…` path in `src/` points to
//! the same or a lower layer, no two modules of one layer import each other, and no module
//! imports one that the "never" table forbids it. The tables are read from the document itself,
//! so the document and the check cannot drift apart.
//!
//! Test code (`#[cfg(test)]` items and the files of `#[cfg(test)] mod x;`) is exempt: a test of a
//! loss may build a model. Comments, strings and `$crate::` in macros are not imports.
//!
//! Hand-written rather than a parser crate (syn): the check needs only paths that start with
//! `crate::`, and a few dozen lines of lexing keep the test free of new dependencies.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// The layer table and the "never" table of the architecture document.
#[derive(Debug, Default)]
struct Rules {
    /// Module → (layer number, layer name).
    layer: BTreeMap<String, (u32, String)>,
    /// Module → modules it must never import.
    never: BTreeMap<String, BTreeSet<String>>,
}

/// Cells of a Markdown table row, trimmed.
fn cells(line: &str) -> Vec<String> {
    line.trim().trim_matches('|').split('|').map(|c| c.trim().to_string()).collect()
}

/// The names in backticks of a table cell.
fn ticked(cell: &str) -> Vec<String> {
    cell.split('`').skip(1).step_by(2).map(str::to_string).collect()
}

/// Reads the tables whose headers are `| layer | modules | … |` and `| module | never imports | … |`.
fn parse_rules(doc: &str) -> Rules {
    let mut rules = Rules::default();
    let mut table = "";
    for line in doc.lines() {
        if !line.trim_start().starts_with('|') {
            table = "";
            continue;
        }
        let row = cells(line);
        let head: Vec<String> = row.iter().map(|c| c.to_lowercase()).collect();
        if head.len() >= 2 && head[0] == "layer" && head[1] == "modules" {
            table = "layers";
        } else if head.len() >= 2 && head[0] == "module" && head[1] == "never imports" {
            table = "never";
        } else if row.iter().all(|c| c.chars().all(|ch| ch == '-' || ch == ':')) {
            // the separator row
        } else if table == "layers" {
            let number: String = row[0].chars().take_while(|c| c.is_ascii_digit()).collect();
            let n: u32 = number.parse().unwrap_or_else(|_| panic!("docs/ARCHITECTURE.md: layer row without a number: {line}"));
            let name = row[0][number.len()..].trim().to_string();
            for m in ticked(&row[1]) {
                assert!(rules.layer.insert(m.clone(), (n, name.clone())).is_none(), "docs/ARCHITECTURE.md: `{m}` is in two layers");
            }
        } else if table == "never" {
            for m in ticked(&row[0]) {
                rules.never.entry(m).or_default().extend(ticked(&row[1]));
            }
        }
    }
    assert!(!rules.layer.is_empty(), "docs/ARCHITECTURE.md has no `| layer | modules |` table");
    rules
}

/// `text` with comments, string and char literals replaced by spaces (newlines kept, so byte
/// offsets and line numbers stay those of the file).
fn blank_non_code(text: &str) -> String {
    let b = text.as_bytes();
    let mut out = b.to_vec();
    let blank = |out: &mut Vec<u8>, from: usize, to: usize| {
        for c in &mut out[from..to.min(b.len())] {
            if *c != b'\n' {
                *c = b' ';
            }
        }
    };
    let ident = |i: usize| i > 0 && (b[i - 1].is_ascii_alphanumeric() || b[i - 1] == b'_');
    let mut i = 0;
    while i < b.len() {
        let start = i;
        if b[i..].starts_with(b"//") {
            while i < b.len() && b[i] != b'\n' {
                i += 1;
            }
        } else if b[i..].starts_with(b"/*") {
            let mut depth = 0;
            while i < b.len() {
                if b[i..].starts_with(b"/*") {
                    depth += 1;
                    i += 2;
                } else if b[i..].starts_with(b"*/") {
                    depth -= 1;
                    i += 2;
                    if depth == 0 {
                        break;
                    }
                } else {
                    i += 1;
                }
            }
        } else if b[i] == b'r' && !ident(i) && matches!(b.get(i + 1), Some(b'"' | b'#')) {
            // raw string r"…", r#"…"#
            let hashes = b[i + 1..].iter().take_while(|&&c| c == b'#').count();
            if b.get(i + 1 + hashes) != Some(&b'"') {
                i += 1;
                continue;
            }
            let close: Vec<u8> = std::iter::once(b'"').chain(std::iter::repeat_n(b'#', hashes)).collect();
            i += 2 + hashes;
            while i < b.len() && !b[i..].starts_with(&close) {
                i += 1;
            }
            i += close.len();
        } else if b[i] == b'"' {
            i += 1;
            while i < b.len() && b[i] != b'"' {
                i += if b[i] == b'\\' { 2 } else { 1 };
            }
            i += 1;
        } else if b[i] == b'\'' {
            // a char literal ('x', '\n', '\u{..}'), not a lifetime ('a)
            let len = if b.get(i + 1) == Some(&b'\\') { b[i + 2..].iter().position(|&c| c == b'\'').map(|p| p + 3) } else { text[i + 1..].chars().next().map(|c| c.len_utf8() + 1) };
            match len {
                Some(n) if b.get(i + n) == Some(&b'\'') => i += n + 1,
                _ => {
                    i += 1;
                    continue;
                }
            }
        } else {
            i += 1;
            continue;
        }
        blank(&mut out, start, i);
    }
    String::from_utf8(out).expect("only whole characters are blanked")
}

/// Blanks every `#[cfg(test)]` item of `code` (already free of comments and strings); returns
/// the names of the `#[cfg(test)] mod name;` files it declares.
fn blank_test_items(code: &mut String) -> Vec<String> {
    let mut files = Vec::new();
    while let Some(at) = code.find("#[cfg(test)]") {
        let b = code.as_bytes();
        let mut i = at + "#[cfg(test)]".len();
        let mut depth = 0;
        // The item ends at its `;` (a `use`, a `mod x;`) or with its braced body.
        while i < b.len() {
            match b[i] {
                b'{' => depth += 1,
                b'}' => {
                    depth -= 1;
                    if depth == 0 {
                        i += 1;
                        break;
                    }
                }
                b';' if depth == 0 => {
                    i += 1;
                    break;
                }
                _ => {}
            }
            i += 1;
        }
        let item = code[at..i].to_string();
        let words: Vec<&str> = item.split(|c: char| !(c.is_alphanumeric() || c == '_')).filter(|w| !w.is_empty()).collect();
        if item.trim_end().ends_with(';') {
            if let Some(p) = words.iter().position(|w| *w == "mod") {
                files.push(words[p + 1].to_string());
            }
        }
        let blanked: String = item.chars().map(|c| if c == '\n' { '\n' } else { ' ' }).collect();
        code.replace_range(at..i, &blanked);
    }
    files
}

/// Top-level modules `crate::x…` of `code` with the line of each: `crate::a::b` gives `a`,
/// `crate::{a::b, c}` gives `a` and `c`.
fn crate_paths(code: &str) -> Vec<(usize, String)> {
    let b = code.as_bytes();
    let line_of = |at: usize| code[..at].matches('\n').count() + 1;
    let word_at = |at: usize| code[at..].chars().take_while(|c| c.is_alphanumeric() || *c == '_').collect::<String>();
    let mut found = Vec::new();
    for (at, _) in code.match_indices("crate::") {
        if at > 0 && (b[at - 1].is_ascii_alphanumeric() || b[at - 1] == b'_' || b[at - 1] == b'$' || b[at - 1] == b':') {
            continue;
        }
        let mut i = at + "crate::".len();
        while b.get(i).is_some_and(|c| c.is_ascii_whitespace()) {
            i += 1;
        }
        if b.get(i) != Some(&b'{') {
            found.push((line_of(at), word_at(i)));
            continue;
        }
        // A group: the first segment of each top-level entry.
        let (mut depth, mut expect) = (0, true);
        while i < b.len() {
            match b[i] {
                b'{' => {
                    depth += 1;
                    expect = depth == 1;
                }
                b'}' => {
                    depth -= 1;
                    if depth == 0 {
                        break;
                    }
                }
                b',' if depth == 1 => expect = true,
                c if expect && (c.is_ascii_alphabetic() || c == b'_') => {
                    found.push((line_of(i), word_at(i)));
                    expect = false;
                }
                _ => {}
            }
            i += 1;
        }
    }
    found
}

/// The top-level module a source file belongs to (`None` for the crate root files).
fn module_of(src: &Path, file: &Path) -> Option<String> {
    let rel = file.strip_prefix(src).ok()?;
    let first = rel.components().next()?.as_os_str().to_str()?.to_string();
    match first.strip_suffix(".rs") {
        Some("lib" | "main") => None,
        Some(stem) => Some(stem.to_string()),
        None => Some(first),
    }
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            rust_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
    out.sort();
}

/// Checks `files` (path → text) under `src` against `rules`; one message per violation.
fn violations(src: &Path, files: &BTreeMap<PathBuf, String>, rules: &Rules) -> Vec<String> {
    let mut bad = Vec::new();
    let mut code: BTreeMap<&PathBuf, String> = files.iter().map(|(p, t)| (p, blank_non_code(t))).collect();
    let mut test_files = BTreeSet::new();
    for (path, text) in code.iter_mut() {
        let dir = if path.file_name().is_some_and(|n| n == "mod.rs" || n == "lib.rs") { path.parent().unwrap().to_path_buf() } else { path.with_extension("") };
        for name in blank_test_items(text) {
            test_files.insert(dir.join(format!("{name}.rs")));
            test_files.insert(dir.join(name).join("mod.rs"));
        }
    }
    let mut modules = BTreeSet::new();
    let mut edges: BTreeMap<(String, String), String> = BTreeMap::new();
    for (path, text) in &code {
        let Some(from) = module_of(src, path) else { continue };
        if test_files.contains(*path) {
            continue;
        }
        modules.insert(from.clone());
        let Some((from_layer, from_name)) = rules.layer.get(&from) else {
            bad.push(format!("{}: module `{from}` is in no layer of docs/ARCHITECTURE.md", path.display()));
            continue;
        };
        let rel = path.strip_prefix(src.parent().unwrap()).unwrap_or(path);
        for (line, to) in crate_paths(text) {
            let Some((to_layer, to_name)) = rules.layer.get(&to) else { continue };
            if to == from {
                continue;
            }
            let source_line = files[*path].lines().nth(line - 1).unwrap_or("").trim();
            let at = format!("{}:{line}: `{source_line}`", rel.display());
            if to_layer > from_layer {
                bad.push(format!("{at}: `{from}` (layer {from_layer}, {from_name}) imports `{to}` (layer {to_layer}, {to_name}), a higher layer"));
            } else if rules.never.get(&from).is_some_and(|n| n.contains(&to)) {
                bad.push(format!("{at}: `{from}` must never import `{to}` (docs/ARCHITECTURE.md, \"never\" table)"));
            } else if to_layer == from_layer {
                edges.entry((from.clone(), to.clone())).or_insert(at);
            }
        }
    }
    for ((a, b), at) in &edges {
        if a < b {
            if let Some(back) = edges.get(&(b.clone(), a.clone())) {
                bad.push(format!("`{a}` and `{b}` (layer {}) import each other: {at}; {back}", rules.layer[a].0));
            }
        }
    }
    for m in rules.layer.keys() {
        if !modules.contains(m) {
            bad.push(format!("docs/ARCHITECTURE.md names module `{m}`, which src/ does not have"));
        }
    }
    bad
}

#[test]
fn imports_follow_the_layer_order_of_the_architecture_document() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let doc = std::fs::read_to_string(root.join("docs/ARCHITECTURE.md")).expect("docs/ARCHITECTURE.md");
    let rules = parse_rules(&doc);
    let src = root.join("src");
    let mut paths = Vec::new();
    rust_files(&src, &mut paths);
    let files: BTreeMap<PathBuf, String> = paths.into_iter().map(|p| (p.clone(), std::fs::read_to_string(&p).unwrap())).collect();
    let bad = violations(&src, &files, &rules);
    assert!(bad.is_empty(), "{} import(s) against docs/ARCHITECTURE.md:\n{}", bad.len(), bad.join("\n"));
}

/// The checker itself, on made-up files: it must see upward imports in every spelling, and
/// nothing in comments, strings or test code.
#[test]
fn the_checker_finds_upward_imports_and_ignores_comments_strings_and_tests() {
    let rules = parse_rules(
        "| layer | modules |\n|---|---|\n| 0 base | `io` |\n| 1 nets | `model`, `loss` |\n| 2 top | `cli` |\n\n| module | never imports | why |\n|---|---|---|\n| `model` | `io` | test |\n",
    );
    let src = Path::new("/x/src");
    let file = |rel: &str, text: &str| (src.join(rel), text.to_string());
    let files: BTreeMap<PathBuf, String> = [
        file("model/mod.rs", "use crate::cli::x;\n#[cfg(test)]\nmod tests;\nfn f() { crate::{ loss::a, cli::b }; }\n"),
        file("model/tests.rs", "use crate::cli::y;\n"),
        file("loss/mod.rs", "// use crate::cli::z;\nconst S: &str = \"crate::cli\";\nuse crate::model::M;\nuse crate::io::R;\n#[cfg(test)]\nmod t { use crate::cli::w; fn g() { let c = '{'; } }\nlet x = $crate::cli::q;\n"),
        file("io/mod.rs", ""),
        file("cli/mod.rs", "use crate::model::{a, b};\n"),
    ]
    .into();
    let bad = violations(src, &files, &rules);
    let has = |needle: &str| bad.iter().any(|b| b.contains(needle));
    assert!(has("model/mod.rs:1: `use crate::cli::x;`: `model` (layer 1, nets) imports `cli` (layer 2, top), a higher layer"), "{bad:#?}");
    assert!(bad.iter().filter(|b| b.starts_with("src/model/mod.rs:4")).count() == 1, "the group's `cli`: {bad:#?}");
    assert!(has("`loss` and `model` (layer 1) import each other"), "{bad:#?}");
    assert!(bad.iter().all(|b| !b.contains("tests.rs") && !b.contains("loss/mod.rs:1") && !b.contains("loss/mod.rs:2") && !b.contains("loss/mod.rs:6") && !b.contains("loss/mod.rs:7")), "{bad:#?}");
    assert_eq!(bad.len(), 3, "{bad:#?}");

    let never: BTreeMap<PathBuf, String> = [file("model/mod.rs", "use crate::io::x;\n"), file("io/a.rs", ""), file("cli/a.rs", ""), file("loss/a.rs", "")].into();
    let bad = violations(src, &never, &rules);
    assert!(bad.len() == 1 && bad[0].contains("`model` must never import `io`"), "{bad:#?}");
}
