//! `[train.vq]`: the vector-quantised group consensus (VQGC) of the CoS variants, and its named
//! presets.

use anyhow::Result;
use clap::ValueEnum;
use serde::{Deserialize, Serialize};

use crate::config::tables as check;
use crate::nn::poincare::PoincareForm;

/// Where the VQGC quantises and what the policies and `L_P` see of the entries.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum VqSpace {
    /// The paper's reading: `z_e` and the entries as the encoder makes them, nearest by
    /// Euclidean distance; the policies and `L_P` see the entries mapped into the Poincaré ball
    /// by `tanh` (which saturates at the boundary once the entries grow).
    Raw,
    /// `z_e` and the entries l2-normalised onto the sphere of radius `radius` inside the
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
    /// smoothed), with a restart of the entries whose share falls below `dead_share`.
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
    /// sphere the point at `radius`.
    Ball,
    /// The entry's direction at unit size per component (norm sqrt(D)): beside an observation
    /// normalised by `ppo.input_norm`, each of its numbers then weighs about as much as one of the
    /// observation's.
    Unit,
}

/// Named bundles of the VQGC settings (`--set vq.preset=NAME`, or `preset = "NAME"` in a
/// scenario's `[train.vq]` table, where the table's own keys win over the bundle's).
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
                ("space", "\"raw\""),
                ("codebook_update", "\"gradient\""),
                ("init", "\"sample\""),
                ("dead_share", "0.0"),
                ("beta", "1.0"),
                ("usage_coef", "0.0"),
                ("split_coef", "0.0"),
                ("consistency_coef", "0.0"),
                ("token", "\"observation\""),
                ("context_length", "1"),
            ],
            VqPreset::Grouped => vec![
                ("space", "\"sphere\""),
                ("codebook_update", "\"gradient\""),
                ("init", "\"sample\""),
                ("dead_share", "0.0"),
                ("beta", "1.0"),
                ("usage_coef", "0.1"),
                ("split_coef", "0.1"),
                ("consistency_coef", "0.1"),
                ("token", "\"observation\""),
                ("context_length", "1"),
            ],
        }
    }
}

/// The key of a `[train.vq]` table that names a [`VqPreset`]: not a field, it expands into the
/// bundle's fields.
pub const PRESET_KEY: &str = "preset";

fn preset_of(name: &toml::Value) -> Result<VqPreset> {
    let text = name.as_str().unwrap_or_default();
    VqPreset::from_str(text, false).map_err(|_| {
        let valid: Vec<String> = VqPreset::value_variants()
            .iter()
            .filter_map(|p| p.to_possible_value().map(|v| v.get_name().to_string()))
            .collect();
        anyhow::anyhow!("vq.{PRESET_KEY} = {name}: unknown preset; valid: {}", valid.join(", "))
    })
}

/// A `[train.vq]` table with its `preset` (if any) expanded: the bundle's keys, then the
/// table's own, which win.
pub fn expand_preset(table: &mut toml::Table) -> Result<()> {
    let Some(name) = table.remove(PRESET_KEY) else { return Ok(()) };
    apply_preset(table, &name, true)
}

/// Sets a `[train.vq]` table's keys to the bundle of the preset named `name`; with `keep_own`,
/// a key the table already holds keeps its value.
pub fn apply_preset(table: &mut toml::Table, name: &toml::Value, keep_own: bool) -> Result<()> {
    for (key, value) in preset_of(name)?.assignments() {
        if !(keep_own && table.contains_key(key)) {
            table.insert(key.to_string(), check::parse_value(value));
        }
    }
    Ok(())
}
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VqSettings {
    /// The VQ module's optimiser (the paper's appendix).
    pub lr: f64,
    pub weight_decay: f64,
    /// Codebook entries K; 0 means the number of agents.
    pub codebook_size: usize,
    pub embedding_dim: usize,
    /// History window c (tokens of observation, previous action, previous reward).
    pub context_length: usize,
    pub attention_heads: usize,
    /// The commitment weight.
    pub beta: f64,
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
    /// measurably (`results/cn/dcn-4/codebook-restart-1m/`).
    pub restart_unused: bool,
    /// Where quantisation happens (`raw`: the paper's; `sphere`: normalised, see [`VqSpace`]).
    pub space: VqSpace,
    /// The sphere's radius in the unit (Poincaré) ball, with `space = "sphere"`.
    pub radius: f64,
    /// How the entries learn: `gradient` (the paper's) or `ema` (see [`CodebookUpdate`]).
    pub codebook_update: CodebookUpdate,
    /// The EMA's decay per VQ minibatch step (VQ-VAE: 0.99).
    pub ema_decay: f64,
    /// How the codebook starts (see [`VqInit`]).
    pub init: VqInit,
    /// With the EMA codebook: an entry whose moving share falls below this fraction of a fair
    /// share (1 / K) restarts at the worst-quantised encoder output of the batch (0: never).
    pub dead_share: f64,
    /// Weights of the assignment terms, on soft assignments `softmax(-|z - e|^2 / temperature)`:
    /// `usage`, `log K` minus the entropy of the entries' mean use over the batch (every entry
    /// used); `split`, the probability that all agents of an env-step share one group; and
    /// `consistency`, one minus the probability that an agent keeps its group from one step to
    /// the next within an episode.
    pub usage_coef: f64,
    pub split_coef: f64,
    pub consistency_coef: f64,
    /// Temperature of the soft assignments (squared distances; on the sphere they lie in
    /// `[0, 4 radius^2]`).
    pub temperature: f64,
    /// What the decoder learns: 0, the VQ-VAE's reconstruction of the history window from its
    /// entry; k >= 1, the token k steps ahead in the episode from the entry and the present
    /// token, so that the entry must carry what the present does not say of the agent's next
    /// steps (where it is heading), not what the observation already shows. Needs the time
    /// layout of the assignment terms, and k below `ppo.chunk_length`.
    pub predict_steps: usize,
    /// The decoder learns, from the entry and the present token, the token of the last step of
    /// the present episode: where the agent ends up, which is what its group should name when
    /// groups stand for intentions (with `token = "intention"`, the landmark it goes to in the
    /// landmarks' fixed order). Its time layout is the whole rollout, so that episodes end inside
    /// it (rows whose episode does not are left out); one VQ minibatch per epoch.
    pub predict_end: bool,
    /// What the encoder reads (see [`VqToken`]).
    pub token: VqToken,
    /// What the policies see of the entry (see [`PolicyInput`]).
    pub policy_input: PolicyInput,
    /// Steps at the end of the last rollout whose group embeddings are saved (`embeddings.csv`).
    pub group_window: usize,
}

