//! The rules of cooperative navigation as pure functions: physics, occupancy, reward and the
//! observation layout. `docs/method.md` is the specification; the multi-agent
//! particle world is the source of the physics.

/// Integration time step.
pub const DT: f32 = 0.1;
/// Fraction of velocity lost every step.
pub const DAMPING: f32 = 0.25;
pub const MASS: f32 = 1.0;
/// Force per unit of action ("accel" in the particle world).
pub const SENSITIVITY: f32 = 5.0;
/// An agent occupies its nearest landmark when at most this far from it.
pub const OCCUPY_RADIUS: f32 = 0.1;
/// Half the side of the square `[-1, 1]^2` in which agents and landmarks start.
pub const SPAWN_HALF_WIDTH: f32 = 1.0;

pub const STEP_PENALTY: f32 = 0.1;
pub const SINGLE_REWARD: f32 = 3.0;
pub const DOUBLE_REWARD: f32 = 10.0;

/// Discrete actions as unit forces, in the order up, down, left, right, stop.
pub const DISCRETE_MOVES: [[f32; 2]; 5] = [[0.0, 1.0], [0.0, -1.0], [-1.0, 0.0], [1.0, 0.0], [0.0, 0.0]];
pub const DISCRETE_NAMES: [&str; 5] = ["up", "down", "left", "right", "stop"];
/// Each component of a continuous action is clipped to `[-MAX_FORCE, MAX_FORCE]`.
pub const MAX_FORCE: f32 = 1.0;

/// One particle-world integration step of one agent under unit force `u`.
#[inline]
pub fn integrate(pos: &mut [f32], vel: &mut [f32], u: [f32; 2]) {
    for k in 0..2 {
        vel[k] = vel[k] * (1.0 - DAMPING) + u[k] * SENSITIVITY / MASS * DT;
        pos[k] += vel[k] * DT;
    }
}

/// Counts, for every landmark, the agents occupying it. `agents` is `[N, 2]`, `landmarks`
/// `[L, 2]`, `counts` `[L]`. Each agent occupies at most one landmark: its nearest (the first of
/// equally near ones), and only when within [`OCCUPY_RADIUS`].
#[inline]
pub fn count_occupants(agents: &[f32], landmarks: &[f32], counts: &mut [u8]) {
    counts.fill(0);
    for a in agents.chunks_exact(2) {
        let (best, best_d2) = nearest_landmark(a, landmarks);
        if best_d2 <= OCCUPY_RADIUS * OCCUPY_RADIUS {
            counts[best] = counts[best].saturating_add(1);
        }
    }
}

/// The squared distance between the points `a` and `b` (each `[2]`).
#[inline]
pub fn squared_distance(a: &[f32], b: &[f32]) -> f32 {
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    dx * dx + dy * dy
}

/// `(index, squared distance)` of the landmark nearest to the point `a` (`[2]`; `landmarks`
/// `[L, 2]`): the first of equally near ones; `usize::MAX` and infinity without landmarks.
#[inline]
pub fn nearest_landmark(a: &[f32], landmarks: &[f32]) -> (usize, f32) {
    let mut best = usize::MAX;
    let mut best_d2 = f32::INFINITY;
    for (j, l) in landmarks.chunks_exact(2).enumerate() {
        let d2 = squared_distance(a, l);
        if d2 < best_d2 {
            best_d2 = d2;
            best = j;
        }
    }
    (best, best_d2)
}

/// `(single, double)`: landmarks occupied by exactly one and exactly two agents.
#[inline]
pub fn single_double(counts: &[u8]) -> (usize, usize) {
    counts.iter().fold((0, 0), |(s, d), &c| (s + (c == 1) as usize, d + (c == 2) as usize))
}

/// The shared team reward of one step.
#[inline]
pub fn team_reward(single: usize, double: usize) -> f32 {
    -STEP_PENALTY + SINGLE_REWARD * single as f32 + DOUBLE_REWARD * double as f32
}

/// Length of one agent's observation with `l` landmarks and `n` agents.
pub fn obs_dim(l: usize, n: usize) -> usize {
    4 + 2 * l + 2 * (n - 1)
}

/// Writes agent `i`'s observation into `out` (`obs_dim` long): own velocity, own position,
/// displacement to every landmark, displacement to every other agent in index order.
#[inline]
pub fn write_observation(i: usize, pos: &[f32], vel: &[f32], landmarks: &[f32], out: &mut [f32]) {
    let (px, py) = write_own_state(i, pos, vel, out);
    let mut k = 4;
    for l in landmarks.chunks_exact(2) {
        out[k] = l[0] - px;
        out[k + 1] = l[1] - py;
        k += 2;
    }
    for (j, p) in pos.chunks_exact(2).enumerate() {
        if j != i {
            out[k] = p[0] - px;
            out[k + 1] = p[1] - py;
            k += 2;
        }
    }
}

