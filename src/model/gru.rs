//! A GRU cell stepped one time step at a time, so that the hidden state can be reset inside a
//! training chunk wherever an episode starts.

use tch::{nn, Tensor};

#[derive(Debug)]
pub struct GruCell {
    input: nn::Linear,
    hidden: nn::Linear,
    pub hidden_dim: i64,
}

impl GruCell {
    pub fn new(p: nn::Path, in_dim: i64, hidden_dim: i64) -> GruCell {
        GruCell {
            input: nn::linear(&p / "ih", in_dim, 3 * hidden_dim, Default::default()),
            hidden: nn::linear(&p / "hh", hidden_dim, 3 * hidden_dim, Default::default()),
            hidden_dim,
        }
    }

    /// One step: `x [B, in]`, `h [B, H]` -> `h' [B, H]` (PyTorch's GRU equations).
    pub fn step(&self, x: &Tensor, h: &Tensor) -> Tensor {
        let gi = x.apply(&self.input).chunk(3, -1);
        let gh = h.apply(&self.hidden).chunk(3, -1);
        let r = (&gi[0] + &gh[0]).sigmoid();
        let z = (&gi[1] + &gh[1]).sigmoid();
        let n = (&gi[2] + r * &gh[2]).tanh();
        (1.0f64 - &z) * n + z * h
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    #[test]
    fn the_cell_follows_the_gru_equations() {
        let vs = nn::VarStore::new(Device::Cpu);
        let cell = GruCell::new(vs.root(), 3, 2);
        let x = Tensor::randn([4, 3], (Kind::Float, Device::Cpu));
        let h = Tensor::randn([4, 2], (Kind::Float, Device::Cpu));
        let got = cell.step(&x, &h);
        // The same through libtorch's own gru_cell with the same weights.
        let want = x.gru_cell(&h, &cell.input.ws, &cell.hidden.ws, cell.input.bs.as_ref(), cell.hidden.bs.as_ref());
        assert!(got.allclose(&want, 1e-5, 1e-6, false));
    }
}
