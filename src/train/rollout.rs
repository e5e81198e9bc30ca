//! The runner: steps a batch of environments with the policy and records what the trainer
//! needs, `[T, E, N, ...]`. It owns the per-agent recurrent state and history window across
//! rollouts, and evaluates a policy on environments of its own.

use std::ops::Range;

use anyhow::Result;
use tch::{Device, Kind, Tensor};

use crate::algo::{token_width, Acting, Actor, GroupChoice, Groups, Rollout, StepInput};
use crate::env::{
    scene::{Scene, SceneOf},
    Actions, EnvInfo, EpisodeStats, StepBuffers, VecEnv,
};
use crate::nn::{dist::action_noise, value_norm::ValueNorm};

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

    /// Collects `steps` steps with sampled actions.
    pub fn collect(
        &mut self,
        policy: &dyn Actor,
        steps: usize,
        acting: Acting,
        value_norm: Option<&ValueNorm>,
        bootstrap_truncated: bool,
    ) -> Result<(Rollout, Vec<EpisodeStats>)> {
        tch::no_grad(|| self.collect_inner(policy, steps, acting, value_norm, bootstrap_truncated))
    }

    /// Each part of the batch steps on its own: as soon as it has answered, the policy acts on it
    /// (with every other part that has answered by then) and it steps again, until every
    /// environment has taken `steps` steps. Each step is stored at its own place `[t, e]`, so
    /// the rollout is the same whatever order the parts answer in, and, since the actions come
    /// from noise drawn for the whole rollout at the start, so are the actions.
    fn collect_inner(
        &mut self,
        policy: &dyn Actor,
        steps: usize,
        acting: Acting,
        value_norm: Option<&ValueNorm>,
        bootstrap_truncated: bool,
    ) -> Result<(Rollout, Vec<EpisodeStats>)> {
        let envs = self.env.num_envs();
        let n = self.info.n_agents;
        let denorm =
            |v: &[f32]| -> Vec<f32> { v.iter().map(|&x| value_norm.map_or(x, |n| n.denormalize(x))).collect() };
        let mut store = Store::new(steps, envs, n);
        let (mut values_raw, mut rewards, mut dones) =
            (vec![0.0; steps * envs], vec![0.0; steps * envs], vec![false; steps * envs]);
        let mut terminated = vec![false; steps * envs];
        // Where an episode ended: the value to bootstrap from (0 if terminal); else None, filled
        // with the next step's value below.
        let mut at_end: Vec<Option<f32>> = vec![None; steps * envs];
        let mut episodes = Vec::new();
        let env_seconds_before = self.env_seconds;
        // A limit that is part of the task (CN) ends the returns like a terminal state.
        let bootstrap_truncated = bootstrap_truncated && !self.info.limit_ends_task;
        let parts = self.parts.clone();
        let mut t = vec![0usize; parts.len()];
        // Drawn at the first step (not before a stop request can end the collection): the
        // actions' noise, and the noise of the policy's own draws (ROMA's roles, RODE's role
        // choices), so that these too are the same whatever order the parts answer in.
        let mut noise: Option<(Tensor, Option<Tensor>)> = None;
        let aux_width = policy.draw_width();
        let mut ready: Vec<usize> = (0..parts.len()).collect();
        while t.iter().any(|&t| t < steps) {
            if crate::stop::requested().is_some() {
                return Err(crate::stop::Interrupted.into());
            }
            let mut stepping: Vec<(usize, Range<usize>)> =
                ready.iter().filter(|&&p| t[p] < steps).map(|&p| (p, parts[p].clone())).collect();
            stepping.sort_by_key(|(p, _)| *p);
            if !stepping.is_empty() {
                let ranges: Vec<Range<usize>> = stepping.iter().map(|(_, r)| r.clone()).collect();
                let rows = Rows::of(&ranges, n, envs, self.device);
                let env_rows = Rows::of(&ranges, 1, envs, self.device);
                // The networks see every row (see `policy_step`); the rollout keeps the rows
                // that act.
                let (every_obs, every_state) = self.observe();
                let (obs, state) = (rows.take(&every_obs), env_rows.take(&every_state));
                let (action_noise, draws) = noise.get_or_insert_with(|| {
                    let rows = self.rows();
                    let draws = (aux_width > 0)
                        .then(|| Tensor::rand([steps as i64, rows, aux_width], (Kind::Float, self.device)));
                    (self.action_noise(&[steps as i64]), draws)
                });
                // Each row's numbers at its own part's step (a part that has finished reads the
                // last step's: its rows act for nothing).
                let mut env_steps = vec![0i64; envs];
                for (r, &at) in parts.iter().zip(&t) {
                    env_steps[r.clone()].fill(at.min(steps - 1) as i64);
                }
                let row_steps: Vec<i64> = env_steps.iter().flat_map(|&at| std::iter::repeat_n(at, n)).collect();
                let row_steps = Tensor::from_slice(&row_steps).to_device(self.device);
                let every_row = Tensor::arange(self.rows(), (Kind::Int64, self.device));
                let at_row_steps = |noise: &Tensor| noise.index(&[Some(&row_steps), Some(&every_row)]);
                let (dist_noise, draws) = (at_row_steps(action_noise), draws.as_ref().map(at_row_steps));
                let step = self.policy_step(policy, &every_obs, &rows, acting, Some(&dist_noise), draws.as_ref())?;
                let values = Vec::<f32>::try_from(env_rows.take(&policy.value(&every_state)))?;
                let (mut row, mut env_row) = (0i64, 0usize);
                for (p, r) in &stepping {
                    let (at, len) = (t[*p], (r.len() * n) as i64);
                    let start = (r.start * n) as i64;
                    store.put(Field::Obs, at, start, &obs.narrow(0, row, len));
                    store.put(Field::Hidden, at, start, &step.hidden_in.narrow(0, row, len));
                    store.put(Field::Masks, at, start, &step.masks.narrow(0, row, len));
                    store.put(Field::Actions, at, start, &step.actions.narrow(0, row, len));
                    store.put(Field::LogProbs, at, start, &step.log_probs.narrow(0, row, len));
                    store.put(Field::State, at, r.start as i64, &state.narrow(0, env_row as i64, r.len() as i64));
                    if self.keeps_history {
                        store.put(Field::Tokens, at, start, &step.window.narrow(0, row, len));
                    }
                    if let Some(g) = &step.group {
                        store.put(Field::Group, at, start, &g.narrow(0, row, len));
                    }
                    if let Some(i) = &step.group_index {
                        store.put(Field::GroupIndex, at, start, &i.narrow(0, row, len));
                    }
                    for (k, e) in r.clone().enumerate() {
                        values_raw[at * envs + e] = values[env_row + k];
                    }
                    row += len;
                    env_row += r.len();
                }
                self.send(&stepping, &step.actions)?;
            }
            ready = self.receive(self.batch_parts)?;
            let truncated = ready.iter().any(|&p| parts[p].clone().any(|e| self.out.truncated[e]));
            let final_values = if bootstrap_truncated && truncated {
                let finals = Tensor::from_slice(&self.out.final_state).view([envs as i64, -1]).to_device(self.device);
                Some(denorm(&Vec::<f32>::try_from(policy.value(&finals))?))
            } else {
                None
            };
            for &p in &ready {
                let at = t[p];
                for e in parts[p].clone() {
                    let k = at * envs + e;
                    rewards[k] = team_reward(&self.out.reward[e * n..(e + 1) * n]);
                    dones[k] = self.out.done(e);
                    terminated[k] = self.out.terminated[e] || (self.out.truncated[e] && self.info.limit_ends_task);
                    at_end[k] = match (self.out.terminated[e], self.out.truncated[e], &final_values) {
                        (true, _, _) => Some(0.0),
                        (false, true, Some(v)) => Some(v[e]),
                        (false, true, None) => Some(0.0),
                        (false, false, _) => None,
                    };
                }
                t[p] += 1;
            }
            episodes.extend(self.out.episodes.iter().copied());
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
        // The VQ variants keep their history windows and their groups.
        let vq = self.keeps_history;
        Ok((
            Rollout {
                steps,
                envs,
                agents: n,
                obs: store.take(Field::Obs),
                state: store.take(Field::State),
                tokens: vq.then(|| store.take(Field::Tokens)),
                group: vq.then(|| store.take(Field::Group)),
                group_index: (vq || policy.chooses_roles()).then(|| store.take(Field::GroupIndex)),
                hidden: store.take(Field::Hidden),
                masks: store.take(Field::Masks),
                actions: store.take(Field::Actions),
                log_probs: store.take(Field::LogProbs),
                values_raw,
                values,
                rewards,
                next_values,
                dones,
                terminated,
                gcp_weight: acting.gcp_weight,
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

/// What the rollout keeps of each step, `[T, rows, ...]`.
#[derive(Clone, Copy)]
enum Field {
    Obs,
    State,
    Tokens,
    Group,
    GroupIndex,
    Hidden,
    Masks,
    Actions,
    LogProbs,
}

const FIELDS: usize = 9;

/// The rollout's tensors, each allocated at its first piece and filled in place by step and row.
struct Store {
    steps: i64,
    /// Rows of the agent fields (`B`) and of the state (`E`).
    agent_rows: i64,
    env_rows: i64,
    tensors: [Option<Tensor>; FIELDS],
}

impl Store {
    fn new(steps: usize, envs: usize, agents: usize) -> Store {
        let (steps, env_rows) = (steps as i64, envs as i64);
        Store { steps, agent_rows: env_rows * agents as i64, env_rows, tensors: Default::default() }
    }

    /// Writes `piece` (`[rows, ...]`) at step `t` from row `start`.
    fn put(&mut self, field: Field, t: usize, start: i64, piece: &Tensor) {
        let rows = match field {
            Field::State => self.env_rows,
            _ => self.agent_rows,
        };
        let target = self.tensors[field as usize].get_or_insert_with(|| {
            let shape = [&[self.steps, rows], &piece.size()[1..]].concat();
            Tensor::zeros(shape, (piece.kind(), piece.device()))
        });
        target.get(t as i64).narrow(0, start, piece.size()[0]).copy_(piece);
    }

    fn take(&mut self, field: Field) -> Tensor {
        self.tensors[field as usize].take().expect("every step stored every field it has")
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::algo::ppo::policy::Policy;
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
        let (rollout, _) = runner.collect(&policy, 10, Acting::default(), None, bootstrap_truncated).unwrap();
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
        let (rollout, episodes) = runner.collect(&policy, 50, Acting::default(), None, true).unwrap();
        let unsolved: Vec<_> = episodes.iter().filter(|e| !e.success).collect();
        assert!(!unsolved.is_empty(), "some episode reaches the limit");
        for (k, (&next, &done)) in rollout.next_values.iter().zip(&rollout.dones).enumerate() {
            let want = if done { 0.0 } else { 2.0 };
            assert_eq!(next, want, "next value at step {} of env {}", k / 2, k % 2);
        }
    }

    /// CN environments in parts that answer latest-sent-part first, one part at a time: the
    /// first part waits until the others have taken every step of the rollout.
    struct Starving {
        parts: Vec<crate::env::cn::CnVecEnv>,
        buffers: Vec<StepBuffers>,
        pending: Vec<Option<Vec<i64>>>,
        starts: Vec<usize>,
        info: EnvInfo,
        envs: usize,
    }

    impl Starving {
        fn new(sizes: &[usize]) -> Starving {
            let scenario = crate::scenario::Scenario::load("dcn-2").unwrap();
            let crate::scenario::EnvConfig::Cn(cn) = scenario.env else { unreachable!("dcn-2 is CN") };
            let mut starts = vec![0];
            for size in sizes {
                starts.push(starts.last().unwrap() + size);
            }
            let parts: Vec<_> = sizes
                .iter()
                .zip(&starts)
                .map(|(&size, &start)| {
                    crate::env::cn::CnVecEnv::with_first_index(
                        cn.clone(),
                        size,
                        3,
                        start as u64,
                        crate::seeding::Stream::Env,
                    )
                    .unwrap()
                })
                .collect();
            let info = parts[0].info().clone();
            let buffers = sizes.iter().map(|&size| StepBuffers::new(&info, size)).collect();
            Starving { pending: vec![None; sizes.len()], buffers, parts, envs: starts.pop().unwrap(), starts, info }
        }

        /// Copies part `p`'s buffers into its rows of `out`.
        fn write(&self, p: usize, out: &mut StepBuffers) {
            let (b, e0) = (&self.buffers[p], self.starts[p]);
            let (n, o, s) = (self.info.n_agents, self.info.obs_dim, self.info.state_dim);
            let rows = b.num_envs;
            out.obs[e0 * n * o..(e0 + rows) * n * o].copy_from_slice(&b.obs);
            out.state[e0 * s..(e0 + rows) * s].copy_from_slice(&b.state);
            out.final_state[e0 * s..(e0 + rows) * s].copy_from_slice(&b.final_state);
            out.reward[e0 * n..(e0 + rows) * n].copy_from_slice(&b.reward);
            out.terminated[e0..e0 + rows].copy_from_slice(&b.terminated);
            out.truncated[e0..e0 + rows].copy_from_slice(&b.truncated);
            out.episodes.extend(b.episodes.iter().map(|ep| EpisodeStats { env_index: ep.env_index + e0, ..*ep }));
        }
    }

    impl VecEnv for Starving {
        fn info(&self) -> &EnvInfo {
            &self.info
        }
        fn num_envs(&self) -> usize {
            self.envs
        }
        fn reset(&mut self, out: &mut StepBuffers) -> Result<()> {
            out.episodes.clear();
            for p in 0..self.parts.len() {
                self.parts[p].reset(&mut self.buffers[p])?;
                self.write(p, out);
            }
            Ok(())
        }
        fn step(&mut self, _: Actions<'_>, _: &mut StepBuffers) -> Result<()> {
            unreachable!("the runner steps parts")
        }
        fn parts(&self) -> Vec<Range<usize>> {
            self.starts.iter().zip(&self.parts).map(|(&s, p)| s..s + p.num_envs()).collect()
        }
        fn send(&mut self, part: usize, actions: Actions<'_>, _: &mut StepBuffers) -> Result<()> {
            let Actions::Discrete(actions) = actions else { unreachable!("dcn is discrete") };
            assert!(self.pending[part].is_none(), "part {part} was sent twice");
            self.pending[part] = Some(actions.to_vec());
            Ok(())
        }
        fn receive(&mut self, out: &mut StepBuffers) -> Result<Vec<usize>> {
            out.episodes.clear();
            let p = (0..self.parts.len()).rev().find(|&p| self.pending[p].is_some()).expect("a part was sent");
            let actions = self.pending[p].take().unwrap();
            self.parts[p].step(Actions::Discrete(&actions), &mut self.buffers[p])?;
            self.write(p, out);
            Ok(vec![p])
        }
    }

    /// `envs` dcn-2 environments stepped together, seeded as [`Starving`]'s parts are.
    fn lockstep_dcn2(envs: usize) -> crate::env::cn::CnVecEnv {
        let scenario = crate::scenario::Scenario::load("dcn-2").unwrap();
        let crate::scenario::EnvConfig::Cn(cn) = scenario.env else { unreachable!("dcn-2 is CN") };
        crate::env::cn::CnVecEnv::with_first_index(cn, envs, 3, 0, crate::seeding::Stream::Env).unwrap()
    }

    #[test]
    fn an_evaluation_on_parts_that_answer_one_at_a_time_is_the_lockstep_one() {
        // Each evaluation step must take every part's answer before the next: a part sent again
        // before its answer was taken (what half-received steps did) panics in `Starving`.
        for variant in [Variant::Mappo, Variant::Cos] {
            let config = {
                let mut c = TrainConfig { variant, ..Default::default() };
                c.vq.context_length = 2;
                c
            };
            let vs = VarStore::new(tch::Device::Cpu);
            let lockstep = lockstep_dcn2(5);
            tch::manual_seed(5);
            let policy = Policy::new(&vs.root(), lockstep.info(), &config);
            let mut a = Runner::new(lockstep, &policy, 2).unwrap();
            let mut b = Runner::new(Starving::new(&[2, 1, 2]), &policy, 2).unwrap();
            for greedy in [true, false] {
                let acting = Acting { gcp_weight: 1.0, ..Acting::default() };
                tch::manual_seed(7);
                let ours = a.evaluate(&policy, 10, acting, greedy, None).unwrap();
                tch::manual_seed(7);
                let theirs = b.evaluate(&policy, 10, acting, greedy, None).unwrap();
                assert_eq!(ours.len(), 10);
                assert_eq!(ours, theirs, "{} (greedy: {greedy}): the same episodes", variant.name());
                a.reset().unwrap();
                b.reset().unwrap();
            }
        }
    }

    #[test]
    fn parts_that_answer_in_any_order_make_the_lockstep_rollout_to_the_bit() {
        // ROMA and RODE draw roles while acting: from the rollout's noise too.
        for variant in [Variant::Mappo, Variant::Cos, Variant::Roma, Variant::Rode] {
            let lockstep = lockstep_dcn2(5);
            let config = {
                let mut c = TrainConfig { variant, ..Default::default() };
                c.vq.context_length = 2;
                c.rode.role_interval = 2;
                c
            };
            let vs = VarStore::new(tch::Device::Cpu);
            tch::manual_seed(5);
            let family: Box<dyn crate::algo::Family> = if variant == Variant::Rode {
                let family = crate::algo::q::QFamily::new(&vs, lockstep.info(), &config).unwrap();
                let rode = family.actor.agent.rode().unwrap();
                // Until the clustering every action (and every role) has the same value: exact
                // ties that rounding breaks, and differently for batches of different sizes. The
                // order of the parts may only change what the draws do, so the draws must decide.
                rode.cluster(&Tensor::randn(rode.action_repr.size(), (Kind::Float, tch::Device::Cpu)));
                Box::new(family)
            } else {
                crate::algo::new_family(&vs, lockstep.info(), &config).unwrap()
            };
            let policy = family.actor();
            let mut rollouts = Vec::new();
            let mut a = Runner::new(lockstep, policy, 2).unwrap();
            let mut b = Runner::new(Starving::new(&[2, 1, 2]), policy, 2).unwrap();
            for _ in 0..2 {
                tch::manual_seed(11);
                let acting = Acting { gcp_weight: 1.0, epsilon: 0.5, ..Acting::default() };
                let (r, ep_a) = a.collect(policy, 30, acting, None, true).unwrap();
                tch::manual_seed(11);
                let (s, ep_b) = b.collect(policy, 30, acting, None, true).unwrap();
                let (mut ep_a, mut ep_b) = (ep_a, ep_b);
                ep_a.sort_by_key(|e| (e.env_index, e.length));
                ep_b.sort_by_key(|e| (e.env_index, e.length));
                assert_eq!(ep_a, ep_b, "{}: the same episodes", variant.name());
                rollouts.push((r, s));
            }
            for (r, s) in &rollouts {
                let name = variant.name();
                // To the bit: the networks see the whole batch whichever parts act.
                assert_eq!(r.actions, s.actions, "{name}: actions");
                assert_eq!(r.obs, s.obs, "{name}: observations");
                assert_eq!(r.state, s.state, "{name}: states");
                assert_eq!(r.hidden, s.hidden, "{name}: recurrent states");
                assert_eq!(r.log_probs, s.log_probs, "{name}: log-probs");
                assert_eq!(r.masks, s.masks, "{name}: masks");
                assert_eq!(r.rewards, s.rewards, "{name}: rewards");
                assert_eq!(r.dones, s.dones, "{name}: dones");
                assert_eq!((&r.values, &r.next_values), (&s.values, &s.next_values), "{name}: values");
                assert_eq!(r.group_index, s.group_index, "{name}: groups or roles");
                assert_eq!(r.tokens, s.tokens, "{name}: history tokens");
                assert_eq!(r.group, s.group, "{name}: e^j");
            }
            assert!(rollouts[0].0.dones.iter().any(|&d| d), "some episode ends within the rollouts");
        }
    }
}
