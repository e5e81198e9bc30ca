//! Action distributions and how the GCP's and the GGP's are combined (`docs/method.md`, "Combining
//! the two policies").

use clap::ValueEnum;
use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor};

/// How the two policies' discrete action distributions are combined.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Combine {
    /// `p = (p_gc + p_gg) / 2`: a valid distribution ("the sum of action distributions").
    Mixture,
    /// `p ∝ p_gc * p_gg` (the logits are summed).
    Product,
}

/// A batch of action distributions.
#[derive(Debug)]
pub enum ActionDist {
    /// `[B, A]` normalised log-probabilities.
    Categorical { log_probs: Tensor },
    /// `[B, A]` means and `[A]` log standard deviations.
    Gaussian { mean: Tensor, log_std: Tensor },
    /// A deterministic actor's `[B, A]` actions with Gaussian exploration noise of standard
    /// deviation `noise_std` (0: none), the noisy action clipped to `[low, high]`. It has no
    /// density that anything reads: its log-probability and entropy are zeros (its learners
    /// are off-policy and never ask).
    Deterministic { action: Tensor, noise_std: f64, low: f64, high: f64 },
    /// A Gaussian of `[B, A]` means and `[B, A]` log standard deviations (both per row) mapped
    /// into `[low, high]` by a tanh: the MADDPG authors' continuous actor. Its mode is the
    /// squashed mean; like `Deterministic` its density is read by nothing (zeros).
    Squashed { mean: Tensor, log_std: Tensor, low: f64, high: f64 },
}

/// `x` mapped into `[low, high]` by a tanh.
pub fn squash(x: &Tensor, low: f64, high: f64) -> Tensor {
    x.tanh() * ((high - low) / 2.0) + (high + low) / 2.0
}

/// A policy head's raw output: logits (discrete) or means (continuous).
pub type HeadOut = Tensor;

/// Why a PPO policy without an acting head cannot act.
const NO_HEAD: &str = "no policy head acts: a PPO policy needs its GCP (acting at a weight above 0) or its GGP";

