//! Action distributions and how the GCP's and the GGP's are combined (`method.md`, "Combining
//! the two policies").

use tch::{Kind, Tensor};

use crate::config::Combine;

/// A batch of action distributions.
#[derive(Debug)]
pub enum ActionDist {
    /// `[B, A]` normalised log-probabilities.
    Categorical { log_probs: Tensor },
    /// `[B, A]` means and `[A]` log standard deviations.
    Gaussian { mean: Tensor, log_std: Tensor },
}

/// A policy head's raw output: logits (discrete) or means (continuous).
pub type HeadOut = Tensor;

impl ActionDist {
    /// Combines the heads that act. `gc` and `gg` are the GCP's and the GGP's outputs; at least one
    /// is present. Discrete: the mixture `(p_gc + p_gg) / 2` or the product (summed logits).
    /// Continuous: the means add up (`u = mu_gc + mu_gg`), one learned state-independent log-std.
    ///
    /// `gcp_weight` in (0, 1] scales the GCP's part while it is ramped in: the mixture becomes
    /// `(w/2) p_gc + (1 - w/2) p_gg`, the product sums `w` times the GCP's logits, and the means
    /// add `w mu_gc`. At 1 these are the rules above.
    pub fn combine(
        gc: Option<&HeadOut>,
        gg: Option<&HeadOut>,
        log_std: Option<&Tensor>,
        combine: Combine,
        gcp_weight: f64,
    ) -> ActionDist {
        let w = gcp_weight;
        match log_std {
            Some(log_std) => {
                let mean = match (gc, gg) {
                    (Some(a), Some(b)) => a * w + b,
                    (Some(a), None) | (None, Some(a)) => a.shallow_clone(),
                    (None, None) => panic!("no policy head acts"),
                };
                ActionDist::Gaussian { mean, log_std: log_std.shallow_clone() }
            }
            None => {
                let log_probs = match (gc, gg, combine) {
                    (Some(a), Some(b), Combine::Mixture) => {
                        let (share_gc, share_gg) = (w / 2.0, 1.0 - w / 2.0);
                        let both = Tensor::stack(
                            &[
                                a.log_softmax(-1, Kind::Float) + share_gc.ln(),
                                b.log_softmax(-1, Kind::Float) + share_gg.ln(),
                            ],
                            0,
                        );
                        both.logsumexp([0], false)
                    }
                    (Some(a), Some(b), Combine::Product) => (a * w + b).log_softmax(-1, Kind::Float),
                    (Some(a), None, _) | (None, Some(a), _) => a.log_softmax(-1, Kind::Float),
                    (None, None, _) => panic!("no policy head acts"),
                };
                ActionDist::Categorical { log_probs }
            }
        }
    }

    /// One sample per row: `[B]` indices (Int64) or `[B, A]` reals.
    pub fn sample(&self) -> Tensor {
        match self {
            ActionDist::Categorical { log_probs } => log_probs.exp().multinomial(1, true).squeeze_dim(-1),
            ActionDist::Gaussian { mean, log_std } => mean + mean.randn_like() * log_std.exp(),
        }
    }

    /// The most likely action of each row.
    pub fn mode(&self) -> Tensor {
        match self {
            ActionDist::Categorical { log_probs } => log_probs.argmax(-1, false),
            ActionDist::Gaussian { mean, .. } => mean.shallow_clone(),
        }
    }

    /// `[B]` log-probability of `actions`.
    pub fn log_prob(&self, actions: &Tensor) -> Tensor {
        match self {
            ActionDist::Categorical { log_probs } => {
                log_probs.gather(-1, &actions.unsqueeze(-1), false).squeeze_dim(-1)
            }
            ActionDist::Gaussian { mean, log_std } => {
                let z = (actions - mean) / log_std.exp();
                (z.square() * -0.5 - log_std - 0.5 * (2.0 * std::f64::consts::PI).ln()).sum_dim_intlist(
                    -1i64,
                    false,
                    Kind::Float,
                )
            }
        }
    }

