//! The runner: steps a batch of environments with the policy and records what the trainer
//! needs, `[T, E, N, ...]`. It owns the per-agent recurrent state and history window across
//! rollouts, and evaluates a policy on environments of its own.

use anyhow::Result;
use tch::{Kind, Tensor};

use crate::env::{
    scene::{Scene, SceneOf},
    Actions, EnvInfo, EpisodeStats, StepBuffers, VecEnv,
};
use crate::model::policy::{initial_hidden, token_dim, Policy};
use crate::train::gae::ValueNorm;

/// One rollout of T steps of E environments of N agents (B = E * N agent rows).
pub struct Rollout {
    pub steps: usize,
    pub envs: usize,
    pub agents: usize,
    /// `[T, B, obs]`
    pub obs: Tensor,
    /// `[T, E, state]`
    pub state: Tensor,
    /// `[T, B, c, token]` (VQ variants only)
    pub tokens: Option<Tensor>,
    /// `[T, B, D]` the `e^j` the policy saw, detached (VQ variants only)
    pub group: Option<Tensor>,
    /// `[T, B]` the index j
    pub group_index: Option<Tensor>,
    /// `[T, B, H]` the recurrent state entering each step, before `masks` is applied
    pub hidden: Tensor,
    /// `[T, B]` 0 where an episode starts at this step, else 1
    pub masks: Tensor,
    /// `[T, B]` (Int64) or `[T, B, A]`
    pub actions: Tensor,
    /// `[T, B]`
    pub log_probs: Tensor,
    /// `[T, E]` critic outputs (normalised scale when value normalisation is on)
    pub values_raw: Vec<f32>,
    /// `[T, E]` in reward units
    pub values: Vec<f32>,
    /// `[T, E]` team reward
    pub rewards: Vec<f32>,
    /// `[T, E]` the value to bootstrap from after each step (see `gae::gae`)
    pub next_values: Vec<f32>,
    /// `[T, E]`
    pub dones: Vec<bool>,
    /// The GCP's share in the acting policy during this rollout (0: it did not act).
    pub gcp_weight: f64,
    /// Seconds spent inside the environments' `step` (the rest of collecting is the learner's).
    pub env_s: f64,
}

/// Environments plus the per-agent state that persists between steps.
pub struct Runner<E: VecEnv> {
    pub env: E,
    out: StepBuffers,
    /// `[B, H]`
    hidden: Tensor,
    /// `[B]` 1 inside an episode, 0 at its first step
    masks: Tensor,
    /// `[B, c, token]` the last c history tokens of each agent
    window: Tensor,
    /// `[B, token - obs]` previous action (one-hot if discrete) and previous reward
    previous: Tensor,
    info: EnvInfo,
    /// Seconds spent inside `env.step` so far.
    env_seconds: f64,
    /// Whether the policy reads history windows (the VQ variants); without, they are not kept.
    keeps_history: bool,
}

impl<E: VecEnv> Runner<E> {
    pub fn new(mut env: E, policy: &Policy, context: i64) -> Result<Self> {
        let info = env.info().clone();
        let mut out = StepBuffers::new(&info, env.num_envs());
        env.reset(&mut out)?;
        let b = (env.num_envs() * info.n_agents) as i64;
        let token = token_dim(&info);
        Ok(Runner {
            out,
            hidden: initial_hidden(b, policy.hidden_dim),
            masks: Tensor::zeros([b], (Kind::Float, tch::Device::Cpu)),
            window: Tensor::zeros([b, context, token], (Kind::Float, tch::Device::Cpu)),
            previous: Tensor::zeros([b, token - info.obs_dim as i64], (Kind::Float, tch::Device::Cpu)),
            info,
            env,
            env_seconds: 0.0,
            keeps_history: policy.vq.is_some(),
        })
    }

    fn rows(&self) -> i64 {
        (self.env.num_envs() * self.info.n_agents) as i64
    }

    /// The current observations `[B, obs]` and states `[E, state]`.
    fn observe(&self) -> (Tensor, Tensor) {
        let obs = Tensor::from_slice(&self.out.obs).view([self.rows(), self.info.obs_dim as i64]);
        let state = Tensor::from_slice(&self.out.state).view([self.env.num_envs() as i64, self.info.state_dim as i64]);
        (obs, state)
    }

