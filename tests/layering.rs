//! The architecture's rule, checked on the sources: the building blocks (`src/nn/`) import no
//! learner family and nothing above them; a family (`src/algo/NAME/`) imports no other family,
//! neither the runner nor the run loop, and of `src/algo/` only its shared files; those shared
//! files import no family. So the families and the blocks import each other in no circle.
//! What is above the families sees them only through the seam. A family's settings modules
//! import only the blocks and `config::tables`, and the configuration, which gathers them,
//! names nothing else of a family: no circle there either.
//! (Test modules may reach further: they drive what they test.)

use std::path::{Path, PathBuf};

const FAMILIES: [&str; 3] = ["ppo", "q", "ddpg"];
const ABOVE_THE_FAMILIES: [&str; 6] = ["train", "report", "sweep", "cli", "bench", "python"];
const SHARED_ALGO_FILES: [&str; 4] = ["family", "replay_family", "rollout", "stats"];
/// A family's settings modules: its tables of `[train]`.
const SETTINGS_MODULES: [&str; 2] = ["settings", "vq_settings"];

fn sources(dir: &Path) -> Vec<PathBuf> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|entry| entry.unwrap().path())
        .filter(|path| path.extension().is_some_and(|ext| ext == "rs"))
        .collect();
    files.sort();
    assert!(!files.is_empty(), "no sources in {}", dir.display());
    files
}

/// The crate paths a file's non-test code names (`crate::a::b...`), as `a::b...` up to the
/// first character that cannot continue a path.
fn crate_paths(path: &Path) -> Vec<String> {
    let text = std::fs::read_to_string(path).unwrap();
    let code = text.split("#[cfg(test)]").next().unwrap_or("");
    code.match_indices("crate::")
        .map(|(at, _)| {
            let rest = &code[at + "crate::".len()..];
            let end =
                rest.find(|c: char| !(c.is_alphanumeric() || c == '_' || c == ':' || c == '{')).unwrap_or(rest.len());
            rest[..end].to_string()
        })
        .collect()
}

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("src")
}

#[test]
fn the_building_blocks_import_no_family_and_nothing_above_them() {
    for file in sources(&root().join("nn")) {
        for path in crate_paths(&file) {
            let top = path.split("::").next().unwrap();
            assert!(
                top != "algo" && !ABOVE_THE_FAMILIES.contains(&top),
                "{} names crate::{path}: src/nn/ holds the blocks every family builds on",
                file.display()
            );
        }
    }
}

#[test]
fn a_family_imports_no_other_family_and_not_the_run_loop() {
    for family in FAMILIES {
        for file in sources(&root().join("algo").join(family)) {
            let text = std::fs::read_to_string(&file).unwrap();
            let code = text.split("#[cfg(test)]").next().unwrap_or("");
            assert!(
                !code.contains("super::super::"),
                "{}: name what lies outside the family by its crate path",
                file.display()
            );
            for path in crate_paths(&file) {
                let parts: Vec<&str> = path.split("::").collect();
                assert!(
                    !ABOVE_THE_FAMILIES.contains(&parts[0]),
                    "{} names crate::{path}: a family sees the run loop only through its traits",
                    file.display()
                );
                if parts[0] == "algo" {
                    let next = parts.get(1).copied().unwrap_or("");
                    assert!(
                        next == family || SHARED_ALGO_FILES.iter().any(|shared| next.starts_with(shared)),
                        "{} names crate::{path}: a family imports algo's shared files ({}) and its own folder only",
                        file.display(),
                        SHARED_ALGO_FILES.join(", ")
                    );
                    let brace = next.starts_with('{');
                    assert!(!brace, "{} names crate::{path}: name algo's shared files one by one", file.display());
                }
            }
        }
    }
}

#[test]
fn the_shared_files_of_algo_import_no_family() {
    for name in SHARED_ALGO_FILES {
        let file = root().join("algo").join(format!("{name}.rs"));
        let text = std::fs::read_to_string(&file).unwrap();
        let code = text.split("#[cfg(test)]").next().unwrap_or("");
        for family in FAMILIES {
            for form in [format!("crate::algo::{family}::"), format!("super::{family}::")] {
                assert!(!code.contains(&form), "{} names {form}: the seam must not depend on a family", file.display());
            }
        }
        for path in crate_paths(&file) {
            let top = path.split("::").next().unwrap();
            assert!(!ABOVE_THE_FAMILIES.contains(&top), "{} names crate::{path}", file.display());
        }
    }
}

#[test]
fn what_is_above_the_families_sees_them_only_through_the_seam() {
    for dir in ABOVE_THE_FAMILIES {
        let path = root().join(dir);
        let files = if path.is_dir() { sources(&path) } else { vec![root().join(format!("{dir}.rs"))] };
        for file in files {
            for path in crate_paths(&file) {
                let parts: Vec<&str> = path.split("::").collect();
                let family = parts.get(1).is_some_and(|next| FAMILIES.contains(next));
                assert!(
                    !(parts[0] == "algo" && family),
                    "{} names crate::{path}: the run loop sees a family only through Actor and Family",
                    file.display()
                );
            }
        }
    }
}

#[test]
fn the_settings_of_a_family_and_the_configuration_make_no_circle() {
    for family in FAMILIES {
        for name in SETTINGS_MODULES {
            let file = root().join("algo").join(family).join(format!("{name}.rs"));
            if !file.exists() {
                continue;
            }
            for path in crate_paths(&file) {
                assert!(
                    path.starts_with("nn::") || path.starts_with("config::tables"),
                    "{} names crate::{path}: a family's settings import only the blocks and config::tables",
                    file.display()
                );
            }
        }
    }
    let mut gathered = 0;
    for file in sources(&root().join("config")) {
        for path in crate_paths(&file) {
            let parts: Vec<&str> = path.split("::").collect();
            if parts[0] != "algo" {
                continue;
            }
            let settings = parts.len() > 2 && FAMILIES.contains(&parts[1]) && SETTINGS_MODULES.contains(&parts[2]);
            assert!(
                settings,
                "{} names crate::{path}: the configuration gathers only the families' settings",
                file.display()
            );
            gathered += 1;
        }
    }
    assert!(gathered >= FAMILIES.len(), "the configuration gathers every family's settings");
}
