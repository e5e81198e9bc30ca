//! The batched environment interface that CN and GRF both implement.
//!
//! One [`VecEnv`] holds E environments of N agents each and steps them together. Data flows in
//! flat, caller-owned, struct-of-arrays `f32` buffers ([`StepBuffers`]) laid out so that each
//! becomes a tensor with a single copy (`Tensor::from_slice(..).view([E, N, obs_dim])`).
//! Finished environments reset themselves inside `step`; what ended is reported per episode.

pub mod cn;
pub mod grf;
pub mod scene;

use std::ops::Range;

use anyhow::{bail, Result};
use serde::{Deserialize, Serialize};

/// What an agent's action is: one index out of `n`, or a real vector of `dim` components.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum ActionSpace {
    Discrete {
        n: usize,
    },
    /// Components outside `[low, high]` are clipped by the environment.
    Continuous {
        dim: usize,
        low: f32,
        high: f32,
    },
}

impl ActionSpace {
    /// How many numbers one agent's action takes in an action buffer.
    pub fn width(&self) -> usize {
        match *self {
            ActionSpace::Discrete { .. } => 1,
            ActionSpace::Continuous { dim, .. } => dim,
        }
    }
}

/// The single source of shapes: everything a learner needs to size its networks and buffers.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EnvInfo {
    pub n_agents: usize,
    /// Length of one agent's observation.
    pub obs_dim: usize,
    /// Length of the global state the centralised critic sees (one per environment).
    pub state_dim: usize,
    pub action_space: ActionSpace,
    /// The most steps an episode can last.
    pub episode_limit: usize,
    /// Whether reaching `episode_limit` ends the task itself (CN: the time left is part of the
    /// state and of the reward), so that no return is bootstrapped past it; otherwise the limit
    /// cuts an episode that could go on (GRF), and a truncation may be bootstrapped.
    #[serde(default)]
    pub limit_ends_task: bool,
}

/// Actions for every agent of every environment, `[E, N]` indices or `[E, N, dim]` components.
#[derive(Clone, Copy, Debug)]
pub enum Actions<'a> {
    Discrete(&'a [i64]),
    Continuous(&'a [f32]),
}

/// Goals in a finished football episode.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct Score {
    pub goals_for: u32,
    pub goals_against: u32,
}

/// What one finished episode amounted to.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct EpisodeStats {
    /// Index of the environment within its batch.
    pub env_index: usize,
    /// Sum of the team reward over the episode (the shared reward, counted once, not per agent).
    pub episode_return: f64,
    /// Steps the episode lasted.
    pub length: usize,
    /// CN: the first step at which the task was solved, or the episode limit when it never was.
    /// GRF: the episode's length.
    pub end_step: usize,
    /// CN: solved (every landmark double). GRF: won (the episode ended with a goal for us).
    pub success: bool,
    /// GRF only.
    pub score: Option<Score>,
}

/// Output buffers for a batch of E environments, reused across steps.
///
/// After `reset` or `step`, `obs` and `state` describe the *current* state of each environment,
/// which for an environment that has just finished is the first state of its next episode.
#[derive(Clone, Debug, PartialEq)]
pub struct StepBuffers {
    pub num_envs: usize,
    /// `[E, N, obs_dim]`
    pub obs: Vec<f32>,
    /// `[E, state_dim]`
    pub state: Vec<f32>,
    /// `[E, N]`: the reward of the step just taken, per agent.
    pub reward: Vec<f32>,
    /// `[E]`: the episode reached a terminal state at this step (no bootstrapping past it).
    pub terminated: Vec<bool>,
    /// `[E]`: the episode was cut at its limit at this step (bootstrap from `final_state`).
    pub truncated: Vec<bool>,
    /// `[E, state_dim]`: the state in which an episode ended; valid only where `terminated` or
    /// `truncated` is set at this step.
    pub final_state: Vec<f32>,
    /// The episodes that ended at this step.
    pub episodes: Vec<EpisodeStats>,
}

impl StepBuffers {
    pub fn new(info: &EnvInfo, num_envs: usize) -> Self {
        StepBuffers {
            num_envs,
            obs: vec![0.0; num_envs * info.n_agents * info.obs_dim],
            state: vec![0.0; num_envs * info.state_dim],
            reward: vec![0.0; num_envs * info.n_agents],
            terminated: vec![false; num_envs],
            truncated: vec![false; num_envs],
            final_state: vec![0.0; num_envs * info.state_dim],
            episodes: Vec::new(),
        }
    }

    /// Whether environment `e` finished an episode at the last step.
    pub fn done(&self, e: usize) -> bool {
        self.terminated[e] || self.truncated[e]
    }
}