    /// Shifts this step's token into every agent's window (cleared where an episode starts).
    fn advance_window(&mut self, obs: &Tensor) {
        let c = self.window.size()[1];
        let keep = self.masks.view([-1, 1, 1]);
        let previous = &self.previous * self.masks.unsqueeze(-1);
        let token = Tensor::cat(&[obs, &previous], -1).unsqueeze(1);
        let old = &self.window * keep;
        self.window = if c == 1 { token } else { Tensor::cat(&[old.narrow(1, 1, c - 1), token], 1) };
    }

    /// One policy step: returns the actions tensor, its log-probs, `e^j` and j, and the
    /// recurrent state that entered the step.
    fn policy_step(&mut self, policy: &Policy, obs: &Tensor, gcp_weight: f64, greedy: bool) -> StepOut {
        if self.keeps_history {
            self.advance_window(obs);
        }
        let (group, group_index) = match &policy.vq {
            Some(vq) => {
                let q = vq.forward(&self.window);
                (Some(vq.policy_embedding(&q, false)), Some(q.index))
            }
            None => (None, None),
        };
        let hidden_in = self.hidden.shallow_clone();
        let masked = &self.hidden * self.masks.unsqueeze(-1);
        let (dist, hidden) = policy.act(obs, group.as_ref(), group_index.as_ref(), &masked, gcp_weight);
        let actions = if greedy { dist.mode() } else { dist.sample() };
        let log_probs = dist.log_prob(&actions);
        self.hidden = hidden;
        StepOut { actions, log_probs, group, group_index, hidden_in }
    }

    /// Sends `actions` to the environments and updates the per-agent state from the outcome.
    fn env_step(&mut self, actions: &Tensor) -> Result<()> {
        let (discrete, continuous);
        let actions_in = if actions.kind() == Kind::Int64 {
            discrete = Vec::<i64>::try_from(actions)?;
            Actions::Discrete(&discrete)
        } else {
            continuous = Vec::<f32>::try_from(actions.flatten(0, -1))?;
            Actions::Continuous(&continuous)
        };
        let started = std::time::Instant::now();
        self.env.step(actions_in, &mut self.out)?;
        self.env_seconds += started.elapsed().as_secs_f64();
        let n = self.info.n_agents;
        if self.keeps_history {
            let team = team_rewards(&self.out.reward, n);
            // Rewards enter the history token as symlog(r): the finishing bonus can be hundreds.
            let symlog: Vec<f32> = team.iter().map(|r| r.signum() * r.abs().ln_1p()).collect();
            let rewards = Tensor::from_slice(&symlog).repeat_interleave_self_int(n as i64, 0, None).unsqueeze(-1);
            let action_repr = match self.info.action_space {
                crate::env::ActionSpace::Discrete { n } => actions.one_hot(n as i64).to_kind(Kind::Float),
                crate::env::ActionSpace::Continuous { low, high, .. } => actions.clamp(low as f64, high as f64),
            };
            self.previous = Tensor::cat(&[action_repr, rewards], -1);
        }
        let done: Vec<f32> = (0..self.env.num_envs()).map(|e| if self.out.done(e) { 0.0 } else { 1.0 }).collect();
        self.masks = Tensor::from_slice(&done).repeat_interleave_self_int(n as i64, 0, None);
        Ok(())
    }

    /// Collects `steps` steps with sampled actions.
    pub fn collect(
        &mut self,
        policy: &Policy,
        steps: usize,
        gcp_weight: f64,
        value_norm: Option<&ValueNorm>,
        bootstrap_truncated: bool,
    ) -> Result<(Rollout, Vec<EpisodeStats>)> {
        tch::no_grad(|| self.collect_inner(policy, steps, gcp_weight, value_norm, bootstrap_truncated))
    }

