//! The evaluation protocol, for CN and GRF alike: N test episodes (100 by default) on fresh
//! environments drawn from the evaluation seed stream (`Stream::EvalEnv` of `eval_seed`), apart
//! from every training stream, so every evaluation of every run and variant meets the same
//! starting states. Each environment contributes a fixed share of the episodes, in order.
//! Actions are sampled by default: that is the policy that was trained (and the one whose
//! returns the training log shows); `greedy` takes the most likely actions instead. A run with
//! `eval_both` evaluates both ways at each evaluation, on the same episodes.
//!
//! Files (written atomically): `episodes.csv`, one row per episode; `summary.csv`, one row;
//! `groups.csv` (optional), one row per agent per step, and with it (discrete actions)
//! `actions.csv`, how often each agent took each action; on CN with it `splits.csv`, the episodes
//! by how the agents started out over their nearest landmarks.

use std::path::Path;

use anyhow::Result;
use serde::Serialize;

use super::rollout::{EpisodeQuota, Evaluated, Runner};
use super::{make_env, summarise, EvalRow, Hosting};
use crate::algo::{Acting, Actor, GroupChoice};
use crate::config::TrainConfig;
use crate::env::{
    scene::{nearest_split, occupancy, scene_of},
    VecEnv,
};
use crate::scenario::Scenario;
use crate::seeding::{self, Stream};

/// Evaluates `policy` at `step` with the run's evaluation settings, greedily or not.
pub fn evaluate(
    scenario: &Scenario,
    policy: &dyn Actor,
    config: &TrainConfig,
    step: u64,
    greedy: bool,
) -> Result<EvalRow> {
    let spec = EpisodeSpec { episodes: config.eval_episodes, greedy, step, trace: false };
    let run = || run_episodes_with_groups(scenario, policy, config, &spec, GroupChoice::Learned);
    // A greedy evaluation draws no random numbers: it leaves the training stream alone.
    let played = if greedy { run()? } else { seeding::on_eval_actions(config.eval_seed, run)? };
    Ok(EvalRow { lost_episodes: played.lost_episodes, ..summarise(step, &stats(&played.episodes), greedy) })
}

/// Evaluation episodes, and how many a lost worker took with it (they were played again from
/// other starting states: the evaluation is then not on its usual episodes).
pub struct Played {
    pub episodes: Vec<Evaluated>,
    pub lost_episodes: u64,
}

/// The file of a run's evaluations with greedy (or sampled) actions: `eval.csv` for the run's
/// own actions (`eval_greedy`), and for the other ones (written with `eval_both`)
/// `eval_greedy.csv` or `eval_sampled.csv`.
pub fn eval_file(config: &TrainConfig, greedy: bool) -> &'static str {
    match (greedy == config.eval_greedy, greedy) {
        (true, _) => "eval.csv",
        (false, true) => "eval_greedy.csv",
        (false, false) => "eval_sampled.csv",
    }
}

/// The evaluation files a run writes, each with whether its actions are greedy: `eval.csv`
/// and, with `eval_both`, the other actions' file.
pub fn eval_files(config: &TrainConfig) -> Vec<(&'static str, bool)> {
    let mut modes = vec![config.eval_greedy];
    if config.run.eval_both {
        modes.push(!config.eval_greedy);
    }
    modes.into_iter().map(|greedy| (eval_file(config, greedy), greedy)).collect()
}

/// The evaluation environments of `seed`: up to 32 stepped together, whatever policy acts.
fn eval_env(scenario: &Scenario, episodes: usize, seed: u64, hosting: &Hosting) -> Result<Box<dyn VecEnv>> {
    make_env(scenario, episodes.clamp(1, 32), seed, Stream::EvalEnv, hosting)
}

/// `episodes` evaluation episodes of `policy` (GCP acting as it would at `step`), each with its
/// trace (groups and scenes of every step) when `trace` is set.
pub fn run_episodes(
    scenario: &Scenario,
    policy: &dyn Actor,
    config: &TrainConfig,
    episodes: usize,
    greedy: bool,
    step: u64,
    trace: bool,
) -> Result<Vec<Evaluated>> {
    let spec = EpisodeSpec { episodes, greedy, step, trace };
    let played = run_episodes_with_groups(scenario, policy, config, &spec, GroupChoice::Learned)?;
    warn_of_losses(played.lost_episodes);
    Ok(played.episodes)
}

