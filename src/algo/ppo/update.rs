//! The update: PPO with a clipped ratio on the combined policy, a clipped Huber value loss on
//! normalised targets, an entropy bonus and per-network gradient-norm clipping, over epochs of
//! shuffled minibatches of sequence chunks; then (or, with `rl_grad_to_codebook`, together) the
//! VQGC losses with their own optimiser. With more than one update thread, the VQGC's own
//! epochs run on a second thread beside the first half of the PPO epochs.

use tch::{Kind, Tensor};

use super::group_stats::UpdateGroups;
use super::settings::Proximal;
use super::{gae, policy::Policy, vq::codebook_usage, vq::Vqgc};
use crate::algo::family::Actor;
use crate::algo::rollout::Rollout;
use crate::algo::stats::Metrics;
use crate::config::TrainConfig;
use crate::nn::{optim::Adam, value_norm::ValueNorm};

pub struct Optimisers {
    pub actor: Adam,
    pub critic: Adam,
    pub vq: Option<Adam>,
}

impl Optimisers {
    /// Every learning rate at `fraction` of its configured value (`TrainConfig::lr_fraction`).
    pub fn scale_learning_rates(&mut self, config: &TrainConfig, fraction: f64) {
        self.actor.lr = config.ppo.actor_lr * fraction;
        self.critic.lr = config.ppo.critic_lr * fraction;
        if let Some(vq) = self.vq.as_mut() {
            vq.lr = config.vq.lr * fraction;
        }
    }
}

/// The PPO family's averages over an update (their columns: [`PpoStats::metrics`]).
#[derive(Clone, Debug, Default)]
pub struct PpoStats {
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
}

impl PpoStats {
    /// The columns of `train.csv` this update fills: the PPO losses and diagnostics, the VQ
    /// module's and the groups' where the policy has one, the GCP's share where it has a GCP.
    pub fn metrics(&self, policy: &Policy, gcp_weight: f64) -> Metrics {
        let mut m = Metrics::new();
        m.push_guarded("policy_loss", self.policy_loss);
        m.push_guarded("value_loss", self.value_loss);
        m.push_guarded("entropy", self.entropy);
        m.push("approx_kl", self.approx_kl);
        m.push("clip_fraction", self.clip_fraction);
        m.push("explained_variance", self.explained_variance);
        m.push_guarded("grad_norm_actor", self.grad_norm_actor);
        m.push_guarded("grad_norm_critic", self.grad_norm_critic);
        let vq = policy.vq.is_some();
        if vq {
            m.push_guarded("vq_loss", self.vq_loss);
            m.push("recon_loss", self.recon_loss);
            m.push("commit_loss", self.commit_loss);
            m.push("poincare_loss", self.poincare_loss);
            m.push("codebook_usage", self.codebook_usage);
            m.push("codebook_perplexity", self.codebook_perplexity);
            m.push("usage_loss", self.usage_loss);
            m.push("split_loss", self.split_loss);
            m.push("consistency_loss", self.consistency_loss);
            m.push("vq_restarts", self.vq_restarts);
            let groups = self.groups.as_ref();
            m.push("group_shares", groups.map(|g| spaced(&g.shares)));
            m.push("entry_shift", groups.map(|g| spaced(&g.entry_shift)));
            m.push("z_spread", groups.map(|g| g.z_spread));
            m.push("entry_gap_min", groups.map(|g| g.entry_gap_min));
            m.push("one_group_share", groups.map(|g| g.one_group_share));
            m.push("group_keep_rate", groups.map(|g| g.group_keep_rate));
        }
        if policy.has_gcp() {
            m.push("gcp_active", gcp_weight > 0.0);
            m.push("gcp_weight", gcp_weight);
        }
        if vq {
            m.push("vq_update_s", self.vq_update_s);
        }
        m
    }
}

/// Numbers in one CSV field, space-separated.
fn spaced(values: &[f64]) -> String {
    values.iter().map(|v| format!("{v:.4}")).collect::<Vec<_>>().join(" ")
}

/// The clipped surrogate, `-mean(w min(r A, clip(r, 1 - eps, 1 + eps) A))` with `r = pi /
/// pi_anchor`, with the approximate KL `mean((r - 1) - log r)` and the fraction of clipped
/// ratios. `weights` none: `w = 1` (PPO, the anchor the behaviour policy); some: the decoupled
/// form's `w = pi_prox / pi_behaviour` with the proximal policy as the anchor.
pub fn clipped_surrogate(
    log_probs: &Tensor,
    anchor_log_probs: &Tensor,
    advantages: &Tensor,
    weights: Option<&Tensor>,
    clip: f64,
) -> (Tensor, f64, f64) {
    let log_ratio = log_probs - anchor_log_probs;
    let ratio = log_ratio.exp();
    let mut surrogate = (&ratio * advantages).min_other(&(ratio.clamp(1.0 - clip, 1.0 + clip) * advantages));
    if let Some(weights) = weights {
        surrogate *= weights;
    }
    let approx_kl = tch::no_grad(|| ((&ratio - 1.0) - &log_ratio).mean(Kind::Float).double_value(&[]));
    let clipped =
        tch::no_grad(|| (&ratio - 1.0).abs().gt(clip).to_kind(Kind::Float).mean(Kind::Float).double_value(&[]));
    (-surrogate.mean(Kind::Float), approx_kl, clipped)
}

/// Huber loss, elementwise.
fn huber(error: &Tensor, delta: f64) -> Tensor {
    let abs = error.abs();
    let quadratic = abs.clamp_max(delta);
    &quadratic * &quadratic * 0.5 + (abs - &quadratic) * delta
}

