//! `[train.run]`: how a run is carried out, never what it learns. Two runs that differ only here
//! are comparable (the report and the sweep ignore this table).

use anyhow::{ensure, Result};
use serde::{Deserialize, Serialize};

use crate::device::DeviceChoice;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunSettings {
    /// libtorch intra-op threads while acting and evaluating. With one a CN run is exactly
    /// repeatable, and the engines keep the other cores.
    pub threads: usize,
    /// libtorch threads for the PPO and VQ epochs, while the environments wait (0: one per
    /// core). The run's numbers depend on how many: another number gives another run. With
    /// more than one, the VQ module's epochs run beside the first half of the PPO epochs (see
    /// `algo::ppo::update`).
    pub update_threads: usize,
    /// Where the networks, the optimisers and the rollout live: `auto` (the first CUDA device
    /// when libtorch sees one, else the CPU), `cpu`, `cuda` or `cuda:N`. Where a run goes
    /// says nothing about what it learns: a checkpoint loads on any device.
    pub device: DeviceChoice,
    /// GRF: engine worker processes (0: four per core, at most one per environment). The
    /// environments are split among them.
    pub workers: usize,
    /// GRF: a worker that takes longer than this (seconds) over one batch step is killed and
    /// replaced.
    pub worker_timeout_s: f64,
    /// GRF: a worker lost this many times in a row (no good step between) stops the run, with
    /// the checkpoint of its last finished update and the worker's last stderr lines, instead of
    /// being replaced again.
    pub max_worker_losses: u32,
    /// Write a checkpoint every so many updates (and at the end).
    pub checkpoint_interval: usize,
    /// Also evaluate with the other actions (greedy when `eval_greedy` is false, sampled when it
    /// is set), on the same episodes, into `eval_greedy.csv` (or `eval_sampled.csv`): on GRF the
    /// two differ by much and published figures are greedy. A greedy evaluation draws no random
    /// numbers, so with the default (sampled `eval.csv`) training is unchanged by it; with
    /// `eval_greedy`, the extra sampled evaluations draw from libtorch's generator, as a sampled
    /// `eval.csv` always does, so that run's training differs from the one without them (and is
    /// as reproducible).
    pub eval_both: bool,
}

impl Default for RunSettings {
    fn default() -> Self {
        RunSettings {
            threads: 1,
            update_threads: 1,
            device: DeviceChoice::Auto,
            workers: 0,
            worker_timeout_s: 60.0,
            max_worker_losses: 5,
            checkpoint_interval: 20,
            eval_both: false,
        }
    }
}

impl RunSettings {
    /// The threads the update runs on.
    pub fn update_thread_count(&self) -> usize {
        match self.update_threads {
            0 => std::thread::available_parallelism().map_or(1, |n| n.get()),
            n => n,
        }
    }

    pub fn validate(&self) -> Result<()> {
        ensure!((1..=64).contains(&self.threads), "train.run.threads = {}: must be between 1 and 64", self.threads);
        ensure!(
            self.update_threads <= 64,
            "train.run.update_threads = {}: at most 64 (0 means one per core)",
            self.update_threads
        );
        ensure!(self.workers <= 256, "train.run.workers = {}: at most 256 (0 means four per core)", self.workers);
        ensure!(self.max_worker_losses > 0, "train.run.max_worker_losses must be positive");
        ensure!(
            self.worker_timeout_s.is_finite() && self.worker_timeout_s >= 1.0,
            "train.run.worker_timeout_s = {}: must be at least 1 second",
            self.worker_timeout_s
        );
        ensure!(self.checkpoint_interval > 0, "train.run.checkpoint_interval must be positive");
        Ok(())
    }
}