/// Says on stderr that an evaluation lost episodes with a worker, if it did.
pub fn warn_of_losses(lost: u64) {
    if lost > 0 {
        eprintln!(
            "warning: {lost} evaluation episodes were lost with a worker and played again from other starting states: \
             this evaluation is not on its usual episodes"
        );
    }
}

/// What [`run_episodes`] plays: how many episodes, greedy or sampled, as at which step of
/// training, traced or not.
#[derive(Clone, Copy, Debug)]
pub struct EpisodeSpec {
    pub episodes: usize,
    pub greedy: bool,
    pub step: u64,
    pub trace: bool,
}

/// [`run_episodes`] with the groups the policy acts with chosen by `groups` (`eval --groups`);
/// the replacements are drawn from the evaluation seed's own stream.
pub fn run_episodes_with_groups(
    scenario: &Scenario,
    policy: &dyn Actor,
    config: &TrainConfig,
    spec: &EpisodeSpec,
    groups: GroupChoice,
) -> Result<Played> {
    let env = eval_env(scenario, spec.episodes, config.eval_seed, &Hosting::of(config, None))?;
    let info = env.info().clone();
    let mut runner = Runner::new(env, policy, config.vq.context_length as i64)?;
    runner.seed_groups(config.eval_seed);
    let scene = |obs: &[f32]| scene_of(&scenario.env, &info, obs);
    let scene: Option<crate::env::scene::SceneOf<'_>> = if spec.trace { Some(&scene) } else { None };
    let acting = Acting { groups, ..policy.acting(spec.step, config).for_evaluation() };
    let episodes = runner.evaluate(policy, spec.episodes, acting, spec.greedy, scene)?;
    Ok(Played { episodes, lost_episodes: runner.env.health().dropped_episodes })
}

/// `episodes` episodes of uniformly random actions on the evaluation environments of `seed`:
/// the baseline every learning result is compared with.
pub fn random_episodes(scenario: &Scenario, episodes: usize, seed: u64, hosting: &Hosting) -> Result<Vec<Evaluated>> {
    use crate::env::{ActionSpace, Actions, StepBuffers};
    use rand::RngExt;
    let mut env = eval_env(scenario, episodes, seed, hosting)?;
    let (info, envs) = (env.info().clone(), env.num_envs());
    let mut out = StepBuffers::new(&info, envs);
    env.reset(&mut out)?;
    let mut rng = seeding::rng(seed, Stream::Bench, 1);
    let mut quota = EpisodeQuota::new(episodes, envs);
    let mut done = Vec::with_capacity(episodes);
    let rows = envs * info.n_agents;
    while !quota.full() {
        match info.action_space {
            ActionSpace::Discrete { n } => {
                let a: Vec<i64> = (0..rows).map(|_| rng.random_range(0..n as i64)).collect();
                env.step(Actions::Discrete(&a), &mut out)?;
            }
            ActionSpace::Continuous { dim, low, high } => {
                let a: Vec<f32> = (0..rows * dim).map(|_| rng.random_range(low..high)).collect();
                env.step(Actions::Continuous(&a), &mut out)?;
            }
        }
        for stats in &out.episodes {
            if let Some(env_episode) = quota.accept(stats) {
                done.push(Evaluated { stats: *stats, env_episode, trace: None, group_kl: None });
            }
        }
    }
    Ok(done)
}

/// The episodes' statistics alone.
pub fn stats(episodes: &[Evaluated]) -> Vec<crate::env::EpisodeStats> {
    episodes.iter().map(|e| e.stats).collect()
}

/// One row of `episodes.csv`; the field names are the column names.
#[derive(Clone, Debug, PartialEq, Serialize, serde::Deserialize)]
pub struct EpisodeRow {
    pub episode: usize,
    /// The evaluation seed; with `env` and `env_episode` it names the episode's starting state.
    pub seed: u64,
    pub env: usize,
    pub env_episode: usize,
    #[serde(rename = "return")]
    pub episode_return: f64,
    pub length: usize,
    pub end_step: usize,
    /// CN: solved; GRF: won.
    pub success: bool,
    /// GRF only.
    pub goals_for: Option<u32>,
    pub goals_against: Option<u32>,
    /// With replaced groups (`eval --groups`), the mean KL from the learned groups' action
    /// distribution to the acting one over the episode's agent-steps (nats); empty otherwise.
    #[serde(default)]
    pub group_kl: Option<f64>,
}

