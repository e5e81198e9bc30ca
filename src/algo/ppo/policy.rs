//! The PPO family's networks (CoS, its ablations, MAPPO): VQGC, the group consensus policy (GCP,
//! a hypernetwork fed with `e^j`), the group-guided policy (GGP, MLP + GRU + MLP over
//! `[o, e^j]`) and the centralised critic on the global state. `Actor::act` is what the runner
//! calls at each step, `evaluate_chunk` what the update calls on stored sequences.

use anyhow::{bail, Result};
use tch::{nn, nn::Module, Device, Kind, Tensor};

use super::vq::{VqShape, Vqgc};
use crate::algo::family::{token_width, Acted, Acting, Actor, GroupPoints, Groups, StepInput};
use crate::algo::rollout::Rollout;
use crate::config::{Combine, TrainConfig, Variant, VqToken};
use crate::env::{ActionSpace, EnvInfo};
use crate::nn::{
    dist::ActionDist,
    gru::GruCell,
    hyper::HyperPolicy,
    layers::{HiddenLayer, Layers},
};

#[derive(Debug)]
struct Ggp {
    /// LayerNorm on `o` (`input_norm`).
    norm: Option<nn::LayerNorm>,
    input: HiddenLayer,
    gru: GruCell,
    /// LayerNorm on the GRU's output (`layer_norm`); the recurrent state itself is carried raw.
    gru_norm: Option<nn::LayerNorm>,
    head_hidden: HiddenLayer,
    head: nn::Linear,
}

#[derive(Debug)]
pub struct Policy {
    pub variant: Variant,
    combine: Combine,
    pub vq: Option<Vqgc>,
    /// The codebook's K, kept apart from `vq` so that the GCP can evaluate while the VQ module
    /// trains on another thread (see `update::update`).
    codebook_entries: Option<i64>,
    /// Whether the GGP reads its teammates' groups (`ggp.team_groups`, with a VQ module).
    team_groups: bool,
    gcp: Option<HyperPolicy>,
    ggp: Option<Ggp>,
    /// The continuous actions' learned log standard deviations (none for discrete actions).
    log_std: Option<Tensor>,
    /// The centralised critic on the global state.
    critic: nn::Sequential,
    /// Width of the GGP's recurrent state (0 without a GGP).
    pub hidden_dim: i64,
    pub discrete: bool,
    /// Where the parameters live; whatever the networks are given must be there too.
    pub device: Device,
    /// What the VQGC's history tokens hold of the observation, and the agents per environment
    /// (the intention features are per agent of an environment).
    history: Option<VqToken>,
    history_width: Option<i64>,
    n_agents: usize,
}

/// One history token: what the encoder reads of the observation (the observation itself, or
/// its intention features: `vq_token`), the previous action (one-hot when discrete) and the
/// previous reward.
pub fn token_dim(info: &EnvInfo, token: VqToken) -> i64 {
    token_width(info, observed_width(info, token))
}

