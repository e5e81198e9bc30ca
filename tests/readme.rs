//! The README against what a new user meets: it is short and carries no history (commit hashes,
//! dates), its quick start and its evaluation of the shipped 3vs1 checkpoint run as written and
//! print what it shows, and each `scripts/reproduce/` script names only settings that exist.

use std::path::{Path, PathBuf};
use std::process::Command;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn readme() -> String {
    std::fs::read_to_string(root().join("README.md")).unwrap()
}

/// The fenced blocks of the README's section `## title`, each as its lines.
fn blocks(title: &str) -> Vec<Vec<String>> {
    let text = readme();
    let start = text.find(&format!("\n## {title}\n")).unwrap_or_else(|| panic!("the README has no \"{title}\""));
    let section = &text[start + 1..];
    let section = &section[..section[3..].find("\n## ").map_or(section.len(), |end| end + 3)];
    section.split("```").skip(1).step_by(2).map(|block| block.lines().skip(1).map(String::from).collect()).collect()
}

/// The `cos-grf` command lines of a block, without their comments.
fn commands(block: &[String]) -> Vec<Vec<String>> {
    block
        .iter()
        .map(|line| line.split('#').next().unwrap().trim().to_string())
        .filter(|line| line.starts_with("cos-grf "))
        .map(|line| line.split_whitespace().skip(1).map(String::from).collect())
        .collect()
}

/// Runs `cos-grf ARGS` in `dir`; its stdout, or the failure with both streams.
fn run(args: &[String], dir: &Path) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_cos-grf")).args(args).current_dir(dir).output().unwrap();
    let (stdout, stderr) = (String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "cos-grf {} failed:\n{stdout}\n{stderr}", args.join(" "));
    stdout.into_owned()
}

/// What a line says before its first figure: the words a reader matches by eye.
fn words(line: &str) -> &str {
    line.split(|c: char| c.is_ascii_digit()).next().unwrap()
}

#[test]
fn the_readme_is_short_and_carries_no_history() {
    let text = readme();
    let lines = text.lines().count();
    assert!(lines <= 250, "the README has {lines} lines: the details belong in docs/");
    for word in text.split(|c: char| !c.is_ascii_alphanumeric()) {
        let hex = word.len() >= 7 && word.chars().all(|c| c.is_ascii_hexdigit());
        let mixed = word.chars().any(|c| c.is_ascii_digit()) && word.chars().any(|c| c.is_ascii_alphabetic());
        assert!(!(hex && mixed), "the README names a commit ({word}): history belongs in CHANGELOG.md");
    }
    let dated = text.lines().find(|line| {
        line.as_bytes()
            .windows(10)
            .any(|w| w.iter().enumerate().all(|(k, b)| if k == 4 || k == 7 { *b == b'-' } else { b.is_ascii_digit() }))
    });
    assert!(dated.is_none(), "the README carries a date: {dated:?}");
}

