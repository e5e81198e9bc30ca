//! The GRF bridge's throughput under random actions, against a plain Python loop over the same
//! gfootball scenario (`scripts/bench/grf_plain.py`, the venv's Python, no Rust) measured in the
//! same run: one process each, then W processes each.

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use rand::RngExt;

use crate::bench::train::LoopSetting;
use crate::config::Collect;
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

    /// Steps `env` with random actions as the trainer does, each worker stepping again as soon
    /// as it answers: a warm-up, then the measured window.
    fn drive(&self, mut env: GrfVecEnv) -> Result<f64> {
        let (info, envs) = (env.info().clone(), env.num_envs());
        let mut out = StepBuffers::new(&info, envs);
        env.reset(&mut out)?;
        let mut rng = seeding::rng(0, Stream::Bench, 2);
        let rows = envs * info.n_agents;
        let pool: Vec<i64> = (0..16 * rows).map(|_| rng.random_range(0..ACTIONS as i64)).collect();
        let parts = env.parts();
        let mut sent = 0usize;
        let mut send = |env: &mut GrfVecEnv, out: &mut StepBuffers, p: usize| -> Result<()> {
            let len = parts[p].len() * info.n_agents;
            let start = (sent * rows + parts[p].start * info.n_agents) % (pool.len() - len);
            sent += 1;
            env.send(p, Actions::Discrete(&pool[start..start + len]), out)
        };
        for p in 0..parts.len() {
            send(&mut env, &mut out, p)?;
        }
        let mut run_for = |duration: Duration| -> Result<f64> {
            let start = Instant::now();
            let mut steps = 0usize;
            while start.elapsed() < duration {
                for p in env.receive(&mut out)? {
                    steps += parts[p].len();
                    send(&mut env, &mut out, p)?;
                }
            }
            Ok(steps as f64 / start.elapsed().as_secs_f64())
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

/// What `cos-grf bench grf` measures, and how many times.
#[derive(Clone, Debug)]
pub struct ReportSpec {
    pub scenario: String,
    pub workers: Option<usize>,
    pub envs_per_worker: usize,
    pub seconds: f64,
    pub warmup_s: f64,
    /// Each comparison is repeated this many times; the median ratio is reported. The machines
    /// are shared and their speed drifts: only figures taken together are compared.
    pub rounds: usize,
    pub train: Vec<crate::config::Variant>,
    pub updates: u64,
}

/// Runs every measurement and prints the figures with their ratios.
///
/// - Per process: the plain loop and the in-process bridge run *at the same time*, one core
///   each, so both meet the same machine.
/// - Scaling: one worker and W workers, alternately; and W workers against W plain loops.
/// - The learner: the whole training loop against the worker pool alone with the same batch.
pub fn report(spec: &ReportSpec) -> Result<()> {
    let loaded = crate::scenario::Scenario::load(&spec.scenario)?;
    let crate::scenario::EnvConfig::Grf(config) = &loaded.env else {
        bail!("bench grf measures the gfootball bridge; {} is not a GRF scenario (use bench cn)", spec.scenario);
    };
    if !(spec.seconds > 0.0 && spec.warmup_s >= 0.0) || spec.envs_per_worker == 0 || spec.rounds == 0 {
        bail!("--seconds must be positive, --warmup not negative, --envs-per-worker and --rounds at least 1");
    }
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let w = spec.workers.unwrap_or(cores).max(1);
    let bench = GrfBench {
        config: config.clone(),
        workers: w,
        envs_per_worker: spec.envs_per_worker,
        warmup_s: spec.warmup_s,
        seconds: spec.seconds,
    };
    println!(
        "gfootball {} ({} players), random actions, {} s windows after {} s, {} rounds, {cores} cores, W = {w}, k = {}",
        config.engine_scenario,
        config.controlled_players,
        spec.seconds,
        spec.warmup_s,
        spec.rounds,
        spec.envs_per_worker
    );
    println!(
        "{:>5} {:>10} {:>10} {:>8} | {:>10} {:>10} {:>10} {:>8} {:>8}",
        "round", "plain 1", "bridge 1", "ratio", "1 worker", "W workers", "W plain", "scaling", "W/plain"
    );
    let (mut per_process, mut scaling, mut versus_plain) = (Vec::new(), Vec::new(), Vec::new());
    for round in 1..=spec.rounds {
        let plain_bench = bench.clone();
        let plain = std::thread::spawn(move || plain_bench.plain(1));
        let bridge_1 = bench.in_process()?;
        let plain_1 = plain.join().map_err(|_| anyhow::anyhow!("the plain-loop thread panicked"))??;
        let pool_1 = bench.pool(1)?;
        let pool_w = bench.pool(w)?;
        let plain_w = bench.plain(w)?;
        per_process.push(bridge_1.steps_per_s / plain_1.steps_per_s);
        scaling.push(pool_w.steps_per_s / (w as f64 * pool_1.steps_per_s));
        versus_plain.push(pool_w.steps_per_s / plain_w.steps_per_s);
        println!(
            "{round:>5} {:>10.1} {:>10.1} {:>8.3} | {:>10.1} {:>10.1} {:>10.1} {:>8.3} {:>8.3}",
            plain_1.steps_per_s,
            bridge_1.steps_per_s,
            per_process[round - 1],
            pool_1.steps_per_s,
            pool_w.steps_per_s,
            plain_w.steps_per_s,
            scaling[round - 1],
            versus_plain[round - 1]
        );
    }
    println!(
        "median bridge / plain loop, one process each, side by side: {:.3}  (goal >= 0.97)",
        median(&mut per_process)
    );
    println!("median W workers / (W x one worker):                        {:.3}  (goal >= 0.90)", median(&mut scaling));
    println!("median W workers / W plain loops:                           {:.3}", median(&mut versus_plain));
    for &variant in &spec.train {
        let run = loaded.train.clone().unwrap_or_default();
        // The training layout: `train.workers` of the scenario (0: four per core), at most one
        // worker per environment.
        let workers = match run.run.workers {
            0 => 4 * cores,
            n => n,
        }
        .min(run.num_envs);
        let engine = GrfBench { envs_per_worker: run.num_envs.div_ceil(workers), ..bench.clone() };
        let (mut costs, mut shares, mut of_plain, mut overlapped) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for _ in 0..spec.rounds {
            let plain_w = bench.plain(w)?;
            let alone = engine.pool(workers)?;
            let measured = |collect: Collect| {
                let setting = LoopSetting {
                    threads: run.run.threads,
                    update_threads: None,
                    workers,
                    device: run.run.device,
                    num_envs: None,
                    collect,
                };
                let rows = crate::bench::train::measured_rows(&spec.scenario, variant, spec.updates, setting, &[])?;
                let mut rates: Vec<f64> = rows.iter().map(|r| r.number("steps_per_s")).collect();
                Ok::<_, anyhow::Error>((median(&mut rates), rows))
            };
            let (whole, rows) = measured(Collect::Serial)?;
            costs.push(1.0 - whole / alone.steps_per_s);
            // Within the same updates: the time outside the engines' `step`.
            let env: f64 = rows.iter().map(|r| r.number("env_s")).sum();
            let total: f64 = rows.iter().map(|r| r.number("collect_s") + r.number("update_s")).sum();
            shares.push(1.0 - env / total);
            of_plain.push(whole / plain_w.steps_per_s);
            // Only the PPO family collects beside its update.
            let beside = match variant.is_ppo() {
                true => measured(Collect::Overlap)?.0,
                false => f64::NAN,
            };
            overlapped.push(beside / plain_w.steps_per_s);
            println!(
                "train {} {}: {whole:.1} env steps/s = {:.3} of {w} plain loops ({:.1}); its {} envs on {workers} \
                 workers alone: {:.1} ({:+.1}%); time outside the engines in the same updates: {:.1}%; collecting \
                 beside the update: {beside:.1} = {:.3} of the plain loops",
                spec.scenario,
                variant.name(),
                of_plain[of_plain.len() - 1],
                plain_w.steps_per_s,
                workers * engine.envs_per_worker,
                alone.steps_per_s,
                -100.0 * costs[costs.len() - 1],
                100.0 * shares[shares.len() - 1],
                overlapped[overlapped.len() - 1]
            );
        }
        println!(
            "median {}: the training loop at {:.3} of {w} plain loops (goal >= 0.85); {:.1}% of each update outside \
             the engines (goal < 10%); {:.1}% slower than the pool alone; collecting beside the update \
             (ppo.collect = \"overlap\"): {:.3} of the plain loops (goal >= 0.9)",
            variant.name(),
            median(&mut of_plain),
            100.0 * median(&mut shares),
            100.0 * median(&mut costs),
            median(&mut overlapped)
        );
    }
    Ok(())
}

fn median(xs: &mut [f64]) -> f64 {
    xs.sort_by(f64::total_cmp);
    let n = xs.len();
    if n % 2 == 1 {
        xs[n / 2]
    } else {
        (xs[n / 2 - 1] + xs[n / 2]) / 2.0
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn reads_the_plain_loop_line() {
        assert_eq!(super::parse_plain("banner\n3000 10.0\n").unwrap(), 300.0);
        assert!(super::parse_plain("Traceback ...").is_err());
    }
}
