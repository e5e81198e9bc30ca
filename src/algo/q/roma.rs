//! ROMA's roles (Wang et al. 2020, "ROMA: Multi-Agent Reinforcement Learning with Emergent
//! Roles"; the authors' `LatentCEDisRNNAgent`): each agent draws a stochastic role `rho_i ~
//! N(mu(x_i), sigma^2(x_i))` from its current input `x_i` (observation, previous action, id), and
//! the role generates the weights of its agent network's last layer through a hypernetwork, so
//! that agents with similar roles act alike. Two losses shape the roles:
//! - identifiable: `CE = H(p(rho|x)) + KL(p(rho|x) || q(rho|tau, x))`, where `q` infers the role
//!   from the trajectory (the GRU state before the step) and the input;
//! - specialised: for every pair of agents, a learned dissimilarity `d(rho_i, rho_j) >= 0` is
//!   pushed up where the roles tell the agents apart (the log-probability of one's role under the
//!   other's distribution, `I`, is low) and kept small in L1, `sum |d| - sum min(I + d, 1)` over
//!   pairs normalised per step.
//!
//! One deliberate change from the authors' code: their four small networks have BatchNorm, which
//! PyMARL never switches out of training mode, so an agent's role would depend on whichever other
//! agents, environments and replayed episodes share its batch. Here LayerNorm normalises each row
//! by itself (`docs/method.md`, "ROMA").

use tch::{nn, Kind, Tensor};

use crate::config::TrainConfig;
use crate::nn::layers::linear;

/// ROMA's sizes and loss weights (`TrainConfig`'s `roma_*`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RomaShape {
    pub latent_dim: i64,
    /// Width of the role networks (the authors' `NN_HIDDEN_SIZE`).
    pub hidden: i64,
    pub var_floor: f64,
}

impl RomaShape {
    pub fn of(config: &TrainConfig) -> RomaShape {
        RomaShape {
            latent_dim: config.roma.latent_dim as i64,
            hidden: config.roma.hidden as i64,
            var_floor: config.roma.var_floor,
        }
    }
}

/// A diagonal Gaussian over roles: `mean`, `var` `[.., D]`.
#[derive(Debug)]
pub struct RoleDist {
    pub mean: Tensor,
    pub var: Tensor,
}

impl RoleDist {
    /// A sample through which gradients reach `mean` and `var` (reparameterised).
    pub fn rsample(&self) -> Tensor {
        &self.mean + self.var.sqrt() * self.mean.randn_like()
    }

    /// The sample that uniform numbers `u [.., D]` select: the inverse CDF at `u` in each
    /// dimension (how acting draws its roles from the rollout's noise).
    pub fn sample_from(&self, u: &Tensor) -> Tensor {
        let normal = (u.clamp(1e-7, 1.0 - 1e-7) * 2.0 - 1.0).erfinv() * std::f64::consts::SQRT_2;
        &self.mean + self.var.sqrt() * normal
    }

    /// Entropy summed over the role's dimensions, `[..]`.
    pub fn entropy(&self) -> Tensor {
        let per_dim = self.var.log() * 0.5 + 0.5 * (1.0 + (2.0 * std::f64::consts::PI).ln());
        per_dim.sum_dim_intlist(-1i64, false, Kind::Float)
    }

    /// `KL(self || other)` summed over the role's dimensions, `[..]`.
    pub fn kl(&self, other: &RoleDist) -> Tensor {
        let diff = &self.mean - &other.mean;
        let per_dim = (other.var.log() - self.var.log()) * 0.5 + (&self.var + diff.square()) / (&other.var * 2.0) - 0.5;
        per_dim.sum_dim_intlist(-1i64, false, Kind::Float)
    }

    /// Per-dimension log-density of `x` `[.., D]`.
    pub fn log_prob(&self, x: &Tensor) -> Tensor {
        (x - &self.mean).square() / &self.var * -0.5 - self.var.log() * 0.5 - 0.5 * (2.0 * std::f64::consts::PI).ln()
    }
}

/// `Linear -> LayerNorm -> LeakyReLU`, the hidden layer of every role network.
#[derive(Debug)]
struct NormedLayer {
    linear: nn::Linear,
    norm: nn::LayerNorm,
}

