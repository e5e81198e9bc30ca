//! The runner: steps a batch of environments with the policy and records what the trainer
//! needs, `[T, E, N, ...]`. It owns the per-agent recurrent state and history window across
//! rollouts, and evaluates a policy on environments of its own.

use std::ops::Range;

use anyhow::Result;
use tch::{Device, Kind, Tensor};

use crate::algo::{token_width, Acting, Actor, GroupChoice, Groups, StepInput};
use crate::env::{Actions, EnvInfo, StepBuffers, VecEnv};
use crate::nn::dist::action_noise;

mod collect;
mod evaluate;
#[cfg(test)]
mod tests;

pub use collect::RolloutNoise;
pub use evaluate::{EpisodeQuota, Evaluated, Trace};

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
    /// Seconds spent stepping the environments (sending and waiting for them) so far.
    env_seconds: f64,
    /// Whether the policy reads history windows (the VQ variants); without, they are not kept.
    keeps_history: bool,
    /// Draws of replaced groups (`eval --groups shuffle`).
    group_rng: crate::seeding::Rng,
    /// `[B]` or `[B, A]`: the actions last sent (they enter the next history token).
    last_actions: Tensor,
    /// Parts sent and not yet answered.
    in_flight: usize,
    /// How many answered parts the policy waits for before it acts: every call costs the same
    /// fixed overhead whatever its rows, and the trainer shares the cores with the engines. As
    /// long as two parts per core are still stepping, the cores stay busy meanwhile.
    batch_parts: usize,
    /// The environments of each part of the batch (`VecEnv::parts`, fixed for its lifetime).
    parts: Vec<Range<usize>>,
    /// The policy's device: the agents' state lives there, and each step's observations cross
    /// to it once, as one batch (the actions come back once).
    device: Device,
}

impl<E: VecEnv> Runner<E> {
    pub fn new(mut env: E, policy: &dyn Actor, context: i64) -> Result<Self> {
        let info = env.info().clone();
        let mut out = StepBuffers::new(&info, env.num_envs());
        env.reset(&mut out)?;
        let b = (env.num_envs() * info.n_agents) as i64;
        let history = policy.history_width();
        let observed = history.unwrap_or(info.obs_dim as i64);
        let token = token_width(&info, observed);
        let device = policy.device();
        let last_actions = match info.action_space {
            crate::env::ActionSpace::Discrete { .. } => Tensor::zeros([b], (Kind::Int64, device)),
            crate::env::ActionSpace::Continuous { dim, .. } => Tensor::zeros([b, dim as i64], (Kind::Float, device)),
        };
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        let parts = env.parts();
        let batch_parts = parts.len().saturating_sub(2 * cores).max(1);
        Ok(Runner {
            last_actions,
            in_flight: 0,
            batch_parts,
            parts,
            out,
            hidden: policy.initial_hidden(b),
            masks: Tensor::zeros([b], (Kind::Float, device)),
            window: Tensor::zeros([b, context, token], (Kind::Float, device)),
            previous: Tensor::zeros([b, token - observed], (Kind::Float, device)),
            group_rng: crate::seeding::rng(0, crate::seeding::Stream::Groups, 0),
            device,
            info,
            env,
            env_seconds: 0.0,
            keeps_history: history.is_some(),
        })
    }

    /// Noise for sampling one action per agent row behind the `lead` dimensions.
    fn action_noise(&self, lead: &[i64]) -> Tensor {
        let dim = match self.info.action_space {
            crate::env::ActionSpace::Discrete { .. } => None,
            crate::env::ActionSpace::Continuous { dim, .. } => Some(dim as i64),
        };
        action_noise(dim, lead, self.rows(), self.device)
    }

    fn rows(&self) -> i64 {
        (self.env.num_envs() * self.info.n_agents) as i64
    }

