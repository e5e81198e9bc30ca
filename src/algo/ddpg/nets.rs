//! The deterministic actor-critic family's networks (MADDPG, MATD3): an actor that maps an
//! agent's observation to its action in the action box (deterministic, or the MADDPG authors'
//! Gaussian with a learned spread), and a centralised critic `Q_i`
//! per agent on the global state and every agent's action (Lowe et al. 2017). Either one pair
//! shared by the agents, with the agent id one-hot in the inputs (CN's agents are alike), or a
//! pair per agent: both are one set of batched weights `[G, in, out]`, G = 1 or N, so the agents
//! run in one matrix product either way.

use tch::{nn, Kind, Tensor};

use super::settings::ActorKind;
use crate::config::TrainConfig;
use crate::env::{ActionSpace, EnvInfo};
use crate::nn::dist::ActionDist;
use crate::nn::layers::{agent_ids, pytorch_uniform};

/// The action dimension and box of a continuous action space.
fn continuous(info: &EnvInfo, config: &TrainConfig) -> anyhow::Result<(i64, f64, f64)> {
    let ActionSpace::Continuous { dim, low, high } = info.action_space else {
        anyhow::bail!(
            "--variant {} acts on continuous actions only, and this environment's are discrete: choose a c-CN scenario",
            config.variant.name()
        )
    };
    Ok((dim as i64, low as f64, high as f64))
}

/// `G` linear layers applied at once: `x [G, R, in] -> [G, R, out]`, PyTorch's initialisation.
#[derive(Debug)]
struct GroupLinear {
    w: Tensor,
    b: Tensor,
}

impl GroupLinear {
    fn new(p: nn::Path, groups: i64, in_dim: i64, out_dim: i64) -> GroupLinear {
        let init = pytorch_uniform(in_dim);
        GroupLinear {
            w: p.var("weight", &[groups, in_dim, out_dim], init),
            b: p.var("bias", &[groups, 1, out_dim], init),
        }
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        x.matmul(&self.w) + &self.b
    }
}

/// Two hidden ReLU layers and a linear output, one set per group (MADDPG's `mlp_model`).
#[derive(Debug)]
struct GroupMlp {
    layers: [GroupLinear; 3],
}

impl GroupMlp {
    fn new(p: nn::Path, groups: i64, in_dim: i64, hidden: i64, out_dim: i64) -> GroupMlp {
        GroupMlp {
            layers: [
                GroupLinear::new(&p / "l1", groups, in_dim, hidden),
                GroupLinear::new(&p / "l2", groups, hidden, hidden),
                GroupLinear::new(&p / "out", groups, hidden, out_dim),
            ],
        }
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        let h = self.layers[0].forward(x).relu();
        let h = self.layers[1].forward(&h).relu();
        self.layers[2].forward(&h)
    }
}

/// How `[M, N, ..]` agent rows meet the groups' weights: shared, all `M N` rows in the one
/// group; per agent, agent i's `M` rows in group i.
#[derive(Clone, Copy, Debug)]
struct Grouping {
    n_agents: i64,
    shared: bool,
}

impl Grouping {
    fn groups(self) -> i64 {
        if self.shared {
            1
        } else {
            self.n_agents
        }
    }

    /// Extra inputs: the agent id where the networks are shared.
    fn id_width(self) -> i64 {
        if self.shared {
            self.n_agents
        } else {
            0
        }
    }

    /// `x [M, N, in]` -> the network's output `[M, N, out]`, with the id appended when shared.
    fn apply(self, mlp: &GroupMlp, x: &Tensor) -> Tensor {
        let (m, n) = (x.size()[0], x.size()[1]);
        if self.shared {
            let ids = agent_ids(m * n, n, x.device()).view([m, n, n]);
            mlp.forward(&Tensor::cat(&[x.shallow_clone(), ids], -1).view([1, m * n, -1])).view([m, n, -1])
        } else {
            mlp.forward(&x.transpose(0, 1)).transpose(0, 1).contiguous()
        }
    }
}

/// The actors: `o_i -> a_i` in `[low, high]^A` through a tanh. Deterministic (DDPG's), or
/// Gaussian (the MADDPG authors' continuous actor): the network then gives a mean and a log-std
/// per action dimension, and the action is the tanh of a reparameterised sample, so the actor
/// loss reaches the spread as well as the mean.
#[derive(Debug)]
pub struct ContinuousActor {
    mlp: GroupMlp,
    grouping: Grouping,
    gaussian: bool,
    pub action_dim: i64,
    pub low: f64,
    pub high: f64,
}

