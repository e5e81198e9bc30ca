//! The `cos-grf` command line.

use std::path::PathBuf;

use anyhow::{bail, Result};
use clap::{Parser, Subcommand, ValueEnum};

use crate::algo::GroupChoice;
use crate::bench::cn::{self as cn_bench, BenchSpec};
use crate::config::Variant;
use crate::device::DeviceChoice;
use crate::env::cn::CnActions;
use crate::scenario::Scenario;
use crate::train::{self, checkpoint, RunConfig, Start};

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

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Train a variant on a scenario (`cos-grf scenarios` lists them).
    Train(TrainArgs),
    /// Evaluate a checkpoint on a scenario.
    Eval(EvalArgs),
    /// Train the grid of variants x seeds of a scenario (skips finished runs, resumes unfinished).
    Sweep {
        scenario: String,
        #[arg(long, value_delimiter = ',', default_value = "cos,mappo")]
        variants: Vec<Variant>,
        /// `A..B` (B excluded: `0..3` is seeds 0, 1 and 2) or a list, e.g. `0,3,7`.
        #[arg(long, default_value = "0..3")]
        seeds: String,
        /// Runs at a time, each its own process.
        #[arg(long, default_value_t = 1)]
        parallel: usize,
        /// Environment steps per run (default: the scenario's).
        #[arg(long)]
        steps: Option<u64>,
        /// Training options for every run, as `train --set`.
        #[arg(long = "set", value_name = "KEY=VALUE")]
        set: Vec<String>,
        /// The root of the run folders (OUT/SCENARIO/VARIANT/seedS).
        #[arg(long, default_value = "results/runs")]
        out: PathBuf,
        /// Where every run's learner runs (as `train --device`; runs side by side share it).
        #[arg(long)]
        device: Option<DeviceChoice>,
        /// Run the grid on a Ray cluster: its dashboard's address, e.g. `http://HEAD:8265`. The run
        /// folders (--out) and this binary must be at the same paths on every node.
        #[arg(long, value_name = "URL")]
        ray: Option<String>,
        /// With --ray: how many times a failed job is started again (resuming its checkpoint).
        #[arg(long, default_value_t = 1)]
        retries: usize,
        /// With --ray: a file holding the cluster's token (Ray's token authentication); by default
        /// RAY_AUTH_TOKEN or the file RAY_AUTH_TOKEN_PATH names, where set.
        #[arg(long, value_name = "FILE", requires = "ray")]
        ray_token_file: Option<PathBuf>,
    },
    /// Aggregate finished runs: end-step tables (CSV, Markdown), learning curves and group pictures (PNG).
    Report {
        /// Folders to search for run folders.
        #[arg(required = true)]
        dirs: Vec<PathBuf>,
        #[arg(long, default_value = "results/report")]
        out: PathBuf,
        /// A training option that differs between runs on purpose (a `table.key` path, e.g. vq.codebook_size or
        /// ppo.collect, or its old flat name): it joins the cells' keys; a number's final return is plotted against it.
        #[arg(long)]
        vs: Option<String>,
        /// Count runs still going (or stopped early) too, with their last evaluation as final:
        /// for watching a study. The table then says at which step each cell stands.
        #[arg(long)]
        include_unfinished: bool,
        /// Report the runs' greedy evaluations: `eval_greedy.csv` (written by runs trained with
        /// `--set run.eval_both=true`), or `eval.csv` for runs trained with `eval_greedy = true`.
        #[arg(long)]
        greedy: bool,
    },
    /// Benchmarks that print figures and ratios against peers measured in the same run.
    #[command(subcommand)]
    Bench(Bench),
    /// Print the training configuration `train` would run (TOML, a scenario's [train] table form),
    /// with the scenario's defaults and these flags applied.
    Config {
        /// A built-in scenario name or a path to a scenario .toml file.
        scenario: String,
        #[command(flatten)]
        overrides: Overrides,
    },
    /// List the built-in scenarios with their shapes.
    Scenarios,
    /// Check the set-up: libtorch, the embedded Python bound to .venv, the gfootball engine.
    Doctor,
    /// (internal) Host gfootball engines for a trainer, over stdin/stdout.
    #[command(name = "__grf-worker", hide = true)]
    GrfWorker {
        #[arg(long)]
        envs: usize,
        /// The scenario's [env] table, as TOML.
        #[arg(long)]
        config: String,
    },
}

