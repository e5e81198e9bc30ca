//! The deterministic actor-critic family's update (MADDPG, Lowe et al. 2017; MATD3, its TD3
//! form): the rollout's transitions go into the replay buffer; then, once it holds
//! `ddpg_warmup_steps`, one gradient step per `ddpg_train_every_steps` new transitions. A step
//! moves each agent's centralised critic `Q_i(s, a_1..a_N)` towards `r + gamma (1 - end)
//! Q_i'(s', mu'(o'))`, and each actor along `dQ_i / da_i` at `a_i = mu_i(o_i)` (the others'
//! actions from the buffer); the targets follow softly. MATD3 takes the smaller of twin target
//! critics, smooths the target actions with clipped noise, and updates the actors and targets
//! once per `td3_policy_delay` critic updates. With `ddpg.standardise_rewards` the targets use
//! `(r - mean) / std` under the running statistics of every reward that entered the buffer.

use std::collections::HashMap;

use anyhow::{Context, Result};
use tch::{nn::VarStore, Kind, Tensor};

use super::nets::{joint_with_own, CentralCritic, ContinuousActor};
use super::transitions::{TransitionAssembler, TransitionBuffer, Transitions};
use super::DdpgActor;
use crate::algo::replay_family::ReplayLearner;
use crate::algo::rollout::Rollout;
use crate::algo::stats::Metrics;
use crate::config::{TrainConfig, Variant};
use crate::env::EnvInfo;
use crate::nn::optim::Adam;
use crate::nn::running_stats::RunningMeanStd;

/// MADDPG's actor loss adds this much of the mean squared output of the actor network (its
/// code's `p_reg`: the pre-activations, and a Gaussian actor's log-stds).
const PREACTIVATION_PENALTY: f64 = 1e-3;

pub struct DdpgLearner {
    /// The online critics (one; two, the twins, for MATD3), `ddpg.critic.K.*` in the learner's store.
    critics: Vec<CentralCritic>,
    /// The target actors and critics: a store of their own with the same names.
    target_vs: VarStore,
    target_actor: ContinuousActor,
    target_critics: Vec<CentralCritic>,
    pub actor_opt: Adam,
    pub critic_opt: Adam,
    assembler: TransitionAssembler,
    pub buffer: TransitionBuffer,
    /// Transitions put into the buffer since the run began (the update schedule counts these).
    pub steps_seen: u64,
    /// Critic updates since the run began (MATD3's delay counts these).
    pub critic_updates: u64,
    /// The statistics of every reward put into the buffer, and whether the targets read them
    /// (`ddpg.standardise_rewards`).
    pub reward_stats: RunningMeanStd,
    standardise_rewards: bool,
}

/// The checkpoint's name for [`DdpgLearner::reward_stats`].
const REWARD_STATS: &str = "ddpg.reward_stats";

/// What one gradient step measured.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
struct StepStats {
    critic_loss: f64,
    actor_loss: Option<f64>,
    q_mean: f64,
    grad_norm_critic: f64,
    grad_norm_actor: Option<f64>,
    /// A Gaussian actor's mean standard deviation (before the tanh) on the batch.
    actor_std: Option<f64>,
}

/// The online critics (one; two for MATD3) under `ddpg.critic.K` in `vs`.
fn critics(vs: &VarStore, info: &EnvInfo, config: &TrainConfig) -> Result<Vec<CentralCritic>> {
    let count = if config.variant == Variant::Matd3 { 2 } else { 1 };
    (0..count).map(|k| CentralCritic::for_run(vs.root() / "ddpg" / "critic" / k, info, config)).collect()
}

/// MATD3's target policy smoothing: Gaussian noise clipped to +-`td3_noise_clip` on the target
/// actions, the result clipped to the action box.
pub fn smoothed(actions: &Tensor, actor: &ContinuousActor, config: &TrainConfig) -> Tensor {
    let noise = (actions.randn_like() * config.td3.target_noise).clamp(-config.td3.noise_clip, config.td3.noise_clip);
    (actions + noise).clamp(actor.low, actor.high)
}

/// Gradient steps due when the count of transitions goes from `before` to `after`: one per
/// multiple of `every` crossed.
fn steps_due(before: u64, after: u64, every: u64) -> u64 {
    after / every - before / every
}

