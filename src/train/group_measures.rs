//! What the groups are, measured: per update from the rollout and the codebook (the columns of
//! `train.csv`), and from traced episodes against what each agent was doing (the destination
//! landmark on CN, the role on GRF) by normalised mutual information. A codebook can keep K
//! entries in use and still label only the moment (all agents in one group at each step), or
//! split the team by whatever: these measures tell those apart.

use serde::Serialize;

use super::rollout::Evaluated;
use crate::env::scene::Scene;
use crate::nn::information::{nmi, nmi_within, purity};
use crate::scenario::EnvConfig;

/// From this step of a CN episode on, an agent's group is compared with its destination: the
/// first steps are the agents' choosing.
pub const DESTINATION_FROM_STEP: usize = 10;

/// Traced episodes' groups against what each agent was doing: on CN its destination (the
/// landmark nearest it at the episode's end, the landmarks named by their x order: the same
/// name means the same place relative to the others in every episode), at steps from
/// [`DESTINATION_FROM_STEP`]; on GRF its role at that step (nearest the ball of the agents, else
/// nearest the goal, else other).
#[derive(Clone, Debug, PartialEq)]
pub struct GroupLabels {
    /// `destination` or `role`.
    pub kind: &'static str,
    pub label_names: Vec<String>,
    /// `[group][label]` agent-steps.
    pub counts: Vec<Vec<usize>>,
    /// NMI(group, label) over all the agent-steps, and within episodes (see [`nmi_within`]).
    pub nmi: f64,
    pub nmi_within: f64,
    /// The within-episode NMI with each agent's labels given to a teammate (the mean over the
    /// cyclic shifts of the agents): what the groups reach within episodes by telling the agents
    /// apart alone. Agents that each keep their own group through an episode score high within
    /// episodes whatever the groups mean; `nmi_within` says something only above this.
    pub nmi_within_chance: f64,
    /// On CN, the NMI across episodes with the landmarks named by their y order instead: a
    /// group may stand for "the upper landmark" as well as for "the left one", and the two
    /// namings disagree whenever the landmarks' x and y orders differ. None on GRF.
    pub nmi_by_y: Option<f64>,
    /// The share of the agent-steps whose group's most common label is theirs (see [`purity`]).
    pub purity: f64,
    /// The share of traced steps whose agents all share one group, and of an agent's
    /// consecutive steps that keep its group.
    pub one_group_share: f64,
    pub group_keep_rate: f64,
}

/// One row of `group_labels.csv`.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct GroupLabelRow {
    pub kind: &'static str,
    pub group: usize,
    pub label: String,
    pub agent_steps: usize,
    /// The group's share of its agent-steps with this label.
    pub share_of_group: f64,
    pub nmi: f64,
    pub nmi_by_y: Option<f64>,
    pub nmi_within: f64,
    pub nmi_within_chance: f64,
    pub purity: f64,
    pub one_group_share: f64,
    pub group_keep_rate: f64,
}

impl GroupLabels {
    pub fn rows(&self) -> Vec<GroupLabelRow> {
        let mut rows = Vec::new();
        for (group, counts) in self.counts.iter().enumerate() {
            let total = counts.iter().sum::<usize>().max(1) as f64;
            for (label, &agent_steps) in counts.iter().enumerate() {
                rows.push(GroupLabelRow {
                    kind: self.kind,
                    group,
                    label: self.label_names[label].clone(),
                    agent_steps,
                    share_of_group: agent_steps as f64 / total,
                    nmi: self.nmi,
                    nmi_by_y: self.nmi_by_y,
                    nmi_within: self.nmi_within,
                    nmi_within_chance: self.nmi_within_chance,
                    purity: self.purity,
                    one_group_share: self.one_group_share,
                    group_keep_rate: self.group_keep_rate,
                });
            }
        }
        rows
    }

