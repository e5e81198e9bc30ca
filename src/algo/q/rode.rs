//! RODE's roles (Wang et al. 2021, "RODE: Learning Roles to Decompose Multi-Agent Tasks"; the
//! authors' `RODEMAC`, `DotRole`, `DotSelector`, `ObsRewardEncoder`):
//! - every action has a representation `z_a`, learned from its effect: a forward model predicts
//!   an agent's next observation and the reward from its observation, the other agents' actions
//!   and `z_a` ([`ActionEncoder`], trained during the first `rode_pretrain_steps`);
//! - the actions are then clustered by `z_a` (k-means) into restricted action spaces, one role
//!   each, whose representation is the mean `z_a` of its actions;
//! - a role selector (its own MLP + GRU) picks each agent's role every `rode_role_interval`
//!   steps, its values `Q(h, role) = f(h) . z_role`;
//! - a role's policy values the actions of its space, `Q(h, a) = g_role(h) . z_a`, and acts only
//!   among them.
//!
//! The representations, the spaces and whether the clustering happened are buffers of the store,
//! not parameters: saved in checkpoints and copied into the target networks with the weights.

use tch::{nn, nn::Module, Kind, Tensor};

use crate::config::{Activation, Init, TrainConfig};
use crate::nn::dist::only_allowed;
use crate::nn::gru::GruCell;
use crate::nn::layers::linear;
use crate::nn::layers::Layers;

/// RODE's sizes (`TrainConfig`'s `rode_*`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RodeShape {
    /// Role heads: the most clusters the actions may fall into.
    pub roles: i64,
    /// Steps between two role choices (`c`).
    pub interval: i64,
    pub action_latent: i64,
    pub state_latent: i64,
}

impl RodeShape {
    pub fn of(config: &TrainConfig) -> RodeShape {
        RodeShape {
            roles: config.rode.role_clusters as i64,
            interval: config.rode.role_interval as i64,
            action_latent: config.rode.action_latent as i64,
            state_latent: config.rode.state_latent as i64,
        }
    }
}

fn two_layers(p: nn::Path, in_dim: i64, hidden: i64, out_dim: i64) -> nn::Sequential {
    nn::seq().add(linear(&p / "l1", in_dim, hidden)).add_fn(|x| x.relu()).add(linear(&p / "l2", hidden, out_dim))
}

/// The role selector's recurrent network, the selector, the role heads and the buffers.
#[derive(Debug)]
pub struct Rode {
    role_input: nn::Linear,
    role_gru: GruCell,
    /// `h_role -> f(h_role)` `[Dz]`, dotted with each role's representation.
    selector: nn::Sequential,
    /// Every role's `g_role(h)` `[K, Dz]` at once, dotted with each action's representation.
    heads: nn::Linear,
    /// `[A, Dz]` the action representations the roles use (ones until the clustering).
    pub action_repr: Tensor,
    /// `[K, A]` 1 where an action belongs to a role's space (all ones until the clustering).
    pub role_spaces: Tensor,
    /// `[K, Dz]` each role's representation: the mean of its actions' (ones until then).
    pub role_latent: Tensor,
    /// `[K]` 1 for a role that has actions (clusters may come out empty).
    pub roles_in_use: Tensor,
    /// `[1]` 1 once the actions were clustered.
    pub clustered: Tensor,
    pub shape: RodeShape,
    hidden: i64,
    n_actions: i64,
}

impl Rode {
    pub fn new(p: nn::Path, input_dim: i64, hidden: i64, n_actions: i64, shape: RodeShape) -> Rode {
        let layers = Layers { init: Init::Default, activation: Activation::Relu, input_norm: false, layer_norm: false };
        let (k, dz) = (shape.roles, shape.action_latent);
        Rode {
            role_input: linear(&p / "role_input", input_dim, hidden),
            role_gru: GruCell::new(&p / "role_gru", hidden, hidden, &layers),
            selector: two_layers(&p / "selector", hidden, 2 * hidden, dz),
            heads: linear(&p / "heads", hidden, k * dz),
            action_repr: p.ones_no_train("action_repr", &[n_actions, dz]),
            role_spaces: p.ones_no_train("role_spaces", &[k, n_actions]),
            role_latent: p.ones_no_train("role_latent", &[k, dz]),
            roles_in_use: p.ones_no_train("roles_in_use", &[k]),
            clustered: p.zeros_no_train("clustered", &[1]),
            shape,
            hidden,
            n_actions,
        }
    }

