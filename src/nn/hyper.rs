//! The group consensus policy (GCP): a hypernetwork that maps the group embedding `e^j` to the
//! weights of a small base MLP, which maps `e^j` to the action head
//! (`f_b(e) = W1 tanh(W2 e + b2) + b1`, with `W1, b1, W2, b2 = f_h(e)`).

use tch::{nn, Tensor};

#[derive(Debug)]
pub struct HyperPolicy {
    hyper: nn::Sequential,
    dim: i64,
    base_hidden: i64,
    out: i64,
}

impl HyperPolicy {
    /// `dim` the embedding size, `hidden` the hypernetwork's and the base MLP's width, `out` the
    /// action head's size.
    pub fn new(p: nn::Path, dim: i64, hidden: i64, out: i64) -> HyperPolicy {
        let generated = dim * hidden + hidden + hidden * out + out;
        let hyper = nn::seq()
            .add(nn::linear(&p / "h1", dim, hidden, Default::default()))
            .add_fn(|x| x.tanh())
            .add(nn::linear(&p / "h2", hidden, generated, Default::default()));
        HyperPolicy { hyper, dim, base_hidden: hidden, out }
    }

    /// The base MLP's parameters generated for each row of `e [B, D]`: `(W2 [B, D, H], b2 [B, H],
    /// W1 [B, H, A], b1 [B, A])`. Generated weights are scaled by 1/sqrt(fan-in) so that the base
    /// MLP starts in tanh's linear range whatever the embedding's scale.
    pub fn base_weights(&self, e: &Tensor) -> (Tensor, Tensor, Tensor, Tensor) {
        let (d, h, a) = (self.dim, self.base_hidden, self.out);
        let b = e.size()[0];
        let flat = e.apply(&self.hyper);
        let parts = flat.split_with_sizes([d * h, h, h * a, a], -1);
        let w2 = parts[0].view([b, d, h]) / (d as f64).sqrt();
        let w1 = parts[2].view([b, h, a]) / (h as f64).sqrt();
        (w2, parts[1].shallow_clone(), w1, parts[3].shallow_clone())
    }

    /// `[B, A]` head output (logits or means) for `e [B, D]`.
    pub fn forward(&self, e: &Tensor) -> Tensor {
        let (w2, b2, w1, b1) = self.base_weights(e);
        let hidden = (e.unsqueeze(1).bmm(&w2).squeeze_dim(1) + b2).tanh();
        hidden.unsqueeze(1).bmm(&w1).squeeze_dim(1) + b1
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    #[test]
    fn generated_weights_have_the_base_shapes_and_depend_on_the_embedding() {
        let vs = nn::VarStore::new(Device::Cpu);
        let gcp = HyperPolicy::new(vs.root(), 8, 4, 19);
        let e = Tensor::randn([3, 8], (Kind::Float, Device::Cpu));
        let (w2, b2, w1, b1) = gcp.base_weights(&e);
        assert_eq!(
            (w2.size(), b2.size(), w1.size(), b1.size()),
            (vec![3, 8, 4], vec![3, 4], vec![3, 4, 19], vec![3, 19])
        );
        assert!(!w2.get(0).allclose(&w2.get(1), 1e-6, 1e-6, false), "weights do not depend on e^j");
        assert_eq!(gcp.forward(&e).size(), vec![3, 19]);
        // The same embedding gives the same weights.
        let same = Tensor::cat(&[e.get(0).unsqueeze(0), e.get(0).unsqueeze(0)], 0);
        let (w2, ..) = gcp.base_weights(&same);
        assert!(w2.get(0).allclose(&w2.get(1), 1e-6, 1e-6, false));
    }

    #[test]
    fn the_head_is_the_base_mlp_of_the_generated_weights() {
        let vs = nn::VarStore::new(Device::Cpu);
        let gcp = HyperPolicy::new(vs.root(), 3, 2, 2);
        let e = Tensor::randn([1, 3], (Kind::Float, Device::Cpu));
        let (w2, b2, w1, b1) = gcp.base_weights(&e);
        let want = (e.matmul(&w2.get(0)) + b2).tanh().matmul(&w1.get(0)) + b1;
        assert!(gcp.forward(&e).allclose(&want, 1e-5, 1e-6, false));
    }
}