    /// A few lines for a terminal: the NMIs, then each group's labels.
    pub fn describe(&self) -> String {
        let against = if self.kind == "destination" {
            format!("destination landmark (by x order; steps from {DESTINATION_FROM_STEP})")
        } else {
            "role (nearest the ball, nearest the goal, other)".to_string()
        };
        let by_y = self.nmi_by_y.map_or(String::new(), |v| format!(" ({v:.3} with the landmarks by y order)"));
        let mut text = format!(
            "groups against {against}: NMI {:.3}{by_y}, within episodes {:.3} (a teammate's labels: {:.3}); purity {:.0}%; \
             all agents in one group in {:.0}% of steps, an agent keeps its group in {:.0}% of its steps",
            self.nmi,
            self.nmi_within,
            self.nmi_within_chance,
            100.0 * self.purity,
            100.0 * self.one_group_share,
            100.0 * self.group_keep_rate
        );
        for (group, counts) in self.counts.iter().enumerate() {
            let total: usize = counts.iter().sum();
            let parts: Vec<String> = counts
                .iter()
                .zip(&self.label_names)
                .map(|(&c, name)| format!("{name} {:.0}%", 100.0 * c as f64 / total.max(1) as f64))
                .collect();
            text += &format!("\n  group {group}: {total} agent-steps, {}", parts.join(", "));
        }
        text
    }
}

/// [`GroupLabels`] of traced episodes with groups; none without them (variants without groups).
pub fn group_labels(env: &EnvConfig, episodes: &[Evaluated], entries: usize) -> Option<GroupLabels> {
    let traces: Vec<&super::rollout::Trace> =
        episodes.iter().filter_map(|e| e.trace.as_ref()).filter(|t| !t.groups.is_empty()).collect();
    if traces.is_empty() {
        return None;
    }
    let (kind, label_names): (&'static str, Vec<String>) = match env {
        EnvConfig::Cn(cn) => ("destination", (0..cn.landmarks).map(|l| format!("landmark {} by x", l + 1)).collect()),
        EnvConfig::Grf(_) => ("role", ["nearest ball", "nearest goal", "other"].map(String::from).to_vec()),
    };
    let mut counts = vec![vec![0usize; label_names.len()]; entries];
    let mut by_y = Vec::new();
    // Per episode, the compared steps' groups and labels (paired by agent in `paired`).
    let mut compared: Vec<Vec<(&[i64], Vec<usize>)>> = Vec::new();
    let (mut steps, mut one_group, mut pairs, mut kept) = (0usize, 0usize, 0usize, 0usize);
    for trace in traces {
        let mut episode = Vec::new();
        let (destinations, destinations_y) = match (env, trace.scenes.last()) {
            (EnvConfig::Cn(_), Some(end)) => (Some(destinations_by(end, 0)), Some(destinations_by(end, 1))),
            _ => (None, None),
        };
        for (t, groups) in trace.groups.iter().enumerate() {
            steps += 1;
            one_group += usize::from(groups.iter().all(|&g| g == groups[0]));
            if t > 0 {
                for (a, &g) in groups.iter().enumerate() {
                    pairs += 1;
                    kept += usize::from(trace.groups[t - 1][a] == g);
                }
            }
            let labels = match (&destinations, env) {
                (Some(d), _) if t >= DESTINATION_FROM_STEP => d.clone(),
                (None, EnvConfig::Grf(_)) => roles(&trace.scenes[t]),
                _ => continue,
            };
            for (&g, &label) in groups.iter().zip(&labels) {
                counts[g as usize][label] += 1;
            }
            if let Some(y) = destinations_y.as_ref().filter(|_| t >= DESTINATION_FROM_STEP) {
                by_y.extend(groups.iter().zip(y).map(|(&g, &label)| (g, label as i64)));
            }
            episode.push((groups.as_slice(), labels));
        }
        compared.push(episode);
    }
    let sets = paired(&compared, 0);
    let all: Vec<(i64, i64)> = sets.concat();
    let majority_share = purity(&counts);
    Some(GroupLabels {
        kind,
        label_names,
        counts,
        nmi: nmi(&all),
        nmi_within: nmi_within(&sets),
        nmi_within_chance: nmi_within_of_teammates(&compared),
        nmi_by_y: matches!(env, EnvConfig::Cn(_)).then(|| nmi(&by_y)),
        purity: majority_share,
        one_group_share: one_group as f64 / steps.max(1) as f64,
        group_keep_rate: kept as f64 / pairs.max(1) as f64,
    })
}