    /// The role selector's recurrent state after input `x [B, in]`.
    pub fn role_step(&self, inputs: &Tensor, h_role: &Tensor) -> Tensor {
        self.role_gru.step(&inputs.apply(&self.role_input).relu(), h_role)
    }

    /// The role selector's recurrent states along sequences from zero: `inputs [L, B, in]`.
    pub fn role_unroll(&self, inputs: &Tensor) -> Tensor {
        let x = inputs.apply(&self.role_input).relu();
        let h0 = Tensor::zeros([inputs.size()[1], self.hidden], (Kind::Float, inputs.device()));
        self.role_gru.unroll(&x, &h0, None).0
    }

    /// Every role's action values from the agent network's output `h [.., H]`: `[.., K, A]`.
    pub fn action_values(&self, h: &Tensor) -> Tensor {
        let mut shape = h.size();
        shape.pop();
        shape.extend([self.shape.roles, self.shape.action_latent]);
        h.apply(&self.heads).view(shape.as_slice()).matmul(&self.action_repr.tr())
    }

    /// The action values of each row's role `roles [..]` (Int64): `[.., A]`.
    pub fn values_of(&self, h: &Tensor, roles: &Tensor) -> Tensor {
        let all = self.action_values(h);
        let mut index = roles.unsqueeze(-1).unsqueeze(-1).size();
        *index.last_mut().unwrap() = self.n_actions;
        all.gather(-2, &roles.unsqueeze(-1).unsqueeze(-1).expand(index.as_slice(), false), false).squeeze_dim(-2)
    }

    /// The role values from the selector's state `h_role [.., H]`: `[.., K]`, roles without
    /// actions excluded ([`only_allowed`]).
    pub fn role_values(&self, h_role: &Tensor) -> Tensor {
        let q = self.selector.forward(h_role).matmul(&self.role_latent.tr());
        only_allowed(&q, &self.roles_in_use)
    }

    /// `[.., A]` 1 where an action is in the space of each row's role `roles [..]`.
    pub fn allowed(&self, roles: &Tensor) -> Tensor {
        let flat = self.role_spaces.index_select(0, &roles.flatten(0, -1));
        let mut shape = roles.size();
        shape.push(self.n_actions);
        flat.view(shape.as_slice())
    }

    /// `q [.., A]` with the actions outside each row's role `roles [..]` excluded
    /// ([`only_allowed`]), so that a maximum over them is one within the role (a role without
    /// actions keeps all).
    pub fn within_roles(&self, q: &Tensor, roles: &Tensor) -> Tensor {
        let allowed = self.allowed(roles);
        let none = allowed.sum_dim_intlist(-1i64, true, Kind::Float).eq(0.0).to_kind(Kind::Float);
        only_allowed(q, &allowed.maximum(&none))
    }

    /// Epsilon-greedy role choices from `role_q [B, K]`: the best role in use, or with
    /// probability `epsilon` one of the roles in use drawn uniformly; `draws [B, 2]` uniform
    /// numbers decide (the first whether to explore, the second which role).
    pub fn choose_roles(&self, role_q: &Tensor, epsilon: f64, draws: &Tensor) -> Tensor {
        let greedy = role_q.argmax(-1, false);
        // The k-th role in use, k = floor(u * roles in use): the first whose count of roles in
        // use up to it exceeds k.
        let in_use = self.roles_in_use.cumsum(0, Kind::Float);
        let k = (draws.select(1, 1) * in_use.get(-1)).floor().unsqueeze(-1);
        let random = in_use.unsqueeze(0).gt_tensor(&k).to_kind(Kind::Int64).argmax(-1, false);
        let explore = draws.select(1, 0).lt(epsilon);
        random.where_self(&explore, &greedy)
    }