    /// The current observations `[B, obs]` and states `[E, state]`, on the policy's device.
    fn observe(&self) -> (Tensor, Tensor) {
        let obs = Tensor::from_slice(&self.out.obs).view([self.rows(), self.info.obs_dim as i64]);
        let state = Tensor::from_slice(&self.out.state).view([self.env.num_envs() as i64, self.info.state_dim as i64]);
        (obs.to_device(self.device), state.to_device(self.device))
    }

    /// `values` (one per environment in the answered parts) for each of their agent rows.
    fn per_agent_rows(&self, values: &[f32]) -> Tensor {
        let n = self.info.n_agents as i64;
        Tensor::from_slice(values).to_device(self.device).repeat_interleave_self_int(n, 0, None)
    }

    /// Every agent's window with this step's token shifted in (cleared where an episode starts),
    /// for `obs` of every row; [`policy_step`](Self::policy_step) keeps the rows that act.
    fn advanced_window(&self, policy: &dyn Actor, obs: &Tensor) -> Tensor {
        let c = self.window.size()[1];
        let previous = &self.previous * self.masks.unsqueeze(-1);
        let observed = policy.history_features(obs);
        let token = Tensor::cat(&[&observed, &previous], -1).unsqueeze(1);
        let old = &self.window * self.masks.view([-1, 1, 1]);
        if c == 1 {
            token
        } else {
            Tensor::cat(&[old.narrow(1, 1, c - 1), token], 1)
        }
    }

    /// The groups that replace the learned ones `index [B]` (of `entries`), or none to keep them.
    fn replaced_groups(&mut self, choice: GroupChoice, index: &Tensor, entries: i64) -> Option<Tensor> {
        match choice {
            GroupChoice::Learned => None,
            GroupChoice::Fixed(k) => Some(index.full_like(k)),
            GroupChoice::Shuffle if entries < 2 => Some(index.shallow_clone()),
            GroupChoice::Shuffle => {
                use rand::RngExt;
                // Another entry: the learned one plus 1 to K - 1, around the codebook.
                let offsets: Vec<i64> = (0..index.size()[0]).map(|_| self.group_rng.random_range(1..entries)).collect();
                let offsets = Tensor::from_slice(&offsets).to_device(index.device());
                Some((index + offsets).remainder(entries))
            }
        }
    }

    /// Seeds the draws of replaced groups (`GroupChoice::Shuffle`) from the evaluation seed.
    pub fn seed_groups(&mut self, seed: u64) {
        self.group_rng = crate::seeding::rng(seed, crate::seeding::Stream::Groups, 0);
    }

