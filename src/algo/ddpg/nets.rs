//! The deterministic actor-critic family's networks (MADDPG, MATD3): a deterministic actor that
//! maps an agent's observation to its action in the action box, and a centralised critic `Q_i`
//! per agent on the global state and every agent's action (Lowe et al. 2017). Either one pair
//! shared by the agents, with the agent id one-hot in the inputs (CN's agents are alike), or a
//! pair per agent: both are one set of batched weights `[G, in, out]`, G = 1 or N, so the agents
//! run in one matrix product either way.

use tch::{nn, Kind, Tensor};

use crate::config::TrainConfig;
use crate::env::{ActionSpace, EnvInfo};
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

/// The deterministic actors: `o_i -> a_i` in `[low, high]^A` through a tanh.
#[derive(Debug)]
pub struct DeterministicActor {
    mlp: GroupMlp,
    grouping: Grouping,
    pub action_dim: i64,
    pub low: f64,
    pub high: f64,
}

impl DeterministicActor {
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        p: nn::Path,
        obs_dim: i64,
        action_dim: i64,
        n_agents: i64,
        hidden: i64,
        shared: bool,
        low: f64,
        high: f64,
    ) -> DeterministicActor {
        let grouping = Grouping { n_agents, shared };
        let mlp = GroupMlp::new(p, grouping.groups(), obs_dim + grouping.id_width(), hidden, action_dim);
        DeterministicActor { mlp, grouping, action_dim, low, high }
    }

    /// The run's actors under `p`, sized by `info` and `config` (`ddpg_hidden`, `ddpg_shared`).
    pub fn for_run(p: nn::Path, info: &EnvInfo, config: &TrainConfig) -> anyhow::Result<DeterministicActor> {
        let (dim, low, high) = continuous(info, config)?;
        let (n, hidden) = (info.n_agents as i64, config.ddpg.hidden as i64);
        Ok(DeterministicActor::new(p, info.obs_dim as i64, dim, n, hidden, config.ddpg.shared, low, high))
    }

    /// `obs [M, N, obs]` -> `(actions [M, N, A], pre-activations [M, N, A])`; MADDPG's actor
    /// loss penalises the pre-activations a little so that the tanh does not saturate.
    pub fn forward(&self, obs: &Tensor) -> (Tensor, Tensor) {
        let pre = self.grouping.apply(&self.mlp, obs);
        let (mid, half) = ((self.high + self.low) / 2.0, (self.high - self.low) / 2.0);
        (pre.tanh() * half + mid, pre)
    }

    /// The actions of `B` agent rows (environment-major): `obs [B, obs] -> [B, A]`.
    pub fn act(&self, obs: &Tensor) -> Tensor {
        let n = self.grouping.n_agents;
        let rows = obs.size()[0];
        self.forward(&obs.view([rows / n, n, -1])).0.view([rows, -1])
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
            let actor = DeterministicActor::new(vs.root(), 3, 2, 4, 16, shared, -1.0, 1.0);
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
        let shifted = DeterministicActor::new(vs.root(), 3, 2, 2, 8, true, 0.0, 2.0);
        let (a, _) = shifted.forward(&(Tensor::randn([6, 2, 3], (Kind::Float, Device::Cpu)) * 100.0));
        assert!(a.min().double_value(&[]) >= 0.0 && a.max().double_value(&[]) <= 2.0);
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