impl NormedLayer {
    fn new(p: nn::Path, in_dim: i64, out_dim: i64) -> NormedLayer {
        NormedLayer {
            linear: linear(&p / "linear", in_dim, out_dim),
            norm: nn::layer_norm(&p / "norm", vec![out_dim], Default::default()),
        }
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        x.apply(&self.linear).apply(&self.norm).leaky_relu()
    }
}

/// A role network's two layers: `in -> hidden -> out`.
#[derive(Debug)]
struct TwoLayers {
    hidden: NormedLayer,
    out: nn::Linear,
}

impl TwoLayers {
    fn new(p: nn::Path, in_dim: i64, hidden: i64, out_dim: i64) -> TwoLayers {
        TwoLayers { hidden: NormedLayer::new(&p / "hidden", in_dim, hidden), out: linear(&p / "out", hidden, out_dim) }
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        self.hidden.forward(x).apply(&self.out)
    }
}

/// The role networks of one agent network.
#[derive(Debug)]
pub struct Roma {
    /// `x -> (mu, log sigma^2)`: the role of the step.
    encoder: TwoLayers,
    /// `[h_{t-1}, x] -> (mu, log sigma^2)`: the role inferred from the trajectory.
    inference: TwoLayers,
    /// `rho -> z`, then `z ->` the last layer's weights `[H, A]` and bias `[A]`.
    embed: NormedLayer,
    weights: nn::Linear,
    bias: nn::Linear,
    /// `[rho_i, rho_j] -> d_ij` (its absolute value is the dissimilarity).
    dissimilarity: TwoLayers,
    pub shape: RomaShape,
    agent_hidden: i64,
    n_actions: i64,
}

/// What the specialisation loss measured: `mi`, `dissimilarity` are the normalised pair terms'
/// means (their logs' `role_mi`, `role_dissimilarity` columns).
#[derive(Debug)]
pub struct RomaLosses {
    /// `softplus(CE)`, the identifiability loss (weights applied).
    pub ce: Tensor,
    /// The specialisation loss (weights applied).
    pub dis: Tensor,
}

impl Roma {
    pub fn new(p: nn::Path, input_dim: i64, agent_hidden: i64, n_actions: i64, shape: RomaShape) -> Roma {
        let (d, w) = (shape.latent_dim, shape.hidden);
        Roma {
            encoder: TwoLayers::new(&p / "encoder", input_dim, w, 2 * d),
            inference: TwoLayers::new(&p / "inference", agent_hidden + input_dim, w, 2 * d),
            embed: NormedLayer::new(&p / "embed", d, w),
            weights: linear(&p / "weights", w, agent_hidden * n_actions),
            bias: linear(&p / "bias", w, n_actions),
            dissimilarity: TwoLayers::new(&p / "dissimilarity", 2 * d, w, 1),
            shape,
            agent_hidden,
            n_actions,
        }
    }

    fn gaussian(&self, raw: &Tensor) -> RoleDist {
        let parts = raw.split(self.shape.latent_dim, -1);
        RoleDist { mean: parts[0].shallow_clone(), var: parts[1].exp().clamp_min(self.shape.var_floor) }
    }

    /// The role distribution of each input row `x [.., B, in]`.
    pub fn role(&self, inputs: &Tensor) -> RoleDist {
        self.gaussian(&self.encoder.forward(inputs))
    }

    /// The role inferred from the trajectory so far: `h_prev [.., B, H]` (the agent network's
    /// state entering the step; no gradient flows into it) and `x [.., B, in]`.
    pub fn inferred(&self, h_prev: &Tensor, inputs: &Tensor) -> RoleDist {
        self.gaussian(&self.inference.forward(&Tensor::cat(&[h_prev.detach(), inputs.shallow_clone()], -1)))
    }

    /// Q-values from the GRU output `h [.., B, H]` under roles `rho [.., B, D]`: the role's
    /// generated layer applied to `h`.
    pub fn q(&self, h: &Tensor, roles: &Tensor) -> Tensor {
        let lead: Vec<i64> = h.size()[..h.dim() - 1].to_vec();
        let z = self.embed.forward(roles);
        let w = z.apply(&self.weights).view([-1, self.agent_hidden, self.n_actions]);
        let b = z.apply(&self.bias).view([-1, 1, self.n_actions]);
        let q = h.reshape([-1, 1, self.agent_hidden]).bmm(&w) + b;
        let mut shape = lead;
        shape.push(self.n_actions);
        q.view(shape.as_slice())
    }

