//! Throughput of the whole training loop (collect, then each family's update), per variant, with
//! MAPPO as the peer measured in the same run, and the CPU as the peer of a GPU.

use anyhow::Result;

use crate::config::Variant;
use crate::device::DeviceChoice;
use crate::scenario::Scenario;
use crate::train::{self, RunConfig, Start, TrainRow};

/// How one measured training run is set up; what is not said comes from the scenario.
#[derive(Clone, Copy, Debug)]
pub struct LoopSetting {
    pub threads: usize,
    /// The update's threads (none: the scenario's `update_threads`).
    pub update_threads: Option<usize>,
    /// GRF engine workers (0: the default).
    pub workers: usize,
    pub device: DeviceChoice,
    /// Environments stepped together (none: the scenario's).
    pub num_envs: Option<usize>,
}

/// Median environment steps/s of `updates` updates (the first, warm-up, left out), with the GCP
/// acting from the start (`jump = 0`) so that CoS is measured at its steady-state cost, and
/// MADDPG and MATD3 learning as soon as their buffer holds a batch (their warm-up alone would
/// outlast the measurement).
pub fn measure(scenario: &str, variant: Variant, updates: u64, setting: LoopSetting) -> Result<f64> {
    let rows = measured_rows(scenario, variant, updates, setting)?;
    let mut rates: Vec<f64> = rows.iter().map(|r| r.steps_per_s).collect();
    rates.sort_by(f64::total_cmp);
    Ok(rates[rates.len() / 2])
}

/// The `train.csv` rows of `updates` updates after a warm-up one (see [`measure`]).
pub fn measured_rows(scenario: &str, variant: Variant, updates: u64, setting: LoopSetting) -> Result<Vec<TrainRow>> {
    let scenario = Scenario::load(scenario)?;
    let mut config = scenario.train.clone().unwrap_or_default();
    config.variant = variant;
    config.jump = 0.0;
    config.ddpg_warmup_steps = config.ddpg_batch;
    config.threads = setting.threads;
    config.update_threads = setting.update_threads.unwrap_or(config.update_threads);
    config.workers = setting.workers;
    config.device = setting.device;
    config.num_envs = setting.num_envs.unwrap_or(config.num_envs);
    config.total_steps = (updates + 1) * config.steps_per_update();
    config.eval_interval = u64::MAX / 2;
    config.eval_episodes = 1;
    config.validate()?;
    let dir = std::env::temp_dir().join(format!("cos-grf-bench-train-{}-{}", std::process::id(), variant.name()));
    let _ = std::fs::remove_dir_all(&dir);
    train::train(Start::Fresh { dir: dir.clone(), run: Box::new(RunConfig::new(scenario, config)) }, true)?;
    let mut reader = csv::Reader::from_path(dir.join("train.csv"))?;
    let rows: Vec<TrainRow> = reader.deserialize().collect::<std::result::Result<_, _>>()?;
    std::fs::remove_dir_all(&dir)?;
    Ok(rows.into_iter().skip(1).collect())
}

/// What `bench train` measures: every scenario x environment count x device x variant.
#[derive(Clone, Debug)]
pub struct TrainBench {
    pub scenarios: Vec<String>,
    pub variants: Vec<Variant>,
    /// Environment counts (empty: each scenario's own).
    pub envs: Vec<usize>,
    pub devices: Vec<DeviceChoice>,
    pub updates: u64,
    pub threads: usize,
    pub update_threads: Option<usize>,
}

impl TrainBench {
    /// Measures, then prints one line per configuration with its ratio to MAPPO on the same
    /// device and to the CPU with the same variant (when those were measured).
    pub fn run(&self) -> Result<()> {
        // Every device resolved before the first run seeds libtorch (see `device`).
        let resolved: Vec<String> =
            self.devices.iter().map(|d| d.resolve().map(|r| format!("{d} = {r:?}"))).collect::<Result<_>>()?;
        println!(
            "training loop throughput, {} updates each (median), {} thread(s), update threads {}, GCP acting from the start; devices: {}",
            self.updates,
            self.threads,
            self.update_threads.map_or("as the scenario's".to_string(), |n| n.to_string()),
            resolved.join(", ")
        );
        println!(
            "{:<12} {:>6} {:<8} {:<12} {:>14} {:>9} {:>9}",
            "scenario", "envs", "device", "variant", "env steps/s", "x mappo", "x cpu"
        );
        let envs: Vec<Option<usize>> =
            if self.envs.is_empty() { vec![None] } else { self.envs.iter().map(|&e| Some(e)).collect() };
        for scenario in &self.scenarios {
            let own_envs = Scenario::load(scenario)?.train.unwrap_or_default().num_envs;
            for &num_envs in &envs {
                let mut measured: Vec<(DeviceChoice, Variant, f64)> = Vec::new();
                for &device in &self.devices {
                    for &variant in &self.variants {
                        let setting = LoopSetting {
                            threads: self.threads,
                            update_threads: self.update_threads,
                            workers: 0,
                            device,
                            num_envs,
                        };
                        measured.push((device, variant, measure(scenario, variant, self.updates, setting)?));
                    }
                }
                let peer = |d: DeviceChoice, v: Variant| {
                    measured.iter().find(|(md, mv, _)| *md == d && *mv == v).map(|(_, _, r)| *r)
                };
                for &(device, variant, rate) in &measured {
                    let ratio = |peer: Option<f64>| peer.map_or("-".to_string(), |p| format!("{:.2}", rate / p));
                    println!(
                        "{scenario:<12} {:>6} {:<8} {:<12} {rate:>14.0} {:>9} {:>9}",
                        num_envs.unwrap_or(own_envs),
                        device.to_string(),
                        variant.name(),
                        ratio(peer(device, Variant::Mappo)),
                        ratio(peer(DeviceChoice::Cpu, variant)),
                    );
                }
            }
        }
        Ok(())
    }
}
