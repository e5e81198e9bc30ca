//! The one training configuration: every knob of a run, its default and why, nested by what
//! reads it: `[train]` for the run loop, `[train.run]` for how the run is carried out, and one
//! table per learner family and per part of a family (`[train.ppo]`, `[train.vq]`, `[train.q]`,
//! `[train.ddpg]`, ...). Each family's tables live in its folder (`algo::NAME::settings`); this
//! module gathers them, with the variants and the tables each reads. A scenario's tables
//! override the defaults; a few command-line flags and
//! `--set table.key=value` override both. The resolved configuration is written next to a run's
//! results. The flat form of older files and commands still reads (`flat`).

use anyhow::{ensure, Result};
use clap::ValueEnum;
use serde::{Deserialize, Serialize};

mod flat;
mod run;
pub mod tables;

pub use crate::algo::ddpg::settings::{DdpgSettings, Td3Settings};
pub use crate::algo::ppo::settings::{Collect, CosSettings, GcpSettings, GgpSettings, PpoSettings};
pub use crate::algo::ppo::vq_settings::{CodebookUpdate, PolicyInput, VqInit, VqPreset, VqSettings, VqSpace, VqToken};
pub use crate::algo::q::settings::{MixerSettings, QSettings, RodeSettings, RodeTargets, RomaSettings};
pub use crate::nn::{
    dist::Combine,
    layers::{Activation, Init},
    poincare::PoincareForm,
};
pub use run::RunSettings;

use crate::algo::ppo::vq_settings as vq;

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
    /// The on-policy PPO family: CoS, its ablations and MAPPO.
    pub fn is_ppo(self) -> bool {
        !self.is_value_based() && !self.is_deterministic_actor_critic()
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

    /// The tables of the training settings this variant reads, besides `[train]` itself, each
    /// with the keys of it the variant does not read. Runs that agree on these are comparable.
    pub fn tables(self) -> &'static [(&'static str, &'static [&'static str])] {
        match self {
            Variant::Cos => &[("ppo", &[]), ("vq", &[]), ("gcp", &[]), ("ggp", &[]), ("cos", &[])],
            // MAPPO has no groups, its own or its teammates'.
            Variant::Mappo => &[("ppo", &[]), ("ggp", &["team_groups"])],
            Variant::CosNoGcp => &[("ppo", &[]), ("vq", &[]), ("ggp", &[])],
            Variant::CosNoGgp => &[("ppo", &[]), ("vq", &[]), ("gcp", &[])],
            Variant::Vdn => &[("q", &[])],
            Variant::Qmix => &[("q", &[]), ("mixer", &[])],
            Variant::Roma => &[("q", &[]), ("mixer", &[]), ("roma", &[])],
            // RODE anneals its exploration by its own schedule.
            Variant::Rode => &[("q", &["epsilon_anneal_steps"]), ("mixer", &[]), ("rode", &[])],
            Variant::Maddpg => &[("ddpg", &[])],
            Variant::Matd3 => &[("ddpg", &[]), ("td3", &[])],
        }
    }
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
    /// Steps per environment per rollout; a multiple of `ppo.chunk_length`.
    pub rollout_length: usize,
    /// Evaluate every so many environment steps (and at the end).
    pub eval_interval: u64,
    pub eval_episodes: usize,
    /// Greedy (most likely action, or the mean) instead of sampled actions in evaluation.
    pub eval_greedy: bool,
    /// The seed of the evaluation episodes (their own stream, apart from every training one):
    /// the same for every run and variant by default, so all are tested on the same episodes.
    pub eval_seed: u64,
    /// How the run is carried out (threads, device, engine workers, checkpoints).
    pub run: RunSettings,
    /// The PPO family (CoS, its ablations, MAPPO): the learner and the critic.
    pub ppo: PpoSettings,
    /// The CoS variants' group consensus.
    pub vq: VqSettings,
    /// The group consensus policy (CoS, cos-no-ggp).
    pub gcp: GcpSettings,
    /// The group-guided policy (CoS, cos-no-gcp, MAPPO).
    pub ggp: GgpSettings,
    /// How CoS's two policies act together.
    pub cos: CosSettings,
    /// The value-based family (VDN, QMIX, ROMA, RODE).
    pub q: QSettings,
    /// QMIX's mixer (QMIX, ROMA, RODE).
    pub mixer: MixerSettings,
    pub roma: RomaSettings,
    pub rode: RodeSettings,
    /// The deterministic actor-critic family (MADDPG, MATD3).
    pub ddpg: DdpgSettings,
    pub td3: Td3Settings,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            variant: Variant::Cos,
            seed: 0,
            total_steps: 2_000_000,
            num_envs: 32,
            rollout_length: 100,
            eval_interval: 200_000,
            eval_episodes: 100,
            eval_greedy: false,
            eval_seed: 0,
            run: RunSettings::default(),
            ppo: PpoSettings::default(),
            vq: VqSettings::default(),
            gcp: GcpSettings::default(),
            ggp: GgpSettings::default(),
            cos: CosSettings::default(),
            q: QSettings::default(),
            mixer: MixerSettings::default(),
            roma: RomaSettings::default(),
            rode: RodeSettings::default(),
            ddpg: DdpgSettings::default(),
            td3: Td3Settings::default(),
        }
    }
}