/// A Gaussian actor's log-std is kept in this range: below, it cannot be told from a
/// deterministic actor through the tanh; above, every sample is at the box's corners.
pub const LOG_STD_RANGE: (f64, f64) = (-5.0, 2.0);

impl ContinuousActor {
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        p: nn::Path,
        obs_dim: i64,
        action_dim: i64,
        n_agents: i64,
        hidden: i64,
        shared: bool,
        gaussian: bool,
        (low, high): (f64, f64),
    ) -> ContinuousActor {
        let grouping = Grouping { n_agents, shared };
        let out_dim = if gaussian { 2 * action_dim } else { action_dim };
        let mlp = GroupMlp::new(p, grouping.groups(), obs_dim + grouping.id_width(), hidden, out_dim);
        ContinuousActor { mlp, grouping, gaussian, action_dim, low, high }
    }

    /// The run's actors under `p`, sized by `info` and `config` (`ddpg_hidden`, `ddpg_shared`,
    /// `ddpg_actor`).
    pub fn for_run(p: nn::Path, info: &EnvInfo, config: &TrainConfig) -> anyhow::Result<ContinuousActor> {
        let (dim, low, high) = continuous(info, config)?;
        let (n, hidden) = (info.n_agents as i64, config.ddpg.hidden as i64);
        let gaussian = config.ddpg.actor == ActorKind::Gaussian;
        Ok(ContinuousActor::new(p, info.obs_dim as i64, dim, n, hidden, config.ddpg.shared, gaussian, (low, high)))
    }

    /// `obs [M, N, obs]` -> the network's parameters of the actions: the pre-activation means
    /// `[M, N, A]` and, for a Gaussian actor, the log-stds `[M, N, A]`.
    fn heads(&self, obs: &Tensor) -> (Tensor, Option<Tensor>) {
        let out = self.grouping.apply(&self.mlp, obs);
        if !self.gaussian {
            return (out, None);
        }
        let parts = out.split(self.action_dim, -1);
        (parts[0].shallow_clone(), Some(parts[1].clamp(LOG_STD_RANGE.0, LOG_STD_RANGE.1)))
    }

    /// `x` mapped into the action box by a tanh.
    fn squash(&self, x: &Tensor) -> Tensor {
        crate::nn::dist::squash(x, self.low, self.high)
    }

    /// `obs [M, N, obs]` -> `(actions [M, N, A], the network's outputs [M, N, A or 2A])`: the
    /// deterministic action, or a Gaussian actor's sample (differentiable in its mean and
    /// log-std). MADDPG's actor loss penalises the outputs a little (its code's `p_reg`), so
    /// that the tanh does not saturate.
    pub fn forward(&self, obs: &Tensor) -> (Tensor, Tensor) {
        match self.heads(obs) {
            (mean, None) => (self.squash(&mean), mean),
            (mean, Some(log_std)) => {
                let sample = &mean + mean.randn_like() * log_std.exp();
                (self.squash(&sample), Tensor::cat(&[mean, log_std], -1))
            }
        }
    }

    /// A Gaussian actor's log-stds in the outputs [`forward`](Self::forward) gave; none for a
    /// deterministic actor.
    pub fn log_std_of(&self, outputs: &Tensor) -> Option<Tensor> {
        self.gaussian.then(|| outputs.narrow(-1, self.action_dim, self.action_dim))
    }

    /// The action distribution of `B` agent rows (environment-major), `obs [B, obs]`: the
    /// deterministic action with exploration noise of `noise_std`, or the Gaussian actor's own.
    pub fn dist(&self, obs: &Tensor, noise_std: f64) -> ActionDist {
        let n = self.grouping.n_agents;
        let rows = obs.size()[0];
        let (low, high) = (self.low, self.high);
        match self.heads(&obs.view([rows / n, n, -1])) {
            (mean, None) => {
                ActionDist::Deterministic { action: self.squash(&mean).view([rows, -1]), noise_std, low, high }
            }
            (mean, Some(log_std)) => {
                ActionDist::Squashed { mean: mean.view([rows, -1]), log_std: log_std.view([rows, -1]), low, high }
            }
        }
    }

    /// The most likely action of `B` agent rows: the deterministic action, or the tanh of the
    /// Gaussian's mean.
    pub fn act(&self, obs: &Tensor) -> Tensor {
        self.dist(obs, 0.0).mode()
    }
}

