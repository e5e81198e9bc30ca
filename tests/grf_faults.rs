//! Broken GRF workers, played by a stand-in that speaks the worker protocol with no engine
//! behind it (`tests/fixtures/fake_grf_worker.py`, through the worker-executable override): a
//! run replaces a worker that misbehaves once and says so, stops with its checkpoint and the
//! worker's last stderr lines when one keeps failing, and on a scheduler's SIGTERM to its whole
//! process group stops in time without replacing the workers that died with the group.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

fn fake_worker() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/fake_grf_worker.py")
}

fn fresh_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("cos-grf-grf-faults-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.join("state")).unwrap();
    dir
}

/// The two ways the PPO family collects: each promise below holds for both.
const COLLECT: [&str; 2] = ["serial", "overlap"];

/// 3vs1 on two environments in one (fake) worker: 40 steps an update, `updates` updates,
/// collecting `collect`ly.
fn args(dir: &Path, updates: u64, collect: &str) -> Vec<String> {
    let collect = format!("ppo.collect={collect}");
    let sets = [
        "num_envs=2",
        "workers=1",
        "rollout_length=20",
        "epochs=1",
        "minibatches=1",
        "worker_timeout_s=1",
        "eval_episodes=2",
        "checkpoint_interval=1",
        "update_threads=1",
        &collect,
    ];
    let mut args: Vec<String> =
        ["train", "3vs1", "--variant", "mappo", "--quiet"].iter().map(|s| s.to_string()).collect();
    for set in sets {
        args.extend(["--set".to_string(), set.to_string()]);
    }
    args.extend([
        "--steps".into(),
        (40 * updates).to_string(),
        "--run-dir".into(),
        dir.join("run").display().to_string(),
    ]);
    args
}

fn command(dir: &Path, mode: &str, good_steps: usize) -> Command {
    let mut command = Command::new(env!("CARGO_BIN_EXE_cos-grf"));
    command
        .env("COS_GRF_WORKER_EXE", fake_worker())
        .env("FAKE_WORKER_MODE", mode)
        .env("FAKE_WORKER_GOOD_STEPS", good_steps.to_string())
        .env("FAKE_WORKER_STATE", dir.join("state"));
    command
}

fn run(dir: &Path, mode: &str, good_steps: usize, updates: u64, collect: &str) -> Output {
    command(dir, mode, good_steps).args(args(dir, updates, collect)).output().unwrap()
}

fn text(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes).into_owned()
}

/// The last train.csv row's value in `column`.
fn last(dir: &Path, column: &str) -> String {
    let text = std::fs::read_to_string(dir.join("run/train.csv")).unwrap();
    let header: Vec<&str> = text.lines().next().unwrap().split(',').collect();
    let row: Vec<&str> = text.lines().last().unwrap().split(',').collect();
    row[header.iter().position(|h| *h == column).unwrap()].to_string()
}