    /// Clusters the actions by `repr [A, Dz]` into at most `roles` spaces and makes them the
    /// roles' (the representations become the ones the values use).
    /// The buffers change in place, shared with every shallow copy of them.
    pub fn cluster(&self, repr: &Tensor) {
        let points: Vec<Vec<f32>> = (0..self.n_actions)
            .map(|a| Vec::<f32>::try_from(repr.get(a).to_device(tch::Device::Cpu)).unwrap())
            .collect();
        let labels = kmeans(&points, self.shape.roles as usize);
        let k = self.shape.roles;
        let device = repr.device();
        let mut spaces = vec![0f32; (k * self.n_actions) as usize];
        for (a, &label) in labels.iter().enumerate() {
            spaces[label * self.n_actions as usize + a] = 1.0;
        }
        let spaces = Tensor::from_slice(&spaces).view([k, self.n_actions]).to_device(device);
        let counts = spaces.sum_dim_intlist(-1i64, true, Kind::Float);
        let latent = spaces.matmul(&repr.detach()) / counts.clamp_min(1.0);
        tch::no_grad(|| {
            self.action_repr.shallow_clone().copy_(&repr.detach());
            self.role_spaces.shallow_clone().copy_(&spaces);
            self.role_latent.shallow_clone().copy_(&latent);
            self.roles_in_use.shallow_clone().copy_(&counts.squeeze_dim(-1).gt(0.0).to_kind(Kind::Float));
            let _ = self.clustered.shallow_clone().fill_(1.0);
        });
    }

    pub fn is_clustered(&self) -> bool {
        self.clustered.double_value(&[0]) > 0.5
    }
}

/// k-means over `points` (Lloyd's iterations from a farthest-first start at point 0, ties to the
/// lower index: deterministic), at most `k` clusters: each point's cluster. Clusters are
/// numbered by their first point, so the same partition gets the same labels.
pub fn kmeans(points: &[Vec<f32>], k: usize) -> Vec<usize> {
    let dist = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum::<f32>();
    let k = k.min(points.len()).max(1);
    let mut centres: Vec<Vec<f32>> = vec![points[0].clone()];
    while centres.len() < k {
        let far = (0..points.len())
            .map(|i| (i, centres.iter().map(|c| dist(&points[i], c)).fold(f32::INFINITY, f32::min)))
            .fold((0, -1.0f32), |best, (i, d)| if d > best.1 { (i, d) } else { best });
        if far.1 <= 0.0 {
            break; // every point sits on a centre: fewer distinct points than clusters
        }
        centres.push(points[far.0].clone());
    }
    let nearest = |p: &[f32], centres: &[Vec<f32>]| {
        (0..centres.len()).fold(0, |best, j| if dist(p, &centres[j]) < dist(p, &centres[best]) { j } else { best })
    };
    let mut labels: Vec<usize> = points.iter().map(|p| nearest(p, &centres)).collect();
    for _ in 0..100 {
        for (j, centre) in centres.iter_mut().enumerate() {
            let members: Vec<&Vec<f32>> = points.iter().zip(&labels).filter(|(_, &l)| l == j).map(|(p, _)| p).collect();
            if !members.is_empty() {
                for (d, c) in centre.iter_mut().enumerate() {
                    *c = members.iter().map(|m| m[d]).sum::<f32>() / members.len() as f32;
                }
            }
        }
        let next: Vec<usize> = points.iter().map(|p| nearest(p, &centres)).collect();
        if next == labels {
            break;
        }
        labels = next;
    }
    // Renumber by first appearance.
    let mut order: Vec<usize> = Vec::new();
    for &l in &labels {
        if !order.contains(&l) {
            order.push(l);
        }
    }
    labels.iter().map(|l| order.iter().position(|o| o == l).unwrap()).collect()
}

/// The forward model that gives actions their representations (the authors'
/// `ObsRewardEncoder`): `(o_i, a_{-i})` encoded, `z_{a_i}` from the action's one-hot, and both
/// decoded into the next `o_i` and the reward.
#[derive(Debug)]
pub struct ActionEncoder {
    obs_encoder: nn::Sequential,
    obs_decoder: nn::Sequential,
    action_encoder: nn::Sequential,
    reward_decoder: nn::Sequential,
    n_agents: i64,
    n_actions: i64,
    obs_dim: i64,
}

impl ActionEncoder {
    pub fn new(p: nn::Path, obs_dim: i64, n_agents: i64, n_actions: i64, shape: RodeShape) -> ActionEncoder {
        let (s, dz) = (shape.state_latent, shape.action_latent);
        ActionEncoder {
            obs_encoder: two_layers(&p / "obs_encoder", obs_dim + n_actions * (n_agents - 1), 2 * s, s),
            obs_decoder: two_layers(&p / "obs_decoder", s + dz, s, obs_dim),
            action_encoder: two_layers(&p / "action_encoder", n_actions, 2 * s, dz),
            reward_decoder: two_layers(&p / "reward_decoder", s + dz, s, 1),
            n_agents,
            n_actions,
            obs_dim,
        }
    }

