//! Cooperative navigation (the paper's CN): n landmarks, 2n agents, and a team that is paid for
//! landmarks held by exactly two agents. Native and batched; allocation-free per step with the
//! observations in index order.

pub mod rules;

use anyhow::{bail, ensure, Result};
use rand::RngExt;
use serde::{Deserialize, Serialize};

use super::{check_action_shape, check_buffers, ActionSpace, Actions, EnvInfo, EpisodeStats, StepBuffers, VecEnv};
use crate::seeding::{self, Stream};

/// Discrete (d-CN: up, down, left, right, stop) or continuous (c-CN: a 2-D force) actions.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CnActions {
    Discrete,
    Continuous,
}

/// What happens once every landmark is double (see `docs/method.md`, "The incentive to finish").
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OnSolved {
    /// The episode ends and its last reward also pays the all-double reward once for every step
    /// left up to the limit, so that finishing earlier is always worth more.
    #[default]
    Bonus,
    /// The episode ends, nothing more is paid (the paper's literal rule).
    End,
    /// The episode runs to its limit regardless.
    Continue,
}

/// The order of the landmarks and of the other agents in an observation.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ObsOrder {
    /// By index, the same for every agent (the particle world's layout).
    #[default]
    Index,
    /// Nearest first, for each agent.
    Nearest,
}

/// A CN scenario, as its `[env]` table in `scenarios/*.toml` states it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CnConfig {
    /// Number of landmarks n; the scenario has 2n agents.
    pub landmarks: usize,
    pub actions: CnActions,
    /// Episode limit in steps.
    #[serde(default = "default_max_steps")]
    pub max_steps: usize,
    #[serde(default)]
    pub on_solved: OnSolved,
    /// Append the normalised steps left, `(max_steps - t) / max_steps`, to every observation.
    /// (The critic's state always ends with it: the limit is part of the task.)
    #[serde(default)]
    pub obs_time: bool,
    /// Append a one-hot agent index to every observation (parameter-shared agents can then
    /// tell themselves apart).
    #[serde(default)]
    pub obs_agent_id: bool,
    /// The order of the landmarks and the other agents in each observation.
    #[serde(default)]
    pub obs_order: ObsOrder,
    /// Append every landmark's occupancy (a one-hot of empty / single / double / crowded) to
    /// every observation, in the observation's order of the landmarks. Like `obs_rank`, a
    /// re-encoding of positions the agent observes (every landmark's and every agent's), which
    /// give it only through a distance threshold per pair of agent and landmark.
    #[serde(default)]
    pub obs_occupancy: bool,
    /// Append, for every landmark in the observation's order, how many other agents are nearer
    /// to it than this agent (a one-hot of 0, 1, 2, 3 or more). A re-encoding of positions the
    /// agent already observes, as nearest-first is: "I am the third at my landmark" becomes one
    /// input instead of a comparison of distances between other agents' displacements.
    #[serde(default)]
    pub obs_rank: bool,
    /// Put every landmark's occupancy, in index order, into the critic's state before the time
    /// left. The actors' task is unchanged: only the centralised critic sees it.
    #[serde(default)]
    pub state_occupancy: bool,
}

fn default_max_steps() -> usize {
    25
}

impl CnConfig {
    pub fn n_agents(&self) -> usize {
        2 * self.landmarks
    }

    /// Checks every value; errors name the field.
    pub fn validate(&self) -> Result<()> {
        ensure!((1..=64).contains(&self.landmarks), "env.landmarks = {}: must be between 1 and 64", self.landmarks);
        ensure!(
            (1..=100_000).contains(&self.max_steps),
            "env.max_steps = {}: must be between 1 and 100000",
            self.max_steps
        );
        Ok(())
    }

    /// A scenario with the defaults for everything but its shape and rules.
    pub fn new(landmarks: usize, actions: CnActions, on_solved: OnSolved) -> CnConfig {
        CnConfig {
            landmarks,
            actions,
            max_steps: default_max_steps(),
            on_solved,
            obs_time: false,
            obs_agent_id: false,
            obs_order: ObsOrder::Index,
            obs_occupancy: false,
            obs_rank: false,
            state_occupancy: false,
        }
    }

    /// Entries appended to the geometric observation (`rules::obs_dim`): the agent one-hot, the
    /// landmarks' occupancy, the agent's rank at each landmark, then the time left.
    fn obs_extras(&self) -> usize {
        (if self.obs_agent_id { self.n_agents() } else { 0 })
            + self.per_landmark_width(self.obs_occupancy)
            + self.per_landmark_width(self.obs_rank)
            + usize::from(self.obs_time)
    }