#[derive(clap::Args, Debug)]
pub struct EvalArgs {
    /// The scenario to evaluate on (default: the one the checkpoint was trained on).
    #[arg(required_unless_present = "checkpoint")]
    scenario: Option<String>,
    /// A run folder, or its checkpoints/latest.safetensors.
    #[arg(long, required_unless_present = "random")]
    checkpoint: Option<PathBuf>,
    /// Evaluate uniformly random actions instead (the baseline), on the same episodes.
    #[arg(long, conflicts_with_all = ["checkpoint", "greedy"])]
    random: bool,
    #[arg(long, default_value_t = 100)]
    episodes: usize,
    /// Most likely actions instead of sampled ones (the default samples: the trained policy).
    #[arg(long)]
    greedy: bool,
    /// The evaluation seed (default: the run's eval_seed, 0 unless set).
    #[arg(long)]
    eval_seed: Option<u64>,
    /// Write episodes.csv (one row per episode) and summary.csv into this folder.
    #[arg(long)]
    out: Option<PathBuf>,
    /// With --out, also groups.csv: every agent's group and position at every step.
    #[arg(long, requires = "out")]
    trace: bool,
    /// Allow a checkpoint trained on another scenario of the same shapes (transfer).
    #[arg(long)]
    cross_scenario: bool,
    /// The groups the policy acts with (VQ variants): `learned`, `shuffle` (a random other
    /// entry for every agent at every step) or `fixed:K` (entry K for all). With a replacement
    /// the same episodes are also played with the learned groups, and both results are printed
    /// with the mean KL between the two action distributions: do the groups matter to the policy?
    #[arg(long, default_value = "learned", value_name = "learned|shuffle|fixed:K")]
    groups: GroupChoice,
    /// Where the policy runs (auto, cpu, cuda, cuda:N), whatever device it was trained on.
    #[arg(long, default_value = "auto")]
    device: DeviceChoice,
}

/// The flags that change a scenario's training configuration (`train`, `config`).
#[derive(clap::Args, Clone, Debug, Default, PartialEq)]
pub struct Overrides {
    #[arg(long, value_enum)]
    pub variant: Option<Variant>,
    #[arg(long)]
    pub seed: Option<u64>,
    /// Environment steps to train for (default: the scenario's); with --resume, the new total.
    #[arg(long)]
    pub steps: Option<u64>,
    /// Environments stepped together.
    #[arg(long)]
    pub num_envs: Option<usize>,
    /// libtorch intra-op threads for acting (default 1: with one thread a CN run is exactly
    /// reproducible; the update has its own `update_threads`).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Where the learner runs: auto (a CUDA device when libtorch sees one, else the CPU), cpu,
    /// cuda or cuda:N. Allowed with --resume: a run may move between devices.
    #[arg(long)]
    pub device: Option<DeviceChoice>,
    /// Evaluate every so many steps.
    #[arg(long)]
    pub eval_interval: Option<u64>,
    /// Episodes per evaluation.
    #[arg(long)]
    pub eval_episodes: Option<usize>,
    /// Set any training option, e.g. `--set ppo.epochs=15 --set cos.jump=0.5` (repeatable; a
    /// `table.key` path as in a scenario's [train.TABLE] tables, or an old flat name;
    /// `docs/settings.md` and `docs/families.md` list them, `cos-grf config` prints their values).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
}

impl Overrides {
    /// The training configuration `train` would run: the built-in defaults, then the scenario's
    /// [train] table, then these flags; validated.
    pub fn resolve(&self, scenario: &Scenario) -> Result<crate::config::TrainConfig> {
        let mut config = scenario.train.clone().unwrap_or_default();
        macro_rules! set {
            ($($flag:ident => $($field:ident).+),*) => { $(if let Some(v) = self.$flag { config.$($field).+ = v; })* };
        }
        set!(variant => variant, seed => seed, steps => total_steps, num_envs => num_envs, threads => run.threads,
             device => run.device, eval_interval => eval_interval, eval_episodes => eval_episodes);
        for assignment in &self.set {
            config = config.with_assignment(assignment)?;
        }
        crate::train::RunConfig::new(scenario.clone(), config.clone()).validate()?;
        Ok(config)
    }

