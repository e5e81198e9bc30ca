//! Where things are on the field, read back from the observations: the agents, and the
//! landmarks (CN) or the ball (GRF). For pictures of episodes; nothing learns from it.

use crate::env::EnvInfo;
use crate::scenario::EnvConfig;

/// One step of an episode, in world coordinates.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Scene {
    /// `[N]` each agent's position.
    pub agents: Vec<[f32; 2]>,
    /// CN: the landmarks; GRF: the ball.
    pub marks: Vec<[f32; 2]>,
    /// GRF: the opponents and the left team's players no agent controls at this step, each with
    /// its player number in its team (0: the keeper); empty on CN.
    pub opponents: Vec<(usize, [f32; 2])>,
    pub teammates: Vec<(usize, [f32; 2])>,
}

/// Reads the scene of one environment from its observations (for tracing episodes).
pub type SceneOf<'a> = &'a dyn Fn(&[f32]) -> Scene;

/// The scene of one environment from its agents' observations `[N, obs_dim]`.
pub fn scene_of(env: &EnvConfig, info: &EnvInfo, obs: &[f32]) -> Scene {
    let rows: Vec<&[f32]> = obs.chunks_exact(info.obs_dim).collect();
    match env {
        // CN: own position at 2..4, then the displacement to each landmark.
        EnvConfig::Cn(cn) => {
            let agents: Vec<[f32; 2]> = rows.iter().map(|o| [o[2], o[3]]).collect();
            let first = rows[0];
            let marks = (0..cn.landmarks).map(|l| [first[2] + first[4 + 2 * l], first[3] + first[5 + 2 * l]]).collect();
            Scene { agents, marks, ..Scene::default() }
        }
        // GRF simple115v2: the active player's one-hot (97..108) indexes the left team's
        // positions (0..22); the ball is at 88..90.
        // The right team's positions are at 44..66; a missing player reads -1, -1.
        EnvConfig::Grf(_) => {
            let active: Vec<usize> =
                rows.iter().map(|o| (0..11).max_by(|&a, &b| o[97 + a].total_cmp(&o[97 + b])).unwrap_or(0)).collect();
            let agents = active.iter().zip(&rows).map(|(&a, o)| [o[2 * a], o[2 * a + 1]]).collect();
            let present = |o: &[f32], base: usize, p: usize| {
                let (x, y) = (o[base + 2 * p], o[base + 2 * p + 1]);
                (!(x == -1.0 && y == -1.0)).then_some((p, [x, y]))
            };
            let first = rows[0];
            let opponents = (0..11).filter_map(|p| present(first, 44, p)).collect();
            let teammates = (0..11).filter(|p| !active.contains(p)).filter_map(|p| present(first, 0, p)).collect();
            Scene { agents, marks: vec![[first[88], first[89]]], opponents, teammates }
        }
    }
}

/// How the agents split over their nearest marks, largest share first: "3-1" on CN is three
/// agents nearest one landmark and one nearest the other. A team that sends every agent to its
/// nearest landmark solves only the even starts ("2-2"); the others need an agent to go further.
pub fn nearest_split(scene: &Scene) -> String {
    split_name(by_nearest_mark(scene, f32::INFINITY).0)
}

/// How the agents occupy the landmarks under CN's rule (each agent its nearest, and only within
/// [`OCCUPY_RADIUS`](crate::env::cn::rules::OCCUPY_RADIUS)), named as in [`nearest_split`] ("2-1":
/// two agents on one landmark, one on the other), and how far each agent that occupies none is
/// from its nearest landmark. Where an episode ends unsolved, this says what was missing.
pub fn occupancy(scene: &Scene) -> (String, Vec<f32>) {
    let (counts, idle) = by_nearest_mark(scene, crate::env::cn::rules::OCCUPY_RADIUS);
    (split_name(counts), idle)
}

