//! The value-based family's update (PyMARL's `QLearner`): the rollout's finished episodes go into
//! the replay buffer; then, one gradient step per `train_every_episodes` new episodes, a batch of
//! whole episodes is replayed through the agent network and the mixer, and `Q_tot` of the actions
//! taken is moved towards the targets of the target networks (double Q-learning; one-step or
//! TD(lambda)). The target networks are copied every `target_update_episodes` episodes.

use std::collections::HashMap;

use anyhow::{Context, Result};
use tch::{nn::VarStore, Kind, Tensor};

use super::qnet::{mixer, Mixer, QAgent, QMixer};
use super::replay::{Batch, EpisodeAssembler, ReplayBuffer};
use super::rode::{ActionEncoder, Rode};
use super::QActor;
use crate::algo::replay_family::ReplayLearner;
use crate::algo::rollout::Rollout;
use crate::algo::stats::Metrics;
use crate::config::{RodeTargets, TrainConfig};
use crate::env::{ActionSpace, EnvInfo};
use crate::nn::optim::Adam;

pub struct QLearner {
    /// The online mixer (its parameters `q.mixer.*` sit beside the agent's in the learner's store).
    mixer: Box<dyn Mixer>,
    /// The target networks: a store of their own with the same names.
    target_vs: VarStore,
    target_agent: QAgent,
    target_mixer: Box<dyn Mixer>,
    /// Adam over the agent network and the mixer together (`q.*`), clipped together.
    pub opt: Adam,
    assembler: EpisodeAssembler,
    pub buffer: ReplayBuffer,
    /// Episodes put into the buffer since the run began (the schedules count these).
    pub episodes_seen: u64,
    /// Environment steps collected since the run began (RODE's phases count these).
    pub steps_seen: u64,
    /// RODE: the role selector's mixer (`q.role_mixer.*`) and its target, and the forward model
    /// that learns the actions' representations, with an optimiser of its own (`rode.*`).
    roles: Option<RoleLearning>,
}

struct RoleLearning {
    mixer: QMixer,
    target_mixer: QMixer,
    encoder: ActionEncoder,
    encoder_opt: Adam,
}

/// What the update of one rollout measured, averaged over its gradient steps.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
struct StepStats {
    loss: f64,
    td_error: f64,
    q_taken: f64,
    target: f64,
    grad_norm: f64,
    role_ce: f64,
    role_dis: f64,
    role_td: f64,
    action_model: f64,
    /// Gradient steps of the forward model (RODE's first phase).
    action_model_steps: f64,
}

impl std::ops::Add for StepStats {
    type Output = StepStats;
    fn add(self, o: StepStats) -> StepStats {
        StepStats {
            loss: self.loss + o.loss,
            td_error: self.td_error + o.td_error,
            q_taken: self.q_taken + o.q_taken,
            target: self.target + o.target,
            grad_norm: self.grad_norm + o.grad_norm,
            role_ce: self.role_ce + o.role_ce,
            role_dis: self.role_dis + o.role_dis,
            role_td: self.role_td + o.role_td,
            action_model: self.action_model + o.action_model,
            action_model_steps: self.action_model_steps + o.action_model_steps,
        }
    }
}