    /// Whether any flag but `--steps` and `--device` (what `--resume` may change) is given.
    fn any_but_steps_and_device(&self) -> bool {
        Overrides { steps: None, device: None, set: self.set.clone(), ..*self } != Overrides::default()
    }
}

#[derive(clap::Args, Debug)]
pub struct TrainArgs {
    /// A built-in scenario name (3vs1, dcn-4, ...) or a path to a scenario .toml file.
    #[arg(required_unless_present = "resume")]
    pub scenario: Option<String>,
    #[command(flatten)]
    pub overrides: Overrides,
    /// Where the run writes (default results/runs/SCENARIO/VARIANT/seedSEED).
    #[arg(long, conflicts_with = "resume")]
    pub run_dir: Option<PathBuf>,
    /// Continue the run in this folder from its last checkpoint.
    #[arg(long)]
    pub resume: Option<PathBuf>,
    /// No progress bar, and no configuration printed at the start.
    #[arg(long)]
    pub quiet: bool,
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
    /// GRF bridge steps/s with random actions against a plain Python loop over the same
    /// scenario, 1 process each and then W each; with --train, the training loop against it.
    Grf {
        #[arg(long, default_value = "3vs1")]
        scenario: String,
        /// Worker processes of the parallel measurements (default: one per core).
        #[arg(long)]
        workers: Option<usize>,
        /// Environments each worker hosts.
        #[arg(long, default_value_t = 8)]
        envs_per_worker: usize,
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
        /// Times each comparison is repeated (the median ratio is reported).
        #[arg(long, default_value_t = 3)]
        rounds: usize,
        /// Stepping before each measured window (engines warm up, resets spread out).
        #[arg(long, default_value_t = 3.0)]
        warmup: f64,
        /// Also measure `train SCENARIO` for these variants (a few updates each) against the
        /// worker pool alone with the training batch.
        #[arg(long, value_delimiter = ',')]
        train: Vec<Variant>,
        /// Updates measured per variant with --train.
        #[arg(long, default_value_t = 3)]
        updates: u64,
    },
    /// Steps/s of the whole training loop per variant, with MAPPO's in the same run.
    Train {
        #[arg(long, value_delimiter = ',', default_value = "dcn-4,dcn-10,ccn-4")]
        scenarios: Vec<String>,
        #[arg(long, value_delimiter = ',', default_value = "cos,mappo")]
        variants: Vec<Variant>,
        /// Updates measured per configuration (after one warm-up update).
        #[arg(long, default_value_t = 5)]
        updates: u64,
        #[arg(long, default_value_t = 1)]
        threads: usize,
        /// libtorch threads of the update (default: each scenario's `update_threads`; 0 is one
        /// per core, which spins when other processes hold the cores).
        #[arg(long)]
        update_threads: Option<usize>,
        /// Environment counts to measure (default: each scenario's own).
        #[arg(long, value_delimiter = ',')]
        envs: Vec<usize>,
        /// Devices to measure, e.g. `cpu,cuda` (each row also gives its ratio to the CPU).
        #[arg(long, value_delimiter = ',', default_value = "cpu")]
        devices: Vec<DeviceChoice>,
        /// Then measure each CPU configuration again with this many other `cos-grf train` runs of
        /// it (at the scenario's defaults) beside it, started and stopped by the bench: the
        /// ratios to the solo figure say what sharing the machine costs.
        #[arg(long, default_value_t = 0)]
        beside: usize,
        /// Set any training option for every measured configuration, as `train --set`
        /// (repeatable).
        #[arg(long = "set", value_name = "KEY=VALUE")]
        set: Vec<String>,
        /// Measure every variant at each value of one setting, e.g. `--vs
        /// ddpg.train_every_steps=100,25`: each row also gives its ratio to the first value's.
        #[arg(long, value_name = "KEY=V1,V2")]
        vs: Option<crate::bench::train::VsSetting>,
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
        Command::Train(args) => run_train(args),
        Command::Eval(args) => match &args.checkpoint {
            Some(checkpoint) if !args.random => run_eval(&args, checkpoint),
            _ => run_random_eval(&args),
        },
        Command::Sweep {
            scenario,
            variants,
            seeds,
            parallel,
            steps,
            set,
            out,
            device,
            ray,
            retries,
            ray_token_file,
        } => {
            let seeds = crate::sweep::parse_seeds(&seeds)?;
            let ray = match ray {
                Some(address) => {
                    let token = crate::sweep::ray::RayOptions::token_from(ray_token_file.as_deref())?;
                    Some(crate::sweep::ray::RayOptions { address, retries, token })
                }
                None => None,
            };
            crate::sweep::SweepSpec { scenario, variants, seeds, parallel, steps, sets: set, out, device, ray }.run()
        }
        Command::Report { dirs, out, vs, include_unfinished, greedy } => {
            for path in crate::report::write(&dirs, &out, vs.as_deref(), include_unfinished, greedy)? {
                println!("wrote {}", path.display());
            }
            Ok(())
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
        Command::Bench(Bench::Grf { scenario, workers, envs_per_worker, seconds, warmup, rounds, train, updates }) => {
            crate::bench::grf::report(&crate::bench::grf::ReportSpec {
                scenario,
                workers,
                envs_per_worker,
                seconds,
                warmup_s: warmup,
                rounds,
                train,
                updates,
            })
        }
        Command::Bench(Bench::Train {
            scenarios,
            variants,
            updates,
            threads,
            update_threads,
            envs,
            devices,
            beside,
            set,
            vs,
        }) => crate::bench::train::TrainBench {
            scenarios,
            variants,
            envs,
            devices,
            updates,
            threads,
            update_threads,
            beside,
            sets: set,
            vs,
        }
        .run(),
        Command::Scenarios => {
            println!(
                "{:<20} {:>6} {:>8} {:>9} {:>12} {:>6}  description",
                "name", "agents", "obs dim", "state dim", "actions", "limit"
            );
            for name in Scenario::builtin_names() {
                let scenario = Scenario::load(name)?;
                let info = scenario.env.info();
                let actions = match info.action_space {
                    crate::env::ActionSpace::Discrete { n } => format!("{n} discrete"),
                    crate::env::ActionSpace::Continuous { dim, .. } => format!("{dim}-D real"),
                };
                println!(
                    "{name:<20} {:>6} {:>8} {:>9} {actions:>12} {:>6}  {}",
                    info.n_agents, info.obs_dim, info.state_dim, info.episode_limit, scenario.description
                );
            }
            Ok(())
        }
        Command::Config { scenario, overrides } => {
            let scenario = Scenario::load(&scenario)?;
            let config = overrides.resolve(&scenario)?;
            println!("# {}: the training configuration `cos-grf train` would run", scenario.name);
            print!("{}", config_toml(&config)?);
            Ok(())
        }
        Command::Doctor => doctor(),
        Command::GrfWorker { envs, config } => {
            let config: crate::scenario::GrfConfig = toml::from_str(&config)?;
            crate::env::grf::worker::serve(&config, envs)
        }
    }
}

fn run_train(args: TrainArgs) -> Result<()> {
    let start = match &args.resume {
        Some(dir) => {
            if args.overrides.any_but_steps_and_device() {
                bail!(
                    "--resume continues a run with its own configuration; only --steps (a new total) and --device may change"
                );
            }
            Start::Resume { dir: dir.clone(), total_steps: args.overrides.steps, device: args.overrides.device }
        }
        None => {
            let scenario = Scenario::load(args.scenario.as_deref().expect("clap requires it"))?;
            let config = args.overrides.resolve(&scenario)?;
            let dir = args.run_dir.clone().unwrap_or_else(|| train::default_run_dir(&scenario.name, &config));
            if !args.quiet {
                println!(
                    "# {} {} seed {}: the training configuration (also in {}/config.toml)",
                    scenario.name,
                    config.variant.name(),
                    config.seed,
                    dir.display()
                );
                print!("{}", config_toml(&config)?);
            }
            Start::Fresh { dir, run: Box::new(RunConfig::new(scenario, config)) }
        }
    };
    let summary = train::train(start, args.quiet)?;
    println!("run folder: {}", summary.dir.display());
    println!(
        "steps: {}  updates: {}  training episodes: {}  wall: {:.1} s",
        summary.meta.step, summary.meta.update, summary.meta.episodes, summary.meta.wall_s
    );
    for eval in summary.last_evals {
        let actions = if eval.greedy { "greedy" } else { "sampled" };
        println!("final evaluation ({} episodes, {actions}): {}", eval.episodes, eval.describe());
    }
    Ok(())
}

/// A training configuration as the `[train]` table of a scenario file.
fn config_toml(config: &crate::config::TrainConfig) -> Result<String> {
    #[derive(serde::Serialize)]
    struct Table<'a> {
        train: &'a crate::config::TrainConfig,
    }
    Ok(toml::to_string(&Table { train: config })?)
}

