//! The value-based family: VDN, QMIX, ROMA and RODE. A recurrent agent Q-network shared by the
//! agents acts epsilon-greedily; whole episodes go into a replay buffer, and `Q_tot` (a sum or a
//! monotonic mixer of the agents' values) learns from replayed batches against target networks.

pub mod learner;
pub mod qnet;
pub mod replay;
pub mod rode;
pub mod roma;
pub mod settings;

use anyhow::Result;
use tch::{nn::VarStore, Device, Kind};

use crate::algo::family::{Acted, Acting, Actor, GroupPoints, RoleSpace, StepInput};
use crate::algo::replay_family::ReplayFamily;
use crate::algo::rollout::Rollout;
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

    /// ROMA: each agent's role (the mean of its role distribution) over the window's steps,
    /// grouped by agent (roles are continuous: the picture shows whether the agents' roles
    /// part), each agent's mean role as its centre. The first step of the rollout is left out:
    /// its previous action, an input of the role encoder, belongs to the rollout before.
    fn group_points(&self, rollout: &Rollout, window: usize) -> Result<Option<GroupPoints>> {
        let Some(roma) = self.agent.roma() else { return Ok(None) };
        if rollout.steps < 2 {
            return Ok(None);
        }
        let window = window.clamp(1, rollout.steps - 1);
        let (window, first) = (window as i64, (rollout.steps - window) as i64);
        let previous = rollout.actions.narrow(0, first - 1, window);
        let masks = rollout.masks.narrow(0, first, window);
        let inputs = self.agent.inputs(&rollout.obs.narrow(0, first, window), &previous, &masks);
        let mean = tch::no_grad(|| roma.role(&inputs).mean);
        let (b, n) = (rollout.envs * rollout.agents, rollout.agents as i64);
        let group: Vec<i64> = (0..window as usize * b).map(|row| row as i64 % n).collect();
        let centres = tch::no_grad(|| mean.view([-1, n, roma.shape.latent_dim]).mean_dim(0i64, false, Kind::Float));
        Ok(Some(GroupPoints {
            z: Vec::<f32>::try_from(mean.flatten(0, -1))?,
            dim: roma.shape.latent_dim as usize,
            group,
            centres: Vec::<f32>::try_from(centres.flatten(0, -1))?,
            window,
        }))
    }

    fn role_spaces(&self) -> Result<Vec<RoleSpace>> {
        let Some(rode) = self.agent.rode() else { return Ok(Vec::new()) };
        let spaces = tch::no_grad(|| rode.role_spaces.to_device(Device::Cpu));
        let in_use = Vec::<f32>::try_from(&rode.roles_in_use.to_device(Device::Cpu))?;
        let mut roles = Vec::new();
        for (k, used) in in_use.iter().enumerate() {
            let row = Vec::<f32>::try_from(spaces.get(k as i64))?;
            let actions = row.iter().enumerate().filter(|(_, &x)| x > 0.5).map(|(a, _)| a).collect();
            roles.push(RoleSpace { in_use: *used > 0.5, actions });
        }
        Ok(roles)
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
}

/// VDN, QMIX, ROMA and RODE: the agent network and the learner of `Q_tot`.
pub type QFamily = ReplayFamily<QLearner>;

impl QFamily {
    pub fn new(vs: &VarStore, info: &EnvInfo, config: &TrainConfig) -> Result<QFamily> {
        let agent = QAgent::for_run(vs.root() / "q" / "agent", info, config)?;
        let actor = QActor { agent, device: vs.device() };
        Ok(ReplayFamily::from_parts(actor, QLearner::new(vs, info, config)?))
    }
}
