//! `[train.ddpg]` and `[train.td3]`: what the deterministic actor-critic family (MADDPG, MATD3;
//! Lowe et al. 2017, Fujimoto et al. 2018; `docs/method.md`, "Baselines: MADDPG and MATD3") reads.

use anyhow::Result;
use serde::{Deserialize, Serialize};

use crate::config::tables as check;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DdpgSettings {
    /// Adam's learning rate for the actors and the critics: the reimplementations' 1e-3, not the
    /// paper's 1e-2, which learned worse on ccn-2 (`docs/results.md`, "MADDPG and MATD3").
    pub lr: f64,
    /// The particle-world papers' discount.
    pub gamma: f64,
    /// Soft target updates: `target <- (1 - tau) target + tau online` after every actor update.
    pub tau: f64,
    /// Joint transitions (one step of one environment, every agent) the replay buffer holds.
    pub buffer_steps: usize,
    /// Transitions per gradient step.
    pub batch: usize,
    /// One gradient step per so many environment steps (MADDPG's code: one per 100).
    pub train_every_steps: usize,
    /// No gradient step before the buffer holds so many transitions.
    pub warmup_steps: usize,
    /// The actors' and critics' two hidden layers.
    pub hidden: usize,
    /// Gradient-norm clipping of every actor and critic update (MADDPG's code: 0.5).
    pub max_grad_norm: f64,
    /// One actor and one critic shared by the agents, with the agent id one-hot in their input
    /// (CN's agents are alike), instead of a pair per agent.
    pub shared: bool,
    /// What the actors are: `deterministic` (DDPG's: one action per observation, explored by
    /// the noise below) or `gaussian` (the MADDPG authors' code's continuous actor: a mean and a
    /// log-std per action dimension, acting with a sample that the actor loss differentiates
    /// through, so each agent learns how widely to explore where; the noise below is then not
    /// used).
    pub actor: ActorKind,
    /// Gaussian exploration noise on a deterministic actor's actions: its standard deviation
    /// from `noise_start` to `noise_finish`, linearly over `noise_anneal_steps` environment
    /// steps, then constant.
    pub noise_start: f64,
    pub noise_finish: f64,
    pub noise_anneal_steps: u64,
    /// Train the critics on standardised rewards, `(r - mean) / std` with the running statistics
    /// of every reward put into the buffer (EPyMARL's `standardise_rewards`), instead of the
    /// scenario's own units. Off: the MADDPG authors' code learns on the raw rewards.
    pub standardise_rewards: bool,
}

/// [`DdpgSettings::actor`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ActorKind {
    Deterministic,
    Gaussian,
}

impl Default for DdpgSettings {
    fn default() -> Self {
        DdpgSettings {
            lr: 1e-3,
            gamma: 0.95,
            tau: 0.01,
            buffer_steps: 1_000_000,
            batch: 1024,
            train_every_steps: 100,
            warmup_steps: 25_600,
            hidden: 64,
            max_grad_norm: 0.5,
            shared: true,
            actor: ActorKind::Deterministic,
            noise_start: 0.3,
            noise_finish: 0.05,
            noise_anneal_steps: 500_000,
            standardise_rewards: false,
        }
    }
}

impl DdpgSettings {
    /// The exploration noise (standard deviation) at `step`; none for a Gaussian actor, which
    /// explores by its own spread.
    pub fn noise_std(&self, step: u64) -> f64 {
        if self.actor == ActorKind::Gaussian {
            return 0.0;
        }
        let done = (step as f64 / self.noise_anneal_steps.max(1) as f64).min(1.0);
        self.noise_start + (self.noise_finish - self.noise_start) * done
    }

    pub fn validate(&self) -> Result<()> {
        check::in_unit("ddpg", &[("gamma", self.gamma), ("tau", self.tau)])?;
        check::positive("ddpg", &[("lr", self.lr), ("max_grad_norm", self.max_grad_norm)])?;
        check::non_negative("ddpg", &[("noise_start", self.noise_start), ("noise_finish", self.noise_finish)])?;
        check::counts(
            "ddpg",
            &[
                ("buffer_steps", self.buffer_steps),
                ("batch", self.batch),
                ("train_every_steps", self.train_every_steps),
                ("hidden", self.hidden),
            ],
        )?;
        anyhow::ensure!(
            self.batch <= self.buffer_steps,
            "train.ddpg.batch = {}: must be at most train.ddpg.buffer_steps = {}",
            self.batch,
            self.buffer_steps
        );
        Ok(())
    }
}

/// What MATD3 adds to MADDPG.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Td3Settings {
    /// Target policy smoothing: noise of this standard deviation on the target actions,
    /// clipped to +-`noise_clip`.
    pub target_noise: f64,
    pub noise_clip: f64,
    /// The actors (and the targets) update once per so many critic updates.
    pub policy_delay: usize,
}

impl Default for Td3Settings {
    fn default() -> Self {
        Td3Settings { target_noise: 0.2, noise_clip: 0.5, policy_delay: 2 }
    }
}

impl Td3Settings {
    pub fn validate(&self) -> Result<()> {
        check::non_negative("td3", &[("target_noise", self.target_noise), ("noise_clip", self.noise_clip)])?;
        check::counts("td3", &[("policy_delay", self.policy_delay)])
    }
}