/// `max(huber(R - v), huber(R - v_clipped))`, the clipped value loss (everything normalised).
/// `clip = 0` turns the clipping off: `huber(R - v)`.
pub fn clipped_value_loss(values: &Tensor, old_values: &Tensor, targets: &Tensor, clip: f64, delta: f64) -> Tensor {
    if clip <= 0.0 {
        return huber(&(targets - values), delta).mean(Kind::Float);
    }
    let clipped = old_values + (values - old_values).clamp(-clip, clip);
    huber(&(targets - values), delta).max_other(&huber(&(targets - clipped), delta)).mean(Kind::Float)
}

/// `[T, X, ...] -> [L, T / L * X, ...]`: every length-L chunk of every series, time first
/// (chunk k of series x is column `k * X + x`), laid out once per update.
fn chunks(t: &Tensor, length: i64) -> Tensor {
    let size = t.size();
    let (steps, rows) = (size[0], size[1]);
    let mut shape = vec![steps / length, length, rows];
    shape.extend_from_slice(&size[2..]);
    // [T / L, L, X, ...] -> [L, T / L, X, ...]
    let mut order: Vec<i64> = (0..shape.len() as i64).collect();
    order.swap(0, 1);
    let mut out_shape = vec![length, steps / length * rows];
    out_shape.extend_from_slice(&size[2..]);
    t.view(shape.as_slice()).permute(order.as_slice()).contiguous().view(out_shape.as_slice())
}

/// The minibatch's entries `ids` of `t` along `dim` (chunks of chunked data are along 1, giving
/// `[L, M, ...]`); with one minibatch, all of them as they lie (the order of a whole batch does
/// not change its gradient).
fn pick(t: &Tensor, dim: i64, ids: Option<&Tensor>) -> Tensor {
    match ids {
        Some(ids) => t.index_select(dim, ids),
        None => t.shallow_clone(),
    }
}

/// The minibatch's chunks of chunked data.
fn take(chunked: &Tensor, ids: Option<&Tensor>) -> Tensor {
    pick(chunked, 1, ids)
}

/// A fresh order of `n` rows (on `device`) to split into `minibatches`; none for one
/// minibatch, which takes every row as it lies.
fn shuffled(n: i64, minibatches: usize, device: tch::Device) -> Option<Tensor> {
    (minibatches > 1).then(|| Tensor::randperm(n, (Kind::Int64, device)))
}

/// What the PPO epochs read of a rollout: the agents' series cut into chunks of `chunk_length`
/// steps (`[L, chunks, ...]`, see [`chunks`]) and the critic's data, one row per env step
/// (`[T * E, ...]`), with the minibatch sizes of each.
struct Batches {
    obs: Tensor,
    group: Option<Tensor>,
    group_index: Option<Tensor>,
    tokens: Option<Tensor>,
    /// The recurrent state at each chunk's first step.
    hidden: Tensor,
    masks: Tensor,
    actions: Tensor,
    log_probs: Tensor,
    /// With `ppo.proximal = "update"` on a lagged rollout: the log-probabilities of the
    /// rollout's actions under the parameters the update starts from (the clip's anchor).
    proximal_log_probs: Option<Tensor>,
    advantages: Tensor,
    state: Tensor,
    targets: Tensor,
    old_values: Tensor,
    chunks: i64,
    env_rows: i64,
    per_minibatch: i64,
    per_env_minibatch: i64,
}

impl Batches {
    /// The batches of `rollout` with its GAE `advantages` (per env step, normalised here over
    /// the agent rows) and the critic's `targets`.
    fn of(rollout: &Rollout, advantages: &[f32], targets: &[f32], config: &TrainConfig) -> Batches {
        let (t, e, n) = (rollout.steps as i64, rollout.envs as i64, rollout.agents as i64);
        // The rollout lies on the policy's device; what GAE computed on the host goes there once.
        let device = rollout.obs.device();
        let tensor = |v: &[f32]| Tensor::from_slice(v).to_device(device);
        // Per-env series broadcast to the env's agents: [T, E] -> [T, E * N].
        let adv = tensor(advantages).view([t, e]).repeat_interleave_self_int(n, 1, None);
        let adv = (&adv - adv.mean(Kind::Float)) / (adv.std(true) + 1e-8);
        let minibatches = config.ppo.minibatches as i64;
        let l = config.ppo.chunk_length as i64;
        let obs = chunks(&rollout.obs, l);
        let total_chunks = obs.size()[1];
        Batches {
            group: rollout.group.as_ref().map(|g| chunks(g, l)),
            group_index: rollout.group_index.as_ref().map(|g| chunks(g, l)),
            tokens: rollout.tokens.as_ref().map(|g| chunks(g, l)),
            hidden: chunks(&rollout.hidden, l).select(0, 0),
            masks: chunks(&rollout.masks, l),
            actions: chunks(&rollout.actions, l),
            log_probs: chunks(&rollout.log_probs, l),
            proximal_log_probs: None,
            advantages: chunks(&adv, l),
            obs,
            state: rollout.state.flatten(0, 1),
            targets: tensor(targets),
            old_values: tensor(&rollout.values_raw),
            chunks: total_chunks,
            env_rows: t * e,
            per_minibatch: total_chunks / minibatches,
            per_env_minibatch: t * e / minibatches,
        }
    }
}

/// The groups the policy takes for chunked tokens `[L, rows, c, token]` under the VQ module's
/// current codebook, `[L, rows, D]` (with `rl_grad_to_codebook`, in place of the recorded ones).
fn codebook_groups(vq: &Vqgc, tokens: &Tensor) -> Tensor {
    let (steps, rows) = (tokens.size()[0], tokens.size()[1]);
    vq.policy_embedding(&vq.forward(&tokens.flatten(0, 1)), true).view([steps, rows, -1])
}

