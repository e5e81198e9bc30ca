//! `cos-grf sweep`: the grid of variants x seeds of one scenario, one run folder each
//! (`OUT/SCENARIO/VARIANT/seedS`, as `train` makes them), run as `cos-grf train` child processes,
//! at most P at a time. Finished runs are skipped, unfinished ones resumed, so a sweep that was
//! interrupted is completed by starting it again. A stop signal (Ctrl-C, SIGTERM) stops every
//! running run at its last update, as `train` stops, and starts no more. With `--ray` the same
//! runs go to a Ray cluster as jobs (`ray.rs`).

pub mod ray;

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};

use crate::config::{TrainConfig, Variant};
use crate::device::DeviceChoice;
use crate::scenario::Scenario;
use crate::train::{checkpoint, RunConfig};

#[derive(Clone, Debug)]
pub struct SweepSpec {
    pub scenario: String,
    pub variants: Vec<Variant>,
    pub seeds: Vec<u64>,
    /// Runs at a time.
    pub parallel: usize,
    /// The budget of every run (default: the scenario's).
    pub steps: Option<u64>,
    /// `KEY=VALUE` training options, as `train --set`.
    pub sets: Vec<String>,
    /// The root of the run folders.
    pub out: PathBuf,
    /// Where every run's learner runs (`train --device`); none: each run's own setting.
    pub device: Option<DeviceChoice>,
    /// Run the grid on this Ray cluster instead of this machine.
    pub ray: Option<ray::RayOptions>,
}

/// What a sweep has to do for one run folder.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Todo {
    Skip,
    Fresh,
    Resume,
}

/// One cell of the grid.
#[derive(Clone, Debug)]
pub struct Cell {
    pub variant: Variant,
    pub seed: u64,
    pub dir: PathBuf,
    pub config: TrainConfig,
    pub todo: Todo,
}

/// Parses `A..B` (B excluded) or a comma list into seeds.
pub fn parse_seeds(text: &str) -> Result<Vec<u64>> {
    let parse = |s: &str| s.trim().parse::<u64>().with_context(|| format!("--seeds {text:?}: {s:?} is not a seed"));
    if let Some((a, b)) = text.split_once("..") {
        let (a, b) = (parse(a)?, parse(b)?);
        if a >= b {
            bail!("--seeds {text}: an empty range (A..B runs A up to B-1)");
        }
        return Ok((a..b).collect());
    }
    // A seed named twice would be two runs writing one folder.
    let mut seeds: Vec<u64> = Vec::new();
    for seed in text.split(',').map(parse) {
        let seed = seed?;
        if !seeds.contains(&seed) {
            seeds.push(seed);
        }
    }
    Ok(seeds)
}

impl SweepSpec {
    /// Every cell with what it needs; a folder whose settings differ from the sweep's is an error
    /// (nothing is overwritten).
    pub fn plan(&self) -> Result<Vec<Cell>> {
        if self.variants.is_empty() || self.seeds.is_empty() || self.parallel == 0 {
            bail!("a sweep needs at least one variant, one seed and --parallel of at least 1");
        }
        let scenario = Scenario::load(&self.scenario)?;
        let mut cells = Vec::new();
        for &variant in &self.variants {
            for &seed in &self.seeds {
                let mut config = scenario.train.clone().unwrap_or_default();
                config.variant = variant;
                config.seed = seed;
                if let Some(steps) = self.steps {
                    config.total_steps = steps;
                }
                for assignment in &self.sets {
                    config = config.with_assignment(assignment)?;
                }
                crate::train::RunConfig::new(scenario.clone(), config.clone()).validate()?;
                let dir = self.out.join(&scenario.name).join(variant.name()).join(format!("seed{seed}"));
                let todo = todo(&dir, &scenario, &config)?;
                cells.push(Cell { variant, seed, dir, config, todo });
            }
        }
        Ok(cells)
    }

