//! The GRF bridge's throughput under random actions, against a plain Python loop over the same
//! gfootball scenario (`scripts/bench/grf_plain.py`, the venv's Python, no Rust) measured in the
//! same run: one process each, then W processes each.

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use rand::RngExt;

use crate::env::grf::{pool::PoolOptions, GrfVecEnv, Placement};
use crate::env::{Actions, StepBuffers, VecEnv};
use crate::python::engine::ACTIONS;
use crate::scenario::GrfConfig;
use crate::seeding::{self, Stream};

const PLAIN_SCRIPT: &str = include_str!("../../scripts/bench/grf_plain.py");

/// What is measured and for how long.
#[derive(Clone, Debug)]
pub struct GrfBench {
    pub config: GrfConfig,
    /// Worker processes of the parallel measurements (W).
    pub workers: usize,
    /// Environments per worker process (k).
    pub envs_per_worker: usize,
    pub warmup_s: f64,
    pub seconds: f64,
}

/// One measurement: environment steps per second over the measured window.
#[derive(Clone, Debug, PartialEq)]
pub struct Rate {
    pub what: String,
    pub processes: usize,
    pub envs: usize,
    pub steps_per_s: f64,
}

impl GrfBench {
    /// The plain Python loop in `processes` processes at once; the sum of their rates.
    pub fn plain(&self, processes: usize) -> Result<Rate> {
        let python = crate::python::venv_python();
        let children = (0..processes)
            .map(|_| {
                Command::new(&python)
                    .arg("-c")
                    .arg(PLAIN_SCRIPT)
                    .args([
                        self.config.engine_scenario.clone(),
                        self.config.controlled_players.to_string(),
                        self.warmup_s.to_string(),
                        self.seconds.to_string(),
                    ])
                    .stdout(Stdio::piped())
                    .stderr(Stdio::null())
                    .spawn()
                    .with_context(|| format!("cannot run the plain loop with {}", python.display()))
            })
            .collect::<Result<Vec<_>>>()?;
        let mut total = 0.0;
        for child in children {
            let output = child.wait_with_output()?;
            if !output.status.success() {
                bail!("the plain Python loop failed ({}): {}", output.status, crate::python::SETUP_HINT);
            }
            total += parse_plain(&String::from_utf8_lossy(&output.stdout))?;
        }
        Ok(Rate { what: "plain python loop".into(), processes, envs: processes, steps_per_s: total })
    }

    /// The bridge in this process: one engine, no workers.
    pub fn in_process(&self) -> Result<Rate> {
        let env = GrfVecEnv::new(&self.config, 1, 0, Stream::Bench, Placement::InProcess)?;
        Ok(Rate { what: "bridge, in-process".into(), processes: 1, envs: 1, steps_per_s: self.drive(env)? })
    }

    /// The worker pool: `workers` processes of k environments each.
    pub fn pool(&self, workers: usize) -> Result<Rate> {
        let envs = workers * self.envs_per_worker;
        let placement = Placement::Workers { workers, options: PoolOptions::default() };
        let env = GrfVecEnv::new(&self.config, envs, 0, Stream::Bench, placement)?;
        Ok(Rate { what: "bridge, worker pool".into(), processes: workers, envs, steps_per_s: self.drive(env)? })
    }

    /// Steps `env` with random actions: a warm-up, then the measured window.
    fn drive(&self, mut env: GrfVecEnv) -> Result<f64> {
        let (info, envs) = (env.info().clone(), env.num_envs());
        let mut out = StepBuffers::new(&info, envs);
        env.reset(&mut out)?;
        let mut rng = seeding::rng(0, Stream::Bench, 2);
        let rows = envs * info.n_agents;
        let pool: Vec<Vec<i64>> =
            (0..16).map(|_| (0..rows).map(|_| rng.random_range(0..ACTIONS as i64)).collect()).collect();
        let mut run_for = |duration: Duration| -> Result<f64> {
            let start = Instant::now();
            let mut steps = 0usize;
            while start.elapsed() < duration {
                env.step(Actions::Discrete(&pool[steps % pool.len()]), &mut out)?;
                steps += 1;
            }
            Ok((steps * envs) as f64 / start.elapsed().as_secs_f64())
        };
        run_for(Duration::from_secs_f64(self.warmup_s))?;
        run_for(Duration::from_secs_f64(self.seconds))
    }
}

