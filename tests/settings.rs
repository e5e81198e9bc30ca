//! The nested training settings against what the project has written before and what it tells
//! its users: every committed run folder (the flat form) still loads with each value in its new
//! place, and `docs/settings.md` with `docs/families.md` list every table's keys and every
//! variant's tables as the code has them.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use clap::ValueEnum;
use cos_grf::config::{TrainConfig, Variant};
use cos_grf::train::RunConfig;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn run_folders(dir: &Path, found: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap().flatten() {
        let path = entry.path();
        if path.is_dir() {
            run_folders(&path, found);
        } else if path.file_name().is_some_and(|n| n == "config.toml") {
            found.push(dir.to_path_buf());
        }
    }
}

#[test]
fn every_committed_run_folder_loads_with_its_values_in_their_new_places() {
    let mut folders = Vec::new();
    run_folders(&root().join("results"), &mut folders);
    assert!(!folders.is_empty(), "no committed run folders under results/");
    let mut flat_keys = 0;
    for dir in &folders {
        let run = RunConfig::read(dir).unwrap_or_else(|e| panic!("{}: {e:#}", dir.display()));
        let text = std::fs::read_to_string(dir.join("config.toml")).unwrap();
        let written: toml::Table = toml::from_str(&text).unwrap();
        let Some(toml::Value::Table(train)) = written.get("train") else { panic!("{}: no [train]", dir.display()) };
        for (key, value) in train.iter().filter(|(_, v)| !v.is_table()) {
            let paths = TrainConfig::paths(key);
            flat_keys += usize::from(paths[0].contains('.'));
            for path in paths {
                let now = run.train.value_at(&path).unwrap();
                assert_eq!(now.as_ref(), Some(value), "{}: {key} -> {path}", dir.display());
            }
        }
        assert!(run.train.validate().is_ok(), "{}", dir.display());
    }
    assert!(flat_keys > 0, "none of the committed folders is in the flat form: the reader is untested");
}

/// The page's `### ` sections, by the table their heading names, with the keys they list.
fn documented_tables(page: &str) -> BTreeMap<String, Vec<String>> {
    let mut tables = BTreeMap::new();
    let mut current: Option<String> = None;
    for line in page.lines() {
        if let Some(head) = line.strip_prefix("### ") {
            // A table's heading names it first, `[train...]`; other headings end the table.
            current = head.split('`').nth(1).filter(|name| name.starts_with("[train")).map(|name| {
                name.trim_matches(['[', ']']).trim_start_matches("train").trim_start_matches('.').to_string()
            });
            if let Some(name) = &current {
                tables.insert(name.clone(), Vec::new());
            }
        } else if line.starts_with("## ") {
            current = None;
        } else if let Some(name) = &current {
            // The key lists are lines of backticked names only.
            let names: Vec<&str> = line.split('`').skip(1).step_by(2).collect();
            let rest: String = line.split('`').step_by(2).collect();
            if !names.is_empty() && rest.chars().all(|c| c == ',' || c.is_whitespace()) {
                tables.get_mut(name).unwrap().extend(names.iter().map(|n| n.to_string()));
            }
        }
    }
    tables
}

#[test]
fn the_settings_page_lists_every_key_and_every_variants_tables() {
    let read = |name: &str| std::fs::read_to_string(root().join("docs").join(name)).unwrap();
    let page = read("settings.md") + "\n" + &read("families.md");
    let mut code: BTreeMap<String, Vec<String>> = BTreeMap::new();
    for key in TrainConfig::default().keys().unwrap() {
        let (table, name) = key.split_once('.').unwrap_or(("", &key));
        code.entry(table.to_string()).or_default().push(name.to_string());
    }
    let mut documented = documented_tables(&page);
    for keys in code.values_mut().chain(documented.values_mut()) {
        keys.sort();
    }
    assert_eq!(documented, code, "the tables and keys of docs/settings.md and docs/families.md against TrainConfig's");
    for variant in Variant::value_variants() {
        let line = page
            .lines()
            .find(|l| l.starts_with(&format!("- `{}`:", variant.name())))
            .unwrap_or_else(|| panic!("docs/families.md names no tables for {}", variant.name()));
        // The tables are the names before any parenthesis.
        let names = line.split_once(':').unwrap().1.split('(').next().unwrap();
        let listed: Vec<&str> = names.split('`').skip(1).step_by(2).collect();
        let want: Vec<&str> = variant.tables().iter().map(|(t, _)| *t).collect();
        assert_eq!(listed, want, "docs/families.md's line for {}", variant.name());
    }
}
