//! Principal components of a small point cloud (D of a few dozen), by power iteration on the
//! covariance with deflation: enough for a 2-D picture, no dependency.

/// Projects `rows` (each of the same length) on their first two principal components; also
/// projects `extra` (e.g. codebook entries) with the same centring and axes.
pub fn project_2d(rows: &[Vec<f64>], extra: &[Vec<f64>]) -> (Vec<[f64; 2]>, Vec<[f64; 2]>) {
    let dim = rows.first().map_or(0, Vec::len);
    let n = rows.len().max(1) as f64;
    let mean: Vec<f64> = (0..dim).map(|d| rows.iter().map(|r| r[d]).sum::<f64>() / n).collect();
    let mut cov = vec![vec![0.0; dim]; dim];
    for r in rows {
        for i in 0..dim {
            for j in 0..dim {
                cov[i][j] += (r[i] - mean[i]) * (r[j] - mean[j]) / n;
            }
        }
    }
    let first = leading_eigenvector(&cov);
    let lambda = rayleigh(&cov, &first);
    for i in 0..dim {
        for j in 0..dim {
            cov[i][j] -= lambda * first[i] * first[j];
        }
    }
    let second = leading_eigenvector(&cov);
    let project = |r: &Vec<f64>| {
        let c: Vec<f64> = r.iter().zip(&mean).map(|(x, m)| x - m).collect();
        [dot(&c, &first), dot(&c, &second)]
    };
    (rows.iter().map(project).collect(), extra.iter().map(project).collect())
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

fn rayleigh(m: &[Vec<f64>], v: &[f64]) -> f64 {
    let mv: Vec<f64> = m.iter().map(|row| dot(row, v)).collect();
    dot(v, &mv)
}

fn leading_eigenvector(m: &[Vec<f64>]) -> Vec<f64> {
    let dim = m.len();
    // A fixed, generic start: deterministic pictures.
    let mut v: Vec<f64> = (0..dim).map(|i| 1.0 + 0.1 * i as f64).collect();
    for _ in 0..500 {
        let mut next: Vec<f64> = m.iter().map(|row| dot(row, &v)).collect();
        let norm = dot(&next, &next).sqrt();
        if norm < 1e-12 {
            return vec![0.0; dim];
        }
        next.iter_mut().for_each(|x| *x /= norm);
        let change: f64 = next.iter().zip(&v).map(|(a, b)| (a - b).abs()).sum();
        v = next;
        if change < 1e-12 {
            break;
        }
    }
    v
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_the_axes_of_a_stretched_cloud() {
        // Points spread 10x more along (1, 1, 0)/sqrt2 than along (0, 0, 1), none along the rest.
        let s = std::f64::consts::FRAC_1_SQRT_2;
        let rows: Vec<Vec<f64>> = (-5..=5)
            .flat_map(|a| (-1..=1).map(move |b| vec![10.0 * a as f64 * s + 3.0, 10.0 * a as f64 * s - 2.0, b as f64]))
            .collect();
        let (projected, extra) = project_2d(&rows, &[vec![3.0, -2.0, 1.0]]);
        // The first coordinate is the long axis (up to sign), the second the short one.
        let first: Vec<f64> = projected.iter().map(|p| p[0].abs()).collect();
        assert!((first.iter().cloned().fold(0.0, f64::max) - 50.0).abs() < 1e-6);
        let second: f64 = projected.iter().map(|p| p[1].abs()).fold(0.0, f64::max);
        assert!((second - 1.0).abs() < 1e-6);
        // The centre plus one unit along the short axis lands at (0, +-1).
        assert!(extra[0][0].abs() < 1e-6 && (extra[0][1].abs() - 1.0).abs() < 1e-6);
    }
}