impl QLearner {
    /// Builds the mixer in `vs` (beside the policy's agent network) and the target networks.
    pub fn new(vs: &VarStore, info: &EnvInfo, config: &TrainConfig) -> Result<QLearner> {
        let (n, s) = (info.n_agents as i64, info.state_dim as i64);
        let online_mixer = mixer(vs.root() / "q" / "mixer", config.variant, n, s, config)?;
        let mut target_vs = VarStore::new(vs.device());
        let target_agent = QAgent::for_run(target_vs.root() / "q" / "agent", info, config)?;
        let target_mixer = mixer(target_vs.root() / "q" / "mixer", config.variant, n, s, config)?;
        let roles = (config.variant == crate::config::Variant::Rode).then(|| {
            let (embed, hypernet) = (config.mixer.embed as i64, config.mixer.hypernet_hidden as i64);
            let ActionSpace::Discrete { n: actions } = info.action_space else {
                unreachable!("RODE acts on discrete actions")
            };
            let shape = super::rode::RodeShape::of(config);
            let encoder =
                ActionEncoder::new(vs.root() / "rode" / "encoder", info.obs_dim as i64, n, actions as i64, shape);
            RoleLearning {
                mixer: QMixer::new(vs.root() / "q" / "role_mixer", n, s, embed, hypernet),
                target_mixer: QMixer::new(target_vs.root() / "q" / "role_mixer", n, s, embed, hypernet),
                encoder,
                encoder_opt: Adam::new(vs, "rode", config.q.lr, 1e-8, 0.0),
            }
        });
        target_vs.copy(vs).context("the target networks have the online networks' names")?;
        target_vs.freeze();
        Ok(QLearner {
            mixer: online_mixer,
            target_vs,
            target_agent,
            target_mixer,
            opt: Adam::new(vs, "q", config.q.lr, 1e-8, 0.0),
            assembler: EpisodeAssembler::default(),
            buffer: ReplayBuffer::new(config.q.buffer_episodes),
            episodes_seen: 0,
            steps_seen: 0,
            roles,
        })
    }

    /// Stores the rollout's finished episodes and takes the gradient steps they are due
    /// (none until the buffer holds a batch). `vs` is the learner's store, the targets' source;
    /// `step` the environment steps before the update (the exploration rate it acted with).
    pub fn update(
        &mut self,
        vs: &VarStore,
        agent: &QAgent,
        rollout: &Rollout,
        config: &TrainConfig,
        step: u64,
    ) -> Result<Metrics> {
        let mut sums = StepStats::default();
        let mut steps = 0usize;
        self.steps_seen += (rollout.steps * rollout.envs) as u64;
        for episode in self.assembler.absorb(rollout)? {
            self.buffer.push(episode);
            self.episodes_seen += 1;
            if self.episodes_seen.is_multiple_of(config.q.train_every_episodes as u64) {
                if let Some(batch) = self.buffer.sample(config.q.batch_episodes, vs.device()) {
                    sums = sums + self.gradient_step(agent, &batch, config);
                    steps += 1;
                }
            }
            if self.episodes_seen.is_multiple_of(config.q.target_update_episodes as u64) {
                self.update_targets(vs);
            }
        }
        // RODE's first phase ends: the actions are clustered into the roles' spaces once, and
        // the targets take them at once (as the authors' learner does).
        if let (Some(rode), Some(roles)) = (agent.rode(), &self.roles) {
            if !rode.is_clustered() && self.steps_seen >= config.rode.pretrain_steps {
                rode.cluster(&tch::no_grad(|| roles.encoder.representations(vs.device())));
                self.update_targets(vs);
            }
        }
        let mean = |x: f64| (steps > 0).then(|| x / steps as f64);
        let mut m = Metrics::new();
        m.push("epsilon", config.epsilon(step));
        m.push("td_error", mean(sums.td_error));
        m.push("q_taken_mean", mean(sums.q_taken));
        m.push("target_mean", mean(sums.target));
        m.push_guarded("q_loss", mean(sums.loss));
        m.push_guarded("grad_norm_q", mean(sums.grad_norm));
        m.push("gradient_steps", steps as u64);
        m.push("buffer_episodes", self.buffer.len() as u64);
        if agent.roma().is_some() {
            m.push_guarded("role_ce_loss", mean(sums.role_ce));
            m.push_guarded("role_dis_loss", mean(sums.role_dis));
        }
        if agent.rode().is_some() {
            m.push_guarded("role_td_loss", mean(sums.role_td));
            let action_model = (sums.action_model_steps > 0.0).then(|| sums.action_model / sums.action_model_steps);
            m.push_guarded("action_model_loss", action_model);
        }
        Ok(m)
    }

    /// The target networks take the online networks' parameters.
    pub fn update_targets(&mut self, vs: &VarStore) {
        self.target_vs.copy(vs).expect("the target networks have the online networks' names");
    }

