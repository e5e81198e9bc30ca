//! The value-based family's networks (PyMARL's `RNNAgent`, `VDNMixer`, `QMixer`): one recurrent
//! agent Q-network shared by the agents, and the mixers that turn the agents' chosen Q-values into
//! the team's `Q_tot`. The mixer is a trait so that other value-decomposition methods (ROMA,
//! RODE) can bring their own.

use tch::{nn, nn::Module, Kind, Tensor};

use super::gru::GruCell;
use super::layers::Layers;
use crate::config::{Activation, Init, TrainConfig, Variant};

/// A linear layer as PyTorch initialises one (weights and biases uniform in +-1/sqrt(fan-in)),
/// which PyMARL's networks keep: tch's default draws the weights sqrt(6) times wider, and through
/// the mixer's two hypernetwork layers that starts `Q_tot` some fifty times too large.
fn linear(p: nn::Path, in_dim: i64, out_dim: i64) -> nn::Linear {
    let init = pytorch_uniform(in_dim);
    nn::linear(p, in_dim, out_dim, nn::LinearConfig { ws_init: init, bs_init: Some(init), bias: true })
}

/// PyTorch's initialisation of a layer with `in_dim` inputs: uniform in +-1/sqrt(in_dim).
pub fn pytorch_uniform(in_dim: i64) -> nn::Init {
    let bound = 1.0 / (in_dim as f64).sqrt();
    nn::Init::Uniform { lo: -bound, up: bound }
}

/// PyMARL's agent: `fc (ReLU) -> GRU -> fc` over `[o, previous action one-hot, agent id one-hot]`,
/// with libtorch's default initialisation.
#[derive(Debug)]
pub struct QAgent {
    input: nn::Linear,
    gru: GruCell,
    head: nn::Linear,
    pub hidden_dim: i64,
    pub n_actions: i64,
    pub n_agents: i64,
}

impl QAgent {
    pub fn new(p: nn::Path, obs_dim: i64, n_actions: i64, n_agents: i64, hidden: i64) -> QAgent {
        let layers = Layers { init: Init::Default, activation: Activation::Relu, input_norm: false, layer_norm: false };
        QAgent {
            input: linear(&p / "input", obs_dim + n_actions + n_agents, hidden),
            gru: GruCell::new(&p / "gru", hidden, hidden, &layers),
            head: linear(&p / "head", hidden, n_actions),
            hidden_dim: hidden,
            n_actions,
            n_agents,
        }
    }

    /// The network's input for `B` agent rows, `B` a multiple of the agents (rows ordered
    /// environment-major, agent-minor, as everywhere): `obs [.., B, obs]`, `previous [.., B]`
    /// the previous actions and `started [.., B]` 1 where the row is inside an episode (0 at its
    /// first step, where there is no previous action).
    pub fn inputs(&self, obs: &Tensor, previous: &Tensor, started: &Tensor) -> Tensor {
        let rows = *obs.size().iter().rev().nth(1).unwrap();
        let previous = previous.one_hot(self.n_actions).to_kind(Kind::Float) * started.unsqueeze(-1);
        let mut shape = previous.size();
        *shape.last_mut().unwrap() = self.n_agents;
        let ids = super::ddpg::agent_ids(rows, self.n_agents, obs.device()).expand(&shape, false);
        Tensor::cat(&[obs.shallow_clone(), previous, ids], -1)
    }

    /// One step: `inputs [B, in]`, `hidden [B, H]` -> `(Q [B, A], hidden' [B, H])`.
    pub fn step(&self, inputs: &Tensor, hidden: &Tensor) -> (Tensor, Tensor) {
        let h = self.gru.step(&inputs.apply(&self.input).relu(), hidden);
        (h.apply(&self.head), h)
    }