/// The log-probabilities of the rollout's actions under the parameters as the update starts
/// (decoupled PPO's proximal policy), every chunk in one pass without gradients; the groups as
/// the minibatch steps will take them (the current codebook's with `joint_vq`, else the
/// recorded ones), the VQ module left as it is.
fn proximal_log_probs(policy: &Policy, batches: &Batches, joint_vq: bool, gcp_weight: f64) -> anyhow::Result<Tensor> {
    tch::no_grad(|| {
        let group = match (&policy.vq, joint_vq) {
            (Some(vq), true) => Some(codebook_groups(vq, batches.tokens.as_ref().expect("VQ variants record tokens"))),
            _ => batches.group.as_ref().map(Tensor::shallow_clone),
        };
        let (log_probs, _) = policy.evaluate_chunk(
            &batches.obs,
            group.as_ref(),
            batches.group_index.as_ref(),
            &batches.hidden,
            &batches.masks,
            &batches.actions,
            gcp_weight,
        )?;
        Ok(log_probs.detach())
    })
}

/// One minibatch step of the PPO loss: the chunks `ids` (all when none) for the actor, the env
/// rows `env_ids` for the critic. With `joint_vq` the VQ module's losses join the loss and the
/// groups come from its current codebook; otherwise the groups are the ones the rollout recorded.
#[allow(clippy::too_many_arguments)]
fn minibatch_step(
    policy: &Policy,
    opt: &mut Optimisers,
    stats: &mut PpoStats,
    batches: &Batches,
    ids: Option<&Tensor>,
    env_ids: Option<&Tensor>,
    joint_vq: bool,
    gcp_weight: f64,
    config: &TrainConfig,
) -> anyhow::Result<()> {
    let rows = |t: &Tensor| pick(t, 0, env_ids);
    let mut vq_total = None;
    let group = match (&policy.vq, joint_vq) {
        (Some(vq), true) => {
            let tokens = take(batches.tokens.as_ref().expect("VQ variants record tokens"), ids);
            let losses = vq.losses(&tokens.flatten(0, 1), None);
            stats.vq_restarts += vq.ema_step(&losses) as u64;
            record_vq(stats, &losses);
            vq_total = Some(losses.total);
            Some(codebook_groups(vq, &tokens))
        }
        _ => batches.group.as_ref().map(|g| take(g, ids)),
    };
    let group_index = batches.group_index.as_ref().map(|g| take(g, ids));
    let (log_probs, entropy) = policy.evaluate_chunk(
        &take(&batches.obs, ids),
        group.as_ref(),
        group_index.as_ref(),
        &pick(&batches.hidden, 0, ids),
        &take(&batches.masks, ids),
        &take(&batches.actions, ids),
        gcp_weight,
    )?;
    let behaviour = take(&batches.log_probs, ids);
    let advantages = take(&batches.advantages, ids);
    let (policy_loss, approx_kl, clip_fraction) = match &batches.proximal_log_probs {
        None => clipped_surrogate(&log_probs, &behaviour, &advantages, None, config.ppo.clip),
        Some(proximal) => {
            let proximal = take(proximal, ids);
            let weights = (&proximal - &behaviour).exp();
            clipped_surrogate(&log_probs, &proximal, &advantages, Some(&weights), config.ppo.clip)
        }
    };
    // The critic sees one state per environment: its minibatch is its own shuffled share of
    // the rollout's env steps (no row repeated per agent).
    let values = policy.value(&rows(&batches.state));
    let value_loss = clipped_value_loss(
        &values,
        &rows(&batches.old_values),
        &rows(&batches.targets),
        config.ppo.value_clip,
        config.ppo.huber_delta,
    );
    let entropy = entropy.mean(Kind::Float);
    let mut loss = &policy_loss - &entropy * config.ppo.entropy_coef + &value_loss * config.ppo.value_coef;
    if let Some(vq_total) = vq_total {
        loss += vq_total;
    }
    opt.actor.zero_grad();
    opt.critic.zero_grad();
    if let Some(vq_opt) = opt.vq.as_mut() {
        vq_opt.zero_grad();
    }
    loss.backward();
    stats.grad_norm_actor += opt.actor.clip_and_step(config.ppo.max_grad_norm);
    stats.grad_norm_critic += opt.critic.clip_and_step(config.ppo.max_grad_norm);
    if joint_vq {
        opt.vq.as_mut().expect("a VQ optimiser").clip_and_step(config.ppo.max_grad_norm);
    }
    stats.policy_loss += policy_loss.double_value(&[]);
    stats.value_loss += value_loss.double_value(&[]);
    stats.entropy += entropy.double_value(&[]);
    stats.approx_kl += approx_kl;
    stats.clip_fraction += clip_fraction;
    Ok(())
}

