//! How much one labelling of a set of items says about another: the entropies of paired labels
//! and their normalised mutual information (the groups against the agents' labels, CoS's
//! codebook usage).

/// Entropy (nats) of a distribution given by counts.
fn entropy(counts: impl Iterator<Item = usize> + Clone) -> f64 {
    let total: usize = counts.clone().sum();
    if total == 0 {
        return 0.0;
    }
    counts.filter(|&c| c > 0).map(|c| c as f64 / total as f64).map(|p| -p * p.ln()).sum()
}

/// The normalised mutual information `I(X; Y) / sqrt(H(X) H(Y))` of paired labels (0 when either
/// is constant): 1 when each determines the other, 0 when they are independent.
pub fn nmi(pairs: &[(i64, i64)]) -> f64 {
    let (mi, hx, hy) = information(pairs);
    if hx <= 0.0 || hy <= 0.0 {
        return 0.0;
    }
    (mi / (hx * hy).sqrt()).clamp(0.0, 1.0)
}

/// `(I(X; Y), H(X), H(Y))` of paired labels, in nats.
fn information(pairs: &[(i64, i64)]) -> (f64, f64, f64) {
    use std::collections::BTreeMap;
    let mut joint: BTreeMap<(i64, i64), usize> = BTreeMap::new();
    let (mut xs, mut ys): (BTreeMap<i64, usize>, BTreeMap<i64, usize>) = Default::default();
    for &(x, y) in pairs {
        *joint.entry((x, y)).or_default() += 1;
        *xs.entry(x).or_default() += 1;
        *ys.entry(y).or_default() += 1;
    }
    let (hx, hy) = (entropy(xs.values().copied()), entropy(ys.values().copied()));
    let hxy = entropy(joint.values().copied());
    (hx + hy - hxy, hx, hy)
}

/// The share of items whose group's most common label is their own, from `[group][label]`
/// counts (1 for no items): how pure the groups are in the labels, whatever the number of
/// groups. Beside the NMI, which more groups than labels caps below 1 even when each group holds
/// one label (four even groups over two labels: `sqrt(ln 2 / ln 4)`, about 0.71).
pub fn purity(counts: &[Vec<usize>]) -> f64 {
    let total: usize = counts.iter().flatten().sum();
    if total == 0 {
        return 1.0;
    }
    let majority: usize = counts.iter().map(|group| group.iter().copied().max().unwrap_or(0)).sum();
    majority as f64 / total as f64
}

/// The NMI of paired labels within each of several sets (episodes), pooled: `sum_e w_e I_e /
/// sqrt(sum_e w_e H_e(X) * sum_e w_e H_e(Y))` with `w_e` each set's share of the pairs. How much
/// an agent's group says about its label within an episode, whatever the labels mean across
/// episodes (a group may stand for "the landmark on the left" in one and another in the next).
pub fn nmi_within(sets: &[Vec<(i64, i64)>]) -> f64 {
    let total: usize = sets.iter().map(Vec::len).sum();
    if total == 0 {
        return 0.0;
    }
    let (mut mi, mut hx, mut hy) = (0.0, 0.0, 0.0);
    for set in sets {
        let w = set.len() as f64 / total as f64;
        let (m, x, y) = information(set);
        mi += w * m;
        hx += w * x;
        hy += w * y;
    }
    if hx <= 0.0 || hy <= 0.0 {
        return 0.0;
    }
    (mi / (hx * hy).sqrt()).clamp(0.0, 1.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn purity_counts_each_groups_majority_label() {
        assert_eq!(purity(&[vec![8, 2], vec![1, 9], vec![0, 0]]), 17.0 / 20.0);
        assert_eq!(purity(&[vec![5, 5]]), 0.5, "one group over two even labels");
        assert_eq!(purity(&[vec![0, 0]]), 1.0, "no items");
        // Four pure, even groups over two labels: purity 1, the NMI at its ceiling below 1.
        let pairs: Vec<(i64, i64)> = (0..4).flat_map(|g| std::iter::repeat_n((g, g % 2), 10)).collect();
        assert_eq!(purity(&[vec![10, 0], vec![0, 10], vec![10, 0], vec![0, 10]]), 1.0);
        assert!((nmi(&pairs) - (2f64.ln() / 4f64.ln()).sqrt()).abs() < 1e-12, "{}", nmi(&pairs));
    }

    #[test]
    fn nmi_is_one_for_a_relabelling_and_zero_for_independence() {
        let relabelled: Vec<(i64, i64)> = (0..40).map(|i| (i % 4, (i % 4 + 1) % 4)).collect();
        assert!((nmi(&relabelled) - 1.0).abs() < 1e-12);
        // X cycles through 0..4, Y through 0..2 independently of it (every pair equally often).
        let independent: Vec<(i64, i64)> = (0..80).map(|i| (i % 4, (i / 4) % 2)).collect();
        assert!(nmi(&independent).abs() < 1e-12, "{}", nmi(&independent));
        assert_eq!(nmi(&[(0, 1), (0, 2)]), 0.0, "a constant group says nothing");
        // Half determined: X = (Y, noise) has I = H(Y) = ln 2, H(X) = ln 4.
        let half: Vec<(i64, i64)> = (0..80).map(|i| (2 * (i % 2) + (i / 2) % 2, i % 2)).collect();
        let want = 2f64.ln() / (4f64.ln() * 2f64.ln()).sqrt();
        assert!((nmi(&half) - want).abs() < 1e-12, "{} {want}", nmi(&half));
    }

    #[test]
    fn within_episodes_a_relabelling_per_episode_still_counts() {
        // Each episode maps groups to labels its own way: pooled, they look independent; within
        // each episode, the group determines the label.
        let episode = |shift: i64| (0..20).map(|i| ((i % 2 + shift) % 2, i % 2)).collect::<Vec<_>>();
        let sets = vec![episode(0), episode(1)];
        let pooled: Vec<(i64, i64)> = sets.concat();
        assert!(nmi(&pooled).abs() < 1e-12);
        assert!((nmi_within(&sets) - 1.0).abs() < 1e-12);
    }
}
