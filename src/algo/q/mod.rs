//! The value-based family: VDN, QMIX, ROMA and RODE. A recurrent agent Q-network shared by the
//! agents acts epsilon-greedily; whole episodes go into a replay buffer, and `Q_tot` (a sum or a
//! monotonic mixer of the agents' values) learns from replayed batches against target networks.

pub mod learner;
pub mod qnet;
pub mod replay;
pub mod rode;
pub mod roma;

use std::collections::HashMap;

use anyhow::Result;
use tch::{nn::VarStore, Device, Tensor};

use crate::algo::family::{Acted, Acting, Actor, Family, StepInput};
use crate::algo::rollout::Rollout;
use crate::algo::stats::Metrics;
use crate::config::TrainConfig;
use crate::env::EnvInfo;
use learner::QLearner;
use qnet::QAgent;

/// The agent Q-network (`q.agent.*`) as an actor.
pub struct QActor {
    pub agent: QAgent,
    device: Device,
}

impl Actor for QActor {
    fn device(&self) -> Device {
        self.device
    }

    fn hidden_dim(&self) -> i64 {
        self.agent.state_width()
    }

    fn acting(&self, step: u64, config: &TrainConfig) -> Acting {
        Acting { epsilon: config.epsilon(step), ..Acting::default() }
    }

    fn draw_width(&self) -> i64 {
        self.agent.draw_width()
    }

    fn chooses_roles(&self) -> bool {
        self.agent.rode().is_some()
    }

    /// Epsilon-greedy over the values of the agent network, which reads the previous actions.
    fn act(
        &self,
        input: StepInput<'_>,
        _groups: Option<&crate::algo::family::Groups>,
        acting: Acting,
    ) -> Result<Acted> {
        let inputs = self.agent.inputs(input.obs, input.previous_actions, input.started);
        let (dist, hidden, roles) = self.agent.act(&inputs, input.hidden, acting.epsilon, input.draws);
        Ok(Acted { dist, hidden, roles })
    }

    fn as_any(&self) -> &dyn std::any::Any {
        self
    }
}

pub struct QFamily {
    pub actor: QActor,
    learner: QLearner,
}

impl QFamily {
    pub fn new(vs: &VarStore, info: &EnvInfo, config: &TrainConfig) -> Result<QFamily> {
        let agent = QAgent::for_run(vs.root() / "q" / "agent", info, config)?;
        let actor = QActor { agent, device: vs.device() };
        Ok(QFamily { actor, learner: QLearner::new(vs, info, config)? })
    }
}

impl Family for QFamily {
    fn actor(&self) -> &dyn Actor {
        &self.actor
    }

    fn update(&mut self, vs: &VarStore, rollout: &Rollout, config: &TrainConfig, step: u64) -> Result<Metrics> {
        self.learner.update(vs, &self.actor.agent, rollout, config, step)
    }

    fn progress(&self, metrics: &Metrics) -> String {
        let td = metrics.number("td_error").map_or("-".into(), |v| format!("{v:.3}"));
        format!(" epsilon {:.2} td {td}", metrics.number("epsilon").unwrap_or(0.0))
    }

    /// The target networks, the optimiser and the episode count.
    fn extra_state(&self) -> Vec<(String, Tensor)> {
        self.learner.state()
    }

    fn load_state(&mut self, saved: &HashMap<String, Tensor>, with_training_state: bool) -> Result<()> {
        match with_training_state {
            true => self.learner.load_state(saved),
            false => Ok(()),
        }
    }

    fn describe_buffer(&self, info: &EnvInfo, config: &TrainConfig, resumed: bool) -> Option<String> {
        Some(replay::describe_buffer(info, config, resumed))
    }
}