/// Brings a `[train]` table written in any form the project has used into the current one: the
/// flat keys moved into their tables, a `[train.vq]` preset expanded (the table's own keys win).
/// Returns whether anything changed.
pub fn normalise(train: &mut toml::Table) -> Result<bool> {
    let before = train.clone();
    flat::nest(train)?;
    if let Some(toml::Value::Table(vq)) = train.get_mut("vq") {
        vq::expand_preset(vq)?;
    }
    Ok(*train != before)
}

/// A configuration from a `[train]` table in the current form; errors as TOML words them.
fn from_nested(train: toml::Table) -> Result<TrainConfig> {
    toml::Value::Table(train).try_into().map_err(|e: toml::de::Error| anyhow::anyhow!("{}", e.to_string().trim_end()))
}

impl TrainConfig {
    /// A configuration from a `[train]` table in any form (see [`normalise`]).
    pub fn from_table(mut train: toml::Table) -> Result<TrainConfig> {
        normalise(&mut train)?;
        from_nested(train)
    }

    /// Whether the GGP reads its teammates' groups: asked for (`ggp.team_groups`) and a variant
    /// with both groups and a GGP to read them.
    pub fn ggp_reads_team_groups(&self) -> bool {
        self.ggp.team_groups && self.variant.uses_vq() && self.variant.uses_ggp()
    }

    /// Environment steps per update.
    pub fn steps_per_update(&self) -> u64 {
        (self.num_envs * self.rollout_length) as u64
    }

    /// The number of updates `total_steps` amounts to (rounded up).
    pub fn total_updates(&self) -> u64 {
        self.total_steps.div_ceil(self.steps_per_update())
    }

    /// Where a key given by a person lives: a `table.key` path as it is, an old flat name where
    /// it moved to (see `flat`), any other name in `[train]` itself.
    pub fn paths(key: &str) -> Vec<String> {
        match flat::moved(key) {
            Some(paths) => paths.iter().map(|p| p.to_string()).collect(),
            None => vec![key.to_string()],
        }
    }

    /// Every setting by its `table.key` path (`[train]`'s own by their names).
    fn settings(&self) -> Result<toml::Table> {
        Ok(flatten(&toml::Table::try_from(self)?))
    }

    /// The value at a `table.key` (or `[train]` key) path.
    pub fn value_at(&self, path: &str) -> Result<Option<toml::Value>> {
        Ok(self.settings()?.remove(path))
    }

    /// Every settable key, as `table.key` paths (and `[train]`'s own keys).
    pub fn keys(&self) -> Result<Vec<String>> {
        Ok(self.settings()?.keys().cloned().collect())
    }