/// How many numbers of a history token come from the observation.
pub fn observed_width(info: &EnvInfo, token: VqToken) -> i64 {
    match token {
        VqToken::Observation => info.obs_dim as i64,
        VqToken::Intention => super::intention::width(info.n_agents),
    }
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
        let d = config.vq.embedding_dim as i64;
        let layers = Layers {
            init: config.ppo.init,
            activation: config.ppo.activation,
            input_norm: config.ppo.input_norm,
            layer_norm: config.ppo.layer_norm,
        };
        let vq = variant.uses_vq().then(|| {
            let shape = VqShape {
                token_dim: token_dim(info, config.vq.token),
                context: config.vq.context_length as i64,
                dim: d,
                heads: config.vq.attention_heads as i64,
                entries: config.vq.codebook_entries(info.n_agents) as i64,
            };
            Vqgc::new(root / "vq", shape, config.vq.snapshot_buffer, config.vq)
        });
        let actor = root / "actor";
        let gcp = variant.uses_gcp().then(|| HyperPolicy::new(&actor / "gcp", d, config.gcp.hidden as i64, head_dim));
        let hidden = config.ggp.hidden as i64;
        let team_groups = config.ggp_reads_team_groups();
        let ggp = variant.uses_ggp().then(|| {
            let p = &actor / "ggp";
            let groups_width = match (variant.uses_vq(), team_groups) {
                (false, _) => 0,
                (true, false) => d,
                (true, true) => d + config.vq.codebook_entries(info.n_agents) as i64,
            };
            let in_dim = info.obs_dim as i64 + groups_width;
            let head = config.ggp.head_hidden as i64;
            Ggp {
                norm: layers.input_norm(&p / "norm", info.obs_dim as i64),
                input: layers.hidden(&p / "input", in_dim, hidden),
                gru: GruCell::new(&p / "gru", hidden, hidden, &layers),
                gru_norm: layers.hidden_norm(&p / "gru_norm", hidden),
                head_hidden: layers.hidden(&p / "head_hidden", hidden, head),
                head: layers.output(&p / "head", head, head_dim, 0.01),
            }
        });
        let log_std = (!discrete).then(|| actor.var("log_std", &[head_dim], nn::Init::Const(-0.5)));
        let critic = {
            let c = root / "critic";
            let ch = config.ppo.critic_hidden as i64;
            let mut critic = nn::seq();
            if let Some(norm) = layers.input_norm(&c / "norm", info.state_dim as i64) {
                critic = critic.add(norm);
            }
            critic
                .add(layers.hidden(&c / "l1", info.state_dim as i64, ch))
                .add(layers.hidden(&c / "l2", ch, ch))
                .add(layers.output(&c / "out", ch, 1, 1.0))
        };
        let hidden_dim = if ggp.is_some() { hidden } else { 0 };
        Policy {
            variant,
            combine: config.cos.combine,
            codebook_entries: vq.as_ref().map(|vq| vq.shape.entries),
            team_groups,
            vq,
            gcp,
            hidden_dim,
            ggp,
            log_std,
            critic,
            discrete,
            device: root.device(),
            history: variant.uses_vq().then_some(config.vq.token),
            history_width: variant.uses_vq().then(|| observed_width(info, config.vq.token)),
            n_agents: info.n_agents,
        }
    }

    /// Whether the policy has a GCP (CoS and its ablation without a GGP).
    pub fn has_gcp(&self) -> bool {
        self.gcp.is_some()
    }

    /// How much the GCP takes part at this stage of training, in [0, 1] (0: not at all).
    /// Jump-start: nothing before `jump * total_steps`, then a linear rise to 1 over
    /// `jump_ramp * total_steps`, so that switching the GCP on does not change the acting policy
    /// at once. Always 1 when there is no GGP.
    pub fn gcp_weight(&self, step: u64, config: &TrainConfig) -> f64 {
        if self.gcp.is_none() {
            return 0.0;
        }
        if self.ggp.is_none() {
            return 1.0;
        }
        let total = config.total_steps as f64;
        let since = step as f64 - config.cos.jump * total;
        if since < 0.0 {
            0.0
        } else if config.cos.jump_ramp <= 0.0 {
            1.0
        } else {
            // The first rollout after the jump already acts a little.
            ((since + 1.0) / (config.cos.jump_ramp * total)).min(1.0)
        }
    }

    /// The acting distribution for a batch of agents (what [`Actor::act`] gives). `obs [B, obs]`, `group [B, D]` (`e^j`;
    /// `None` for MAPPO), `hidden [B, H]` (already reset where an episode starts), `gcp_weight`
    /// the GCP's share (see [`Policy::gcp_weight`]). `group_index [B]` (j), when given, lets the
    /// GCP generate its networks once per codebook entry.
    pub fn act_with(
        &self,
        obs: &Tensor,
        group: Option<&Tensor>,
        group_index: Option<&Tensor>,
        hidden: &Tensor,
        gcp_weight: f64,
    ) -> Result<(ActionDist, Tensor)> {
        let (gg, hidden) = match &self.ggp {
            Some(ggp) => {
                let x = self.ggp_input(ggp, obs, group, group_index)?.apply(&ggp.input);
                let h = ggp.gru.step(&x, hidden);
                (Some(self.ggp_head(ggp, &h)), h)
            }
            None => (None, hidden.shallow_clone()),
        };
        let gc = self.gcp_head(group, group_index, gcp_weight)?;
        Ok((self.combine(gc.as_ref(), gg.as_ref(), gcp_weight)?, hidden))
    }

    fn combine(&self, gc: Option<&Tensor>, gg: Option<&Tensor>, gcp_weight: f64) -> Result<ActionDist> {
        ActionDist::combine(gc, gg, self.log_std.as_ref(), self.combine, gcp_weight)
    }

    fn ggp_head(&self, ggp: &Ggp, h: &Tensor) -> Tensor {
        let h = match &ggp.gru_norm {
            Some(norm) => h.apply(norm),
            None => h.shallow_clone(),
        };
        h.apply(&ggp.head_hidden).apply(&ggp.head)
    }

    /// Log-probabilities and entropies of stored actions over a chunk of L steps of B sequences:
    /// `obs [L, B, obs]`, `group [L, B, D]`, `h0 [B, H]`, `masks [L, B]` (0 where an episode
    /// starts), `actions [L, B]` or `[L, B, A]`, `group_index [L, B]` (optional, as in `act`).
    /// Returns `([L, B], [L, B])`.
    #[allow(clippy::too_many_arguments)]
    pub fn evaluate_chunk(
        &self,
        obs: &Tensor,
        group: Option<&Tensor>,
        group_index: Option<&Tensor>,
        h0: &Tensor,
        masks: &Tensor,
        actions: &Tensor,
        gcp_weight: f64,
    ) -> Result<(Tensor, Tensor)> {
        let (l, b) = (obs.size()[0], obs.size()[1]);
        let flat = |t: &Tensor| t.flatten(0, 1);
        let gg = match &self.ggp {
            Some(ggp) => {
                let (group, group_index) = (group.map(flat), group_index.map(flat));
                // The input layer of every step at once; only the recurrence goes step by step.
                let x = self.ggp_input(ggp, &flat(obs), group.as_ref(), group_index.as_ref())?.apply(&ggp.input);
                let (outs, _) = ggp.gru.unroll(&x.view([l, b, -1]), h0, Some(masks));
                Some(self.ggp_head(ggp, &outs.flatten(0, 1)))
            }
            None => None,
        };
        let gc = self.gcp_head(group.map(flat).as_ref(), group_index.map(flat).as_ref(), gcp_weight)?;
        let dist = self.combine(gc.as_ref(), gg.as_ref(), gcp_weight)?;
        let actions = if self.discrete { flat(actions) } else { actions.flatten(0, 1) };
        Ok((dist.log_prob(&actions).view([l, b]), dist.entropy().view([l, b])))
    }

    fn ggp_input(
        &self,
        ggp: &Ggp,
        obs: &Tensor,
        group: Option<&Tensor>,
        group_index: Option<&Tensor>,
    ) -> Result<Tensor> {
        let obs = match &ggp.norm {
            Some(norm) => obs.apply(norm),
            None => obs.shallow_clone(),
        };
        let obs = &obs;
        match (self.variant.uses_vq(), group) {
            (true, Some(e)) if self.team_groups => {
                let Some(index) = group_index else {
                    bail!("the GGP reads its teammates' groups (ggp.team_groups) and no group indices were given")
                };
                Ok(Tensor::cat(&[obs, e, &self.team_shares(index)?.to_kind(e.kind())], -1))
            }
            (true, Some(e)) => Ok(Tensor::cat(&[obs, e], -1)),
            (true, None) => bail!(
                "the GGP of {} reads e^j, and none was given: give the groups of its history",
                self.variant.name()
            ),
            (false, _) => Ok(obs.shallow_clone()),
        }
    }

    /// For each agent of `index [B]` (the rows in whole environments, each environment's agents
    /// side by side, as the runner and the chunks lay them), the share of its teammates in each
    /// codebook entry, `[B, K]`; zeros when it has none.
    fn team_shares(&self, index: &Tensor) -> Result<Tensor> {
        let (n, entries) = (self.n_agents as i64, self.codebook_entries.unwrap_or(1));
        let rows = index.size()[0];
        if rows % n != 0 {
            bail!("{rows} agent rows do not hold whole environments of {n} agents, so their teammates' groups cannot be counted");
        }
        let own = index.view([-1, n]).one_hot(entries).to_kind(Kind::Float);
        let others = own.sum_dim_intlist([1i64].as_slice(), true, Kind::Float) - &own;
        Ok((others / (n - 1).max(1) as f64).view([rows, entries]))
    }

    fn gcp_head(
        &self,
        group: Option<&Tensor>,
        group_index: Option<&Tensor>,
        gcp_weight: f64,
    ) -> Result<Option<Tensor>> {
        let (Some(gcp), true) = (&self.gcp, gcp_weight > 0.0) else { return Ok(None) };
        let Some(group) = group else {
            bail!(
                "the GCP of {} is generated from e^j, and none was given: give the groups of its history",
                self.variant.name()
            )
        };
        if group.requires_grad() {
            return Ok(Some(gcp.forward(group)));
        }
        // A detached e^j takes at most K distinct values: generate the base networks once per
        // entry, not once per agent and step (the hypernetwork dominates the cost).
        match (group_index, self.codebook_entries) {
            (Some(index), Some(entries)) => {
                // Rows with the same j carry the same e^j, so any of them fills entry j's row.
                let table = Tensor::zeros([entries, group.size()[1]], (group.kind(), group.device()))
                    .index_copy(0, index, group);
                Ok(Some(gcp.forward(&table).index_select(0, index)))
            }
            _ => {
                let (distinct, inverse, _) = group.unique_dim(0, false, true, false);
                Ok(Some(gcp.forward(&distinct).index_select(0, &inverse)))
            }
        }
    }
}

