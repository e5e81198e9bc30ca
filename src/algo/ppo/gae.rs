//! Generalised advantage estimation.

/// GAE over `[T, E]` series (row-major, time first). `next_values[t]` is the value to bootstrap
/// from after step t: `V(s_{t+1})` inside an episode, `V(final state)` for a truncated ending
/// (or 0 when truncation counts as terminal), 0 for a terminal one. `dones[t]` cuts the
/// recursion at an episode end. Returns `(advantages, returns)`.
pub fn gae(
    rewards: &[f32],
    values: &[f32],
    next_values: &[f32],
    dones: &[bool],
    envs: usize,
    gamma: f32,
    lambda: f32,
) -> (Vec<f32>, Vec<f32>) {
    let steps = rewards.len() / envs;
    let mut advantages = vec![0.0; rewards.len()];
    let mut last = vec![0.0f32; envs];
    for t in (0..steps).rev() {
        for (e, last) in last.iter_mut().enumerate() {
            let k = t * envs + e;
            let delta = rewards[k] + gamma * next_values[k] - values[k];
            let carry = if dones[k] { 0.0 } else { gamma * lambda * *last };
            *last = delta + carry;
            advantages[k] = *last;
        }
    }
    let returns = advantages.iter().zip(values).map(|(a, v)| a + v).collect();
    (advantages, returns)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The definition, term by term: A_t = sum_k (gamma lambda)^k delta_{t+k} up to the episode's end.
    fn naive(
        rewards: &[f32],
        values: &[f32],
        next_values: &[f32],
        dones: &[bool],
        envs: usize,
        g: f32,
        l: f32,
    ) -> Vec<f32> {
        let steps = rewards.len() / envs;
        let mut out = vec![0.0; rewards.len()];
        for e in 0..envs {
            for t in 0..steps {
                let mut sum = 0.0;
                let mut weight = 1.0;
                for u in t..steps {
                    let k = u * envs + e;
                    sum += weight * (rewards[k] + g * next_values[k] - values[k]);
                    if dones[k] {
                        break;
                    }
                    weight *= g * l;
                }
                out[t * envs + e] = sum;
            }
        }
        out
    }

    #[test]
    fn gae_equals_the_definition() {
        let (steps, envs) = (7, 2);
        let rewards: Vec<f32> = (0..steps * envs).map(|k| ((k * 37) % 11) as f32 / 5.0 - 1.0).collect();
        let values: Vec<f32> = (0..steps * envs).map(|k| ((k * 13) % 7) as f32 / 3.0).collect();
        let mut dones = vec![false; steps * envs];
        dones[2 * envs] = true; // env 0 ends at t = 2 (terminal)
        dones[4 * envs + 1] = true; // env 1 ends at t = 4 (truncated: bootstrap 0.7)
        let next_values: Vec<f32> = (0..steps * envs)
            .map(|k| match k {
                k if k == 2 * envs => 0.0,
                k if k == 4 * envs + 1 => 0.7,
                k if k + envs < steps * envs => values[k + envs],
                _ => 1.5, // bootstrap after the last step
            })
            .collect();
        let (adv, ret) = gae(&rewards, &values, &next_values, &dones, envs, 0.99, 0.95);
        let want = naive(&rewards, &values, &next_values, &dones, envs, 0.99, 0.95);
        for k in 0..adv.len() {
            assert!((adv[k] - want[k]).abs() < 1e-5, "step {k}: {} vs {}", adv[k], want[k]);
            assert!((ret[k] - (adv[k] + values[k])).abs() < 1e-6);
        }
        // A hand-checked case: one step, terminal: A = r - V.
        let (a, _) = gae(&[2.0], &[0.5], &[0.0], &[true], 1, 0.99, 0.95);
        assert_eq!(a, vec![1.5]);
    }
}
