//! How the policy and critic networks are built: the weight initialisation, the hidden
//! activation, an optional LayerNorm on the inputs and one after every hidden layer, chosen
//! once in the configuration (`TrainConfig::{init, activation, input_norm, layer_norm}`) so
//! that every network follows the same rule.

use clap::ValueEnum;
use serde::{Deserialize, Serialize};
use tch::{nn, nn::Module, Kind, Tensor};

/// How the policy and critic weights start.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Init {
    /// libtorch's defaults (Kaiming uniform), a small normal action head.
    Default,
    /// MAPPO practice: orthogonal, gain sqrt(2) (ReLU) or 5/3 (tanh) for hidden layers, 0.01
    /// for the action head, 1 for the value head and the GRU; zero biases.
    Orthogonal,
}

/// The hidden activation of the policy and critic networks.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Activation {
    Tanh,
    Relu,
}

/// The building rule of a run's networks.
#[derive(Clone, Copy, Debug)]
pub struct Layers {
    pub init: Init,
    pub activation: Activation,
    pub input_norm: bool,
    /// LayerNorm after every hidden layer's activation and on the GRU's output
    /// (marlbenchmark/on-policy's `MLPLayer` and `RNNLayer`).
    pub layer_norm: bool,
}

/// A hidden layer: linear, the activation, then LayerNorm when `layer_norm` is on.
#[derive(Debug)]
pub struct HiddenLayer {
    linear: nn::Linear,
    norm: Option<nn::LayerNorm>,
    activation: Activation,
}

impl Module for HiddenLayer {
    fn forward(&self, x: &Tensor) -> Tensor {
        let y = activate(self.activation, &x.apply(&self.linear));
        match &self.norm {
            Some(norm) => y.apply(norm),
            None => y,
        }
    }
}

fn activate(activation: Activation, x: &Tensor) -> Tensor {
    match activation {
        Activation::Tanh => x.tanh(),
        Activation::Relu => x.relu(),
    }
}

/// Gain of a hidden layer under orthogonal initialisation (sqrt(2) for ReLU, 5/3 for tanh).
fn hidden_gain(activation: Activation) -> f64 {
    match activation {
        Activation::Relu => std::f64::consts::SQRT_2,
        Activation::Tanh => 5.0 / 3.0,
    }
}

impl Layers {
    /// A hidden layer (its weights at `p`, its LayerNorm, if any, at `p.norm`).
    pub fn hidden(&self, p: nn::Path, in_dim: i64, out_dim: i64) -> HiddenLayer {
        HiddenLayer {
            norm: self.hidden_norm(&p / "norm", out_dim),
            linear: self.linear(p, in_dim, out_dim, hidden_gain(self.activation)),
            activation: self.activation,
        }
    }

    /// LayerNorm over the last dimension when `layer_norm` is on (after a hidden layer or a
    /// recurrent cell).
    pub fn hidden_norm(&self, p: nn::Path, dim: i64) -> Option<nn::LayerNorm> {
        norm_if(self.layer_norm, p, dim)
    }

    /// A linear output layer with orthogonal `gain` (0.01 for an action head, 1 for a value
    /// head, as in MAPPO practice); under the default initialisation, libtorch's Kaiming
    /// uniform, and a small normal action head when `gain < 1`.
    pub fn output(&self, p: nn::Path, in_dim: i64, out_dim: i64, gain: f64) -> nn::Linear {
        match self.init {
            Init::Orthogonal => self.linear(p, in_dim, out_dim, gain),
            Init::Default if gain < 1.0 => nn::linear(
                p,
                in_dim,
                out_dim,
                nn::LinearConfig { ws_init: nn::Init::Randn { mean: 0.0, stdev: 0.01 }, ..Default::default() },
            ),
            Init::Default => nn::linear(p, in_dim, out_dim, Default::default()),
        }
    }

    fn linear(&self, p: nn::Path, in_dim: i64, out_dim: i64, gain: f64) -> nn::Linear {
        match self.init {
            Init::Default => nn::linear(p, in_dim, out_dim, Default::default()),
            Init::Orthogonal => nn::linear(
                p,
                in_dim,
                out_dim,
                nn::LinearConfig {
                    ws_init: nn::Init::Orthogonal { gain },
                    bs_init: Some(nn::Init::Const(0.0)),
                    bias: true,
                },
            ),
        }
    }

    /// The GRU's weights `[3 H, in]` and `[3 H, H]` and biases: orthogonal with zero biases, or
    /// libtorch's default.
    pub fn gru_weight(&self, p: &nn::Path, name: &str, rows: i64, cols: i64) -> Tensor {
        let init = match self.init {
            Init::Orthogonal => nn::Init::Orthogonal { gain: 1.0 },
            Init::Default => nn::init::DEFAULT_KAIMING_UNIFORM,
        };
        p.var(name, &[rows, cols], init)
    }

    pub fn gru_bias(&self, p: &nn::Path, name: &str, rows: i64, fan_in: i64) -> Tensor {
        let init = match self.init {
            Init::Orthogonal => nn::Init::Const(0.0),
            Init::Default => {
                let bound = 1.0 / (fan_in as f64).sqrt();
                nn::Init::Uniform { lo: -bound, up: bound }
            }
        };
        p.var(name, &[rows], init)
    }