    /// Entries of one per-landmark count one-hot where `on`.
    fn per_landmark_width(&self, on: bool) -> usize {
        if on {
            self.landmarks * rules::COUNT_CLASSES
        } else {
            0
        }
    }

    pub fn info(&self) -> EnvInfo {
        let n = self.n_agents();
        let obs_dim = rules::obs_dim(self.landmarks, n) + self.obs_extras();
        EnvInfo {
            n_agents: n,
            obs_dim,
            // The observations, optionally the landmarks' occupancy, then the normalised time left.
            state_dim: n * obs_dim + self.per_landmark_width(self.state_occupancy) + 1,
            action_space: match self.actions {
                CnActions::Discrete => ActionSpace::Discrete { n: rules::DISCRETE_MOVES.len() },
                CnActions::Continuous => {
                    ActionSpace::Continuous { dim: 2, low: -rules::MAX_FORCE, high: rules::MAX_FORCE }
                }
            },
            episode_limit: self.max_steps,
            limit_ends_task: true,
        }
    }
}

/// A batch of CN environments. Environment `e` draws from the random stream of index
/// `first_index + e`, so it behaves the same in any batch that gives it the same index.
pub struct CnVecEnv {
    config: CnConfig,
    info: EnvInfo,
    num_envs: usize,
    /// `[E, N, 2]`
    pos: Vec<f32>,
    /// `[E, N, 2]`
    vel: Vec<f32>,
    /// `[E, L, 2]`
    landmarks: Vec<f32>,
    /// Steps taken in the current episode.
    t: Vec<usize>,
    /// First step of the current episode at which every landmark was double.
    solved_at: Vec<Option<usize>>,
    episode_return: Vec<f64>,
    rngs: Vec<seeding::Rng>,
    /// Per-landmark occupant counts of the environment being stepped.
    counts: Vec<u8>,
}

impl CnVecEnv {
    pub fn new(config: CnConfig, num_envs: usize, seed: u64) -> Result<Self> {
        Self::with_first_index(config, num_envs, seed, 0, Stream::Env)
    }

    /// A batch whose environment `e` has the stream index `first_index + e` of `purpose`.
    pub fn with_first_index(
        config: CnConfig,
        num_envs: usize,
        seed: u64,
        first_index: u64,
        purpose: Stream,
    ) -> Result<Self> {
        config.validate()?;
        ensure!(num_envs > 0, "a batch needs at least one environment");
        let info = config.info();
        let (n, l) = (info.n_agents, config.landmarks);
        Ok(CnVecEnv {
            info,
            num_envs,
            pos: vec![0.0; num_envs * n * 2],
            vel: vec![0.0; num_envs * n * 2],
            landmarks: vec![0.0; num_envs * l * 2],
            t: vec![0; num_envs],
            solved_at: vec![None; num_envs],
            episode_return: vec![0.0; num_envs],
            rngs: (0..num_envs as u64).map(|e| seeding::rng(seed, purpose, first_index + e)).collect(),
            counts: vec![0; l],
            config,
        })
    }

    pub fn config(&self) -> &CnConfig {
        &self.config
    }

    /// Agent positions of environment `e`, `[N, 2]`.
    pub fn agent_positions(&self, e: usize) -> &[f32] {
        let n2 = self.info.n_agents * 2;
        &self.pos[e * n2..(e + 1) * n2]
    }

    /// Landmark positions of environment `e`, `[L, 2]`.
    pub fn landmark_positions(&self, e: usize) -> &[f32] {
        let l2 = self.config.landmarks * 2;
        &self.landmarks[e * l2..(e + 1) * l2]
    }

    /// Places the agents and landmarks of environment `e` by hand (tests, replays, pictures).
    /// Call [`CnVecEnv::observe`] afterwards to refresh the observations.
    pub fn set_state(&mut self, e: usize, agents: &[f32], velocities: &[f32], landmarks: &[f32]) -> Result<()> {
        let (n2, l2) = (self.info.n_agents * 2, self.config.landmarks * 2);
        ensure!(e < self.num_envs, "environment {e} does not exist in a batch of {}", self.num_envs);
        ensure!(agents.len() == n2 && velocities.len() == n2, "expected {n2} agent coordinates");
        ensure!(landmarks.len() == l2, "expected {l2} landmark coordinates");
        self.pos[e * n2..(e + 1) * n2].copy_from_slice(agents);
        self.vel[e * n2..(e + 1) * n2].copy_from_slice(velocities);
        self.landmarks[e * l2..(e + 1) * l2].copy_from_slice(landmarks);
        Ok(())
    }

