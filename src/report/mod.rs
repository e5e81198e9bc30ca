//! `cos-grf report RESULTS_DIR...`: finished runs aggregated into the paper's table form and
//! learning curves, plus pictures of the learned groups.
//!
//! Every run folder (a `config.toml`) under the given directories is read. Runs are grouped by
//! scenario and variant; within a group, runs must share every setting but the seed (and the
//! settings that do not change what is learned: threads, workers, timeouts). A run that is
//! unfinished, has no evaluation, repeats a seed, or differs in its settings is reported and left
//! out, never averaged in. With `--vs KEY`, KEY may differ too and becomes the x axis of a
//! study (final return against KEY). Each run's `eval.csv` is read; with `--greedy`, its greedy
//! evaluations instead: `eval.csv` for a run trained with `eval_greedy`, otherwise
//! `eval_greedy.csv` (written with `eval_both`, or put together from `eval --greedy --out`
//! summaries); a run with neither is left out, and said so.
//!
//! Files written into the output folder (atomically):
//! - `end_steps.csv`: `scenario, variant, vs, runs, seeds, step, end_step_mean, end_step_std,
//!   return_mean, return_std, success_mean, success_std, goals_for_mean, goals_against_mean`
//!   (means and population standard deviations across seeds of each run's final evaluation);
//! - `end_steps.md`: rows scenarios, columns variants, cells mean +/- std of end steps (and the
//!   win rate on GRF), then what was left out and why, then CoS against MAPPO and the first
//!   evaluation at which each run reached the paper's end step (see [`compare`]);
//! - `comparison.csv`: `scenario, metric, a, b, runs_a, runs_b, mean_a, mean_b, difference, low,
//!   high, df`: `a - b` of each metric's final values with its 95% Welch interval, for every pair
//!   of variants of a scenario and, with `--vs`, every value of the key against the smallest;
//! - `curves_SCENARIO_end_step.png`, `curves_SCENARIO_return.png` (and `_win_rate` on GRF):
//!   the evaluation curves, mean across seeds with a 95% confidence band (Student t);
//! - `vs_KEY_SCENARIO.png` with `--vs KEY`;
//! - `training_SCENARIO_success.png`, `training_SCENARIO_return.png`: the training episodes'
//!   curves from `train.csv`, and `groups_SCENARIO_codebook_perplexity.png`,
//!   `groups_SCENARIO_one_group_share.png` for the cells with groups;
//! - `groups/SCENARIO_VARIANT_seedS_embeddings.png` (PCA of the group embeddings, coloured by
//!   group) and `..._episode.png` (the final traced episode, agents coloured by group).

pub mod compare;
pub mod pca;
pub mod plot;
pub mod student_t;
pub mod tsne;
pub mod vs;

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde::Serialize;
pub use vs::VsValue;

use crate::config::{TrainConfig, Variant};
use crate::scenario::EnvConfig;
use crate::train::evaluation::GroupRow;
use crate::train::{checkpoint, read_csv, write_csv, EvalRow, RunConfig};

/// A number read off an evaluation row (end step, return, success rate).
pub type Metric = fn(&EvalRow) -> f64;

/// One run folder as read.
#[derive(Clone, Debug)]
pub struct Run {
    pub dir: PathBuf,
    pub config: RunConfig,
    pub finished: bool,
    pub step: u64,
    pub evals: Vec<EvalRow>,
    /// The value of the `--vs` key, if any.
    pub vs: Option<VsValue>,
}

/// Why a run was left out.
#[derive(Clone, Debug, PartialEq)]
pub struct Problem {
    pub dir: PathBuf,
    pub why: String,
}

/// One cell of the table.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Cell {
    pub scenario: String,
    pub variant: String,
    /// The `--vs` key's value (empty without it).
    pub vs: Option<VsValue>,
    pub runs: usize,
    pub seeds: String,
    /// The step of the final evaluation.
    pub step: u64,
    pub end_step_mean: f64,
    pub end_step_std: f64,
    pub return_mean: f64,
    pub return_std: f64,
    pub success_mean: f64,
    pub success_std: f64,
    pub goals_for_mean: Option<f64>,
    pub goals_against_mean: Option<f64>,
}

/// Everything a report is made of.
#[derive(Debug)]
pub struct Aggregate {
    pub cells: Vec<Cell>,
    /// The runs in each cell, in the cells' order.
    pub members: Vec<Vec<Run>>,
    pub problems: Vec<Problem>,
}

/// What must agree between the runs of one cell: what they learn, but for the seed (and the
/// `--vs` key).
fn comparable(config: &TrainConfig, vs: Option<&str>) -> Result<toml::Table> {
    let mut table = config.learning_settings()?;
    table.remove("seed");
    for path in vs.map(TrainConfig::paths).unwrap_or_default() {
        table.remove(&path);
    }
    Ok(table)
}