/// One row of `groups.csv`: an agent (with its group), a landmark (CN) or the ball (GRF) at
/// one step of an episode.
#[derive(Clone, Debug, PartialEq, Serialize, serde::Deserialize)]
pub struct GroupRow {
    pub episode: usize,
    pub step: usize,
    /// `agent`, `landmark` or `ball`, and on GRF `opponent` or `teammate` (a left-team player no
    /// agent controls at that step), indexed by player number (0: the keeper).
    pub kind: String,
    pub index: usize,
    /// The codebook entry the agent was assigned (empty for variants without groups, and for
    /// landmarks and the ball).
    pub group: Option<i64>,
    /// The agent's action at this step (discrete actions; empty otherwise, and in files written
    /// before the column existed).
    #[serde(default)]
    pub action: Option<i64>,
    pub x: f32,
    pub y: f32,
}

/// One row of `actions.csv`: how often one agent slot took one action over the traced episodes.
#[derive(Clone, Debug, PartialEq, Serialize, serde::Deserialize)]
pub struct ActionRow {
    pub agent: usize,
    pub action: usize,
    pub name: String,
    pub count: u64,
    /// Of that agent's steps.
    pub share: f64,
}

/// Every agent's action counts over the traced episodes, named by `names` (all actions listed,
/// those never taken with 0).
pub fn action_rows(episodes: &[Evaluated], names: &[&str]) -> Vec<ActionRow> {
    let mut counts: Vec<Vec<u64>> = Vec::new();
    for step in episodes.iter().filter_map(|e| e.trace.as_ref()).flat_map(|t| &t.actions) {
        counts.resize_with(counts.len().max(step.len()), || vec![0; names.len()]);
        for (agent, &a) in step.iter().enumerate() {
            counts[agent][a as usize] += 1;
        }
    }
    let mut rows = Vec::new();
    for (agent, counts) in counts.iter().enumerate() {
        let total = counts.iter().sum::<u64>().max(1) as f64;
        for (action, &count) in counts.iter().enumerate() {
            let name = names[action].to_string();
            rows.push(ActionRow { agent, action, name, count, share: count as f64 / total });
        }
    }
    rows
}

/// One row of `splits.csv` (CN, traced episodes): the episodes whose agents started out split
/// over their nearest landmarks as `start_split` ("3-1": three nearest one, one nearest the
/// other), how many of them were solved, and how the unsolved ones ended. A team that only goes
/// to its nearest landmark solves the even starts alone: this is where a policy's coordination
/// shows, and the end of the unsolved ones says what was missing.
#[derive(Clone, Debug, Default, PartialEq, Serialize, serde::Deserialize)]
pub struct SplitRow {
    pub start_split: String,
    pub episodes: usize,
    pub solved: usize,
    pub solved_rate: f64,
    pub end_step_mean: f64,
    /// The occupants of the landmarks at the last traced step of the unsolved episodes
    /// ([`occupancy`]), most frequent first: `2-1 x40; 1-1 x5`.
    pub unsolved_ends: String,
    /// Agents on no landmark at the last traced step of the unsolved episodes, summed.
    pub idle_agents: usize,
    /// Their median distance to their nearest landmark (empty without idle agents).
    pub idle_distance_median: Option<f64>,
    /// Their share within [`NEAR`] of it: hovering beside a landmark rather than on the way.
    pub idle_near_rate: Option<f64>,
}

/// An idle agent this close to its nearest landmark (2.5 occupancy radii) hovers beside it.
pub const NEAR: f32 = 0.25;

/// [`split_rows`] on CN; none elsewhere (a split over the ball means nothing).
pub fn splits_of(scenario: &Scenario, episodes: &[Evaluated]) -> Vec<SplitRow> {
    match scenario.env {
        crate::scenario::EnvConfig::Cn(_) => split_rows(episodes),
        crate::scenario::EnvConfig::Grf(_) => Vec::new(),
    }
}