/// The plain loop's last line: `STEPS SECONDS`.
fn parse_plain(text: &str) -> Result<f64> {
    let line = text.lines().last().unwrap_or_default();
    let numbers: Vec<f64> = line.split_whitespace().filter_map(|w| w.parse().ok()).collect();
    match numbers[..] {
        [steps, seconds] if seconds > 0.0 => Ok(steps / seconds),
        _ => bail!("the plain Python loop printed {line:?}, not `STEPS SECONDS`"),
    }
}

/// Runs every measurement and prints the table with its ratios.
pub fn report(
    scenario: &str,
    workers: Option<usize>,
    envs_per_worker: usize,
    seconds: f64,
    warmup_s: f64,
    train: &[crate::config::Variant],
    updates: u64,
) -> Result<()> {
    let loaded = crate::scenario::Scenario::load(scenario)?;
    let crate::scenario::EnvConfig::Grf(config) = &loaded.env else {
        bail!("bench grf measures the gfootball bridge; {scenario} is not a GRF scenario (use bench cn)");
    };
    if !(seconds > 0.0 && warmup_s >= 0.0) || envs_per_worker == 0 {
        bail!("--seconds must be positive, --warmup not negative and --envs-per-worker at least 1");
    }
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let w = workers.unwrap_or(cores).max(1);
    let bench = GrfBench { config: config.clone(), workers: w, envs_per_worker, warmup_s, seconds };
    println!(
        "gfootball {} ({} players), random actions, {seconds} s measured after {warmup_s} s, {cores} cores",
        config.engine_scenario, config.controlled_players
    );
    let plain_1 = bench.plain(1)?;
    let bridge_1 = bench.in_process()?;
    let pool_1 = bench.pool(1)?;
    let plain_w = bench.plain(w)?;
    let pool_w = bench.pool(w)?;
    println!("{:<22} {:>9} {:>6} {:>12}", "", "processes", "envs", "env steps/s");
    for r in [&plain_1, &bridge_1, &pool_1, &plain_w, &pool_w] {
        println!("{:<22} {:>9} {:>6} {:>12.1}", r.what, r.processes, r.envs, r.steps_per_s);
    }
    println!(
        "bridge in-process / plain loop, 1 process:     {:.3}  (goal >= 0.97)",
        bridge_1.steps_per_s / plain_1.steps_per_s
    );
    println!("one worker / plain loop, 1 process:            {:.3}", pool_1.steps_per_s / plain_1.steps_per_s);
    println!(
        "{w} workers / (W x one worker):                  {:.3}  (goal >= 0.90)",
        pool_w.steps_per_s / (w as f64 * pool_1.steps_per_s)
    );
    println!("{w} workers / {w} plain loops:                   {:.3}", pool_w.steps_per_s / plain_w.steps_per_s);
    for &variant in train {
        let mut run = loaded.train.clone().unwrap_or_default();
        let envs = run.num_envs;
        run.workers = w;
        let engine = GrfBench { envs_per_worker: envs.div_ceil(w), ..bench.clone() };
        let alone = engine.pool(w)?;
        let whole = crate::bench::train::measure(scenario, variant, updates, run.threads)?;
        println!(
            "train {scenario} {}: {whole:.1} env steps/s; its {envs} envs on {w} workers alone: {:.1}; learner cost {:.1}%",
            variant.name(),
            alone.steps_per_s,
            100.0 * (1.0 - whole / alone.steps_per_s)
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    #[test]
    fn reads_the_plain_loop_line() {
        assert_eq!(super::parse_plain("banner\n3000 10.0\n").unwrap(), 300.0);
        assert!(super::parse_plain("Traceback ...").is_err());
    }
}