impl Actor for Policy {
    fn device(&self) -> Device {
        self.device
    }

    fn hidden_dim(&self) -> i64 {
        self.hidden_dim
    }

    fn acting(&self, step: u64, config: &TrainConfig) -> Acting {
        Acting { gcp_weight: self.gcp_weight(step, config), ..Acting::default() }
    }

    /// The encoder output `z_e` of the window's steps and the codebook entry each chose, the
    /// codebook as the centres.
    fn group_points(&self, rollout: &Rollout, window: usize) -> Result<Option<GroupPoints>> {
        let (Some(vq), Some(tokens)) = (&self.vq, &rollout.tokens) else { return Ok(None) };
        let window = window.clamp(1, rollout.steps) as i64;
        let first = rollout.steps as i64 - window;
        let q = tch::no_grad(|| vq.forward(&tokens.narrow(0, first, window).flatten(0, 1)));
        let codebook = tch::no_grad(|| vq.codebook.detach().flatten(0, -1));
        Ok(Some(GroupPoints {
            z: Vec::<f32>::try_from(q.z_e.to_kind(Kind::Float).flatten(0, -1))?,
            dim: q.z_e.size()[1] as usize,
            group: Vec::<i64>::try_from(&q.index)?,
            centres: Vec::<f32>::try_from(codebook)?,
            window,
        }))
    }

