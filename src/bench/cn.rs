//! CN environment throughput under random actions, against the particle-world peers measured in
//! the same run (`scripts/bench/cn_peers.py` in the benchmark venv).

use std::{
    io::Write,
    path::Path,
    process::{Command, Stdio},
    time::{Duration, Instant},
};

use anyhow::{bail, Context, Result};
use rand::RngExt;
use serde::{Deserialize, Serialize};

use crate::env::{
    cn::{CnActions, CnConfig, CnVecEnv, OnSolved},
    Actions, StepBuffers, VecEnv,
};
use crate::seeding::{self, Stream};

/// The peer script, embedded so the binary can run it from anywhere.
const PEERS_SCRIPT: &str = include_str!("../../scripts/bench/cn_peers.py");
/// Distinct random action buffers cycled through, so that drawing actions is not measured.
const ACTION_POOL: usize = 16;

/// One measured configuration of one implementation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Throughput {
    pub implementation: String,
    pub agents: usize,
    pub batch: usize,
    pub env_steps_per_s: f64,
    pub agent_steps_per_s: f64,
    /// How the peer was run (threads, version); empty for ours.
    pub note: String,
}

#[derive(Clone, Debug)]
pub struct BenchSpec {
    pub agents: Vec<usize>,
    pub batches: Vec<usize>,
    pub actions: CnActions,
    /// Measured time per configuration (after a tenth of it as warm-up).
    pub seconds: f64,
}

impl BenchSpec {
    pub fn validate(&self) -> Result<()> {
        if let Some(a) = self.agents.iter().find(|&&a| a < 2 || a % 2 == 1) {
            bail!("--agents {a}: CN has 2n agents for n landmarks, so the count must be even and at least 2");
        }
        if self.batches.contains(&0) {
            bail!("--batches: a batch needs at least one environment");
        }
        if !(self.seconds > 0.0 && self.seconds.is_finite()) {
            bail!("--seconds {}: must be a positive number", self.seconds);
        }
        Ok(())
    }
}

/// Steps a native CN batch with random actions for `seconds` and reports its throughput.
pub fn measure_native(agents: usize, batch: usize, actions: CnActions, seconds: f64) -> Result<Throughput> {
    let config = CnConfig::new(agents / 2, actions, OnSolved::End);
    let mut env = CnVecEnv::new(config, batch, 0)?;
    let mut out = StepBuffers::new(env.info(), batch);
    env.reset(&mut out)?;
    let mut rng = seeding::rng(0, Stream::Bench, 0);
    let len = batch * agents;
    let discrete: Vec<Vec<i64>> =
        (0..ACTION_POOL).map(|_| (0..len).map(|_| rng.random_range(0..5)).collect()).collect();
    let continuous: Vec<Vec<f32>> =
        (0..ACTION_POOL).map(|_| (0..2 * len).map(|_| rng.random_range(-1.0..1.0)).collect()).collect();
    let mut run_for = |duration: Duration| -> Result<(u64, Duration)> {
        let start = Instant::now();
        let mut steps = 0u64;
        while start.elapsed() < duration {
            for k in 0..ACTION_POOL {
                let a = match actions {
                    CnActions::Discrete => Actions::Discrete(&discrete[k]),
                    CnActions::Continuous => Actions::Continuous(&continuous[k]),
                };
                env.step(a, &mut out)?;
            }
            steps += ACTION_POOL as u64;
        }
        Ok((steps, start.elapsed()))
    };
    run_for(Duration::from_secs_f64(seconds / 10.0))?;
    let (steps, elapsed) = run_for(Duration::from_secs_f64(seconds))?;
    let env_steps_per_s = (steps * batch as u64) as f64 / elapsed.as_secs_f64();
    Ok(Throughput {
        implementation: "cos-grf".into(),
        agents,
        batch,
        env_steps_per_s,
        agent_steps_per_s: env_steps_per_s * agents as f64,
        note: "1 thread".into(),
    })
}

