//! The one training configuration: every knob of a run, its default and why. A scenario's
//! `[train]` table overrides the defaults; a few command-line flags override both. The resolved
//! configuration is written next to a run's results.

use anyhow::{ensure, Result};
use clap::ValueEnum;
use serde::{Deserialize, Serialize};

use crate::device::DeviceChoice;

/// The learners, all from one code path (`docs/method.md`, "Variants").
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Variant {
    /// The full method: group consensus (VQGC), GCP and GGP.
    Cos,
    /// The baseline: the GGP network without `e^j`, no VQGC, no GCP.
    Mappo,
    /// Ablation: VQGC and GGP, no GCP.
    CosNoGcp,
    /// Ablation: VQGC and GCP, no GGP.
    CosNoGgp,
    /// Value decomposition: a recurrent agent Q-network shared by the agents, `Q_tot` their sum.
    Vdn,
    /// As VDN, `Q_tot` from a monotonic hypernetwork mixer on the global state.
    Qmix,
    /// QMIX whose agents draw stochastic roles that generate their networks' last layer, kept
    /// identifiable and specialised by two losses (Wang et al. 2020).
    Roma,
    /// QMIX on two time scales: actions clustered by their learned effects into restricted
    /// role action spaces, a role selector every few steps, role policies over their own actions
    /// (Wang et al. 2021).
    Rode,
    /// Deterministic actors, a centralised critic per agent on the state and all actions.
    Maddpg,
    /// MADDPG with twin critics, target policy smoothing and delayed actor updates.
    Matd3,
}

impl Variant {
    pub fn name(self) -> &'static str {
        match self {
            Variant::Cos => "cos",
            Variant::Mappo => "mappo",
            Variant::CosNoGcp => "cos-no-gcp",
            Variant::CosNoGgp => "cos-no-ggp",
            Variant::Vdn => "vdn",
            Variant::Qmix => "qmix",
            Variant::Roma => "roma",
            Variant::Rode => "rode",
            Variant::Maddpg => "maddpg",
            Variant::Matd3 => "matd3",
        }
    }
    /// The off-policy value-based family (PyMARL's Q-learner): episodes into a replay buffer,
    /// epsilon-greedy acting, a mixer of the agents' Q-values, target networks.
    pub fn is_value_based(self) -> bool {
        matches!(self, Variant::Vdn | Variant::Qmix | Variant::Roma | Variant::Rode)
    }
    /// The off-policy actor-critic family (MADDPG, MATD3): transitions into a replay buffer,
    /// deterministic actors with exploration noise, centralised critics, soft target updates.
    /// Continuous actions only.
    pub fn is_deterministic_actor_critic(self) -> bool {
        matches!(self, Variant::Maddpg | Variant::Matd3)
    }
    /// The action kind the variant is limited to: `Some(true)` discrete (the value-based
    /// family), `Some(false)` continuous (the deterministic actor-critic family), `None` either.
    pub fn discrete_actions(self) -> Option<bool> {
        if self.is_value_based() {
            Some(true)
        } else if self.is_deterministic_actor_critic() {
            Some(false)
        } else {
            None
        }
    }
    pub fn uses_vq(self) -> bool {
        matches!(self, Variant::Cos | Variant::CosNoGcp | Variant::CosNoGgp)
    }
    pub fn uses_gcp(self) -> bool {
        matches!(self, Variant::Cos | Variant::CosNoGgp)
    }
    pub fn uses_ggp(self) -> bool {
        matches!(self, Variant::Cos | Variant::Mappo | Variant::CosNoGcp)
    }
}

/// How the two policies' discrete action distributions are combined.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Combine {
    /// `p = (p_gc + p_gg) / 2`: a valid distribution ("the sum of action distributions").
    Mixture,
    /// `p ∝ p_gc * p_gg` (the logits are summed).
    Product,
}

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

/// Which form of the Poincaré regulariser (see `nn::poincare::regulariser`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum PoincareForm {
    /// The paper's `log sigma(D_pos) + log sigma(-D_neg)`.
    Literal,
    /// `softplus(D_pos) + softplus(-D_neg)`: the same directions, a bounded push.
    Softplus,
}

/// Where the VQGC quantises and what the policies and `L_P` see of the entries.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum VqSpace {
    /// The paper's reading: `z_e` and the entries as the encoder makes them, nearest by
    /// Euclidean distance; the policies and `L_P` see the entries mapped into the Poincaré ball
    /// by `tanh` (which saturates at the boundary once the entries grow).
    Raw,
    /// `z_e` and the entries l2-normalised onto the sphere of radius `vq_radius` inside the
    /// ball: distances and the policies' input stay informative whatever scale the encoder
    /// settles on, and `L_P` pushes apart only the entries in use.
    Sphere,
}

/// How the codebook entries learn.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum CodebookUpdate {
    /// By the gradient of the codebook loss `||sg[z_e] - e||^2` (and `L_P`), with the VQ
    /// optimiser.
    Gradient,
    /// By exponential moving averages of the assigned `z_e` (VQ-VAE's EMA k-means, Laplace
    /// smoothed), with a restart of the entries whose share falls below `vq_dead_share`.
    Ema,
}

/// How the codebook starts, at the first update.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum VqInit {
    /// K distinct encoder outputs of the first rollout, drawn at random.
    Sample,
    /// k-means (k-means++ seeding, Lloyd iterations) on the first rollout's encoder outputs.
    Kmeans,
}

/// What the VQGC encoder reads of the observation (the policies always read the observation).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum VqToken {
    /// The observation itself (the paper's `o`).
    Observation,
    /// CN only: own velocity and position and every landmark's displacement, the landmarks in
    /// one order shared by all agents of an episode (by their x coordinate), so that a group
    /// can stand for a destination; the nearest-first observation names no landmark.
    Intention,
}

/// What the policies are given of a group entry.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum PolicyInput {
    /// The entry in the ball, as `L_P` sees it: in the raw space mapped in by `tanh`, on the
    /// sphere the point at `vq_radius`.
    Ball,
    /// The entry's direction at unit size per component (norm sqrt(D)): beside an observation
    /// normalised by `input_norm`, each of its numbers then weighs about as much as one of the
    /// observation's.
    Unit,
}

/// Named bundles of the VQGC settings (`--set vq_preset=NAME`, or `vq_preset = "NAME"` in a
/// scenario's `[train]` table, where the table's own keys win over the bundle's).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum VqPreset {
    /// The paper's settings as this project reads them (the defaults).
    Paper,
    /// The sphere inside the ball and the assignment terms, the paper's codebook loss and
    /// commitment otherwise: what kept K groups in use without costing end steps where it was
    /// measured (`docs/method.md`, "Grouping"; the EMA codebook, k-means start and commitment
    /// 0.25 are options beside it).
    Grouped,
}