fn run_random_eval(args: &EvalArgs) -> Result<()> {
    let Some(name) = &args.scenario else {
        bail!("eval --random needs a scenario, e.g. `cos-grf eval dcn-4 --random`")
    };
    let scenario = Scenario::load(name)?;
    let config = scenario.train.clone().unwrap_or_default();
    let seed = args.eval_seed.unwrap_or(config.eval_seed);
    let results = train::random_episodes(&scenario, args.episodes, seed, &train::Hosting::of(&config, None))?;
    let what = format!("random actions on {}", scenario.name);
    let played = Played { what: &what, seed, step: 0, actions: "uniform random", entries: None };
    report_evaluation(args, &scenario, &played, &results)
}

/// What an evaluation reports on: the episodes of which policy, how they were played.
struct Played<'a> {
    what: &'a str,
    seed: u64,
    step: u64,
    actions: &'a str,
    /// The codebook's K, for the groups of traced episodes (VQ variants).
    entries: Option<usize>,
}

/// Prints the summary of evaluation episodes (with the groups of traced ones) and, with
/// `--out`, writes its files.
fn report_evaluation(
    args: &EvalArgs,
    scenario: &Scenario,
    played: &Played<'_>,
    results: &[train::rollout::Evaluated],
) -> Result<()> {
    let Played { what, seed, step, actions, entries } = *played;
    let row = train::summarise(step, &train::evaluation::stats(results), actions == "greedy");
    println!("{what}, {} episodes ({actions}, evaluation seed {seed}): {}", row.episodes, row.describe());
    // CN only, and empty unless the episodes were traced (`--trace`).
    let splits = train::evaluation::splits_of(scenario, results);
    if !splits.is_empty() {
        println!(
            "solved by how the agents started over their nearest landmarks: {}",
            train::evaluation::describe_splits(&splits)
        );
        for ends in splits.iter().filter_map(train::evaluation::describe_unsolved_ends) {
            println!("  {ends}");
        }
    }
    if let Some(labels) = entries.and_then(|k| train::group_measures::group_labels(&scenario.env, results, k)) {
        println!("{}", labels.describe());
    }
    if let Some(dir) = &args.out {
        let greedy = actions == "greedy";
        let files = train::evaluation::EvaluationFiles { dir, scenario, seed, step, greedy, entries };
        train::evaluation::write_evaluation(&files, results, &splits)?;
        println!("wrote {}", dir.display());
    }
    Ok(())
}

