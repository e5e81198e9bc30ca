//! The networks of one learner, for every variant: VQGC, the group consensus policy (GCP, a
//! hypernetwork fed with `e^j`), the group-guided policy (GGP, MLP + GRU + MLP over `[o, e^j]`)
//! and the centralised critic on the global state. `act` is what the runner calls at each step,
//! `evaluate_chunk` what the trainer calls on stored sequences.

use tch::{nn, nn::Module, Kind, Tensor};

use super::{
    dist::ActionDist,
    gru::GruCell,
    hyper::HyperPolicy,
    vq::{VqShape, Vqgc},
};
use crate::config::{Combine, TrainConfig, Variant};
use crate::env::{ActionSpace, EnvInfo};

#[derive(Debug)]
struct Ggp {
    input: nn::Linear,
    gru: GruCell,
    head_hidden: nn::Linear,
    head: nn::Linear,
}

#[derive(Debug)]
pub struct Policy {
    pub variant: Variant,
    combine: Combine,
    pub vq: Option<Vqgc>,
    gcp: Option<HyperPolicy>,
    ggp: Option<Ggp>,
    log_std: Option<Tensor>,
    critic: nn::Sequential,
    /// Width of the GGP's recurrent state (0 without a GGP).
    pub hidden_dim: i64,
    /// Numbers per agent in an action: 1 (an index) or the continuous dimension.
    pub action_width: i64,
    pub discrete: bool,
}

/// One history token: the observation, the previous action (one-hot when discrete) and the
/// previous reward.
pub fn token_dim(info: &EnvInfo) -> i64 {
    let action = match info.action_space {
        ActionSpace::Discrete { n } => n,
        ActionSpace::Continuous { dim, .. } => dim,
    };
    (info.obs_dim + action + 1) as i64
}

impl Policy {
    /// Builds the networks under `root`: parameters named `actor.*` (GCP, GGP, log-std),
    /// `critic.*` and `vq.*`, one optimiser each.
    pub fn new(root: &nn::Path, info: &EnvInfo, config: &TrainConfig) -> Policy {
        let variant = config.variant;
        let (discrete, head_dim) = match info.action_space {
            ActionSpace::Discrete { n } => (true, n as i64),
            ActionSpace::Continuous { dim, .. } => (false, dim as i64),
        };
        let d = config.embedding_dim as i64;
        let vq = variant.uses_vq().then(|| {
            let shape = VqShape {
                token_dim: token_dim(info),
                context: config.context_length as i64,
                dim: d,
                heads: config.attention_heads as i64,
                entries: config.codebook_entries(info.n_agents) as i64,
            };
            Vqgc::new(root / "vq", shape, config.snapshot_buffer)
        });
        let actor = root / "actor";
        let gcp = variant.uses_gcp().then(|| HyperPolicy::new(&actor / "gcp", d, config.gcp_hidden as i64, head_dim));
        let hidden = config.ggp_hidden as i64;
        let ggp = variant.uses_ggp().then(|| {
            let p = &actor / "ggp";
            let in_dim = info.obs_dim as i64 + if variant.uses_vq() { d } else { 0 };
            let head = config.ggp_head_hidden as i64;
            Ggp {
                input: nn::linear(&p / "input", in_dim, hidden, Default::default()),
                gru: GruCell::new(&p / "gru", hidden, hidden),
                head_hidden: nn::linear(&p / "head_hidden", hidden, head, Default::default()),
                head: nn::linear(
                    &p / "head",
                    head,
                    head_dim,
                    nn::LinearConfig { ws_init: nn::Init::Randn { mean: 0.0, stdev: 0.01 }, ..Default::default() },
                ),
            }
        });
        let log_std = (!discrete).then(|| actor.var("log_std", &[head_dim], nn::Init::Const(-0.5)));
        let c = root / "critic";
        let ch = config.critic_hidden as i64;
        let critic = nn::seq()
            .add(nn::linear(&c / "l1", info.state_dim as i64, ch, Default::default()))
            .add_fn(|x| x.tanh())
            .add(nn::linear(&c / "l2", ch, ch, Default::default()))
            .add_fn(|x| x.tanh())
            .add(nn::linear(&c / "out", ch, 1, Default::default()));
        Policy {
            variant,
            combine: config.combine,
            vq,
            gcp,
            hidden_dim: if ggp.is_some() { hidden } else { 0 },
            ggp,
            log_std,
            critic,
            action_width: if discrete { 1 } else { head_dim },
            discrete,
        }
    }