    /// Runs what the plan says, `parallel` at a time, and reports as runs end.
    pub fn run(&self) -> Result<()> {
        if let Some(options) = &self.ray {
            return ray::run(self, options);
        }
        let cells = self.plan()?;
        let exe = std::env::current_exe().context("cannot find the cos-grf executable")?;
        let todo: Vec<&Cell> = cells.iter().filter(|c| c.todo != Todo::Skip).collect();
        announce_skips(&cells);
        crate::stop::install();
        let (total, started) = (todo.len(), Instant::now());
        let mut queue = todo.into_iter();
        let mut running: Vec<(&Cell, Child)> = Vec::new();
        let (mut done, mut failed, mut stopped) = (0, Vec::new(), Vec::new());
        let mut forwarded = false;
        loop {
            let signal = crate::stop::requested();
            if let (Some(_), false) = (signal, forwarded) {
                // SIGTERM, whatever the sweep received: a run that got the terminal's Ctrl-C
                // already ignores it (only a second SIGINT ends a run at once), and any other
                // run stops at its last update.
                for (_, child) in &running {
                    // SAFETY: signalling a child this sweep started and has not reaped.
                    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
                }
                forwarded = true;
            }
            while running.len() < self.parallel && signal.is_none() {
                let Some(cell) = queue.next() else { break };
                let child = self.spawn(&exe, cell)?;
                let how = if cell.todo == Todo::Fresh { "train " } else { "resume" };
                println!("{how}  {} (log: {})", cell.dir.display(), log_path(&cell.dir).display());
                running.push((cell, child));
            }
            if running.is_empty() {
                break;
            }
            std::thread::sleep(Duration::from_millis(200));
            let mut k = 0;
            while k < running.len() {
                match running[k].1.try_wait()? {
                    None => k += 1,
                    Some(status) => {
                        let (cell, _) = running.swap_remove(k);
                        done += 1;
                        let elapsed = started.elapsed().as_secs_f64();
                        if status.success() {
                            println!("done    {} [{done}/{total}, {elapsed:.0} s]", cell.dir.display());
                        } else if crate::stop::ended_by_stop(&status) {
                            println!(
                                "stopped {} ({status}; resumable from its last checkpoint) [{done}/{total}]",
                                cell.dir.display()
                            );
                            stopped.push(cell.dir.display().to_string());
                        } else {
                            println!("FAILED  {} ({status}; see its log) [{done}/{total}]", cell.dir.display());
                            failed.push(cell.dir.display().to_string());
                        }
                    }
                }
            }
        }
        let unstarted = total - done;
        if !failed.is_empty() {
            bail!("{} of {total} runs failed: {}", failed.len(), failed.join(", "));
        }
        if let Some(signal) = crate::stop::requested() {
            return Err(crate::stop::Stopped {
                signal,
                message: format!(
                    "sweep stopped by {}: {} runs stopped at their last update, {unstarted} not started; run the same \
                     sweep again to resume them",
                    crate::stop::name(signal),
                    stopped.len()
                ),
            }
            .into());
        }
        if !stopped.is_empty() {
            bail!(
                "{} of {total} runs were stopped by a signal before their budget ({}): run the same sweep again to \
                 resume them",
                stopped.len(),
                stopped.join(", ")
            );
        }
        Ok(())
    }

    fn spawn(&self, exe: &Path, cell: &Cell) -> Result<Child> {
        std::fs::create_dir_all(&cell.dir)?;
        let log = std::fs::OpenOptions::new().create(true).append(true).open(log_path(&cell.dir))?;
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        Command::new(exe)
            .args(self.train_args(cell, (self.parallel > 1).then(|| (cores / self.parallel).max(1))))
            .stdin(Stdio::null())
            .stdout(log.try_clone()?)
            .stderr(log)
            .spawn()
            .with_context(|| format!("cannot start the run in {}", cell.dir.display()))
    }