    /// Writes the observations and states of every environment into `out`.
    pub fn observe(&self, out: &mut StepBuffers) -> Result<()> {
        check_buffers(&self.info, self.num_envs, out)?;
        for e in 0..self.num_envs {
            self.write_obs_and_state(e, &mut out.obs, &mut out.state);
        }
        Ok(())
    }

    fn reset_env(&mut self, e: usize) {
        let (n2, l2) = (self.info.n_agents * 2, self.config.landmarks * 2);
        let rng = &mut self.rngs[e];
        let h = rules::SPAWN_HALF_WIDTH;
        for p in &mut self.pos[e * n2..(e + 1) * n2] {
            *p = rng.random_range(-h..h);
        }
        for p in &mut self.landmarks[e * l2..(e + 1) * l2] {
            *p = rng.random_range(-h..h);
        }
        self.vel[e * n2..(e + 1) * n2].fill(0.0);
        self.t[e] = 0;
        self.solved_at[e] = None;
        self.episode_return[e] = 0.0;
    }

    /// The normalised steps left in env `e`'s episode: 1 at its start, 0 at the limit.
    pub fn time_left(&self, e: usize) -> f32 {
        let limit = self.config.max_steps;
        (limit - self.t[e].min(limit)) as f32 / limit as f32
    }

    /// Writes env `e`'s observations into `obs`, and into `state` their concatenation followed
    /// by the time left.
    fn write_obs_and_state(&self, e: usize, obs: &mut [f32], state: &mut [f32]) {
        let (n, d, s) = (self.info.n_agents, self.info.obs_dim, self.info.state_dim);
        let pos = self.agent_positions(e);
        let vel = &self.vel[e * n * 2..(e + 1) * n * 2];
        let landmarks = self.landmark_positions(e);
        let geometric = rules::obs_dim(self.config.landmarks, n);
        let time_left = self.time_left(e);
        // Only computed where asked for: the plain observation stays allocation-free.
        let (mut counts, mut ranks, mut index_order) = (Vec::new(), Vec::new(), Vec::new());
        let (occupancy, rank) = (
            self.config.per_landmark_width(self.config.obs_occupancy),
            self.config.per_landmark_width(self.config.obs_rank),
        );
        if occupancy + rank > 0 || self.config.state_occupancy {
            counts.resize(self.config.landmarks, 0u8);
            ranks.resize(self.config.landmarks, 0u8);
            rules::count_occupants(pos, landmarks, &mut counts);
            index_order.extend(0..self.config.landmarks);
        }
        let env_obs = &mut obs[e * n * d..(e + 1) * n * d];
        for (i, agent_obs) in env_obs.chunks_exact_mut(d).enumerate() {
            let (geo, extras) = agent_obs.split_at_mut(geometric);
            // The nearest-first order of the landmarks, which the per-landmark extras follow too.
            let nearest = match self.config.obs_order {
                ObsOrder::Index => {
                    rules::write_observation(i, pos, vel, landmarks, geo);
                    None
                }
                ObsOrder::Nearest => Some(rules::write_observation_nearest_first(i, pos, vel, landmarks, geo)),
            };
            let id = if self.config.obs_agent_id { n } else { 0 };
            for (k, x) in extras[..id].iter_mut().enumerate() {
                *x = f32::from(u8::from(k == i));
            }
            if occupancy + rank > 0 {
                // The landmarks in the order the geometric part lists them.
                let order = nearest.as_deref().unwrap_or(&index_order);
                if self.config.obs_occupancy {
                    rules::write_count_one_hots(&counts, order, &mut extras[id..id + occupancy]);
                }
                if self.config.obs_rank {
                    rules::agents_nearer(i, pos, landmarks, &mut ranks);
                    rules::write_count_one_hots(&ranks, order, &mut extras[id + occupancy..id + occupancy + rank]);
                }
            }
            if self.config.obs_time {
                extras[id + occupancy + rank] = time_left;
            }
        }
        // The critic's state: the agents' observations, optionally the landmarks' occupancy,
        // then the time left (the value of a state depends on it: the limit ends the task).
        let env_state = &mut state[e * s..(e + 1) * s];
        env_state[..n * d].copy_from_slice(env_obs);
        if self.config.state_occupancy {
            rules::write_count_one_hots(&counts, &index_order, &mut env_state[n * d..s - 1]);
        }
        env_state[s - 1] = time_left;
    }

