//! What an update measured, under the training CSV's column names.

/// Averages over an update, under the training CSV's column names.
#[derive(Clone, Debug, Default)]
pub struct UpdateStats {
    pub policy_loss: f64,
    pub value_loss: f64,
    pub entropy: f64,
    pub approx_kl: f64,
    pub clip_fraction: f64,
    pub explained_variance: f64,
    pub grad_norm_actor: f64,
    pub grad_norm_critic: f64,
    pub vq_loss: f64,
    pub recon_loss: f64,
    pub commit_loss: f64,
    pub poincare_loss: f64,
    pub codebook_usage: f64,
    pub codebook_perplexity: f64,
    /// The VQ module's assignment terms (unweighted) and the entries it restarted.
    pub usage_loss: f64,
    pub split_loss: f64,
    pub consistency_loss: f64,
    pub vq_restarts: u64,
    /// What the groups of the rollout and the codebook were (see `ppo::group_stats`).
    pub groups: Option<UpdateGroups>,
    /// Seconds of the update spent in the VQ module's own epochs (0 without them).
    pub vq_update_s: f64,
    /// The value-based family's, under `TrainRow`'s names and meanings (none in the PPO family).
    pub td_error: Option<f64>,
    pub q_taken_mean: Option<f64>,
    pub target_mean: Option<f64>,
    pub q_loss: Option<f64>,
    pub grad_norm_q: Option<f64>,
    pub gradient_steps: u64,
    pub buffer_episodes: u64,
    /// ROMA's role losses, likewise.
    pub role_ce_loss: Option<f64>,
    pub role_dis_loss: Option<f64>,
    pub role_td_loss: Option<f64>,
    pub action_model_loss: Option<f64>,
    /// The deterministic actor-critic family's, likewise (see `TrainRow`).
    pub critic_loss: Option<f64>,
    pub actor_loss: Option<f64>,
    pub q_mean: Option<f64>,
    pub buffer_steps: u64,
}

impl UpdateStats {
    pub fn all_finite(&self) -> bool {
        [self.policy_loss, self.value_loss, self.entropy, self.vq_loss, self.grad_norm_actor, self.grad_norm_critic]
            .iter()
            .chain(self.q_loss.iter())
            .chain(self.grad_norm_q.iter())
            .chain(self.role_ce_loss.iter())
            .chain(self.role_dis_loss.iter())
            .chain(self.role_td_loss.iter())
            .chain(self.action_model_loss.iter())
            .chain(self.critic_loss.iter())
            .chain(self.actor_loss.iter())
            .all(|v| v.is_finite())
    }
}

/// The groups of one update (VQ variants).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct UpdateGroups {
    /// Each entry's share of the rollout's agent-steps.
    pub shares: Vec<f64>,
    /// How far each entry moved during the update (Euclidean, where quantisation happens).
    pub entry_shift: Vec<f64>,
    /// The spread of the encoder outputs over the rollout: the root mean squared distance from
    /// their mean (after the update, where quantisation happens).
    pub z_spread: f64,
    /// The smallest distance between two entries (after the update).
    pub entry_gap_min: f64,
    /// The share of env-steps whose agents all share one group.
    pub one_group_share: f64,
    /// The share of an agent's consecutive steps within an episode that keep its group.
    pub group_keep_rate: f64,
}