/// Agent `i`'s velocity and position into `out[..4]`; returns the position.
#[inline]
fn write_own_state(i: usize, pos: &[f32], vel: &[f32], out: &mut [f32]) -> (f32, f32) {
    let (px, py) = (pos[2 * i], pos[2 * i + 1]);
    out[..4].copy_from_slice(&[vel[2 * i], vel[2 * i + 1], px, py]);
    (px, py)
}

/// Like [`write_observation`], but the landmarks and the other agents come nearest first (ties
/// in index order): the same numbers in an order that means "the nearest one", whichever it is.
/// Returns the landmarks' order, for the per-landmark extras that follow it.
pub fn write_observation_nearest_first(
    i: usize,
    pos: &[f32],
    vel: &[f32],
    landmarks: &[f32],
    out: &mut [f32],
) -> Vec<usize> {
    let (px, py) = write_own_state(i, pos, vel, out);
    let mut k = 4;
    let mut write = |points: &[&[f32]]| {
        let order = nearest_first(&[px, py], points);
        for &j in &order {
            out[k] = points[j][0] - px;
            out[k + 1] = points[j][1] - py;
            k += 2;
        }
        order
    };
    let landmark_order = write(&landmarks.chunks_exact(2).collect::<Vec<_>>());
    write(&pos.chunks_exact(2).enumerate().filter(|&(j, _)| j != i).map(|(_, p)| p).collect::<Vec<_>>());
    landmark_order
}

/// The indices of `points` (each `[2]`) ordered by their distance from `from` (`[2]`), nearest
/// first, ties in index order.
pub fn nearest_first(from: &[f32], points: &[&[f32]]) -> Vec<usize> {
    let d2: Vec<f32> = points.iter().map(|p| squared_distance(from, p)).collect();
    let mut order: Vec<usize> = (0..points.len()).collect();
    order.sort_by(|&a, &b| d2[a].total_cmp(&d2[b]));
    order
}

/// Classes of a per-landmark count in an observation: 0, 1, 2, and three or more (for the
/// occupancy: empty, single, double, crowded).
pub const COUNT_CLASSES: usize = 4;

/// Writes the counts of the landmarks `order` names (indices into `counts`) into `out`, one
/// one-hot of [`COUNT_CLASSES`] each.
pub fn write_count_one_hots(counts: &[u8], order: &[usize], out: &mut [f32]) {
    out[..order.len() * COUNT_CLASSES].fill(0.0);
    for (k, &j) in order.iter().enumerate() {
        out[k * COUNT_CLASSES + usize::from(counts[j]).min(COUNT_CLASSES - 1)] = 1.0;
    }
}