    fn collect_inner(
        &mut self,
        policy: &Policy,
        steps: usize,
        gcp_weight: f64,
        value_norm: Option<&ValueNorm>,
        bootstrap_truncated: bool,
    ) -> Result<(Rollout, Vec<EpisodeStats>)> {
        let envs = self.env.num_envs();
        let denorm =
            |v: &[f32]| -> Vec<f32> { v.iter().map(|&x| value_norm.map_or(x, |n| n.denormalize(x))).collect() };
        let (mut obs_s, mut state_s, mut tokens_s, mut group_s, mut index_s) = (vec![], vec![], vec![], vec![], vec![]);
        let (mut hidden_s, mut masks_s, mut actions_s, mut logp_s) = (vec![], vec![], vec![], vec![]);
        let (mut values_raw, mut rewards, mut dones) = (vec![], vec![], vec![]);
        // Where an episode ended: the value to bootstrap from (0 if terminal); else None, filled
        // with the next step's value below.
        let mut at_end: Vec<Option<f32>> = Vec::with_capacity(steps * envs);
        let mut episodes = Vec::new();
        let env_seconds_before = self.env_seconds;
        // A limit that is part of the task (CN) ends the returns like a terminal state.
        let bootstrap_truncated = bootstrap_truncated && !self.info.limit_ends_task;
        for _ in 0..steps {
            if crate::stop::requested().is_some() {
                return Err(crate::stop::Interrupted.into());
            }
            let (obs, state) = self.observe();
            let step = self.policy_step(policy, &obs, gcp_weight, false);
            values_raw.extend(Vec::<f32>::try_from(policy.value(&state))?);
            masks_s.push(self.masks.shallow_clone());
            if self.keeps_history {
                tokens_s.push(self.window.shallow_clone());
            }
            self.env_step(&step.actions)?;
            rewards.extend(team_rewards(&self.out.reward, self.info.n_agents));
            let final_values = if bootstrap_truncated && self.out.truncated.iter().any(|&t| t) {
                let finals = Tensor::from_slice(&self.out.final_state).view([envs as i64, -1]);
                Some(denorm(&Vec::<f32>::try_from(policy.value(&finals))?))
            } else {
                None
            };
            for e in 0..envs {
                dones.push(self.out.done(e));
                at_end.push(match (self.out.terminated[e], self.out.truncated[e], &final_values) {
                    (true, _, _) => Some(0.0),
                    (false, true, Some(v)) => Some(v[e]),
                    (false, true, None) => Some(0.0),
                    (false, false, _) => None,
                });
            }
            episodes.extend(self.out.episodes.iter().copied());
            obs_s.push(obs);
            state_s.push(state);
            hidden_s.push(step.hidden_in);
            actions_s.push(step.actions);
            logp_s.push(step.log_probs);
            if let (Some(g), Some(i)) = (step.group, step.group_index) {
                group_s.push(g);
                index_s.push(i);
            }
        }
        let (_, last_state) = self.observe();
        let last_values = denorm(&Vec::<f32>::try_from(policy.value(&last_state))?);
        let values = denorm(&values_raw);
        let next_values = (0..steps * envs)
            .map(|k| match at_end[k] {
                Some(v) => v,
                None if k + envs < steps * envs => values[k + envs],
                None => last_values[k % envs],
            })
            .collect();
        let stack = |v: &[Tensor]| Tensor::stack(v, 0);
        let vq = policy.vq.is_some();
        Ok((
            Rollout {
                steps,
                envs,
                agents: self.info.n_agents,
                obs: stack(&obs_s),
                state: stack(&state_s),
                tokens: vq.then(|| stack(&tokens_s)),
                group: vq.then(|| stack(&group_s)),
                group_index: vq.then(|| stack(&index_s)),
                hidden: stack(&hidden_s),
                masks: stack(&masks_s),
                actions: stack(&actions_s),
                log_probs: stack(&logp_s),
                values_raw,
                values,
                rewards,
                next_values,
                dones,
                gcp_weight,
                env_s: self.env_seconds - env_seconds_before,
            },
            episodes,
        ))
    }