#[test]
fn the_quick_start_runs_as_written_and_prints_what_it_shows() {
    let blocks = blocks("Quick start");
    let [train, eval] = &commands(&blocks[0])[..] else { panic!("the quick start is a train and an eval") };
    let dir = std::env::temp_dir().join(format!("cos-grf-readme-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let trained = run(train, &dir);
    let evaluated = run(eval, &dir);
    let shown = &blocks[1];
    let last = |text: &str, start: &str| text.lines().rfind(|l| l.starts_with(start)).map(String::from);
    for line in shown {
        let start = words(line);
        let found = last(&trained, start).or_else(|| last(&evaluated, start));
        assert!(found.is_some(), "the quick start printed no line like {line:?}:\n{trained}\n{evaluated}");
    }
    // The run's last evaluation is what `eval` repeats from its checkpoint (the same episodes and
    // the same draws), as the README shows.
    let figures = |line: &str| line[line.find("return").unwrap()..].to_string();
    let final_line = last(&trained, "final evaluation").unwrap();
    assert_eq!(figures(&final_line), figures(evaluated.trim()), "{trained}\n{evaluated}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn the_shipped_3vs1_checkpoint_evaluates_as_the_readme_shows() {
    let blocks = blocks("CoS on GRF 3vs1");
    let eval = commands(&blocks[0]).into_iter().find(|c| c[0] == "eval").expect("an eval of the shipped checkpoint");
    let checkpoint = eval.iter().skip_while(|a| *a != "--checkpoint").nth(1).expect("--checkpoint DIR");
    assert!(root().join(checkpoint).join("checkpoints/latest.safetensors").is_file(), "{checkpoint} is not shipped");
    let printed = run(&eval, &root());
    let shown = blocks[1].first().expect("what it prints");
    // What was evaluated, and how, to the word; the figures as the machine's arithmetic gives them.
    let what = |line: &str| line.split("return").next().unwrap().trim().to_string();
    assert_eq!(what(printed.trim()), what(shown), "README: {shown}\nprinted: {printed}");
    assert!(printed.contains("win rate"), "{printed}");
}

#[test]
fn every_reproduce_script_names_only_settings_that_exist() {
    let dir = root().join("scripts/reproduce");
    let mut scripts: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "sh") && !p.ends_with("common.sh"))
        .collect();
    scripts.sort();
    let listed = readme();
    assert!(scripts.len() >= 6, "{scripts:?}");
    for script in scripts {
        let name = script.file_stem().unwrap().to_string_lossy().to_string();
        assert!(listed.contains(&format!("`{name}`")), "the README does not list scripts/reproduce/{name}.sh");
        let out = Command::new("bash")
            .arg(&script)
            .env("DRY_RUN", "1")
            .env("COS_GRF", env!("CARGO_BIN_EXE_cos-grf"))
            .output()
            .unwrap();
        let (stdout, stderr) = (String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
        assert!(out.status.success(), "{name}: {stdout}\n{stderr}");
        assert!(stdout.lines().any(|l| l.starts_with("ok report")), "{name} reports nothing: {stdout}");
    }
}

/// Every file below `dir` whose name is `name`.
fn files_named(dir: &Path, name: &str, found: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap().flatten() {
        let path = entry.path();
        if path.is_dir() {
            files_named(&path, name, found);
        } else if path.file_name().is_some_and(|n| n == name) {
            found.push(path);
        }
    }
}

#[test]
fn every_shipped_checkpoint_has_its_sha256_in_its_readme() {
    use sha2::{Digest, Sha256};
    let mut checkpoints = Vec::new();
    for kind in ["cn", "grf"] {
        files_named(&root().join("results").join(kind), "latest.safetensors", &mut checkpoints);
    }
    assert!(!checkpoints.is_empty(), "no shipped checkpoint: the README's evaluation needs one");
    for tensors in checkpoints {
        let run = tensors.parent().unwrap().parent().unwrap();
        let digest: String =
            Sha256::digest(std::fs::read(&tensors).unwrap()).iter().map(|b| format!("{b:02x}")).collect();
        let readme = std::fs::read_to_string(run.join("README.md"))
            .unwrap_or_else(|_| panic!("{}: a shipped checkpoint needs a README", run.display()));
        assert!(readme.contains(&digest), "{}: its README does not give the SHA-256 {digest}", run.display());
    }
}

#[test]
fn every_result_links_to_a_folder_whose_readme_has_its_commands() {
    let page = std::fs::read_to_string(root().join("docs/results.md")).unwrap();
    let mut linked = 0;
    for link in page.split("](../results/").skip(1) {
        let target = link.split([')', '#']).next().unwrap();
        let path = root().join("results").join(target);
        let readme = if path.is_dir() { path.join("README.md") } else { path.clone() };
        let text = std::fs::read_to_string(&readme)
            .unwrap_or_else(|_| panic!("docs/results.md links to results/{target}, which has no README"));
        assert!(
            text.contains("cos-grf ") || text.contains("scripts/"),
            "results/{target}: its README gives no command"
        );
        linked += 1;
    }
    assert!(linked >= 20, "docs/results.md links to {linked} folders");
    // The commands there run from a checkout anywhere: no path of the machine they were made on.
    let mut readmes = Vec::new();
    for kind in ["cn", "grf"] {
        files_named(&root().join("results").join(kind), "README.md", &mut readmes);
    }
    for readme in readmes {
        let text = std::fs::read_to_string(&readme).unwrap();
        for local in ["/work/", "/tmp/", "/root/", "/home/"] {
            assert!(!text.contains(local), "{}: names {local}, a path of one machine", readme.display());
        }
    }
}
