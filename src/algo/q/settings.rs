//! `[train.q]`, `[train.mixer]`, `[train.roma]` and `[train.rode]`: what the value-based family
//! (VDN, QMIX, ROMA, RODE) reads.

use anyhow::Result;
use clap::ValueEnum;
use serde::{Deserialize, Serialize};

use crate::config::tables as check;

/// Which actions RODE's TD targets take the next step's best among.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum RodeTargets {
    /// Every action, though the agent acts only within its role's space: the authors' learner
    /// (its role-space mask is commented out there).
    All,
    /// The actions of the role the agent held at the next step: the values of the policy that
    /// acts.
    Role,
}

/// PyMARL's Q-learner, under every value-based variant (its defaults; `docs/method.md`,
/// "Baselines").
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct QSettings {
    pub gamma: f64,
    pub max_grad_norm: f64,
    /// Adam's learning rate for the agent network and the mixer.
    pub lr: f64,
    /// Whole episodes the replay buffer holds (the oldest go first).
    pub buffer_episodes: usize,
    /// Episodes per gradient step, sampled uniformly from the buffer.
    pub batch_episodes: usize,
    /// One gradient step per so many finished training episodes (PyMARL: one per episode).
    pub train_every_episodes: usize,
    /// The target networks are copied from the online ones every so many episodes.
    pub target_update_episodes: usize,
    /// Epsilon-greedy exploration: from `epsilon_start` to `epsilon_finish`, linearly over
    /// `epsilon_anneal_steps` environment steps, then constant (RODE anneals over its own
    /// `rode.epsilon_anneal_steps`).
    pub epsilon_start: f64,
    pub epsilon_finish: f64,
    pub epsilon_anneal_steps: u64,
    /// Double Q-learning: the online network picks the next action, the target network values it.
    pub double_q: bool,
    /// TD(lambda) targets (`td_lambda` > 0) instead of one-step ones (0).
    pub td_lambda: f64,
    /// The agent network: MLP -> GRU -> Q-values, this wide.
    pub hidden: usize,
}

impl Default for QSettings {
    fn default() -> Self {
        QSettings {
            gamma: 0.99,
            max_grad_norm: 10.0,
            lr: 5e-4,
            buffer_episodes: 5000,
            batch_episodes: 32,
            train_every_episodes: 1,
            target_update_episodes: 200,
            epsilon_start: 1.0,
            epsilon_finish: 0.05,
            epsilon_anneal_steps: 50_000,
            double_q: true,
            td_lambda: 0.0,
            hidden: 64,
        }
    }
}

impl QSettings {
    pub fn validate(&self) -> Result<()> {
        check::in_unit(
            "q",
            &[
                ("gamma", self.gamma),
                ("epsilon_start", self.epsilon_start),
                ("epsilon_finish", self.epsilon_finish),
                ("td_lambda", self.td_lambda),
            ],
        )?;
        check::positive("q", &[("lr", self.lr), ("max_grad_norm", self.max_grad_norm)])?;
        check::counts(
            "q",
            &[
                ("hidden", self.hidden),
                ("buffer_episodes", self.buffer_episodes),
                ("batch_episodes", self.batch_episodes),
                ("train_every_episodes", self.train_every_episodes),
                ("target_update_episodes", self.target_update_episodes),
            ],
        )?;
        anyhow::ensure!(
            self.batch_episodes <= self.buffer_episodes,
            "train.q.batch_episodes = {}: must be at most train.q.buffer_episodes = {}",
            self.batch_episodes,
            self.buffer_episodes
        );
        Ok(())
    }
}

/// QMIX's monotonic mixer, which ROMA and RODE mix with too (VDN sums instead).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MixerSettings {
    /// The mixing embedding.
    pub embed: usize,
    /// The width of its hypernetworks.
    pub hypernet_hidden: usize,
}

impl Default for MixerSettings {
    fn default() -> Self {
        MixerSettings { embed: 32, hypernet_hidden: 64 }
    }
}