impl DdpgLearner {
    /// Builds the critics in `vs` (beside the policy's actors) and the target networks.
    pub fn new(vs: &VarStore, info: &EnvInfo, config: &TrainConfig) -> Result<DdpgLearner> {
        let online_critics = critics(vs, info, config)?;
        let mut target_vs = VarStore::new(vs.device());
        let target_actor = ContinuousActor::for_run(target_vs.root() / "ddpg" / "actor", info, config)?;
        let target_critics = critics(&target_vs, info, config)?;
        target_vs.copy(vs).context("the target networks have the online networks' names")?;
        target_vs.freeze();
        Ok(DdpgLearner {
            critics: online_critics,
            target_vs,
            target_actor,
            target_critics,
            actor_opt: Adam::new(vs, "ddpg.actor", config.ddpg.lr, 1e-8, 0.0),
            critic_opt: Adam::new(vs, "ddpg.critic", config.ddpg.lr, 1e-8, 0.0),
            assembler: TransitionAssembler::default(),
            buffer: TransitionBuffer::new(config.ddpg.buffer_steps),
            steps_seen: 0,
            critic_updates: 0,
            reward_stats: RunningMeanStd::default(),
            standardise_rewards: config.ddpg.standardise_rewards,
        })
    }

    /// Stores the rollout's transitions and takes the gradient steps they are due; `step` the
    /// environment steps before the update (the exploration noise it acted with).
    pub fn update(
        &mut self,
        vs: &VarStore,
        actor: &ContinuousActor,
        rollout: &Rollout,
        config: &TrainConfig,
        step: u64,
    ) -> Result<Metrics> {
        let transitions = self.assembler.absorb(rollout)?;
        self.store(&transitions);
        let every = config.ddpg.train_every_steps as u64;
        let before = self.steps_seen;
        self.steps_seen += transitions.len() as u64;
        let due = steps_due(before, self.steps_seen, every);
        let ready = self.buffer.len() >= super::transitions::learning_starts(config);
        let mut all = Vec::new();
        for _ in 0..if ready { due } else { 0 } {
            let batch = self.buffer.sample(config.ddpg.batch).expect("the buffer holds a batch");
            all.push(self.gradient_step(vs, actor, &batch, config));
        }
        let mean = |f: &dyn Fn(&StepStats) -> Option<f64>| {
            let xs: Vec<f64> = all.iter().filter_map(f).collect();
            (!xs.is_empty()).then(|| xs.iter().sum::<f64>() / xs.len() as f64)
        };
        let mut m = Metrics::new();
        m.push_guarded("grad_norm_actor", mean(&|s| s.grad_norm_actor).unwrap_or(0.0));
        m.push_guarded("grad_norm_critic", mean(&|s| Some(s.grad_norm_critic)).unwrap_or(0.0));
        m.push("gradient_steps", all.len() as u64);
        m.push_guarded("critic_loss", mean(&|s| Some(s.critic_loss)));
        m.push_guarded("actor_loss", mean(&|s| s.actor_loss));
        m.push("q_mean", mean(&|s| Some(s.q_mean)));
        m.push("noise_std", config.ddpg.noise_std(step));
        m.push("actor_std", mean(&|s| s.actor_std));
        m.push("buffer_steps", self.buffer.len() as u64);
        Ok(m)
    }

    /// Puts `transitions` into the buffer, their rewards into the reward statistics.
    fn store(&mut self, transitions: &Transitions) {
        self.buffer.push(transitions);
        self.reward_stats.update(&transitions.rewards);
    }

    /// The rewards the critics learn from: the batch's own, or standardised.
    pub fn learning_rewards(&self, batch: &Transitions) -> Tensor {
        match self.standardise_rewards {
            true => self.reward_stats.standardise(&batch.rewards),
            false => batch.rewards.shallow_clone(),
        }
    }