/// One split's row while its episodes are counted, with its unsolved episodes' end layouts (in
/// order of first sight, each with its count) and their idle agents' distances.
struct SplitTally {
    row: SplitRow,
    ends: Vec<(String, usize)>,
    idle: Vec<f32>,
}

/// The traced episodes by their starting split, most even first.
pub fn split_rows(episodes: &[Evaluated]) -> Vec<SplitRow> {
    let mut splits: Vec<SplitTally> = Vec::new();
    for e in episodes {
        let Some(trace) = e.trace.as_ref() else { continue };
        let (Some(first), Some(last)) = (trace.scenes.first(), trace.scenes.last()) else { continue };
        let split = nearest_split(first);
        let SplitTally { row, ends, idle } = match splits.iter().position(|t| t.row.start_split == split) {
            Some(i) => &mut splits[i],
            None => {
                let empty = SplitRow { start_split: split, ..SplitRow::default() };
                splits.push(SplitTally { row: empty, ends: Vec::new(), idle: Vec::new() });
                splits.last_mut().unwrap()
            }
        };
        row.episodes += 1;
        row.solved += usize::from(e.stats.success);
        row.end_step_mean += e.stats.end_step as f64;
        if !e.stats.success {
            let (layout, distances) = occupancy(last);
            match ends.iter_mut().find(|(l, _)| *l == layout) {
                Some((_, n)) => *n += 1,
                None => ends.push((layout, 1)),
            }
            idle.extend(distances);
        }
    }
    let mut rows: Vec<SplitRow> = splits
        .into_iter()
        .map(|SplitTally { mut row, mut ends, mut idle }| {
            row.solved_rate = row.solved as f64 / row.episodes as f64;
            row.end_step_mean /= row.episodes as f64;
            // Most frequent first; a stable sort keeps ties in order of first sight.
            ends.sort_by_key(|(_, n)| std::cmp::Reverse(*n));
            row.unsolved_ends = ends.iter().map(|(l, n)| format!("{l} x{n}")).collect::<Vec<_>>().join("; ");
            idle.sort_by(f32::total_cmp);
            row.idle_agents = idle.len();
            row.idle_distance_median = idle.get(idle.len() / 2).map(|&d| d as f64);
            row.idle_near_rate =
                (!idle.is_empty()).then(|| idle.iter().filter(|&&d| d <= NEAR).count() as f64 / idle.len() as f64);
            row
        })
        .collect();
    // The most even start first ("2-2", "3-1", "4-0"), by the counts, not the text ("10-0" > "9-1").
    let counts = |r: &SplitRow| r.start_split.split('-').map(|c| c.parse::<usize>().unwrap_or(0)).collect::<Vec<_>>();
    rows.sort_by_key(counts);
    rows
}

/// `splits.csv`'s rows in one line: `2-2 92% of 25, 3-1 4% of 55, ...`.
pub fn describe_splits(rows: &[SplitRow]) -> String {
    let parts: Vec<String> =
        rows.iter().map(|r| format!("{} {:.0}% of {}", r.start_split, 100.0 * r.solved_rate, r.episodes)).collect();
    parts.join(", ")
}

/// How a split's unsolved episodes ended, in one line (none if all were solved):
/// `start 3-1: 51 of 55 unsolved, ending 2-1 x40; 1-1 x11; 51 agents on no landmark, median 0.14
/// from their nearest, 90% within 0.25`.
pub fn describe_unsolved_ends(row: &SplitRow) -> Option<String> {
    let unsolved = row.episodes - row.solved;
    if unsolved == 0 {
        return None;
    }
    let mut text =
        format!("start {}: {unsolved} of {} unsolved, ending {}", row.start_split, row.episodes, row.unsolved_ends);
    if let (Some(median), Some(near)) = (row.idle_distance_median, row.idle_near_rate) {
        text += &format!(
            "; {} on no landmark, median {median:.2} from their nearest, {:.0}% within {NEAR}",
            match row.idle_agents {
                1 => "1 agent".to_string(),
                n => format!("{n} agents"),
            },
            100.0 * near
        );
    }
    Some(text)
}

