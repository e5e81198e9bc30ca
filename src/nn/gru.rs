//! A GRU cell stepped one time step at a time, so that the hidden state can be reset inside a
//! training chunk wherever an episode starts. Each step is libtorch's own `gru_cell`: one call
//! across the boundary instead of a dozen small ones.

use tch::{nn, Kind, Tensor};

use super::layers::Layers;

#[derive(Debug)]
pub struct GruCell {
    /// `[3 H, in]`, `[3 H, H]`, `[3 H]`, `[3 H]` in PyTorch's gate order (reset, update, new).
    w_ih: Tensor,
    w_hh: Tensor,
    b_ih: Tensor,
    b_hh: Tensor,
    pub hidden_dim: i64,
}

impl GruCell {
    /// Parameters `ih.weight`, `ih.bias`, `hh.weight`, `hh.bias` under `p`.
    pub fn new(p: nn::Path, in_dim: i64, hidden_dim: i64, layers: &Layers) -> GruCell {
        let (ih, hh) = (&p / "ih", &p / "hh");
        GruCell {
            w_ih: layers.gru_weight(&ih, "weight", 3 * hidden_dim, in_dim),
            b_ih: layers.gru_bias(&ih, "bias", 3 * hidden_dim, in_dim),
            w_hh: layers.gru_weight(&hh, "weight", 3 * hidden_dim, hidden_dim),
            b_hh: layers.gru_bias(&hh, "bias", 3 * hidden_dim, hidden_dim),
            hidden_dim,
        }
    }

    /// One step: `x [B, in]`, `h [B, H]` -> `h' [B, H]` (PyTorch's GRU equations).
    pub fn step(&self, x: &Tensor, h: &Tensor) -> Tensor {
        x.gru_cell(h, &self.w_ih, &self.w_hh, Some(&self.b_ih), Some(&self.b_hh))
    }

    /// Steps along sequences `x [L, B, in]` from `h0 [B, H]`; where given, the state is
    /// multiplied by `masks [L, B]` (0 where an episode starts) before each step. Returns every
    /// step's output `[L, B, H]` and the state entering each step.
    ///
    /// The steps come out of `x` by one `unbind`, not one `select` a step: a select's gradient
    /// is a zero tensor of the size of all of `x`, so a select per step makes the backward pass
    /// quadratic in `L`.
    pub fn unroll(&self, x: &Tensor, h0: &Tensor, masks: Option<&Tensor>) -> (Tensor, Vec<Tensor>) {
        let masks = masks.map(|m| m.unsqueeze(-1).unbind(0));
        let mut h = h0.shallow_clone();
        let (mut entering, mut outs) = (Vec::new(), Vec::new());
        for (t, x_t) in x.unbind(0).iter().enumerate() {
            if let Some(masks) = &masks {
                h = &h * &masks[t];
            }
            entering.push(h.shallow_clone());
            h = self.step(x_t, &h);
            outs.push(h.shallow_clone());
        }
        (Tensor::stack(&outs, 0), entering)
    }

