//! The seam between the run loop and the learner families: what every family's actor does at
//! a step, and what every family does once an update.

use std::collections::HashMap;

use anyhow::Result;
use tch::{nn::VarStore, Device, Tensor};

use super::rollout::Rollout;
use super::stats::Metrics;
use crate::config::TrainConfig;
use crate::env::{ActionSpace, EnvInfo};
use crate::nn::{dist::ActionDist, value_norm::ValueNorm};

/// The width of one history token: `observed` numbers of the observation, then the previous
/// action (one-hot when discrete) and the previous reward.
pub fn token_width(info: &EnvInfo, observed: i64) -> i64 {
    let action = match info.action_space {
        ActionSpace::Discrete { n } => n,
        ActionSpace::Continuous { dim, .. } => dim,
    };
    observed + action as i64 + 1
}

/// How the policy acts at a stage of training: the GCP's share in the PPO family (see
/// [`ppo::policy::Policy::gcp_weight`]), the exploration rate of the value-based family's
/// epsilon-greedy, the deterministic actors' exploration noise.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Acting {
    pub gcp_weight: f64,
    pub epsilon: f64,
    pub noise_std: f64,
    /// Which groups the policies are given (VQ variants): the learned ones, or replacements
    /// that ask whether the groups matter to the policy (`eval --groups`).
    pub groups: GroupChoice,
}

impl Acting {
    /// Evaluation explores not at all: the greedy Q-action, the actor's own action (the PPO
    /// family's policies are stochastic themselves and unchanged).
    pub fn for_evaluation(self) -> Acting {
        Acting { epsilon: 0.0, noise_std: 0.0, ..self }
    }
}

/// The groups a VQ variant acts with.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum GroupChoice {
    /// The entry each agent's history is nearest to.
    #[default]
    Learned,
    /// At every step, a random other entry for every agent.
    Shuffle,
    /// Entry K for every agent at every step.
    Fixed(i64),
}

impl std::str::FromStr for GroupChoice {
    type Err = anyhow::Error;

    fn from_str(s: &str) -> anyhow::Result<GroupChoice> {
        match s {
            "learned" => Ok(GroupChoice::Learned),
            "shuffle" => Ok(GroupChoice::Shuffle),
            _ => match s.strip_prefix("fixed:").map(str::parse::<i64>) {
                Some(Ok(k)) if k >= 0 => Ok(GroupChoice::Fixed(k)),
                _ => anyhow::bail!("--groups {s:?}: expected learned, shuffle or fixed:K (K an entry, from 0)"),
            },
        }
    }
}

impl std::fmt::Display for GroupChoice {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            GroupChoice::Learned => write!(f, "learned"),
            GroupChoice::Shuffle => write!(f, "shuffle"),
            GroupChoice::Fixed(k) => write!(f, "fixed:{k}"),
        }
    }
}

/// What an actor reads at one step, for B agent rows.
#[derive(Clone, Copy)]
pub struct StepInput<'a> {
    /// `[B, obs]`
    pub obs: &'a Tensor,
    /// `[B, H]` the recurrent state, already reset where an episode starts.
    pub hidden: &'a Tensor,
    /// `[B]` 1 inside an episode, 0 at its first step.
    pub started: &'a Tensor,
    /// `[B]` or `[B, A]` the actions each row took at the step before.
    pub previous_actions: &'a Tensor,
    /// `[B, draw_width]` uniform numbers for the actor's own draws (none: from libtorch's generator).
    pub draws: Option<&'a Tensor>,
}

/// The groups of a step's agent rows (VQ variants): `e^j [B, D]` as the policy reads it, and j `[B]`.
pub struct Groups {
    pub embedding: Tensor,
    pub index: Tensor,
}

/// What an actor gives back at one step: the action distribution, the new recurrent state
/// `[B, H]`, and the role each row chose where it chooses roles (RODE: kept in the rollout where
/// CoS's groups are).
pub struct Acted {
    pub dist: ActionDist,
    pub hidden: Tensor,
    pub roles: Option<Tensor>,
}

