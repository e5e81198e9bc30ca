//! k-means on the rows of a tensor: k-means++ seeding (Arthur and Vassilvitskii 2007), then
//! Lloyd iterations; on a sphere, the centres are projected back onto it after every step
//! (spherical k-means). What starts a VQ codebook on data; it draws from libtorch's generator,
//! so a seeded run starts the same way every time.

use tch::{Kind, Tensor};

/// Squared Euclidean distances `[B, K]` between the rows of `x [B, D]` and of `centres [K, D]`.
pub fn squared_distances(x: &Tensor, centres: &Tensor) -> Tensor {
    (x.square().sum_dim_intlist(1i64, true, Kind::Float) - x.matmul(&centres.tr()) * 2.0
        + centres.square().sum_dim_intlist(1i64, false, Kind::Float).unsqueeze(0))
    .clamp_min(0.0)
}

fn onto_sphere(x: &Tensor, radius: Option<f64>) -> Tensor {
    match radius {
        Some(r) => x * (r / x.norm_scalaropt_dim(2.0, [-1], true).clamp_min(1e-8)),
        None => x.shallow_clone(),
    }
}

/// `k` centres `[k, D]` of the rows of `x [B, D]` after `iterations` Lloyd steps; on the sphere
/// of `radius` when one is given. A centre that loses all its rows stays where it was. With
/// fewer distinct rows than `k`, some centres coincide.
pub fn kmeans(x: &Tensor, k: i64, iterations: usize, radius: Option<f64>) -> Tensor {
    tch::no_grad(|| {
        let x = x.detach().to_kind(Kind::Float);
        let b = x.size()[0];
        let mut centres = Vec::with_capacity(k as usize);
        let first = Tensor::randint(b, [1], (Kind::Int64, x.device()));
        centres.push(x.index_select(0, &first));
        for _ in 1..k {
            let chosen = Tensor::cat(&centres, 0);
            let d = squared_distances(&x, &chosen).amin([1], false);
            // A new centre with probability proportional to its squared distance from the
            // nearest one chosen; uniform when every row is already a centre.
            let weights = if d.sum(Kind::Float).double_value(&[]) > 0.0 { d } else { Tensor::ones_like(&d) };
            centres.push(x.index_select(0, &weights.multinomial(1, false)));
        }
        let mut centres = onto_sphere(&Tensor::cat(&centres, 0), radius);
        for _ in 0..iterations {
            let assigned = squared_distances(&x, &centres).argmin(1, false);
            let one_hot = assigned.one_hot(k).to_kind(Kind::Float);
            let counts = one_hot.sum_dim_intlist(0i64, false, Kind::Float).unsqueeze(1);
            let means = one_hot.tr().matmul(&x) / counts.clamp_min(1.0);
            let moved = onto_sphere(&means, radius);
            centres = moved.where_self(&counts.gt(0.0), &centres);
        }
        centres
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    #[test]
    fn it_finds_well_separated_clusters() {
        tch::manual_seed(3);
        let places = Tensor::from_slice(&[5.0f32, 0.0, -5.0, 0.0, 0.0, 5.0]).view([3, 2]);
        let labels = Tensor::randint(3, [300], (Kind::Int64, Device::Cpu));
        let x = places.index_select(0, &labels) + Tensor::randn([300, 2], (Kind::Float, Device::Cpu)) * 0.3;
        let centres = kmeans(&x, 3, 10, None);
        // Every true place has a centre within 0.2 of it.
        let nearest = squared_distances(&places, &centres).amin([1], false).sqrt();
        assert!(nearest.max().double_value(&[]) < 0.2, "{nearest:?}");
    }

    #[test]
    fn on_a_sphere_the_centres_lie_on_it() {
        tch::manual_seed(4);
        let x = Tensor::randn([200, 4], (Kind::Float, Device::Cpu));
        let centres = kmeans(&onto_sphere(&x, Some(0.5)), 4, 5, Some(0.5));
        let norms = centres.norm_scalaropt_dim(2.0, [-1], false);
        assert!((norms - 0.5).abs().max().double_value(&[]) < 1e-5);
    }

    #[test]
    fn fewer_distinct_rows_than_centres_is_no_error() {
        let x = Tensor::ones([10, 3], (Kind::Float, Device::Cpu));
        let centres = kmeans(&x, 4, 3, None);
        assert_eq!(centres.size(), vec![4, 3]);
        assert!(centres.isfinite().all().int64_value(&[]) == 1);
    }
}