fn run_eval(args: &EvalArgs, checkpoint_path: &std::path::Path) -> Result<()> {
    let dir = checkpoint::run_dir_of(checkpoint_path);
    let mut run = RunConfig::read(&dir)?;
    let scenario = match &args.scenario {
        Some(name) => Scenario::load(name)?,
        None => run.scenario.clone(),
    };
    let meta = checkpoint::load_meta(&dir)?;
    if meta.scenario != scenario.name && !args.cross_scenario {
        bail!(
            "the checkpoint in {} was trained on {}, not {}: evaluate it with `cos-grf eval {} --checkpoint {}`, or pass --cross-scenario to evaluate it on {} anyway",
            dir.display(),
            meta.scenario,
            scenario.name,
            meta.scenario,
            dir.display(),
            scenario.name
        );
    }
    let info = scenario.env.info();
    if info != meta.env_info {
        bail!(
            "the checkpoint in {} was trained on {} ({} agents, obs {}, state {}, {:?}); scenario {} has {} agents, obs {}, state {}, {:?}",
            dir.display(),
            meta.scenario,
            meta.env_info.n_agents,
            meta.env_info.obs_dim,
            meta.env_info.state_dim,
            meta.env_info.action_space,
            scenario.name,
            info.n_agents,
            info.obs_dim,
            info.state_dim,
            info.action_space
        );
    }
    // Before libtorch first looks for CUDA (see `device`).
    let device = args.device.resolve()?;
    tch::set_num_threads(run.train.run.threads as i32);
    let mut learner = train::Learner::new(&meta.env_info, &run.train, device)?;
    learner.load(&dir, false)?;
    if let Some(seed) = args.eval_seed {
        run.train.eval_seed = seed;
    }
    let greedy = args.greedy;
    let entries = learner.actor().group_count();
    match (args.groups, entries) {
        (GroupChoice::Learned, _) => {}
        (_, None) => bail!(
            "--groups {} replaces a VQ variant's groups, and {} has none: evaluate a cos, cos-no-gcp or cos-no-ggp run",
            args.groups,
            meta.variant.name()
        ),
        (GroupChoice::Fixed(k), Some(entries)) if k >= entries => {
            bail!("--groups fixed:{k}: this codebook has {entries} entries, 0 to {}", entries - 1)
        }
        _ => {}
    }
    let spec = train::evaluation::EpisodeSpec { episodes: args.episodes, greedy, step: meta.step, trace: args.trace };
    // Every play of the episodes draws the same action noise, whatever the groups.
    let play = |groups, spec: &train::evaluation::EpisodeSpec| {
        crate::seeding::seed_torch(run.train.eval_seed, crate::seeding::Stream::EvalActions, 0);
        let played = train::evaluation::run_episodes_with_groups(&scenario, learner.actor(), &run.train, spec, groups)?;
        train::evaluation::warn_of_losses(played.lost_episodes);
        anyhow::Ok(played.episodes)
    };
    let actions = if greedy { "greedy" } else { "sampled" };
    let what = format!("{} on {} after {} steps", meta.variant.name(), scenario.name, meta.step);
    let entries = entries.map(|k| k as usize);
    let seed = run.train.eval_seed;
    if args.groups == GroupChoice::Learned {
        let results = play(GroupChoice::Learned, &spec)?;
        let played = Played { what: &what, seed, step: meta.step, actions, entries };
        return report_evaluation(args, &scenario, &played, &results);
    }
    let learned = play(GroupChoice::Learned, &train::evaluation::EpisodeSpec { trace: false, ..spec })?;
    let learned_row = train::summarise(meta.step, &train::evaluation::stats(&learned), greedy);
    println!("{what}, learned groups, {} episodes ({actions}): {}", learned_row.episodes, learned_row.describe());
    let replaced = play(args.groups, &spec)?;
    let what = format!("{what}, groups {}", args.groups);
    let played = Played { what: &what, seed, step: meta.step, actions, entries };
    report_evaluation(args, &scenario, &played, &replaced)?;
    let replaced_row = train::summarise(meta.step, &train::evaluation::stats(&replaced), greedy);
    println!("{}", describe_group_cost(&learned_row, &replaced_row, &replaced, args.groups));
    Ok(())
}