/// One PPO update (and the VQGC update) on a rollout. `value_norm` is updated with the returns.
/// In order: GAE and the critic's targets, the batches, every shuffle drawn, the PPO epochs
/// (with the VQ module's own epochs after them or beside them), the means, the group measures.
pub fn update(
    policy: &mut Policy,
    opt: &mut Optimisers,
    rollout: &Rollout,
    value_norm: Option<&mut ValueNorm>,
    config: &TrainConfig,
) -> anyhow::Result<PpoStats> {
    let (advantages, returns) = gae::gae(
        &rollout.rewards,
        &rollout.values,
        &rollout.next_values,
        &rollout.dones,
        rollout.envs,
        config.ppo.gamma as f32,
        config.ppo.gae_lambda as f32,
    );
    let explained_variance = explained_variance(&rollout.values, &returns);
    let targets: Vec<f32> = match value_norm {
        Some(norm) => {
            norm.update(&returns);
            returns.iter().map(|&r| norm.normalize(r)).collect()
        }
        None => returns.clone(),
    };
    let mut batches = Batches::of(rollout, &advantages, &targets, config);
    let device = rollout.obs.device();
    let minibatches = config.ppo.minibatches;
    let joint_vq = config.vq.rl_grad_to_codebook && policy.vq.is_some();
    if rollout.policy_lag > 0 && config.ppo.proximal == Proximal::Update {
        batches.proximal_log_probs = Some(proximal_log_probs(policy, &batches, joint_vq, rollout.gcp_weight)?);
    }

    if let Some(vq) = policy.vq.as_mut() {
        let tokens = rollout.tokens.as_ref().expect("VQ variants record tokens").flatten(0, 1);
        let rows_per_step = tokens.size()[0] / minibatches as i64;
        vq.initialise_from(&tokens, rows_per_step);
    }
    let entries_before = policy.vq.as_ref().map(|vq| tch::no_grad(|| vq.entries().detach().copy()));
    // Every shuffle drawn up front, the PPO epochs' and then the VQ epochs', in the order the
    // two loops would draw them one after the other: the generator is process-wide, so this
    // keeps the draws the same whether the VQ epochs run after the PPO epochs or beside them.
    let ppo_orders: Vec<(Option<Tensor>, Option<Tensor>)> = (0..config.ppo.epochs)
        .map(|_| (shuffled(batches.chunks, minibatches, device), shuffled(batches.env_rows, minibatches, device)))
        .collect();
    let vq_data = policy.vq.as_ref().filter(|_| !joint_vq).zip(rollout.tokens.as_ref()).map(|(vq, tokens)| {
        // Predicting an episode's end needs the episode whole: the rollout is then one chunk.
        let chunk = if vq.settings.predict_end { tokens.size()[0] } else { config.ppo.chunk_length as i64 };
        let agents = rollout.agents as i64;
        VqData::of(tokens, &rollout.masks, vq.settings.time_layout(), chunk, agents)
    });
    let vq_orders: Vec<Option<Tensor>> = match &vq_data {
        Some(data) => (0..config.ppo.epochs).map(|_| shuffled(data.units(), minibatches, device)).collect(),
        None => Vec::new(),
    };

    // The PPO epochs; `before_step` is told each minibatch step's number before it is taken.
    // Returns the steps taken.
    let ppo_epochs =
        |policy: &Policy, opt: &mut Optimisers, stats: &mut PpoStats, before_step: &mut dyn FnMut(usize)| {
            let mut step = 0;
            for (order, env_order) in &ppo_orders {
                for m in 0..minibatches as i64 {
                    before_step(step);
                    step += 1;
                    let ids = order.as_ref().map(|o| o.narrow(0, m * batches.per_minibatch, batches.per_minibatch));
                    let env_ids = env_order
                        .as_ref()
                        .map(|o| o.narrow(0, m * batches.per_env_minibatch, batches.per_env_minibatch));
                    let gcp_weight = rollout.gcp_weight;
                    minibatch_step(
                        policy,
                        opt,
                        stats,
                        &batches,
                        ids.as_ref(),
                        env_ids.as_ref(),
                        joint_vq,
                        gcp_weight,
                        config,
                    )?;
                }
            }
            anyhow::Ok(step as f64)
        };

    let mut stats = PpoStats { explained_variance, ..Default::default() };
    let threads = config.run.update_thread_count();
    let (count, vq_stats) = match vq_data {
        // The VQ module's own epochs read nothing the PPO epochs write (these take the groups
        // the rollout recorded), so with cores to spare they run beside the first half of the
        // PPO's minibatch steps, each side on one core; the second half then takes every core.
        // The switch falls at a fixed step, not when the VQ side happens to finish, so the
        // update is the same on every run with this thread count (a different number of
        // threads rounds differently, as it always did). Half: the VQ epochs cost about a third
        // to a half of the PPO epochs on one core (dcn-4, 3vs1), so neither side waits long.
        Some(tokens) if threads > 1 => {
            let vq = policy.vq.take().expect("VQ tokens come with a VQ module");
            let mut vq_opt = opt.vq.take().expect("a VQ optimiser");
            let split = config.ppo.epochs * minibatches / 2;
            let (count, (vq_back, vq_opt_back, vq_stats)) = std::thread::scope(|scope| {
                let mut beside = Some(scope.spawn(move || {
                    tch::set_num_threads(1);
                    let vq_stats = train_vq(&vq, &mut vq_opt, &tokens, vq_orders, config);
                    (vq, vq_opt, vq_stats)
                }));
                let mut vq_side = None;
                let mut join_and_widen = || {
                    if let Some(handle) = beside.take() {
                        vq_side = Some(handle.join().unwrap_or_else(|panic| std::panic::resume_unwind(panic)));
                        tch::set_num_threads(threads as i32);
                    }
                };
                tch::set_num_threads(1);
                let count = ppo_epochs(policy, opt, &mut stats, &mut |step| {
                    if step == split {
                        join_and_widen();
                    }
                });
                join_and_widen();
                (count, vq_side.expect("the VQ side joined"))
            });
            policy.vq = Some(vq_back);
            opt.vq = Some(vq_opt_back);
            (count?, Some(vq_stats))
        }
        Some(tokens) => {
            let count = ppo_epochs(policy, opt, &mut stats, &mut |_| {})?;
            let vq = policy.vq.as_ref().expect("VQ tokens come with a VQ module");
            (count, Some(train_vq(vq, opt.vq.as_mut().expect("a VQ optimiser"), &tokens, vq_orders, config)))
        }
        None => (ppo_epochs(policy, opt, &mut stats, &mut |_| {})?, None),
    };
    average(&mut stats, count, vq_stats, joint_vq);
    if let Some(before) = &entries_before {
        measure_groups(policy, rollout, before, &mut stats, config);
    }
    Ok(stats)
}

