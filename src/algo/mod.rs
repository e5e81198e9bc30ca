//! The learner families, each in a folder of its own behind two traits (`family`): [`Actor`]
//! (what the runner and the evaluation call at every step) and [`Family`] (what the run loop
//! calls once an update: learn from a rollout, save and load what a resumed run needs).
//!
//! - `ppo`: CoS (VQGC, GCP, GGP), its ablations and MAPPO: on-policy, clipped PPO.
//! - `q`: VDN, QMIX, ROMA and RODE: value decomposition over replayed episodes.
//! - `ddpg`: MADDPG and MATD3: deterministic actors, centralised critics, replayed transitions.
//!
//! A family's folder holds its networks, its update and its settings tables (`settings`, each
//! table with its defaults and its `validate`; `crate::config` gathers them under `[train]`).
//! A family imports the building blocks (`crate::nn`), the configuration, the environment's
//! shapes and this folder's shared files (`family`, `rollout`, `stats`), never another family,
//! the runner or the run loop; its settings modules import only the building blocks and
//! `config::tables`, so the configuration that gathers them makes no circle. [`new_family`] is
//! the one place that picks a family for a variant.

pub mod ddpg;
pub mod family;
pub mod ppo;
pub mod q;
pub mod replay_family;
pub mod rollout;
pub mod stats;

use tch::nn::VarStore;

use crate::config::TrainConfig;
use crate::env::EnvInfo;
pub use family::{token_width, Acted, Acting, Actor, Family, GroupChoice, Groups, StepInput};
pub use rollout::Rollout;
pub use stats::{Metrics, Value};

/// The family of the run's variant, its networks built under `vs`. The one place that picks a
/// learner family.
/// A variant whose family cannot act in the environment (its action kind) is an error.
pub fn new_family(vs: &VarStore, info: &EnvInfo, config: &TrainConfig) -> anyhow::Result<Box<dyn Family>> {
    Ok(if config.variant.is_value_based() {
        Box::new(q::QFamily::new(vs, info, config)?)
    } else if config.variant.is_deterministic_actor_critic() {
        Box::new(ddpg::DdpgFamily::new(vs, info, config)?)
    } else {
        Box::new(ppo::PpoFamily::new(vs, info, config))
    })
}
