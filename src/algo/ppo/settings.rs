//! `[train.ppo]`, `[train.gcp]`, `[train.ggp]` and `[train.cos]`: what the PPO family (CoS, its
//! ablations and MAPPO) reads, beside the VQGC's own table (`vq_settings`).

use anyhow::Result;
use serde::{Deserialize, Serialize};

use crate::config::tables as check;
use crate::nn::{
    dist::Combine,
    layers::{Activation, Init},
};

/// The PPO learner (common MAPPO practice), its optimisers and the networks every PPO variant has.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PpoSettings {
    pub gamma: f64,
    pub gae_lambda: f64,
    pub clip: f64,
    pub epochs: usize,
    pub minibatches: usize,
    /// Sequence length the recurrent GGP is trained on.
    pub chunk_length: usize,
    pub entropy_coef: f64,
    pub value_coef: f64,
    /// Huber loss threshold of the value loss (on the normalised scale).
    pub huber_delta: f64,
    /// The value loss's clip range around the rollout's values (normalised scale); 0 turns
    /// value clipping off.
    pub value_clip: f64,
    pub max_grad_norm: f64,
    pub value_norm: bool,
    /// Bootstrap from the final state when an episode is cut by its limit (instead of treating
    /// the cut as terminal). Only where the limit is not part of the task (GRF): CN's limit
    /// always ends the returns (`EnvInfo::limit_ends_task`).
    pub bootstrap_truncated: bool,
    /// Policy: Adam, lr 1e-4, betas (0.9, 0.999), eps 1e-5 (the paper's appendix).
    pub actor_lr: f64,
    /// The paper gives no critic learning rate; MAPPO's practice is a higher one than the actor's.
    pub critic_lr: f64,
    pub adam_eps: f64,
    /// The learning rates (actor, critic, VQ module) fall linearly from their values towards 0
    /// over `total_steps`, each update at the fraction of the budget not yet spent (CleanRL's
    /// `anneal_lr`): late updates move the policy less, so it can settle. A run resumed with a
    /// larger `--steps` continues on the new total's line.
    pub lr_anneal: bool,
    pub critic_hidden: usize,
    /// Weight initialisation of the policies and the critic.
    pub init: Init,
    /// Hidden activation of the policies and the critic.
    pub activation: Activation,
    /// LayerNorm on the GGP's and the critic's inputs.
    pub input_norm: bool,
    /// LayerNorm after every hidden layer of the GGP and the critic and on the GGP's GRU
    /// output, as marlbenchmark/on-policy's networks have. Off here; the `dcn-4` and 3vs1
    /// scenarios turn it on, where both methods learned faster with it (`docs/results.md`).
    pub layer_norm: bool,
    /// When the next rollout is collected: after the update (`serial`), or while it runs
    /// (`overlap`), with the parameters from before it.
    pub collect: Collect,
    /// The policy PPO's clip is centred on when the rollout is older than the parameters
    /// updated (`collect = "overlap"`); serially the two choices are the same update.
    pub proximal: Proximal,
}

/// When the PPO family collects its rollouts.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Collect {
    /// Collect, then update on what was collected: the rollout's policy is the one updated.
    #[default]
    Serial,
    /// Collect the next rollout beside the update, with a snapshot of the parameters taken
    /// before it (Sample Factory's double-buffered sampling): the environments keep stepping
    /// while the learner updates, and each update from the second on reads a rollout of the
    /// policy one update older than the one it updates (PPO's ratio uses the log-probabilities
    /// the rollout stored, so the clip bounds the step from the policy that acted).
    Overlap,
}

/// Which policy PPO's ratio is taken against, for a rollout collected by older parameters than
/// those the update starts from. Hilton et al. (2021, "Batch size-invariance for policy
/// optimization") separate the two roles of PPO's "old" policy: the off-policy correction needs
/// the behaviour policy, the clip that bounds each update's step needs only a recent one.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Proximal {
    /// The policy that collected the rollout (PPO as written): under a lag the clip is centred
    /// on parameters one update old, so part of each update's step is spent before it starts.
    #[default]
    Behaviour,
    /// The parameters at the update's start (decoupled PPO): the ratio `pi / pi_prox` is
    /// clipped as usual, and each sample weighs `pi_prox / pi_behaviour`, the importance weight
    /// of the lag (measured in one pass over the rollout before the epochs).
    Update,
}