/// The centralised critics `Q_i(s, a_1, ..., a_N)`, one output per agent.
#[derive(Debug)]
pub struct CentralCritic {
    mlp: GroupMlp,
    grouping: Grouping,
}

impl CentralCritic {
    pub fn new(
        p: nn::Path,
        state_dim: i64,
        action_dim: i64,
        n_agents: i64,
        hidden: i64,
        shared: bool,
    ) -> CentralCritic {
        let grouping = Grouping { n_agents, shared };
        let in_dim = state_dim + n_agents * action_dim + grouping.id_width();
        CentralCritic { mlp: GroupMlp::new(p, grouping.groups(), in_dim, hidden, 1), grouping }
    }

    /// The run's critics under `p`, sized by `info` and `config`.
    pub fn for_run(p: nn::Path, info: &EnvInfo, config: &TrainConfig) -> anyhow::Result<CentralCritic> {
        let (dim, _, _) = continuous(info, config)?;
        let (n, s, hidden) = (info.n_agents as i64, info.state_dim as i64, config.ddpg.hidden as i64);
        Ok(CentralCritic::new(p, s, dim, n, hidden, config.ddpg.shared))
    }

    /// `Q_i` of every agent for one joint action: `state [M, S]`, `actions [M, N, A]` -> `[M, N]`.
    pub fn values(&self, state: &Tensor, actions: &Tensor) -> Tensor {
        let (m, n) = (actions.size()[0], actions.size()[1]);
        self.values_per_agent(state, &actions.view([m, 1, -1]).expand([m, n, -1], false))
    }

    /// `Q_i` of agent i for a joint action of its own: `joint [M, N, N A]` (row i: the joint
    /// action agent i is valued at) -> `[M, N]`. The actor update asks this with agent i's own
    /// action from its actor and the others' from the buffer.
    pub fn values_per_agent(&self, state: &Tensor, joint: &Tensor) -> Tensor {
        let (m, n) = (joint.size()[0], joint.size()[1]);
        let state = state.unsqueeze(1).expand([m, n, -1], false);
        self.grouping.apply(&self.mlp, &Tensor::cat(&[state, joint.shallow_clone()], -1)).squeeze_dim(-1)
    }
}

