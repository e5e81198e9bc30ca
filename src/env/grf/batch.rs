//! k gfootball engines in one process, stepped one after another with automatic reset: the work
//! of one worker process (or of the trainer itself when it runs the engines in-process).

use anyhow::{bail, Result};

use super::protocol::Request;
use crate::python::engine::{Engine, OBS_DIM};
use crate::scenario::GrfConfig;

/// The outcome of a reset or a step of k environments of N players.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct BatchStep {
    /// `[k, N, 115]`: the current observation (the first of the next episode where one ended).
    pub obs: Vec<f32>,
    /// `[k, N]`: each controlled player's own reward.
    pub reward: Vec<f32>,
    /// `[k]`
    pub done: Vec<bool>,
    /// `[k]`: gfootball's `score_reward` of the step (+1 goal for, -1 goal against).
    pub score_reward: Vec<f32>,
    /// `[k, N, 115]`: the last observation of an episode that ended (zeros elsewhere).
    pub final_obs: Vec<f32>,
}

impl BatchStep {
    pub fn zeros(envs: usize, players: usize) -> BatchStep {
        BatchStep {
            obs: vec![0.0; envs * players * OBS_DIM],
            reward: vec![0.0; envs * players],
            done: vec![false; envs],
            score_reward: vec![0.0; envs],
            final_obs: vec![0.0; envs * players * OBS_DIM],
        }
    }

    /// Whether the arrays have the sizes of `envs` environments of `players` players.
    pub fn has_shape(&self, envs: usize, players: usize) -> bool {
        let zero = BatchStep::zeros(envs, players);
        self.obs.len() == zero.obs.len()
            && self.reward.len() == zero.reward.len()
            && self.done.len() == envs
            && self.score_reward.len() == envs
            && self.final_obs.len() == zero.final_obs.len()
    }
}

/// k engines of one scenario.
pub struct EngineBatch {
    engines: Vec<Engine>,
    players: usize,
    out: BatchStep,
}

impl EngineBatch {
    pub fn new(config: &GrfConfig, envs: usize) -> Result<EngineBatch> {
        let engines = (0..envs).map(|_| Engine::new(config, None)).collect::<Result<Vec<_>>>()?;
        let players = config.controlled_players;
        Ok(EngineBatch { engines, players, out: BatchStep::zeros(envs, players) })
    }

    pub fn len(&self) -> usize {
        self.engines.len()
    }

    pub fn is_empty(&self) -> bool {
        self.engines.is_empty()
    }

    /// Starts an episode in every engine, engine `i` from `seeds[i]`.
    pub fn reset(&mut self, seeds: &[u64]) -> Result<&BatchStep> {
        self.check_len("seeds", seeds.len(), 1)?;
        let width = self.players * OBS_DIM;
        for (i, (engine, &seed)) in self.engines.iter_mut().zip(seeds).enumerate() {
            engine.reset(seed, &mut self.out.obs[i * width..(i + 1) * width])?;
        }
        self.out.reward.fill(0.0);
        self.out.done.fill(false);
        self.out.score_reward.fill(0.0);
        self.out.final_obs.fill(0.0);
        Ok(&self.out)
    }

    /// Steps every engine with its players' actions (`[k, N]`); an engine whose episode ends
    /// keeps its last observation in `final_obs` and starts again from `next_seeds[i]`.
    pub fn step(&mut self, actions: &[i64], next_seeds: &[u64]) -> Result<&BatchStep> {
        self.check_len("actions", actions.len(), self.players)?;
        self.check_len("next seeds", next_seeds.len(), 1)?;
        let (n, width) = (self.players, self.players * OBS_DIM);
        for (i, engine) in self.engines.iter_mut().enumerate() {
            let obs = &mut self.out.obs[i * width..(i + 1) * width];
            let step = engine.step(&actions[i * n..(i + 1) * n], obs, &mut self.out.reward[i * n..(i + 1) * n])?;
            self.out.done[i] = step.done;
            self.out.score_reward[i] = step.score_reward;
            let final_obs = &mut self.out.final_obs[i * width..(i + 1) * width];
            if step.done {
                final_obs.copy_from_slice(obs);
                engine.reset(next_seeds[i], obs)?;
            } else {
                final_obs.fill(0.0);
            }
        }
        Ok(&self.out)
    }

    /// Carries out a trainer's request: the one place a `Request` meets the engines, whether
    /// they live in a worker or in the trainer itself.
    pub fn serve(&mut self, request: &Request) -> Result<&BatchStep> {
        match request {
            Request::Reset { seeds } => self.reset(seeds),
            Request::Step { actions, next_seeds } => {
                let actions: Vec<i64> = actions.iter().map(|&a| i64::from(a)).collect();
                self.step(&actions, next_seeds)
            }
        }
    }

    fn check_len(&self, what: &str, got: usize, per_env: usize) -> Result<()> {
        if got != self.engines.len() * per_env {
            bail!("{got} {what} for {} environments ({per_env} each expected)", self.engines.len());
        }
        Ok(())
    }
}