/// The update's means: the PPO losses over its `count` minibatch steps, and the VQ module's
/// from its own epochs (`vq_stats`) or, with `joint_vq`, over the PPO steps that summed them.
fn average(stats: &mut PpoStats, count: f64, vq_stats: Option<PpoStats>, joint_vq: bool) {
    match vq_stats {
        Some(vq) => {
            stats.vq_loss = vq.vq_loss;
            stats.recon_loss = vq.recon_loss;
            stats.commit_loss = vq.commit_loss;
            stats.poincare_loss = vq.poincare_loss;
            stats.usage_loss = vq.usage_loss;
            stats.split_loss = vq.split_loss;
            stats.consistency_loss = vq.consistency_loss;
            stats.vq_restarts = vq.vq_restarts;
            stats.vq_update_s = vq.vq_update_s;
        }
        None if joint_vq => {
            for v in vq_means(stats) {
                *v /= count;
            }
        }
        None => {}
    }
    for v in [
        &mut stats.policy_loss,
        &mut stats.value_loss,
        &mut stats.entropy,
        &mut stats.approx_kl,
        &mut stats.clip_fraction,
        &mut stats.grad_norm_actor,
        &mut stats.grad_norm_critic,
    ] {
        *v /= count;
    }
}

/// After the epochs (VQ variants): unused entries restarted where asked, the codebook's
/// snapshot kept for `L_P`, and what the rollout's groups and the codebook's move were
/// (`entries_before`: the entries as the update found them).
fn measure_groups(
    policy: &mut Policy,
    rollout: &Rollout,
    entries_before: &Tensor,
    stats: &mut PpoStats,
    config: &TrainConfig,
) {
    let (Some(vq), Some(tokens)) = (policy.vq.as_mut(), rollout.tokens.as_ref()) else { return };
    let index = rollout.group_index.as_ref().expect("VQ variants record indices");
    if config.vq.restart_unused {
        stats.vq_restarts += vq.restart_unused(index, &tokens.flatten(0, 1)) as u64;
    }
    vq.push_snapshot();
    (stats.codebook_usage, stats.codebook_perplexity) = codebook_usage(index, vq.shape.entries);
    let agents = rollout.agents as i64;
    stats.groups = Some(super::group_stats::of_update(vq, tokens, index, &rollout.masks, agents, entries_before));
}

/// The VQ losses an update averages over its steps.
fn vq_means(stats: &mut PpoStats) -> [&mut f64; 7] {
    [
        &mut stats.vq_loss,
        &mut stats.recon_loss,
        &mut stats.commit_loss,
        &mut stats.poincare_loss,
        &mut stats.usage_loss,
        &mut stats.split_loss,
        &mut stats.consistency_loss,
    ]
}

fn record_vq(stats: &mut PpoStats, losses: &super::vq::VqLosses) {
    stats.vq_loss += losses.total.double_value(&[]);
    stats.recon_loss += losses.recon;
    stats.commit_loss += losses.commit;
    stats.poincare_loss += losses.poincare;
    stats.usage_loss += losses.usage;
    stats.split_loss += losses.split;
    stats.consistency_loss += losses.consistency;
}

/// What the VQ module's own epochs train on: token windows as rows in any order (without the
/// assignment terms), or, with them, whole env-steps in chunks of consecutive steps, so that a
/// minibatch holds every agent of each of its steps and each agent's next step.
enum VqData {
    Rows(Tensor),
    /// `tokens [T / L, L, B, c, token]`, `masks [T / L, L, B]`, with `agents` rows per env-step.
    Chunks {
        tokens: Tensor,
        masks: Tensor,
        agents: i64,
    },
}

impl VqData {
    fn of(tokens: &Tensor, masks: &Tensor, structured: bool, chunk: i64, agents: i64) -> VqData {
        if !structured {
            return VqData::Rows(tokens.flatten(0, 1));
        }
        let size = tokens.size();
        let (t, b) = (size[0], size[1]);
        let mut shape = vec![t / chunk, chunk];
        shape.extend_from_slice(&size[1..]);
        VqData::Chunks { tokens: tokens.view(shape.as_slice()), masks: masks.view([t / chunk, chunk, b]), agents }
    }

    /// What a minibatch order shuffles: rows, or chunks.
    fn units(&self) -> i64 {
        match self {
            VqData::Rows(tokens) | VqData::Chunks { tokens, .. } => tokens.size()[0],
        }
    }

    /// The losses of the minibatch of `ids` (of [`VqData::units`]; none: all of them).
    fn losses(&self, vq: &super::vq::Vqgc, ids: Option<&Tensor>) -> super::vq::VqLosses {
        match self {
            VqData::Rows(tokens) => vq.losses(&pick(tokens, 0, ids), None),
            VqData::Chunks { tokens, masks, agents } => {
                // [m, L, B, ...] -> [L, m * B, ...]: time first, every chunk's rows side by side.
                let time_first = |t: &Tensor| {
                    let t = pick(t, 0, ids).transpose(0, 1);
                    let size = t.size();
                    let mut shape = vec![size[0], size[1] * size[2]];
                    shape.extend_from_slice(&size[3..]);
                    t.contiguous().view(shape.as_slice())
                };
                let (tokens, masks) = (time_first(tokens), time_first(masks));
                let steps = tokens.size()[0];
                let layout = super::vq::Layout { steps, agents: *agents, masks: &masks };
                vq.losses(&tokens.flatten(0, 1), Some(&layout))
            }
        }
    }
}

