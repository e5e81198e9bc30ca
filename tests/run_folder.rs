//! What a run folder promises, tested by breaking runs where they are most fragile: a crash in
//! the middle of a checkpoint save or before the first one, a second writer on a live folder, a
//! resume with nothing left to do, a checkpoint that cannot be written.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

fn cos_grf(args: &[&str], fault: Option<&str>) -> Output {
    let mut command = Command::new(env!("CARGO_BIN_EXE_cos-grf"));
    command.args(args);
    if let Some(fault) = fault {
        command.env("COS_GRF_FAULT_AT", fault);
    }
    command.output().expect("the binary runs")
}

fn text(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes).into_owned()
}

fn fresh_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("cos-grf-run-folder-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

/// `train dcn-2` (MAPPO, 1600 steps an update) of `updates` updates into `dir`, a checkpoint
/// after every update.
fn train_args(dir: &Path, updates: u64) -> Vec<String> {
    ["train", "dcn-2", "--variant", "mappo", "--quiet", "--eval-episodes", "4", "--set", "checkpoint_interval=1"]
        .iter()
        .map(|s| s.to_string())
        .chain(["--steps".into(), (1600 * updates).to_string(), "--run-dir".into(), dir.display().to_string()])
        .collect()
}

fn run_train(dir: &Path, updates: u64, fault: Option<&str>) -> Output {
    let args = train_args(dir, updates);
    cos_grf(&args.iter().map(String::as_str).collect::<Vec<_>>(), fault)
}

/// The `update` column of train.csv.
fn updates_in(dir: &Path) -> Vec<u64> {
    common::csv_rows(&dir.join("train.csv")).iter().map(|r| r[1].parse().unwrap()).collect()
}

/// No temporary file of a save is left in the folder.
fn no_temporaries(dir: &Path) {
    for entry in std::fs::read_dir(dir.join("checkpoints")).unwrap() {
        let name = entry.unwrap().file_name().to_string_lossy().into_owned();
        assert!(!name.starts_with('.'), "a temporary is left: {name}");
    }
}

/// A crash at either moment of a save leaves one whole pair: the resumed run goes on from the
/// checkpoint before the cut save, and every update is in train.csv once.
#[test]
fn a_save_cut_short_resumes_from_the_previous_whole_checkpoint() {
    for point in ["checkpoint-between-halves@3", "checkpoint-before-description@3"] {
        let dir = fresh_dir(point.split('@').next().unwrap());
        let crashed = run_train(&dir, 4, Some(point));
        assert!(!crashed.status.success(), "{point}: the run was to abort at its third save");
        assert!(text(&crashed.stderr).contains("aborting here (fault injection)"), "{}", text(&crashed.stderr));
        let resumed = cos_grf(&["train", "--resume", dir.to_str().unwrap(), "--quiet"], None);
        let said = text(&resumed.stderr);
        assert!(resumed.status.success(), "{point}: {said}");
        assert!(
            said.contains("is not whole") && said.contains("using the previous one, at step 3200"),
            "{point}: {said}"
        );
        assert_eq!(updates_in(&dir), vec![1, 2, 3, 4], "{point}: one row per update");
        let meta = cos_grf::train::checkpoint::load_meta(&dir).unwrap();
        assert!(meta.finished && meta.step == 6400 && meta.segments == 2, "{point}: {meta:?}");
        no_temporaries(&dir);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}

/// Killed before its first checkpoint, a run leaves config.toml and no checkpoint: `--resume`
/// (and a sweep) start it over rather than refusing it.
#[test]
fn a_run_killed_before_its_first_checkpoint_starts_over_on_resume() {
    let dir = fresh_dir("first");
    let crashed = run_train(&dir, 2, Some("checkpoint-before-swap"));
    assert!(!crashed.status.success());
    assert!(dir.join("config.toml").exists() && !dir.join("checkpoints/latest.toml").exists());
    let again = run_train(&dir, 2, None);
    assert!(text(&again.stderr).contains("already exists: continue it with --resume"), "{}", text(&again.stderr));
    let resumed = cos_grf(&["train", "--resume", dir.to_str().unwrap(), "--quiet"], None);
    let said = text(&resumed.stderr);
    assert!(resumed.status.success(), "{said}");
    assert!(said.contains("has no checkpoint yet") && said.contains("starting it again from step 0"), "{said}");
    assert_eq!(updates_in(&dir), vec![1, 2]);
    std::fs::remove_dir_all(&dir).unwrap();
}

/// While a run writes its folder, a second `train --resume`, a fresh `train` and a sweep over it
/// are refused with the writer's pid, and the first run's rows are its own.
#[test]
fn a_second_writer_on_a_live_folder_is_refused() {
    let root = fresh_dir("second");
    let dir = root.join("dcn-2/mappo/seed0");
    // Long enough to be alive while the others try (dcn-2 updates take well under a second).
    let args = train_args(&dir, 400);
    let mut first = Command::new(env!("CARGO_BIN_EXE_cos-grf"))
        .args(&args)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let started = Instant::now();
    while common::csv_rows(&dir.join("train.csv")).len() < 2 {
        assert!(started.elapsed() < Duration::from_secs(120), "the first run wrote no rows");
        std::thread::sleep(Duration::from_millis(50));
    }
    let pid = format!("in use by pid {}", first.id());
    let second = cos_grf(&["train", "--resume", dir.to_str().unwrap(), "--quiet"], None);
    assert!(!second.status.success() && text(&second.stderr).contains(&pid), "{}", text(&second.stderr));
    let fresh = run_train(&dir, 2, None);
    assert!(!fresh.status.success() && text(&fresh.stderr).contains(&pid), "{}", text(&fresh.stderr));
    let sweep = cos_grf(
        &[
            "sweep",
            "dcn-2",
            "--variants",
            "mappo",
            "--seeds",
            "0",
            "--steps",
            "640000",
            "--out",
            root.to_str().unwrap(),
        ],
        None,
    );
    assert!(!sweep.status.success() && text(&sweep.stderr).contains(&pid), "{}", text(&sweep.stderr));
    assert!(dir.join("config.toml").exists(), "the sweep left the live folder alone");
    // SAFETY: ending the child this test started.
    unsafe { libc::kill(first.id() as i32, libc::SIGTERM) };
    assert_eq!(first.wait().unwrap().code(), Some(143));
    let updates = updates_in(&dir);
    assert_eq!(updates, (1..=updates.len() as u64).collect::<Vec<_>>(), "only the first run's rows, in order");
    std::fs::remove_dir_all(&root).unwrap();
}

/// `--resume --steps S` with S at or below what the run has done says so, changes nothing, and
/// marks the run finished (a sweep then skips it instead of resuming it for ever).
#[test]
fn a_resume_with_nothing_left_says_so_and_marks_the_run_finished() {
    let dir = fresh_dir("done");
    let out = run_train(&dir, 2, Some("checkpoint-before-description@2"));
    assert!(!out.status.success(), "stopped after its first checkpoint");
    let config = std::fs::read_to_string(dir.join("config.toml")).unwrap();
    let again = cos_grf(&["train", "--resume", dir.to_str().unwrap(), "--steps", "1600"], None);
    let said = text(&again.stderr);
    assert!(again.status.success(), "{said}");
    assert!(said.contains("has trained 1600 steps, at or past its total of 1600: nothing to do"), "{said}");
    assert_eq!(std::fs::read_to_string(dir.join("config.toml")).unwrap(), config, "config.toml unchanged");
    assert!(cos_grf::train::checkpoint::load_meta(&dir).unwrap().finished);
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A checkpoint that cannot be written fails naming the file, leaves no temporary, and the one
/// before stays loadable.
#[test]
fn a_checkpoint_that_cannot_be_written_names_the_file_and_keeps_the_old_one() {
    let dir = fresh_dir("unwritable");
    assert!(run_train(&dir, 1, None).status.success());
    // Where the save would keep the current pair, a folder that cannot be replaced (root ignores
    // permissions, so a read-only folder would not stop this test's writes).
    std::fs::create_dir_all(dir.join("checkpoints/previous.toml/in-the-way")).unwrap();
    let out = cos_grf(&["train", "--resume", dir.to_str().unwrap(), "--steps", "3200", "--quiet"], None);
    let said = text(&out.stderr);
    assert!(!out.status.success());
    assert!(said.contains("previous.toml"), "the error names the file: {said}");
    let meta = cos_grf::train::checkpoint::load_meta(&dir).unwrap();
    assert_eq!((meta.step, meta.update), (1600, 1), "the first checkpoint is still whole");
    no_temporaries(&dir);
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A run folder's names come from its files: one crafted to climb out of `--out` is refused,
/// and the report writes nothing outside `--out`.
#[test]
fn names_from_a_run_folder_never_lead_outside_the_report_folder() {
    let root = fresh_dir("names");
    let dir = root.join("runs/dcn-2/mappo/seed0");
    assert!(run_train(&dir, 1, None).status.success());
    let config = dir.join("config.toml");
    let written = std::fs::read_to_string(&config).unwrap();
    std::fs::write(&config, written.replace("scenario_name = \"dcn-2\"", "scenario_name = \"../../escaped\"")).unwrap();
    let out = root.join("report");
    let report = cos_grf(&["report", root.join("runs").to_str().unwrap(), "--out", out.to_str().unwrap()], None);
    let said = format!("{}{}", text(&report.stdout), text(&report.stderr));
    assert!(said.contains("cannot name a folder or file"), "{said}");
    let escaped: Vec<_> = walk(&root).into_iter().filter(|p| p.to_string_lossy().contains("escaped")).collect();
    assert!(escaped.is_empty(), "written outside --out: {escaped:?}");
    std::fs::remove_dir_all(&root).unwrap();
}

fn walk(dir: &Path) -> Vec<PathBuf> {
    let mut found = Vec::new();
    for entry in std::fs::read_dir(dir).into_iter().flatten().flatten() {
        let path = entry.path();
        if path.is_dir() {
            found.extend(walk(&path));
        }
        found.push(path);
    }
    found
}