    /// One policy step of the agents in `rows`: the actions, their log-probs, `e^j` and j, and
    /// the state that entered the step (window and recurrent state, before `masks`), for those
    /// rows. `obs` holds every row's observation, and `noise` (see `ActionDist::sample_from`;
    /// none: the most likely actions) and `draws` every row's numbers. The networks see the
    /// whole batch every time and only `rows` keep what came out: a row's result then does not
    /// depend on which other rows acted with it (a matrix product's rounding depends on the
    /// batch's size), so a rollout is the same to the bit whatever order its workers answer in.
    fn policy_step(
        &mut self,
        policy: &dyn Actor,
        obs: &Tensor,
        rows: &Rows,
        acting: Acting,
        noise: Option<&Tensor>,
        draws: Option<&Tensor>,
    ) -> Result<StepOut> {
        let window = if self.keeps_history { self.advanced_window(policy, obs) } else { self.window.shallow_clone() };
        // The groups the policy acts with, and (when they are replaced) the learned ones.
        let (groups, learned) = match (policy.groups(&window), policy.group_count()) {
            (Some(groups), Some(entries)) => match self.replaced_groups(acting.groups, &groups.index, entries) {
                Some(index) => {
                    let Some(embedding) = policy.group_embedding(&index) else {
                        anyhow::bail!("this actor has groups and cannot embed replaced ones (Actor::group_embedding)")
                    };
                    (Some(Groups { embedding, index }), Some(groups))
                }
                None => (Some(groups), None),
            },
            (groups, _) => (groups, None),
        };
        let (hidden_in, masks) = (self.hidden.shallow_clone(), self.masks.shallow_clone());
        let masked = &hidden_in * masks.unsqueeze(-1);
        let input = StepInput { obs, hidden: &masked, started: &masks, previous_actions: &self.last_actions, draws };
        let acted = policy.act(input, groups.as_ref(), acting)?;
        let (dist, hidden) = (acted.dist, acted.hidden);
        // How far the replaced groups moved each agent's action distribution from the one its
        // learned groups give, from the same state.
        let group_kl = match &learned {
            Some(learned) => policy.act(input, Some(learned), acting)?.dist.kl(&dist).map(|kl| rows.take(&kl)),
            None => None,
        };
        let (group, group_index) = match groups {
            Some(Groups { embedding, index }) => (Some(embedding), Some(index)),
            None => (None, None),
        };
        // RODE's roles stand where CoS's groups do: kept in the rollout, drawn in traces.
        let group_index = group_index.or(acted.roles);
        let actions = match noise {
            Some(noise) => dist.sample_from(noise),
            None => dist.mode(),
        };
        let log_probs = dist.log_prob(&actions);
        let (actions, window) = (rows.take(&actions), rows.take(&window));
        if self.keeps_history {
            rows.put(&mut self.window, window.shallow_clone());
        }
        rows.put(&mut self.hidden, rows.take(&hidden));
        rows.put(&mut self.last_actions, actions.shallow_clone());
        Ok(StepOut {
            actions,
            group_kl,
            log_probs: rows.take(&log_probs),
            group: group.map(|g| rows.take(&g)),
            group_index: group_index.map(|j| rows.take(&j)),
            hidden_in: rows.take(&hidden_in),
            masks: rows.take(&masks),
            window,
        })
    }

    /// Sends each part in `parts` its agents' rows of `actions` (the rows of `parts`, in order).
    fn send(&mut self, parts: &[(usize, Range<usize>)], actions: &Tensor) -> Result<()> {
        let started = std::time::Instant::now();
        // To the host once for all parts (one copy from a GPU), then split.
        let width = self.info.n_agents * actions.size().get(1).map_or(1, |&a| a as usize);
        enum Host {
            Discrete(Vec<i64>),
            Continuous(Vec<f32>),
        }
        let host = if actions.kind() == Kind::Int64 {
            Host::Discrete(Vec::<i64>::try_from(actions)?)
        } else {
            Host::Continuous(Vec::<f32>::try_from(actions.flatten(0, -1))?)
        };
        let mut offset = 0;
        for (p, envs) in parts {
            let mine = offset..offset + envs.len() * width;
            offset = mine.end;
            let actions_in = match &host {
                Host::Discrete(all) => Actions::Discrete(&all[mine]),
                Host::Continuous(all) => Actions::Continuous(&all[mine]),
            };
            self.env.send(*p, actions_in, &mut self.out)?;
            self.in_flight += 1;
        }
        self.env_seconds += started.elapsed().as_secs_f64();
        Ok(())
    }

