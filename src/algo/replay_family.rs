//! What the two replay families (value-based, deterministic actor-critic) share behind
//! [`Family`]: an actor that acts and a learner that keeps its own replay buffer, target networks
//! and optimisers, and trains the actor's networks from them. Each family says only what differs.

use std::collections::HashMap;

use anyhow::Result;
use tch::{nn::VarStore, Tensor};

use super::family::{Actor, Family};
use super::rollout::Rollout;
use super::stats::Metrics;
use crate::config::TrainConfig;
use crate::env::EnvInfo;

/// A learner with a replay buffer, and the actor whose networks it trains.
pub trait ReplayLearner: Send {
    type Actor: Actor + Send;

    /// Stores the rollout and takes the gradient steps it is due.
    fn learn(
        &mut self,
        vs: &VarStore,
        actor: &Self::Actor,
        rollout: &Rollout,
        config: &TrainConfig,
        step: u64,
    ) -> Result<Metrics>;
    /// The target networks, optimisers and counts a resumed run needs.
    fn training_state(&self) -> Vec<(String, Tensor)>;
    fn load_training_state(&mut self, saved: &HashMap<String, Tensor>) -> Result<()>;
    /// What the progress line shows of an update's measures.
    fn progress(metrics: &Metrics) -> String;
    /// A line on the replay buffer for the run's log.
    fn describe_buffer(info: &EnvInfo, config: &TrainConfig, resumed: bool) -> String;
}

/// A replay family: its actor and its learner.
pub struct ReplayFamily<L: ReplayLearner> {
    pub actor: L::Actor,
    learner: L,
}

impl<L: ReplayLearner> ReplayFamily<L> {
    pub fn from_parts(actor: L::Actor, learner: L) -> ReplayFamily<L> {
        ReplayFamily { actor, learner }
    }
}

impl<L: ReplayLearner> Family for ReplayFamily<L> {
    fn actor(&self) -> &dyn Actor {
        &self.actor
    }

    fn update(&mut self, vs: &VarStore, rollout: &Rollout, config: &TrainConfig, step: u64) -> Result<Metrics> {
        self.learner.learn(vs, &self.actor, rollout, config, step)
    }

    fn progress(&self, metrics: &Metrics) -> String {
        L::progress(metrics)
    }

    fn extra_state(&self) -> Vec<(String, Tensor)> {
        self.learner.training_state()
    }

    /// Acting and evaluating need none of the learner's state.
    fn load_state(&mut self, saved: &HashMap<String, Tensor>, with_training_state: bool) -> Result<()> {
        match with_training_state {
            true => self.learner.load_training_state(saved),
            false => Ok(()),
        }
    }

    fn describe_buffer(&self, info: &EnvInfo, config: &TrainConfig, resumed: bool) -> Option<String> {
        Some(L::describe_buffer(info, config, resumed))
    }
}