    /// `r + gamma (1 - end) Q'(s', a')` per agent, `[M, N]`: `r` the learning rewards, `a'` from
    /// the target actors (smoothed with clipped noise for MATD3), `Q'` the target critic (the
    /// smaller of the twins).
    pub fn targets(&self, batch: &Transitions, config: &TrainConfig) -> Tensor {
        tch::no_grad(|| {
            let (mut next, _) = self.target_actor.forward(&batch.next_obs);
            if self.twin() {
                next = smoothed(&next, &self.target_actor, config);
            }
            let values: Vec<Tensor> = self.target_critics.iter().map(|c| c.values(&batch.next_state, &next)).collect();
            let next_q = if self.twin() { values[0].minimum(&values[1]) } else { values[0].shallow_clone() };
            let keep = (1.0f64 - &batch.terminal).unsqueeze(-1) * config.ddpg.gamma;
            self.learning_rewards(batch).unsqueeze(-1) + keep * next_q
        })
    }

    fn gradient_step(
        &mut self,
        vs: &VarStore,
        actor: &ContinuousActor,
        batch: &Transitions,
        config: &TrainConfig,
    ) -> StepStats {
        let targets = self.targets(batch, config);
        let values: Vec<Tensor> = self.critics.iter().map(|c| c.values(&batch.state, &batch.actions)).collect();
        let critic_loss =
            values.iter().map(|q| (q - &targets).square().mean(Kind::Float)).reduce(|a, b| a + b).expect("a critic");
        self.critic_opt.zero_grad();
        critic_loss.backward();
        let grad_norm_critic = self.critic_opt.clip_and_step(config.ddpg.max_grad_norm);
        self.critic_updates += 1;
        let mut stats = StepStats {
            critic_loss: critic_loss.double_value(&[]),
            q_mean: values[0].mean(Kind::Float).double_value(&[]),
            grad_norm_critic,
            ..StepStats::default()
        };
        if self.actor_due(config) {
            let (own, outputs) = actor.forward(&batch.obs);
            let q = self.critics[0].values_per_agent(&batch.state, &joint_with_own(&own, &batch.actions));
            let actor_loss = -q.mean(Kind::Float) + outputs.square().mean(Kind::Float) * PREACTIVATION_PENALTY;
            stats.actor_std = actor.log_std_of(&outputs).map(|s| s.exp().mean(Kind::Float).double_value(&[]));
            self.actor_opt.zero_grad();
            actor_loss.backward();
            stats.grad_norm_actor = Some(self.actor_opt.clip_and_step(config.ddpg.max_grad_norm));
            stats.actor_loss = Some(actor_loss.double_value(&[]));
            self.soft_update(vs, config.ddpg.tau);
        }
        stats
    }

    /// MATD3's twin critics (and with them its smoothing and delay).
    fn twin(&self) -> bool {
        self.critics.len() == 2
    }

    /// Whether the critic update just taken is followed by an actor update: every one for
    /// MADDPG, every `td3_policy_delay`-th for MATD3.
    fn actor_due(&self, config: &TrainConfig) -> bool {
        !self.twin() || self.critic_updates.is_multiple_of(config.td3.policy_delay as u64)
    }

    /// `target <- (1 - tau) target + tau online`, every target parameter.
    pub fn soft_update(&mut self, vs: &VarStore, tau: f64) {
        let online = vs.variables();
        tch::no_grad(|| {
            for (name, mut target) in self.target_vs.variables() {
                let source = &online[&name];
                let moved = &target * (1.0 - tau) + source * tau;
                target.copy_(&moved);
            }
        });
    }
}

impl ReplayLearner for DdpgLearner {
    type Actor = DdpgActor;

    fn learn(
        &mut self,
        vs: &VarStore,
        actor: &DdpgActor,
        rollout: &Rollout,
        config: &TrainConfig,
        step: u64,
    ) -> Result<Metrics> {
        self.update(vs, &actor.actor, rollout, config, step)
    }

    /// The target networks, both optimisers and the schedules' counts, for a checkpoint (the
    /// buffer is not saved: see `docs/internals.md`).
    fn training_state(&self) -> Vec<(String, Tensor)> {
        let mut out = crate::nn::target::target_state(&self.target_vs);
        out.extend(self.actor_opt.state());
        out.extend(self.critic_opt.state());
        let counts = [self.steps_seen as i64, self.critic_updates as i64];
        out.push(("ddpg.counts".into(), Tensor::from_slice(&counts)));
        out.push(self.reward_stats.state(REWARD_STATS));
        out
    }

