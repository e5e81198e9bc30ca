//! Throughput of the whole training loop (collect, then each family's update), per variant, with
//! MAPPO as the peer measured in the same run, and the CPU as the peer of a GPU. With `beside`,
//! each configuration is measured alone and then with that many other training processes of this
//! binary running beside it (a user's second `cos-grf train` in another terminal), each figure
//! against the one alone: what sharing a machine costs.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};

use crate::config::{Collect, TrainConfig, Variant};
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
    /// When the rollouts are collected (the PPO family).
    pub collect: Collect,
}

/// Median environment steps/s of `updates` updates (the first, warm-up, left out), with the GCP
/// acting from the start (`jump = 0`) so that CoS is measured at its steady-state cost, and
/// MADDPG and MATD3 learning as soon as their buffer holds a batch (their warm-up alone would
/// outlast the measurement).
pub fn measure(scenario: &str, variant: Variant, updates: u64, setting: LoopSetting, sets: &[String]) -> Result<f64> {
    let rows = measured_rows(scenario, variant, updates, setting, sets)?;
    let mut rates: Vec<f64> = rows.iter().map(|r| r.number("steps_per_s")).collect();
    rates.sort_by(f64::total_cmp);
    Ok(rates[rates.len() / 2])
}

/// The `train.csv` rows of `updates` updates after a warm-up one (see [`measure`]). Collecting
/// beside the update, the run takes one more, whose row is left out too: nothing is collected
/// beside the last update of a run. `sets` are `train --set` assignments, applied after the
/// scenario's [train] tables and before what the measurement itself fixes.
pub fn measured_rows(
    scenario: &str,
    variant: Variant,
    updates: u64,
    setting: LoopSetting,
    sets: &[String],
) -> Result<Vec<TrainRow>> {
    let scenario = Scenario::load(scenario)?;
    let mut config = configured(&scenario, sets.iter())?;
    config.variant = variant;
    config.cos.jump = 0.0;
    config.ddpg.warmup_steps = config.ddpg.batch;
    config.run.threads = setting.threads;
    config.run.update_threads = setting.update_threads.unwrap_or(config.run.update_threads);
    config.run.workers = setting.workers;
    config.run.device = setting.device;
    config.num_envs = setting.num_envs.unwrap_or(config.num_envs);
    config.ppo.collect = setting.collect;
    let last = match setting.collect {
        Collect::Serial => 0,
        Collect::Overlap => 1,
    };
    config.total_steps = (updates + 1 + last) * config.steps_per_update();
    config.eval_interval = u64::MAX / 2;
    config.eval_episodes = 1;
    config.validate()?;
    let dir = std::env::temp_dir().join(format!("cos-grf-bench-train-{}-{}", std::process::id(), variant.name()));
    let _ = std::fs::remove_dir_all(&dir);
    train::train(Start::Fresh { dir: dir.clone(), run: Box::new(RunConfig::new(scenario, config)) }, true)?;
    let rows = TrainRow::read_all(&dir.join("train.csv"))?;
    std::fs::remove_dir_all(&dir)?;
    Ok(rows.into_iter().skip(1).take(updates as usize).collect())
}

/// The scenario's training configuration with the `train --set` assignments `sets` applied.
fn configured<'a>(scenario: &Scenario, sets: impl Iterator<Item = &'a String>) -> Result<TrainConfig> {
    let mut config = scenario.train.clone().unwrap_or_default();
    for assignment in sets {
        config = config.with_assignment(assignment)?;
    }
    Ok(config)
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
    /// Other training processes run beside each measurement after its solo one (0: solo only).
    pub beside: usize,
    /// `train --set` assignments for every measured configuration.
    pub sets: Vec<String>,
    /// One setting measured at each of its values (`KEY=V1,V2,...`), every variant at each.
    pub vs: Option<VsSetting>,
}

/// A setting that `bench train --vs` measures at each of its values.
#[derive(Clone, Debug, PartialEq)]
pub struct VsSetting {
    pub key: String,
    pub values: Vec<String>,
}

impl std::str::FromStr for VsSetting {
    type Err = anyhow::Error;

    /// `KEY=V1,V2,...`, at least two values (one value is a `--set`).
    fn from_str(text: &str) -> Result<VsSetting> {
        let Some((key, values)) = text.split_once('=') else {
            bail!("--vs {text:?}: expected KEY=V1,V2 (e.g. --vs ddpg.train_every_steps=100,25)");
        };
        let values: Vec<String> = values.split(',').map(|v| v.trim().to_string()).filter(|v| !v.is_empty()).collect();
        if key.trim().is_empty() || values.len() < 2 {
            bail!("--vs {text:?}: expected a key and at least two values, KEY=V1,V2 (one value is a --set)");
        }
        Ok(VsSetting { key: key.trim().to_string(), values })
    }
}

impl VsSetting {
    /// Each value's assignment, in the order given.
    fn assignments(&self) -> Vec<String> {
        self.values.iter().map(|v| format!("{}={v}", self.key)).collect()
    }
}