impl Default for VqSettings {
    fn default() -> Self {
        VqSettings {
            lr: 5e-4,
            weight_decay: 0.01,
            codebook_size: 0,
            embedding_dim: 32,
            context_length: 1,
            attention_heads: 4,
            beta: 1.0,
            poincare_coef: 1.0,
            poincare_form: PoincareForm::Softplus,
            snapshot_buffer: 10,
            rl_grad_to_codebook: false,
            restart_unused: false,
            space: VqSpace::Raw,
            radius: 0.5,
            codebook_update: CodebookUpdate::Gradient,
            ema_decay: 0.99,
            init: VqInit::Sample,
            dead_share: 0.0,
            usage_coef: 0.0,
            split_coef: 0.0,
            consistency_coef: 0.0,
            temperature: 0.1,
            predict_steps: 0,
            predict_end: false,
            token: VqToken::Observation,
            policy_input: PolicyInput::Ball,
            group_window: 25,
        }
    }
}

impl VqSettings {
    /// K for `n_agents` agents.
    pub fn codebook_entries(&self, n_agents: usize) -> usize {
        if self.codebook_size == 0 {
            n_agents
        } else {
            self.codebook_size
        }
    }

    /// Whether any assignment term is on (they need whole env-steps in a VQ minibatch).
    pub fn assignment_terms(&self) -> bool {
        self.usage_coef > 0.0 || self.split_coef > 0.0 || self.consistency_coef > 0.0
    }

    /// Whether the decoder predicts (ahead or to the episode's end) instead of reconstructing.
    pub fn predicts(&self) -> bool {
        self.predict_steps > 0 || self.predict_end
    }

    /// Whether the VQ epochs take whole chunks of consecutive env-steps (the assignment terms,
    /// the decoder's steps ahead or to the episode's end), not rows in any order.
    pub fn time_layout(&self) -> bool {
        self.assignment_terms() || self.predicts()
    }

    pub fn validate(&self) -> Result<()> {
        check::positive("vq", &[("lr", self.lr)])?;
        check::non_negative(
            "vq",
            &[
                ("beta", self.beta),
                ("poincare_coef", self.poincare_coef),
                ("weight_decay", self.weight_decay),
                ("usage_coef", self.usage_coef),
                ("split_coef", self.split_coef),
                ("consistency_coef", self.consistency_coef),
            ],
        )?;
        anyhow::ensure!(self.context_length >= 1, "train.vq.context_length must be at least 1");
        anyhow::ensure!(
            self.embedding_dim > 0
                && self.attention_heads > 0
                && self.embedding_dim.is_multiple_of(self.attention_heads),
            "train.vq.embedding_dim = {} must be a positive multiple of train.vq.attention_heads = {}",
            self.embedding_dim,
            self.attention_heads
        );
        anyhow::ensure!(
            !(self.predict_end && self.predict_steps > 0),
            "train.vq.predict_end = true and train.vq.predict_steps = {} give the decoder two targets: keep one \
             (predict_steps = 0, or predict_end = false)",
            self.predict_steps
        );
        anyhow::ensure!(self.snapshot_buffer >= 1, "train.vq.snapshot_buffer must be at least 1");
        anyhow::ensure!(
            self.radius > 0.0 && self.radius < 1.0,
            "train.vq.radius = {}: must be inside the unit ball, in (0, 1)",
            self.radius
        );
        anyhow::ensure!(
            (0.0..1.0).contains(&self.ema_decay),
            "train.vq.ema_decay = {}: must be in [0, 1)",
            self.ema_decay
        );
        anyhow::ensure!(
            (0.0..1.0).contains(&self.dead_share),
            "train.vq.dead_share = {}: must be in [0, 1) (a fraction of a fair share)",
            self.dead_share
        );
        check::positive("vq", &[("temperature", self.temperature)])
    }
}
