//! What the VQGC encoder reads with `vq_token = "intention"` (CN only): of an observation, the
//! agent's own velocity and position and the displacement to every landmark, the landmarks in
//! the order of their x coordinate. Every agent of an episode sees its landmarks in that one
//! order (it is where they are, not how near), so "the second landmark from the left" means the
//! same to all of them and a group can stand for a destination; the nearest-first observation
//! (`obs_order = "nearest"`) names no landmark. It reads the observation's fixed head, laid out
//! by `env::cn::rules::write_observation`: velocity (2), position (2), the landmarks (2n).

use tch::Tensor;

/// Numbers in a CN observation before the landmarks: own velocity and position.
const OWN_STATE: i64 = 4;

/// The intention features' width for a CN scenario of `agents` agents (2n agents, n landmarks).
pub fn width(agents: usize) -> i64 {
    OWN_STATE + agents as i64
}

/// The intention features `[B, width]` of CN observations `[B, obs]` of `agents` agents.
pub fn features(obs: &Tensor, agents: usize) -> Tensor {
    let landmarks = agents as i64 / 2;
    let own = obs.narrow(1, 0, OWN_STATE);
    let displacement = obs.narrow(1, OWN_STATE, 2 * landmarks).view([-1, landmarks, 2]);
    let x = displacement.select(2, 0) + obs.narrow(1, 2, 1);
    let order = x.argsort(1, false).unsqueeze(-1).expand([-1, landmarks, 2], false);
    Tensor::cat(&[own, displacement.gather(1, &order, false).view([-1, 2 * landmarks])], 1)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_agent_sees_the_landmarks_in_one_order() {
        // Two agents, two landmarks at x = 0.5 and x = -0.5; each agent observes them nearest
        // first, so in opposite orders.
        let agent = |px: f32, py: f32, near: [f32; 2], far: [f32; 2]| {
            vec![0.1, 0.2, px, py, near[0] - px, near[1] - py, far[0] - px, far[1] - py, 9.0, 9.0]
        };
        let (left, right) = ([-0.5f32, 0.0], [0.5f32, 0.3]);
        let rows = [agent(-0.6, 0.0, left, right), agent(0.7, 0.1, right, left)].concat();
        let obs = Tensor::from_slice(&rows).view([2, 10]);
        let f = features(&obs, 4);
        assert_eq!(f.size(), vec![2, width(4)]);
        let f: Vec<Vec<f32>> = (0..2).map(|i| Vec::<f32>::try_from(f.get(i)).unwrap()).collect();
        for (i, (px, py)) in [(-0.6f32, 0.0f32), (0.7, 0.1)].into_iter().enumerate() {
            // Own state kept; then the left landmark, then the right one, for both agents.
            assert_eq!(&f[i][..4], &[0.1, 0.2, px, py]);
            let landmark = |k: usize| [f[i][4 + 2 * k] + px, f[i][5 + 2 * k] + py];
            for (got, want) in [(landmark(0), left), (landmark(1), right)] {
                assert!((got[0] - want[0]).abs() < 1e-6 && (got[1] - want[1]).abs() < 1e-6, "{i}: {got:?}");
            }
        }
    }
}
