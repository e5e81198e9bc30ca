//! The flat form of the training settings: one `[train]` table of about a hundred keys, which run
//! folders and scenario files written before the settings were nested by what reads them still
//! hold, and the names `--set` and `report --vs` still take. Each old key has one place (two for
//! the discount and the gradient clip, which the PPO and the value-based families both read).

use anyhow::{bail, Result};

/// Old flat key -> where it lives now (`table.key`).
const MOVED: &[(&str, &[&str])] = &[
    ("threads", &["run.threads"]),
    ("update_threads", &["run.update_threads"]),
    ("device", &["run.device"]),
    ("workers", &["run.workers"]),
    ("worker_timeout_s", &["run.worker_timeout_s"]),
    ("max_worker_losses", &["run.max_worker_losses"]),
    ("checkpoint_interval", &["run.checkpoint_interval"]),
    ("eval_both", &["run.eval_both"]),
    ("gamma", &["ppo.gamma", "q.gamma"]),
    ("max_grad_norm", &["ppo.max_grad_norm", "q.max_grad_norm"]),
    ("gae_lambda", &["ppo.gae_lambda"]),
    ("clip", &["ppo.clip"]),
    ("epochs", &["ppo.epochs"]),
    ("minibatches", &["ppo.minibatches"]),
    ("chunk_length", &["ppo.chunk_length"]),
    ("entropy_coef", &["ppo.entropy_coef"]),
    ("value_coef", &["ppo.value_coef"]),
    ("huber_delta", &["ppo.huber_delta"]),
    ("value_clip", &["ppo.value_clip"]),
    ("value_norm", &["ppo.value_norm"]),
    ("bootstrap_truncated", &["ppo.bootstrap_truncated"]),
    ("actor_lr", &["ppo.actor_lr"]),
    ("critic_lr", &["ppo.critic_lr"]),
    ("adam_eps", &["ppo.adam_eps"]),
    ("lr_anneal", &["ppo.lr_anneal"]),
    ("critic_hidden", &["ppo.critic_hidden"]),
    ("init", &["ppo.init"]),
    ("activation", &["ppo.activation"]),
    ("input_norm", &["ppo.input_norm"]),
    ("layer_norm", &["ppo.layer_norm"]),
    ("collect", &["ppo.collect"]),
    ("proximal", &["ppo.proximal"]),
    ("vq_preset", &["vq.preset"]),
    ("vq_lr", &["vq.lr"]),
    ("vq_weight_decay", &["vq.weight_decay"]),
    ("codebook_size", &["vq.codebook_size"]),
    ("embedding_dim", &["vq.embedding_dim"]),
    ("context_length", &["vq.context_length"]),
    ("attention_heads", &["vq.attention_heads"]),
    ("vq_beta", &["vq.beta"]),
    ("poincare_coef", &["vq.poincare_coef"]),
    ("poincare_form", &["vq.poincare_form"]),
    ("snapshot_buffer", &["vq.snapshot_buffer"]),
    ("rl_grad_to_codebook", &["vq.rl_grad_to_codebook"]),
    ("vq_predict_steps", &["vq.predict_steps"]),
    ("vq_predict_end", &["vq.predict_end"]),
    ("vq_restart_unused", &["vq.restart_unused"]),
    ("vq_space", &["vq.space"]),
    ("vq_radius", &["vq.radius"]),
    ("codebook_update", &["vq.codebook_update"]),
    ("vq_ema_decay", &["vq.ema_decay"]),
    ("vq_init", &["vq.init"]),
    ("vq_dead_share", &["vq.dead_share"]),
    ("vq_usage_coef", &["vq.usage_coef"]),
    ("vq_split_coef", &["vq.split_coef"]),
    ("vq_consistency_coef", &["vq.consistency_coef"]),
    ("vq_temperature", &["vq.temperature"]),
    ("vq_token", &["vq.token"]),
    ("vq_policy_input", &["vq.policy_input"]),
    ("group_window", &["vq.group_window"]),
    ("gcp_hidden", &["gcp.hidden"]),
    ("ggp_hidden", &["ggp.hidden"]),
    ("ggp_head_hidden", &["ggp.head_hidden"]),
    ("ggp_team_groups", &["ggp.team_groups"]),
    ("combine", &["cos.combine"]),
    ("jump", &["cos.jump"]),
    ("jump_ramp", &["cos.jump_ramp"]),
    ("q_lr", &["q.lr"]),
    ("buffer_episodes", &["q.buffer_episodes"]),
    ("batch_episodes", &["q.batch_episodes"]),
    ("train_every_episodes", &["q.train_every_episodes"]),
    ("target_update_episodes", &["q.target_update_episodes"]),
    ("epsilon_start", &["q.epsilon_start"]),
    ("epsilon_finish", &["q.epsilon_finish"]),
    ("epsilon_anneal_steps", &["q.epsilon_anneal_steps"]),
    ("double_q", &["q.double_q"]),
    ("td_lambda", &["q.td_lambda"]),
    ("q_hidden", &["q.hidden"]),
    ("mixer_embed", &["mixer.embed"]),
    ("hypernet_hidden", &["mixer.hypernet_hidden"]),
    ("roma_latent_dim", &["roma.latent_dim"]),
    ("roma_hidden", &["roma.hidden"]),
    ("roma_var_floor", &["roma.var_floor"]),
    ("roma_entropy_weight", &["roma.entropy_weight"]),
    ("roma_kl_weight", &["roma.kl_weight"]),
    ("roma_dis_weight", &["roma.dis_weight"]),
    ("roma_soft_constraint_weight", &["roma.soft_constraint_weight"]),
    ("rode_role_clusters", &["rode.role_clusters"]),
    ("rode_role_interval", &["rode.role_interval"]),
    ("rode_action_latent", &["rode.action_latent"]),
    ("rode_state_latent", &["rode.state_latent"]),
    ("rode_pretrain_steps", &["rode.pretrain_steps"]),
    ("rode_epsilon_anneal_steps", &["rode.epsilon_anneal_steps"]),
    ("rode_target_actions", &["rode.target_actions"]),
    ("ddpg_lr", &["ddpg.lr"]),
    ("ddpg_gamma", &["ddpg.gamma"]),
    ("ddpg_tau", &["ddpg.tau"]),
    ("ddpg_buffer_steps", &["ddpg.buffer_steps"]),
    ("ddpg_batch", &["ddpg.batch"]),
    ("ddpg_train_every_steps", &["ddpg.train_every_steps"]),
    ("ddpg_warmup_steps", &["ddpg.warmup_steps"]),
    ("ddpg_hidden", &["ddpg.hidden"]),
    ("ddpg_max_grad_norm", &["ddpg.max_grad_norm"]),
    ("ddpg_shared", &["ddpg.shared"]),
    ("ddpg_actor", &["ddpg.actor"]),
    ("ddpg_standardise_rewards", &["ddpg.standardise_rewards"]),
    ("noise_start", &["ddpg.noise_start"]),
    ("noise_finish", &["ddpg.noise_finish"]),
    ("noise_anneal_steps", &["ddpg.noise_anneal_steps"]),
    ("td3_target_noise", &["td3.target_noise"]),
    ("td3_noise_clip", &["td3.noise_clip"]),
    ("td3_policy_delay", &["td3.policy_delay"]),
];