    /// This configuration with one `key=value` applied (the value in TOML syntax; bare words are
    /// taken as strings). The key is a `table.key` path or an old flat name. Unknown keys and
    /// ill-typed values are errors that name the key.
    pub fn with_assignment(&self, assignment: &str) -> Result<TrainConfig> {
        let Some((key, value)) = assignment.split_once('=') else {
            anyhow::bail!("--set {assignment:?}: expected KEY=VALUE, e.g. --set cos.combine=product");
        };
        let key = key.trim();
        let value = tables::parse_value(value);
        let paths = Self::paths(key);
        if paths == [format!("vq.{}", vq::PRESET_KEY)] {
            return self.with_preset(&value);
        }
        let known = self.settings()?;
        if let Some(unknown) = paths.iter().find(|path| !known.contains_key(path.as_str())) {
            let mut keys: Vec<String> = known.keys().cloned().collect();
            keys.push(format!("vq.{}", vq::PRESET_KEY));
            keys.sort();
            anyhow::bail!("--set {unknown}: unknown training option; valid: {}", keys.join(", "));
        }
        let mut table = toml::Table::try_from(self)?;
        for path in &paths {
            let (holder, name) = match path.split_once('.') {
                Some((outer, inner)) => (nested_table(&mut table, outer), inner),
                None => (&mut table, path.as_str()),
            };
            holder.insert(name.to_string(), value.clone());
        }
        from_nested(table).map_err(|e| anyhow::anyhow!("--set {assignment}: {e}"))
    }

    /// This configuration with a VQGC preset's bundle applied (see [`VqPreset`]).
    pub fn with_preset(&self, name: &toml::Value) -> Result<TrainConfig> {
        let mut table = toml::Table::try_from(self)?;
        vq::apply_preset(nested_table(&mut table, "vq"), name, false)?;
        from_nested(table)
    }

    /// The settings that decide what a run learns, as `table.key` paths: `[train]`'s own and
    /// the tables its variant reads ([`Variant::tables`]), so not how it is run (`[train.run]`)
    /// and not the options its variant never reads (MAPPO has no codebook and no GCP, so their
    /// settings, and their defaults of other versions, say nothing about it). Runs that agree
    /// here are comparable.
    pub fn learning_settings(&self) -> Result<toml::Table> {
        let tables = self.variant.tables();
        let read = |path: &str| match path.split_once('.') {
            None => true,
            Some((table, key)) => tables.iter().any(|(name, unread)| *name == table && !unread.contains(&key)),
        };
        let mut settings = self.settings()?;
        settings.retain(|path, _| read(path));
        Ok(settings)
    }

    /// The value-based family's exploration rate at `step`: linear from `q.epsilon_start` to
    /// `q.epsilon_finish` over `q.epsilon_anneal_steps`, then constant (PyMARL's schedule).
    /// RODE's anneals over `rode.epsilon_anneal_steps`, and again from the start once its first
    /// phase ends (`rode.pretrain_steps`), as the authors' schedule restarts at the clustering.
    pub fn epsilon(&self, step: u64) -> f64 {
        let (since, anneal) = match self.variant {
            Variant::Rode if step >= self.rode.pretrain_steps => {
                (step - self.rode.pretrain_steps, self.rode.epsilon_anneal_steps)
            }
            Variant::Rode => (step, self.rode.epsilon_anneal_steps),
            _ => (step, self.q.epsilon_anneal_steps),
        };
        let done = (since as f64 / anneal.max(1) as f64).min(1.0);
        self.q.epsilon_start + (self.q.epsilon_finish - self.q.epsilon_start) * done
    }

    /// The share of the learning rates an update starting at `step` uses: 1 without
    /// `ppo.lr_anneal`, else the share of `total_steps` left (never below 0).
    pub fn lr_fraction(&self, step: u64) -> f64 {
        if !self.ppo.lr_anneal {
            return 1.0;
        }
        (1.0 - step as f64 / self.total_steps as f64).max(0.0)
    }