    /// Whether the GCP takes part at this stage of training (jump-start: only after
    /// `jump * total_steps`; always when there is no GGP).
    pub fn gcp_acts(&self, step: u64, config: &TrainConfig) -> bool {
        self.gcp.is_some() && (self.ggp.is_none() || step as f64 >= config.jump * config.total_steps as f64)
    }

    /// The acting distribution for a batch of agents. `obs [B, obs]`, `group [B, D]` (`e^j`;
    /// `None` for MAPPO), `hidden [B, H]` (already reset where an episode starts).
    pub fn act(&self, obs: &Tensor, group: Option<&Tensor>, hidden: &Tensor, gcp_active: bool) -> (ActionDist, Tensor) {
        let (gg, hidden) = match &self.ggp {
            Some(ggp) => {
                let x = self.ggp_input(obs, group).apply(&ggp.input).tanh();
                let h = ggp.gru.step(&x, hidden);
                (Some(h.apply(&ggp.head_hidden).tanh().apply(&ggp.head)), h)
            }
            None => (None, hidden.shallow_clone()),
        };
        let gc = self.gcp_head(group, gcp_active);
        (ActionDist::combine(gc.as_ref(), gg.as_ref(), self.log_std.as_ref(), self.combine), hidden)
    }

    /// Log-probabilities and entropies of stored actions over a chunk of L steps of B sequences:
    /// `obs [L, B, obs]`, `group [L, B, D]`, `h0 [B, H]`, `masks [L, B]` (0 where an episode
    /// starts), `actions [L, B]` or `[L, B, A]`. Returns `([L, B], [L, B])`.
    pub fn evaluate_chunk(
        &self,
        obs: &Tensor,
        group: Option<&Tensor>,
        h0: &Tensor,
        masks: &Tensor,
        actions: &Tensor,
        gcp_active: bool,
    ) -> (Tensor, Tensor) {
        let (l, b) = (obs.size()[0], obs.size()[1]);
        let flat = |t: &Tensor| t.flatten(0, 1);
        let gg = self.ggp.as_ref().map(|ggp| {
            let group = group.map(flat);
            let x = self.ggp_input(&flat(obs), group.as_ref()).apply(&ggp.input).tanh().view([l, b, -1]);
            let mut h = h0.shallow_clone();
            let mut outs = Vec::with_capacity(l as usize);
            for t in 0..l {
                h = &h * masks.get(t).unsqueeze(-1);
                h = ggp.gru.step(&x.get(t), &h);
                outs.push(h.shallow_clone());
            }
            Tensor::stack(&outs, 0).flatten(0, 1).apply(&ggp.head_hidden).tanh().apply(&ggp.head)
        });
        let gc = self.gcp_head(group.map(flat).as_ref(), gcp_active);
        let dist = ActionDist::combine(gc.as_ref(), gg.as_ref(), self.log_std.as_ref(), self.combine);
        let actions = if self.discrete { flat(actions) } else { actions.flatten(0, 1) };
        (dist.log_prob(&actions).view([l, b]), dist.entropy().view([l, b]))
    }

    /// `[B]` value of `state [B, state]` (on the normalised scale when value normalisation is on).
    pub fn value(&self, state: &Tensor) -> Tensor {
        self.critic.forward(state).squeeze_dim(-1)
    }

    fn ggp_input(&self, obs: &Tensor, group: Option<&Tensor>) -> Tensor {
        match (self.variant.uses_vq(), group) {
            (true, Some(e)) => Tensor::cat(&[obs, e], -1),
            (true, None) => panic!("the GGP of {} needs e^j", self.variant.name()),
            (false, _) => obs.shallow_clone(),
        }
    }

    fn gcp_head(&self, group: Option<&Tensor>, gcp_active: bool) -> Option<Tensor> {
        let (Some(gcp), true) = (&self.gcp, gcp_active) else { return None };
        let group = group.expect("the GCP needs e^j");
        if group.requires_grad() {
            return Some(gcp.forward(group));
        }
        // A detached e^j takes at most K distinct values: generate the base networks once per
        // distinct entry, not once per agent and step (the hypernetwork dominates the cost).
        let (distinct, inverse, _) = group.unique_dim(0, false, true, false);
        Some(gcp.forward(&distinct).index_select(0, &inverse))
    }