    /// `[B]` entropy (exact for both kinds, the mixture included).
    pub fn entropy(&self) -> Tensor {
        match self {
            ActionDist::Categorical { log_probs } => {
                -(log_probs.exp() * log_probs).sum_dim_intlist(-1i64, false, Kind::Float)
            }
            ActionDist::Gaussian { mean, log_std } => {
                let per_dim = log_std + 0.5 * (1.0 + (2.0 * std::f64::consts::PI).ln());
                per_dim.sum(Kind::Float).expand([mean.size()[0]], false)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    fn logits(v: &[f32]) -> Tensor {
        Tensor::from_slice(v).view([1, -1])
    }

    #[test]
    fn the_mixture_is_a_distribution_with_the_right_log_probability() {
        let (a, b) = (logits(&[1.0, 0.0, -1.0, 2.0]), logits(&[0.0, 3.0, 0.5, -2.0]));
        let dist = ActionDist::combine(Some(&a), Some(&b), None, Combine::Mixture, 1.0);
        let ActionDist::Categorical { log_probs } = &dist else { panic!() };
        let p = log_probs.exp();
        assert!((p.sum(Kind::Float).double_value(&[]) - 1.0).abs() < 1e-6);
        let (pa, pb) = (a.softmax(-1, Kind::Float), b.softmax(-1, Kind::Float));
        for action in 0..4i64 {
            let want = 0.5 * (pa.double_value(&[0, action]) + pb.double_value(&[0, action]));
            let got = dist.log_prob(&Tensor::from_slice(&[action])).exp().double_value(&[0]);
            assert!((got - want).abs() < 1e-6, "action {action}: {got} vs {want}");
        }
        let entropy = dist.entropy().double_value(&[0]);
        let want: f64 = (0..4).map(|k| p.double_value(&[0, k])).map(|q| -q * q.ln()).sum();
        assert!((entropy - want).abs() < 1e-6);
    }

    #[test]
    fn the_product_sums_logits_and_one_head_is_itself() {
        let (a, b) = (logits(&[1.0, 0.0, -1.0]), logits(&[0.0, 3.0, 0.5]));
        let ActionDist::Categorical { log_probs } =
            ActionDist::combine(Some(&a), Some(&b), None, Combine::Product, 1.0)
        else {
            panic!()
        };
        assert!(log_probs.allclose(&(&a + &b).log_softmax(-1, Kind::Float), 1e-6, 1e-6, false));
        let ActionDist::Categorical { log_probs } = ActionDist::combine(None, Some(&b), None, Combine::Mixture, 1.0)
        else {
            panic!()
        };
        assert!(log_probs.allclose(&b.log_softmax(-1, Kind::Float), 1e-6, 1e-6, false));
    }

    #[test]
    fn gaussian_means_add_and_log_probability_is_right() {
        let (a, b) = (logits(&[0.5, -1.0]), logits(&[0.25, 0.5]));
        let log_std = Tensor::from_slice(&[0.0f32, (2.0f32).ln()]);
        let dist = ActionDist::combine(Some(&a), Some(&b), Some(&log_std), Combine::Mixture, 1.0);
        assert!(dist.mode().allclose(&logits(&[0.75, -0.5]), 1e-6, 1e-6, false));
        let x = logits(&[1.75, 1.5]);
        // N(1.75; 0.75, 1) N(1.5; -0.5, 2): z = (1, 1).
        let want = -0.5 - 0.5 - (2.0f64).ln() - (2.0 * std::f64::consts::PI).ln();
        assert!((dist.log_prob(&x).double_value(&[0]) - want).abs() < 1e-5);
        let want_entropy = (2.0f64).ln() + 1.0 + (2.0 * std::f64::consts::PI).ln();
        assert!((dist.entropy().double_value(&[0]) - want_entropy).abs() < 1e-5);
    }

    #[test]
    fn samples_follow_the_distribution() {
        tch::manual_seed(3);
        let dist =
            ActionDist::Categorical { log_probs: logits(&[0.7f32.ln(), 0.2f32.ln(), 0.1f32.ln()]).repeat([20000, 1]) };
        let counts = dist.sample().bincount::<Tensor>(None, 3).to_kind(Kind::Float) / 20000.0;
        assert!(counts.allclose(&Tensor::from_slice(&[0.7f32, 0.2, 0.1]), 0.0, 0.02, false), "{counts}");
        let _ = Device::Cpu;
    }
}