/// The within-episode NMI of each agent's group against the labels of the agent `k` places on
/// (cyclically), averaged over `k = 1..n`: see [`GroupLabels::nmi_within_chance`]. 0 for one agent.
fn nmi_within_of_teammates(episodes: &[Vec<(&[i64], Vec<usize>)>]) -> f64 {
    let agents = episodes.iter().flatten().map(|(groups, _)| groups.len()).max().unwrap_or(0);
    if agents < 2 {
        return 0.0;
    }
    (1..agents).map(|k| nmi_within(&paired(episodes, k))).sum::<f64>() / (agents - 1) as f64
}

/// Per episode, each agent's group at each compared step with the label of the agent `shift`
/// places on (cyclically; 0: its own).
fn paired(episodes: &[Vec<(&[i64], Vec<usize>)>], shift: usize) -> Vec<Vec<(i64, i64)>> {
    episodes
        .iter()
        .map(|steps| {
            steps
                .iter()
                .flat_map(|(groups, labels)| {
                    let n = groups.len();
                    groups.iter().enumerate().map(move |(a, &g)| (g, labels[(a + shift) % n] as i64))
                })
                .collect()
        })
        .collect()
}

/// Each agent's nearest landmark in `scene`, as the landmark's rank along `axis` (0: by x,
/// leftmost first; 1: by y, lowest first).
fn destinations_by(scene: &Scene, axis: usize) -> Vec<usize> {
    let mut ranked: Vec<usize> = (0..scene.marks.len()).collect();
    ranked.sort_by(|&a, &b| scene.marks[a][axis].total_cmp(&scene.marks[b][axis]));
    let marks = scene.marks.concat();
    scene
        .agents
        .iter()
        .map(|agent| {
            let (nearest, _) = crate::env::cn::rules::nearest_landmark(agent, &marks);
            ranked.iter().position(|&m| m == nearest).unwrap_or(0)
        })
        .collect()
}