    fn gradient_step(&mut self, agent: &QAgent, batch: &Batch, config: &TrainConfig) -> StepStats {
        let action_model = self.action_model_step(agent, batch, config);
        let (l, m) = (batch.steps, batch.episodes);
        let n = agent.n_agents;
        // Every episode starts at step 0, so the agents' memory starts from zero there; the
        // previous action of step t is the action of step t - 1.
        let started = Tensor::ones([l, m * n], (Kind::Float, batch.obs.device()));
        let _ = started.get(0).fill_(0.0);
        let previous = batch.actions.roll([1], [0]);
        let inputs = agent.inputs(&batch.obs, &previous, &started);
        let rows: Vec<i64> = batch.lengths.iter().flat_map(|&len| std::iter::repeat_n(len, n as usize)).collect();
        let taken = batch.roles.as_ref();
        let unrolled = agent.unroll_with_roles(&inputs, &rows, taken);
        let q = unrolled.q;
        let q_taken = q.gather(-1, &batch.actions.unsqueeze(-1), false).squeeze_dim(-1);
        let target = tch::no_grad(|| self.target_agent.unroll_with_roles(&inputs, &rows, taken));
        let q_tot_next = tch::no_grad(|| {
            let (online, target) = match (agent.rode(), taken) {
                (Some(rode), Some(taken)) if config.rode.target_actions == RodeTargets::Role => {
                    (rode.within_roles(&q, taken), rode.within_roles(&target.q, taken))
                }
                _ => (q.detach(), target.q.shallow_clone()),
            };
            let next = next_action_values(&online.roll([-1], [0]), &target.roll([-1], [0]), config.q.double_q);
            let next_state = batch.state.roll([-1], [0]);
            self.target_mixer.mix(&next.view([l * m, n]), &next_state.view([l * m, -1])).view([l, m])
        });
        let q_tot = self.mixer.mix(&q_taken.view([l * m, n]), &batch.state.view([l * m, -1])).view([l, m]);
        let targets = td_targets(&batch.rewards, &batch.terminated, &q_tot_next, &batch.valid, config);
        let td = (&q_tot - &targets) * &batch.valid;
        let count = batch.valid.sum(Kind::Float);
        let td_loss = td.square().sum(Kind::Float) / &count;
        let roles = match (agent.roma(), &unrolled.roles) {
            (Some(roma), Some((role, rho, entering))) => {
                let inferred = roma.inferred(entering, &inputs);
                // Over every step that exists: a cut episode's last step has a role, not a target.
                Some(roma.losses(role, &inferred, rho, &batch.present, n, config))
            }
            _ => None,
        };
        let role_td = match (agent.rode(), &self.roles, &unrolled.role_q, &target.role_q, taken) {
            (Some(rode), Some(learning), Some(online), Some(target), Some(taken)) => {
                Some(role_td_loss(rode, learning, online, target, taken, batch, n, config))
            }
            _ => None,
        };
        let mut loss = match &roles {
            Some(r) => &td_loss + &r.ce + &r.dis,
            None => td_loss.shallow_clone(),
        };
        if let Some(role_td) = &role_td {
            loss += role_td;
        }
        self.opt.zero_grad();
        loss.backward();
        let grad_norm = self.opt.clip_and_step(config.q.max_grad_norm);
        let masked_mean =
            |t: &Tensor| tch::no_grad(|| ((t * &batch.valid).sum(Kind::Float) / &count).double_value(&[]));
        let value = |t: Option<&Tensor>| t.map_or(0.0, |t| t.double_value(&[]));
        StepStats {
            loss: td_loss.double_value(&[]),
            td_error: masked_mean(&td.abs()),
            q_taken: masked_mean(&q_tot.detach()),
            target: masked_mean(&targets),
            grad_norm,
            role_ce: value(roles.as_ref().map(|r| &r.ce)),
            role_dis: value(roles.as_ref().map(|r| &r.dis)),
            role_td: value(role_td.as_ref()),
            action_model: action_model.unwrap_or(0.0),
            action_model_steps: f64::from(u8::from(action_model.is_some())),
        }
    }

