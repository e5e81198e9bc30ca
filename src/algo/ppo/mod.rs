//! The PPO family: CoS (the VQGC, the GCP and the GGP), its ablations and MAPPO, with a
//! centralised critic, trained on-policy by clipped PPO over epochs of minibatches.

pub mod gae;
pub mod group_stats;
pub mod intention;
pub mod policy;
pub mod settings;
pub mod update;
pub mod vq;
pub mod vq_settings;

use std::collections::HashMap;

use anyhow::Result;
use tch::{nn::VarStore, Tensor};

use crate::algo::family::{Actor, Family};
use crate::algo::rollout::Rollout;
use crate::algo::stats::{Metrics, Value};
use crate::config::TrainConfig;
use crate::env::EnvInfo;
use crate::nn::{optim::Adam, value_norm::ValueNorm};
use policy::Policy;
use update::Optimisers;

pub struct PpoFamily {
    pub policy: Policy,
    opt: Optimisers,
    value_norm: Option<ValueNorm>,
}

impl PpoFamily {
    /// The networks (`actor.*`, `critic.*`, `vq.*`) and one optimiser each.
    pub fn new(vs: &VarStore, info: &EnvInfo, config: &TrainConfig) -> PpoFamily {
        let policy = Policy::new(&vs.root(), info, config);
        let opt = Optimisers {
            actor: Adam::new(vs, "actor", config.ppo.actor_lr, config.ppo.adam_eps, 0.0),
            critic: Adam::new(vs, "critic", config.ppo.critic_lr, config.ppo.adam_eps, 0.0),
            vq: policy.vq.is_some().then(|| Adam::new(vs, "vq", config.vq.lr, 1e-8, config.vq.weight_decay)),
        };
        PpoFamily { policy, opt, value_norm: config.ppo.value_norm.then(ValueNorm::default) }
    }
}

impl Family for PpoFamily {
    fn actor(&self) -> &dyn Actor {
        &self.policy
    }

    fn update(&mut self, _vs: &VarStore, rollout: &Rollout, config: &TrainConfig, step: u64) -> Result<Metrics> {
        self.opt.scale_learning_rates(config, config.lr_fraction(step));
        let stats = update::update(&mut self.policy, &mut self.opt, rollout, self.value_norm.as_mut(), config)?;
        Ok(stats.metrics(&self.policy, rollout.gcp_weight))
    }

    fn progress(&self, metrics: &Metrics) -> String {
        match (metrics.get("group_shares"), metrics.number("one_group_share")) {
            (Some(Value::Text(shares)), Some(one)) => {
                let perplexity = metrics.number("codebook_perplexity").unwrap_or(0.0);
                let entries = shares.split(' ').count();
                format!(" | groups {perplexity:.1}/{entries}, all in one {:.0}%", 100.0 * one)
            }
            _ => String::new(),
        }
    }

    /// The optimisers' moments and per-parameter step counts, the value normaliser and the
    /// codebook snapshots.
    fn extra_state(&self) -> Vec<(String, Tensor)> {
        let mut extra = self.opt.actor.state();
        extra.extend(self.opt.critic.state());
        if let Some(vq) = &self.opt.vq {
            extra.extend(vq.state());
        }
        if let Some(norm) = &self.value_norm {
            extra.extend(norm.state());
        }
        if let Some(snapshots) = self.policy.vq.as_ref().and_then(|vq| vq.snapshot_tensor()) {
            extra.push(("vq_snapshots".into(), snapshots));
        }
        extra
    }

    /// The value normaliser always (it belongs to the critic's outputs), the rest with
    /// `with_training_state`.
    fn load_state(&mut self, saved: &HashMap<String, Tensor>, with_training_state: bool) -> Result<()> {
        if let Some(norm) = self.value_norm.as_mut() {
            norm.load_state(saved)?;
        }
        if with_training_state {
            self.opt.actor.load_state(saved)?;
            self.opt.critic.load_state(saved)?;
            if let Some(vq) = self.opt.vq.as_mut() {
                vq.load_state(saved)?;
            }
            if let (Some(vq), Some(snapshots)) = (self.policy.vq.as_mut(), saved.get("vq_snapshots")) {
                vq.set_snapshots(snapshots);
            }
        }
        Ok(())
    }

    fn value_norm(&self) -> Option<&ValueNorm> {
        self.value_norm.as_ref()
    }
}