/// The VQGC's own update: one pass of `minibatches` minibatches of its data per order in
/// `orders` (drawn by the caller; none: all of it as it lies), each step followed by the EMA
/// codebook's. Returns its averaged losses, its restarts and its time (`vq_update_s`).
fn train_vq(
    vq: &super::vq::Vqgc,
    opt: &mut Adam,
    data: &VqData,
    orders: Vec<Option<Tensor>>,
    config: &TrainConfig,
) -> PpoStats {
    let started = std::time::Instant::now();
    let mut stats = PpoStats::default();
    let per = data.units() / config.ppo.minibatches as i64;
    let mut count = 0.0;
    for order in &orders {
        for m in 0..config.ppo.minibatches as i64 {
            let ids = order.as_ref().map(|o| o.narrow(0, m * per, per));
            let losses = data.losses(vq, ids.as_ref());
            opt.zero_grad();
            losses.total.backward();
            opt.clip_and_step(config.ppo.max_grad_norm);
            stats.vq_restarts += vq.ema_step(&losses) as u64;
            record_vq(&mut stats, &losses);
            count += 1.0;
        }
    }
    for v in vq_means(&mut stats) {
        *v /= count;
    }
    stats.vq_update_s = started.elapsed().as_secs_f64();
    stats
}

/// `1 - Var(returns - values) / Var(returns)`.
pub fn explained_variance(values: &[f32], returns: &[f32]) -> f64 {
    let n = returns.len() as f64;
    let var = |xs: &[f64]| {
        let m = xs.iter().sum::<f64>() / n;
        xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / n
    };
    let r: Vec<f64> = returns.iter().map(|&x| x as f64).collect();
    let residual: Vec<f64> = returns.iter().zip(values).map(|(&r, &v)| (r - v) as f64).collect();
    let var_r = var(&r);
    if var_r < 1e-12 {
        return f64::NAN;
    }
    1.0 - var(&residual) / var_r
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every variable of a learner, by name, in name order.
    type Named = Vec<(String, Tensor)>;

    /// CoS from one seed and rollout, updated once with one update thread (the VQ epochs after
    /// the PPO epochs) or with more (beside them): the variables before and after, the update's
    /// stats, and whether the VQ module and its optimiser are back in place.
    fn cos_update(update_threads: usize) -> (Named, Named, PpoStats, bool) {
        let config = {
            let mut c = TrainConfig { variant: crate::config::Variant::Cos, ..Default::default() };
            c.cos.jump = 0.0;
            c.ppo.epochs = 4;
            c.ppo.minibatches = 2;
            c.run.update_threads = update_threads;
            c
        };
        one_update(&config, 0)
    }

    /// One update of a fresh learner on a `dcn-2` rollout, as the run loop makes it at `step`.
    fn one_update(config: &TrainConfig, step: u64) -> (Named, Named, PpoStats, bool) {
        one_update_of(config, step, |rollout| rollout)
    }

    /// [`one_update`] on the rollout as `prepare` leaves it.
    fn one_update_of(
        config: &TrainConfig,
        step: u64,
        prepare: impl FnOnce(Rollout) -> Rollout,
    ) -> (Named, Named, PpoStats, bool) {
        use crate::algo::family::Actor;
        use crate::{seeding::Stream, train::rollout::Runner};
        let scenario = crate::scenario::Scenario::load("dcn-2").unwrap();
        // One thread while collecting, so that both runs collect the same rollout to the bit.
        tch::set_num_threads(1);
        tch::manual_seed(11);
        let env = crate::train::make_env(&scenario, 4, 0, Stream::Env, &Default::default()).unwrap();
        let vs = tch::nn::VarStore::new(tch::Device::Cpu);
        let mut family = super::super::PpoFamily::new(&vs, env.info(), config);
        let mut runner = Runner::new(env, &family.policy, config.vq.context_length as i64).unwrap();
        let acting = family.policy.acting(step, config);
        let (rollout, _) = runner.collect(&family.policy, 40, acting, None, true, None).unwrap();
        let rollout = prepare(rollout);
        let variables = |vs: &tch::nn::VarStore| {
            let mut all: Named = vs.variables().into_iter().map(|(n, t)| (n, t.detach().copy())).collect();
            all.sort_by(|a, b| a.0.cmp(&b.0));
            all
        };
        let before = variables(&vs);
        // What PpoFamily::update does, keeping the family's own averages.
        family.opt.scale_learning_rates(config, config.lr_fraction(step));
        let stats = update(&mut family.policy, &mut family.opt, &rollout, family.value_norm.as_mut(), config).unwrap();
        let vq_back = family.policy.vq.is_some() && family.opt.vq.is_some();
        (before, variables(&vs), stats, vq_back)
    }

    #[test]
    fn an_annealed_update_scales_every_learning_rate_by_the_budget_left() {
        let config = {
            let mut c = TrainConfig { variant: crate::config::Variant::Cos, total_steps: 1000, ..Default::default() };
            c.cos.jump = 0.0;
            c.ppo.epochs = 2;
            c.ppo.lr_anneal = true;
            c
        };
        assert_eq!(config.lr_fraction(0), 1.0);
        assert_eq!(config.lr_fraction(250), 0.75);
        assert_eq!(config.lr_fraction(1000), 0.0);
        assert_eq!(config.lr_fraction(1500), 0.0, "a run past its budget does not climb back");
        assert_eq!(
            {
                let mut c = config.clone();
                c.ppo.lr_anneal = false;
                c
            }
            .lr_fraction(1000),
            1.0
        );
        // The codebook is set from the first rollout's data, not by a learning step.
        let by_adam = |name: &str| !name.contains("codebook") && !name.contains("initialised");
        // Both lists hold the same variables in name order.
        let moved = |before: &Named, after: &Named, prefix: &str| {
            let pairs: Vec<_> =
                before.iter().zip(after).filter(|((n, _), _)| n.starts_with(prefix) && by_adam(n)).collect();
            assert!(!pairs.is_empty(), "no {prefix} parameters");
            pairs.iter().any(|((_, x), (_, y))| !x.equal(y))
        };
        // At the start every network learns; with the budget spent, no Adam step moves anything.
        let (before, after, _, _) = one_update(&config, 0);
        for prefix in ["actor.", "critic.", "vq."] {
            assert!(moved(&before, &after, prefix), "{prefix} did not learn at the start");
        }
        let (before, after, stats, _) = one_update(&config, 1000);
        assert!(stats.policy_loss.is_finite());
        for prefix in ["actor.", "critic.", "vq."] {
            assert!(!moved(&before, &after, prefix), "{prefix} moved with its learning rate at 0");
        }
    }

    #[test]
    fn the_vq_epochs_beside_the_ppo_epochs_make_the_same_update() {
        let (before, one, one_stats, _) = cos_update(1);
        let (before_two, two, two_stats, vq_back) = cos_update(2);
        assert!(vq_back, "the VQ module and its optimiser are back in place after the update");
        // With the same thread count, the same update to the bit: the switch to every core
        // falls at a fixed step, whenever the VQ side finishes.
        let (_, two_again, _, _) = cos_update(2);
        for ((name, a), (_, b)) in two.iter().zip(&two_again) {
            assert!(a.equal(b), "{name}: two updates on two threads differ");
        }
        let mut moved_networks = std::collections::BTreeSet::new();
        for (((name, start), (_, a)), ((_, start_two), (_, b))) in
            before.iter().zip(&one).zip(before_two.iter().zip(&two))
        {
            assert!(start.equal(start_two), "{name}: both updates start from the same parameters");
            let moved = (a - start).abs().max().double_value(&[]);
            let apart = (a - b).abs().max().double_value(&[]);
            // Another thread count rounds differently, and Adam carries that over four epochs:
            // far below what the update moves, nowhere near zero.
            assert!(apart <= 0.02 * moved + 1e-6, "{name}: moved {moved:e}, the two updates {apart:e} apart");
            if moved > 0.0 {
                moved_networks.insert(name.split('.').next().unwrap().to_string());
            }
        }
        let want: std::collections::BTreeSet<String> = ["actor", "critic", "vq"].map(String::from).into();
        assert_eq!(moved_networks, want, "every network learned in both updates");
        for (a, b, what) in [
            (one_stats.vq_loss, two_stats.vq_loss, "vq_loss"),
            (one_stats.recon_loss, two_stats.recon_loss, "recon_loss"),
            (one_stats.policy_loss, two_stats.policy_loss, "policy_loss"),
            (one_stats.value_loss, two_stats.value_loss, "value_loss"),
        ] {
            assert!((a - b).abs() <= 1e-3 * a.abs().max(1e-3), "{what}: {a} against {b}");
        }
        assert!(one_stats.vq_update_s > 0.0 && two_stats.vq_update_s > 0.0, "both time the VQ epochs");
    }

    #[test]
    fn the_clipped_surrogate_on_a_hand_made_case() {
        // Ratios 1.5, 0.5, 1.1 with advantages +1, +1, -2 and clip 0.2:
        // min(1.5, 1.2) = 1.2; min(0.5, 0.8) = 0.5; min(-2.2, -2.2) = -2.2. Loss = -(1.2 + 0.5 - 2.2) / 3.
        let old = Tensor::from_slice(&[0.0f32, 0.0, 0.0]);
        let new = Tensor::from_slice(&[1.5f32.ln(), 0.5f32.ln(), 1.1f32.ln()]);
        let adv = Tensor::from_slice(&[1.0f32, 1.0, -2.0]);
        let (loss, kl, clipped) = clipped_surrogate(&new, &old, &adv, None, 0.2);
        assert!((loss.double_value(&[]) - (0.5 / 3.0)).abs() < 1e-6, "{}", loss.double_value(&[]));
        assert!((clipped - 2.0 / 3.0).abs() < 1e-6);
        let want_kl = [1.5f64, 0.5, 1.1].iter().map(|r| (r - 1.0) - r.ln()).sum::<f64>() / 3.0;
        assert!((kl - want_kl).abs() < 1e-6);
        // The gradient flows only where the ratio is not clipped away: d/d logp = -r A / 3 for
        // the unclipped terms (the 0.5 one and the -2 one), 0 for the clipped first.
        let new = new.set_requires_grad(true);
        let (loss, ..) = clipped_surrogate(&new, &old, &adv, None, 0.2);
        let g = Tensor::run_backward(&[loss], &[&new], false, false).pop().unwrap();
        let g = Vec::<f32>::try_from(g).unwrap();
        assert!(g[0].abs() < 1e-7 && (g[1] + 0.5 / 3.0).abs() < 1e-6 && (g[2] - 2.2 / 3.0).abs() < 1e-6, "{g:?}");
    }

    #[test]
    fn the_decoupled_surrogate_weighs_each_sample_by_the_lags_importance_weight() {
        // The hand-made case above, each term weighed by pi_prox / pi_behaviour = 2, 1, 0.5:
        // -(2 * 1.2 + 0.5 - 0.5 * 2.2) / 3. The KL and the clip count are the ratio's alone.
        let prox = Tensor::from_slice(&[0.0f32, 0.0, 0.0]);
        let new = Tensor::from_slice(&[1.5f32.ln(), 0.5f32.ln(), 1.1f32.ln()]);
        let adv = Tensor::from_slice(&[1.0f32, 1.0, -2.0]);
        let weights = Tensor::from_slice(&[2.0f32, 1.0, 0.5]);
        let (loss, kl, clipped) = clipped_surrogate(&new, &prox, &adv, Some(&weights), 0.2);
        assert!((loss.double_value(&[]) + 1.8 / 3.0).abs() < 1e-6, "{}", loss.double_value(&[]));
        let (_, kl_ppo, clipped_ppo) = clipped_surrogate(&new, &prox, &adv, None, 0.2);
        assert_eq!((kl, clipped), (kl_ppo, clipped_ppo));
    }

    #[test]
    fn a_lagged_rollout_is_clipped_around_the_parameters_the_update_starts_from() {
        // MAPPO, one epoch of one minibatch: the statistics are taken before its only step, so
        // the ratio against the update's own parameters is exactly 1. The rollout's stored
        // log-probabilities are moved by +-0.5 (as if an older policy had collected it).
        let mut config = TrainConfig { variant: crate::config::Variant::Mappo, ..Default::default() };
        config.ppo.epochs = 1;
        config.ppo.minibatches = 1;
        let lagged = |lag: u64| {
            move |rollout: Rollout| {
                let shift = Tensor::from_slice(&[0.5f32, -0.5]).repeat([rollout.log_probs.numel() as i64 / 2]);
                let log_probs = &rollout.log_probs + shift.view_as(&rollout.log_probs);
                Rollout { log_probs, policy_lag: lag, ..rollout }
            }
        };
        let stats = |proximal: Proximal, lag: u64| {
            let mut c = config.clone();
            c.ppo.proximal = proximal;
            one_update_of(&c, 0, lagged(lag)).2
        };
        let behaviour = stats(Proximal::Behaviour, 1);
        assert!(behaviour.approx_kl > 0.05 && behaviour.clip_fraction > 0.9, "{behaviour:?}");
        let decoupled = stats(Proximal::Update, 1);
        assert!(decoupled.approx_kl.abs() < 1e-6 && decoupled.clip_fraction == 0.0, "{decoupled:?}");
        assert!((decoupled.policy_loss - behaviour.policy_loss).abs() > 1e-4, "the weights enter the loss");
        // Serially (no lag) there is nothing to correct: the same update either way.
        let serial = stats(Proximal::Update, 0);
        assert_eq!((serial.approx_kl, serial.policy_loss), (behaviour.approx_kl, behaviour.policy_loss));
    }

    #[test]
    fn the_clipped_value_loss_takes_the_worse_of_the_two() {
        let old = Tensor::from_slice(&[0.0f32, 0.0]);
        let new = Tensor::from_slice(&[1.0f32, 0.1]);
        let target = Tensor::from_slice(&[1.0f32, 0.0]);
        // Row 0: unclipped error 0, clipped value 0.2 -> error 0.8 -> 0.32. Row 1: both 0.1 -> 0.005.
        let loss = clipped_value_loss(&new, &old, &target, 0.2, 10.0).double_value(&[]);
        assert!((loss - (0.32 + 0.005) / 2.0).abs() < 1e-6, "{loss}");
        // Beyond delta the Huber loss is linear.
        let big = clipped_value_loss(
            &Tensor::from_slice(&[0.0f32]),
            &Tensor::from_slice(&[0.0f32]),
            &Tensor::from_slice(&[12.0f32]),
            0.2,
            10.0,
        );
        assert!((big.double_value(&[]) - (50.0 + 20.0)).abs() < 1e-4);
        // Clipping off: row 0's unclipped error 0 counts, row 1 as before.
        let unclipped = clipped_value_loss(&new, &old, &target, 0.0, 10.0).double_value(&[]);
        assert!((unclipped - 0.005 / 2.0).abs() < 1e-6, "{unclipped}");
    }

    #[test]
    fn chunks_keep_each_series_in_time_order() {
        // [T = 4, X = 2]: series x has values 10 x + t.
        let t = Tensor::from_slice(&[0.0f32, 10.0, 1.0, 11.0, 2.0, 12.0, 3.0, 13.0]).view([4, 2]);
        let c = chunks(&t, 2);
        assert_eq!(c.size(), vec![2, 4], "time first, then chunks");
        let columns: Vec<Vec<f32>> = (0..4).map(|k| Vec::<f32>::try_from(c.select(1, k)).unwrap()).collect();
        assert_eq!(columns, vec![vec![0.0, 1.0], vec![10.0, 11.0], vec![2.0, 3.0], vec![12.0, 13.0]]);
        let picked = take(&c, Some(&Tensor::from_slice(&[3i64, 0])));
        assert_eq!(Vec::<f32>::try_from(picked.flatten(0, -1)).unwrap(), vec![12.0, 0.0, 13.0, 1.0]);
    }

    #[test]
    fn explained_variance_is_one_for_perfect_values() {
        assert!((explained_variance(&[1.0, 2.0, 3.0], &[1.0, 2.0, 3.0]) - 1.0).abs() < 1e-9);
        assert!(explained_variance(&[0.0, 0.0, 0.0], &[1.0, 2.0, 3.0]).abs() < 1e-9);
    }
}