    /// RODE's first phase: one gradient step of the forward model on the batch (none once the
    /// actions are clustered, as in the authors' learner). Returns its loss.
    fn action_model_step(&mut self, agent: &QAgent, batch: &Batch, config: &TrainConfig) -> Option<f64> {
        let (rode, learning) = (agent.rode()?, self.roles.as_mut()?);
        if rode.is_clustered() {
            return None;
        }
        // A step's next observation is in the buffer where the next step exists.
        let next_exists = of_next_step(&batch.present);
        let loss = learning.encoder.loss(&batch.obs, &batch.actions, &batch.rewards, &next_exists);
        learning.encoder_opt.zero_grad();
        loss.backward();
        learning.encoder_opt.clip_and_step(config.q.max_grad_norm);
        Some(loss.double_value(&[]))
    }
}

/// RODE's role selector's TD loss, on the coarser time scale: the role steps are every `c`-th
/// step of an episode (where the roles were chosen), a role step's reward the sum over its `c`
/// steps, its target `r + gamma (1 - terminal) Q'_tot(next role step)` from the target selector
/// and the target role mixer (double Q-learning as the actions'; one-step, as the authors').
/// `online`, `target` `[L, M * N, K]`, `taken [L, M * N]`.
#[allow(clippy::too_many_arguments)]
fn role_td_loss(
    rode: &Rode,
    learning: &RoleLearning,
    online: &Tensor,
    target: &Tensor,
    taken: &Tensor,
    batch: &Batch,
    n: i64,
    config: &TrainConfig,
) -> Tensor {
    let m = batch.episodes;
    let RoleSteps { at, rewards, terminal, next_valid, counted } =
        role_steps(&batch.rewards, &batch.terminated, &batch.valid, &batch.present, rode.shape.interval);
    let lr = at.size()[0];
    let q = online.index_select(0, &at);
    let chosen = q.gather(-1, &taken.index_select(0, &at).unsqueeze(-1), false).squeeze_dim(-1);
    let state = batch.state.index_select(0, &at);
    let q_tot = learning.mixer.mix(&chosen.view([lr * m, n]), &state.view([lr * m, -1])).view([lr, m]);
    let next = tch::no_grad(|| {
        let values = next_action_values(
            &q.detach().roll([-1], [0]),
            &target.index_select(0, &at).roll([-1], [0]),
            config.q.double_q,
        );
        let next_state = state.roll([-1], [0]);
        learning.target_mixer.mix(&values.view([lr * m, n]), &next_state.view([lr * m, -1])).view([lr, m]) * &next_valid
    });
    let targets = rewards + (1.0 - &terminal) * next * config.q.gamma;
    let td: Tensor = (q_tot - targets) * &counted;
    td.square().sum(Kind::Float) / counted.sum(Kind::Float).clamp_min(1.0)
}

/// The role steps of `[L, M]` replayed steps, every `c`-th (`at [Lr]`), with their intervals'
/// summed rewards, whether the episode ended in a terminal state inside the interval, whether
/// the next role step exists (`present`), and whether the role step counts: it has a target
/// (`valid`) and its interval ends in a terminal state or in the next role step (a cut
/// episode's last interval has no target). All `[Lr, M]`.
struct RoleSteps {
    at: Tensor,
    rewards: Tensor,
    terminal: Tensor,
    next_valid: Tensor,
    counted: Tensor,
}

fn role_steps(rewards: &Tensor, terminated: &Tensor, valid: &Tensor, present: &Tensor, c: i64) -> RoleSteps {
    let (l, m) = (rewards.size()[0], rewards.size()[1]);
    let device = rewards.device();
    let lr = (l + c - 1) / c;
    let at = Tensor::arange_start_step(0, l, c, (Kind::Int64, device));
    // `[L, M]` -> `[Lr, c, M]`, padded with zeros past the last step.
    let intervals = |t: &Tensor| {
        Tensor::cat(&[t.shallow_clone(), Tensor::zeros([lr * c - l, m], (t.kind(), device))], 0).view([lr, c, m])
    };
    let next_valid = of_next_step(&present.index_select(0, &at));
    let terminal = intervals(terminated).amax([1], false);
    RoleSteps {
        rewards: intervals(rewards).sum_dim_intlist(1i64, false, Kind::Float),
        counted: valid.index_select(0, &at) * next_valid.maximum(&terminal),
        terminal,
        next_valid,
        at,
    }
}

