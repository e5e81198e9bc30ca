//! The `cos-grf` command line.

use std::path::PathBuf;

use anyhow::{bail, Result};
use clap::{Parser, Subcommand, ValueEnum};

use crate::bench::cn::{self as cn_bench, BenchSpec};
use crate::env::cn::{CnActions, CnVecEnv};
use crate::env::VecEnv;
use crate::scenario::{EnvConfig, Scenario};

#[derive(Parser, Debug)]
#[command(
    name = "cos-grf",
    version,
    about = "CoS and its MARL baselines on Google Research Football and cooperative navigation"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

/// The learners, all from one code path (see `method.md`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Variant {
    /// The full method: group consensus (VQ), GCP and GGP.
    Cos,
    /// The baseline: GGP without the consensus, no VQ module, no GCP.
    Mappo,
    /// Ablation without the group consensus policy.
    CosNoGcp,
    /// Ablation without the group-guided policy.
    CosNoGgp,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Train a variant on a scenario (`cos-grf scenarios` lists them).
    Train {
        /// A built-in scenario name (3vs1, dcn-4, ...) or a path to a scenario .toml file.
        scenario: String,
        #[arg(long, value_enum, default_value_t = Variant::Cos)]
        variant: Variant,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Environment steps to train for (default: the scenario's).
        #[arg(long)]
        steps: Option<u64>,
    },
    /// Evaluate a checkpoint on a scenario.
    Eval {
        scenario: String,
        #[arg(long)]
        checkpoint: PathBuf,
        #[arg(long, default_value_t = 100)]
        episodes: usize,
    },
    /// Benchmarks that print figures and ratios against peers measured in the same run.
    #[command(subcommand)]
    Bench(Bench),
    /// List the built-in scenarios with their shapes.
    Scenarios,
    /// Check the set-up: libtorch, the embedded Python bound to .venv, the gfootball engine.
    Doctor,
}

#[derive(Subcommand, Debug)]
pub enum Bench {
    /// CN environment steps/s with random actions, against mpe2 and VMAS.
    Cn {
        /// Agent counts (2n agents for n landmarks).
        #[arg(long, value_delimiter = ',', default_value = "4,6,10")]
        agents: Vec<usize>,
        /// Batch sizes (environments stepped together).
        #[arg(long, value_delimiter = ',', default_value = "1,64,1024")]
        batches: Vec<usize>,
        #[arg(long, value_enum, default_value_t = ActionKind::Discrete)]
        actions: ActionKind,
        /// Seconds measured per configuration.
        #[arg(long, default_value_t = 1.0)]
        seconds: f64,
        /// The benchmark venv's Python, with mpe2 and vmas (`make bench-venv` makes it).
        #[arg(long)]
        peers: Option<PathBuf>,
        /// Also write every row to this CSV file.
        #[arg(long)]
        csv: Option<PathBuf>,
    },
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum ActionKind {
    Discrete,
    Continuous,
}

impl From<ActionKind> for CnActions {
    fn from(kind: ActionKind) -> Self {
        match kind {
            ActionKind::Discrete => CnActions::Discrete,
            ActionKind::Continuous => CnActions::Continuous,
        }
    }
}

pub fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Train { scenario, .. } => {
            let scenario = Scenario::load(&scenario)?;
            match scenario.env {
                EnvConfig::Cn(_) => bail!("training is not built yet: the CoS/MAPPO learner is the next piece of work (scenario {} is valid)", scenario.name),
                EnvConfig::Grf(_) => bail!(
                    "GRF training is not built yet: it needs the learner and the gfootball bridge, neither of which exists yet (scenario {} is valid)",
                    scenario.name
                ),
            }
        }
        Command::Eval { scenario, .. } => {
            let scenario = Scenario::load(&scenario)?;
            bail!(
                "evaluation is not built yet: there is no learner to make checkpoints (scenario {} is valid)",
                scenario.name
            )
        }
        Command::Bench(Bench::Cn { agents, batches, actions, seconds, peers, csv }) => {
            let spec = BenchSpec { agents, batches, actions: actions.into(), seconds };
            spec.validate()?;
            let mut rows = Vec::new();
            for &a in &spec.agents {
                for &b in &spec.batches {
                    let row = cn_bench::measure_native(a, b, spec.actions, spec.seconds)?;
                    eprintln!("cos-grf  agents {a:>2} batch {b:>4}: {:>12.0} env steps/s", row.env_steps_per_s);
                    rows.push(row);
                }
            }
            if let Some(python) = peers {
                rows.extend(cn_bench::measure_peers(&python, &spec)?);
            }
            print!("{}", cn_bench::render_table(&spec, &rows));
            if let Some(path) = csv {
                cn_bench::write_csv(&path, &rows)?;
            }
            Ok(())
        }
        Command::Scenarios => {
            println!(
                "{:<20} {:>6} {:>8} {:>9} {:>12} {:>6}  description",
                "name", "agents", "obs dim", "state dim", "actions", "limit"
            );
            for name in Scenario::builtin_names() {
                let scenario = Scenario::load(name)?;
                match &scenario.env {
                    EnvConfig::Cn(cn) => {
                        let env = CnVecEnv::new(cn.clone(), 1, 0)?;
                        let info = env.info();
                        let actions = match info.action_space {
                            crate::env::ActionSpace::Discrete { n } => format!("{n} discrete"),
                            crate::env::ActionSpace::Continuous { dim, .. } => format!("{dim}-D real"),
                        };
                        println!(
                            "{name:<20} {:>6} {:>8} {:>9} {actions:>12} {:>6}  {}",
                            info.n_agents, info.obs_dim, info.state_dim, info.episode_limit, scenario.description
                        );
                    }
                    EnvConfig::Grf(grf) => {
                        println!(
                            "{name:<20} {:>6} {:>8} {:>9} {:>12} {:>6}  {}",
                            grf.controlled_players, 115, "-", "19 discrete", "-", scenario.description
                        )
                    }
                }
            }
            Ok(())
        }
        Command::Doctor => doctor(),
    }
}

fn doctor() -> Result<()> {
    let a = tch::Tensor::ones([64, 64], (tch::Kind::Float, tch::Device::Cpu));
    let sum = a.matmul(&a).sum(tch::Kind::Float).double_value(&[]);
    if sum != 64.0 * 64.0 * 64.0 {
        bail!("libtorch computed a wrong matmul ({sum})");
    }
    println!(
        "libtorch: ok (cuda available: {}, intra-op threads: {})",
        tch::Cuda::is_available(),
        tch::get_num_threads()
    );
    let facts = crate::python::describe()?;
    for (key, value) in &facts {
        println!("python.{key}: {value}");
    }
    if facts.get("engine").map(String::as_str) != Some("ok") {
        bail!("the gfootball engine does not import in the venv: {}", crate::python::SETUP_HINT);
    }
    Ok(())
}
