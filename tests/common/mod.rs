//! Helpers shared by the integration tests that drive the binary as a user would.
// Each test file compiles this module on its own and uses only some of it.
#![allow(dead_code)]

use std::os::unix::process::CommandExt;
use std::path::Path;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

/// Rows of a CSV file, the header left out (none if the file does not exist yet).
pub fn csv_rows(path: &Path) -> Vec<Vec<String>> {
    let Ok(text) = std::fs::read_to_string(path) else { return Vec::new() };
    text.lines().skip(1).map(|l| l.split(',').map(str::to_string).collect()).collect()
}

/// Starts `cos-grf train ARGS` in a process group of its own, waits until `train.csv` in `dir`
/// has `rows` rows (failing clearly after `deadline`), then sends `signal` to the whole group,
/// as a terminal's Ctrl-C does, and returns what the run printed and its children's pids.
pub fn train_then_signal(
    args: &[&str],
    dir: &Path,
    rows: usize,
    signal: i32,
    deadline: Duration,
) -> (Output, Vec<u32>) {
    let mut full: Vec<String> = std::iter::once("train").chain(args.iter().copied()).map(String::from).collect();
    full.extend(["--run-dir".to_string(), dir.display().to_string()]);
    command_then_signal(Command::new(env!("CARGO_BIN_EXE_cos-grf")), &full, dir, rows, signal, deadline)
}

/// [`train_then_signal`] for a prepared `command` (its environment set) with all of its `args`.
pub fn command_then_signal(
    mut command: Command,
    args: &[String],
    dir: &Path,
    rows: usize,
    signal: i32,
    deadline: Duration,
) -> (Output, Vec<u32>) {
    let mut child = command
        .args(args)
        .process_group(0)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("the binary starts");
    let started = Instant::now();
    while csv_rows(&dir.join("train.csv")).len() < rows {
        if let Some(status) = child.try_wait().unwrap() {
            panic!("the run ended ({status}) before writing {rows} rows");
        }
        if started.elapsed() > deadline {
            let _ = child.kill();
            panic!("no {rows} rows in {} after {deadline:?}", dir.join("train.csv").display());
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let children = children_of(child.id());
    // SAFETY: signalling the process group we created.
    unsafe { libc::kill(-(child.id() as i32), signal) };
    let waited = Instant::now();
    loop {
        if child.try_wait().unwrap().is_some() {
            break;
        }
        if waited.elapsed() > deadline {
            let _ = child.kill();
            panic!("the run did not stop within {deadline:?} of the signal");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    (child.wait_with_output().unwrap(), children)
}

/// The pids whose parent is `pid`.
pub fn children_of(pid: u32) -> Vec<u32> {
    let Ok(entries) = std::fs::read_dir("/proc") else { return Vec::new() };
    entries
        .filter_map(|e| e.ok()?.file_name().to_str()?.parse::<u32>().ok())
        .filter(|p| {
            std::fs::read_to_string(format!("/proc/{p}/stat"))
                .ok()
                .and_then(|stat| stat.rsplit(')').next()?.split_whitespace().nth(1)?.parse::<u32>().ok())
                == Some(pid)
        })
        .collect()
}

/// Whether `pid` is a live process (a reaped one has no /proc entry, a zombie has state Z).
pub fn alive(pid: u32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .map(|stat| stat.rsplit(')').next().and_then(|s| s.split_whitespace().next()).is_some_and(|state| state != "Z"))
        .unwrap_or(false)
}

/// Checks what a stopped run left: exit status `code`, the resume command, and a checkpoint at
/// the step of the last `train.csv` row. Returns that step.
pub fn assert_stopped_cleanly(out: &Output, dir: &Path, code: i32) -> u64 {
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(code), "{stderr}");
    let resume = format!("cos-grf train --resume {}", dir.display());
    assert!(stderr.contains("checkpoint written") && stderr.contains(&resume), "{stderr}");
    unfinished_checkpoint_at_last_row(dir)
}

/// Checks that `dir`'s checkpoint is unfinished and at the step of its last `train.csv` row;
/// returns that step.
pub fn unfinished_checkpoint_at_last_row(dir: &Path) -> u64 {
    let meta = std::fs::read_to_string(dir.join("checkpoints/latest.toml")).unwrap();
    let meta: toml::Table = toml::from_str(&meta).unwrap();
    let checkpoint_step = meta["step"].as_integer().unwrap() as u64;
    let last_row: u64 = csv_rows(&dir.join("train.csv")).last().unwrap()[0].parse().unwrap();
    assert_eq!(checkpoint_step, last_row, "the checkpoint is the last logged update");
    assert!(!meta["finished"].as_bool().unwrap());
    checkpoint_step
}