    fn load_training_state(&mut self, saved: &HashMap<String, Tensor>) -> Result<()> {
        crate::nn::target::load_target_state(&mut self.target_vs, saved)?;
        self.actor_opt.load_state(saved)?;
        self.critic_opt.load_state(saved)?;
        let counts = saved.get("ddpg.counts").context("checkpoint lacks ddpg.counts")?;
        self.steps_seen = counts.int64_value(&[0]) as u64;
        self.critic_updates = counts.int64_value(&[1]) as u64;
        // Checkpoints written before the statistics were kept have none: a run that does not
        // read them resumes without, one that does must not silently start them afresh.
        match (saved.contains_key(REWARD_STATS), self.standardise_rewards) {
            (true, _) => self.reward_stats.load_state(REWARD_STATS, saved)?,
            (false, false) => self.reward_stats = RunningMeanStd::default(),
            (false, true) => anyhow::bail!(
                "the checkpoint has no {REWARD_STATS} (it was written by a build that did not keep them), and this run \
                 sets train.ddpg.standardise_rewards = true: resume it with the setting it was trained with, or start \
                 a new run"
            ),
        }
        Ok(())
    }

    fn progress(metrics: &Metrics) -> String {
        let critic = metrics.number("critic_loss").map_or("-".into(), |v| format!("{v:.3}"));
        match metrics.number("actor_std") {
            Some(spread) => format!(" actor std {spread:.2} critic loss {critic}"),
            None => format!(" noise {:.2} critic loss {critic}", metrics.number("noise_std").unwrap_or(0.0)),
        }
    }

