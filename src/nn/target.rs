//! The target networks of an off-policy learner in its checkpoint.

use std::collections::HashMap;

use anyhow::{Context, Result};
use tch::{nn::VarStore, Tensor};

/// The target networks of an off-policy learner, as checkpoint tensors `target.NAME`.
pub fn target_state(target: &VarStore) -> Vec<(String, Tensor)> {
    target.variables().into_iter().map(|(name, t)| (format!("target.{name}"), t)).collect()
}

/// Loads what [`target_state`] saved into `target`.
pub fn load_target_state(target: &mut VarStore, saved: &HashMap<String, Tensor>) -> Result<()> {
    for (name, mut t) in target.variables() {
        let key = format!("target.{name}");
        let value = saved.get(&key).with_context(|| format!("checkpoint lacks {key}"))?;
        tch::no_grad(|| t.copy_(value));
    }
    Ok(())
}