impl MixerSettings {
    pub fn validate(&self) -> Result<()> {
        check::counts("mixer", &[("embed", self.embed), ("hypernet_hidden", self.hypernet_hidden)])
    }
}

/// ROMA's roles, on the QMIX learner (the authors' SMAC defaults, `qmix_smac_latent.yaml`;
/// `docs/method.md`, "ROMA").
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RomaSettings {
    /// The role's dimension.
    pub latent_dim: usize,
    /// Width of the role encoder, the trajectory inference net, the role embedding and the
    /// dissimilarity net (the authors' `NN_HIDDEN_SIZE`).
    pub hidden: usize,
    /// Floor of the roles' variances.
    pub var_floor: f64,
    /// Weights of the role entropy and of `KL(role || inferred role)` in the identifiability
    /// loss (their `h_loss_weight`, `kl_loss_weight`).
    pub entropy_weight: f64,
    pub kl_weight: f64,
    /// Weight of the specialisation loss (their `dis_loss_weight`), and of its push term against
    /// its L1 norm (their `soft_constraint_weight`).
    pub dis_weight: f64,
    pub soft_constraint_weight: f64,
}

impl Default for RomaSettings {
    fn default() -> Self {
        RomaSettings {
            latent_dim: 3,
            hidden: 16,
            var_floor: 0.002,
            entropy_weight: 1e-4,
            kl_weight: 1e-4,
            dis_weight: 1e-3,
            soft_constraint_weight: 1.0,
        }
    }
}

impl RomaSettings {
    pub fn validate(&self) -> Result<()> {
        check::counts("roma", &[("latent_dim", self.latent_dim), ("hidden", self.hidden)])?;
        check::positive("roma", &[("var_floor", self.var_floor)])?;
        check::non_negative(
            "roma",
            &[
                ("entropy_weight", self.entropy_weight),
                ("kl_weight", self.kl_weight),
                ("dis_weight", self.dis_weight),
                ("soft_constraint_weight", self.soft_constraint_weight),
            ],
        )
    }
}

/// RODE's roles, on the QMIX learner (the authors' defaults, `rode.yaml`; `docs/method.md`,
/// "RODE").
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RodeSettings {
    /// Clusters the actions are split into (at most; one role each). The d-CN scenarios set 3:
    /// the authors' 5 is for SMAC's larger action sets, and on CN's 5 actions it would make
    /// every role a single action.
    pub role_clusters: usize,
    /// Steps between two role choices (`c`).
    pub role_interval: usize,
    /// Width of the action representations, and of the forward model's observation encoding.
    pub action_latent: usize,
    pub state_latent: usize,
    /// Environment steps of the first phase: the forward model learns the actions'
    /// representations while the agents act with all actions; then the actions are clustered
    /// into the roles' spaces once, and exploration starts again from `q.epsilon_start`.
    pub pretrain_steps: u64,
    /// RODE's epsilon anneals over this many steps, in each phase (the authors' 70k, for
    /// actions and roles alike), in place of `q.epsilon_anneal_steps`.
    pub epsilon_anneal_steps: u64,
    /// The next step's best action among its `role`'s actions (the default: the values of the
    /// policy that acts, which learned on every seed measured where the authors' form did not)
    /// or among `all` actions (the authors').
    pub target_actions: RodeTargets,
}

impl Default for RodeSettings {
    fn default() -> Self {
        RodeSettings {
            role_clusters: 5,
            role_interval: 5,
            action_latent: 20,
            state_latent: 32,
            pretrain_steps: 50_000,
            epsilon_anneal_steps: 70_000,
            target_actions: RodeTargets::Role,
        }
    }
}

impl RodeSettings {
    pub fn validate(&self) -> Result<()> {
        check::counts(
            "rode",
            &[
                ("role_clusters", self.role_clusters),
                ("role_interval", self.role_interval),
                ("action_latent", self.action_latent),
                ("state_latent", self.state_latent),
            ],
        )
    }
}
