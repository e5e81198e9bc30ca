//! The deterministic actor-critic family: MADDPG and MATD3. Deterministic actors act with
//! exploration noise (Gaussian ones, `ddpg.actor = "gaussian"`, with their own spread); transitions go into a replay buffer, and each agent's centralised critic
//! on the state and all actions teaches its actor.

pub mod learner;
pub mod nets;
pub mod settings;
pub mod transitions;

use anyhow::Result;
use tch::{nn::VarStore, Device};

use crate::algo::family::{Acted, Acting, Actor, StepInput};
use crate::algo::replay_family::ReplayFamily;
use crate::config::TrainConfig;
use crate::env::EnvInfo;
use learner::DdpgLearner;
use nets::ContinuousActor;

/// The actors (`ddpg.actor.*`; their critics are the learner's).
pub struct DdpgActor {
    pub actor: ContinuousActor,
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
        let dist = self.actor.dist(input.obs, acting.noise_std);
        Ok(Acted { dist, hidden: input.hidden.shallow_clone(), roles: None })
    }
}

/// MADDPG and MATD3: the actors and the learner of their critics.
pub type DdpgFamily = ReplayFamily<DdpgLearner>;

impl DdpgFamily {
    pub fn new(vs: &VarStore, info: &EnvInfo, config: &TrainConfig) -> Result<DdpgFamily> {
        let actor = ContinuousActor::for_run(vs.root() / "ddpg" / "actor", info, config)?;
        let actor = DdpgActor { actor, device: vs.device() };
        Ok(ReplayFamily::from_parts(actor, DdpgLearner::new(vs, info, config)?))
    }
}