    fn validate_actions(&self, actions: Actions<'_>) -> Result<()> {
        check_action_shape(&self.info, self.num_envs, actions)?;
        let n = self.info.n_agents;
        match actions {
            Actions::Discrete(a) => {
                if let Some(k) = a.iter().position(|&x| !(0..rules::DISCRETE_MOVES.len() as i64).contains(&x)) {
                    bail!(
                        "discrete action {} of agent {} in env {} is out of range: valid actions are 0..{} (up, down, left, right, stop)",
                        a[k],
                        k % n,
                        k / n,
                        rules::DISCRETE_MOVES.len()
                    );
                }
            }
            Actions::Continuous(a) => {
                if let Some(k) = a.iter().position(|x| !x.is_finite()) {
                    bail!(
                        "continuous action of agent {} in env {} is {}: forces must be finite",
                        (k / 2) % n,
                        k / (2 * n),
                        a[k]
                    );
                }
            }
        }
        Ok(())
    }

    /// The unit force of agent `i` of env `e` under `actions` (already validated).
    #[inline]
    fn force(&self, actions: Actions<'_>, e: usize, i: usize) -> [f32; 2] {
        let k = e * self.info.n_agents + i;
        match actions {
            Actions::Discrete(a) => rules::DISCRETE_MOVES[a[k] as usize],
            Actions::Continuous(a) => {
                let m = rules::MAX_FORCE;
                [a[2 * k].clamp(-m, m), a[2 * k + 1].clamp(-m, m)]
            }
        }
    }

    fn step_env(&mut self, e: usize, actions: Actions<'_>, out: &mut StepBuffers) {
        let n = self.info.n_agents;
        let (l, limit) = (self.config.landmarks, self.config.max_steps);
        for i in 0..n {
            let u = self.force(actions, e, i);
            let k = (e * n + i) * 2;
            let (pos, vel) = (&mut self.pos[k..k + 2], &mut self.vel[k..k + 2]);
            rules::integrate(pos, vel, u);
        }
        self.t[e] += 1;
        let t = self.t[e];

        let mut counts = std::mem::take(&mut self.counts);
        rules::count_occupants(self.agent_positions(e), self.landmark_positions(e), &mut counts);
        let (single, double) = rules::single_double(&counts);
        self.counts = counts;

        let all_double = double == l;
        if all_double && self.solved_at[e].is_none() {
            self.solved_at[e] = Some(t);
        }
        let mut reward = rules::team_reward(single, double);
        let terminated = all_double && self.config.on_solved != OnSolved::Continue;
        if terminated && self.config.on_solved == OnSolved::Bonus {
            reward += (limit - t) as f32 * rules::team_reward(0, l);
        }
        let truncated = !terminated && t >= limit;
        self.episode_return[e] += reward as f64;
        out.reward[e * n..(e + 1) * n].fill(reward);
        out.terminated[e] = terminated;
        out.truncated[e] = truncated;

        if terminated || truncated {
            // The final state goes to `final_state`; `obs` and `state` get the next episode's.
            self.write_obs_and_state(e, &mut out.obs, &mut out.final_state);
            out.episodes.push(EpisodeStats {
                env_index: e,
                episode_return: self.episode_return[e],
                length: t,
                end_step: self.solved_at[e].unwrap_or(limit),
                success: self.solved_at[e].is_some(),
                score: None,
            });
            self.reset_env(e);
        }
        self.write_obs_and_state(e, &mut out.obs, &mut out.state);
    }
}

impl VecEnv for CnVecEnv {
    fn info(&self) -> &EnvInfo {
        &self.info
    }

    fn num_envs(&self) -> usize {
        self.num_envs
    }

    fn reset(&mut self, out: &mut StepBuffers) -> Result<()> {
        check_buffers(&self.info, self.num_envs, out)?;
        for e in 0..self.num_envs {
            self.reset_env(e);
        }
        out.reward.fill(0.0);
        out.terminated.fill(false);
        out.truncated.fill(false);
        out.episodes.clear();
        self.observe(out)
    }

    fn step(&mut self, actions: Actions<'_>, out: &mut StepBuffers) -> Result<()> {
        check_buffers(&self.info, self.num_envs, out)?;
        self.validate_actions(actions)?;
        out.episodes.clear();
        for e in 0..self.num_envs {
            self.step_env(e, actions, out);
        }
        Ok(())
    }
}