#[test]
fn a_worker_that_misbehaves_once_is_replaced_and_the_run_says_so() {
    for (mode, collect) in ["bad-tag", "wrong-sizes", "partial-hang"].into_iter().flat_map(|m| COLLECT.map(|c| (m, c)))
    {
        let dir = fresh_dir(&format!("{mode}-{collect}"));
        let out = run(&dir, mode, 5, 3, collect);
        assert!(out.status.success(), "{mode}, {collect}: {}", text(&out.stderr));
        assert_eq!(last(&dir, "worker_restarts"), "1", "{mode}, {collect}");
        assert_eq!(last(&dir, "dropped_episodes"), "2", "{mode}, {collect}: the worker's two environments");
        let log = std::fs::read_to_string(dir.join("run/workers.log")).unwrap();
        assert!(log.contains(&format!("misbehaving ({mode})")), "{mode}: the worker's stderr is in workers.log");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}

#[test]
fn a_worker_that_keeps_failing_stops_the_run_with_its_checkpoint_and_last_words() {
    for collect in COLLECT {
        let dir = fresh_dir(&format!("crash-{collect}"));
        // One whole update (20 steps), then a crash at every step, replacement after
        // replacement: serially while collecting the second rollout, overlapping while
        // collecting it beside the first update, which is then logged and checkpointed.
        let out = run(&dir, "crash", 25, 3, collect);
        let said = text(&out.stderr);
        assert!(!out.status.success());
        assert!(said.contains("worker 0 was lost 5 times in a row"), "{collect}: {said}");
        assert!(said.contains("its last stderr lines") && said.contains("misbehaving (crash)"), "{said}");
        assert!(said.contains("its checkpoint written") && said.contains("cos-grf train --resume"), "{said}");
        let meta = cos_grf::train::checkpoint::load_meta(&dir.join("run")).unwrap();
        assert_eq!((meta.update, meta.step, meta.finished), (1, 40, false), "{collect}");
        assert_eq!(common::csv_rows(&dir.join("run/train.csv")).len(), 1, "{collect}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}

#[test]
fn a_worker_that_exits_at_start_is_an_error_that_says_so() {
    let dir = fresh_dir("exit");
    let out = run(&dir, "exit-at-start", 0, 1, "serial");
    let said = text(&out.stderr);
    assert!(!out.status.success());
    assert!(said.contains("failed to start") && said.contains("exiting at start"), "{said}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Slurm and systemd send SIGTERM to the whole process group: the workers die with it, the
/// trainer replaces none of them and writes the checkpoint of its last finished update.
#[test]
fn sigterm_to_the_process_group_stops_in_time_without_replacing_workers() {
    for collect in COLLECT {
        let dir = fresh_dir(&format!("sigterm-{collect}"));
        let mut command = command(&dir, "good", 0);
        command.env("FAKE_WORKER_DELAY", "0.02");
        let args = args(&dir, 1000, collect);
        let run = dir.join("run");
        let started = Instant::now();
        let (out, children) =
            common::command_then_signal(command, &args, &run, 2, libc::SIGTERM, Duration::from_secs(60));
        let said = text(&out.stderr);
        assert_eq!(out.status.code(), Some(143), "{collect}: {said}");
        assert!(said.contains("stopped by SIGTERM"), "{said}");
        assert!(started.elapsed() < Duration::from_secs(60));
        let rows = common::csv_rows(&run.join("train.csv"));
        let meta = cos_grf::train::checkpoint::load_meta(&run).unwrap();
        assert_eq!(meta.step.to_string(), rows.last().unwrap()[0], "{collect}: the checkpoint is of the last row");
        assert_eq!(last(&dir, "worker_restarts"), "0", "{collect}");
        assert!(children.iter().all(|&pid| !common::alive(pid)), "no worker outlives the run");
        // Every worker that ever started says so in workers.log: the one of the batch, no other.
        let log = std::fs::read_to_string(run.join("workers.log")).unwrap();
        assert_eq!(log.matches(": started").count(), 1, "{collect}: a worker was replaced after the stop:\n{log}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}

/// libtorch's idle threads must not spin: the trainer runs with OpenMP's passive wait policy
/// though nothing in its environment set it, and the workers it starts inherit it.
#[test]
fn the_trainer_and_its_workers_run_with_the_passive_openmp_wait_policy() {
    let dir = fresh_dir("openmp");
    let mut command = command(&dir, "good", 0);
    command.env("FAKE_WORKER_DELAY", "0.02").env_remove("OMP_WAIT_POLICY");
    let mut child = command
        .args(args(&dir, 1000, "serial"))
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let started = Instant::now();
    while common::csv_rows(&dir.join("run/train.csv")).is_empty() {
        assert!(started.elapsed() < Duration::from_secs(60), "no update written");
        std::thread::sleep(Duration::from_millis(50));
    }
    let environ = |pid: u32| std::fs::read(format!("/proc/{pid}/environ")).unwrap_or_default();
    let passive = |pid: u32| environ(pid).split(|&b| b == 0).any(|v| v == b"OMP_WAIT_POLICY=PASSIVE");
    assert!(passive(child.id()), "the trainer");
    let workers = common::children_of(child.id());
    assert!(!workers.is_empty() && workers.iter().all(|&w| passive(w)), "its workers {workers:?}");
    // SAFETY: ending the child this test started.
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    assert_eq!(child.wait().unwrap().code(), Some(143));
    std::fs::remove_dir_all(&dir).unwrap();
}
