//! What the groups are, measured per update from the rollout and the codebook (the columns of
//! `train.csv`).

use tch::{Kind, Tensor};

use super::vq::Vqgc;

/// The groups of one update (VQ variants).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct UpdateGroups {
    /// Each entry's share of the rollout's agent-steps.
    pub shares: Vec<f64>,
    /// How far each entry moved during the update (Euclidean, where quantisation happens).
    pub entry_shift: Vec<f64>,
    /// The spread of the encoder outputs over the rollout: the root mean squared distance from
    /// their mean (after the update, where quantisation happens).
    pub z_spread: f64,
    /// The smallest distance between two entries (after the update).
    pub entry_gap_min: f64,
    /// The share of env-steps whose agents all share one group.
    pub one_group_share: f64,
    /// The share of an agent's consecutive steps within an episode that keep its group.
    pub group_keep_rate: f64,
}

/// The measures of an update from the rollout's tokens `[T, B, c, token]`, groups `[T, B]` and
/// masks `[T, B]` (0 where an episode starts), `agents` rows per env-step, and the entries
/// before the update `[K, D]`.
pub fn of_update(
    vq: &Vqgc,
    tokens: &Tensor,
    index: &Tensor,
    masks: &Tensor,
    agents: i64,
    before: &Tensor,
) -> UpdateGroups {
    tch::no_grad(|| {
        let entries = vq.entries().detach();
        let z = vq.project(&vq.encode(&tokens.flatten(0, 1)));
        let spread = (&z - z.mean_dim(0i64, true, Kind::Float)).square().sum_dim_intlist(1i64, false, Kind::Float);
        let shift = (&entries - before).square().sum_dim_intlist(1i64, false, Kind::Float).sqrt();
        let (t, b) = (index.size()[0], index.size()[1]);
        let groups = Vec::<i64>::try_from(index.flatten(0, -1)).unwrap_or_default();
        let masks = Vec::<f32>::try_from(masks.to_kind(Kind::Float).flatten(0, -1)).unwrap_or_default();
        UpdateGroups {
            shares: shares(&groups, vq.shape.entries as usize),
            entry_shift: Vec::<f64>::try_from(shift.to_kind(Kind::Double)).unwrap_or_default(),
            z_spread: spread.mean(Kind::Float).sqrt().double_value(&[]),
            entry_gap_min: smallest_gap(&entries),
            one_group_share: one_group_share(&groups, agents as usize),
            group_keep_rate: keep_rate(&groups, &masks, t as usize, b as usize),
        }
    })
}

/// Each of `entries` groups' share of `groups`.
pub fn shares(groups: &[i64], entries: usize) -> Vec<f64> {
    let mut counts = vec![0usize; entries];
    for &g in groups {
        counts[g as usize] += 1;
    }
    let total = groups.len().max(1) as f64;
    counts.iter().map(|&c| c as f64 / total).collect()
}

/// The share of consecutive runs of `agents` groups (one env-step each) that are all one group.
pub fn one_group_share(groups: &[i64], agents: usize) -> f64 {
    let steps: Vec<&[i64]> = groups.chunks_exact(agents).collect();
    let one = steps.iter().filter(|s| s.iter().all(|&g| g == s[0])).count();
    one as f64 / steps.len().max(1) as f64
}

/// Of `groups [T, B]` (row-major) with `masks [T, B]`, the share of pairs (t, t + 1) of one row
/// within an episode (`masks[t + 1] = 1`) whose groups are equal.
pub fn keep_rate(groups: &[i64], masks: &[f32], steps: usize, rows: usize) -> f64 {
    let (mut pairs, mut kept) = (0usize, 0usize);
    for t in 1..steps {
        for r in 0..rows {
            if masks[t * rows + r] > 0.5 {
                pairs += 1;
                kept += usize::from(groups[t * rows + r] == groups[(t - 1) * rows + r]);
            }
        }
    }
    kept as f64 / pairs.max(1) as f64
}

/// The smallest Euclidean distance between two rows of `entries [K, D]` (0 with one row).
fn smallest_gap(entries: &Tensor) -> f64 {
    let k = entries.size()[0];
    if k < 2 {
        return 0.0;
    }
    let d = crate::nn::kmeans::squared_distances(entries, entries).sqrt();
    let off_diagonal = Tensor::eye(k, (Kind::Bool, entries.device())).logical_not();
    d.masked_select(&off_diagonal).min().double_value(&[])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn step_measures_count_what_they_say() {
        // Two env-steps of two agents, two rows each step: [[0, 0], [0, 1]].
        let groups = [0i64, 0, 0, 1];
        assert_eq!(one_group_share(&groups, 2), 0.5);
        assert_eq!(shares(&groups, 3), vec![0.75, 0.25, 0.0]);
        // Row 0 keeps its group, row 1 changes; with row 1's episode restarting at t = 1, only
        // row 0's pair counts.
        assert_eq!(keep_rate(&groups, &[1.0, 1.0, 1.0, 1.0], 2, 2), 0.5);
        assert_eq!(keep_rate(&groups, &[1.0, 1.0, 1.0, 0.0], 2, 2), 1.0);
    }
}