    /// LayerNorm over the last dimension when `input_norm` is on.
    pub fn input_norm(&self, p: nn::Path, dim: i64) -> Option<nn::LayerNorm> {
        norm_if(self.input_norm, p, dim)
    }
}

fn norm_if(on: bool, p: nn::Path, dim: i64) -> Option<nn::LayerNorm> {
    on.then(|| nn::layer_norm(p, vec![dim], Default::default()))
}

/// A linear layer as PyTorch initialises one (weights and biases uniform in +-1/sqrt(fan-in)),
/// which PyMARL's networks keep: tch's default draws the weights sqrt(6) times wider, and through
/// the mixer's two hypernetwork layers that starts `Q_tot` some fifty times too large.
pub fn linear(p: nn::Path, in_dim: i64, out_dim: i64) -> nn::Linear {
    let init = pytorch_uniform(in_dim);
    nn::linear(p, in_dim, out_dim, nn::LinearConfig { ws_init: init, bs_init: Some(init), bias: true })
}

/// PyTorch's initialisation of a layer with `in_dim` inputs: uniform in +-1/sqrt(in_dim).
pub fn pytorch_uniform(in_dim: i64) -> nn::Init {
    let bound = 1.0 / (in_dim as f64).sqrt();
    nn::Init::Uniform { lo: -bound, up: bound }
}

/// The agent id one-hot of `rows` agent rows ordered environment-major, agent-minor, as
/// everywhere: `[rows, n_agents]`.
pub fn agent_ids(rows: i64, n_agents: i64, device: tch::Device) -> Tensor {
    Tensor::arange(rows, (Kind::Int64, device)).remainder(n_agents).one_hot(n_agents).to_kind(Kind::Float)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{nn::Module, Device, Kind};

    #[test]
    fn orthogonal_layers_have_orthonormal_rows_times_the_gain_and_zero_biases() {
        let vs = nn::VarStore::new(Device::Cpu);
        let layers =
            Layers { init: Init::Orthogonal, activation: Activation::Relu, input_norm: true, layer_norm: false };
        let l = layers.hidden(vs.root() / "h", 16, 8).linear;
        // W [8, 16] with orthonormal rows scaled by sqrt(2): W W^T = 2 I.
        let gram = l.ws.matmul(&l.ws.tr());
        assert!(gram.allclose(&(Tensor::eye(8, (Kind::Float, Device::Cpu)) * 2.0), 1e-4, 1e-4, false));
        assert_eq!(l.bs.as_ref().unwrap().abs().max().double_value(&[]), 0.0);
        let head = layers.output(vs.root() / "head", 8, 5, 0.01);
        let gram = head.ws.matmul(&head.ws.tr());
        assert!(gram.allclose(&(Tensor::eye(5, (Kind::Float, Device::Cpu)) * 1e-4), 1e-6, 1e-6, false));
        let w = layers.gru_weight(&(vs.root() / "gru"), "w_hh", 12, 4);
        // A tall orthogonal matrix has orthonormal columns.
        assert!(w.tr().matmul(&w).allclose(&Tensor::eye(4, (Kind::Float, Device::Cpu)), 1e-4, 1e-4, false));
        // The input norm gives each row zero mean and unit variance.
        let norm = layers.input_norm(vs.root() / "norm", 6).expect("input_norm is on");
        let x = Tensor::randn([3, 6], (Kind::Float, Device::Cpu)) * 7.0 + 3.0;
        let y = norm.forward(&x);
        assert!(y.mean_dim(-1, false, Kind::Float).abs().max().double_value(&[]) < 1e-5);
        assert!((y.var_dim(-1, false, false) - 1.0).abs().max().double_value(&[]) < 1e-3);
        assert!(activate(layers.activation, &Tensor::from_slice(&[-1.0f32])).double_value(&[0]) == 0.0);
    }

    #[test]
    fn a_hidden_layer_is_linear_then_activation_then_layer_norm_when_asked() {
        let vs = nn::VarStore::new(Device::Cpu);
        let x = Tensor::randn([5, 16], (Kind::Float, Device::Cpu));
        for layer_norm in [false, true] {
            let layers = Layers { init: Init::Orthogonal, activation: Activation::Tanh, input_norm: false, layer_norm };
            let hidden = layers.hidden(vs.root() / format!("h{layer_norm}"), 16, 8);
            let activated = x.apply(&hidden.linear).tanh();
            let y = hidden.forward(&x);
            assert_eq!(hidden.norm.is_some(), layer_norm);
            if layer_norm {
                // Each row normalised: zero mean, unit variance (LayerNorm starts as the identity affine).
                assert!(y.mean_dim(-1, false, Kind::Float).abs().max().double_value(&[]) < 1e-5);
                assert!((y.var_dim(-1, false, false) - 1.0).abs().max().double_value(&[]) < 1e-3);
                assert!(!y.allclose(&activated, 1e-3, 1e-3, false));
            } else {
                assert!(y.allclose(&activated, 1e-6, 1e-6, false));
            }
        }
        let names: Vec<String> = vs.variables().into_keys().collect();
        assert!(
            names.contains(&"htrue.norm.weight".to_string()) && !names.iter().any(|n| n.starts_with("hfalse.norm"))
        );
    }
}