impl VqPreset {
    /// The bundle as `key = value` assignments (values in TOML syntax).
    pub fn assignments(self) -> Vec<(&'static str, &'static str)> {
        match self {
            VqPreset::Paper => vec![
                ("vq_space", "\"raw\""),
                ("codebook_update", "\"gradient\""),
                ("vq_init", "\"sample\""),
                ("vq_dead_share", "0.0"),
                ("vq_beta", "1.0"),
                ("vq_usage_coef", "0.0"),
                ("vq_split_coef", "0.0"),
                ("vq_consistency_coef", "0.0"),
                ("vq_token", "\"observation\""),
                ("context_length", "1"),
            ],
            VqPreset::Grouped => vec![
                ("vq_space", "\"sphere\""),
                ("codebook_update", "\"gradient\""),
                ("vq_init", "\"sample\""),
                ("vq_dead_share", "0.0"),
                ("vq_beta", "1.0"),
                ("vq_usage_coef", "0.1"),
                ("vq_split_coef", "0.1"),
                ("vq_consistency_coef", "0.1"),
                ("vq_token", "\"observation\""),
                ("context_length", "1"),
            ],
        }
    }
}

/// How the policy and critic weights start.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Init {
    /// libtorch's defaults (Kaiming uniform), a small normal action head.
    Default,
    /// MAPPO practice: orthogonal, gain sqrt(2) (ReLU) or 5/3 (tanh) for hidden layers, 0.01
    /// for the action head, 1 for the value head and the GRU; zero biases.
    Orthogonal,
}

