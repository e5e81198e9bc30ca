//! The t-SNE map of group embeddings (the paper's figure), through the `bhtsne` crate's
//! Barnes-Hut t-SNE. It starts from the PCA projection, scaled small as t-SNE's own
//! initialisations are, so that a run's picture has the same layout every time it is drawn
//! (not the same bytes: the crate's neighbour tree picks its vantage points from the system's
//! entropy, and its parallel sums take their order from the threads, so the last digits of the
//! coordinates differ between draws).

use super::pca;

/// At most this many points are mapped (an even subsample beyond): t-SNE's cost grows faster
/// than the picture gains.
pub const MAX_POINTS: usize = 3000;

/// 2-D t-SNE coordinates of `rows` followed by `extra` (the codebook entries, mapped with the
/// data, as t-SNE cannot place points it was not fitted on). Perplexity 30 (or less for a few
/// points), 1000 epochs.
pub fn project_2d(rows: &[Vec<f64>], extra: &[Vec<f64>]) -> (Vec<[f64; 2]>, Vec<[f64; 2]>) {
    let all: Vec<Vec<f64>> = rows.iter().chain(extra).cloned().collect();
    if all.len() < 4 {
        return pca::project_2d(rows, extra);
    }
    let (start_rows, start_extra) = pca::project_2d(rows, extra);
    let start: Vec<[f64; 2]> = start_rows.into_iter().chain(start_extra).collect();
    // The first coordinate's spread scaled to 1e-4 (the scale of a random t-SNE start).
    let spread = start.iter().map(|p| p[0] * p[0]).sum::<f64>().sqrt() / (start.len() as f64).sqrt();
    let scale = if spread > 0.0 { 1e-4 / spread } else { 1.0 };
    let initial: Vec<f64> = start.iter().flat_map(|p| [p[0] * scale, p[1] * scale]).collect();
    let samples: Vec<&[f64]> = all.iter().map(Vec::as_slice).collect();
    let perplexity = 30.0f64.min((all.len() as f64 - 1.0) / 3.0);
    let mut tsne: bhtsne::tSNE<f64, &[f64]> = bhtsne::tSNE::new(&samples);
    tsne.perplexity(perplexity)
        .epochs(1000)
        .initial_embedding(initial)
        .barnes_hut(0.5, |a, b| a.iter().zip(b.iter()).map(|(x, y)| (x - y).powi(2)).sum::<f64>().sqrt());
    let y = tsne.embedding();
    let points: Vec<[f64; 2]> = y.chunks_exact(2).map(|p| [p[0], p[1]]).collect();
    let (data, entries) = points.split_at(rows.len());
    (data.to_vec(), entries.to_vec())
}

/// Every `len / max`-th index of `0..len` (all of them when `len <= max`).
pub fn even_subsample(len: usize, max: usize) -> Vec<usize> {
    if len <= max {
        return (0..len).collect();
    }
    (0..max).map(|k| k * len / max).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn separated_clusters_stay_separated() {
        // Three tight clusters in 8-D, 40 points each.
        let rows: Vec<Vec<f64>> = (0..120)
            .map(|i| {
                let c = (i % 3) as f64 * 10.0;
                (0..8).map(|d| c + ((i * 7 + d * 13) % 11) as f64 * 0.01).collect()
            })
            .collect();
        let (points, extra) = project_2d(&rows, &[rows[0].clone()]);
        assert_eq!((points.len(), extra.len()), (120, 1));
        let centre = |c: usize| {
            let members: Vec<&[f64; 2]> = points.iter().skip(c).step_by(3).collect();
            let n = members.len() as f64;
            [members.iter().map(|p| p[0]).sum::<f64>() / n, members.iter().map(|p| p[1]).sum::<f64>() / n]
        };
        let spread = |c: usize| {
            let m = centre(c);
            points
                .iter()
                .skip(c)
                .step_by(3)
                .map(|p| ((p[0] - m[0]).powi(2) + (p[1] - m[1]).powi(2)).sqrt())
                .fold(0.0, f64::max)
        };
        let gap =
            |a: usize, b: usize| ((centre(a)[0] - centre(b)[0]).powi(2) + (centre(a)[1] - centre(b)[1]).powi(2)).sqrt();
        for (a, b) in [(0, 1), (1, 2), (0, 2)] {
            assert!(gap(a, b) > spread(a) + spread(b), "clusters {a} and {b} overlap");
        }
        assert_eq!(even_subsample(10, 4), vec![0, 2, 5, 7]);
        assert_eq!(even_subsample(3, 4), vec![0, 1, 2]);
    }
}