/// `mask [L, ..]` one step on: row t is row t + 1's, the last row 0 (no step follows it).
fn of_next_step(mask: &Tensor) -> Tensor {
    let l = mask.size()[0];
    let mut last = mask.size();
    last[0] = 1;
    Tensor::cat(&[mask.narrow(0, 1, l - 1), Tensor::zeros(last.as_slice(), (mask.kind(), mask.device()))], 0)
}

/// The value of the next step's action under the target network: the online network's greedy
/// action (double Q-learning) or the target's own. `online_next`, `target_next` `[.., A]`.
pub fn next_action_values(online_next: &Tensor, target_next: &Tensor, double_q: bool) -> Tensor {
    if double_q {
        let pick = online_next.argmax(-1, true);
        target_next.gather(-1, &pick, false).squeeze_dim(-1)
    } else {
        target_next.amax([-1], false)
    }
}

/// Targets of `Q_tot` at every step, `[L, M]`: `G_t = r_t + gamma (1 - terminal_t) ((1 - lambda)
/// Q'_{t+1} + lambda G_{t+1})`, where `Q'_{t+1}` (`next [L, M]`) is the target networks' value of
/// the next step and `G_{t+1}` is used only where the next step has a target itself (at an
/// episode's end it is `Q'_{t+1}`, or nothing if terminal). `td_lambda = 0`: one-step targets.
pub fn td_targets(
    rewards: &Tensor,
    terminated: &Tensor,
    next: &Tensor,
    valid: &Tensor,
    config: &TrainConfig,
) -> Tensor {
    let (gamma, lambda) = (config.q.gamma, config.q.td_lambda);
    let l = rewards.size()[0];
    let continues = (1.0 - terminated) * gamma;
    if lambda == 0.0 {
        return rewards + &continues * next;
    }
    let mut out = vec![rewards.get(l - 1) + continues.get(l - 1) * next.get(l - 1)];
    for t in (0..l - 1).rev() {
        let later = out.last().unwrap();
        let blend = next.get(t) + valid.get(t + 1) * lambda * (later - next.get(t));
        out.push(rewards.get(t) + continues.get(t) * blend);
    }
    out.reverse();
    Tensor::stack(&out, 0)
}

impl ReplayLearner for QLearner {
    type Actor = QActor;

    fn learn(
        &mut self,
        vs: &VarStore,
        actor: &QActor,
        rollout: &Rollout,
        config: &TrainConfig,
        step: u64,
    ) -> Result<Metrics> {
        self.update(vs, &actor.agent, rollout, config, step)
    }

    /// The target networks' parameters, the optimiser and the schedules' episode count, for a
    /// checkpoint (the buffer is not saved: see `docs/internals.md`).
    fn training_state(&self) -> Vec<(String, Tensor)> {
        let mut out = crate::nn::target::target_state(&self.target_vs);
        out.extend(self.opt.state());
        out.push(("q.episodes_seen".into(), Tensor::from_slice(&[self.episodes_seen as i64])));
        out.push(("q.steps_seen".into(), Tensor::from_slice(&[self.steps_seen as i64])));
        if let Some(roles) = &self.roles {
            out.extend(roles.encoder_opt.state());
        }
        out
    }

    fn load_training_state(&mut self, saved: &HashMap<String, Tensor>) -> Result<()> {
        crate::nn::target::load_target_state(&mut self.target_vs, saved)?;
        self.opt.load_state(saved)?;
        let seen = saved.get("q.episodes_seen").context("checkpoint lacks q.episodes_seen")?;
        self.episodes_seen = seen.int64_value(&[0]) as u64;
        // Checkpoints written before it was counted lack it; only RODE's phases read it.
        self.steps_seen = saved.get("q.steps_seen").map_or(0, |t| t.int64_value(&[0]) as u64);
        if let Some(roles) = &mut self.roles {
            roles.encoder_opt.load_state(saved)?;
        }
        Ok(())
    }