/// For every landmark, how many agents other than `i` are strictly nearer to it than agent `i`
/// (`pos` `[N, 2]`, `landmarks` `[L, 2]`, `out` `[L]`): agent i's rank at each landmark, 0 for
/// the nearest. A function of what agent i observes (every displacement), not new information.
pub fn agents_nearer(i: usize, pos: &[f32], landmarks: &[f32], out: &mut [u8]) {
    for (l, count) in landmarks.chunks_exact(2).zip(out.iter_mut()) {
        let mine = squared_distance(&pos[2 * i..2 * i + 2], l);
        let nearer = pos.chunks_exact(2).enumerate().filter(|&(k, p)| k != i && squared_distance(p, l) < mine).count();
        *count = u8::try_from(nearer).unwrap_or(u8::MAX);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f32, b: f32) -> bool {
        (a - b).abs() < 1e-6
    }

    #[test]
    fn physics_step_matches_hand_computation() {
        // v' = 0.75 v + 5 * u * 0.1, p' = p + 0.1 v'
        let mut pos = [0.2, -0.3];
        let mut vel = [0.4, 1.0];
        integrate(&mut pos, &mut vel, [1.0, -0.5]);
        assert!(close(vel[0], 0.3 + 0.5) && close(vel[1], 0.75 - 0.25), "{vel:?}");
        assert!(close(pos[0], 0.2 + 0.08) && close(pos[1], -0.3 + 0.05), "{pos:?}");
    }

    #[test]
    fn occupancy_counts_nearest_landmark_within_radius() {
        let landmarks = [0.0, 0.0, 0.15, 0.0];
        // Agent 0 is within 0.1 of both landmarks but nearer to landmark 1; agent 1 only of
        // landmark 0; agent 2 is 0.1 away from landmark 0 exactly (inside); agent 3 is outside.
        let agents = [0.09, 0.0, -0.05, 0.0, 0.0, -0.1, 0.5, 0.5];
        let mut counts = [0u8; 2];
        count_occupants(&agents, &landmarks, &mut counts);
        assert_eq!(counts, [2, 1]);
        assert_eq!(single_double(&counts), (1, 1));
    }

    #[test]
    fn three_agents_make_a_landmark_neither_single_nor_double() {
        let landmarks = [0.0, 0.0, 0.5, 0.5, -0.5, -0.5];
        let agents = [0.0, 0.0, 0.01, 0.0, 0.0, 0.01, 0.5, 0.5, -0.5, -0.5, -0.52, -0.5];
        let mut counts = [0u8; 3];
        count_occupants(&agents, &landmarks, &mut counts);
        assert_eq!(counts, [3, 1, 2]);
        assert_eq!(single_double(&counts), (1, 1));
        assert!(close(team_reward(1, 1), -0.1 + 3.0 + 10.0));
    }

    #[test]
    fn reward_formula() {
        assert!(close(team_reward(0, 0), -0.1));
        assert!(close(team_reward(2, 0), 5.9));
        assert!(close(team_reward(0, 5), 49.9));
        assert!(close(team_reward(1, 2), 22.9));
    }

    #[test]
    fn nearest_first_observations_sort_landmarks_and_agents_by_distance() {
        // Agent 0 at the origin; landmarks at distance 0.5, 0.2, 0.9; agents at 0.3, 0.1.
        let pos = [0.0, 0.0, 0.3, 0.0, 0.0, -0.1];
        let vel = [1.0, 2.0, 0.0, 0.0, 0.0, 0.0];
        let landmarks = [0.5, 0.0, 0.0, 0.2, -0.9, 0.0];
        let mut out = vec![f32::NAN; obs_dim(3, 3)];
        let landmark_order = write_observation_nearest_first(0, &pos, &vel, &landmarks, &mut out);
        assert_eq!(landmark_order, [1, 0, 2], "the landmarks' order it wrote");
        let want = [1.0, 2.0, 0.0, 0.0, 0.0, 0.2, 0.5, 0.0, -0.9, 0.0, 0.0, -0.1, 0.3, 0.0];
        assert_eq!(out, want);
        // The same multiset of numbers as the index-ordered observation.
        let mut plain = vec![f32::NAN; obs_dim(3, 3)];
        write_observation(0, &pos, &vel, &landmarks, &mut plain);
        let (mut a, mut b) = (out.clone(), plain);
        a.sort_by(f32::total_cmp);
        b.sort_by(f32::total_cmp);
        assert_eq!(a, b);
    }

    #[test]
    fn counts_are_one_one_hot_per_named_landmark_with_three_or_more_together() {
        let counts = [0u8, 1, 2, 5];
        let mut out = vec![f32::NAN; 3 * COUNT_CLASSES];
        write_count_one_hots(&counts, &[3, 0, 2], &mut out);
        assert_eq!(out, [0., 0., 0., 1., 1., 0., 0., 0., 0., 0., 1., 0.]);
        assert_eq!(
            nearest_first(&[0.0, 0.0], &[&[0.5, 0.0], &[0.0, 0.2], &[-0.2, 0.0]]),
            [1, 2, 0],
            "ties in index order"
        );
    }

    #[test]
    fn an_agents_rank_at_a_landmark_counts_the_others_strictly_nearer() {
        // Landmark 0 at the origin, landmark 1 at (1, 0); agents at x = 0.1, 0.3, 0.2, 0.3.
        let landmarks = [0.0, 0.0, 1.0, 0.0];
        let pos = [0.1, 0.0, 0.3, 0.0, 0.2, 0.0, 0.3, 0.0];
        let mut out = [u8::MAX; 2];
        agents_nearer(0, &pos, &landmarks, &mut out);
        assert_eq!(out, [0, 3], "agent 0: nearest to landmark 0, farthest from landmark 1");
        agents_nearer(1, &pos, &landmarks, &mut out);
        assert_eq!(out, [2, 0], "agent 1: agent 3 at the same distance is not nearer");
        agents_nearer(2, &pos, &landmarks, &mut out);
        assert_eq!(out, [1, 2]);
    }

    #[test]
    fn observation_layout() {
        // 3 agents, 1 landmark (not a valid CN shape, which makes the indices distinct).
        let pos = [0.1, 0.2, -0.3, 0.4, 0.5, -0.6];
        let vel = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
        let landmarks = [0.7, 0.8];
        let mut out = vec![f32::NAN; obs_dim(1, 3)];
        write_observation(1, &pos, &vel, &landmarks, &mut out);
        let want = [3.0, 4.0, -0.3, 0.4, 1.0, 0.4, 0.4, -0.2, 0.8, -1.0];
        assert_eq!(out.len(), want.len());
        for (k, (&got, &w)) in out.iter().zip(&want).enumerate() {
            assert!(close(got, w), "entry {k}: {got} != {w}");
        }
    }
}