    /// The two role losses over steps of `[L, M * N]` agent rows (`N` agents per environment
    /// row): `role`, `inferred` the two distributions, `roles` the sampled roles that made the
    /// Q-values, `valid [L, M]` 1 where a step exists. Weighted with `config`'s `roma_*`.
    pub fn losses(
        &self,
        role: &RoleDist,
        inferred: &RoleDist,
        roles: &Tensor,
        valid: &Tensor,
        n_agents: i64,
        config: &TrainConfig,
    ) -> RomaLosses {
        let (l, m) = (valid.size()[0], valid.size()[1]);
        let rows = valid.unsqueeze(-1).expand([l, m, n_agents], false).reshape([l, m * n_agents]);
        // The authors' CE: per step, batch means of the entropy and the KL, capped at 2e3, then
        // softplus; here the means are over the rows that exist, and the steps are averaged.
        let per_step_mean = |x: &Tensor| {
            (x * &rows).sum_dim_intlist(-1i64, false, Kind::Float)
                / rows.sum_dim_intlist(-1i64, false, Kind::Float).clamp_min(1.0)
        };
        let ce = per_step_mean(&role.entropy()) * config.roma.entropy_weight
            + per_step_mean(&role.kl(inferred)) * config.roma.kl_weight;
        let ce = ce.clamp_max(2e3).softplus();
        let stepped = valid.amax([-1], false);
        let steps = stepped.sum(Kind::Float).clamp_min(1.0);
        let ce = (ce * &stepped).sum(Kind::Float) / &steps;
        let dis = if config.roma.dis_weight > 0.0 {
            let (mi, d) = self.pair_terms(role, roles, n_agents);
            specialisation_loss(&mi, &d, valid, n_agents, config.roma.soft_constraint_weight) * config.roma.dis_weight
        } else {
            Tensor::zeros([], (Kind::Float, valid.device()))
        };
        RomaLosses { ce, dis }
    }

    /// For every environment row and every shift `s = 1..=N` (the authors' loop: agent `j`
    /// against agent `j - s`, itself at `s = N`), `[.., M, N * N]` in shift-major order:
    /// `I = mean_d max(log p_j(rho_{j-s})_d + 13.9, -13.9)` and `d = |dis([rho_j, rho_{j-s}])|`.
    pub fn pair_terms(&self, role: &RoleDist, roles: &Tensor, n_agents: i64) -> (Tensor, Tensor) {
        let split = |t: &Tensor| {
            let mut shape = t.size();
            let last = shape.pop().unwrap();
            let rows = shape.pop().unwrap();
            shape.extend([rows / n_agents, n_agents, last]);
            t.view(shape.as_slice())
        };
        let (mean, var, rho) = (split(&role.mean), split(&role.var), split(roles));
        let own = RoleDist { mean, var };
        let agent_dim = rho.dim() as i64 - 2;
        let (mut mis, mut dis) = (Vec::new(), Vec::new());
        for s in 1..=n_agents {
            let other = rho.roll([s], [agent_dim]);
            let mi = (own.log_prob(&other) + 13.9).clamp_min(-13.9).mean_dim(-1i64, false, Kind::Float);
            let pair = Tensor::cat(&[rho.shallow_clone(), other], -1);
            let d = self.dissimilarity.forward(&pair).abs().squeeze_dim(-1);
            mis.push(mi);
            dis.push(d);
        }
        (Tensor::cat(&mis, -1), Tensor::cat(&dis, -1))
    }
}