/// Runs the peer script with `python` (the benchmark venv's) and reads its rows.
pub fn measure_peers(python: &Path, spec: &BenchSpec) -> Result<Vec<Throughput>> {
    if !python.exists() {
        bail!("the benchmark venv's Python {} does not exist: run `make bench-venv` first", python.display());
    }
    let join = |v: &[usize]| v.iter().map(|x| x.to_string()).collect::<Vec<_>>().join(",");
    let actions = match spec.actions {
        CnActions::Discrete => "discrete",
        CnActions::Continuous => "continuous",
    };
    let mut child = Command::new(python)
        .args(["-", "--agents", &join(&spec.agents), "--batches", &join(&spec.batches)])
        .args(["--actions", actions, "--seconds", &spec.seconds.to_string()])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .with_context(|| format!("cannot run {}", python.display()))?;
    child.stdin.take().expect("piped stdin").write_all(PEERS_SCRIPT.as_bytes())?;
    let output = child.wait_with_output()?;
    if !output.status.success() {
        bail!("the peer benchmark failed ({}); see its messages above", output.status);
    }
    let mut reader = csv::Reader::from_reader(output.stdout.as_slice());
    reader.deserialize().map(|row| row.context("unreadable row from the peer benchmark")).collect()
}

/// The side-by-side table: ours, each peer, and ours divided by each peer.
pub fn render_table(spec: &BenchSpec, rows: &[Throughput]) -> String {
    let find = |name: &str, agents, batch| {
        rows.iter()
            .find(|r| r.implementation == name && r.agents == agents && r.batch == batch)
            .map(|r| r.env_steps_per_s)
    };
    let mut peers: Vec<&str> = Vec::new();
    for row in rows.iter().filter(|r| r.implementation != "cos-grf") {
        if !peers.contains(&row.implementation.as_str()) {
            peers.push(&row.implementation);
        }
    }
    let mut header = format!("{:>6} {:>6} {:>14} {:>14}", "agents", "batch", "env steps/s", "agent steps/s");
    for p in &peers {
        header += &format!(" {:>14} {:>10}", format!("{p} env/s"), format!("x {p}"));
    }
    let mut table = String::new();
    table += &format!("CN throughput, {:?} actions, random actions, one thread each\n", spec.actions);
    table += &header;
    table.push('\n');
    for &agents in &spec.agents {
        for &batch in &spec.batches {
            let ours = find("cos-grf", agents, batch);
            let fmt = |x: Option<f64>| x.map_or("-".to_string(), |v| format!("{v:.0}"));
            table += &format!("{agents:>6} {batch:>6} {:>14} {:>14}", fmt(ours), fmt(ours.map(|v| v * agents as f64)));
            for p in &peers {
                let theirs = find(p, agents, batch);
                let ratio = match (ours, theirs) {
                    (Some(o), Some(t)) if t > 0.0 => format!("{:.1}", o / t),
                    _ => "-".into(),
                };
                table += &format!(" {:>14} {:>10}", fmt(theirs), ratio);
            }
            table.push('\n');
        }
    }
    for p in &peers {
        if let Some(r) = rows.iter().find(|r| r.implementation == *p) {
            table += &format!("{p}: {}\n", r.note);
        }
    }
    table
}

/// Writes every row as CSV (atomically).
pub fn write_csv(path: &Path, rows: &[Throughput]) -> Result<()> {
    let mut writer = csv::Writer::from_writer(Vec::new());
    for row in rows {
        writer.serialize(row)?;
    }
    crate::io::write_atomic(path, &writer.into_inner()?)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(implementation: &str, agents: usize, batch: usize, rate: f64) -> Throughput {
        Throughput {
            implementation: implementation.into(),
            agents,
            batch,
            env_steps_per_s: rate,
            agent_steps_per_s: rate * agents as f64,
            note: format!("{implementation} note"),
        }
    }

    #[test]
    fn the_table_has_one_column_pair_per_peer_and_the_right_ratios() {
        let spec = BenchSpec { agents: vec![4], batches: vec![1, 64], actions: CnActions::Discrete, seconds: 1.0 };
        let rows = [
            row("cos-grf", 4, 1, 1000.0),
            row("cos-grf", 4, 64, 8000.0),
            row("mpe2", 4, 1, 10.0),
            row("vmas", 4, 1, 400.0),
            row("mpe2", 4, 64, 20.0),
            row("vmas", 4, 64, 1600.0),
        ];
        let table = render_table(&spec, &rows);
        let lines: Vec<_> = table.lines().collect();
        assert_eq!(lines[1].matches("x mpe2").count(), 1, "{table}");
        assert_eq!(lines[1].matches("x vmas").count(), 1, "{table}");
        let first: Vec<_> = lines[2].split_whitespace().collect();
        assert_eq!(first, ["4", "1", "1000", "4000", "10", "100.0", "400", "2.5"], "{table}");
        let second: Vec<_> = lines[3].split_whitespace().collect();
        assert_eq!(second, ["4", "64", "8000", "32000", "20", "400.0", "1600", "5.0"], "{table}");
        assert!(table.contains("mpe2: mpe2 note") && table.contains("vmas: vmas note"), "{table}");
    }
}