/// Agents counted by their nearest mark where they are within `radius` of it, and the distances
/// of the others.
fn by_nearest_mark(scene: &Scene, radius: f32) -> (Vec<usize>, Vec<f32>) {
    let marks = scene.marks.concat();
    let mut counts = vec![0usize; scene.marks.len()];
    let mut beyond = Vec::new();
    for agent in &scene.agents {
        // The rules' own choice of an agent's nearest landmark (the first of equally near ones).
        let (nearest, d2) = crate::env::cn::rules::nearest_landmark(agent, &marks);
        match counts.get_mut(nearest) {
            Some(count) if d2 <= radius * radius => *count += 1,
            _ => beyond.push(d2.sqrt()),
        }
    }
    (counts, beyond)
}

/// Counts per mark as a name, largest first: `[1, 3]` -> "3-1".
fn split_name(mut counts: Vec<usize>) -> String {
    counts.sort_unstable_by(|a, b| b.cmp(a));
    counts.iter().map(usize::to_string).collect::<Vec<_>>().join("-")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::cn::{CnActions, CnConfig, CnVecEnv, OnSolved};
    use crate::env::{StepBuffers, VecEnv};

    #[test]
    fn cn_scene_is_the_true_positions() {
        let config = CnConfig::new(2, CnActions::Discrete, OnSolved::Bonus);
        let mut env = CnVecEnv::new(config.clone(), 1, 3).unwrap();
        let mut out = StepBuffers::new(env.info(), 1);
        env.reset(&mut out).unwrap();
        let scene = scene_of(&EnvConfig::Cn(config), env.info(), &out.obs);
        let close = |a: [f32; 2], b: &[f32]| (a[0] - b[0]).abs() < 1e-6 && (a[1] - b[1]).abs() < 1e-6;
        let (agents, landmarks) = (env.agent_positions(0), env.landmark_positions(0));
        assert_eq!(scene.agents.len(), 4);
        for (i, p) in scene.agents.iter().enumerate() {
            assert!(close(*p, &agents[2 * i..2 * i + 2]));
        }
        for (l, p) in scene.marks.iter().enumerate() {
            assert!(close(*p, &landmarks[2 * l..2 * l + 2]));
        }
    }

    #[test]
    fn the_split_counts_agents_by_their_nearest_mark_largest_first() {
        let marks = vec![[0.0, 0.0], [1.0, 0.0]];
        let scene = |agents: Vec<[f32; 2]>| Scene { agents, marks: marks.clone(), ..Scene::default() };
        assert_eq!(nearest_split(&scene(vec![[0.9, 0.1], [0.1, 0.0], [0.6, 0.0], [1.2, -0.3]])), "3-1");
        assert_eq!(nearest_split(&scene(vec![[0.1, 0.0], [0.2, 0.5], [0.9, 0.0], [1.0, 1.0]])), "2-2");
        assert_eq!(nearest_split(&scene(vec![[0.1, 0.0], [0.2, 0.5], [0.3, 0.0], [-1.0, 1.0]])), "4-0");
        let three = Scene {
            agents: vec![[0.0, 0.1], [2.0, 0.0], [2.1, 0.0]],
            marks: vec![[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]],
            ..Scene::default()
        };
        assert_eq!(nearest_split(&three), "2-1-0");
    }

    #[test]
    fn occupancy_counts_agents_within_the_radius_of_their_nearest_landmark_and_measures_the_rest() {
        let marks = vec![[0.0, 0.0], [1.0, 0.0]];
        // Two on the first landmark, one on the second, one 0.15 beside the first.
        let scene =
            Scene { agents: vec![[0.05, 0.0], [0.0, -0.08], [1.0, 0.09], [-0.15, 0.0]], marks, ..Scene::default() };
        let (name, idle) = occupancy(&scene);
        assert_eq!(name, "2-1");
        assert_eq!(idle.len(), 1);
        assert!((idle[0] - 0.15).abs() < 1e-6, "{idle:?}");
        assert_eq!(nearest_split(&scene), "3-1", "the split ignores the radius");
        let nobody = Scene { agents: vec![[0.5, 0.5]], marks: vec![[0.0, 0.0], [1.0, 1.0]], ..Scene::default() };
        assert_eq!(occupancy(&nobody).0, "0-0");
    }
}