/// A family's acting networks, as the runner and the evaluation see them.
pub trait Actor {
    /// Where the parameters live; whatever the networks are given must be there too.
    fn device(&self) -> Device;
    /// Width of the recurrent state (0 without one).
    fn hidden_dim(&self) -> i64;
    /// Zeros `[B, H]` on the actor's device: the recurrent state at an episode's start.
    fn initial_hidden(&self, batch: i64) -> Tensor {
        Tensor::zeros([batch, self.hidden_dim()], (tch::Kind::Float, self.device()))
    }
    /// How the actor acts at `step` of training.
    fn acting(&self, step: u64, config: &TrainConfig) -> Acting;
    /// How many numbers of each history token come from the observation, if it reads a window
    /// of tokens (the VQ variants' group consensus); the runner keeps the windows only then.
    fn history_width(&self) -> Option<i64> {
        None
    }
    /// What a history token holds of the observations `obs [B, obs]`: `[B, history_width]`
    /// (the observation itself unless the actor reads other features of it).
    fn history_features(&self, obs: &Tensor) -> Tensor {
        obs.shallow_clone()
    }
    /// The groups of the rows whose history windows are `window [B, c, token]` (VQ variants).
    fn groups(&self, _window: &Tensor) -> Option<Groups> {
        None
    }
    /// Number of groups (codebook entries), where there are groups.
    fn group_count(&self) -> Option<i64> {
        None
    }
    /// `e^j [B, D]` for given entries `index [B]`, as [`Actor::groups`] gives it.
    fn group_embedding(&self, index: &Tensor) -> Option<Tensor> {
        let _ = index;
        None
    }
    /// Uniform numbers per agent row that acting draws besides the action's noise (ROMA's role
    /// samples, RODE's role choices).
    fn draw_width(&self) -> i64 {
        0
    }
    /// Whether acting chooses a role per agent that the rollout keeps (RODE).
    fn chooses_roles(&self) -> bool {
        false
    }
    /// The acting distribution for a batch of agent rows, with their groups where there are.
    fn act(&self, input: StepInput<'_>, groups: Option<&Groups>, acting: Acting) -> Result<Acted>;
    /// `[B]` value of `state [B, state]` (on the normalised scale with value normalisation);
    /// zeros where the family has no critic of the state alone.
    fn value(&self, state: &Tensor) -> Tensor {
        Tensor::zeros([state.size()[0]], (tch::Kind::Float, state.device()))
    }
    /// The current codebook `[K, D]`, where there is one.
    fn codebook(&self) -> Option<Tensor> {
        None
    }
    /// What the picture of its groups shows of the last `window` steps of `rollout` (the VQ
    /// variants' encoder outputs and codebook, ROMA's roles), where it has groups to show.
    fn group_points(&self, rollout: &Rollout, window: usize) -> Result<Option<GroupPoints>> {
        let _ = (rollout, window);
        Ok(None)
    }
    /// RODE: each role's restricted action space as the clustering left it.
    fn role_spaces(&self) -> Result<Vec<RoleSpace>> {
        Ok(Vec::new())
    }
}

/// The points of a run's group picture: one `z` (`dim` numbers) per agent-step of the last
/// `window` steps of a rollout, in the rollout's `[T, B]` row order, its group, and the marked
/// centres with how often each group was chosen.
pub struct GroupPoints {
    pub z: Vec<f32>,
    pub dim: usize,
    pub group: Vec<i64>,
    pub centres: Vec<f32>,
    pub window: i64,
}

/// One of RODE's roles: whether it is in use, and the actions (by index) it may take.
pub struct RoleSpace {
    pub in_use: bool,
    pub actions: Vec<usize>,
}

/// A learner family: its actor, its update, and the state a resumed run needs.
pub trait Family: Send {
    fn actor(&self) -> &dyn Actor;
    /// One update from a rollout; `step`: the environment steps before it (for the schedules).
    /// `vs` holds every parameter of the learner (the actor's and the family's own).
    /// Returns what it measured, under its own column names (the same names in every update).
    fn update(&mut self, vs: &VarStore, rollout: &Rollout, config: &TrainConfig, step: u64) -> Result<Metrics>;
    /// What the progress line shows of an update's measures (after the return and end step).
    fn progress(&self, _metrics: &Metrics) -> String {
        String::new()
    }
    /// Everything but the parameters that a resumed run needs (optimiser moments, normalisers,
    /// target networks, buffers' counts).
    fn extra_state(&self) -> Vec<(String, Tensor)>;
    /// Loads what [`Family::extra_state`] saved; `with_training_state` false: only what acting
    /// and evaluating need.
    fn load_state(&mut self, saved: &HashMap<String, Tensor>, with_training_state: bool) -> Result<()>;
    /// The value normaliser, where the family has one (the runner reports values in reward units).
    fn value_norm(&self) -> Option<&ValueNorm> {
        None
    }
    /// A line on the family's replay buffer (for the run's log), where it keeps one.
    fn describe_buffer(&self, _info: &EnvInfo, _config: &TrainConfig, _resumed: bool) -> Option<String> {
        None
    }
}