    /// Runs until `episodes` episodes have finished, each environment contributing its fixed
    /// share (so short episodes are not over-represented), and returns them. Greedy: the most
    /// likely action (the mean for continuous actions) instead of a sample. With `scene`, each
    /// episode also comes with its trace: every step's groups and scene.
    pub fn evaluate(
        &mut self,
        policy: &Policy,
        episodes: usize,
        gcp_weight: f64,
        greedy: bool,
        scene: Option<SceneOf<'_>>,
    ) -> Result<Vec<Evaluated>> {
        tch::no_grad(|| {
            let envs = self.env.num_envs();
            let width = self.info.n_agents * self.info.obs_dim;
            let mut quota = EpisodeQuota::new(episodes, envs);
            let mut traces: Vec<Trace> = vec![Trace::default(); envs];
            let mut done = Vec::with_capacity(episodes);
            while !quota.full() {
                let (obs, _) = self.observe();
                let step = self.policy_step(policy, &obs, gcp_weight, greedy);
                if let Some(scene) = scene {
                    let groups = match &step.group_index {
                        Some(index) => Vec::<i64>::try_from(index)?,
                        None => Vec::new(),
                    };
                    for (e, trace) in traces.iter_mut().enumerate() {
                        trace.scenes.push(scene(&self.out.obs[e * width..(e + 1) * width]));
                        if !groups.is_empty() {
                            let n = self.info.n_agents;
                            trace.groups.push(groups[e * n..(e + 1) * n].to_vec());
                        }
                    }
                }
                self.env_step(&step.actions)?;
                for stats in &self.out.episodes {
                    let trace = std::mem::take(&mut traces[stats.env_index]);
                    if let Some(env_episode) = quota.accept(stats) {
                        done.push(Evaluated { stats: *stats, env_episode, trace: scene.is_some().then_some(trace) });
                    }
                }
            }
            Ok(done)
        })
    }

    /// Starts every environment afresh (evaluation begins from new episodes).
    pub fn reset(&mut self) -> Result<()> {
        self.env.reset(&mut self.out)?;
        let _ = self.masks.zero_();
        let _ = self.hidden.zero_();
        let _ = self.window.zero_();
        let _ = self.previous.zero_();
        Ok(())
    }
}

struct StepOut {
    actions: Tensor,
    log_probs: Tensor,
    group: Option<Tensor>,
    group_index: Option<Tensor>,
    hidden_in: Tensor,
}

/// The team reward of each environment: environments write the shared team reward into every
/// agent's slot, so the mean over agents is that reward.
pub fn team_rewards(per_agent: &[f32], agents: usize) -> Vec<f32> {
    per_agent.chunks_exact(agents).map(|r| r.iter().sum::<f32>() / agents as f32).collect()
}

/// One evaluation episode: what it amounted to, which of its environment's episodes it was, and
/// (when asked for) what happened in it.
#[derive(Clone, Debug, PartialEq)]
pub struct Evaluated {
    pub stats: EpisodeStats,
    /// 0 for the environment's first episode, 1 for its second, ...
    pub env_episode: usize,
    pub trace: Option<Trace>,
}