impl ActionDist {
    /// Combines the heads that act. `gc` and `gg` are the GCP's and the GGP's outputs; at least one
    /// is present. Discrete: the mixture `(p_gc + p_gg) / 2` or the product (summed logits).
    /// Continuous: the means add up (`u = mu_gc + mu_gg`), one learned state-independent log-std.
    ///
    /// `gcp_weight` in (0, 1] scales the GCP's part while it is ramped in: the mixture becomes
    /// `(w/2) p_gc + (1 - w/2) p_gg`, the product sums `w` times the GCP's logits, and the means
    /// add `w mu_gc`. At 1 these are the rules above. Neither head: an error.
    pub fn combine(
        gc: Option<&HeadOut>,
        gg: Option<&HeadOut>,
        log_std: Option<&Tensor>,
        combine: Combine,
        gcp_weight: f64,
    ) -> anyhow::Result<ActionDist> {
        let w = gcp_weight;
        match log_std {
            Some(log_std) => {
                let mean = match (gc, gg) {
                    (Some(a), Some(b)) => a * w + b,
                    (Some(a), None) | (None, Some(a)) => a.shallow_clone(),
                    (None, None) => anyhow::bail!("{NO_HEAD}"),
                };
                Ok(ActionDist::Gaussian { mean, log_std: log_std.shallow_clone() })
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
                    (None, None, _) => anyhow::bail!("{NO_HEAD}"),
                };
                Ok(ActionDist::Categorical { log_probs })
            }
        }
    }

    /// Epsilon-greedy over `q [B, A]`: the greedy action with probability `1 - epsilon`, else
    /// one drawn uniformly (so the greedy one has `1 - epsilon + epsilon / A`). Sampled through
    /// the same noise as every policy; its mode is the greedy action.
    pub fn epsilon_greedy(q: &Tensor, epsilon: f64) -> ActionDist {
        let actions = q.size()[1];
        let greedy = q.argmax(-1, false).one_hot(actions).to_kind(Kind::Float);
        let probs = greedy * (1.0 - epsilon) + epsilon / actions as f64;
        ActionDist::Categorical { log_probs: probs.log() }
    }

    /// As [`ActionDist::epsilon_greedy`] among the actions `allowed [B, A]` (1 or 0) only: the
    /// best allowed action, or with probability `epsilon` one of them uniformly (RODE's roles).
    pub fn epsilon_greedy_within(q: &Tensor, allowed: &Tensor, epsilon: f64) -> ActionDist {
        let actions = q.size()[1];
        let masked = only_allowed(q, allowed);
        let greedy = masked.argmax(-1, false).one_hot(actions).to_kind(Kind::Float);
        let uniform = allowed / allowed.sum_dim_intlist(-1i64, true, Kind::Float);
        let probs = greedy * (1.0 - epsilon) + uniform * epsilon;
        ActionDist::Categorical { log_probs: probs.log() }
    }

    /// One sample per row: `[B]` indices (Int64) or `[B, A]` reals.
    pub fn sample(&self) -> Tensor {
        self.sample_from(&self.noise(&[]))
    }

    /// The noise [`sample_from`](Self::sample_from) turns into one sample per row, for `lead`
    /// leading dimensions before the rows (e.g. `[T]` for a whole rollout drawn at once):
    /// uniform `[.., B]` (categorical) or standard normal `[.., B, A]` (Gaussian).
    pub fn noise(&self, lead: &[i64]) -> Tensor {
        match self {
            ActionDist::Categorical { log_probs } => action_noise(None, lead, log_probs.size()[0], log_probs.device()),
            ActionDist::Gaussian { mean, .. }
            | ActionDist::Deterministic { action: mean, .. }
            | ActionDist::Squashed { mean, .. } => {
                let (rows, dim) = (mean.size()[0], mean.size()[1]);
                action_noise(Some(dim), lead, rows, mean.device())
            }
        }
    }

    /// The sample that `noise` (see [`noise`](Self::noise)) selects: the inverse CDF at a uniform
    /// number, or the mean plus the scaled normal. Drawing the noise first and the sample from it
    /// makes a row's action depend only on its own noise, not on which rows are sampled together.
    pub fn sample_from(&self, noise: &Tensor) -> Tensor {
        match self {
            ActionDist::Categorical { log_probs } => {
                let below = log_probs.exp().cumsum(-1, Kind::Float).lt_tensor(&noise.unsqueeze(-1));
                let last = log_probs.size()[1] - 1;
                below.sum_dim_intlist(-1i64, false, Kind::Int64).clamp_max(last)
            }
            ActionDist::Gaussian { mean, log_std } => mean + noise * log_std.exp(),
            ActionDist::Deterministic { action, noise_std, low, high } => {
                (action + noise * *noise_std).clamp(*low, *high)
            }
            ActionDist::Squashed { mean, log_std, low, high } => squash(&(mean + noise * log_std.exp()), *low, *high),
        }
    }

    /// The most likely action of each row.
    pub fn mode(&self) -> Tensor {
        match self {
            ActionDist::Categorical { log_probs } => log_probs.argmax(-1, false),
            ActionDist::Gaussian { mean, .. } => mean.shallow_clone(),
            ActionDist::Deterministic { action, .. } => action.shallow_clone(),
            ActionDist::Squashed { mean, low, high, .. } => squash(mean, *low, *high),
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
            ActionDist::Deterministic { action, .. } | ActionDist::Squashed { mean: action, .. } => {
                action.zeros_like().sum_dim_intlist(-1i64, false, Kind::Float)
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
            ActionDist::Deterministic { action, .. } | ActionDist::Squashed { mean: action, .. } => {
                action.zeros_like().sum_dim_intlist(-1i64, false, Kind::Float)
            }
        }
    }

    /// `[B]` KL divergence `KL(self || other)` row by row, between distributions of one kind (a
    /// Gaussian pair shares its log-std: the policy's is state-independent); `None` for kinds
    /// without a density that anything reads (deterministic actors) or a pair of two kinds.
    pub fn kl(&self, other: &ActionDist) -> Option<Tensor> {
        match (self, other) {
            (ActionDist::Categorical { log_probs: p }, ActionDist::Categorical { log_probs: q }) => {
                Some((p.exp() * (p - q)).sum_dim_intlist(-1i64, false, Kind::Float))
            }
            (ActionDist::Gaussian { mean: m1, log_std: s1 }, ActionDist::Gaussian { mean: m2, log_std: s2 }) => {
                // Per dimension: log(s2 / s1) + (s1^2 + (m1 - m2)^2) / (2 s2^2) - 1/2.
                let (v1, v2) = ((s1 * 2.0).exp(), (s2 * 2.0).exp());
                let per = (s2 - s1) + ((m1 - m2).square() + &v1) / (&v2 * 2.0) - 0.5;
                Some(per.sum_dim_intlist(-1i64, false, Kind::Float))
            }
            _ => None,
        }
    }
}

/// A value for actions (or roles) that may not be chosen: far below any real value, finite so
/// that no arithmetic turns it into NaN.
pub const EXCLUDED: f64 = -1e9;

/// `values [.., K]` where `allowed [.., K]` (1 or 0, broadcast) is 1, [`EXCLUDED`] added where it
/// is 0, so that a maximum over them is one among the allowed.
pub fn only_allowed(values: &Tensor, allowed: &Tensor) -> Tensor {
    values + (1.0 - allowed) * EXCLUDED
}