impl Default for PpoSettings {
    fn default() -> Self {
        PpoSettings {
            gamma: 0.99,
            gae_lambda: 0.95,
            clip: 0.2,
            epochs: 5,
            minibatches: 2,
            chunk_length: 10,
            entropy_coef: 0.01,
            value_coef: 1.0,
            huber_delta: 10.0,
            value_clip: 0.2,
            max_grad_norm: 10.0,
            value_norm: true,
            bootstrap_truncated: true,
            actor_lr: 1e-4,
            critic_lr: 5e-4,
            adam_eps: 1e-5,
            lr_anneal: false,
            critic_hidden: 64,
            init: Init::Default,
            activation: Activation::Tanh,
            input_norm: false,
            layer_norm: false,
            collect: Collect::Serial,
            proximal: Proximal::Behaviour,
        }
    }
}

impl PpoSettings {
    pub fn validate(&self) -> Result<()> {
        check::in_unit("ppo", &[("gamma", self.gamma), ("gae_lambda", self.gae_lambda)])?;
        check::positive(
            "ppo",
            &[
                ("clip", self.clip),
                ("actor_lr", self.actor_lr),
                ("critic_lr", self.critic_lr),
                ("adam_eps", self.adam_eps),
                ("max_grad_norm", self.max_grad_norm),
                ("huber_delta", self.huber_delta),
            ],
        )?;
        check::non_negative(
            "ppo",
            &[("value_clip", self.value_clip), ("entropy_coef", self.entropy_coef), ("value_coef", self.value_coef)],
        )?;
        check::counts(
            "ppo",
            &[("epochs", self.epochs), ("chunk_length", self.chunk_length), ("critic_hidden", self.critic_hidden)],
        )
    }
}

/// The group consensus policy (`docs/method.md`, "Which network is which").
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GcpSettings {
    pub hidden: usize,
}

impl Default for GcpSettings {
    fn default() -> Self {
        GcpSettings { hidden: 32 }
    }
}

impl GcpSettings {
    pub fn validate(&self) -> Result<()> {
        check::counts("gcp", &[("hidden", self.hidden)])
    }
}

/// The group-guided policy (MAPPO's actor when it has no group to read).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GgpSettings {
    pub hidden: usize,
    pub head_hidden: usize,
    /// Whether the GGP also reads its teammates' groups: the share of the other agents of its
    /// environment in each codebook entry (`[K]`, beside `[o, e^j]`). Off in the paper, whose
    /// agent sees its own group only; on, a group says to the team where an agent is heading,
    /// which its observation does not (the price is K numbers shared per step).
    pub team_groups: bool,
}

impl Default for GgpSettings {
    fn default() -> Self {
        GgpSettings { hidden: 64, head_hidden: 32, team_groups: false }
    }
}

impl GgpSettings {
    pub fn validate(&self) -> Result<()> {
        check::counts("ggp", &[("hidden", self.hidden), ("head_hidden", self.head_hidden)])
    }
}

/// How the full method's two policies act together (only CoS has both).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CosSettings {
    /// `product` by default: measured on dcn-4, the mixture's group-only half made CoS worse
    /// once the GCP joined (`docs/results.md`).
    pub combine: Combine,
    /// Fraction of `total_steps` during which only the GGP acts (jump-start).
    pub jump: f64,
    /// Fraction of `total_steps` over which the GCP's share then rises from 0 to full, so that
    /// the acting policy does not change at once (0: switched on at once).
    pub jump_ramp: f64,
}

impl Default for CosSettings {
    fn default() -> Self {
        CosSettings { combine: Combine::Product, jump: 0.3, jump_ramp: 0.1 }
    }
}

impl CosSettings {
    pub fn validate(&self) -> Result<()> {
        check::in_unit("cos", &[("jump", self.jump), ("jump_ramp", self.jump_ramp)])
    }
}