/// The hidden activation of the policy and critic networks.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Activation {
    Tanh,
    Relu,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    pub variant: Variant,
    pub seed: u64,
    /// Environment steps (one step of one environment) to train for.
    pub total_steps: u64,
    /// Environments stepped together.
    pub num_envs: usize,
    /// Steps per environment per rollout; a multiple of `chunk_length`.
    pub rollout_length: usize,
    /// libtorch intra-op threads while acting and evaluating. With one a CN run is exactly
    /// repeatable, and the engines keep the other cores.
    pub threads: usize,
    /// libtorch threads for the PPO and VQ epochs, while the environments wait (0: one per
    /// core). The run's numbers depend on how many: another number gives another run. With
    /// more than one, the VQ module's epochs run beside the first half of the PPO epochs (see
    /// `algo::ppo::update`).
    pub update_threads: usize,
    /// Where the networks, the optimisers and the rollout live: `auto` (the first CUDA device
    /// when libtorch sees one, else the CPU), `cpu`, `cuda` or `cuda:N`. Where a run goes
    /// says nothing about what it learns: a checkpoint loads on any device.
    pub device: DeviceChoice,
    /// GRF: engine worker processes (0: four per core, at most one per environment). The
    /// environments are split among them.
    pub workers: usize,
    /// GRF: a worker that takes longer than this (seconds) over one batch step is killed and
    /// replaced.
    pub worker_timeout_s: f64,
    /// GRF: a worker lost this many times in a row (no good step between) stops the run, with
    /// the checkpoint of its last finished update and the worker's last stderr lines, instead of
    /// being replaced again.
    pub max_worker_losses: u32,

    // PPO (common MAPPO practice).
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

    // Optimisers. Policy: Adam, lr 1e-4, betas (0.9, 0.999), eps 1e-5 (the paper's appendix).
    pub actor_lr: f64,
    /// The paper gives no critic learning rate; MAPPO's practice is a higher one than the actor's.
    pub critic_lr: f64,
    pub adam_eps: f64,
    /// The PPO family's learning rates (actor, critic, VQ module) fall linearly from their values
    /// towards 0 over `total_steps`, each update at the fraction of the budget not yet spent
    /// (CleanRL's `anneal_lr`): late updates move the policy less, so it can settle. A run
    /// resumed with a larger `--steps` continues on the new total's line.
    pub lr_anneal: bool,

    // VQGC (the paper's appendix).
    pub vq_lr: f64,
    pub vq_weight_decay: f64,
    /// Codebook entries K; 0 means the number of agents.
    pub codebook_size: usize,
    pub embedding_dim: usize,
    /// History window c (tokens of observation, previous action, previous reward).
    pub context_length: usize,
    pub attention_heads: usize,
    pub vq_beta: f64,
    /// Weight of the Poincaré-ball regulariser.
    pub poincare_coef: f64,
    /// `softplus` by default: the paper's literal form fails to pull positives together (see the
    /// tests of `nn::poincare`).
    pub poincare_form: PoincareForm,
    /// Codebook snapshots kept for the regulariser (L).
    pub snapshot_buffer: usize,
    /// Let the policy loss reach the VQ module through `e^j` (default: `e^j` is detached).
    pub rl_grad_to_codebook: bool,
    /// After each update, move every codebook entry that no agent chose in the rollout to the
    /// encoder output of a randomly drawn history window (and its snapshots with it), so that
    /// the codebook cannot collapse onto one group for good. Off by default: on `dcn-4` it keeps
    /// 3-4 entries in use where CoS otherwise ends on one, but the end step at 1M did not move
    /// measurably (`results/summaries/cn-learning/study-codebook-restart/`).
    pub vq_restart_unused: bool,
    /// Where quantisation happens (`raw`: the paper's; `sphere`: normalised, see [`VqSpace`]).
    pub vq_space: VqSpace,
    /// The sphere's radius in the unit (Poincaré) ball, with `vq_space = "sphere"`.
    pub vq_radius: f64,
    /// How the entries learn: `gradient` (the paper's) or `ema` (see [`CodebookUpdate`]).
    pub codebook_update: CodebookUpdate,
    /// The EMA's decay per VQ minibatch step (VQ-VAE: 0.99).
    pub vq_ema_decay: f64,
    /// How the codebook starts (see [`VqInit`]).
    pub vq_init: VqInit,
    /// With the EMA codebook: an entry whose moving share falls below this fraction of a fair
    /// share (1 / K) restarts at the worst-quantised encoder output of the batch (0: never).
    pub vq_dead_share: f64,
    /// Weights of the assignment terms, on soft assignments `softmax(-|z - e|^2 / vq_temperature)`:
    /// `usage`, `log K` minus the entropy of the entries' mean use over the batch (every entry
    /// used); `split`, the probability that all agents of an env-step share one group; and
    /// `consistency`, one minus the probability that an agent keeps its group from one step to
    /// the next within an episode.
    pub vq_usage_coef: f64,
    pub vq_split_coef: f64,
    pub vq_consistency_coef: f64,
    /// Temperature of the soft assignments (squared distances; on the sphere they lie in
    /// `[0, 4 vq_radius^2]`).
    pub vq_temperature: f64,
    /// What the encoder reads (see [`VqToken`]).
    pub vq_token: VqToken,
    /// What the policies see of the entry (see [`PolicyInput`]).
    pub vq_policy_input: PolicyInput,

    // Policies (`docs/method.md`, "Which network is which").
    /// `product` by default: measured on dcn-4, the mixture's group-only half made CoS worse
    /// once the GCP joined (README, "Learning results").
    pub combine: Combine,
    /// Fraction of `total_steps` during which only the GGP acts (jump-start).
    pub jump: f64,
    /// Fraction of `total_steps` over which the GCP's share then rises from 0 to full, so that
    /// the acting policy does not change at once (0: switched on at once).
    pub jump_ramp: f64,
    pub gcp_hidden: usize,
    pub ggp_hidden: usize,
    pub ggp_head_hidden: usize,
    pub critic_hidden: usize,
    /// Weight initialisation of the policies and the critic.
    pub init: Init,
    /// Hidden activation of the policies and the critic.
    pub activation: Activation,
    /// LayerNorm on the GGP's and the critic's inputs.
    pub input_norm: bool,
    /// LayerNorm after every hidden layer of the GGP and the critic and on the GGP's GRU
    /// output, as marlbenchmark/on-policy's networks have. Off here; the `dcn-4` and 3vs1
    /// scenarios turn it on, where both methods learned faster with it (README, "Learning results").
    pub layer_norm: bool,

    // Value-based learners, VDN and QMIX (PyMARL's defaults; `docs/method.md`, "Baselines").
    /// Adam's learning rate for the agent network and the mixer.
    pub q_lr: f64,
    /// Whole episodes the replay buffer holds (the oldest go first).
    pub buffer_episodes: usize,
    /// Episodes per gradient step, sampled uniformly from the buffer.
    pub batch_episodes: usize,
    /// One gradient step per so many finished training episodes (PyMARL: one per episode).
    pub train_every_episodes: usize,
    /// The target networks are copied from the online ones every so many episodes.
    pub target_update_episodes: usize,
    /// Epsilon-greedy exploration: from `epsilon_start` to `epsilon_finish`, linearly over
    /// `epsilon_anneal_steps` environment steps, then constant.
    pub epsilon_start: f64,
    pub epsilon_finish: f64,
    pub epsilon_anneal_steps: u64,
    /// Double Q-learning: the online network picks the next action, the target network values it.
    pub double_q: bool,
    /// TD(lambda) targets (`td_lambda` > 0) instead of one-step ones (0).
    pub td_lambda: f64,
    /// The agent network: MLP -> GRU -> Q-values, this wide.
    pub q_hidden: usize,
    /// QMIX's mixing embedding and the width of its hypernetworks.
    pub mixer_embed: usize,
    pub hypernet_hidden: usize,

    // ROMA's roles, on the QMIX learner (the authors' SMAC defaults, `qmix_smac_latent.yaml`;
    // `docs/method.md`, "ROMA").
    /// The role's dimension.
    pub roma_latent_dim: usize,
    /// Width of the role encoder, the trajectory inference net, the role embedding and the
    /// dissimilarity net (the authors' `NN_HIDDEN_SIZE`).
    pub roma_hidden: usize,
    /// Floor of the roles' variances.
    pub roma_var_floor: f64,
    /// Weights of the role entropy and of `KL(role || inferred role)` in the identifiability
    /// loss (their `h_loss_weight`, `kl_loss_weight`).
    pub roma_entropy_weight: f64,
    pub roma_kl_weight: f64,
    /// Weight of the specialisation loss (their `dis_loss_weight`), and of its push term against
    /// its L1 norm (their `soft_constraint_weight`).
    pub roma_dis_weight: f64,
    pub roma_soft_constraint_weight: f64,

    // RODE's roles, on the QMIX learner (the authors' defaults, `rode.yaml`; `docs/method.md`,
    // "RODE").
    /// Clusters the actions are split into (at most; one role each). The d-CN scenarios set 3:
    /// the authors' 5 is for SMAC's larger action sets, and on CN's 5 actions it would make
    /// every role a single action.
    pub rode_role_clusters: usize,
    /// Steps between two role choices (`c`).
    pub rode_role_interval: usize,
    /// Width of the action representations, and of the forward model's observation encoding.
    pub rode_action_latent: usize,
    pub rode_state_latent: usize,
    /// Environment steps of the first phase: the forward model learns the actions'
    /// representations while the agents act with all actions; then the actions are clustered
    /// into the roles' spaces once, and exploration starts again from `epsilon_start`.
    pub rode_pretrain_steps: u64,
    /// RODE's epsilon anneals over this many steps, in each phase (the authors' 70k, for
    /// actions and roles alike; `epsilon_anneal_steps` is the other value-based variants').
    pub rode_epsilon_anneal_steps: u64,
    /// The next step's best action among `all` actions (the authors') or among its `role`'s.
    pub rode_target_actions: RodeTargets,

    // Deterministic actor-critic learners, MADDPG and MATD3 (Lowe et al. 2017, Fujimoto et al.
    // 2018; `docs/method.md`, "Baselines: MADDPG and MATD3").
    /// Adam's learning rate for the actors and the critics: the reimplementations' 1e-3, not the
    /// paper's 1e-2, which learned worse on ccn-2 (README, "MADDPG and MATD3").
    pub ddpg_lr: f64,
    /// Their discount (the particle-world papers' 0.95; the PPO and Q families read `gamma`).
    pub ddpg_gamma: f64,
    /// Soft target updates: `target <- (1 - tau) target + tau online` after every actor update.
    pub ddpg_tau: f64,
    /// Joint transitions (one step of one environment, every agent) the replay buffer holds.
    pub ddpg_buffer_steps: usize,
    /// Transitions per gradient step.
    pub ddpg_batch: usize,
    /// One gradient step per so many environment steps (MADDPG's code: one per 100).
    pub ddpg_train_every_steps: usize,
    /// No gradient step before the buffer holds so many transitions.
    pub ddpg_warmup_steps: usize,
    /// The actors' and critics' two hidden layers.
    pub ddpg_hidden: usize,
    /// Gradient-norm clipping of every actor and critic update (MADDPG's code: 0.5).
    pub ddpg_max_grad_norm: f64,
    /// One actor and one critic shared by the agents, with the agent id one-hot in their input
    /// (CN's agents are alike), instead of a pair per agent.
    pub ddpg_shared: bool,
    /// Gaussian exploration noise on the actions: its standard deviation from `noise_start` to
    /// `noise_finish`, linearly over `noise_anneal_steps` environment steps, then constant.
    pub noise_start: f64,
    pub noise_finish: f64,
    pub noise_anneal_steps: u64,
    /// MATD3's target policy smoothing: noise of this standard deviation on the target actions,
    /// clipped to +-`td3_noise_clip`.
    pub td3_target_noise: f64,
    pub td3_noise_clip: f64,
    /// MATD3 updates the actors (and the targets) once per so many critic updates.
    pub td3_policy_delay: usize,

    // Evaluation and bookkeeping.
    /// Evaluate every so many environment steps (and at the end).
    pub eval_interval: u64,
    pub eval_episodes: usize,
    /// Greedy (most likely action, or the mean) instead of sampled actions in evaluation.
    pub eval_greedy: bool,
    /// Also evaluate with the other actions (greedy when `eval_greedy` is false, sampled when it
    /// is set), on the same episodes, into `eval_greedy.csv` (or `eval_sampled.csv`): on GRF the
    /// two differ by much (CoS on 3vs1 at 2.5M: 15% sampled, 51% greedy) and published figures
    /// are greedy. A greedy evaluation draws no random numbers, so with the default (sampled
    /// `eval.csv`) training is unchanged by it; with `eval_greedy`, the extra sampled
    /// evaluations draw from libtorch's generator, as a sampled `eval.csv` always does, so that
    /// run's training differs from the one without them (and is as reproducible).
    pub eval_both: bool,
    /// The seed of the evaluation episodes (their own stream, apart from every training one):
    /// the same for every run and variant by default, so all are tested on the same episodes.
    pub eval_seed: u64,
    /// Steps at the end of the last rollout whose group embeddings are saved
    /// (`embeddings.csv`, VQ variants).
    pub group_window: usize,
    /// Write a checkpoint every so many updates (and at the end).
    pub checkpoint_interval: usize,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            variant: Variant::Cos,
            seed: 0,
            total_steps: 2_000_000,
            num_envs: 32,
            rollout_length: 100,
            threads: 1,
            update_threads: 1,
            device: DeviceChoice::Auto,
            workers: 0,
            worker_timeout_s: 60.0,
            max_worker_losses: 5,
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
            vq_lr: 5e-4,
            vq_weight_decay: 0.01,
            codebook_size: 0,
            embedding_dim: 32,
            context_length: 1,
            attention_heads: 4,
            vq_beta: 1.0,
            poincare_coef: 1.0,
            poincare_form: PoincareForm::Softplus,
            snapshot_buffer: 10,
            rl_grad_to_codebook: false,
            vq_restart_unused: false,
            vq_space: VqSpace::Raw,
            vq_radius: 0.5,
            codebook_update: CodebookUpdate::Gradient,
            vq_ema_decay: 0.99,
            vq_init: VqInit::Sample,
            vq_dead_share: 0.0,
            vq_usage_coef: 0.0,
            vq_split_coef: 0.0,
            vq_consistency_coef: 0.0,
            vq_temperature: 0.1,
            vq_token: VqToken::Observation,
            vq_policy_input: PolicyInput::Ball,
            combine: Combine::Product,
            jump: 0.3,
            jump_ramp: 0.1,
            gcp_hidden: 32,
            ggp_hidden: 64,
            ggp_head_hidden: 32,
            critic_hidden: 64,
            init: Init::Default,
            activation: Activation::Tanh,
            input_norm: false,
            layer_norm: false,
            q_lr: 5e-4,
            buffer_episodes: 5000,
            batch_episodes: 32,
            train_every_episodes: 1,
            target_update_episodes: 200,
            epsilon_start: 1.0,
            epsilon_finish: 0.05,
            epsilon_anneal_steps: 50_000,
            double_q: true,
            td_lambda: 0.0,
            q_hidden: 64,
            mixer_embed: 32,
            hypernet_hidden: 64,
            roma_latent_dim: 3,
            roma_hidden: 16,
            roma_var_floor: 0.002,
            roma_entropy_weight: 1e-4,
            roma_kl_weight: 1e-4,
            roma_dis_weight: 1e-3,
            roma_soft_constraint_weight: 1.0,
            rode_role_clusters: 5,
            rode_role_interval: 5,
            rode_action_latent: 20,
            rode_state_latent: 32,
            rode_pretrain_steps: 50_000,
            rode_epsilon_anneal_steps: 70_000,
            rode_target_actions: RodeTargets::All,
            ddpg_lr: 1e-3,
            ddpg_gamma: 0.95,
            ddpg_tau: 0.01,
            ddpg_buffer_steps: 1_000_000,
            ddpg_batch: 1024,
            ddpg_train_every_steps: 100,
            ddpg_warmup_steps: 25_600,
            ddpg_hidden: 64,
            ddpg_max_grad_norm: 0.5,
            ddpg_shared: true,
            noise_start: 0.3,
            noise_finish: 0.05,
            noise_anneal_steps: 500_000,
            td3_target_noise: 0.2,
            td3_noise_clip: 0.5,
            td3_policy_delay: 2,
            eval_interval: 200_000,
            eval_episodes: 100,
            eval_greedy: false,
            eval_both: false,
            eval_seed: 0,
            group_window: 25,
            checkpoint_interval: 20,
        }
    }
}

