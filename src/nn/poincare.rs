//! The Poincaré-ball regulariser of the group codebook (the paper's `L_P`).
//!
//! Entries live in R^D; for the distance they are mapped into the open unit ball by
//! `x -> (1 - eps) * tanh(|x|) * x / |x|`, which is smooth, keeps directions, and never reaches
//! the boundary where the distance blows up.

use clap::ValueEnum;
use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor};

/// Which form of the Poincaré regulariser (see [`regulariser`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum PoincareForm {
    /// The paper's `log sigma(D_pos) + log sigma(-D_neg)`.
    Literal,
    /// `softplus(D_pos) + softplus(-D_neg)`: the same directions, a bounded push.
    Softplus,
}

/// Margin from the ball's boundary.
pub const BALL_EPS: f64 = 1e-3;

/// Maps points (rows, last dimension the coordinates) into the open unit ball.
pub fn to_ball(x: &Tensor) -> Tensor {
    let norm = x.norm_scalaropt_dim(2.0, [-1], true).clamp_min(1e-9);
    x * (norm.tanh() * (1.0 - BALL_EPS)) / norm
}

/// Poincaré distance between points of the unit ball, broadcasting over leading dimensions:
/// `arcosh(1 + 2 |x - y|^2 / ((1 - |x|^2)(1 - |y|^2)))`.
pub fn distance(x: &Tensor, y: &Tensor) -> Tensor {
    let sq = |t: &Tensor| t.square().sum_dim_intlist(-1i64, false, Kind::Float);
    let num = sq(&(x - y));
    let den = (1.0f64 - sq(x)) * (1.0f64 - sq(y));
    // arcosh(z) = ln(z + sqrt(z^2 - 1)); the clamp keeps the gradient finite at z = 1.
    let z = (num * 2.0 / den.clamp_min(1e-9) + 1.0).clamp_min(1.0 + 1e-7);
    (&z + (z.square() - 1.0).sqrt()).log()
}

/// `L_P` for the current codebook `[K, D]` against snapshots `[L, K, D]` of past codebooks, both
/// mapped into the ball by [`to_ball`] (the paper's raw space).
///
/// For anchor `e^j`: `D_pos` is the smallest distance to the snapshots of entry j, `D_neg` the
/// smallest distance to the snapshots of the other entries. Minimised, both forms pull positives
/// in and push negatives out (each term's gradient has the same sign in both):
/// - `Literal`, the paper's `sum_j log sigma(D_pos) + log sigma(-D_neg)`. Its pull fades as `D_pos`
///   grows while its push never does, so on its own it can drive every entry to the ball's edge.
/// - `Softplus`, `sum_j softplus(D_pos) + softplus(-D_neg)` (= `-log sigma(-D_pos) - log sigma(D_neg)`,
///   the usual contrastive form): the pull never fades and the push stops once negatives are far.
///
/// With K = 1 there are no negatives and only the positive term remains.
pub fn regulariser(codebook: &Tensor, snapshots: &Tensor, form: PoincareForm) -> Tensor {
    regulariser_in_ball(&to_ball(codebook), &to_ball(snapshots), form, None)
}

/// [`regulariser`] for entries `[K, D]` and snapshots `[L, K, D]` already inside the ball. With
/// `in_use` (`[K]` booleans), the push acts among the entries in use alone: an unused entry is
/// neither pushed nor a negative for the others (the pull still holds every entry).
pub fn regulariser_in_ball(
    entries: &Tensor,
    snapshots: &Tensor,
    form: PoincareForm,
    in_use: Option<&Tensor>,
) -> Tensor {
    let (d_pos, d_neg) = distances_in_ball(entries, snapshots, in_use);
    let (pull, push) = match form {
        PoincareForm::Literal => (d_pos.log_sigmoid(), d_neg.map(|d| (-d).log_sigmoid())),
        PoincareForm::Softplus => (d_pos.softplus(), d_neg.map(|d| (-d).softplus())),
    };
    let mut loss = pull.sum(Kind::Float);
    if let Some(push) = push {
        let push = match in_use {
            // An anchor not in use, or one with no negative in use (its distance is infinite),
            // adds nothing.
            Some(used) => push.where_self(&used.logical_and(&push.isfinite()), &Tensor::zeros_like(&push)),
            None => push,
        };
        loss += push.sum(Kind::Float);
    }
    loss
}