    fn history_width(&self) -> Option<i64> {
        self.history_width
    }

    fn history_features(&self, obs: &Tensor) -> Tensor {
        match self.history {
            Some(VqToken::Intention) => super::intention::features(obs, self.n_agents),
            _ => obs.shallow_clone(),
        }
    }

    fn groups(&self, window: &Tensor) -> Option<Groups> {
        let vq = self.vq.as_ref()?;
        let q = vq.forward(window);
        Some(Groups { embedding: vq.policy_embedding(&q, false), index: q.index })
    }

    fn group_count(&self) -> Option<i64> {
        self.codebook_entries
    }

    fn group_embedding(&self, index: &Tensor) -> Option<Tensor> {
        self.vq.as_ref().map(|vq| vq.embedding_of(index))
    }

    fn act(&self, input: StepInput<'_>, groups: Option<&Groups>, acting: Acting) -> Result<Acted> {
        let (embedding, index) = (groups.map(|g| &g.embedding), groups.map(|g| &g.index));
        let (dist, hidden) = self.act_with(input.obs, embedding, index, input.hidden, acting.gcp_weight)?;
        Ok(Acted { dist, hidden, roles: None })
    }

    fn value(&self, state: &Tensor) -> Tensor {
        self.critic.forward(state).squeeze_dim(-1)
    }