/// Each agent's role in a GRF scene (the ball is its one mark): 0 the agent nearest the ball, 1
/// of the others the one nearest the opponents' goal (largest x), 2 the rest.
fn roles(scene: &Scene) -> Vec<usize> {
    let ball = scene.marks.first().copied().unwrap_or([0.0, 0.0]);
    let d2 = |p: &[f32; 2]| (p[0] - ball[0]).powi(2) + (p[1] - ball[1]).powi(2);
    let n = scene.agents.len();
    let carrier = (0..n).min_by(|&a, &b| d2(&scene.agents[a]).total_cmp(&d2(&scene.agents[b])));
    let forward =
        (0..n).filter(|&a| Some(a) != carrier).max_by(|&a, &b| scene.agents[a][0].total_cmp(&scene.agents[b][0]));
    (0..n)
        .map(|a| {
            if Some(a) == carrier {
                0
            } else if Some(a) == forward {
                1
            } else {
                2
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cn_groups_are_compared_with_each_agents_final_landmark_by_x() {
        use crate::env::{scene::Scene, EpisodeStats};
        use crate::train::rollout::Trace;
        let env = crate::scenario::Scenario::load("dcn-4").unwrap().env;
        // Landmarks at x = 0.5 (listed first) and x = -0.5; agents 0, 1 end at the right one,
        // 2, 3 at the left one. Groups: 1 for agents going right, 0 for left, from step 0.
        let marks = vec![[0.5f32, 0.0], [-0.5, 0.0]];
        let end = Scene {
            agents: vec![[0.5, 0.0], [0.5, 0.05], [-0.5, 0.0], [-0.45, 0.0]],
            marks: marks.clone(),
            ..Scene::default()
        };
        let trace = Trace { groups: vec![vec![1, 1, 0, 0]; 12], actions: vec![], scenes: vec![end; 12] };
        let stats =
            EpisodeStats { env_index: 0, episode_return: 0.0, length: 12, end_step: 12, success: true, score: None };
        let episode = Evaluated { stats, env_episode: 0, trace: Some(trace), group_kl: None };
        let labels = group_labels(&env, &[episode.clone(), episode.clone()], 4).unwrap();
        // Steps 10 and 11 of two episodes, four agents: 16 agent-steps; the left landmark is
        // "landmark 1 by x".
        assert_eq!(labels.counts, vec![vec![8, 0], vec![0, 8], vec![0, 0], vec![0, 0]]);
        assert!((labels.nmi - 1.0).abs() < 1e-12 && (labels.nmi_within - 1.0).abs() < 1e-12);
        assert_eq!((labels.one_group_share, labels.group_keep_rate, labels.purity), (0.0, 1.0, 1.0));
        assert!(labels.describe().contains("NMI 1.000"), "{}", labels.describe());
        // Given a teammate's destination, shifts by one and by three mix each group's two
        // destinations (NMI 0); the shift by two swaps them, which within an episode is a
        // relabelling (1): the chance level is a third.
        assert!((labels.nmi_within_chance - 1.0 / 3.0).abs() < 1e-12, "{}", labels.nmi_within_chance);

        // Each agent its own group: the groups tell the agents apart and say nothing of where
        // they go, yet within an episode they determine the destinations; so do a teammate's.
        let own = Trace { groups: vec![vec![0, 1, 2, 3]; 12], ..episode.trace.clone().unwrap() };
        let own = Evaluated { trace: Some(own), ..episode };
        let labels = group_labels(&env, &[own], 4).unwrap();
        let ceiling = (2f64.ln() / 4f64.ln()).sqrt();
        assert!((labels.nmi_within - ceiling).abs() < 1e-12, "{}", labels.nmi_within);
        assert!((labels.nmi_within_chance - labels.nmi_within).abs() < 1e-12, "{labels:?}");
    }

    #[test]
    fn a_group_for_the_upper_landmark_names_it_by_y_not_by_x() {
        use crate::env::{scene::Scene, EpisodeStats};
        use crate::train::rollout::Trace;
        let env = crate::scenario::Scenario::load("dcn-4").unwrap().env;
        // Two episodes: the right landmark is the lower one in the first, the upper one in the
        // second. Agents 0, 1 end at the upper landmark, 2, 3 at the lower one; group 1 is
        // the upper landmark's in both.
        let episode = |right_y: f32| {
            let (upper, lower) =
                if right_y > 0.0 { ([0.5, right_y], [-0.5, -right_y]) } else { ([-0.5, -right_y], [0.5, right_y]) };
            let end = Scene {
                agents: vec![upper, upper, lower, lower],
                marks: vec![[0.5, right_y], [-0.5, -right_y]],
                ..Scene::default()
            };
            let trace = Trace { groups: vec![vec![1, 1, 0, 0]; 12], actions: vec![], scenes: vec![end; 12] };
            let stats = EpisodeStats {
                env_index: 0,
                episode_return: 0.0,
                length: 12,
                end_step: 12,
                success: true,
                score: None,
            };
            Evaluated { stats, env_episode: 0, trace: Some(trace), group_kl: None }
        };
        let labels = group_labels(&env, &[episode(-0.3), episode(0.3)], 4).unwrap();
        assert!(labels.nmi.abs() < 1e-12, "by x the group is left in one episode, right in the other: {}", labels.nmi);
        assert!((labels.nmi_by_y.unwrap() - 1.0).abs() < 1e-12, "{labels:?}");
        assert!((labels.nmi_within - 1.0).abs() < 1e-12);
        assert!(labels.describe().contains("(1.000 with the landmarks by y order)"), "{}", labels.describe());
    }

    #[test]
    fn grf_roles_follow_the_ball_and_the_goal() {
        let scene =
            Scene { agents: vec![[0.1, 0.0], [0.8, 0.1], [0.5, -0.2]], marks: vec![[0.12, 0.01]], ..Scene::default() };
        assert_eq!(roles(&scene), vec![0, 1, 2]);
    }
}