    /// Steps along sequences `x [L, B, in]` from `h0 [B, H]` where row `b` exists for its first
    /// `lengths[b]` steps only, longest first (replayed episodes padded to the longest). Each step
    /// computes only the rows still inside their sequence, so a batch costs the sum of its
    /// lengths instead of `B` times the longest: a GRF batch of 32 episodes of 60 steps on average
    /// is padded to the one that ran 401. Returns every step's output `[L, B, H]` and, if asked,
    /// the state entering each step `[L, B, H]`; both are zero past a row's length.
    pub fn unroll_ragged(&self, x: &Tensor, h0: &Tensor, lengths: &[i64], entering: bool) -> (Tensor, Option<Tensor>) {
        assert_eq!(lengths.len() as i64, x.size()[1], "one length per row");
        assert!(lengths.windows(2).all(|w| w[0] >= w[1]), "rows must come longest first: {lengths:?}");
        let mut h = h0.shallow_clone();
        let (mut entered, mut outs) = (Vec::new(), Vec::new());
        for (t, x_t) in x.unbind(0).iter().enumerate() {
            let inside = lengths.iter().take_while(|&&len| len > t as i64).count() as i64;
            if inside == 0 {
                break;
            }
            if inside < h.size()[0] {
                h = h.narrow(0, 0, inside);
            }
            if entering {
                entered.push(h.shallow_clone());
            }
            h = self.step(&x_t.narrow(0, 0, inside), &h);
            outs.push(h.shallow_clone());
        }
        // The rows inside at each step, time-major, are the order the steps produced them in.
        let (l, b) = (x.size()[0], x.size()[1]);
        let steps = Tensor::arange(l, (Kind::Int64, x.device())).unsqueeze(1);
        let inside = steps.lt_tensor(&Tensor::from_slice(lengths).to_device(x.device()).unsqueeze(0));
        let inside = inside.unsqueeze(-1).expand([l, b, self.hidden_dim], false);
        let spread = |parts: &[Tensor]| {
            let zeros = Tensor::zeros([l, b, self.hidden_dim], (x.kind(), x.device()));
            if parts.is_empty() {
                zeros
            } else {
                zeros.masked_scatter(&inside, &Tensor::cat(parts, 0))
            }
        };
        (spread(&outs), entering.then(|| spread(&entered)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{Activation, Init};
    use tch::Device;

    #[test]
    fn the_cell_follows_the_gru_equations() {
        for init in [Init::Default, Init::Orthogonal] {
            let vs = nn::VarStore::new(Device::Cpu);
            let layers = Layers { init, activation: Activation::Tanh, input_norm: false, layer_norm: false };
            let cell = GruCell::new(vs.root(), 3, 2, &layers);
            let x = Tensor::randn([4, 3], (Kind::Float, Device::Cpu));
            let h = Tensor::randn([4, 2], (Kind::Float, Device::Cpu));
            let got = cell.step(&x, &h);
            // The equations written out: r, z gates, the candidate n, h' = (1 - z) n + z h.
            let gi = (x.matmul(&cell.w_ih.tr()) + &cell.b_ih).chunk(3, -1);
            let gh = (h.matmul(&cell.w_hh.tr()) + &cell.b_hh).chunk(3, -1);
            let r = (&gi[0] + &gh[0]).sigmoid();
            let z = (&gi[1] + &gh[1]).sigmoid();
            let n = (&gi[2] + r * &gh[2]).tanh();
            let want = (1.0f64 - &z) * n + z * &h;
            assert!(got.allclose(&want, 1e-5, 1e-6, false), "{init:?}");
        }
    }

    #[test]
    fn unrolling_steps_through_the_sequence_resetting_where_the_masks_say() {
        let vs = nn::VarStore::new(Device::Cpu);
        let layers = Layers { init: Init::Default, activation: Activation::Tanh, input_norm: false, layer_norm: false };
        let cell = GruCell::new(vs.root(), 3, 2, &layers);
        let x = Tensor::randn([5, 4, 3], (Kind::Float, Device::Cpu)).set_requires_grad(true);
        let h0 = Tensor::randn([4, 2], (Kind::Float, Device::Cpu));
        let masks = Tensor::ones([5, 4], (Kind::Float, Device::Cpu));
        let _ = masks.get(2).get(1).fill_(0.0);
        let (outs, entering) = cell.unroll(&x, &h0, Some(&masks));
        // Step by step, each step selected from x.
        let mut h = h0.shallow_clone();
        let mut want = Vec::new();
        for t in 0..5 {
            h = &h * masks.get(t).unsqueeze(-1);
            assert!(entering[t as usize].allclose(&h, 1e-6, 1e-7, false), "state entering step {t}");
            h = cell.step(&x.get(t), &h);
            want.push(h.shallow_clone());
        }
        let want = Tensor::stack(&want, 0);
        assert!(outs.allclose(&want, 1e-6, 1e-7, false));
        assert!(entering[2].get(1).abs().sum(Kind::Float).double_value(&[]) == 0.0, "the reset row starts from zero");
        // The same gradient with respect to the inputs either way.
        let grad = |y: &Tensor| {
            let g = Tensor::run_backward(&[(y * y).sum(Kind::Float)], &[&x], false, false);
            g[0].shallow_clone()
        };
        assert!(grad(&outs).allclose(&grad(&want), 1e-5, 1e-6, false));
    }

    #[test]
    fn a_ragged_unroll_computes_each_row_for_its_own_length_only() {
        let vs = nn::VarStore::new(Device::Cpu);
        let layers = Layers { init: Init::Default, activation: Activation::Tanh, input_norm: false, layer_norm: false };
        let cell = GruCell::new(vs.root(), 3, 2, &layers);
        let lengths = [6i64, 6, 4, 1];
        let x = Tensor::randn([6, 4, 3], (Kind::Float, Device::Cpu)).set_requires_grad(true);
        let h0 = Tensor::randn([4, 2], (Kind::Float, Device::Cpu));
        let (outs, entering) = cell.unroll_ragged(&x, &h0, &lengths, true);
        let entering = entering.expect("asked for");
        // Every row over every step, then the steps past each row's length zeroed.
        let (full, full_entering) = cell.unroll(&x, &h0, None);
        let inside: Vec<f32> = (0..6).flat_map(|t| lengths.map(|len| f32::from(u8::from(t < len)))).collect();
        let inside = Tensor::from_slice(&inside).view([6, 4, 1]);
        let want = &full * &inside;
        assert!(outs.allclose(&want, 1e-6, 1e-7, false));
        assert!(entering.allclose(&(Tensor::stack(&full_entering, 0) * &inside), 1e-6, 1e-7, false));
        assert_eq!(outs.get(1).get(3).abs().sum(Kind::Float).double_value(&[]), 0.0, "past the end: zero");
        let grad = |y: &Tensor| {
            let g = Tensor::run_backward(&[(y * y).sum(Kind::Float)], &[&x], false, false);
            g[0].shallow_clone()
        };
        let g = grad(&outs);
        assert!(g.allclose(&grad(&want), 1e-5, 1e-6, false), "the same gradient inside each row");
        assert_eq!(g.get(5).get(3).abs().sum(Kind::Float).double_value(&[]), 0.0, "none from past the end");
    }
}