/// The noise of [`ActionDist::sample_from`] for `rows` rows behind the `lead` dimensions:
/// uniform for categorical actions (`dim` none), standard normal `[.., rows, dim]` for Gaussian.
pub fn action_noise(dim: Option<i64>, lead: &[i64], rows: i64, device: tch::Device) -> Tensor {
    let options = (Kind::Float, device);
    match dim {
        None => Tensor::rand([lead, &[rows]].concat(), options),
        Some(dim) => Tensor::randn([lead, &[rows, dim]].concat(), options),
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
    fn epsilon_greedy_takes_the_greedy_action_or_a_uniform_one() {
        let q = Tensor::from_slice(&[0.1f32, 2.0, -1.0, 0.5, 3.0, 0.0, 1.0, 1.5]).view([2, 4]);
        let dist = ActionDist::epsilon_greedy(&q, 0.2);
        let ActionDist::Categorical { log_probs } = &dist else { unreachable!() };
        let want = Tensor::from_slice(&[0.05f32, 0.85, 0.05, 0.05, 0.85, 0.05, 0.05, 0.05]).view([2, 4]);
        assert!(log_probs.exp().allclose(&want, 1e-6, 1e-6, false), "{}", log_probs.exp());
        assert_eq!(Vec::<i64>::try_from(dist.mode()).unwrap(), vec![1, 0]);
        // Without exploration every sample is the greedy action.
        let greedy = ActionDist::epsilon_greedy(&q, 0.0);
        for _ in 0..20 {
            assert_eq!(Vec::<i64>::try_from(greedy.sample()).unwrap(), vec![1, 0]);
        }
        // With epsilon = 1 every action is as likely.
        let ActionDist::Categorical { log_probs } = ActionDist::epsilon_greedy(&q, 1.0) else { unreachable!() };
        assert!(log_probs.exp().allclose(&Tensor::full([2, 4], 0.25, (Kind::Float, Device::Cpu)), 1e-6, 1e-6, false));
    }

    #[test]
    fn epsilon_greedy_within_chooses_only_among_the_allowed_actions() {
        // The best action (1) is not allowed in the first row: the best allowed (2) is greedy,
        // and exploration spreads over the three allowed only.
        let q = Tensor::from_slice(&[1.0f32, 5.0, 3.0, 2.0, 1.0, 5.0, 3.0, 2.0]).view([2, 4]);
        let allowed = Tensor::from_slice(&[1.0f32, 0.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]).view([2, 4]);
        let dist = ActionDist::epsilon_greedy_within(&q, &allowed, 0.3);
        let ActionDist::Categorical { log_probs } = &dist else { unreachable!() };
        let want = Tensor::from_slice(&[0.1f32, 0.0, 0.8, 0.1, 0.075, 0.775, 0.075, 0.075]).view([2, 4]);
        assert!(log_probs.exp().allclose(&want, 1e-6, 1e-6, false), "{}", log_probs.exp());
        assert_eq!(Vec::<i64>::try_from(dist.mode()).unwrap(), vec![2, 1]);
        let masked = only_allowed(&q, &allowed);
        assert!(masked.double_value(&[0, 1]) < EXCLUDED / 2.0, "{masked}");
        assert_eq!(masked.double_value(&[0, 2]), 3.0);
    }

    #[test]
    fn the_mixture_is_a_distribution_with_the_right_log_probability() {
        let (a, b) = (logits(&[1.0, 0.0, -1.0, 2.0]), logits(&[0.0, 3.0, 0.5, -2.0]));
        let dist = ActionDist::combine(Some(&a), Some(&b), None, Combine::Mixture, 1.0).unwrap();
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
            ActionDist::combine(Some(&a), Some(&b), None, Combine::Product, 1.0).unwrap()
        else {
            panic!()
        };
        assert!(log_probs.allclose(&(&a + &b).log_softmax(-1, Kind::Float), 1e-6, 1e-6, false));
        let ActionDist::Categorical { log_probs } =
            ActionDist::combine(None, Some(&b), None, Combine::Mixture, 1.0).unwrap()
        else {
            panic!()
        };
        assert!(log_probs.allclose(&b.log_softmax(-1, Kind::Float), 1e-6, 1e-6, false));
    }

    #[test]
    fn gaussian_means_add_and_log_probability_is_right() {
        let (a, b) = (logits(&[0.5, -1.0]), logits(&[0.25, 0.5]));
        let log_std = Tensor::from_slice(&[0.0f32, (2.0f32).ln()]);
        let dist = ActionDist::combine(Some(&a), Some(&b), Some(&log_std), Combine::Mixture, 1.0).unwrap();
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
        let gaussian =
            ActionDist::Gaussian { mean: logits(&[1.0, -2.0]).repeat([20000, 1]), log_std: logits(&[0.0, 0.5]) };
        let x = gaussian.sample();
        let (mean, std) = (x.mean_dim(0, false, Kind::Float), x.std_dim(0, true, false));
        assert!(mean.allclose(&Tensor::from_slice(&[1.0f32, -2.0]), 0.0, 0.05, false), "{mean}");
        assert!(std.allclose(&Tensor::from_slice(&[1.0f32, 0.5f32.exp()]), 0.0, 0.05, false), "{std}");
    }

    #[test]
    fn a_deterministic_actors_noisy_actions_stay_in_bounds_and_its_mode_is_the_action() {
        let action = Tensor::from_slice(&[0.9f32, -0.2, -0.95, 0.0]).view([2, 2]);
        let dist = ActionDist::Deterministic { action: action.shallow_clone(), noise_std: 0.5, low: -1.0, high: 1.0 };
        let z = Tensor::from_slice(&[1.0f32, 1.0, -1.0, 3.0]).view([2, 2]);
        let want = Tensor::from_slice(&[1.0f32, 0.3, -1.0, 1.0]).view([2, 2]);
        assert!(dist.sample_from(&z).allclose(&want, 1e-6, 1e-6, false), "{}", dist.sample_from(&z));
        tch::manual_seed(0);
        let many = ActionDist::Deterministic { action: action.repeat([500, 1]), noise_std: 2.0, low: -1.0, high: 1.0 };
        let x = many.sample();
        assert!(x.abs().max().double_value(&[]) <= 1.0 && x.abs().max().double_value(&[]) > 0.99);
        assert!(dist.mode().equal(&action));
        let quiet = ActionDist::Deterministic { action: action.shallow_clone(), noise_std: 0.0, low: -1.0, high: 1.0 };
        assert!(quiet.sample().equal(&action), "without noise the actor's own action");
        assert_eq!(dist.log_prob(&action).size(), vec![2]);
        assert_eq!(dist.entropy().size(), vec![2]);
    }

    #[test]
    fn a_sample_is_the_inverse_cdf_at_its_own_noise() {
        let dist =
            ActionDist::Categorical { log_probs: logits(&[0.7f32.ln(), 0.2f32.ln(), 0.1f32.ln()]).repeat([5, 1]) };
        let u = Tensor::from_slice(&[0.0f32, 0.69, 0.71, 0.95, 1.0]);
        assert_eq!(Vec::<i64>::try_from(dist.sample_from(&u)).unwrap(), vec![0, 0, 1, 2, 2]);
        // Rows sampled alone take the same actions as sampled together.
        let alone =
            ActionDist::Categorical { log_probs: logits(&[0.7f32.ln(), 0.2f32.ln(), 0.1f32.ln()]).repeat([2, 1]) };
        let two = Tensor::from_slice(&[0.71f32, 0.95]);
        assert_eq!(Vec::<i64>::try_from(alone.sample_from(&two)).unwrap(), vec![1, 2]);
        assert_eq!(dist.noise(&[4]).size(), vec![4, 5]);
        let gaussian = ActionDist::Gaussian { mean: logits(&[1.0, -2.0]), log_std: logits(&[0.0, 2f32.ln()]) };
        let z = logits(&[0.5, -1.0]);
        assert!(gaussian.sample_from(&z).allclose(&logits(&[1.5, -4.0]), 1e-6, 1e-6, false));
        assert_eq!(gaussian.noise(&[3]).size(), vec![3, 1, 2]);
    }

    #[test]
    fn kl_matches_its_closed_forms() {
        let p = ActionDist::Categorical { log_probs: logits(&[0.5f32.ln(), 0.5f32.ln()]) };
        let q = ActionDist::Categorical { log_probs: logits(&[0.25f32.ln(), 0.75f32.ln()]) };
        let want = 0.5 * (0.5f64 / 0.25).ln() + 0.5 * (0.5f64 / 0.75).ln();
        assert!((p.kl(&q).unwrap().double_value(&[0]) - want).abs() < 1e-6);
        assert!(p.kl(&p).unwrap().double_value(&[0]).abs() < 1e-7);
        let log_std = Tensor::from_slice(&[0.5f32.ln(), 0.0]);
        let g = |m: &[f32]| ActionDist::Gaussian { mean: logits(m), log_std: log_std.shallow_clone() };
        // Same spread: sum of (m1 - m2)^2 / (2 s^2) = 1 / (2 * 0.25) + 4 / 2.
        let kl = g(&[0.0, 0.0]).kl(&g(&[1.0, 2.0])).unwrap().double_value(&[0]);
        assert!((kl - 4.0).abs() < 1e-5, "{kl}");
        let det = ActionDist::Deterministic { action: logits(&[0.0]), noise_std: 0.1, low: -1.0, high: 1.0 };
        assert!(det.kl(&det).is_none() && p.kl(&g(&[0.0, 0.0])).is_none());
    }
}