/// One measured configuration of a [`TrainBench`] row.
struct Measured {
    device: DeviceChoice,
    variant: Variant,
    /// Index into the `--vs` values (0 without `--vs`).
    value: usize,
    rate: f64,
}

/// Training processes of this binary that run beside a measurement: the scenario's own `cos-grf
/// train` at its defaults (as a user would start one), in folders of their own, stopped at the end.
struct Beside {
    runs: Vec<(Child, PathBuf)>,
    /// Rows each had written when the measurement began.
    rows_at_start: Vec<usize>,
}

impl Beside {
    /// Starts `n` runs of `variant` on `scenario` and waits until each has finished an update
    /// (engines started, libtorch warm).
    fn start(n: usize, scenario: &str, variant: Variant) -> Result<Beside> {
        let exe = std::env::current_exe().context("cannot find the cos-grf executable")?;
        let mut runs = Vec::new();
        for k in 0..n {
            let dir = std::env::temp_dir().join(format!("cos-grf-bench-beside-{}-{k}", std::process::id()));
            let _ = std::fs::remove_dir_all(&dir);
            let child = Command::new(&exe)
                .args(["train", scenario, "--variant", variant.name(), "--steps", "1000000000", "--quiet"])
                .args(["--set", "eval_interval=1000000000", "--run-dir"])
                .arg(&dir)
                .stdout(Stdio::null())
                .stderr(Stdio::null())
                .spawn()
                .context("cannot start a training run to measure beside")?;
            runs.push((child, dir));
        }
        let mut beside = Beside { runs, rows_at_start: Vec::new() };
        let started = Instant::now();
        while beside.rows().contains(&0) {
            if started.elapsed() > Duration::from_secs(600) {
                beside.stop();
                bail!("the runs to measure beside wrote no update within 600 s");
            }
            for (child, dir) in &mut beside.runs {
                if let Some(status) = child.try_wait()? {
                    bail!("a run to measure beside ended ({status}) before its first update: {}", dir.display());
                }
            }
            std::thread::sleep(Duration::from_millis(200));
        }
        beside.rows_at_start = beside.rows();
        Ok(beside)
    }

    fn rows(&self) -> Vec<usize> {
        self.runs.iter().map(|(_, dir)| read_rows(dir).map_or(0, |r| r.len())).collect()
    }

    /// Their median steps/s over the updates they finished since the measurement began (none
    /// if they finished none), then stops them.
    fn finish(mut self) -> Option<f64> {
        let mut rates: Vec<f64> = Vec::new();
        for ((_, dir), &from) in self.runs.iter().zip(&self.rows_at_start) {
            rates.extend(read_rows(dir).unwrap_or_default().iter().skip(from).map(|r| r.number("steps_per_s")));
        }
        self.stop();
        rates.sort_by(f64::total_cmp);
        (!rates.is_empty()).then(|| rates[rates.len() / 2])
    }

    fn stop(&mut self) {
        for (child, dir) in &mut self.runs {
            // SAFETY: signalling a child this bench started (it checkpoints and exits).
            unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
            let _ = child.wait();
            let _ = std::fs::remove_dir_all(dir);
        }
        self.runs.clear();
    }
}

impl Drop for Beside {
    fn drop(&mut self) {
        self.stop();
    }
}

fn read_rows(dir: &Path) -> Result<Vec<TrainRow>> {
    TrainRow::read_all(&dir.join("train.csv"))
}