/// The value of `key` (a `table.key` path or an old flat name) in a run's configuration: a
/// number (`vq.codebook_size = 0` reads as the number of agents it stands for, a switch as 0 or
/// 1) or a choice's name.
fn key_value(run: &RunConfig, key: &str, n_agents: usize) -> Result<VsValue> {
    let path = TrainConfig::paths(key).swap_remove(0);
    if path == "vq.codebook_size" {
        return Ok(VsValue::Number(run.train.vq.codebook_entries(n_agents) as f64));
    }
    match run.train.value_at(&path)? {
        Some(toml::Value::Integer(i)) => Ok(VsValue::Number(i as f64)),
        Some(toml::Value::Float(f)) => Ok(VsValue::Number(f)),
        // A switch (`ppo.layer_norm`, `ppo.input_norm`) is a study of two cells: 0 off, 1 on.
        Some(toml::Value::Boolean(on)) => Ok(VsValue::Number(f64::from(u8::from(on)))),
        Some(toml::Value::String(choice)) => Ok(VsValue::Choice(choice)),
        Some(other) => bail!("--vs {key}: its values ({other}) are neither numbers nor choices"),
        None => bail!("--vs {key}: not a training option (a `table.key` path, e.g. ppo.epochs)"),
    }
}

/// The value a study of `key` compares the others against: for a choice, the default
/// configuration's (`ppo.collect`: `serial`), where it is a choice.
pub fn default_choice(key: &str) -> Option<VsValue> {
    let path = TrainConfig::paths(key).swap_remove(0);
    match TrainConfig::default().value_at(&path) {
        Ok(Some(toml::Value::String(choice))) => Some(VsValue::Choice(choice)),
        _ => None,
    }
}

/// Finds every run folder under `roots`, root by root (in order; sorted within each), so that
/// where a seed appears twice in a cell, the first root given wins.
pub fn find_runs(roots: &[PathBuf], vs: Option<&str>, greedy: bool) -> Result<(Vec<Run>, Vec<Problem>)> {
    let mut dirs = Vec::new();
    for root in roots {
        if !root.exists() {
            bail!("{} does not exist", root.display());
        }
        let mut found = Vec::new();
        walk(root, &mut found)?;
        found.sort();
        dirs.extend(found);
    }
    let (mut runs, mut problems) = (Vec::new(), Vec::new());
    for dir in dirs {
        match read_run(&dir, vs, greedy) {
            Ok(run) => runs.push(run),
            Err(e) => problems.push(Problem { dir, why: format!("unreadable: {e:#}") }),
        }
    }
    Ok((runs, problems))
}

fn walk(dir: &Path, found: &mut Vec<PathBuf>) -> Result<()> {
    if dir.join("config.toml").exists() {
        found.push(dir.to_path_buf());
        return Ok(());
    }
    for entry in std::fs::read_dir(dir).with_context(|| format!("cannot read {}", dir.display()))? {
        let path = entry?.path();
        if path.is_dir() {
            walk(&path, found)?;
        }
    }
    Ok(())
}

fn read_run(dir: &Path, vs: Option<&str>, greedy: bool) -> Result<Run> {
    let config = RunConfig::read(dir)?;
    let meta = checkpoint::exists(dir).then(|| checkpoint::described(dir)).transpose()?;
    let evals = read_csv::<EvalRow>(&dir.join(eval_file(dir, &config.train, greedy)?))?;
    let n_agents = config.scenario.env.info().n_agents;
    let vs = vs.map(|key| key_value(&config, key, n_agents)).transpose()?;
    Ok(Run {
        dir: dir.to_path_buf(),
        finished: meta.as_ref().is_some_and(|m| m.finished),
        step: meta.map_or(0, |m| m.step),
        config,
        evals,
        vs,
    })
}

/// The file of a run's evaluations to report: `eval.csv`, or with `greedy` the one that holds
/// its greedy evaluations.
fn eval_file(dir: &Path, config: &TrainConfig, greedy: bool) -> Result<&'static str> {
    let greedy = greedy || config.eval_greedy;
    let name = crate::train::evaluation::eval_file(config, greedy);
    if greedy != config.eval_greedy && !dir.join(name).exists() {
        bail!(
            "no greedy evaluations ({name}): train with `--set run.eval_both=true`, or evaluate \
             its checkpoints with `cos-grf eval --checkpoint DIR --greedy --out OUT`"
        );
    }
    Ok(name)
}