    fn progress(metrics: &Metrics) -> String {
        let td = metrics.number("td_error").map_or("-".into(), |v| format!("{v:.3}"));
        format!(" epsilon {:.2} td {td}", metrics.number("epsilon").unwrap_or(0.0))
    }

    fn describe_buffer(info: &EnvInfo, config: &TrainConfig, resumed: bool) -> String {
        super::replay::describe_buffer(info, config, resumed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::algo::q::replay::Episode;
    use crate::env::ActionSpace;
    use tch::Device;

    fn info() -> EnvInfo {
        EnvInfo {
            n_agents: 2,
            obs_dim: 5,
            state_dim: 11,
            action_space: ActionSpace::Discrete { n: 4 },
            episode_limit: 6,
            limit_ends_task: true,
        }
    }

    #[test]
    fn role_steps_sum_their_intervals_and_count_where_a_target_exists() {
        // Two episodes over 7 steps, c = 3: the first terminal at step 6, the second cut after
        // step 3 (its last step, 3, has no target; steps 4-6 are padding).
        let col = |a: [f32; 7], b: [f32; 7]| {
            let v: Vec<f32> = (0..7).flat_map(|t| [a[t], b[t]]).collect();
            Tensor::from_slice(&v).view([7, 2])
        };
        let rewards = col([1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0], [1.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0]);
        let terminated = col([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0], [0.0; 7]);
        let valid = col([1.0; 7], [1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0]);
        let present = col([1.0; 7], [1.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0]);
        let r = role_steps(&rewards, &terminated, &valid, &present, 3);
        assert_eq!(Vec::<i64>::try_from(&r.at).unwrap(), vec![0, 3, 6]);
        let rows = |t: &Tensor| Vec::<f32>::try_from(t.flatten(0, -1)).unwrap();
        assert_eq!(rows(&r.rewards), vec![6.0, 3.0, 15.0, 1.0, 7.0, 0.0]);
        assert_eq!(rows(&r.terminal), vec![0.0, 0.0, 0.0, 0.0, 1.0, 0.0]);
        assert_eq!(rows(&r.next_valid), vec![1.0, 1.0, 1.0, 0.0, 0.0, 0.0]);
        // Episode 1: all three role steps (the last ends terminal); episode 2: only the first,
        // whose target is the value at step 3 (the cut episode's last step: present, without a
        // target of its own).
        assert_eq!(rows(&r.counted), vec![1.0, 1.0, 1.0, 0.0, 1.0, 0.0]);
    }

    #[test]
    fn the_target_networks_start_as_copies_and_follow_only_when_updated() {
        let config = TrainConfig { variant: crate::config::Variant::Qmix, ..TrainConfig::default() };
        let vs = VarStore::new(Device::Cpu);
        let agent = &QAgent::for_run(vs.root() / "q" / "agent", &info(), &config).unwrap();
        let mut learner = QLearner::new(&vs, &info(), &config).unwrap();
        let inputs = Tensor::randn([6, 4, 5 + 4 + 2], (Kind::Float, Device::Cpu));
        let state = Tensor::randn([6 * 2, 11], (Kind::Float, Device::Cpu));
        let tot = |a: &QAgent, m: &dyn Mixer| {
            tch::no_grad(|| m.mix(&a.unroll(&inputs, &[6; 4]).amax([-1], false).view([12, 2]), &state))
        };
        let online = tot(agent, learner.mixer.as_ref());
        assert!(online.equal(&tot(&learner.target_agent, learner.target_mixer.as_ref())));
        tch::no_grad(|| {
            for (_, mut t) in vs.variables() {
                let _ = t.g_add_scalar_(0.1);
            }
        });
        let moved = tot(agent, learner.mixer.as_ref());
        assert!(!moved.equal(&online));
        assert!(online.equal(&tot(&learner.target_agent, learner.target_mixer.as_ref())), "the targets stay");
        learner.update_targets(&vs);
        assert!(moved.equal(&tot(&learner.target_agent, learner.target_mixer.as_ref())), "until updated");
    }

    #[test]
    fn rodes_targets_take_the_best_action_within_the_next_role_when_asked() {
        // Two roles of two actions each. Without double Q the next value is a maximum, and the
        // mixer is monotonic: the best within a role can only lower the targets, and with random
        // networks some agent's best action lies outside its role.
        let episode = |seed: i64| {
            tch::manual_seed(seed);
            let ints = |hi: i64, n: i64| Vec::<i64>::try_from(Tensor::randint(hi, [n], (Kind::Int64, Device::Cpu)));
            Episode {
                obs: Vec::<f32>::try_from(Tensor::randn([6 * 2 * 5], (Kind::Float, Device::Cpu))).unwrap(),
                state: Vec::<f32>::try_from(Tensor::randn([6 * 11], (Kind::Float, Device::Cpu))).unwrap(),
                actions: ints(4, 12).unwrap(),
                roles: ints(2, 12).unwrap(),
                rewards: vec![1.0; 6],
                terminated: true,
            }
        };
        let episodes: Vec<Episode> = (0..4).map(episode).collect();
        let batch = Batch::of(&episodes.iter().collect::<Vec<_>>(), Device::Cpu);
        let target_mean = |targets: RodeTargets| {
            tch::manual_seed(7);
            let config = {
                let mut c = TrainConfig { variant: crate::config::Variant::Rode, ..TrainConfig::default() };
                c.rode.role_clusters = 2;
                c.rode.target_actions = targets;
                c.q.double_q = false;
                c
            };
            let vs = VarStore::new(Device::Cpu);
            let agent = &QAgent::for_run(vs.root() / "q" / "agent", &info(), &config).unwrap();
            let mut learner = QLearner::new(&vs, &info(), &config).unwrap();
            let repr = Tensor::cat(
                &[
                    Tensor::zeros([2, 20], (Kind::Float, Device::Cpu)),
                    Tensor::ones([2, 20], (Kind::Float, Device::Cpu)),
                ],
                0,
            );
            agent.rode().unwrap().cluster(&repr);
            learner.update_targets(&vs);
            learner.gradient_step(agent, &batch, &config).target
        };
        let (all, within) = (target_mean(RodeTargets::All), target_mean(RodeTargets::Role));
        assert!(within < all - 1e-4, "within the roles {within}, over all actions {all}");
    }

    #[test]
    fn targets_are_copied_at_every_target_update_episodes_th_episode() {
        let info = EnvInfo {
            n_agents: 1,
            obs_dim: 1,
            state_dim: 1,
            action_space: ActionSpace::Discrete { n: 3 },
            episode_limit: 5,
            limit_ends_task: true,
        };
        let rollout = crate::algo::q::replay::tests::rollout();
        let params = |vs: &VarStore| -> Vec<Tensor> {
            let mut named = vs.variables().into_iter().collect::<Vec<_>>();
            named.sort_by(|a, b| a.0.cmp(&b.0));
            named.into_iter().map(|(_, t)| t.detach().copy()).collect()
        };
        let same = |a: &[Tensor], b: &[Tensor]| a.iter().zip(b).all(|(x, y)| x.equal(y));
        // Each pass of the rollout finishes three episodes; a batch is two, trained at each one.
        for (every, copied_after_second) in [(6, true), (5, false)] {
            let config = {
                let mut c = TrainConfig { variant: crate::config::Variant::Qmix, ..TrainConfig::default() };
                c.q.batch_episodes = 2;
                c.q.target_update_episodes = every;
                c
            };
            let vs = VarStore::new(Device::Cpu);
            let agent = QAgent::for_run(vs.root() / "q" / "agent", &info, &config).unwrap();
            let mut learner = QLearner::new(&vs, &info, &config).unwrap();
            let initial = params(&vs);
            let stats = learner.update(&vs, &agent, &rollout, &config, 0).unwrap();
            let (gradient_steps, buffer_episodes) = (stats.count("gradient_steps"), stats.count("buffer_episodes"));
            assert_eq!((gradient_steps, buffer_episodes, learner.episodes_seen), (Some(2), Some(3), 3));
            assert!(!same(&params(&vs), &initial), "the online networks learned");
            assert!(same(&params(&learner.target_vs), &initial), "no target update before episode {every}");
            learner.update(&vs, &agent, &rollout, &config, 0).unwrap();
            let (online, target) = (params(&vs), params(&learner.target_vs));
            assert_eq!(same(&online, &target), copied_after_second, "every {every}");
            assert!(!same(&target, &initial), "every {every}: copied at episode {every}");
        }
    }

    fn t(values: &[f32], shape: &[i64]) -> Tensor {
        Tensor::from_slice(values).view(shape)
    }

    #[test]
    fn double_q_values_the_online_greedy_action_with_the_target_network() {
        // Online prefers action 0; the target network's own best is action 2.
        let online = t(&[3.0, 1.0, 2.0], &[1, 3]);
        let target = t(&[0.5, 0.1, 0.9], &[1, 3]);
        assert_eq!(Vec::<f32>::try_from(next_action_values(&online, &target, true)).unwrap(), vec![0.5]);
        assert_eq!(Vec::<f32>::try_from(next_action_values(&online, &target, false)).unwrap(), vec![0.9]);
    }

    #[test]
    fn td_targets_match_a_hand_computed_episode() {
        // One episode of three steps ending in a terminal state, one cut after two (its second
        // step has no target), gamma 0.5.
        let rewards = t(&[1.0, 0.0, 2.0, 1.0, 3.0, 0.0], &[3, 2]);
        let terminated = t(&[0.0, 0.0, 0.0, 0.0, 1.0, 0.0], &[3, 2]);
        let valid = t(&[1.0, 1.0, 1.0, 0.0, 1.0, 0.0], &[3, 2]);
        let next = t(&[4.0, 8.0, 6.0, 2.0, 9.0, 0.0], &[3, 2]);
        let one_step = {
            let mut c = TrainConfig::default();
            c.q.gamma = 0.5;
            c.q.td_lambda = 0.0;
            c
        };
        let got = td_targets(&rewards, &terminated, &next, &valid, &one_step);
        // r + 0.5 * next where not terminal: [1 + 2, 0 + 4; 2 + 3, 1 + 1; 3 + 0, 0 + 0].
        let want = t(&[3.0, 4.0, 5.0, 2.0, 3.0, 0.0], &[3, 2]);
        assert!(got.allclose(&want, 1e-6, 1e-6, false), "{got}");
        // TD(0.5), episode 0 backwards: G2 = 3; G1 = 2 + 0.5 (0.5 * 6 + 0.5 * 3) = 4.25;
        // G0 = 1 + 0.5 (0.5 * 4 + 0.5 * 4.25) = 3.0625. Episode 1: step 1 has no target, so
        // G0 = 0 + 0.5 * 8 = 4, the one-step target.
        let lambda = {
            let mut c = one_step.clone();
            c.q.td_lambda = 0.5;
            c
        };
        let got = td_targets(&rewards, &terminated, &next, &valid, &lambda);
        let (g0, g1) = (got.get(0), got.get(1));
        assert!((g0.double_value(&[0]) - 3.0625).abs() < 1e-6, "{got}");
        assert!((g1.double_value(&[0]) - 4.25).abs() < 1e-6, "{got}");
        assert!((got.double_value(&[2, 0]) - 3.0).abs() < 1e-6 && (g0.double_value(&[1]) - 4.0).abs() < 1e-6, "{got}");
        // At lambda = 1 with no cut, the Monte-Carlo return: 1 + 0.5 (2 + 0.5 * 3) = 2.75.
        let mc = {
            let mut c = one_step.clone();
            c.q.td_lambda = 1.0;
            c
        };
        assert!((td_targets(&rewards, &terminated, &next, &valid, &mc).double_value(&[0, 0]) - 2.75).abs() < 1e-6);
    }
}