/// Where an old flat key lives now, if it moved.
pub fn moved(key: &str) -> Option<&'static [&'static str]> {
    MOVED.iter().find(|(old, _)| *old == key).map(|(_, new)| *new)
}

/// Every old flat key that moved.
#[cfg(test)]
pub fn old_keys() -> impl Iterator<Item = &'static str> {
    MOVED.iter().map(|(old, _)| *old)
}

/// Moves the flat keys of a `[train]` table into their nested tables, in place. A key given in
/// both forms is an error that names both.
pub fn nest(train: &mut toml::Table) -> Result<()> {
    let flat: Vec<String> = train.keys().filter(|k| moved(k).is_some()).cloned().collect();
    for old in flat {
        let value = train.remove(&old).expect("listed above");
        for path in moved(&old).expect("listed above") {
            let (table, key) = path.split_once('.').expect("a nested path");
            let entry = train.entry(table.to_string()).or_insert_with(|| toml::Value::Table(toml::Table::new()));
            let Some(nested) = entry.as_table_mut() else {
                bail!("train.{table} = {entry}: must be a table ([train.{table}])")
            };
            if nested.contains_key(key) {
                bail!("train.{old} and train.{path} both set: keep one (train.{path} is the current name)");
            }
            nested.insert(key.to_string(), value.clone());
        }
    }
    Ok(())
}
