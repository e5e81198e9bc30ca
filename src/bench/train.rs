//! Throughput of the whole training loop (collect, GAE, PPO and VQ epochs), per variant, with
//! MAPPO as the peer measured in the same run.

use anyhow::Result;

use crate::config::Variant;
use crate::scenario::Scenario;
use crate::train::{self, RunConfig, Start, TrainRow};

/// Median environment steps/s of `updates` updates (the first, warm-up, left out), with the GCP
/// acting from the start (`jump = 0`) so that CoS is measured at its steady-state cost.
pub fn measure(scenario: &str, variant: Variant, updates: u64, threads: usize, workers: usize) -> Result<f64> {
    let rows = measured_rows(scenario, variant, updates, threads, workers)?;
    let mut rates: Vec<f64> = rows.iter().map(|r| r.steps_per_s).collect();
    rates.sort_by(f64::total_cmp);
    Ok(rates[rates.len() / 2])
}

/// The `train.csv` rows of `updates` updates after a warm-up one (see [`measure`]).
pub fn measured_rows(
    scenario: &str,
    variant: Variant,
    updates: u64,
    threads: usize,
    workers: usize,
) -> Result<Vec<TrainRow>> {
    let scenario = Scenario::load(scenario)?;
    let mut config = scenario.train.clone().unwrap_or_default();
    config.variant = variant;
    config.jump = 0.0;
    config.threads = threads;
    config.workers = workers;
    config.total_steps = (updates + 1) * config.steps_per_update();
    config.eval_interval = u64::MAX / 2;
    config.eval_episodes = 1;
    let dir = std::env::temp_dir().join(format!("cos-grf-bench-train-{}-{}", std::process::id(), variant.name()));
    let _ = std::fs::remove_dir_all(&dir);
    train::train(Start::Fresh { dir: dir.clone(), run: Box::new(RunConfig::new(scenario, config)) }, true)?;
    let mut reader = csv::Reader::from_path(dir.join("train.csv"))?;
    let rows: Vec<TrainRow> = reader.deserialize().collect::<std::result::Result<_, _>>()?;
    std::fs::remove_dir_all(&dir)?;
    Ok(rows.into_iter().skip(1).collect())
}