/// The key that names a [`VqPreset`]: not a field, it expands into the bundle's fields.
pub const PRESET_KEY: &str = "vq_preset";

fn preset_of(name: &toml::Value) -> Result<VqPreset> {
    let text = name.as_str().unwrap_or_default();
    VqPreset::from_str(text, false).map_err(|_| {
        let valid: Vec<String> = VqPreset::value_variants()
            .iter()
            .filter_map(|p| p.to_possible_value().map(|v| v.get_name().to_string()))
            .collect();
        anyhow::anyhow!("{PRESET_KEY} = {name}: unknown preset; valid: {}", valid.join(", "))
    })
}

/// A `[train]` table with its `vq_preset` (if any) expanded: the bundle's keys, then the
/// table's own, which win.
pub fn expand_preset(table: &mut toml::Table) -> Result<()> {
    let Some(name) = table.remove(PRESET_KEY) else { return Ok(()) };
    for (key, value) in preset_of(&name)?.assignments() {
        if !table.contains_key(key) {
            let value: toml::Table = toml::from_str(&format!("v = {value}"))?;
            table.insert(key.to_string(), value["v"].clone());
        }
    }
    Ok(())
}

impl TrainConfig {
    /// K for `n_agents` agents.
    pub fn codebook_entries(&self, n_agents: usize) -> usize {
        if self.codebook_size == 0 {
            n_agents
        } else {
            self.codebook_size
        }
    }

    /// Environment steps per update.
    pub fn steps_per_update(&self) -> u64 {
        (self.num_envs * self.rollout_length) as u64
    }

    /// The number of updates `total_steps` amounts to (rounded up).
    pub fn total_updates(&self) -> u64 {
        self.total_steps.div_ceil(self.steps_per_update())
    }

    /// This configuration with one `key=value` applied (the value in TOML syntax; bare words are
    /// taken as strings). Unknown keys and ill-typed values are errors that name the key.
    pub fn with_assignment(&self, assignment: &str) -> Result<TrainConfig> {
        let Some((key, value)) = assignment.split_once('=') else {
            anyhow::bail!("--set {assignment:?}: expected KEY=VALUE, e.g. --set combine=product");
        };
        let key = key.trim();
        if key == PRESET_KEY {
            return self.with_preset(&toml::Value::String(value.trim().trim_matches('"').to_string()));
        }
        let mut table = toml::Table::try_from(self)?;
        if !table.contains_key(key) {
            let mut keys: Vec<_> = table.keys().cloned().collect();
            keys.push(PRESET_KEY.to_string());
            keys.sort();
            anyhow::bail!("--set {key}: unknown training option; valid: {}", keys.join(", "));
        }
        let value: toml::Value = toml::from_str::<toml::Table>(&format!("v = {}", value.trim()))
            .ok()
            .and_then(|mut t| t.remove("v"))
            .unwrap_or_else(|| toml::Value::String(value.trim().to_string()));
        table.insert(key.to_string(), value);
        toml::Value::Table(table)
            .try_into()
            .map_err(|e| anyhow::anyhow!("--set {assignment}: {}", e.to_string().trim_end()))
    }