    /// The `cos-grf` arguments that train or resume `cell`. `update_threads`: the update's share
    /// of the cores where runs sit side by side (unless the sweep sets it itself).
    fn train_args(&self, cell: &Cell, update_threads: Option<usize>) -> Vec<String> {
        let mut args: Vec<String> = vec!["train".into(), "--quiet".into()];
        let dir = cell.dir.display().to_string();
        let steps = cell.config.total_steps.to_string();
        match cell.todo {
            Todo::Fresh => {
                args.extend([self.scenario.clone(), "--variant".into(), cell.variant.name().into()]);
                args.extend(["--seed".into(), cell.seed.to_string(), "--run-dir".into(), dir, "--steps".into(), steps]);
                for assignment in &self.sets {
                    args.extend(["--set".into(), assignment.clone()]);
                }
                let set_by_sweep = self.sets.iter().any(|a| a.trim_start().starts_with("update_threads"));
                if let (Some(threads), false) = (update_threads, set_by_sweep) {
                    args.extend(["--set".into(), format!("update_threads={threads}")]);
                }
            }
            Todo::Resume => args.extend(["--resume".into(), dir, "--steps".into(), steps]),
            Todo::Skip => unreachable!("skipped cells are not started"),
        }
        if let Some(device) = self.device {
            args.extend(["--device".into(), device.to_string()]);
        }
        args
    }
}

/// Says which runs of the plan are finished already.
fn announce_skips(cells: &[Cell]) {
    for cell in cells.iter().filter(|c| c.todo == Todo::Skip) {
        println!("skip    {} (finished)", cell.dir.display());
    }
}

pub(crate) fn log_path(dir: &Path) -> PathBuf {
    dir.join("train.log")
}

/// What to do with the folder `dir` for a run of `config` on `scenario`.
pub(crate) fn todo(dir: &Path, scenario: &Scenario, config: &TrainConfig) -> Result<Todo> {
    // A folder a run is still writing is never planned over, whatever is in it.
    if crate::train::run_lock::holder(dir).is_some() {
        bail!("{}", crate::train::run_lock::in_use(dir));
    }
    if !dir.join("config.toml").exists() {
        return Ok(Todo::Fresh);
    }
    let existing = RunConfig::read(dir)?;
    let mut theirs = existing.train.clone();
    theirs.total_steps = config.total_steps;
    let (ours, theirs) = (config.learning_settings()?, theirs.learning_settings()?);
    if theirs != ours || existing.scenario.env != scenario.env {
        let differing: Vec<String> = theirs
            .iter()
            .filter(|(k, v)| ours.get(*k) != Some(v))
            .map(|(k, v)| format!("{k} = {v} there, {} here", ours.get(k).map_or("-".into(), |o| o.to_string())))
            .collect();
        bail!(
            "{} holds a run with other settings ({}): give the sweep another --out, or move that folder",
            dir.display(),
            if differing.is_empty() { "the scenario's environment".to_string() } else { differing.join("; ") }
        );
    }
    if !checkpoint::exists(dir) {
        // Stopped before its first checkpoint: nothing to resume from, so it starts over.
        for file in ["config.toml", "train.csv", "eval.csv"] {
            let _ = std::fs::remove_file(dir.join(file));
        }
        return Ok(Todo::Fresh);
    }
    let meta = checkpoint::load_meta(dir)?;
    Ok(if meta.finished && meta.step >= config.total_steps { Todo::Skip } else { Todo::Resume })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seeds_parse_as_ranges_and_lists() {
        assert_eq!(parse_seeds("0..3").unwrap(), vec![0, 1, 2]);
        assert_eq!(parse_seeds("4,7").unwrap(), vec![4, 7]);
        assert!(parse_seeds("3..3").unwrap_err().to_string().contains("empty range"));
        assert!(parse_seeds("a").is_err());
        assert_eq!(parse_seeds("0,0,3,0").unwrap(), vec![0, 3], "each seed once");
    }
}