/// Groups runs into cells, leaving out (and reporting) what does not belong.
/// Groups `runs` into cells. Unfinished runs are left out unless `include_unfinished` (a study
/// still going, or stopped early): then their last evaluation counts as their final one.
pub fn aggregate(
    runs: Vec<Run>,
    mut problems: Vec<Problem>,
    vs: Option<&str>,
    include_unfinished: bool,
) -> Result<Aggregate> {
    let mut groups: BTreeMap<(String, String, Option<VsValue>), Vec<Run>> = BTreeMap::new();
    for run in runs {
        if !run.finished && !include_unfinished {
            let total = run.config.train.total_steps;
            problems.push(Problem { dir: run.dir.clone(), why: format!("unfinished ({} of {total} steps)", run.step) });
            continue;
        }
        if run.evals.is_empty() {
            problems.push(Problem { dir: run.dir.clone(), why: "finished but has no evaluation".into() });
            continue;
        }
        // Cells are keyed by the --vs value too.
        let key = (run.config.scenario_name.clone(), run.config.train.variant.name().to_string(), run.vs.clone());
        groups.entry(key).or_default().push(run);
    }
    let (mut cells, mut members) = (Vec::new(), Vec::new());
    for ((scenario, variant, _), group) in groups {
        // The reference settings are those most runs of the cell share.
        let keys: Vec<toml::Table> = group.iter().map(|r| comparable(&r.config.train, vs)).collect::<Result<_>>()?;
        let reference =
            keys.iter().max_by_key(|k| keys.iter().filter(|o| o == k).count()).cloned().expect("a cell has runs");
        // The environment must agree; a scenario file's training defaults and notes are
        // already in the resolved settings or say nothing about what is learned.
        let reference_env =
            group[keys.iter().position(|k| *k == reference).expect("present")].config.scenario.env.clone();
        let mut kept: Vec<Run> = Vec::new();
        for (run, key) in group.into_iter().zip(keys) {
            if key != reference || run.config.scenario.env != reference_env {
                let fields: Vec<String> = key
                    .iter()
                    .filter(|(k, v)| reference.get(*k) != Some(v))
                    .map(|(k, v)| format!("{k} = {v}"))
                    .collect();
                let why = if fields.is_empty() { "its environment".to_string() } else { fields.join(", ") };
                problems.push(Problem {
                    dir: run.dir.clone(),
                    why: format!("mismatched: other settings than the other {scenario} {variant} runs ({why})"),
                });
            } else if kept.iter().any(|k| k.config.train.seed == run.config.train.seed) {
                problems.push(Problem {
                    dir: run.dir.clone(),
                    why: format!("repeats seed {} of another run in its cell", run.config.train.seed),
                });
            } else {
                kept.push(run);
            }
        }
        let finals: Vec<&EvalRow> = kept.iter().map(|r| r.evals.last().expect("checked")).collect();
        let col =
            |f: &dyn Fn(&EvalRow) -> f64| crate::train::mean_std(&finals.iter().map(|e| f(e)).collect::<Vec<_>>());
        let opt = |f: &dyn Fn(&EvalRow) -> Option<f64>| {
            let v: Vec<f64> = finals.iter().filter_map(|e| f(e)).collect();
            (!v.is_empty()).then(|| crate::train::mean_std(&v).0)
        };
        let (end_step_mean, end_step_std) = col(&|e| e.end_step_mean);
        let (return_mean, return_std) = col(&|e| e.return_mean);
        let (success_mean, success_std) = col(&|e| e.success_rate);
        let mut seeds: Vec<u64> = kept.iter().map(|r| r.config.train.seed).collect();
        seeds.sort();
        cells.push(Cell {
            scenario,
            variant,
            vs: kept[0].vs.clone(),
            runs: kept.len(),
            seeds: seeds.iter().map(u64::to_string).collect::<Vec<_>>().join(" "),
            step: finals.iter().map(|e| e.step).max().unwrap_or(0),
            end_step_mean,
            end_step_std,
            return_mean,
            return_std,
            success_mean,
            success_std,
            goals_for_mean: opt(&|e| e.goals_for_mean),
            goals_against_mean: opt(&|e| e.goals_against_mean),
        });
        members.push(kept);
    }
    Ok(Aggregate { cells, members, problems })
}

/// A curve across seeds: `(step, mean, low, high)` per point, the bounds its 95% interval.
pub type Band = Vec<(f64, f64, f64, f64)>;

/// `(step, mean, low, high)` of `metric` across `runs` at every evaluation step they all have.
pub fn curve(runs: &[Run], metric: &dyn Fn(&EvalRow) -> f64) -> Band {
    let series: Vec<Vec<(u64, f64)>> =
        runs.iter().map(|r| r.evals.iter().map(|e| (e.step, metric(e))).collect()).collect();
    band(&series)
}