/// Every step of one episode (the state each action was taken in).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Trace {
    /// `[T][N]` the group index of each agent (empty for variants without groups).
    pub groups: Vec<Vec<i64>>,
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{TrainConfig, Variant};
    use crate::env::ActionSpace;
    use tch::nn::VarStore;

    /// Two environments of one agent whose episodes end on a script: env 0 terminates after 3
    /// steps, env 1 is cut at its limit after 5. The state is the step count within the episode.
    struct Scripted {
        info: EnvInfo,
        t: [usize; 2],
    }

    impl Scripted {
        fn new(limit_ends_task: bool) -> Scripted {
            let info = EnvInfo {
                n_agents: 1,
                obs_dim: 2,
                state_dim: 1,
                action_space: ActionSpace::Discrete { n: 2 },
                episode_limit: 5,
                limit_ends_task,
            };
            Scripted { info, t: [0, 0] }
        }
    }

    impl VecEnv for Scripted {
        fn info(&self) -> &EnvInfo {
            &self.info
        }
        fn num_envs(&self) -> usize {
            2
        }
        fn reset(&mut self, out: &mut StepBuffers) -> Result<()> {
            self.t = [0, 0];
            out.state.fill(0.0);
            Ok(())
        }
        fn step(&mut self, _: Actions<'_>, out: &mut StepBuffers) -> Result<()> {
            out.episodes.clear();
            for e in 0..2 {
                self.t[e] += 1;
                out.reward[e] = 1.0;
                out.terminated[e] = e == 0 && self.t[e] == 3;
                out.truncated[e] = e == 1 && self.t[e] == 5;
                if out.done(e) {
                    out.final_state[e] = self.t[e] as f32;
                    self.t[e] = 0;
                }
                out.state[e] = self.t[e] as f32;
            }
            Ok(())
        }
    }

    /// A MAPPO policy whose critic says `value` for every state.
    fn constant_critic(info: &EnvInfo, value: f64) -> (VarStore, Policy) {
        let vs = VarStore::new(tch::Device::Cpu);
        let policy = Policy::new(&vs.root(), info, &TrainConfig { variant: Variant::Mappo, ..Default::default() });
        tch::no_grad(|| {
            for (name, mut t) in vs.variables() {
                match name.as_str() {
                    "critic.out.weight" => drop(t.fill_(0.0)),
                    "critic.out.bias" => drop(t.fill_(value)),
                    _ => {}
                }
            }
        });
        (vs, policy)
    }

    /// The next values of 10 steps of the scripted envs, `[T][E]`.
    fn next_values(limit_ends_task: bool, bootstrap_truncated: bool) -> Vec<[f32; 2]> {
        let env = Scripted::new(limit_ends_task);
        let (_vs, policy) = constant_critic(&env.info, 0.5);
        let mut runner = Runner::new(env, &policy, 1).unwrap();
        let (rollout, _) = runner.collect(&policy, 10, 0.0, None, bootstrap_truncated).unwrap();
        assert_eq!(rollout.values, vec![0.5; 20]);
        rollout.next_values.chunks_exact(2).map(|v| [v[0], v[1]]).collect()
    }

    #[test]
    fn episode_ends_bootstrap_as_their_kind_says() {
        let v = 0.5;
        // Env 0 terminates at steps 3, 6, 9 (indices 2, 5, 8): nothing past a terminal state.
        // Env 1 is cut at steps 5 and 10 (indices 4, 9): V(final state) when bootstrapping.
        let want = |cut: f32| -> Vec<[f32; 2]> {
            (0..10)
                .map(|t| {
                    let env0 = if t % 3 == 2 { 0.0 } else { v };
                    let env1 = if t % 5 == 4 { cut } else { v };
                    [env0, env1]
                })
                .collect()
        };
        assert_eq!(next_values(false, true), want(v), "a cut episode bootstraps from its final state");
        assert_eq!(next_values(false, false), want(0.0), "bootstrap_truncated = false: a cut ends the returns");
        // A limit that is part of the task (CN) ends the returns whatever bootstrap_truncated says.
        assert_eq!(next_values(true, true), want(0.0), "the limit ends the task");
    }

    #[test]
    fn a_cn_episode_at_its_limit_is_not_bootstrapped() {
        // dcn-2 with actions that never solve it: every 25th step ends the episode at its limit.
        let scenario = crate::scenario::Scenario::load("dcn-2").unwrap();
        let env = crate::train::make_env(&scenario, 2, 0, crate::seeding::Stream::Env, &Default::default()).unwrap();
        let (_vs, policy) = constant_critic(env.info(), 2.0);
        let mut runner = Runner::new(env, &policy, 1).unwrap();
        let (rollout, episodes) = runner.collect(&policy, 50, 0.0, None, true).unwrap();
        let unsolved: Vec<_> = episodes.iter().filter(|e| !e.success).collect();
        assert!(!unsolved.is_empty(), "some episode reaches the limit");
        for (k, (&next, &done)) in rollout.next_values.iter().zip(&rollout.dones).enumerate() {
            let want = if done { 0.0 } else { 2.0 };
            assert_eq!(next, want, "next value at step {} of env {}", k / 2, k % 2);
        }
    }
}