    /// This configuration with a VQGC preset's bundle applied (see [`VqPreset`]).
    pub fn with_preset(&self, name: &toml::Value) -> Result<TrainConfig> {
        let mut config = self.clone();
        for (key, value) in preset_of(name)?.assignments() {
            config = config.with_assignment(&format!("{key}={value}"))?;
        }
        Ok(config)
    }

    /// The settings that decide what a run learns, as a table: everything but how it is run
    /// (threads, device, workers, timeouts, checkpoint spacing, `eval_both`) and the options its variant
    /// never reads (MAPPO has no codebook and no GCP, so their settings, and their defaults of
    /// other versions, say nothing about it). Runs that agree here are comparable.
    pub fn learning_settings(&self) -> Result<toml::Table> {
        const HOW_IT_RUNS: [&str; 8] = [
            "threads",
            "update_threads",
            "device",
            "workers",
            "worker_timeout_s",
            "max_worker_losses",
            "checkpoint_interval",
            "eval_both",
        ];
        const VQ_ONLY: [&str; 25] = [
            "vq_lr",
            "vq_weight_decay",
            "codebook_size",
            "embedding_dim",
            "context_length",
            "attention_heads",
            "vq_beta",
            "poincare_coef",
            "poincare_form",
            "snapshot_buffer",
            "rl_grad_to_codebook",
            "vq_restart_unused",
            "vq_space",
            "vq_radius",
            "codebook_update",
            "vq_ema_decay",
            "vq_init",
            "vq_dead_share",
            "vq_usage_coef",
            "vq_split_coef",
            "vq_consistency_coef",
            "vq_temperature",
            "vq_token",
            "vq_policy_input",
            "group_window",
        ];
        // The mixing of the two policies and the jump exist only where both act.
        const GCP_AND_GGP: [&str; 3] = ["combine", "jump", "jump_ramp"];
        const GGP_ONLY: [&str; 2] = ["ggp_hidden", "ggp_head_hidden"];
        // What only the PPO family reads (its critic, clipping, epochs) and only the
        // value-based one (its buffer, targets, exploration).
        const PPO_ONLY: [&str; 19] = [
            "gae_lambda",
            "clip",
            "epochs",
            "minibatches",
            "chunk_length",
            "entropy_coef",
            "value_coef",
            "huber_delta",
            "value_clip",
            "value_norm",
            "bootstrap_truncated",
            "actor_lr",
            "critic_lr",
            "adam_eps",
            "lr_anneal",
            "critic_hidden",
            "init",
            "activation",
            "layer_norm",
        ];
        const Q_ONLY: [&str; 13] = [
            "q_lr",
            "buffer_episodes",
            "batch_episodes",
            "train_every_episodes",
            "target_update_episodes",
            "epsilon_start",
            "epsilon_finish",
            "epsilon_anneal_steps",
            "double_q",
            "td_lambda",
            "q_hidden",
            "mixer_embed",
            "hypernet_hidden",
        ];
        const DDPG_ONLY: [&str; 13] = [
            "ddpg_lr",
            "ddpg_gamma",
            "ddpg_tau",
            "ddpg_buffer_steps",
            "ddpg_batch",
            "ddpg_train_every_steps",
            "ddpg_warmup_steps",
            "ddpg_hidden",
            "ddpg_max_grad_norm",
            "ddpg_shared",
            "noise_start",
            "noise_finish",
            "noise_anneal_steps",
        ];
        const TD3_ONLY: [&str; 3] = ["td3_target_noise", "td3_noise_clip", "td3_policy_delay"];
        const ROMA_ONLY: [&str; 7] = [
            "roma_latent_dim",
            "roma_hidden",
            "roma_var_floor",
            "roma_entropy_weight",
            "roma_kl_weight",
            "roma_dis_weight",
            "roma_soft_constraint_weight",
        ];
        const RODE_ONLY: [&str; 7] = [
            "rode_role_clusters",
            "rode_role_interval",
            "rode_action_latent",
            "rode_state_latent",
            "rode_pretrain_steps",
            "rode_epsilon_anneal_steps",
            "rode_target_actions",
        ];
        let v = self.variant;
        let (q, ddpg) = (v.is_value_based(), v.is_deterministic_actor_critic());
        let unread = HOW_IT_RUNS
            .iter()
            .chain(PPO_ONLY.iter().filter(|_| q || ddpg))
            .chain(Q_ONLY.iter().filter(|_| !q))
            .chain(DDPG_ONLY.iter().filter(|_| !ddpg))
            .chain(TD3_ONLY.iter().filter(|_| v != Variant::Matd3))
            .chain(ROMA_ONLY.iter().filter(|_| v != Variant::Roma))
            .chain(RODE_ONLY.iter().filter(|_| v != Variant::Rode))
            .chain(["epsilon_anneal_steps"].iter().filter(|_| v == Variant::Rode))
            .chain(["gamma", "max_grad_norm"].iter().filter(|_| ddpg))
            .chain(["input_norm"].iter().filter(|_| q || ddpg))
            .chain(["mixer_embed", "hypernet_hidden"].iter().filter(|_| v == Variant::Vdn))
            .chain(VQ_ONLY.iter().filter(|_| !v.uses_vq()))
            .chain(GCP_AND_GGP.iter().filter(|_| !(v.uses_gcp() && v.uses_ggp())))
            .chain(["gcp_hidden"].iter().filter(|_| !v.uses_gcp()))
            .chain(GGP_ONLY.iter().filter(|_| !v.uses_ggp()));
        let mut table = toml::Table::try_from(self)?;
        for key in unread {
            table.remove(*key);
        }
        Ok(table)
    }

    /// The value-based family's exploration rate at `step`: linear from `epsilon_start` to
    /// `epsilon_finish` over `epsilon_anneal_steps`, then constant (PyMARL's schedule). RODE's
    /// anneals over `rode_epsilon_anneal_steps`, and again from the start once its first phase
    /// ends (`rode_pretrain_steps`), as the authors' schedule restarts at the clustering.
    pub fn epsilon(&self, step: u64) -> f64 {
        let (since, anneal) = match self.variant {
            Variant::Rode if step >= self.rode_pretrain_steps => {
                (step - self.rode_pretrain_steps, self.rode_epsilon_anneal_steps)
            }
            Variant::Rode => (step, self.rode_epsilon_anneal_steps),
            _ => (step, self.epsilon_anneal_steps),
        };
        let done = (since as f64 / anneal.max(1) as f64).min(1.0);
        self.epsilon_start + (self.epsilon_finish - self.epsilon_start) * done
    }