impl TrainBench {
    /// Measures, then prints one line per configuration with its ratio to MAPPO on the same
    /// device and to the CPU with the same variant (when those were measured).
    pub fn run(&self) -> Result<()> {
        // Every device resolved before the first run seeds libtorch (see `device`).
        let resolved: Vec<String> =
            self.devices.iter().map(|d| d.resolve().map(|r| format!("{d} = {r:?}"))).collect::<Result<_>>()?;
        // Every assignment checked once before the first measurement, so a typo fails at once.
        let values: Vec<Option<String>> = match &self.vs {
            Some(vs) => vs.assignments().into_iter().map(Some).collect(),
            None => vec![None],
        };
        for scenario in &self.scenarios {
            configured(&Scenario::load(scenario)?, self.sets.iter().chain(values.iter().flatten()))?;
        }
        println!(
            "training loop throughput, {} updates each (median), {} thread(s), update threads {}, GCP acting from the start; devices: {}{}",
            self.updates,
            self.threads,
            self.update_threads.map_or("as the scenario's".to_string(), |n| n.to_string()),
            resolved.join(", "),
            if self.sets.is_empty() { String::new() } else { format!("; set {}", self.sets.join(" ")) }
        );
        let vs_label = |value: usize| self.vs.as_ref().map_or(String::new(), |vs| vs.values[value].clone());
        let vs_width =
            self.vs.as_ref().map_or(0, |vs| vs.key.len().max(vs.values.iter().map(String::len).max().unwrap_or(0)));
        let vs_head = self.vs.as_ref().map_or(String::new(), |vs| format!(" {:<vs_width$}", vs.key));
        println!(
            "{:<12} {:>6} {:<8} {:<12}{vs_head} {:>14} {:>9} {:>9}{}",
            "scenario",
            "envs",
            "device",
            "variant",
            "env steps/s",
            "x mappo",
            "x cpu",
            if self.vs.is_some() { format!(" {:>9}", "x first") } else { String::new() }
        );
        let envs: Vec<Option<usize>> =
            if self.envs.is_empty() { vec![None] } else { self.envs.iter().map(|&e| Some(e)).collect() };
        for scenario in &self.scenarios {
            let own_envs = Scenario::load(scenario)?.train.unwrap_or_default().num_envs;
            for &num_envs in &envs {
                let mut measured: Vec<Measured> = Vec::new();
                let mut shared: Vec<(Variant, f64, Option<f64>)> = Vec::new();
                for &device in &self.devices {
                    let setting = LoopSetting {
                        threads: self.threads,
                        update_threads: self.update_threads,
                        workers: 0,
                        device,
                        num_envs,
                        collect: Collect::Serial,
                    };
                    for &variant in &self.variants {
                        for (value, assignment) in values.iter().enumerate() {
                            let sets: Vec<String> = self.sets.iter().chain(assignment).cloned().collect();
                            let rate = measure(scenario, variant, self.updates, setting, &sets)?;
                            measured.push(Measured { device, variant, value, rate });
                            if self.beside > 0 && device == DeviceChoice::Cpu && value == 0 {
                                let others = Beside::start(self.beside, scenario, variant)?;
                                let rate = measure(scenario, variant, self.updates, setting, &sets)?;
                                shared.push((variant, rate, others.finish()));
                            }
                        }
                    }
                }
                let peer = |d: DeviceChoice, v: Variant, value: usize| {
                    measured.iter().find(|m| m.device == d && m.variant == v && m.value == value).map(|m| m.rate)
                };
                for m in &measured {
                    let ratio = |peer: Option<f64>| peer.map_or("-".to_string(), |p| format!("{:.2}", m.rate / p));
                    let vs_cell =
                        if self.vs.is_some() { format!(" {:<vs_width$}", vs_label(m.value)) } else { String::new() };
                    let first = if self.vs.is_some() {
                        format!(" {:>9}", ratio(peer(m.device, m.variant, 0)))
                    } else {
                        String::new()
                    };
                    println!(
                        "{scenario:<12} {:>6} {:<8} {:<12}{vs_cell} {:>14.0} {:>9} {:>9}{first}",
                        num_envs.unwrap_or(own_envs),
                        m.device.to_string(),
                        m.variant.name(),
                        m.rate,
                        ratio(peer(m.device, Variant::Mappo, m.value)),
                        ratio(peer(DeviceChoice::Cpu, m.variant, m.value)),
                    );
                }
                for (variant, rate, others) in shared {
                    let solo = peer(DeviceChoice::Cpu, variant, 0).unwrap_or(f64::NAN);
                    let others = others.map_or("- (no update finished)".to_string(), |o| {
                        format!("{o:.0} steps/s, x solo {:.2}", o / solo)
                    });
                    println!(
                        "{scenario:<12} {:>6} {:<8} {:<12} {rate:>14.0}  beside {} other run(s) of `train {scenario} --variant {}`: x solo {:.2}; they made {others}",
                        num_envs.unwrap_or(own_envs),
                        "cpu",
                        variant.name(),
                        self.beside,
                        variant.name(),
                        rate / solo,
                    );
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_vs_setting_reads_a_key_and_its_values() {
        let vs: VsSetting = "ddpg.train_every_steps=100, 25".parse().unwrap();
        assert_eq!(vs, VsSetting { key: "ddpg.train_every_steps".into(), values: vec!["100".into(), "25".into()] });
        assert_eq!(vs.assignments(), ["ddpg.train_every_steps=100", "ddpg.train_every_steps=25"]);
        for bad in ["ddpg.train_every_steps", "ddpg.train_every_steps=100", "=1,2", "key=,"] {
            let err = bad.parse::<VsSetting>().unwrap_err().to_string();
            assert!(err.contains("KEY=V1,V2"), "{bad}: {err}");
        }
    }

    #[test]
    fn a_bad_assignment_fails_before_anything_is_measured() {
        let bench = |sets: Vec<String>, vs: Option<VsSetting>| TrainBench {
            scenarios: vec!["dcn-2".into()],
            variants: vec![Variant::Mappo],
            envs: Vec::new(),
            devices: vec![DeviceChoice::Cpu],
            updates: 1,
            threads: 1,
            update_threads: Some(1),
            beside: 0,
            sets,
            vs,
        };
        let err = bench(vec!["ddpg.no_such_key=1".into()], None).run().unwrap_err();
        assert!(format!("{err:#}").contains("no_such_key"), "{err:#}");
        let vs = VsSetting { key: "ddpg.train_every_steps".into(), values: vec!["100".into(), "many".into()] };
        let err = bench(Vec::new(), Some(vs)).run().unwrap_err();
        assert!(format!("{err:#}").contains("many"), "{err:#}");
    }
}
