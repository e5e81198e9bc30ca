//! The deterministic actor-critic family: MADDPG and MATD3. Deterministic actors act with
//! exploration noise; transitions go into a replay buffer, and each agent's centralised critic
//! on the state and all actions teaches its actor.

pub mod learner;
pub mod nets;
pub mod settings;
pub mod transitions;

use std::collections::HashMap;

use anyhow::Result;
use tch::{nn::VarStore, Device, Tensor};

use crate::algo::family::{Acted, Acting, Actor, StepInput};
use crate::algo::replay_family::{ReplayFamily, ReplayLearner};
use crate::algo::rollout::Rollout;
use crate::algo::stats::Metrics;
use crate::config::TrainConfig;
use crate::env::EnvInfo;
use crate::nn::dist::ActionDist;
use learner::DdpgLearner;
use nets::DeterministicActor;

/// The actors (`ddpg.actor.*`; their critics are the learner's).
pub struct DdpgActor {
    pub actor: DeterministicActor,
    device: Device,
}

impl Actor for DdpgActor {
    fn device(&self) -> Device {
        self.device
    }

    fn hidden_dim(&self) -> i64 {
        0
    }

    fn acting(&self, step: u64, config: &TrainConfig) -> Acting {
        Acting { noise_std: config.ddpg.noise_std(step), ..Acting::default() }
    }

    fn act(
        &self,
        input: StepInput<'_>,
        _groups: Option<&crate::algo::family::Groups>,
        acting: Acting,
    ) -> Result<Acted> {
        let (low, high) = (self.actor.low, self.actor.high);
        let dist =
            ActionDist::Deterministic { action: self.actor.act(input.obs), noise_std: acting.noise_std, low, high };
        Ok(Acted { dist, hidden: input.hidden.shallow_clone(), roles: None })
    }
}

/// MADDPG and MATD3: the actors and the learner of their critics.
pub type DdpgFamily = ReplayFamily<DdpgLearner>;

impl DdpgFamily {
    pub fn new(vs: &VarStore, info: &EnvInfo, config: &TrainConfig) -> Result<DdpgFamily> {
        let actor = DeterministicActor::for_run(vs.root() / "ddpg" / "actor", info, config)?;
        let actor = DdpgActor { actor, device: vs.device() };
        Ok(ReplayFamily::from_parts(actor, DdpgLearner::new(vs, info, config)?))
    }
}

impl ReplayLearner for DdpgLearner {
    type Actor = DdpgActor;

    fn learn(
        &mut self,
        vs: &VarStore,
        actor: &DdpgActor,
        rollout: &Rollout,
        config: &TrainConfig,
        step: u64,
    ) -> Result<Metrics> {
        self.update(vs, &actor.actor, rollout, config, step)
    }

    fn training_state(&self) -> Vec<(String, Tensor)> {
        self.state()
    }

    fn load_training_state(&mut self, saved: &HashMap<String, Tensor>) -> Result<()> {
        self.load_state(saved)
    }

    fn progress(metrics: &Metrics) -> String {
        let critic = metrics.number("critic_loss").map_or("-".into(), |v| format!("{v:.3}"));
        format!(" noise {:.2} critic loss {critic}", metrics.number("noise_std").unwrap_or(0.0))
    }

    fn describe_buffer(info: &EnvInfo, config: &TrainConfig, resumed: bool) -> String {
        transitions::describe_buffer(info, config, resumed)
    }
}
