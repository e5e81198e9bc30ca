//! Evaluating a policy: a fixed share of episodes from each environment, with their traces
//! when asked for.

use anyhow::Result;
use tch::{Kind, Tensor};

use super::{Rows, Runner};
use crate::algo::{Acting, Actor};
use crate::env::{
    scene::{Scene, SceneOf},
    EpisodeStats, VecEnv,
};

impl<E: VecEnv> Runner<E> {
    /// Runs until `episodes` episodes have finished, each environment contributing its fixed
    /// share (so short episodes are not over-represented), and returns them. Greedy: the most
    /// likely action (the mean for continuous actions) instead of a sample. With `scene`, each
    /// episode also comes with its trace: every step's groups and scene.
    pub fn evaluate(
        &mut self,
        policy: &dyn Actor,
        episodes: usize,
        acting: Acting,
        greedy: bool,
        scene: Option<SceneOf<'_>>,
    ) -> Result<Vec<Evaluated>> {
        tch::no_grad(|| {
            let envs = self.env.num_envs();
            let width = self.info.n_agents * self.info.obs_dim;
            let mut quota = EpisodeQuota::new(episodes, envs);
            let mut traces: Vec<Trace> = vec![Trace::default(); envs];
            // Per environment, the KL of replaced groups summed over its episode's agent-steps.
            let mut kl: Vec<(f64, usize)> = vec![(0.0, 0); envs];
            let mut done = Vec::with_capacity(episodes);
            while !quota.full() {
                if crate::stop::requested().is_some() {
                    return Err(crate::stop::Interrupted.into());
                }
                let (obs, _) = self.observe();
                let noise = (!greedy).then(|| self.action_noise(&[]));
                let step = self.policy_step(policy, &obs, &Rows::All, acting, noise.as_ref(), None)?;
                if let Some(step_kl) = &step.group_kl {
                    let n = self.info.n_agents;
                    for (row, value) in Vec::<f32>::try_from(step_kl)?.into_iter().enumerate() {
                        kl[row / n].0 += f64::from(value);
                        kl[row / n].1 += 1;
                    }
                }
                if let Some(scene) = scene {
                    let per_agent = |t: Option<&Tensor>| -> Result<Vec<i64>> {
                        Ok(match t {
                            Some(t) if t.kind() == Kind::Int64 => Vec::<i64>::try_from(t)?,
                            _ => Vec::new(),
                        })
                    };
                    let groups = per_agent(step.group_index.as_ref())?;
                    let actions = per_agent(Some(&step.actions))?;
                    let n = self.info.n_agents;
                    for (e, trace) in traces.iter_mut().enumerate() {
                        trace.scenes.push(scene(&self.out.obs[e * width..(e + 1) * width]));
                        if !groups.is_empty() {
                            trace.groups.push(groups[e * n..(e + 1) * n].to_vec());
                        }
                        if !actions.is_empty() {
                            trace.actions.push(actions[e * n..(e + 1) * n].to_vec());
                        }
                    }
                }
                self.env_step(&step.actions)?;
                for stats in &self.out.episodes {
                    let trace = std::mem::take(&mut traces[stats.env_index]);
                    let (sum, count) = std::mem::take(&mut kl[stats.env_index]);
                    if let Some(env_episode) = quota.accept(stats) {
                        let group_kl = (count > 0).then(|| sum / count as f64);
                        let trace = scene.is_some().then_some(trace);
                        done.push(Evaluated { stats: *stats, env_episode, trace, group_kl });
                    }
                }
            }
            Ok(done)
        })
    }
}

/// One evaluation episode: what it amounted to, which of its environment's episodes it was, and
/// (when asked for) what happened in it.
#[derive(Clone, Debug, PartialEq)]
pub struct Evaluated {
    pub stats: EpisodeStats,
    /// 0 for the environment's first episode, 1 for its second, ...
    pub env_episode: usize,
    pub trace: Option<Trace>,
    /// With replaced groups (`GroupChoice`), the mean over the episode's agent-steps of
    /// KL(the learned groups' action distribution || the acting one), in nats.
    pub group_kl: Option<f64>,
}

/// Every step of one episode (the state each action was taken in).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Trace {
    /// `[T][N]` the group index of each agent (empty for variants without groups).
    pub groups: Vec<Vec<i64>>,
    /// `[T][N]` each agent's action (empty for continuous actions).
    pub actions: Vec<Vec<i64>>,
    /// `[T]`
    pub scenes: Vec<Scene>,
}

/// Collects a fixed number of episodes from a batch, each environment contributing a fixed share:
/// taking whichever episodes end first would over-represent short ones.
pub struct EpisodeQuota {
    quota: Vec<usize>,
    taken: Vec<usize>,
    episodes: Vec<EpisodeStats>,
    wanted: usize,
}

impl EpisodeQuota {
    pub fn new(episodes: usize, envs: usize) -> Self {
        EpisodeQuota {
            quota: (0..envs).map(|e| episodes / envs + usize::from(e < episodes % envs)).collect(),
            taken: vec![0; envs],
            episodes: Vec::with_capacity(episodes),
            wanted: episodes,
        }
    }

    /// Keeps those of `finished` whose environment has not yet given its share.
    pub fn offer(&mut self, finished: &[EpisodeStats]) {
        for ep in finished {
            self.accept(ep);
        }
    }

    /// Keeps `ep` if its environment has not yet given its share; returns which of that
    /// environment's episodes it is (its episodes are kept in order, from the first).
    pub fn accept(&mut self, ep: &EpisodeStats) -> Option<usize> {
        let e = ep.env_index;
        (self.taken[e] < self.quota[e]).then(|| {
            self.taken[e] += 1;
            self.episodes.push(*ep);
            self.taken[e] - 1
        })
    }

    pub fn full(&self) -> bool {
        self.episodes.len() >= self.wanted
    }

    pub fn into_episodes(self) -> Vec<EpisodeStats> {
        self.episodes
    }
}