    /// Q-values along whole sequences from a zero state: `inputs [L, B, in]`, `masks [L, B]`
    /// (0 where an episode starts) -> `[L, B, A]`. The input layer runs on every step at once;
    /// only the recurrence goes step by step.
    pub fn unroll(&self, inputs: &Tensor, masks: &Tensor) -> Tensor {
        let (l, b) = (inputs.size()[0], inputs.size()[1]);
        let x = inputs.apply(&self.input).relu();
        let mut h = Tensor::zeros([b, self.hidden_dim], (Kind::Float, inputs.device()));
        let mut outs = Vec::with_capacity(l as usize);
        for t in 0..l {
            h = self.gru.step(&x.get(t), &(&h * masks.get(t).unsqueeze(-1)));
            outs.push(h.shallow_clone());
        }
        Tensor::stack(&outs, 0).apply(&self.head)
    }
}

/// Mixes the agents' Q-values of the actions taken into the team's: `qs [M, N]` and the global
/// `state [M, S]` -> `Q_tot [M]`. Monotonic in every `Q_i`, so the agents' greedy actions are
/// the team's.
pub trait Mixer: std::fmt::Debug {
    fn mix(&self, qs: &Tensor, state: &Tensor) -> Tensor;
}

/// VDN: `Q_tot = sum_i Q_i`.
#[derive(Debug)]
pub struct VdnMixer;

impl Mixer for VdnMixer {
    fn mix(&self, qs: &Tensor, _state: &Tensor) -> Tensor {
        qs.sum_dim_intlist(-1i64, false, Kind::Float)
    }
}

/// QMIX: a two-layer mixing network whose weights come from hypernetworks on the state, made
/// non-negative (`abs`) so that `dQ_tot / dQ_i >= 0`; its biases may take any sign, the last
/// one from a small MLP.
#[derive(Debug)]
pub struct QMixer {
    hyper_w1: nn::Sequential,
    hyper_b1: nn::Linear,
    hyper_w2: nn::Sequential,
    hyper_b2: nn::Sequential,
    n_agents: i64,
    embed: i64,
}

impl QMixer {
    pub fn new(p: nn::Path, n_agents: i64, state_dim: i64, embed: i64, hypernet: i64) -> QMixer {
        let two_layers = |name: &str, out: i64| {
            nn::seq().add(linear(&p / name / "l1", state_dim, hypernet)).add_fn(|x| x.relu()).add(linear(
                &p / name / "l2",
                hypernet,
                out,
            ))
        };
        let hyper_b2 = nn::seq()
            .add(linear(&p / "hyper_b2" / "l1", state_dim, embed))
            .add_fn(|x| x.relu())
            .add(linear(&p / "hyper_b2" / "l2", embed, 1));
        QMixer {
            hyper_w1: two_layers("hyper_w1", n_agents * embed),
            hyper_b1: linear(&p / "hyper_b1", state_dim, embed),
            hyper_w2: two_layers("hyper_w2", embed),
            hyper_b2,
            n_agents,
            embed,
        }
    }
}

impl Mixer for QMixer {
    fn mix(&self, qs: &Tensor, state: &Tensor) -> Tensor {
        let m = qs.size()[0];
        let w1 = self.hyper_w1.forward(state).abs().view([m, self.n_agents, self.embed]);
        let b1 = self.hyper_b1.forward(state).view([m, 1, self.embed]);
        let hidden = (qs.view([m, 1, self.n_agents]).bmm(&w1) + b1).elu();
        let w2 = self.hyper_w2.forward(state).abs().view([m, self.embed, 1]);
        let b2 = self.hyper_b2.forward(state).view([m, 1, 1]);
        (hidden.bmm(&w2) + b2).view([m])
    }
}