/// `(step, mean, low, high)` across series of `(step, value)` at every step all of them have:
/// the mean and its 95% Student-t interval.
fn band(series: &[Vec<(u64, f64)>]) -> Band {
    let mut by_step: BTreeMap<u64, Vec<f64>> = BTreeMap::new();
    for points in series {
        for &(step, value) in points {
            by_step.entry(step).or_default().push(value);
        }
    }
    by_step
        .into_iter()
        .filter(|(_, v)| v.len() == series.len())
        .map(|(step, v)| {
            let n = v.len();
            let mean = v.iter().sum::<f64>() / n as f64;
            let sd =
                if n > 1 { (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt() } else { 0.0 };
            let half = student_t::quantile_95(n.saturating_sub(1) as f64) * sd / (n as f64).sqrt();
            (step as f64, mean, mean - half, mean + half)
        })
        .collect()
}

/// Half the 95% Student-t interval of the mean of `n >= 2` seeds whose population standard
/// deviation is `std` (the sample's is `std * sqrt(n / (n - 1))`, so this is `t * s / sqrt(n)`).
fn half_width_95(std: f64, n: usize) -> f64 {
    student_t::quantile_95((n - 1) as f64) * std / ((n - 1) as f64).sqrt()
}

/// `mean [low, high]`: the 95% interval of the mean of `n` seeds whose population standard
/// deviation is `std` (Student t); the mean alone for one seed.
fn with_interval(mean: f64, std: f64, n: usize, decimals: usize) -> String {
    if n < 2 {
        return format!("{mean:.decimals$}");
    }
    let half = half_width_95(std, n);
    format!("{mean:.decimals$} [{:.decimals$}, {:.decimals$}]", mean - half, mean + half)
}

/// [`with_interval`] of a rate, in percent, clamped to 0..100.
fn with_interval_pct(rate: f64, std: f64, n: usize) -> String {
    if n < 2 {
        return format!("{:.0}%", 100.0 * rate);
    }
    let half = half_width_95(std, n);
    format!("{:.0}% [{:.0}, {:.0}]", 100.0 * rate, (100.0 * (rate - half)).max(0.0), (100.0 * (rate + half)).min(100.0))
}

/// A cell's row name in every table: its scenario, and with `--vs` the key's value, so that
/// the cells of one scenario stay apart.
fn cell_name(cell: &Cell, vs: Option<&str>) -> String {
    match (vs, &cell.vs) {
        (Some(key), Some(v)) => format!("{} ({key} = {v})", cell.scenario),
        _ => cell.scenario.clone(),
    }
}

/// A cell's name in a picture's legend: its variant, the `--vs` key's value, its seeds.
fn series_label(cell: &Cell, vs: Option<&str>) -> String {
    match (vs, &cell.vs) {
        (Some(key), Some(v)) => format!("{} {key}={v} (n={})", cell.variant, cell.runs),
        _ => format!("{} (n={})", cell.variant, cell.runs),
    }
}

/// The Markdown table: scenarios down, variants across.
pub fn markdown(aggregate: &Aggregate, vs: Option<&str>) -> String {
    let mut variants: Vec<String> = Vec::new();
    for c in &aggregate.cells {
        if !variants.contains(&c.variant) {
            variants.push(c.variant.clone());
        }
    }
    let row_name = |c: &Cell| cell_name(c, vs);
    let mut rows: Vec<String> = Vec::new();
    for c in &aggregate.cells {
        if !rows.contains(&row_name(c)) {
            rows.push(row_name(c));
        }
    }
    let mut text =
        String::from("# End steps (final evaluation, mean and 95% interval across seeds), success and return\n\n");
    let _ = writeln!(text, "| scenario | {} |", variants.join(" | "));
    let _ = writeln!(text, "|---|{}", "---|".repeat(variants.len()));
    for row in &rows {
        let mut line = format!("| {row} |");
        for v in &variants {
            match aggregate.cells.iter().find(|c| row_name(c) == *row && c.variant == *v) {
                Some(c) => {
                    let outcome = if c.goals_for_mean.is_some() { "won" } else { "solved" };
                    let cell = format!(
                        " {}; {} {outcome}; return {:.1} (n={})",
                        with_interval(c.end_step_mean, c.end_step_std, c.runs, 2),
                        with_interval_pct(c.success_mean, c.success_std, c.runs),
                        c.return_mean,
                        c.runs
                    );
                    line += &format!("{cell} |");
                }
                None => line += " - |",
            }
        }
        text += &line;
        text.push('\n');
    }
    text += "\nEach cell: the runs' final evaluations (the last row of their `eval.csv`, or of `eval_greedy.csv` \
             with `--greedy`), averaged across seeds: the end ";
    text += "step and the solved (CN) or won (GRF) share of the episodes, each with its 95% interval across seeds ";
    text += "(Student t, as the curves' bands; none for one seed), and the mean return; `n` the number of seeds. ";
    text += "Below, `+/-` is the population standard deviation.\n";
    text += "\n| scenario | variant | at step | end step | solved / won | return | seeds |\n|---|---|---|---|---|---|---|\n";
    for c in &aggregate.cells {
        let _ = writeln!(
            text,
            "| {} | {} | {} | {:.2} +/- {:.2} | {:.0}% +/- {:.0} | {:.1} +/- {:.1} | {} |",
            row_name(c),
            c.variant,
            plot::steps_label(c.step as f64),
            c.end_step_mean,
            c.end_step_std,
            100.0 * c.success_mean,
            100.0 * c.success_std,
            c.return_mean,
            c.return_std,
            c.seeds
        );
    }
    if !aggregate.problems.is_empty() {
        text += "\n## Left out\n\n";
        for p in &aggregate.problems {
            let _ = writeln!(text, "- `{}`: {}", p.dir.display(), p.why);
        }
    }
    text
}

/// Writes the whole report into `out`; returns the files written.
/// With `greedy`, the runs' greedy evaluations (see the module's note).
pub fn write(
    roots: &[PathBuf],
    out: &Path,
    vs: Option<&str>,
    include_unfinished: bool,
    greedy: bool,
) -> Result<Vec<PathBuf>> {
    let (runs, problems) = find_runs(roots, vs, greedy)?;
    if runs.is_empty() && !problems.is_empty() {
        // Say why each was unreadable (a `--vs` key that is not a number, a torn file), not
        // that there were none.
        let why: Vec<String> = problems.iter().map(|p| format!("{}: {}", p.dir.display(), p.why)).collect();
        bail!("no run could be read:\n  {}", why.join("\n  "));
    }
    if runs.is_empty() {
        bail!(
            "no run folders (with a config.toml) under {}",
            roots.iter().map(|r| r.display().to_string()).collect::<Vec<_>>().join(", ")
        );
    }
    let aggregate = aggregate(runs, problems, vs, include_unfinished)?;
    let mut written = Vec::new();
    let table = out.join("end_steps.csv");
    write_csv(&table, &aggregate.cells)?;
    written.push(table);
    let comparisons = compare::comparisons(&aggregate, vs);
    if !comparisons.is_empty() {
        let path = out.join("comparison.csv");
        write_csv(&path, &comparisons)?;
        written.push(path);
    }
    let md = out.join("end_steps.md");
    // The comparisons close the Markdown file and are what the command prints.
    let comparison_text = compare::markdown(&comparisons) + &compare::paper_markdown(&aggregate, vs);
    let text = markdown(&aggregate, vs) + &comparison_text;
    crate::io::write_atomic(&md, text.as_bytes())?;
    written.push(md);
    print!("{comparison_text}");
    written.extend(draw_curves(&aggregate, out, vs, if greedy { "greedy evaluation" } else { "evaluation" })?);
    written.extend(draw_training_curves(&aggregate, out, vs)?);
    written.extend(draw_groups(&aggregate, &out.join("groups"), vs)?);
    for p in &aggregate.problems {
        eprintln!("left out {}: {}", p.dir.display(), p.why);
    }
    Ok(written)
}

fn is_grf(runs: &[Run]) -> bool {
    runs.first().is_some_and(|r| matches!(r.config.scenario.env, EnvConfig::Grf(_)))
}

/// The published figures to mark on one scenario's `metric` curves (`cells` in series order):
/// the paper's end step of each variant drawn, and the scenario's `[[references]]`, each in
/// the colour of its variant's first series; a figure for a variant not drawn is left out.
/// Runs recorded before their scenario had `[[references]]` take the built-in scenario's of
/// the same name (published figures do not change with the run).
fn references(aggregate: &Aggregate, cells: &[(usize, &Cell)], metric: &str) -> Vec<plot::Reference> {
    let Some(recorded) = cells.first().and_then(|(k, _)| aggregate.members[*k].first()).map(|r| &r.config.scenario)
    else {
        return Vec::new();
    };
    let builtin = match recorded.references.is_empty() {
        true => crate::scenario::Scenario::load(&recorded.name).ok(),
        false => None,
    };
    let scenario = builtin.as_ref().unwrap_or(recorded);
    let series_of = |variant: &str| cells.iter().position(|(_, c)| c.variant == variant);
    let mut marks = Vec::new();
    if metric == "end_step" {
        for (variant, &value) in &scenario.paper_end_steps {
            if let Some(series) = series_of(variant) {
                marks.push(plot::Reference { label: format!("the paper's {variant}: {value}"), value, series });
            }
        }
    }
    for r in scenario.references.iter().filter(|r| r.metric.name() == metric) {
        if let Some(series) = series_of(r.variant.name()) {
            let label = format!("{}: {}", r.source, plot::tick_label(r.value));
            marks.push(plot::Reference { label, value: r.value, series });
        }
    }
    marks
}

/// The curves of each scenario; `evaluation` names the evaluations in the titles.
fn draw_curves(aggregate: &Aggregate, out: &Path, vs: Option<&str>, evaluation: &str) -> Result<Vec<PathBuf>> {
    let mut written = Vec::new();
    let mut scenarios: Vec<&str> = aggregate.cells.iter().map(|c| c.scenario.as_str()).collect();
    scenarios.dedup();
    // The win rate on its whole scale, so that a few per cent looks like a few per cent.
    let metrics: [(&str, &str, Metric, plot::YRange); 3] = [
        ("end_step", "end step", |e| e.end_step_mean, None),
        ("return", "return", |e| e.return_mean, None),
        ("win_rate", "win rate", |e| e.success_rate, Some((0.0, 1.0))),
    ];
    for scenario in scenarios {
        let cells: Vec<(usize, &Cell)> =
            aggregate.cells.iter().enumerate().filter(|(_, c)| c.scenario == scenario).collect();
        let grf = cells.iter().any(|(k, _)| is_grf(&aggregate.members[*k]));
        for (name, label, metric, y_range) in metrics {
            if name == "win_rate" && !grf {
                continue;
            }
            let series: Vec<plot::Series> = cells
                .iter()
                .map(|(k, c)| plot::Series {
                    label: series_label(c, vs),
                    points: curve(&aggregate.members[*k], &metric),
                })
                .collect();
            let path = out.join(format!("curves_{scenario}_{name}.png"));
            let title = format!("{scenario}: {evaluation} {label}, mean and 95% CI across seeds");
            let marks = references(aggregate, &cells, name);
            plot::curves(&path, &title, (plot::STEPS, label), &series, &marks, y_range)?;
            written.push(path);
        }
        if let Some(key) = vs {
            let mut by_variant: BTreeMap<&str, Vec<(f64, f64, f64, f64)>> = BTreeMap::new();
            for (_, c) in &cells {
                if let Some(x) = c.vs.as_ref().and_then(VsValue::number) {
                    by_variant.entry(&c.variant).or_default().push((
                        x,
                        c.return_mean,
                        c.return_mean - c.return_std,
                        c.return_mean + c.return_std,
                    ));
                }
            }
            let series: Vec<plot::Series> = by_variant
                .into_iter()
                .map(|(v, mut points)| {
                    points.sort_by(|a, b| a.0.total_cmp(&b.0));
                    plot::Series { label: v.to_string(), points }
                })
                .collect();
            // A study of a choice has no axis to draw the final return along.
            if series.is_empty() {
                continue;
            }
            let path = out.join(format!("vs_{key}_{scenario}.png"));
            let title = format!("{scenario}: final return against {key}, mean +/- std across seeds");
            plot::curves(&path, &title, (key, "final return"), &series, &[], None)?;
            written.push(path);
        }
    }
    Ok(written)
}

/// Updates averaged in each point of the curves drawn from `train.csv` (one row per update).
const TRAIN_SMOOTHING: usize = 10;

/// Curves of `train.csv` columns: the training episodes' success (won or solved) and return for
/// every cell, and, for the cells with groups, the codebook's perplexity and the share of
/// env-steps whose agents all share one group. Each point averages [`TRAIN_SMOOTHING`] updates;
/// the line is the mean across seeds with its 95% CI. Unlike the evaluation curves these see
/// every training episode, so they are smoother and need no evaluation schedule in common.
fn draw_training_curves(aggregate: &Aggregate, out: &Path, vs: Option<&str>) -> Result<Vec<PathBuf>> {
    let mut written = Vec::new();
    let mut scenarios: Vec<&str> = aggregate.cells.iter().map(|c| c.scenario.as_str()).collect();
    scenarios.dedup();
    for scenario in scenarios {
        let grf =
            aggregate.cells.iter().enumerate().any(|(k, c)| c.scenario == scenario && is_grf(&aggregate.members[k]));
        let success = if grf { "training win rate" } else { "training solved rate" };
        let curves: [(&str, &str, String, bool, plot::YRange); 4] = [
            ("success_rate", success, format!("training_{scenario}_success.png"), false, Some((0.0, 1.0))),
            ("return_mean", "training return", format!("training_{scenario}_return.png"), false, None),
            (
                "codebook_perplexity",
                "codebook perplexity",
                format!("groups_{scenario}_codebook_perplexity.png"),
                true,
                None,
            ),
            (
                "one_group_share",
                "share of steps all in one group",
                format!("groups_{scenario}_one_group_share.png"),
                true,
                Some((0.0, 1.0)),
            ),
        ];
        for (column, label, file, groups_only, range) in curves {
            let mut series = Vec::new();
            for (k, c) in aggregate.cells.iter().enumerate().filter(|(_, c)| c.scenario == scenario) {
                let runs = &aggregate.members[k];
                if groups_only && !runs.iter().all(|r| r.config.train.variant.uses_vq()) {
                    continue;
                }
                let Some(points) = train_curve(runs, column)? else { continue };
                series.push(plot::Series { label: series_label(c, vs), points });
            }
            if series.is_empty() {
                continue;
            }
            let path = out.join(file);
            let title = format!("{scenario}: {label} over training, mean and 95% CI across seeds");
            plot::curves(&path, &title, (plot::STEPS, label), &series, &[], range)?;
            written.push(path);
        }
    }
    Ok(written)
}

/// `(step, mean, low, high)` of a `train.csv` column across `runs`, each run's points the means
/// of [`TRAIN_SMOOTHING`] updates, at the steps all of them have; none where a run lacks the
/// column (a family that does not write it, or a run folder without its `train.csv`).
pub fn train_curve(runs: &[Run], column: &str) -> Result<Option<Band>> {
    let smoothed: Vec<Vec<(u64, f64)>> = runs.iter().map(|r| smoothed_column(&r.dir, column)).collect::<Result<_>>()?;
    Ok((!smoothed.iter().any(Vec::is_empty)).then(|| band(&smoothed)))
}

/// A train.csv column of a run as `(step, value)`, each point the mean of
/// [`TRAIN_SMOOTHING`] updates (empty when the column is absent or empty).
fn smoothed_column(dir: &Path, column: &str) -> Result<Vec<(u64, f64)>> {
    let path = dir.join("train.csv");
    if !path.exists() {
        return Ok(Vec::new());
    }
    let mut reader = csv::Reader::from_path(&path).with_context(|| format!("cannot read {}", path.display()))?;
    let header = reader.headers()?.clone();
    let (Some(step), Some(at)) = (header.iter().position(|h| h == "step"), header.iter().position(|h| h == column))
    else {
        return Ok(Vec::new());
    };
    let mut rows = Vec::new();
    for record in reader.records() {
        let record = record?;
        if let (Ok(s), Ok(v)) = (record[step].parse::<u64>(), record[at].parse::<f64>()) {
            rows.push((s, v));
        }
    }
    Ok(rows
        .chunks(TRAIN_SMOOTHING)
        .map(|chunk| (chunk[chunk.len() - 1].0, chunk.iter().map(|p| p.1).sum::<f64>() / chunk.len() as f64))
        .collect())
}

fn draw_groups(aggregate: &Aggregate, out: &Path, vs: Option<&str>) -> Result<Vec<PathBuf>> {
    let mut written = Vec::new();
    for run in aggregate.members.iter().flatten() {
        let mut name =
            format!("{}_{}_seed{}", run.config.scenario_name, run.config.train.variant.name(), run.config.train.seed);
        // Runs of a study differ in the key only: it belongs in their pictures' names.
        if let (Some(key), Some(value)) = (vs, &run.vs) {
            name += &format!("_{key}{value}");
        }
        if run.dir.join("embeddings.csv").exists() && run.config.train.variant != Variant::Mappo {
            let path = out.join(format!("{name}_embeddings.png"));
            let roles = run.config.train.variant == Variant::Roma;
            written.extend(draw_embeddings(&run.dir, &path, &name, roles)?);
        }
        let labels = run.dir.join("group_labels.csv");
        if labels.exists() {
            let path = out.join(format!("{name}_group_labels.png"));
            draw_group_labels(&labels, &path, &name)?;
            written.push(path);
        }
        let trace = run.dir.join("final_episode").join("groups.csv");
        if trace.exists() {
            let path = out.join(format!("{name}_episode.png"));
            let legend = if run.config.train.variant == Variant::Rode { "role" } else { "group" };
            draw_episode(&trace, &path, &name, &run.config.scenario.env, legend)?;
            written.push(path);
        }
    }
    Ok(written)
}

/// Reads a header-led CSV of numbers.
fn numeric_csv(path: &Path) -> Result<(Vec<String>, Vec<Vec<f64>>)> {
    let mut reader = csv::Reader::from_path(path).with_context(|| format!("cannot read {}", path.display()))?;
    let header: Vec<String> = reader.headers()?.iter().map(String::from).collect();
    let mut rows = Vec::new();
    for record in reader.records() {
        let record = record?;
        rows.push(
            record
                .iter()
                .map(|v| v.parse::<f64>())
                .collect::<Result<Vec<_>, _>>()
                .with_context(|| format!("a non-number in {}", path.display()))?,
        );
    }
    Ok((header, rows))
}

/// The PCA and t-SNE scatters of a run's group embeddings (`{path}` and the same name ending in
/// `_tsne.png`), coloured by group, entries marked; with `roles` (ROMA), its agents' roles
/// coloured by agent, each agent's mean role marked.
pub fn draw_embeddings(dir: &Path, path: &Path, name: &str, roles: bool) -> Result<Vec<PathBuf>> {
    let (header, rows) = numeric_csv(&dir.join("embeddings.csv"))?;
    let first_z = header.iter().position(|h| h == "z0").context("embeddings.csv has no z0 column")?;
    let group_col = header.iter().position(|h| h == "group").context("embeddings.csv has no group column")?;
    let z: Vec<Vec<f64>> = rows.iter().map(|r| r[first_z..].to_vec()).collect();
    let (_, book) = numeric_csv(&dir.join("codebook.csv"))?;
    let used: Vec<&Vec<f64>> = book.iter().filter(|r| r[1] > 0.0).collect();
    let entries: Vec<Vec<f64>> = used.iter().map(|r| r[2..].to_vec()).collect();
    let what = if roles { "role means by agent" } else { "group embeddings z_e" };
    let legend = if roles { "agent" } else { "group" };
    let tsne_path = path
        .with_file_name(path.file_name().map(|n| n.to_string_lossy().replace(".png", "_tsne.png")).unwrap_or_default());
    let keep = tsne::even_subsample(z.len(), tsne::MAX_POINTS);
    let kept: Vec<Vec<f64>> = keep.iter().map(|&i| z[i].clone()).collect();
    // Each map: its file, method, axes, the points and centres it places, and which rows of
    // embeddings.csv its points are.
    type Map<'a> = (&'a Path, &'a str, (&'a str, &'a str), (Vec<[f64; 2]>, Vec<[f64; 2]>), Vec<usize>);
    let maps: [Map<'_>; 2] = [
        (path, "PCA", ("PC 1", "PC 2"), pca::project_2d(&z, &entries), (0..z.len()).collect()),
        (&tsne_path, "t-SNE", ("t-SNE 1", "t-SNE 2"), tsne::project_2d(&kept, &entries), keep.clone()),
    ];
    for (file, method, axes, (points, centres), members) in &maps {
        let points: Vec<(f64, f64, usize)> =
            points.iter().zip(members).map(|(p, &i)| (p[0], p[1], rows[i][group_col] as usize)).collect();
        let centres: Vec<(f64, f64, usize)> =
            centres.iter().zip(&used).map(|(p, r)| (p[0], p[1], r[0] as usize)).collect();
        let title = format!("{name}: {what} ({method}), {} agent-steps", points.len());
        plot::scatter(file, &title, &points, &centres, legend, *axes)?;
    }
    Ok(vec![path.to_path_buf(), tsne_path])
}

/// A run's groups against what its agents were doing (`group_labels.csv`), as a table picture.
pub fn draw_group_labels(csv_path: &Path, path: &Path, name: &str) -> Result<()> {
    #[derive(serde::Deserialize)]
    struct Row {
        kind: String,
        group: usize,
        label: String,
        agent_steps: usize,
        nmi: f64,
        nmi_within: f64,
        // Files written before these columns lack them.
        #[serde(default)]
        nmi_within_chance: Option<f64>,
        #[serde(default)]
        nmi_by_y: Option<f64>,
    }
    let rows: Vec<Row> = read_csv(csv_path)?;
    let first = rows.first().with_context(|| format!("{} is empty", csv_path.display()))?;
    let mut labels: Vec<String> = Vec::new();
    for r in &rows {
        if !labels.contains(&r.label) {
            labels.push(r.label.clone());
        }
    }
    let groups = rows.iter().map(|r| r.group + 1).max().unwrap_or(0);
    let mut counts = vec![vec![0usize; labels.len()]; groups];
    for r in &rows {
        counts[r.group][labels.iter().position(|l| *l == r.label).unwrap_or(0)] += r.agent_steps;
    }
    let names: Vec<String> = (0..groups).map(|g| format!("group {g}")).collect();
    let by_y = first.nmi_by_y.map_or(String::new(), |v| format!(", {v:.2} by y"));
    let chance = first.nmi_within_chance.map_or(String::new(), |v| format!(" against a teammate's {v:.2}"));
    let title = format!(
        "{name}: groups against {}\nNMI {:.2}{by_y}, within episodes {:.2}{chance}; purity {:.0}%",
        first.kind,
        first.nmi,
        first.nmi_within,
        100.0 * crate::nn::information::purity(&counts)
    );
    plot::heatmap(path, &title, &names, &labels, &counts)
}

/// The final traced episode: paths coloured by group, landmarks or the ball in black.
pub fn draw_episode(trace: &Path, path: &Path, name: &str, env: &EnvConfig, legend: &'static str) -> Result<()> {
    let rows: Vec<GroupRow> = read_csv(trace)?;
    let episode = rows.first().map_or(0, |r| r.episode);
    let rows: Vec<&GroupRow> = rows.iter().filter(|r| r.episode == episode).collect();
    let is_mark = |r: &GroupRow| r.kind == "landmark" || r.kind == "ball";
    let count =
        |keep: &dyn Fn(&GroupRow) -> bool| rows.iter().filter(|r| keep(r)).map(|r| r.index + 1).max().unwrap_or(0);
    let agents = count(&|r| r.kind == "agent");
    let marks = count(&is_mark);
    let mut others: Vec<plot::OtherPlayer> = Vec::new();
    for (kind, opponent) in [("opponent", true), ("teammate", false)] {
        for index in 0..count(&|r| r.kind == kind) {
            let track: Vec<(f64, f64)> = rows
                .iter()
                .filter(|r| r.kind == kind && r.index == index)
                .map(|r| (f64::from(r.x), f64::from(r.y)))
                .collect();
            if !track.is_empty() {
                others.push(plot::OtherPlayer { track, opponent, keeper: index == 0 });
            }
        }
    }
    let mut picture = plot::EpisodePicture {
        title: String::new(),
        field: match env {
            // The arena the agents start in, widened to wherever they went.
            EnvConfig::Cn(_) => {
                let reach = rows.iter().flat_map(|r| [r.x.abs(), r.y.abs()]).fold(1.0f32, f32::max);
                let r = f64::from(reach) * 1.05;
                (-r, r, -r, r)
            }
            EnvConfig::Grf(_) => (-1.05, 1.05, -0.45, 0.45),
        },
        agents: vec![Vec::new(); agents],
        marks: vec![Vec::new(); marks],
        marks_move: matches!(env, EnvConfig::Grf(_)),
        others,
        pitch: matches!(env, EnvConfig::Grf(_)),
        legend,
    };
    for r in &rows {
        let (x, y) = (f64::from(r.x), f64::from(r.y));
        if r.kind == "agent" {
            picture.agents[r.index].push((x, y, r.group.map(|g| g as usize)));
        } else if is_mark(r) {
            picture.marks[r.index].push((x, y));
        }
    }
    let steps = picture.agents.first().map_or(0, Vec::len);
    picture.title = format!("{name}: final evaluation episode ({steps} steps), agents coloured by {legend}");
    plot::episode(path, &picture)
}