    /// Checks every value; errors name the field (`train.table.key`).
    pub fn validate(&self) -> Result<()> {
        ensure!(self.total_steps > 0, "train.total_steps must be positive");
        ensure!(self.num_envs > 0, "train.num_envs must be positive");
        ensure!(
            self.num_envs <= 4096,
            "train.num_envs = {}: at most 4096 environments stepped together",
            self.num_envs
        );
        ensure!(
            self.eval_episodes > 0,
            "train.eval_episodes must be positive (an evaluation of no episodes says nothing)"
        );
        ensure!(self.eval_interval > 0, "train.eval_interval must be positive");
        self.run.validate()?;
        self.ppo.validate()?;
        ensure!(
            self.ppo.collect == Collect::Serial || self.variant.is_ppo(),
            "train.ppo.collect = \"overlap\" is for the PPO family (cos, its ablations, mappo); {} does not read \
             [train.ppo] and collects after its update: remove the setting",
            self.variant.name()
        );
        let chunk = self.ppo.chunk_length;
        ensure!(
            self.rollout_length > 0 && self.rollout_length.is_multiple_of(chunk),
            "train.rollout_length = {}: must be a positive multiple of train.ppo.chunk_length = {chunk}",
            self.rollout_length,
        );
        let chunks = self.num_envs * self.rollout_length / chunk;
        ensure!(
            self.ppo.minibatches > 0 && self.ppo.minibatches <= chunks,
            "train.ppo.minibatches = {}: must be between 1 and the {chunks} chunks of a rollout (per agent)",
            self.ppo.minibatches
        );
        self.vq.validate()?;
        if self.vq.time_layout() {
            // The VQ epochs then take minibatches of whole chunks of consecutive env-steps.
            let chunks = self.rollout_length / chunk;
            ensure!(
                !self.vq.rl_grad_to_codebook,
                "train.vq.rl_grad_to_codebook = true trains the VQ module in the PPO minibatches, which do not \
                 hold whole env-steps: the assignment terms (train.vq.usage_coef, train.vq.split_coef, \
                 train.vq.consistency_coef) and the decoder's prediction (train.vq.predict_steps, \
                 train.vq.predict_end) need them; set those to 0 (false) or rl_grad_to_codebook = false"
            );
            ensure!(
                self.ppo.minibatches <= chunks,
                "train.ppo.minibatches = {}: with the assignment terms or train.vq.predict_steps the VQ epochs \
                 split the {chunks} chunks of train.ppo.chunk_length steps of a rollout, so at most {chunks}",
                self.ppo.minibatches
            );
            ensure!(
                !self.vq.predict_end || self.ppo.minibatches == 1,
                "train.vq.predict_end = true trains the VQ module on whole rollouts (an episode's end must lie \
                 inside its batch), one minibatch per epoch; train.ppo.minibatches = {} splits them: set it to 1",
                self.ppo.minibatches
            );
            ensure!(
                self.vq.predict_steps < chunk,
                "train.vq.predict_steps = {}: the decoder predicts within a chunk of train.ppo.chunk_length = \
                 {chunk} steps, so at most {}",
                self.vq.predict_steps,
                chunk - 1
            );
        }
        ensure!(
            !self.ggp_reads_team_groups() || self.ppo.minibatches == 1,
            "train.ggp.team_groups = true counts each agent's teammates in each group, so a PPO minibatch must hold \
             every agent of its environments; train.ppo.minibatches = {} splits them: set it to 1",
            self.ppo.minibatches
        );
        self.gcp.validate()?;
        self.ggp.validate()?;
        self.cos.validate()?;
        self.q.validate()?;
        self.mixer.validate()?;
        self.roma.validate()?;
        self.rode.validate()?;
        self.ddpg.validate()?;
        self.td3.validate()
    }
}

/// The table `name` inside a serialised `TrainConfig` (each of its tables is one).
fn nested_table<'a>(train: &'a mut toml::Table, name: &str) -> &'a mut toml::Table {
    train.get_mut(name).and_then(|t| t.as_table_mut()).expect("a table of TrainConfig")
}