/// The variant's mixer, its parameters under `p`.
pub fn mixer(p: nn::Path, variant: Variant, n_agents: i64, state_dim: i64, config: &TrainConfig) -> Box<dyn Mixer> {
    match variant {
        Variant::Qmix => {
            Box::new(QMixer::new(p, n_agents, state_dim, config.mixer_embed as i64, config.hypernet_hidden as i64))
        }
        Variant::Vdn => Box::new(VdnMixer),
        other => panic!("{} is not a value-decomposition variant", other.name()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    #[test]
    fn vdn_is_the_sum_of_the_agents_values() {
        let qs = Tensor::randn([7, 3], (Kind::Float, Device::Cpu));
        let state = Tensor::randn([7, 5], (Kind::Float, Device::Cpu));
        let tot = VdnMixer.mix(&qs, &state);
        assert!(tot.allclose(&qs.sum_dim_intlist(-1i64, false, Kind::Float), 1e-6, 1e-6, false));
    }

    #[test]
    fn qmix_is_monotonic_in_every_agents_value() {
        // dQ_tot / dQ_i >= 0 everywhere, on random inputs and random mixer weights.
        for seed in 0..5 {
            tch::manual_seed(seed);
            let vs = nn::VarStore::new(Device::Cpu);
            let mixer = QMixer::new(vs.root(), 4, 9, 8, 16);
            let qs = (Tensor::randn([64, 4], (Kind::Float, Device::Cpu)) * 5.0).set_requires_grad(true);
            let state = Tensor::randn([64, 9], (Kind::Float, Device::Cpu));
            let tot = mixer.mix(&qs, &state);
            assert_eq!(tot.size(), vec![64]);
            tot.sum(Kind::Float).backward();
            let grad = qs.grad();
            assert!(grad.min().double_value(&[]) >= 0.0, "a negative dQ_tot/dQ_i at seed {seed}");
            assert!(grad.max().double_value(&[]) > 0.0, "the mixer passes some gradient");
            // ...and it is not a sum: the weights depend on the state.
            let other = Tensor::randn([64, 9], (Kind::Float, Device::Cpu));
            assert!(!mixer.mix(&qs, &other).allclose(&tot, 1e-3, 1e-3, false));
        }
    }

    #[test]
    fn the_agent_input_carries_the_previous_action_and_the_agent_id() {
        let vs = nn::VarStore::new(Device::Cpu);
        let agent = QAgent::new(vs.root(), 2, 3, 2, 8);
        // Two environments of two agents; the second environment's episode just started.
        let obs = Tensor::from_slice(&[0.5f32, 0.5, 1.0, 1.0, 2.0, 2.0, 3.0, 3.0]).view([4, 2]);
        let previous = Tensor::from_slice(&[2i64, 0, 1, 1]);
        let started = Tensor::from_slice(&[1.0f32, 1.0, 0.0, 0.0]);
        let x = agent.inputs(&obs, &previous, &started);
        let want = Tensor::from_slice(&[
            0.5f32, 0.5, 0.0, 0.0, 1.0, 1.0, 0.0, //
            1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 1.0, //
            2.0, 2.0, 0.0, 0.0, 0.0, 1.0, 0.0, //
            3.0, 3.0, 0.0, 0.0, 0.0, 0.0, 1.0,
        ])
        .view([4, 7]);
        assert!(x.equal(&want), "{x}");
        // The same with a leading time dimension.
        let seq = agent.inputs(&obs.unsqueeze(0).repeat([3, 1, 1]), &previous.repeat([3, 1]), &started.repeat([3, 1]));
        assert!(seq.get(2).equal(&want));
    }

    #[test]
    fn unrolling_a_sequence_gives_the_q_values_of_stepping_through_it() {
        let vs = nn::VarStore::new(Device::Cpu);
        let agent = QAgent::new(vs.root(), 4, 3, 2, 8);
        let inputs = Tensor::randn([5, 6, 9], (Kind::Float, Device::Cpu));
        let masks = Tensor::ones([5, 6], (Kind::Float, Device::Cpu));
        let _ = masks.get(3).narrow(0, 0, 2).fill_(0.0);
        let unrolled = agent.unroll(&inputs, &masks);
        let mut h = Tensor::zeros([6, 8], (Kind::Float, Device::Cpu));
        for t in 0..5 {
            let (q, h2) = agent.step(&inputs.get(t), &(&h * masks.get(t).unsqueeze(-1)));
            assert!(q.allclose(&unrolled.get(t), 1e-5, 1e-6, false), "step {t}");
            h = h2;
        }
    }
}