/// What replacing the groups cost: the change of end step, and of win rate (GRF) or solved share
/// (CN), and the mean KL between the two action distributions.
fn describe_group_cost(
    learned: &train::EvalRow,
    replaced: &train::EvalRow,
    episodes: &[train::rollout::Evaluated],
    groups: GroupChoice,
) -> String {
    let kls: Vec<f64> = episodes.iter().filter_map(|e| e.group_kl).collect();
    let kl = if kls.is_empty() { f64::NAN } else { kls.iter().sum::<f64>() / kls.len() as f64 };
    let success = if learned.goals_for_mean.is_some() { "win rate" } else { "solved" };
    format!(
        "groups {groups} against learned: end step {:+.2}, {success} {:+.0} points; mean KL(learned || {groups}) {kl:.4} nats per agent-step",
        replaced.end_step_mean - learned.end_step_mean,
        100.0 * (replaced.success_rate - learned.success_rate)
    )
}

fn doctor() -> Result<()> {
    let a = tch::Tensor::ones([64, 64], (tch::Kind::Float, tch::Device::Cpu));
    let sum = a.matmul(&a).sum(tch::Kind::Float).double_value(&[]);
    if sum != 64.0 * 64.0 * 64.0 {
        bail!("libtorch computed a wrong matmul ({sum})");
    }
    println!("libtorch: ok (intra-op threads: {})", tch::get_num_threads());
    println!("openmp: {}", crate::threads::describe_wait_policy());
    println!("devices: {}", crate::device::describe());
    let facts = crate::python::describe()?;
    for (key, value) in &facts {
        println!("python.{key}: {value}");
    }
    if facts.get("engine").map(String::as_str) != Some("ok") {
        bail!("the gfootball engine does not import in the venv: {}", crate::python::SETUP_HINT);
    }
    Ok(())
}