/// For every agent i, the joint action with agent i's entry from `own [M, N, A]` and the
/// others' from `taken [M, N, A]`: `[M, N (i), N A]`.
pub fn joint_with_own(own: &Tensor, taken: &Tensor) -> Tensor {
    let (m, n) = (taken.size()[0], taken.size()[1]);
    let eye = Tensor::eye(n, (Kind::Float, taken.device())).view([1, n, n, 1]);
    let own = own.unsqueeze(1).expand([m, n, n, -1], false);
    let taken = taken.unsqueeze(1).expand([m, n, n, -1], false);
    (&eye * own + (1.0f64 - &eye) * taken).view([m, n, -1])
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    #[test]
    fn actions_stay_in_the_box_and_rows_act_as_their_own_agent() {
        for shared in [true, false] {
            tch::manual_seed(0);
            let vs = nn::VarStore::new(Device::Cpu);
            let actor = ContinuousActor::new(vs.root(), 3, 2, 4, 16, shared, false, (-1.0, 1.0));
            let obs = Tensor::randn([5, 4, 3], (Kind::Float, Device::Cpu)) * 100.0;
            let (a, _) = actor.forward(&obs);
            assert_eq!(a.size(), vec![5, 4, 2]);
            assert!(a.abs().max().double_value(&[]) <= 1.0, "shared={shared}");
            // Acting on flat rows is the same function as the batched forward.
            assert!(actor.act(&obs.view([20, 3])).allclose(&a.view([20, 2]), 1e-6, 1e-6, false));
            // Agent 0 of one sample does not depend on what agent 1 observes.
            let other = obs.copy();
            let _ = other.get(0).get(1).fill_(7.0);
            let (b, _) = actor.forward(&other);
            assert!(b.get(0).get(0).allclose(&a.get(0).get(0), 1e-6, 1e-6, false));
            // The same observation gives different actions to different agents (their ids or
            // their own weights).
            let same = obs.get(0).get(0).view([1, 1, 3]).expand([1, 4, 3], false).contiguous();
            let (c, _) = actor.forward(&same);
            assert!(!c.get(0).get(0).allclose(&c.get(0).get(1), 1e-4, 1e-4, false), "shared={shared}");
        }
        let vs = nn::VarStore::new(Device::Cpu);
        let shifted = ContinuousActor::new(vs.root(), 3, 2, 2, 8, true, false, (0.0, 2.0));
        let (a, _) = shifted.forward(&(Tensor::randn([6, 2, 3], (Kind::Float, Device::Cpu)) * 100.0));
        assert!(a.min().double_value(&[]) >= 0.0 && a.max().double_value(&[]) <= 2.0);
    }

    #[test]
    fn a_gaussian_actor_samples_in_the_box_around_its_squashed_mean_and_its_loss_reaches_the_spread() {
        tch::manual_seed(0);
        let vs = nn::VarStore::new(Device::Cpu);
        let actor = ContinuousActor::new(vs.root(), 3, 2, 4, 16, true, true, (-1.0, 1.0));
        let obs = Tensor::randn([50, 4, 3], (Kind::Float, Device::Cpu));
        let (a, outputs) = actor.forward(&obs);
        assert_eq!((a.size(), outputs.size()), (vec![50, 4, 2], vec![50, 4, 4]));
        assert!(a.abs().max().double_value(&[]) <= 1.0);
        // Two calls draw two samples; the deterministic actor's are one action.
        let (b, _) = actor.forward(&obs);
        assert!((&a - &b).abs().mean(Kind::Float).double_value(&[]) > 0.05, "a spread near 1 at the start");
        // The mode is the squashed mean, the samples spread around it.
        let rows = obs.view([200, 3]);
        let dist = actor.dist(&rows, 0.0);
        let mean = outputs.narrow(-1, 0, 2).view([200, 2]).tanh();
        assert!(dist.mode().allclose(&mean, 1e-6, 1e-6, false));
        assert!(actor.act(&rows).allclose(&mean, 1e-6, 1e-6, false));
        let sample = dist.sample();
        assert!(sample.abs().max().double_value(&[]) <= 1.0 && !sample.allclose(&mean, 1e-3, 1e-3, false));
        let log_std = actor.log_std_of(&outputs).expect("a Gaussian actor has a spread");
        assert!(
            log_std.min().double_value(&[]) >= LOG_STD_RANGE.0 && log_std.max().double_value(&[]) <= LOG_STD_RANGE.1
        );
        // The loss of a sample reaches the weights that make the log-std (the reparameterised
        // sample): the output layer's last A columns get a gradient.
        a.square().sum(Kind::Float).backward();
        let out = vs.variables().into_iter().find(|(k, _)| k == "out.weight").unwrap().1;
        let spread_grad = out.grad().narrow(-1, 2, 2).abs().sum(Kind::Float).double_value(&[]);
        assert!(spread_grad > 0.0, "no gradient reached the spread");
        let quiet = ContinuousActor::new(nn::VarStore::new(Device::Cpu).root(), 3, 2, 4, 16, true, false, (-1.0, 1.0));
        assert!(quiet.log_std_of(&quiet.forward(&obs).1).is_none());
    }

    #[test]
    fn the_critic_values_each_agents_joint_action() {
        let vs = nn::VarStore::new(Device::Cpu);
        let critic = CentralCritic::new(vs.root(), 5, 2, 3, 16, false);
        let state = Tensor::randn([4, 5], (Kind::Float, Device::Cpu));
        let taken = Tensor::randn([4, 3, 2], (Kind::Float, Device::Cpu));
        let own = Tensor::randn([4, 3, 2], (Kind::Float, Device::Cpu));
        let joint = joint_with_own(&own, &taken);
        // Row i is the taken joint action with agent i's entry replaced by its own.
        for i in 0..3 {
            let mut want = taken.copy();
            want.get(0).get(i).copy_(&own.get(0).get(i));
            let _ = &mut want;
            assert!(joint.get(0).get(i).allclose(&want.get(0).view([-1]), 0.0, 0.0, false), "agent {i}");
        }
        let q = critic.values_per_agent(&state, &joint);
        assert_eq!(q.size(), vec![4, 3]);
        // With every row the same joint action it is `values`.
        let same = critic.values_per_agent(&state, &taken.view([4, 1, 6]).expand([4, 3, 6], false));
        assert!(same.allclose(&critic.values(&state, &taken), 1e-6, 1e-6, false));
    }
}