    fn describe_buffer(info: &EnvInfo, config: &TrainConfig, resumed: bool) -> String {
        super::transitions::describe_buffer(info, config, resumed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::ActionSpace;
    use tch::Device;

    fn info(n: usize) -> EnvInfo {
        EnvInfo {
            n_agents: n,
            obs_dim: 3,
            state_dim: 4,
            action_space: ActionSpace::Continuous { dim: 2, low: -1.0, high: 1.0 },
            episode_limit: 25,
            limit_ends_task: true,
        }
    }

    fn build(variant: Variant, config: TrainConfig) -> (VarStore, ContinuousActor, DdpgLearner, TrainConfig) {
        let config = TrainConfig { variant, ..config };
        let vs = VarStore::new(Device::Cpu);
        let actor = ContinuousActor::for_run(vs.root() / "ddpg" / "actor", &info(2), &config).unwrap();
        let learner = DdpgLearner::new(&vs, &info(2), &config).unwrap();
        (vs, actor, learner, config)
    }

    fn batch(m: i64) -> Transitions {
        let f = |shape: &[i64]| Tensor::randn(shape, (Kind::Float, Device::Cpu));
        Transitions {
            obs: f(&[m, 2, 3]),
            state: f(&[m, 4]),
            actions: f(&[m, 2, 2]).clamp(-1.0, 1.0),
            rewards: f(&[m]),
            next_obs: f(&[m, 2, 3]),
            next_state: f(&[m, 4]),
            terminal: Tensor::from_slice(&[0.0f32, 1.0]).repeat([m / 2]),
        }
    }

    #[test]
    fn the_critic_target_is_the_reward_plus_the_discounted_target_value_and_nothing_at_the_end() {
        tch::manual_seed(0);
        let (_vs, _actor, learner, config) = build(Variant::Maddpg, TrainConfig::default());
        let b = batch(4);
        let got = learner.targets(&b, &config);
        // By hand: the target actor's next actions, the target critic's value of them.
        let (next, _) = learner.target_actor.forward(&b.next_obs);
        let q = learner.target_critics[0].values(&b.next_state, &next);
        for m in 0..4 {
            for i in 0..2 {
                let end = b.terminal.double_value(&[m]);
                let want = b.rewards.double_value(&[m]) + 0.95 * (1.0 - end) * q.double_value(&[m, i]);
                assert!((got.double_value(&[m, i]) - want).abs() < 1e-5, "sample {m}, agent {i}");
                if end == 1.0 {
                    assert!((got.double_value(&[m, i]) - b.rewards.double_value(&[m])).abs() < 1e-6);
                }
            }
        }
    }

    /// A rollout-sized batch of transitions as the buffer receives them: rewards about 40 +- 5.
    fn pushed(learner: &mut DdpgLearner, m: i64) -> Transitions {
        let mut b = batch(m);
        b.rewards = &b.rewards * 5.0 + 40.0;
        learner.store(&b);
        b
    }

    #[test]
    fn standardised_rewards_enter_the_target_in_units_of_their_running_spread() {
        tch::manual_seed(0);
        let mut config = TrainConfig::default();
        config.ddpg.standardise_rewards = true;
        let (_vs, _actor, mut learner, config) = build(Variant::Maddpg, config);
        let b = pushed(&mut learner, 512);
        let (mean, std) = (learner.reward_stats.mean(), learner.reward_stats.std());
        assert!((mean - 40.0).abs() < 1.0 && (std - 5.0).abs() < 0.5, "{mean} {std}");
        let got = learner.targets(&b, &config);
        for m in (0..512).filter(|m| b.terminal.double_value(&[*m]) == 1.0).take(8) {
            let want = (b.rewards.double_value(&[m]) - mean) / std;
            assert!((got.double_value(&[m, 0]) - want).abs() < 1e-4, "sample {m}");
        }
        // Off (the default), the same learner state gives the raw rewards.
        let (_vs, _actor, mut raw, config) = build(Variant::Maddpg, TrainConfig::default());
        let b = pushed(&mut raw, 4);
        assert!(raw.learning_rewards(&b).allclose(&b.rewards, 0.0, 0.0, false));
        let _ = raw.targets(&b, &config);
    }

    #[test]
    fn a_checkpoint_keeps_the_reward_statistics_and_an_old_one_without_them_is_refused_when_they_are_read() {
        tch::manual_seed(0);
        let mut on = TrainConfig::default();
        on.ddpg.standardise_rewards = true;
        let (_vs, _actor, mut learner, _) = build(Variant::Maddpg, on.clone());
        pushed(&mut learner, 64);
        let saved: HashMap<String, Tensor> = learner.training_state().into_iter().collect();
        let (_vs, _actor, mut back, _) = build(Variant::Maddpg, on.clone());
        back.load_training_state(&saved).unwrap();
        assert_eq!(back.reward_stats, learner.reward_stats);
        let mut old = saved;
        old.remove(REWARD_STATS);
        let (_vs, _actor, mut without, _) = build(Variant::Maddpg, TrainConfig::default());
        without.load_training_state(&old).expect("a run that does not standardise resumes from an old checkpoint");
        let (_vs, _actor, mut with, _) = build(Variant::Maddpg, on);
        let err = with.load_training_state(&old).unwrap_err().to_string();
        assert!(err.contains("no ddpg.reward_stats") && err.contains("standardise_rewards"), "{err}");
    }

    #[test]
    fn matd3_takes_the_smaller_twin_on_smoothed_target_actions() {
        tch::manual_seed(0);
        // No smoothing noise: the target is exactly the twin minimum at the target actions.
        let quiet = {
            let mut c = TrainConfig::default();
            c.td3.target_noise = 0.0;
            c
        };
        let (_vs, _actor, learner, config) = build(Variant::Matd3, quiet);
        let b = batch(6);
        let (next, _) = learner.target_actor.forward(&b.next_obs);
        let q0 = learner.target_critics[0].values(&b.next_state, &next);
        let q1 = learner.target_critics[1].values(&b.next_state, &next);
        assert!(!q0.allclose(&q1, 1e-3, 1e-3, false), "the twins are initialised apart");
        let keep = (1.0f64 - &b.terminal).unsqueeze(-1) * 0.95;
        let want = b.rewards.unsqueeze(-1) + keep * q0.minimum(&q1);
        assert!(learner.targets(&b, &config).allclose(&want, 1e-5, 1e-5, false));
        // With smoothing noise the target actions move by at most the clip, and stay in the box.
        let (_vs, _actor, learner, config) = build(Variant::Matd3, {
            let mut c = TrainConfig::default();
            c.td3.target_noise = 10.0;
            c
        });
        let b = batch(200);
        let (next, _) = learner.target_actor.forward(&b.next_obs);
        let noisy = tch::no_grad(|| smoothed(&next, &learner.target_actor, &config));
        let moved = (&noisy - &next).abs().max().double_value(&[]);
        assert!(moved <= 0.5 + 1e-6 && moved > 0.4, "moved {moved}: clipped at 0.5, and the noise is wide");
        assert!(noisy.abs().max().double_value(&[]) <= 1.0, "in the action box");
    }

    #[test]
    fn a_soft_update_moves_every_target_by_tau() {
        let (vs, _actor, mut learner, _) = build(Variant::Matd3, TrainConfig::default());
        tch::no_grad(|| {
            for (_, mut t) in vs.variables() {
                let _ = t.f_add_(&Tensor::from(1.0f32));
            }
        });
        let before: HashMap<String, Tensor> =
            learner.target_vs.variables().into_iter().map(|(k, t)| (k, t.copy())).collect();
        learner.soft_update(&vs, 0.01);
        let online = vs.variables();
        assert_eq!(before.len(), online.len(), "every online network has a target");
        for (name, after) in learner.target_vs.variables() {
            let want = &before[&name] * 0.99 + &online[&name] * 0.01;
            assert!(after.allclose(&want, 1e-6, 1e-6, false), "{name}");
            // The online parameters were one above the targets: the gap closes by tau.
            let gap = (&online[&name] - &after).mean(Kind::Float).double_value(&[]);
            assert!((gap - 0.99).abs() < 1e-5, "{name}: {gap}");
        }
    }

    #[test]
    fn matd3_updates_its_actors_once_per_delay_and_maddpg_every_step() {
        for (variant, want_actor_steps) in [(Variant::Maddpg, 6), (Variant::Matd3, 3)] {
            tch::manual_seed(0);
            let (vs, actor, mut learner, config) = build(variant, TrainConfig::default());
            let actor = &actor;
            let before: Vec<Tensor> = vs
                .variables()
                .into_iter()
                .filter(|(k, _)| k.starts_with("ddpg.actor."))
                .map(|(_, t)| t.copy())
                .collect();
            let b = batch(8);
            let actor_steps =
                (0..6).filter(|_| learner.gradient_step(&vs, actor, &b, &config).actor_loss.is_some()).count();
            assert_eq!(actor_steps, want_actor_steps, "{variant:?}");
            assert_eq!(learner.critic_updates, 6);
            let moved = vs.variables().into_iter().filter(|(k, _)| k.starts_with("ddpg.actor.")).count();
            assert_eq!(moved, before.len());
            let steps = learner.actor_opt.state().into_iter().find(|(k, _)| k.ends_with(".steps")).unwrap().1;
            assert!(Vec::<i64>::try_from(steps).unwrap().iter().all(|&s| s == want_actor_steps as i64));
        }
    }

    #[test]
    fn a_gaussian_actor_learns_through_the_same_step_and_reports_its_spread() {
        tch::manual_seed(0);
        let mut config = TrainConfig::default();
        config.ddpg.actor = super::super::settings::ActorKind::Gaussian;
        assert_eq!(config.ddpg.noise_std(0), 0.0, "it explores by its own spread, not the schedule");
        let (vs, actor, mut learner, config) = build(Variant::Maddpg, config);
        let out = || vs.variables().into_iter().find(|(k, _)| k == "ddpg.actor.out.weight").unwrap().1.copy();
        let before = out();
        let stats = learner.gradient_step(&vs, &actor, &batch(8), &config);
        let spread = stats.actor_std.expect("a Gaussian actor's spread is measured");
        assert!(spread > 0.0 && spread.is_finite(), "{spread}");
        assert!(!out().narrow(-1, 2, 2).allclose(&before.narrow(-1, 2, 2), 0.0, 0.0, false), "the log-std moved");
        let (vs, actor, mut quiet, config) = build(Variant::Maddpg, TrainConfig::default());
        assert!(quiet.gradient_step(&vs, &actor, &batch(8), &config).actor_std.is_none());
    }

    #[test]
    fn one_gradient_step_is_due_per_so_many_transitions_crossed() {
        assert_eq!(steps_due(0, 20, 4), 5);
        assert_eq!(steps_due(18, 21, 4), 1, "20 crossed");
        assert_eq!(steps_due(21, 23, 4), 0);
        assert_eq!(steps_due(99, 900, 100), 9, "MADDPG's one per 100 over a rollout of 801");
    }
}