/// Environments that run in worker processes: how often one was lost and what that cost.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Health {
    pub restarts: u64,
    /// Episodes that were under way in a lost worker and were dropped (never reported).
    pub dropped_episodes: u64,
}

/// E environments of N agents stepped together, with automatic reset.
pub trait VecEnv: Send {
    fn info(&self) -> &EnvInfo;
    fn num_envs(&self) -> usize;
    /// Starts a new episode in every environment and writes the first observations.
    fn reset(&mut self, out: &mut StepBuffers) -> Result<()>;
    /// Applies one action per agent in every environment. An invalid action is an error and
    /// changes nothing.
    fn step(&mut self, actions: Actions<'_>, out: &mut StepBuffers) -> Result<()>;
    /// Worker restarts so far (environments that run in-process never lose any).
    fn health(&self) -> Health {
        Health::default()
    }
    /// The parts of the batch that can step on their own (one per worker process), as ranges of
    /// environments; by default the whole batch is one part.
    fn parts(&self) -> Vec<Range<usize>> {
        std::iter::once(0..self.num_envs()).collect()
    }
    /// Starts a step of part `part`: `actions` holds its environments' only. What it produces is
    /// written by [`receive`](Self::receive), which must have returned the part's last step
    /// before it is sent again. By default (one part) the batch steps at once.
    fn send(&mut self, part: usize, actions: Actions<'_>, out: &mut StepBuffers) -> Result<()> {
        if part != 0 {
            bail!("no part {part}: this batch steps as one");
        }
        self.step(actions, out)
    }
    /// Waits until at least one sent part has finished its step; writes the rows of the parts
    /// that have into `out` (`episodes`: the episodes that ended in them) and returns those
    /// parts. Only after [`send`](Self::send); by default the one part sent is done.
    fn receive(&mut self, _out: &mut StepBuffers) -> Result<Vec<usize>> {
        Ok(vec![0])
    }
}

/// Checks that an action buffer has the shape `info` and `num_envs` call for.
pub fn check_action_shape(info: &EnvInfo, num_envs: usize, actions: Actions<'_>) -> Result<()> {
    let expected = num_envs * info.n_agents * info.action_space.width();
    let (kind, got) = match actions {
        Actions::Discrete(a) => ("discrete", a.len()),
        Actions::Continuous(a) => ("continuous", a.len()),
    };
    match (info.action_space, actions) {
        (ActionSpace::Discrete { .. }, Actions::Discrete(_))
        | (ActionSpace::Continuous { .. }, Actions::Continuous(_)) => {}
        (space, _) => bail!("{kind} actions given to an environment whose action space is {space:?}"),
    }
    if got != expected {
        bail!(
            "action buffer has {got} entries; {num_envs} envs x {} agents x {} = {expected} expected",
            info.n_agents,
            info.action_space.width()
        );
    }
    Ok(())
}

/// Checks that the buffers were made for this batch and these shapes.
pub fn check_buffers(info: &EnvInfo, num_envs: usize, out: &StepBuffers) -> Result<()> {
    if !same_shapes(info, num_envs, out) {
        bail!(
            "step buffers were made for {} envs with other shapes; make them with StepBuffers::new(env.info(), env.num_envs())",
            out.num_envs
        );
    }
    Ok(())
}

fn same_shapes(info: &EnvInfo, num_envs: usize, out: &StepBuffers) -> bool {
    out.num_envs == num_envs
        && out.obs.len() == num_envs * info.n_agents * info.obs_dim
        && out.state.len() == num_envs * info.state_dim
        && out.reward.len() == num_envs * info.n_agents
        && out.terminated.len() == num_envs
        && out.truncated.len() == num_envs
        && out.final_state.len() == num_envs * info.state_dim
}

impl<T: VecEnv + ?Sized> VecEnv for Box<T> {
    fn info(&self) -> &EnvInfo {
        (**self).info()
    }
    fn num_envs(&self) -> usize {
        (**self).num_envs()
    }
    fn reset(&mut self, out: &mut StepBuffers) -> Result<()> {
        (**self).reset(out)
    }
    fn step(&mut self, actions: Actions<'_>, out: &mut StepBuffers) -> Result<()> {
        (**self).step(actions, out)
    }
    fn health(&self) -> Health {
        (**self).health()
    }
    fn parts(&self) -> Vec<Range<usize>> {
        (**self).parts()
    }
    fn send(&mut self, part: usize, actions: Actions<'_>, out: &mut StepBuffers) -> Result<()> {
        (**self).send(part, actions, out)
    }
    fn receive(&mut self, out: &mut StepBuffers) -> Result<Vec<usize>> {
        (**self).receive(out)
    }
}