    /// Waits until `at_least` parts (at most those in flight) have answered; their episodes are
    /// in `out.episodes`.
    fn receive(&mut self, at_least: usize) -> Result<Vec<usize>> {
        let started = std::time::Instant::now();
        let mut done = Vec::new();
        let mut episodes = Vec::new();
        // Fixed before the first answer: `in_flight` falls as parts answer, and a bound that fell
        // with it returned half a lockstep step, whose other parts were then sent again.
        let wanted = at_least.min(self.in_flight);
        while done.len() < wanted {
            let answered = self.env.receive(&mut self.out)?;
            anyhow::ensure!(!answered.is_empty(), "the environments answered no step");
            self.in_flight -= answered.len();
            done.extend(answered);
            episodes.append(&mut self.out.episodes);
        }
        episodes.sort_by_key(|e| e.env_index);
        self.out.episodes = episodes;
        self.env_seconds += started.elapsed().as_secs_f64();
        let envs: Vec<Range<usize>> = done.iter().map(|&p| self.parts[p].clone()).collect();
        let rows = Rows::of(&envs, self.info.n_agents, self.env.num_envs(), self.device);
        let n = self.info.n_agents;
        if self.keeps_history {
            let team: Vec<f32> =
                envs.iter().flat_map(|r| team_rewards(&self.out.reward[r.start * n..r.end * n], n)).collect();
            // Rewards enter the history token as symlog(r): the finishing bonus can be hundreds.
            let symlog: Vec<f32> = team.iter().map(|r| r.signum() * r.abs().ln_1p()).collect();
            let rewards = self.per_agent_rows(&symlog).unsqueeze(-1);
            let actions = rows.take(&self.last_actions);
            let action_repr = match self.info.action_space {
                crate::env::ActionSpace::Discrete { n } => actions.one_hot(n as i64).to_kind(Kind::Float),
                crate::env::ActionSpace::Continuous { low, high, .. } => actions.clamp(low as f64, high as f64),
            };
            rows.put(&mut self.previous, Tensor::cat(&[action_repr, rewards], -1));
        }
        let alive: Vec<f32> =
            envs.iter().flat_map(|r| r.clone()).map(|e| if self.out.done(e) { 0.0 } else { 1.0 }).collect();
        let masks = self.per_agent_rows(&alive);
        rows.put(&mut self.masks, masks);
        Ok(done)
    }

    /// One step of the whole batch, every part at once (evaluation).
    fn env_step(&mut self, actions: &Tensor) -> Result<()> {
        let parts: Vec<(usize, Range<usize>)> = self.parts.iter().cloned().enumerate().collect();
        self.send(&parts, actions)?;
        self.receive(parts.len())?;
        Ok(())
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
    /// `[rows]` KL(learned groups' action distribution || the acting one), when the groups
    /// are replaced (`GroupChoice`).
    group_kl: Option<Tensor>,
    log_probs: Tensor,
    group: Option<Tensor>,
    group_index: Option<Tensor>,
    hidden_in: Tensor,
    masks: Tensor,
    window: Tensor,
}

/// Which agent rows (or environment rows, with one agent each) a step concerns: all of them,
/// or those of some parts of the batch.
enum Rows {
    All,
    Some(Tensor),
}

impl Rows {
    /// The rows of the environments in `ranges` (in that order), `agents` rows each, out of
    /// `envs` environments, as an index on `device`.
    fn of(ranges: &[Range<usize>], agents: usize, envs: usize, device: Device) -> Rows {
        let contiguous = ranges.windows(2).all(|w| w[0].end == w[1].start);
        if contiguous && ranges.first().map(|r| r.start) == Some(0) && ranges.last().map(|r| r.end) == Some(envs) {
            return Rows::All;
        }
        let rows: Vec<i64> =
            ranges.iter().flat_map(|r| (r.start * agents..r.end * agents).map(|row| row as i64)).collect();
        Rows::Some(Tensor::from_slice(&rows).to_device(device))
    }

    fn take(&self, t: &Tensor) -> Tensor {
        match self {
            Rows::All => t.shallow_clone(),
            Rows::Some(rows) => t.index_select(0, rows),
        }
    }

    /// Writes `value` into these rows of `target`, out of place: a tensor handed out before
    /// (stored in the rollout) keeps what it held.
    fn put(&self, target: &mut Tensor, value: Tensor) {
        *target = match self {
            Rows::All => value,
            Rows::Some(rows) => target.index_copy(0, rows, &value),
        };
    }
}

/// The team reward of each environment: environments write the shared team reward into every
/// agent's slot, so the mean over agents is that reward.
pub fn team_rewards(per_agent: &[f32], agents: usize) -> Vec<f32> {
    per_agent.chunks_exact(agents).map(team_reward).collect()
}

/// The team reward of one environment from its agents' slots.
fn team_reward(agents: &[f32]) -> f32 {
    agents.iter().sum::<f32>() / agents.len() as f32
}