    fn codebook(&self) -> Option<Tensor> {
        self.vq.as_ref().map(|vq| vq.codebook.detach().copy())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Kind;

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
            limit_ends_task: true,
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
                let tokens = Tensor::randn(
                    [l * b, 1, token_dim(&info(discrete), VqToken::Observation)],
                    (Kind::Float, Device::Cpu),
                );
                let q = policy.vq.as_ref().map(|vq| vq.forward(&tokens));
                let group = q.as_ref().map(|q| q.entry.detach().view([l, b, -1]));
                // Acting finds the distinct entries by value, evaluating by their index: the same.
                let index = q.as_ref().map(|q| q.index.view([l, b]));
                let masks =
                    Tensor::from_slice(&[1.0f32, 1.0, 1.0, 1.0, 0.0, 1.0, 1.0, 1.0, 1.0, 0.0, 1.0, 1.0]).view([l, b]);
                let mut h = policy.initial_hidden(b);
                let (mut logps, mut actions) = (vec![], vec![]);
                for t in 0..l {
                    h = &h * masks.get(t).unsqueeze(-1);
                    let g = group.as_ref().map(|g| g.get(t));
                    let (dist, h2) = policy.act_with(&obs.get(t), g.as_ref(), None, &h, 0.4).unwrap();
                    h = h2;
                    let a = dist.sample();
                    logps.push(dist.log_prob(&a));
                    actions.push(a);
                }
                let actions = Tensor::stack(&actions, 0);
                let (logp, entropy) = policy
                    .evaluate_chunk(
                        &obs,
                        group.as_ref(),
                        index.as_ref(),
                        &policy.initial_hidden(b),
                        &masks,
                        &actions,
                        0.4,
                    )
                    .unwrap();
                let want = Tensor::stack(&logps, 0);
                assert!(logp.allclose(&want, 1e-4, 1e-5, false), "{variant:?} discrete={discrete}");
                assert_eq!(entropy.size(), vec![l, b]);
            }
        }
    }

    #[test]
    fn jump_start_keeps_the_gcp_out_until_its_fraction_of_training_then_ramps_it_in() {
        let vs = nn::VarStore::new(Device::Cpu);
        let config = {
            let mut c = TrainConfig { total_steps: 1000, ..Default::default() };
            c.cos.jump = 0.3;
            c.cos.jump_ramp = 0.1;
            c
        };
        let policy = Policy::new(&vs.root(), &info(true), &config);
        let w = |step| policy.gcp_weight(step, &config);
        assert_eq!(w(299), 0.0);
        assert!((w(300) - 0.01).abs() < 1e-12 && (w(349) - 0.5).abs() < 1e-12, "{} {}", w(300), w(349));
        assert_eq!((w(399), w(999)), (1.0, 1.0));
        let abrupt = {
            let mut c = config.clone();
            c.cos.jump_ramp = 0.0;
            c
        };
        assert_eq!((policy.gcp_weight(299, &abrupt), policy.gcp_weight(300, &abrupt)), (0.0, 1.0));
        let no_ggp = TrainConfig { variant: Variant::CosNoGgp, ..config.clone() };
        let vs = nn::VarStore::new(Device::Cpu);
        assert_eq!(Policy::new(&vs.root(), &info(true), &no_ggp).gcp_weight(0, &no_ggp), 1.0, "without a GGP");
        let mappo = TrainConfig { variant: Variant::Mappo, ..config };
        let vs = nn::VarStore::new(Device::Cpu);
        assert_eq!(Policy::new(&vs.root(), &info(true), &mappo).gcp_weight(999, &mappo), 0.0);
    }

    #[test]
    fn a_small_gcp_weight_barely_changes_the_acting_policy() {
        // Switching the GCP on at a small weight moves the GGP's distribution by about that
        // weight, under either combination: the jump is smooth.
        for combine in [Combine::Mixture, Combine::Product] {
            let vs = nn::VarStore::new(Device::Cpu);
            let config = {
                let mut c = TrainConfig::default();
                c.cos.combine = combine;
                c
            };
            let policy = Policy::new(&vs.root(), &info(true), &config);
            let obs = Tensor::randn([8, 6], (Kind::Float, Device::Cpu));
            let tokens =
                Tensor::randn([8, 1, token_dim(&info(true), VqToken::Observation)], (Kind::Float, Device::Cpu));
            let vq = policy.vq.as_ref().unwrap();
            let group = vq.policy_embedding(&vq.forward(&tokens), false);
            let h = policy.initial_hidden(8);
            let probs = |w: f64| match policy.act_with(&obs, Some(&group), None, &h, w).unwrap().0 {
                ActionDist::Categorical { log_probs } => log_probs.exp(),
                _ => unreachable!(),
            };
            let off = probs(0.0);
            let change = |w: f64| (probs(w) - &off).abs().max().double_value(&[]);
            assert!(change(0.01) < 0.01, "{combine:?}: {}", change(0.01));
            assert!(change(1.0) > 10.0 * change(0.01), "{combine:?}: the GCP takes part at full weight");
        }
    }

    #[test]
    fn with_team_groups_the_ggp_reads_the_teammates_shares_and_evaluating_reproduces_acting() {
        let vs = nn::VarStore::new(Device::Cpu);
        let config = {
            let mut c = TrainConfig { variant: Variant::CosNoGcp, ..Default::default() };
            c.ggp.team_groups = true;
            c.vq.codebook_size = 3;
            c
        };
        let policy = Policy::new(&vs.root(), &info(true), &config);
        // Two environments of two agents, side by side: each agent's teammate is the other row.
        let index = Tensor::from_slice(&[0i64, 2, 1, 1]);
        let shares = Vec::<f32>::try_from(policy.team_shares(&index).unwrap().flatten(0, -1)).unwrap();
        assert_eq!(shares, [0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0]);
        assert!(policy.team_shares(&Tensor::from_slice(&[0i64, 1, 2])).unwrap_err().to_string().contains("whole"));

        let vq = policy.vq.as_ref().unwrap();
        let (l, b) = (3, 4);
        let obs = Tensor::randn([l, b, 6], (Kind::Float, Device::Cpu));
        let index = Tensor::from_slice(&[0i64, 2, 1, 1, 2, 2, 0, 1, 1, 0, 0, 0]).view([l, b]);
        let group = vq.embedding_of(&index.flatten(0, 1)).view([l, b, -1]);
        let masks = Tensor::ones([l, b], (Kind::Float, Device::Cpu));
        let h = policy.initial_hidden(b);
        let log_probs = |index: &Tensor| match policy.act_with(&obs.get(0), Some(&group.get(0)), Some(index), &h, 0.0) {
            Ok((ActionDist::Categorical { log_probs }, _)) => log_probs,
            other => panic!("{other:?}"),
        };
        // Only agent 1's index changes (2 -> 0), its e^j kept: agent 0 alone sees its teammate move.
        let moved = log_probs(&Tensor::from_slice(&[0i64, 0, 1, 1])) - log_probs(&index.get(0));
        let moved = Vec::<f64>::try_from(moved.abs().amax([1i64].as_slice(), false)).unwrap();
        assert!(moved[0] > 1e-6 && moved[1..] == [0.0, 0.0, 0.0], "{moved:?}");
        assert!(policy.act_with(&obs.get(0), Some(&group.get(0)), None, &h, 0.0).is_err(), "the shares need indices");

        let mut h = policy.initial_hidden(b);
        let (mut want, mut actions) = (vec![], vec![]);
        for t in 0..l {
            let (dist, h2) = policy.act_with(&obs.get(t), Some(&group.get(t)), Some(&index.get(t)), &h, 0.0).unwrap();
            h = h2;
            let a = dist.sample();
            want.push(dist.log_prob(&a));
            actions.push(a);
        }
        let (logp, _) = policy
            .evaluate_chunk(
                &obs,
                Some(&group),
                Some(&index),
                &policy.initial_hidden(b),
                &masks,
                &Tensor::stack(&actions, 0),
                0.0,
            )
            .unwrap();
        assert!(logp.allclose(&Tensor::stack(&want, 0), 1e-4, 1e-5, false));
    }

    #[test]
    fn a_vq_policy_given_no_groups_says_so_instead_of_panicking() {
        let vs = nn::VarStore::new(Device::Cpu);
        let config = TrainConfig::default();
        let policy = Policy::new(&vs.root(), &info(true), &config);
        let obs = Tensor::randn([3, 6], (Kind::Float, Device::Cpu));
        let error = policy.act_with(&obs, None, None, &policy.initial_hidden(3), 1.0).unwrap_err();
        assert!(error.to_string().contains("e^j"), "{error}");
    }
}