    /// The current codebook `[K, D]`, when there is one.
    pub fn codebook(&self) -> Option<Tensor> {
        self.vq.as_ref().map(|vq| vq.codebook.detach().copy())
    }
}

/// Zeros `[B, H]`: the recurrent state at an episode's start.
pub fn initial_hidden(batch: i64, hidden_dim: i64) -> Tensor {
    Tensor::zeros([batch, hidden_dim], (Kind::Float, tch::Device::Cpu))
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    fn info(discrete: bool) -> EnvInfo {
        EnvInfo {
            n_agents: 2,
            obs_dim: 6,
            state_dim: 12,
            action_space: if discrete {
                ActionSpace::Discrete { n: 5 }
            } else {
                ActionSpace::Continuous { dim: 2, low: -1.0, high: 1.0 }
            },
            episode_limit: 25,
        }
    }

    #[test]
    fn every_variant_builds_and_evaluating_a_chunk_reproduces_acting() {
        for discrete in [true, false] {
            for variant in [Variant::Cos, Variant::Mappo, Variant::CosNoGcp, Variant::CosNoGgp] {
                let vs = nn::VarStore::new(Device::Cpu);
                let config = TrainConfig { variant, ..Default::default() };
                let policy = Policy::new(&vs.root(), &info(discrete), &config);
                let (l, b) = (4, 3);
                let obs = Tensor::randn([l, b, 6], (Kind::Float, Device::Cpu));
                let tokens = Tensor::randn([l * b, 1, token_dim(&info(discrete))], (Kind::Float, Device::Cpu));
                let group = policy.vq.as_ref().map(|vq| vq.forward(&tokens).entry.detach().view([l, b, -1]));
                let masks =
                    Tensor::from_slice(&[1.0f32, 1.0, 1.0, 1.0, 0.0, 1.0, 1.0, 1.0, 1.0, 0.0, 1.0, 1.0]).view([l, b]);
                let mut h = initial_hidden(b, policy.hidden_dim);
                let (mut logps, mut actions) = (vec![], vec![]);
                for t in 0..l {
                    h = &h * masks.get(t).unsqueeze(-1);
                    let g = group.as_ref().map(|g| g.get(t));
                    let (dist, h2) = policy.act(&obs.get(t), g.as_ref(), &h, true);
                    h = h2;
                    let a = dist.sample();
                    logps.push(dist.log_prob(&a));
                    actions.push(a);
                }
                let actions = Tensor::stack(&actions, 0);
                let (logp, entropy) = policy.evaluate_chunk(
                    &obs,
                    group.as_ref(),
                    &initial_hidden(b, policy.hidden_dim),
                    &masks,
                    &actions,
                    true,
                );
                let want = Tensor::stack(&logps, 0);
                assert!(logp.allclose(&want, 1e-4, 1e-5, false), "{variant:?} discrete={discrete}");
                assert_eq!(entropy.size(), vec![l, b]);
            }
        }
    }

    #[test]
    fn jump_start_keeps_the_gcp_out_until_its_fraction_of_training() {
        let vs = nn::VarStore::new(Device::Cpu);
        let config = TrainConfig { total_steps: 1000, jump: 0.3, ..Default::default() };
        let policy = Policy::new(&vs.root(), &info(true), &config);
        assert!(!policy.gcp_acts(299, &config) && policy.gcp_acts(300, &config));
        let no_ggp = TrainConfig { variant: Variant::CosNoGgp, ..config.clone() };
        let vs = nn::VarStore::new(Device::Cpu);
        assert!(
            Policy::new(&vs.root(), &info(true), &no_ggp).gcp_acts(0, &no_ggp),
            "without a GGP the GCP always acts"
        );
        let mappo = TrainConfig { variant: Variant::Mappo, ..config };
        let vs = nn::VarStore::new(Device::Cpu);
        assert!(!Policy::new(&vs.root(), &info(true), &mappo).gcp_acts(999, &mappo));
    }
}