    /// Every action's representation `[A, Dz]`.
    pub fn representations(&self, device: tch::Device) -> Tensor {
        self.action_encoder.forward(&Tensor::eye(self.n_actions, (Kind::Float, device)))
    }

    /// The forward model's loss over replayed steps: `obs [L, M * N, obs]`, `actions [L, M * N]`,
    /// the team `rewards [L, M]`, and `has_next [L, M]` 1 where the step's next observation is in
    /// the episode. The authors' `||o' - pred||_2 + 10 (r - pred_r)^2`, both averaged.
    pub fn loss(&self, obs: &Tensor, actions: &Tensor, rewards: &Tensor, has_next: &Tensor) -> Tensor {
        let (l, m, n, a) = (obs.size()[0], rewards.size()[1], self.n_agents, self.n_actions);
        let obs = obs.view([l, m, n, self.obs_dim]);
        let own = actions.view([l, m, n]).one_hot(a).to_kind(Kind::Float);
        let others: Vec<Tensor> = (0..n)
            .map(|i| {
                let rest: Vec<Tensor> = (0..n).filter(|&j| j != i).map(|j| own.select(2, j)).collect();
                if rest.is_empty() {
                    Tensor::zeros([l, m, 0], (Kind::Float, obs.device()))
                } else {
                    Tensor::cat(&rest, -1)
                }
            })
            .collect();
        let others = Tensor::stack(&others, 2);
        let s = self.obs_encoder.forward(&Tensor::cat(&[obs.shallow_clone(), others], -1));
        let z = self.action_encoder.forward(&own);
        let joint = Tensor::cat(&[s, z], -1);
        let next_pred = self.obs_decoder.forward(&joint);
        let reward_pred = self.reward_decoder.forward(&joint).squeeze_dim(-1);
        let next = obs.roll([-1], [0]);
        let mask = has_next.unsqueeze(-1).expand([l, m, n], false);
        let count = mask.sum(Kind::Float).clamp_min(1.0);
        // The small constant keeps the square root's gradient finite at a perfect prediction.
        let obs_err = ((next_pred - next).square().sum_dim_intlist(-1i64, false, Kind::Float) + 1e-10).sqrt();
        let reward_err = (reward_pred - rewards.unsqueeze(-1)).square();
        ((obs_err * &mask).sum(Kind::Float) + (reward_err * &mask).sum(Kind::Float) * 10.0) / count
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    fn shape(roles: i64) -> RodeShape {
        RodeShape { roles, interval: 5, action_latent: 4, state_latent: 8 }
    }

    #[test]
    fn kmeans_groups_the_actions_with_equal_effects() {
        // Five actions: 0 and 3 the same, 1 and 4 nearly the same, 2 apart.
        let p = |x: f32, y: f32| vec![x, y];
        let points = vec![p(0.0, 0.0), p(5.0, 5.0), p(-4.0, 6.0), p(0.0, 0.0), p(5.1, 4.9)];
        assert_eq!(kmeans(&points, 3), vec![0, 1, 2, 0, 1]);
        // Fewer clusters than distinct effects merge the nearest; more clusters than distinct
        // points leave the duplicates together.
        assert_eq!(kmeans(&points, 1), vec![0; 5]);
        let twins = vec![p(1.0, 1.0), p(1.0, 1.0), p(2.0, 2.0)];
        assert_eq!(kmeans(&twins, 3), vec![0, 0, 1]);
    }

    #[test]
    fn clustering_makes_the_role_spaces_and_the_role_representations() {
        let vs = nn::VarStore::new(Device::Cpu);
        let rode = Rode::new(vs.root(), 6, 8, 5, shape(3));
        assert!(!rode.is_clustered());
        let repr = Tensor::from_slice(&[
            0.0f32, 0.0, 0.0, 0.0, 5.0, 5.0, 5.0, 5.0, 0.0, 0.0, 0.0, 0.0, 5.0, 5.0, 5.0, 5.0, 0.0, 0.0, 0.0, 1.0,
        ])
        .view([5, 4]);
        rode.cluster(&repr);
        assert!(rode.is_clustered());
        let spaces = Vec::<f32>::try_from(rode.role_spaces.flatten(0, -1)).unwrap();
        assert_eq!(spaces, vec![1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
        let latent = Vec::<f32>::try_from(rode.role_latent.get(1)).unwrap();
        assert_eq!(latent, vec![5.0; 4], "a role's representation is its actions' mean");
        assert!(rode.action_repr.equal(&repr));
        // The buffers are in the store, not among the parameters that learn.
        let names: Vec<String> =
            vs.variables().into_iter().filter(|(_, t)| !t.requires_grad()).map(|(n, _)| n).collect();
        for name in ["action_repr", "role_spaces", "role_latent", "roles_in_use", "clustered"] {
            assert!(names.contains(&name.to_string()), "{name} in {names:?}");
        }
    }

    #[test]
    fn a_role_values_only_its_actions_and_unused_roles_are_never_chosen() {
        tch::manual_seed(1);
        let vs = nn::VarStore::new(Device::Cpu);
        let rode = Rode::new(vs.root(), 6, 8, 4, shape(3));
        // Two clusters of four actions: role 2 is left without actions.
        let repr =
            Tensor::from_slice(&[0.0f32, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 3.0, 3.0, 3.0, 3.0, 3.0, 3.0, 3.0, 3.0])
                .view([4, 4]);
        rode.cluster(&repr);
        assert_eq!(Vec::<f32>::try_from(&rode.roles_in_use).unwrap(), vec![1.0, 1.0, 0.0]);
        let h = Tensor::randn([64, 8], (Kind::Float, Device::Cpu));
        let role_q = rode.role_values(&h);
        for epsilon in [0.0, 0.5, 1.0] {
            let roles = rode.choose_roles(&role_q, epsilon, &Tensor::rand([64, 2], (Kind::Float, Device::Cpu)));
            assert!(Vec::<i64>::try_from(&roles).unwrap().iter().all(|&r| r < 2), "epsilon {epsilon}: {roles}");
        }
        let roles = Tensor::from_slice(&[0i64, 1, 0, 1]).repeat([16]);
        let allowed = rode.allowed(&roles);
        assert_eq!(Vec::<f32>::try_from(allowed.get(1)).unwrap(), vec![0.0, 0.0, 1.0, 1.0]);
        // Each row's values are its role's head over all actions.
        let values = rode.values_of(&h, &roles);
        let all = rode.action_values(&h);
        assert!(values.get(1).allclose(&all.get(1).get(1), 1e-6, 1e-6, false));
        assert_eq!(values.size(), vec![64, 4]);
        // The best within each row's role is the best of its own actions; role 2 has none, so
        // a row holding it keeps every action.
        let q = Tensor::from_slice(&[9.0f32, 1.0, 2.0, 3.0]).view([1, 4]).repeat([3, 1]);
        let within = rode.within_roles(&q, &Tensor::from_slice(&[0i64, 1, 2]));
        assert_eq!(Vec::<f32>::try_from(within.amax([-1], false)).unwrap(), vec![9.0, 3.0, 9.0]);
        assert_eq!(Vec::<i64>::try_from(within.argmax(-1, false)).unwrap(), vec![0, 3, 0]);
    }

    #[test]
    fn the_encoder_learns_what_an_action_does() {
        // One agent whose action k moves its observation by k/2: the next observation depends
        // on the action alone, so the forward model's loss falls far.
        tch::manual_seed(0);
        let vs = nn::VarStore::new(Device::Cpu);
        let encoder = ActionEncoder::new(vs.root() / "enc", 1, 1, 3, shape(2));
        let mut opt = crate::nn::optim::Adam::new(&vs, "enc", 1e-2, 1e-8, 0.0);
        let actions = Tensor::randint(3, [20, 8], (Kind::Int64, Device::Cpu));
        let steps = actions.to_kind(Kind::Float) * 0.5;
        let obs = (steps.cumsum(0, Kind::Float) - &steps).unsqueeze(-1);
        let rewards = Tensor::zeros([20, 8], (Kind::Float, Device::Cpu));
        let has_next = Tensor::ones([20, 8], (Kind::Float, Device::Cpu));
        let _ = has_next.get(19).fill_(0.0);
        let first = encoder.loss(&obs, &actions, &rewards, &has_next).double_value(&[]);
        for _ in 0..300 {
            opt.zero_grad();
            let loss = encoder.loss(&obs, &actions, &rewards, &has_next);
            loss.backward();
            opt.clip_and_step(10.0);
        }
        let last = encoder.loss(&obs, &actions, &rewards, &has_next).double_value(&[]);
        assert!(last < first / 3.0, "loss {first} -> {last}");
    }
}