/// The specialisation loss from the pair terms `mi`, `d` `[L, M, P]` (P pairs per environment
/// row) over the steps that exist (`valid [L, M]`): each row's terms are min-max normalised, then
/// `(sum |d| - w sum min(I + d, 1)) / N^2` per row (the authors' `(dis_norm + w * dis_loss) /
/// n_agents`, both already divided by the agents), averaged over rows.
pub fn specialisation_loss(mi: &Tensor, d: &Tensor, valid: &Tensor, n_agents: i64, soft_weight: f64) -> Tensor {
    let normalise = |x: &Tensor| {
        let (lo, hi) = (x.amin([-1], true), x.amax([-1], true));
        (x - &lo) / (hi - &lo + 1e-12)
    };
    let (mi, d) = (normalise(mi), normalise(d));
    let push = (&mi + &d).clamp_max(1.0).sum_dim_intlist(-1i64, false, Kind::Float);
    let norm = d.abs().sum_dim_intlist(-1i64, false, Kind::Float);
    let per_row = (norm - push * soft_weight) / (n_agents * n_agents) as f64;
    (per_row * valid).sum(Kind::Float) / valid.sum(Kind::Float).clamp_min(1.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    fn dist(mean: &[f32], var: &[f32]) -> RoleDist {
        RoleDist { mean: Tensor::from_slice(mean).view([1, -1]), var: Tensor::from_slice(var).view([1, -1]) }
    }

    #[test]
    fn entropy_kl_and_log_density_of_a_hand_made_role() {
        // N(0, 1) x N(1, 4) against N(1, 1) x N(1, 1).
        let p = dist(&[0.0, 1.0], &[1.0, 4.0]);
        let q = dist(&[1.0, 1.0], &[1.0, 1.0]);
        let c = 0.5 * (1.0 + (2.0 * std::f64::consts::PI).ln());
        let entropy = p.entropy().double_value(&[0]);
        assert!((entropy - (2.0 * c + 0.5 * 4f64.ln())).abs() < 1e-5, "{entropy}");
        // KL per dimension: ln(s_q / s_p) + (s_p^2 + (m_p - m_q)^2) / (2 s_q^2) - 1/2.
        let want = (0.0 + (1.0 + 1.0) / 2.0 - 0.5) + (-(2f64.ln()) + 4.0 / 2.0 - 0.5);
        let kl = p.kl(&q).double_value(&[0]);
        assert!((kl - want).abs() < 1e-5, "{kl} against {want}");
        assert!(q.kl(&q).double_value(&[0]).abs() < 1e-6, "KL(q || q) = 0");
        // Acting's samples: the inverse CDF of uniform numbers (the median is the mean; u =
        // 0.8413 is one standard deviation above it).
        let at =
            |u: f32| Vec::<f32>::try_from(p.sample_from(&Tensor::from_slice(&[u, u]).view([1, 2])).view([-1])).unwrap();
        assert!(at(0.5).iter().zip([0.0f32, 1.0]).all(|(x, m)| (x - m).abs() < 1e-5), "{:?}", at(0.5));
        assert!(at(0.841_344_7).iter().zip([1.0f32, 3.0]).all(|(x, m)| (x - m).abs() < 1e-3), "{:?}", at(0.841_344_7));
        let lp = Vec::<f32>::try_from(p.log_prob(&Tensor::from_slice(&[1.0f32, 1.0]).view([1, 2])).view([-1])).unwrap();
        let half_log_2pi = 0.5 * (2.0 * std::f64::consts::PI).ln();
        assert!((lp[0] as f64 - (-0.5 - half_log_2pi)).abs() < 1e-5, "{lp:?}");
        assert!((lp[1] as f64 - (-0.5 * 4f64.ln() - half_log_2pi)).abs() < 1e-5, "{lp:?}");
    }

    #[test]
    fn the_pair_terms_pair_each_agent_with_every_other_and_itself() {
        let vs = nn::VarStore::new(Device::Cpu);
        let shape = RomaShape { latent_dim: 1, hidden: 4, var_floor: 1e-4 };
        let roma = Roma::new(vs.root(), 3, 5, 2, shape);
        // One environment row of two agents: roles 0 and 3 with unit variance.
        let role = dist(&[0.0, 3.0], &[1.0, 1.0]);
        let role = RoleDist { mean: role.mean.view([2, 1]), var: role.var.view([2, 1]) };
        let roles = Tensor::from_slice(&[0.0f32, 3.0]).view([2, 1]);
        let (mi, d) = roma.pair_terms(&role, &roles, 2);
        assert_eq!(mi.size(), vec![1, 4]);
        let mi = Vec::<f32>::try_from(mi.view([-1])).unwrap();
        // Shift 1: each agent's density at the other's role, log N(3; 0, 1) + 13.9; shift 2:
        // at its own, log N(0; 0, 1) + 13.9.
        let half_log_2pi = 0.5 * (2.0 * std::f64::consts::PI).ln() as f32;
        let far = -4.5 - half_log_2pi + 13.9;
        let own = -half_log_2pi + 13.9;
        for (got, want) in mi.iter().zip([far, far, own, own]) {
            assert!((got - want).abs() < 1e-4, "{mi:?}");
        }
        let d = Vec::<f32>::try_from(d.view([-1])).unwrap();
        assert!(d.iter().all(|x| *x >= 0.0), "dissimilarities are absolute values: {d:?}");
        // A far partner's log-density is clamped: 13.9 below the mean's floor.
        let far_role = dist(&[0.0, 100.0], &[1.0, 1.0]);
        let far_role = RoleDist { mean: far_role.mean.view([2, 1]), var: far_role.var.view([2, 1]) };
        let (mi, _) = roma.pair_terms(&far_role, &Tensor::from_slice(&[0.0f32, 100.0]).view([2, 1]), 2);
        assert!((mi.double_value(&[0, 0]) + 13.9).abs() < 1e-4, "{mi}");
    }

    #[test]
    fn the_specialisation_loss_rewards_dissimilarity_where_roles_differ() {
        // Pairs [far, far, self, self]: MI low for the far pairs, high for the agents themselves.
        let mi = Tensor::from_slice(&[0.0f32, 0.0, 10.0, 10.0]).view([1, 1, 4]);
        let valid = Tensor::ones([1, 1], (Kind::Float, Device::Cpu));
        let loss = |d: &[f32]| {
            specialisation_loss(&mi, &Tensor::from_slice(d).view([1, 1, 4]), &valid, 2, 1.0).double_value(&[])
        };
        // Dissimilar where the MI is low (normalised: mi [0, 0, 1, 1], d [1, 1, 0, 0]): the
        // push sum is 4, the L1 norm 2: (2 - 4) / 4.
        assert!((loss(&[5.0, 5.0, 0.0, 0.0]) + 0.5).abs() < 1e-5);
        // Dissimilar where the roles are already told apart: push 2 (capped), norm 2: 0.
        assert!(loss(&[0.0, 0.0, 5.0, 5.0]).abs() < 1e-5);
        assert!(loss(&[5.0, 5.0, 0.0, 0.0]) < loss(&[0.0, 0.0, 5.0, 5.0]));
        // Missing steps count for nothing.
        let none = Tensor::zeros([1, 1], (Kind::Float, Device::Cpu));
        let d = Tensor::from_slice(&[5.0f32, 5.0, 0.0, 0.0]).view([1, 1, 4]);
        assert_eq!(specialisation_loss(&mi, &d, &none, 2, 1.0).double_value(&[]), 0.0);
    }

    #[test]
    fn the_role_changes_the_agent_networks_output() {
        tch::manual_seed(3);
        let vs = nn::VarStore::new(Device::Cpu);
        let shape = RomaShape { latent_dim: 3, hidden: 16, var_floor: 0.002 };
        let roma = Roma::new(vs.root(), 6, 8, 5, shape);
        let h = Tensor::randn([4, 8], (Kind::Float, Device::Cpu));
        let a = Tensor::zeros([4, 3], (Kind::Float, Device::Cpu));
        let b = Tensor::ones([4, 3], (Kind::Float, Device::Cpu)) * 2.0;
        let (qa, qb) = (roma.q(&h, &a), roma.q(&h, &b));
        assert_eq!(qa.size(), vec![4, 5]);
        assert!((&qa - &qb).abs().max().double_value(&[]) > 1e-3, "another role, other Q-values");
        assert!(qa.allclose(&roma.q(&h, &a), 1e-6, 1e-6, false), "the same role, the same Q-values");
        // Leading dimensions are kept: [L, B, H] -> [L, B, A].
        let seq = roma.q(&h.unsqueeze(0).repeat([2, 1, 1]), &a.unsqueeze(0).repeat([2, 1, 1]));
        assert_eq!(seq.size(), vec![2, 4, 5]);
        assert!(seq.get(1).allclose(&qa, 1e-6, 1e-6, false));
        // A role's variance never falls below the floor.
        let x = Tensor::randn([4, 6], (Kind::Float, Device::Cpu)) * 100.0;
        assert!(roma.role(&x).var.min().double_value(&[]) >= 0.002 - 1e-9);
    }
}