/// A table of tables as one table of `table.key` paths (plain values keep their names).
fn flatten(table: &toml::Table) -> toml::Table {
    let mut flat = toml::Table::new();
    for (name, value) in table {
        match value {
            toml::Value::Table(inner) => {
                for (key, v) in inner {
                    flat.insert(format!("{name}.{key}"), v.clone());
                }
            }
            other => {
                flat.insert(name.clone(), other.clone());
            }
        }
    }
    flat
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
            "ggp_team_groups=true",
        ] {
            assert!(same(Variant::Mappo, set), "mappo with {set}");
        }
        for set in [
            "vq_space=sphere",
            "codebook_update=ema",
            "vq_split_coef=0.5",
            "vq_token=intention",
            "ggp_team_groups=true",
        ] {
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
        for set in ["rode_role_clusters=2", "rode_role_interval=3", "rode_pretrain_steps=7", "rode_target_actions=all"]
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
        assert_eq!(config.cos.combine, Combine::Product);
        let config = config.with_assignment("jump = 0.5").unwrap().with_assignment("num_envs=8").unwrap();
        assert_eq!((config.cos.jump, config.num_envs), (0.5, 8));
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
            let named = message.contains(&format!("train.{}", TrainConfig::paths(field)[0]))
                || (field.ends_with("_hidden") && message.contains("train.*_hidden"));
            assert!(named, "{field} = {value}: {message}");
        }
        assert!(TrainConfig::default().validate().is_ok());
    }

    #[test]
    fn only_the_ppo_family_collects_beside_its_update() {
        for variant in [Variant::Cos, Variant::Mappo, Variant::CosNoGcp, Variant::CosNoGgp] {
            let config = TrainConfig { variant, ..TrainConfig::default() }.with_assignment("ppo.collect=overlap");
            assert!(config.unwrap().validate().is_ok(), "{}", variant.name());
        }
        for variant in [Variant::Qmix, Variant::Rode, Variant::Maddpg] {
            let config = TrainConfig { variant, ..TrainConfig::default() }.with_assignment("ppo.collect=overlap");
            let message = config.unwrap().validate().unwrap_err().to_string();
            assert!(message.contains("train.ppo.collect") && message.contains(variant.name()), "{message}");
        }
    }

    #[test]
    fn the_exploration_noise_falls_linearly_then_stays() {
        let config = {
            let mut c = TrainConfig::default();
            c.ddpg.noise_start = 0.3;
            c.ddpg.noise_finish = 0.05;
            c.ddpg.noise_anneal_steps = 1000;
            c
        };
        assert_eq!(config.ddpg.noise_std(0), 0.3);
        assert!((config.ddpg.noise_std(500) - 0.175).abs() < 1e-12);
        assert!(
            (config.ddpg.noise_std(1000) - 0.05).abs() < 1e-12 && (config.ddpg.noise_std(10_000) - 0.05).abs() < 1e-12
        );
    }

    #[test]
    fn epsilon_falls_linearly_then_stays() {
        let config = {
            let mut c = TrainConfig::default();
            c.q.epsilon_start = 1.0;
            c.q.epsilon_finish = 0.05;
            c.q.epsilon_anneal_steps = 1000;
            c
        };
        let close = |a: f64, b: f64| (a - b).abs() < 1e-12;
        assert!(close(config.epsilon(0), 1.0) && close(config.epsilon(500), 0.525), "{}", config.epsilon(500));
        assert!(close(config.epsilon(1000), 0.05) && close(config.epsilon(10_000_000), 0.05));
        // RODE: its own anneal, from the start again when its first phase ends.
        let rode = {
            let mut c = TrainConfig { variant: Variant::Rode, ..config };
            c.rode.pretrain_steps = 600;
            c.rode.epsilon_anneal_steps = 400;
            c
        };
        assert!(close(rode.epsilon(200), 0.525) && close(rode.epsilon(599), 0.05));
        assert!(close(rode.epsilon(600), 1.0) && close(rode.epsilon(800), 0.525) && close(rode.epsilon(5000), 0.05));
    }

    #[test]
    fn the_decoder_predicts_within_a_chunk_and_not_in_the_ppo_minibatches() {
        let ahead = |k: usize, joint: bool| {
            let mut c = TrainConfig::default();
            c.vq.predict_steps = k;
            c.vq.rl_grad_to_codebook = joint;
            c.validate()
        };
        assert!(ahead(9, false).is_ok());
        let err = ahead(10, false).unwrap_err().to_string();
        assert!(err.contains("train.vq.predict_steps = 10") && err.contains("at most 9"), "{err}");
        assert!(ahead(3, true).unwrap_err().to_string().contains("train.vq.predict_steps"));
    }

    #[test]
    fn the_decoder_predicts_the_episode_end_from_whole_rollouts_and_with_one_target() {
        let end = |minibatches: usize, predict_steps: usize| {
            let mut c = TrainConfig::default();
            c.vq.predict_end = true;
            c.vq.predict_steps = predict_steps;
            c.ppo.minibatches = minibatches;
            c.validate().map_err(|e| e.to_string())
        };
        assert!(end(1, 0).is_ok());
        let err = end(2, 0).unwrap_err();
        assert!(err.contains("train.vq.predict_end") && err.contains("train.ppo.minibatches = 2"), "{err}");
        let err = end(1, 3).unwrap_err();
        assert!(err.contains("two targets") && err.contains("predict_steps = 3"), "{err}");
    }

    #[test]
    fn teammates_groups_need_whole_environments_in_a_minibatch_and_mappo_ignores_them() {
        let team = |variant: Variant, minibatches: usize| {
            let mut c = TrainConfig { variant, ..Default::default() };
            c.ggp.team_groups = true;
            c.ppo.minibatches = minibatches;
            c.validate().map_err(|e| e.to_string())
        };
        assert!(team(Variant::Cos, 1).is_ok() && team(Variant::CosNoGcp, 1).is_ok());
        let err = team(Variant::Cos, 2).unwrap_err();
        assert!(err.contains("train.ggp.team_groups") && err.contains("train.ppo.minibatches = 2"), "{err}");
        assert!(team(Variant::Mappo, 2).is_ok(), "MAPPO has no groups to count");
    }

    #[test]
    fn the_assignment_terms_need_whole_env_steps() {
        let terms = {
            let mut c = TrainConfig::default();
            c.vq.split_coef = 0.1;
            c
        };
        assert!(terms.validate().is_ok());
        let joint = {
            let mut c = terms.clone();
            c.vq.rl_grad_to_codebook = true;
            c
        };
        assert!(joint.validate().unwrap_err().to_string().contains("train.vq.rl_grad_to_codebook = true"));
        // A rollout of 100 steps holds 10 chunks of 10.
        let split = {
            let mut c = TrainConfig { num_envs: 64, ..terms };
            c.ppo.minibatches = 11;
            c
        };
        assert!(
            split.validate().unwrap_err().to_string().contains("train.ppo.minibatches = 11"),
            "{:?}",
            split.validate()
        );
    }

    #[test]
    fn validation_names_the_field() {
        let bad = TrainConfig { rollout_length: 25, ..Default::default() };
        assert!(bad.validate().unwrap_err().to_string().contains("train.rollout_length = 25"));
        let bad = {
            let mut c = TrainConfig::default();
            c.cos.jump = 1.5;
            c
        };
        assert!(bad.validate().unwrap_err().to_string().contains("train.cos.jump = 1.5"));
        let bad = {
            let mut c = TrainConfig::default();
            c.roma.var_floor = 0.0;
            c
        };
        assert!(bad.validate().unwrap_err().to_string().contains("train.roma.var_floor = 0"));
        let bad = {
            let mut c = TrainConfig::default();
            c.roma.latent_dim = 0;
            c
        };
        assert!(bad.validate().unwrap_err().to_string().contains("train.roma.latent_dim must be positive"));
        assert_eq!(TrainConfig::default().vq.codebook_entries(6), 6);
    }

    /// The flat form of `config`: every nested key under its old flat name (the shared ones,
    /// the discount and the gradient clip, from the PPO table).
    fn flat_form(config: &TrainConfig) -> toml::Table {
        let nested = flatten(&toml::Table::try_from(config).unwrap());
        let mut flat = toml::Table::new();
        for (path, value) in nested {
            let old = flat::old_keys().find(|old| flat::moved(old).unwrap()[0] == path);
            let shared_second = flat::old_keys().any(|old| flat::moved(old).unwrap()[1..].contains(&path.as_str()));
            match old {
                Some(old) => {
                    flat.insert(old.to_string(), value);
                }
                None => assert!(shared_second || !path.contains('.'), "{path} has no flat name"),
            }
        }
        flat
    }

    #[test]
    fn the_flat_form_reads_as_the_nested_one() {
        let mut config = TrainConfig::default();
        config.ppo.epochs = 15;
        config.vq.space = VqSpace::Sphere;
        config.rode.epsilon_anneal_steps = 7;
        config.run.threads = 2;
        let flat = flat_form(&config);
        assert!(flat.contains_key("vq_space") && flat.contains_key("epochs") && !flat.contains_key("ppo"));
        assert_eq!(TrainConfig::from_table(flat.clone()).unwrap(), config);
        // Every path the old names point at exists, and no two old names share one.
        let keys = TrainConfig::default().keys().unwrap();
        let mut seen = std::collections::BTreeSet::new();
        for old in flat::old_keys() {
            for path in flat::moved(old).unwrap() {
                assert!(keys.contains(&path.to_string()) || *path == "vq.preset", "{old} -> {path}");
                assert!(seen.insert(*path), "{path} named twice");
            }
        }
        // A key in both forms is refused, naming both.
        let mut both = flat;
        both.insert("ppo".into(), toml::Value::Table(toml::from_str("epochs = 3").unwrap()));
        let err = TrainConfig::from_table(both).unwrap_err().to_string();
        assert!(err.contains("train.epochs and train.ppo.epochs both set"), "{err}");
    }

    #[test]
    fn old_and_new_names_set_the_same_fields() {
        let base = TrainConfig::default();
        for (old, new) in [("epochs=15", "ppo.epochs=15"), ("vq_lr=0.1", "vq.lr=0.1"), ("threads=2", "run.threads=2")] {
            assert_eq!(base.with_assignment(old).unwrap(), base.with_assignment(new).unwrap(), "{old}");
        }
        // The discount and the clip were one key for the two families that read them.
        let gamma = base.with_assignment("gamma=0.9").unwrap();
        assert_eq!((gamma.ppo.gamma, gamma.q.gamma, gamma.ddpg.gamma), (0.9, 0.9, 0.95));
        assert_eq!(
            base.with_assignment("vq_preset=grouped").unwrap(),
            base.with_assignment("vq.preset=grouped").unwrap()
        );
        assert_eq!(base.with_assignment("vq.preset=grouped").unwrap().vq.space, VqSpace::Sphere);
        let err = base.with_assignment("ppo.epoch=3").unwrap_err().to_string();
        assert!(err.contains("--set ppo.epoch: unknown training option") && err.contains("ppo.epochs"), "{err}");
        // A table is not a value.
        assert!(base.with_assignment("ppo=3").is_err());
    }

    #[test]
    fn a_preset_in_a_table_yields_to_the_tables_own_keys() {
        let table: toml::Table = toml::from_str("[vq]\npreset = \"grouped\"\nsplit_coef = 0.5\n").unwrap();
        let config = TrainConfig::from_table(table).unwrap();
        assert_eq!((config.vq.space, config.vq.split_coef, config.vq.usage_coef), (VqSpace::Sphere, 0.5, 0.1));
        let flat: toml::Table = toml::from_str("vq_preset = \"grouped\"\nvq_split_coef = 0.5\n").unwrap();
        assert_eq!(TrainConfig::from_table(flat).unwrap(), config);
    }
}