    /// The deterministic actor-critic family's exploration noise (standard deviation) at `step`.
    pub fn noise_std(&self, step: u64) -> f64 {
        let done = (step as f64 / self.noise_anneal_steps.max(1) as f64).min(1.0);
        self.noise_start + (self.noise_finish - self.noise_start) * done
    }

    /// The share of the learning rates an update starting at `step` uses: 1 without
    /// `lr_anneal`, else the share of `total_steps` left (never below 0).
    pub fn lr_fraction(&self, step: u64) -> f64 {
        if !self.lr_anneal {
            return 1.0;
        }
        (1.0 - step as f64 / self.total_steps as f64).max(0.0)
    }

    /// The threads the update runs on.
    pub fn update_thread_count(&self) -> usize {
        match self.update_threads {
            0 => std::thread::available_parallelism().map_or(1, |n| n.get()),
            n => n,
        }
    }

    /// Checks every value; errors name the field.
    pub fn validate(&self) -> Result<()> {
        ensure!(self.total_steps > 0, "train.total_steps must be positive");
        ensure!(self.num_envs > 0, "train.num_envs must be positive");
        ensure!(self.chunk_length > 0, "train.chunk_length must be positive");
        ensure!(
            self.rollout_length > 0 && self.rollout_length.is_multiple_of(self.chunk_length),
            "train.rollout_length = {}: must be a positive multiple of train.chunk_length = {}",
            self.rollout_length,
            self.chunk_length
        );
        let chunks = self.num_envs * self.rollout_length / self.chunk_length;
        ensure!(
            self.minibatches > 0 && self.minibatches <= chunks,
            "train.minibatches = {}: must be between 1 and the {chunks} chunks of a rollout (per agent)",
            self.minibatches
        );
        ensure!((1..=64).contains(&self.threads), "train.threads = {}: must be between 1 and 64", self.threads);
        ensure!(self.epochs > 0, "train.epochs must be positive");
        ensure!(
            self.update_threads <= 64,
            "train.update_threads = {}: at most 64 (0 means one per core)",
            self.update_threads
        );
        ensure!(self.workers <= 256, "train.workers = {}: at most 256 (0 means four per core)", self.workers);
        ensure!(
            self.num_envs <= 4096,
            "train.num_envs = {}: at most 4096 environments stepped together",
            self.num_envs
        );
        ensure!(
            self.eval_episodes > 0,
            "train.eval_episodes must be positive (an evaluation of no episodes says nothing)"
        );
        ensure!(self.max_worker_losses > 0, "train.max_worker_losses must be positive");
        ensure!(
            self.worker_timeout_s.is_finite() && self.worker_timeout_s >= 1.0,
            "train.worker_timeout_s = {}: must be at least 1 second",
            self.worker_timeout_s
        );
        for (name, v) in [
            ("gamma", self.gamma),
            ("gae_lambda", self.gae_lambda),
            ("jump", self.jump),
            ("jump_ramp", self.jump_ramp),
            ("ddpg_gamma", self.ddpg_gamma),
            ("ddpg_tau", self.ddpg_tau),
        ] {
            ensure!((0.0..=1.0).contains(&v), "train.{name} = {v}: must be in [0, 1]");
        }
        for (name, v) in [
            ("clip", self.clip),
            ("actor_lr", self.actor_lr),
            ("critic_lr", self.critic_lr),
            ("vq_lr", self.vq_lr),
            ("adam_eps", self.adam_eps),
            ("max_grad_norm", self.max_grad_norm),
            ("huber_delta", self.huber_delta),
            ("ddpg_lr", self.ddpg_lr),
            ("ddpg_max_grad_norm", self.ddpg_max_grad_norm),
        ] {
            ensure!(v > 0.0 && v.is_finite(), "train.{name} = {v}: must be a positive number");
        }
        for (name, v) in [
            ("value_clip", self.value_clip),
            ("entropy_coef", self.entropy_coef),
            ("value_coef", self.value_coef),
            ("vq_beta", self.vq_beta),
            ("poincare_coef", self.poincare_coef),
            ("vq_weight_decay", self.vq_weight_decay),
            ("vq_usage_coef", self.vq_usage_coef),
            ("vq_split_coef", self.vq_split_coef),
            ("vq_consistency_coef", self.vq_consistency_coef),
            ("noise_start", self.noise_start),
            ("noise_finish", self.noise_finish),
            ("td3_target_noise", self.td3_target_noise),
            ("td3_noise_clip", self.td3_noise_clip),
            ("roma_entropy_weight", self.roma_entropy_weight),
            ("roma_kl_weight", self.roma_kl_weight),
            ("roma_dis_weight", self.roma_dis_weight),
            ("roma_soft_constraint_weight", self.roma_soft_constraint_weight),
        ] {
            ensure!(v >= 0.0 && v.is_finite(), "train.{name} = {v}: must be a non-negative number");
        }
        ensure!(self.context_length >= 1, "train.context_length must be at least 1");
        ensure!(
            self.embedding_dim > 0
                && self.attention_heads > 0
                && self.embedding_dim.is_multiple_of(self.attention_heads),
            "train.embedding_dim = {} must be a positive multiple of train.attention_heads = {}",
            self.embedding_dim,
            self.attention_heads
        );
        ensure!(self.snapshot_buffer >= 1, "train.snapshot_buffer must be at least 1");
        ensure!(
            self.vq_radius > 0.0 && self.vq_radius < 1.0,
            "train.vq_radius = {}: must be inside the unit ball, in (0, 1)",
            self.vq_radius
        );
        ensure!(
            (0.0..1.0).contains(&self.vq_ema_decay),
            "train.vq_ema_decay = {}: must be in [0, 1)",
            self.vq_ema_decay
        );
        ensure!(
            (0.0..1.0).contains(&self.vq_dead_share),
            "train.vq_dead_share = {}: must be in [0, 1) (a fraction of a fair share)",
            self.vq_dead_share
        );
        ensure!(
            self.vq_temperature > 0.0 && self.vq_temperature.is_finite(),
            "train.vq_temperature = {}: must be a positive number",
            self.vq_temperature
        );
        if self.vq_usage_coef > 0.0 || self.vq_split_coef > 0.0 || self.vq_consistency_coef > 0.0 {
            // The VQ epochs then take minibatches of whole chunks of consecutive env-steps.
            let chunks = self.rollout_length / self.chunk_length;
            ensure!(
                !self.rl_grad_to_codebook,
                "train.rl_grad_to_codebook = true trains the VQ module in the PPO minibatches, which do not hold \
                 whole env-steps: the assignment terms (train.vq_usage_coef, train.vq_split_coef, \
                 train.vq_consistency_coef) need them; set those to 0 or rl_grad_to_codebook = false"
            );
            ensure!(
                self.minibatches <= chunks,
                "train.minibatches = {}: with the assignment terms the VQ epochs split the {chunks} chunks of \
                 train.chunk_length steps of a rollout, so at most {chunks}",
                self.minibatches
            );
        }
        ensure!(self.eval_interval > 0, "train.eval_interval must be positive");
        ensure!(self.checkpoint_interval > 0, "train.checkpoint_interval must be positive");
        ensure!(
            self.gcp_hidden > 0
                && self.ggp_hidden > 0
                && self.ggp_head_hidden > 0
                && self.critic_hidden > 0
                && self.q_hidden > 0
                && self.hypernet_hidden > 0,
            "train.*_hidden sizes must be positive"
        );
        ensure!(self.q_lr > 0.0 && self.q_lr.is_finite(), "train.q_lr = {}: must be a positive number", self.q_lr);
        for (name, v) in [
            ("buffer_episodes", self.buffer_episodes),
            ("batch_episodes", self.batch_episodes),
            ("train_every_episodes", self.train_every_episodes),
            ("target_update_episodes", self.target_update_episodes),
            ("mixer_embed", self.mixer_embed),
            ("ddpg_buffer_steps", self.ddpg_buffer_steps),
            ("ddpg_batch", self.ddpg_batch),
            ("ddpg_train_every_steps", self.ddpg_train_every_steps),
            ("ddpg_hidden", self.ddpg_hidden),
            ("td3_policy_delay", self.td3_policy_delay),
            ("roma_latent_dim", self.roma_latent_dim),
            ("roma_hidden", self.roma_hidden),
            ("rode_role_clusters", self.rode_role_clusters),
            ("rode_role_interval", self.rode_role_interval),
            ("rode_action_latent", self.rode_action_latent),
            ("rode_state_latent", self.rode_state_latent),
        ] {
            ensure!(v > 0, "train.{name} must be positive");
        }
        ensure!(
            self.batch_episodes <= self.buffer_episodes,
            "train.batch_episodes = {}: must be at most train.buffer_episodes = {}",
            self.batch_episodes,
            self.buffer_episodes
        );
        for (name, v) in [
            ("epsilon_start", self.epsilon_start),
            ("epsilon_finish", self.epsilon_finish),
            ("td_lambda", self.td_lambda),
        ] {
            ensure!((0.0..=1.0).contains(&v), "train.{name} = {v}: must be in [0, 1]");
        }
        ensure!(
            self.roma_var_floor > 0.0 && self.roma_var_floor.is_finite(),
            "train.roma_var_floor = {}: must be a positive number",
            self.roma_var_floor
        );
        ensure!(
            self.ddpg_batch <= self.ddpg_buffer_steps,
            "train.ddpg_batch = {}: must be at most train.ddpg_buffer_steps = {}",
            self.ddpg_batch,
            self.ddpg_buffer_steps
        );
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn learning_settings_leave_out_what_the_variant_never_reads() {
        let with = |variant: Variant, set: &str| {
            let config = TrainConfig { variant, ..TrainConfig::default() };
            config.with_assignment(set).unwrap().learning_settings().unwrap()
        };
        let same = |variant, set| with(variant, set) == with(variant, "seed=0");
        // MAPPO reads no codebook and no GCP: their settings do not make MAPPO runs differ.
        for set in [
            "combine=mixture",
            "jump=0.5",
            "codebook_size=8",
            "vq_lr=0.1",
            "gcp_hidden=7",
            "device=cpu",
            "eval_both=true",
            "vq_space=sphere",
            "codebook_update=ema",
            "vq_split_coef=0.5",
        ] {
            assert!(same(Variant::Mappo, set), "mappo with {set}");
        }
        for set in ["vq_space=sphere", "codebook_update=ema", "vq_split_coef=0.5", "vq_token=intention"] {
            assert!(!same(Variant::Cos, set), "cos with {set}");
        }
        for set in ["combine=mixture", "jump=0.5", "codebook_size=8", "vq_lr=0.1", "gcp_hidden=7", "actor_lr=0.1"] {
            assert!(!same(Variant::Cos, set), "cos with {set}");
        }
        assert!(!same(Variant::Mappo, "actor_lr=0.1") && !same(Variant::Mappo, "ggp_hidden=7"));
        assert!(same(Variant::CosNoGgp, "ggp_hidden=7") && same(Variant::CosNoGgp, "combine=mixture"));
        assert!(same(Variant::CosNoGcp, "gcp_hidden=7") && !same(Variant::CosNoGcp, "codebook_size=8"));
        // The two families read each other's options not at all.
        for set in ["clip=0.1", "epochs=3", "actor_lr=0.1", "critic_hidden=7", "codebook_size=8", "chunk_length=5"] {
            assert!(same(Variant::Qmix, set), "qmix with {set}");
        }
        for set in ["q_lr=0.1", "buffer_episodes=7", "epsilon_anneal_steps=7", "mixer_embed=7"] {
            assert!(same(Variant::Mappo, set) && same(Variant::Cos, set), "ppo with {set}");
            assert!(!same(Variant::Qmix, set), "qmix with {set}");
        }
        assert!(same(Variant::Vdn, "mixer_embed=7") && !same(Variant::Vdn, "q_hidden=7"));
        for set in ["ddpg_lr=0.1", "noise_start=0.9", "ddpg_shared=false"] {
            assert!(!same(Variant::Maddpg, set) && !same(Variant::Matd3, set), "ddpg with {set}");
            assert!(same(Variant::Mappo, set) && same(Variant::Qmix, set), "others with {set}");
        }
        assert!(same(Variant::Maddpg, "td3_policy_delay=5") && !same(Variant::Matd3, "td3_policy_delay=5"));
        assert!(same(Variant::Maddpg, "gamma=0.5") && same(Variant::Maddpg, "actor_lr=0.1"));
        assert!(same(Variant::Matd3, "q_lr=0.1") && same(Variant::Matd3, "input_norm=true"));
        // ROMA reads the QMIX learner's options and its roles'; no one else reads those.
        for set in ["roma_latent_dim=2", "roma_dis_weight=0.1", "roma_var_floor=0.1"] {
            assert!(!same(Variant::Roma, set), "roma with {set}");
            assert!(same(Variant::Qmix, set) && same(Variant::Cos, set), "others with {set}");
        }
        assert!(!same(Variant::Roma, "mixer_embed=7") && same(Variant::Roma, "actor_lr=0.1"));
        for set in ["rode_role_clusters=2", "rode_role_interval=3", "rode_pretrain_steps=7", "rode_target_actions=role"]
        {
            assert!(!same(Variant::Rode, set), "rode with {set}");
            assert!(same(Variant::Qmix, set) && same(Variant::Roma, set), "others with {set}");
        }
        // RODE anneals its exploration by its own schedule.
        assert!(same(Variant::Rode, "epsilon_anneal_steps=7") && !same(Variant::Rode, "epsilon_finish=0.5"));
    }

    #[test]
    fn assignments_set_fields_and_bad_ones_name_the_problem() {
        let config = TrainConfig::default().with_assignment("combine=product").unwrap();
        assert_eq!(config.combine, Combine::Product);
        let config = config.with_assignment("jump = 0.5").unwrap().with_assignment("num_envs=8").unwrap();
        assert_eq!((config.jump, config.num_envs), (0.5, 8));
        let err = config.with_assignment("jmp=0.5").unwrap_err().to_string();
        assert!(err.contains("unknown training option") && err.contains("jump"), "{err}");
        let err = config.with_assignment("num_envs=many").unwrap_err().to_string();
        assert!(err.contains("num_envs"), "{err}");
        let err = config.with_assignment("combine").unwrap_err().to_string();
        assert!(err.contains("KEY=VALUE"), "{err}");
    }

    #[test]
    fn every_validation_rule_names_its_field() {
        // One bad value per rule; the message must name the field it is about.
        let cases = [
            ("total_steps", "0"),
            ("num_envs", "0"),
            ("chunk_length", "0"),
            ("rollout_length", "15"),
            ("minibatches", "0"),
            ("minibatches", "100000"),
            ("threads", "0"),
            ("threads", "65"),
            ("epochs", "0"),
            ("update_threads", "65"),
            ("workers", "257"),
            ("worker_timeout_s", "0.5"),
            ("worker_timeout_s", "nan"),
            ("gamma", "1.5"),
            ("gae_lambda", "-0.1"),
            ("jump", "2.0"),
            ("jump_ramp", "-1.0"),
            ("clip", "0.0"),
            ("actor_lr", "0.0"),
            ("critic_lr", "-1e-3"),
            ("vq_lr", "inf"),
            ("adam_eps", "0.0"),
            ("max_grad_norm", "0.0"),
            ("huber_delta", "0.0"),
            ("value_clip", "-0.2"),
            ("entropy_coef", "-0.01"),
            ("value_coef", "nan"),
            ("vq_beta", "-1.0"),
            ("poincare_coef", "-1.0"),
            ("vq_weight_decay", "-0.1"),
            ("context_length", "0"),
            ("embedding_dim", "30"),
            ("attention_heads", "0"),
            ("snapshot_buffer", "0"),
            ("vq_radius", "1.0"),
            ("vq_radius", "0.0"),
            ("vq_ema_decay", "1.0"),
            ("vq_dead_share", "-0.1"),
            ("vq_temperature", "0.0"),
            ("vq_usage_coef", "-1.0"),
            ("vq_split_coef", "nan"),
            ("vq_consistency_coef", "-0.5"),
            ("eval_interval", "0"),
            ("eval_episodes", "0"),
            ("num_envs", "100000"),
            ("max_worker_losses", "0"),
            ("checkpoint_interval", "0"),
            ("gcp_hidden", "0"),
            ("critic_hidden", "0"),
            ("q_hidden", "0"),
            ("q_lr", "0.0"),
            ("buffer_episodes", "0"),
            ("batch_episodes", "0"),
            ("batch_episodes", "6000"),
            ("train_every_episodes", "0"),
            ("target_update_episodes", "0"),
            ("mixer_embed", "0"),
            ("epsilon_start", "1.5"),
            ("epsilon_finish", "-0.1"),
            ("td_lambda", "2.0"),
            ("ddpg_lr", "0.0"),
            ("ddpg_gamma", "1.5"),
            ("ddpg_tau", "-0.1"),
            ("ddpg_buffer_steps", "0"),
            ("ddpg_batch", "0"),
            ("ddpg_batch", "2000000"),
            ("ddpg_train_every_steps", "0"),
            ("ddpg_hidden", "0"),
            ("ddpg_max_grad_norm", "0.0"),
            ("noise_start", "-0.1"),
            ("noise_finish", "nan"),
            ("td3_target_noise", "-1.0"),
            ("td3_noise_clip", "-1.0"),
            ("td3_policy_delay", "0"),
        ];
        for (field, value) in cases {
            let config = TrainConfig::default().with_assignment(&format!("{field}={value}")).unwrap();
            let message = config.validate().expect_err(&format!("{field} = {value} passed")).to_string();
            let named = message.contains(&format!("train.{field}"))
                || (field.ends_with("_hidden") && message.contains("train.*_hidden"));
            assert!(named, "{field} = {value}: {message}");
        }
        assert!(TrainConfig::default().validate().is_ok());
    }

    #[test]
    fn the_exploration_noise_falls_linearly_then_stays() {
        let config =
            TrainConfig { noise_start: 0.3, noise_finish: 0.05, noise_anneal_steps: 1000, ..Default::default() };
        assert_eq!(config.noise_std(0), 0.3);
        assert!((config.noise_std(500) - 0.175).abs() < 1e-12);
        assert!((config.noise_std(1000) - 0.05).abs() < 1e-12 && (config.noise_std(10_000) - 0.05).abs() < 1e-12);
    }

    #[test]
    fn epsilon_falls_linearly_then_stays() {
        let config =
            TrainConfig { epsilon_start: 1.0, epsilon_finish: 0.05, epsilon_anneal_steps: 1000, ..Default::default() };
        let close = |a: f64, b: f64| (a - b).abs() < 1e-12;
        assert!(close(config.epsilon(0), 1.0) && close(config.epsilon(500), 0.525), "{}", config.epsilon(500));
        assert!(close(config.epsilon(1000), 0.05) && close(config.epsilon(10_000_000), 0.05));
        // RODE: its own anneal, from the start again when its first phase ends.
        let rode =
            TrainConfig { variant: Variant::Rode, rode_pretrain_steps: 600, rode_epsilon_anneal_steps: 400, ..config };
        assert!(close(rode.epsilon(200), 0.525) && close(rode.epsilon(599), 0.05));
        assert!(close(rode.epsilon(600), 1.0) && close(rode.epsilon(800), 0.525) && close(rode.epsilon(5000), 0.05));
    }

    #[test]
    fn the_assignment_terms_need_whole_env_steps() {
        let terms = TrainConfig { vq_split_coef: 0.1, ..Default::default() };
        assert!(terms.validate().is_ok());
        let joint = TrainConfig { rl_grad_to_codebook: true, ..terms.clone() };
        assert!(joint.validate().unwrap_err().to_string().contains("train.rl_grad_to_codebook = true"));
        // A rollout of 100 steps holds 10 chunks of 10.
        let split = TrainConfig { minibatches: 11, num_envs: 64, ..terms };
        assert!(split.validate().unwrap_err().to_string().contains("train.minibatches = 11"), "{:?}", split.validate());
    }

    #[test]
    fn validation_names_the_field() {
        let bad = TrainConfig { rollout_length: 25, ..Default::default() };
        assert!(bad.validate().unwrap_err().to_string().contains("train.rollout_length = 25"));
        let bad = TrainConfig { jump: 1.5, ..Default::default() };
        assert!(bad.validate().unwrap_err().to_string().contains("train.jump = 1.5"));
        let bad = TrainConfig { roma_var_floor: 0.0, ..Default::default() };
        assert!(bad.validate().unwrap_err().to_string().contains("train.roma_var_floor = 0"));
        let bad = TrainConfig { roma_latent_dim: 0, ..Default::default() };
        assert!(bad.validate().unwrap_err().to_string().contains("train.roma_latent_dim must be positive"));
        assert_eq!(TrainConfig::default().codebook_entries(6), 6);
    }
}