pub fn episode_rows(seed: u64, episodes: &[Evaluated]) -> Vec<EpisodeRow> {
    episodes
        .iter()
        .enumerate()
        .map(|(k, e)| EpisodeRow {
            episode: k,
            seed,
            env: e.stats.env_index,
            env_episode: e.env_episode,
            episode_return: e.stats.episode_return,
            length: e.stats.length,
            end_step: e.stats.end_step,
            success: e.stats.success,
            goals_for: e.stats.score.map(|s| s.goals_for),
            goals_against: e.stats.score.map(|s| s.goals_against),
            group_kl: e.group_kl,
        })
        .collect()
}

pub fn group_rows(episodes: &[Evaluated], marks: &str) -> Vec<GroupRow> {
    let mut rows = Vec::new();
    for (k, e) in episodes.iter().enumerate() {
        let Some(trace) = &e.trace else { continue };
        for (t, scene) in trace.scenes.iter().enumerate() {
            let row = |kind: &str, index: usize, group: Option<i64>, action: Option<i64>, p: &[f32; 2]| GroupRow {
                episode: k,
                step: t,
                kind: kind.into(),
                index,
                group,
                action,
                x: p[0],
                y: p[1],
            };
            for (agent, p) in scene.agents.iter().enumerate() {
                let (group, action) = (trace.groups.get(t).map(|g| g[agent]), trace.actions.get(t).map(|a| a[agent]));
                rows.push(row("agent", agent, group, action, p));
            }
            for (m, p) in scene.marks.iter().enumerate() {
                rows.push(row(marks, m, None, None, p));
            }
            for (kind, players) in [("opponent", &scene.opponents), ("teammate", &scene.teammates)] {
                for (number, p) in players {
                    rows.push(row(kind, *number, None, None, p));
                }
            }
        }
    }
    rows
}

/// What a scene's marks are on this scenario.
pub fn marks_name(scenario: &Scenario) -> &'static str {
    match scenario.env {
        crate::scenario::EnvConfig::Cn(_) => "landmark",
        crate::scenario::EnvConfig::Grf(_) => "ball",
    }
}

/// Where an evaluation's files go and what they record.
pub struct EvaluationFiles<'a> {
    pub dir: &'a Path,
    pub scenario: &'a Scenario,
    pub seed: u64,
    pub step: u64,
    pub greedy: bool,
    /// The codebook's K (VQ variants): traced episodes then also give `group_labels.csv`.
    pub entries: Option<usize>,
}

