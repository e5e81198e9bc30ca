//! `docs/outputs.md` and `docs/families.md` against what runs write: every variant's `train.csv`
//! holds the run loop's columns first and last (`docs/outputs.md`) and its family's between
//! them, each documented in its family's section of `docs/families.md` and in the page's order,
//! and every column the pages document is written by some variant of its family.

use std::path::PathBuf;
use std::process::Command;

/// A page's sections (by their `## ` headings) and, in each, the columns its list items name
/// before their colon; with `columns`, only the items under the `### ` heading that starts so
/// (a family's section lists its settings too).
fn documented(name: &str, columns: Option<&str>) -> Vec<(String, Vec<String>)> {
    let page = std::fs::read_to_string(format!("{}/docs/{name}", env!("CARGO_MANIFEST_DIR"))).unwrap();
    let mut sections: Vec<(String, Vec<String>)> = Vec::new();
    let mut item = String::new();
    let mut listing = columns.is_none();
    let flush = |item: &mut String, sections: &mut Vec<(String, Vec<String>)>| {
        if let (Some(head), Some(section)) = (item.split(':').next(), sections.last_mut()) {
            section.1.extend(head.split('`').skip(1).step_by(2).map(String::from));
        }
        item.clear();
    };
    for line in page.lines() {
        if let Some(title) = line.strip_prefix("## ") {
            flush(&mut item, &mut sections);
            sections.push((title.to_string(), Vec::new()));
            listing = columns.is_none();
        } else if let (Some(title), Some(want)) = (line.strip_prefix("### "), columns) {
            flush(&mut item, &mut sections);
            listing = title.starts_with(want);
        } else if !listing {
            continue;
        } else if let Some(rest) = line.strip_prefix("- ") {
            flush(&mut item, &mut sections);
            item = rest.to_string();
        } else if line.starts_with("  ") && !item.is_empty() {
            item.push(' ');
            item.push_str(line.trim());
        } else {
            flush(&mut item, &mut sections);
        }
    }
    flush(&mut item, &mut sections);
    sections
}

fn section(sections: &[(String, Vec<String>)], starts: &str) -> Vec<String> {
    sections
        .iter()
        .find(|(title, _)| title.starts_with(starts))
        .unwrap_or_else(|| panic!("no section {starts}"))
        .1
        .clone()
}

fn header_of(scenario: &str, variant: &str) -> Vec<String> {
    let dir = std::env::temp_dir().join(format!("cos-grf-outputs-{variant}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let out = Command::new(env!("CARGO_BIN_EXE_cos-grf"))
        .args(["train", scenario, "--variant", variant, "--steps", "1600", "--eval-episodes", "2", "--quiet"])
        .arg("--run-dir")
        .arg(&dir)
        .output()
        .unwrap();
    assert!(out.status.success(), "{variant}: {}", String::from_utf8_lossy(&out.stderr));
    let path: PathBuf = dir.join("train.csv");
    let header = csv::Reader::from_path(&path).unwrap().headers().unwrap().iter().map(String::from).collect();
    std::fs::remove_dir_all(&dir).unwrap();
    header
}

#[test]
fn every_variants_train_csv_is_the_documented_columns_of_its_family() {
    let sections = documented("outputs.md", None);
    let (first, last) =
        (section(&sections, "The run loop's columns, first"), section(&sections, "The run loop's columns, last"));
    let family_sections = documented("families.md", Some("Its columns"));
    assert!(first.contains(&"step".to_string()) && last.contains(&"wall_s".to_string()), "{first:?} {last:?}");
    let families = [
        ("The PPO family", "dcn-2", vec!["cos", "mappo", "cos-no-gcp", "cos-no-ggp"]),
        ("The value-based family", "dcn-2", vec!["vdn", "qmix", "roma", "rode"]),
        ("The deterministic actor-critic family", "ccn-2", vec!["maddpg", "matd3"]),
    ];
    for (title, scenario, variants) in families {
        let documented = section(&family_sections, title);
        let mut written: Vec<String> = Vec::new();
        for variant in variants {
            let header = header_of(scenario, variant);
            assert_eq!(header[..first.len()], first[..], "{variant}: the run loop's first columns");
            assert_eq!(header[header.len() - last.len()..], last[..], "{variant}: the run loop's last columns");
            let own = &header[first.len()..header.len() - last.len()];
            assert!(!own.is_empty(), "{variant} writes columns of its own");
            let at: Vec<usize> = own
                .iter()
                .map(|c| {
                    documented
                        .iter()
                        .position(|d| d == c)
                        .unwrap_or_else(|| panic!("{variant}: {c} is not in \"{title}\""))
                })
                .collect();
            assert!(at.windows(2).all(|w| w[0] < w[1]), "{variant}: its columns in the page's order: {own:?}");
            written.extend(own.iter().cloned());
        }
        for column in &documented {
            assert!(written.contains(column), "\"{title}\" documents {column}, which none of its variants writes");
        }
    }
}