/// `(D_pos [K], D_neg [K])` of every anchor of a raw codebook; `D_neg` is `None` when K = 1.
pub fn nearest_distances(codebook: &Tensor, snapshots: &Tensor) -> (Tensor, Option<Tensor>) {
    distances_in_ball(&to_ball(codebook), &to_ball(snapshots), None)
}

/// [`nearest_distances`] of points already in the ball; with `in_use`, the negatives are only
/// the snapshots of entries in use.
fn distances_in_ball(entries: &Tensor, snapshots: &Tensor, in_use: Option<&Tensor>) -> (Tensor, Option<Tensor>) {
    let (k, _d) = entries.size2().expect("codebook is [K, D]");
    let anchors = entries.view([1, k, 1, -1]);
    let past = snapshots.unsqueeze(1); // [L, 1, K, D]
    let dist = distance(&anchors, &past); // [L, K (anchor), K (entry)]
    let same = Tensor::eye(k, (Kind::Bool, entries.device()));
    let inf = Tensor::from(f32::INFINITY).to_device(entries.device());
    let d_pos = dist.where_self(&same, &inf).amin([0, 2], false);
    let negatives = match in_use {
        Some(used) => same.logical_not().logical_and(&used.view([1, k])),
        None => same.logical_not(),
    };
    let d_neg = (k > 1).then(|| dist.where_self(&negatives, &inf).amin([0, 2], false));
    (d_pos, d_neg)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(v: &[f32]) -> Tensor {
        Tensor::from_slice(v)
    }

    #[test]
    fn distance_matches_its_closed_form() {
        // From the origin: d(0, x) = 2 artanh(|x|).
        let d = distance(&t(&[0.0, 0.0]), &t(&[0.6, 0.0])).double_value(&[]);
        assert!((d - 2.0 * 0.6f64.atanh()).abs() < 1e-5, "{d}");
        // Two general points, against the formula evaluated by hand in f64.
        let (x, y) = ([0.1f64, 0.2], [-0.3f64, 0.4]);
        let num = (x[0] - y[0]).powi(2) + (x[1] - y[1]).powi(2);
        let den = (1.0 - x[0] * x[0] - x[1] * x[1]) * (1.0 - y[0] * y[0] - y[1] * y[1]);
        let want = (1.0 + 2.0 * num / den).acosh();
        let got = distance(&t(&[0.1, 0.2]), &t(&[-0.3, 0.4])).double_value(&[]);
        assert!((got - want).abs() < 1e-5, "{got} vs {want}");
        // Symmetric, zero on the diagonal (up to the clamp), growing toward the boundary.
        let back = distance(&t(&[-0.3, 0.4]), &t(&[0.1, 0.2])).double_value(&[]);
        assert!((got - back).abs() < 1e-6);
        assert!(distance(&t(&[0.5, 0.5]), &t(&[0.5, 0.5])).double_value(&[]) < 1e-3);
        let near = distance(&t(&[0.0, 0.0]), &t(&[0.9, 0.0])).double_value(&[]);
        let far = distance(&t(&[0.0, 0.0]), &t(&[0.99, 0.0])).double_value(&[]);
        assert!(far > near + 1.0);
    }

    #[test]
    fn the_ball_map_stays_inside_and_keeps_directions() {
        let x = t(&[3.0, 4.0, 0.0, 0.0, 100.0, 0.0]).view([3, 2]);
        let b = to_ball(&x);
        let norms = Vec::<f32>::try_from(b.norm_scalaropt_dim(2.0, [-1], false)).unwrap();
        assert!((norms[0] as f64 - 0.999 * 5f64.tanh()).abs() < 1e-5);
        assert!(norms[1].abs() < 1e-6, "the origin stays put");
        assert!(norms[2] < 1.0);
        let v = Vec::<f32>::try_from(b.get(0)).unwrap();
        assert!((v[0] / v[1] - 0.75).abs() < 1e-5);
    }

    /// Runs `steps` of gradient descent on `L_P` alone; returns (D_pos, D_neg, loss) before and after.
    fn descend(form: PoincareForm, steps: usize, lr: f64) -> ((f64, f64, f64), (f64, f64, f64)) {
        tch::manual_seed(0);
        // Three entries whose past snapshots jitter around distinct places; the current codebook
        // has drifted: each entry sits between its own past and the others'.
        let places = Tensor::from_slice(&[0.6f32, 0.0, -0.3, 0.5, -0.3, -0.5]).view([3, 2]);
        let snapshots = (&places + Tensor::randn([4, 3, 2], (Kind::Float, tch::Device::Cpu)) * 0.05).detach();
        let drift = Tensor::from_slice(&[-0.5f32, 0.3, 0.4, -0.2, 0.2, 0.5]).view([3, 2]);
        let mut codebook = (&places + drift).set_requires_grad(true);
        let measure = |cb: &Tensor| {
            tch::no_grad(|| {
                let (pos, neg) = nearest_distances(cb, &snapshots);
                (pos.mean(Kind::Float).double_value(&[]), neg.unwrap().mean(Kind::Float).double_value(&[]))
            })
        };
        let (pos0, neg0) = measure(&codebook);
        let loss0 = regulariser(&codebook, &snapshots, form).double_value(&[]);
        for _ in 0..steps {
            let loss = regulariser(&codebook, &snapshots, form);
            let grad = Tensor::run_backward(&[loss], &[&codebook], false, false).pop().unwrap();
            tch::no_grad(|| {
                let _ = codebook.f_sub_(&(grad * lr)).unwrap();
            });
        }
        let (pos1, neg1) = measure(&codebook);
        let loss1 = regulariser(&codebook, &snapshots, form).double_value(&[]);
        ((pos0, neg0, loss0), (pos1, neg1, loss1))
    }

    #[test]
    fn the_regulariser_pulls_positives_together_and_pushes_negatives_apart() {
        for (form, steps) in [(PoincareForm::Softplus, 5), (PoincareForm::Softplus, 300), (PoincareForm::Literal, 5)] {
            let ((pos0, neg0, loss0), (pos1, neg1, loss1)) = descend(form, steps, 0.02);
            assert!(loss1 < loss0, "{form:?} x{steps}: loss {loss0} -> {loss1}");
            assert!(pos1 < pos0, "{form:?} x{steps}: positives {pos0} -> {pos1}");
            assert!(neg1 > neg0, "{form:?} x{steps}: negatives {neg0} -> {neg1}");
        }
    }

    /// Why the literal form is not the default: run longer, its unfading push drives every entry
    /// toward the ball's edge and the positives end up far apart.
    #[test]
    fn the_literal_form_loses_the_positives_in_the_long_run() {
        let ((pos0, _, loss0), (pos1, neg1, loss1)) = descend(PoincareForm::Literal, 300, 0.02);
        assert!(loss1 < loss0 && neg1 > 2.0, "loss {loss0} -> {loss1}, negatives -> {neg1}");
        assert!(pos1 > 2.0 * pos0, "positives {pos0} -> {pos1}");
    }

    #[test]
    fn with_in_use_only_the_entries_in_use_push_each_other() {
        // Entry 2 sits on entry 0; only entries 0 and 1 are in use.
        let entries = t(&[0.3, 0.0, -0.3, 0.0, 0.3, 0.0]).view([3, 2]).set_requires_grad(true);
        let snapshots = entries.detach().unsqueeze(0);
        let used = Tensor::from_slice(&[true, true, false]);
        let loss = regulariser_in_ball(&entries, &snapshots, PoincareForm::Softplus, Some(&used));
        let grad = Tensor::run_backward(&[loss], &[&entries], false, false).pop().unwrap();
        let g = Vec::<f32>::try_from(grad.flatten(0, -1)).unwrap();
        // Entries 0 and 1 are pushed apart along x (0 to +x, 1 to -x: gradient signs opposite).
        assert!(g[0] < 0.0 && g[2] > 0.0, "{g:?}");
        // The unused entry is no negative of entry 0 (else entry 0 would be pushed hard from
        // it, in place), and is itself not pushed: only its pull (zero at its snapshot) acts.
        assert!(g[4].abs() < 1e-6 && g[5].abs() < 1e-6, "{g:?}");
        let all = regulariser_in_ball(&entries.detach(), &snapshots, PoincareForm::Softplus, None).double_value(&[]);
        let some = regulariser_in_ball(&entries.detach(), &snapshots, PoincareForm::Softplus, Some(&used));
        assert!(some.double_value(&[]) < all, "the coincident unused entry adds push terms only without in_use");
    }
}