/// Writes `episodes.csv`, `summary.csv` and, for traced episodes, `groups.csv`, (discrete
/// actions) `actions.csv`, (CN) `splits.csv`, whose rows are `splits` ([`splits_of`] the
/// episodes, which the caller may have printed), and (VQ variants) `group_labels.csv`, the
/// groups against what the agents were doing (`group_measures::group_labels`).
pub fn write_evaluation(files: &EvaluationFiles<'_>, episodes: &[Evaluated], splits: &[SplitRow]) -> Result<EvalRow> {
    super::write_csv(&files.dir.join("episodes.csv"), &episode_rows(files.seed, episodes))?;
    let summary = summarise(files.step, &stats(episodes), files.greedy);
    super::write_csv(&files.dir.join("summary.csv"), std::slice::from_ref(&summary))?;
    if episodes.iter().any(|e| e.trace.is_some()) {
        super::write_csv(&files.dir.join("groups.csv"), &group_rows(episodes, marks_name(files.scenario)))?;
        let names = files.scenario.env.action_names();
        if !names.is_empty() {
            super::write_csv(&files.dir.join("actions.csv"), &action_rows(episodes, names))?;
        }
        if !splits.is_empty() {
            super::write_csv(&files.dir.join("splits.csv"), splits)?;
        }
        let labels = files.entries.and_then(|k| super::group_measures::group_labels(&files.scenario.env, episodes, k));
        if let Some(labels) = labels {
            super::write_csv(&files.dir.join("group_labels.csv"), &labels.rows())?;
        }
    }
    Ok(summary)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn eval_csv_holds_the_runs_own_actions_and_eval_both_adds_the_others() {
        let files = |eval_greedy, eval_both| {
            let config = {
                let mut c = TrainConfig { eval_greedy, ..TrainConfig::default() };
                c.run.eval_both = eval_both;
                c
            };
            (eval_files(&config), eval_file(&config, true), eval_file(&config, false))
        };
        assert_eq!(files(false, false), (vec![("eval.csv", false)], "eval_greedy.csv", "eval.csv"));
        assert_eq!(files(false, true).0, vec![("eval.csv", false), ("eval_greedy.csv", true)]);
        assert_eq!(files(true, false), (vec![("eval.csv", true)], "eval.csv", "eval_sampled.csv"));
        assert_eq!(files(true, true).0, vec![("eval.csv", true), ("eval_sampled.csv", false)]);
    }

    #[test]
    fn splits_count_the_episodes_and_their_solved_share_by_the_starting_split() {
        use crate::env::{scene::Scene, EpisodeStats};
        use crate::train::rollout::Trace;
        let marks = vec![[0.0, 0.0], [1.0, 0.0]];
        let episode = |agents: Vec<[f32; 2]>, success: bool, end_step: usize| Evaluated {
            stats: EpisodeStats { env_index: 0, episode_return: 0.0, length: end_step, end_step, success, score: None },
            env_episode: 0,
            trace: Some(Trace {
                scenes: vec![Scene { agents, marks: marks.clone(), ..Scene::default() }],
                ..Trace::default()
            }),
            group_kl: None,
        };
        let even = vec![[0.05, 0.0], [0.0, 0.05], [0.95, 0.0], [1.0, 0.05]];
        // Ends with two on the first landmark, one on the second, one 0.2 beside the first.
        let uneven = vec![[0.05, 0.0], [0.0, 0.05], [0.2, 0.0], [1.0, 0.05]];
        // Ends with nobody on the second landmark: 0.4 and 0.5 from it.
        let stuck = vec![[0.05, 0.0], [0.0, 0.05], [0.5, 0.0], [0.6, 0.0]];
        let episodes = vec![
            episode(uneven.clone(), false, 25),
            episode(even.clone(), true, 11),
            episode(uneven.clone(), true, 19),
            episode(even, true, 13),
            episode(stuck.clone(), false, 25),
            episode(uneven, false, 25),
            episode(stuck, false, 25),
            episode(vec![[0.05, 0.0], [0.0, 0.05], [0.2, 0.0], [0.3, 0.0]], false, 25),
            Evaluated { trace: None, ..episode(vec![], false, 25) },
        ];
        let rows = split_rows(&episodes);
        let row = |split: &str, episodes, solved, solved_rate, end_step_mean| SplitRow {
            start_split: split.into(),
            episodes,
            solved,
            solved_rate,
            end_step_mean,
            ..SplitRow::default()
        };
        let round = |x: Option<f64>| x.map(|x| (x * 1e4).round() / 1e4);
        let uneven_row = SplitRow {
            unsolved_ends: "2-1 x2; 2-0 x2".into(),
            idle_agents: 2 + 2 * 2,
            // 0.2, 0.2 (the 2-1 ends), 0.4, 0.5, 0.4, 0.5 (the stuck ones): the upper middle.
            idle_distance_median: round(Some(0.4)),
            idle_near_rate: Some(2.0 / 6.0),
            ..row("3-1", 5, 1, 0.2, (19.0 + 4.0 * 25.0) / 5.0)
        };
        let four = SplitRow {
            unsolved_ends: "2-0 x1".into(),
            idle_agents: 2,
            idle_distance_median: round(Some(0.3)),
            idle_near_rate: Some(0.5),
            ..row("4-0", 1, 0, 0.0, 25.0)
        };
        let rounded: Vec<SplitRow> = rows
            .iter()
            .map(|r| SplitRow { idle_distance_median: round(r.idle_distance_median), ..r.clone() })
            .collect();
        assert_eq!(rounded, vec![row("2-2", 2, 2, 1.0, 12.0), uneven_row, four]);
        assert_eq!(describe_unsolved_ends(&rows[0]), None, "every even start was solved");
        assert_eq!(
            describe_unsolved_ends(&rows[1]).unwrap(),
            "start 3-1: 4 of 5 unsolved, ending 2-1 x2; 2-0 x2; 6 agents on no landmark, median 0.40 from their nearest, \
             33% within 0.25"
        );
        assert_eq!(describe_splits(&rows), "2-2 100% of 2, 3-1 20% of 5, 4-0 0% of 1");
    }
}
