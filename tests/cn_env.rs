//! Every CN rule, checked through the batched environment as a learner sees it.

use cos_grf::env::cn::{CnActions, CnConfig, CnVecEnv, ObsOrder, OnSolved};
use cos_grf::env::{Actions, StepBuffers, VecEnv};
use cos_grf::seeding::Stream;

const STOP: i64 = 4;
const RIGHT: i64 = 3;

fn config(landmarks: usize, actions: CnActions, on_solved: OnSolved) -> CnConfig {
    CnConfig::new(landmarks, actions, on_solved)
}

fn env_with(config: CnConfig, num_envs: usize) -> (CnVecEnv, StepBuffers) {
    let mut env = CnVecEnv::new(config, num_envs, 11).unwrap();
    let mut out = StepBuffers::new(env.info(), num_envs);
    env.reset(&mut out).unwrap();
    (env, out)
}

fn assert_close(got: f32, want: f32, what: &str) {
    assert!((got - want).abs() < 1e-4, "{what}: got {got}, want {want}");
}

/// Landmarks of the 4-agent scenario, far apart, and agent positions that occupy nothing.
const LANDMARKS_2: [f32; 4] = [-0.5, -0.5, 0.5, 0.5];
const AWAY_4: [f32; 8] = [0.0, 0.9, 0.1, 0.9, 0.2, 0.9, 0.3, 0.9];
/// Two agents on each landmark: every landmark double.
const ALL_DOUBLE_4: [f32; 8] = [-0.5, -0.5, -0.45, -0.5, 0.5, 0.5, 0.5, 0.55];

#[test]
fn hand_placed_single_double_and_crowded_landmarks_pay_the_exact_reward() {
    let (mut env, mut out) = env_with(config(3, CnActions::Discrete, OnSolved::Bonus), 1);
    let landmarks = [-0.6, 0.0, 0.0, 0.0, 0.6, 0.0];
    // Two agents on landmark 0 (double), one on landmark 1 (single), three on landmark 2 (neither).
    let agents = [-0.6, 0.0, -0.55, 0.02, 0.03, -0.04, 0.6, 0.0, 0.62, 0.0, 0.6, 0.05];
    env.set_state(0, &agents, &[0.0; 12], &landmarks).unwrap();
    env.step(Actions::Discrete(&[STOP; 6]), &mut out).unwrap();
    for (i, &r) in out.reward.iter().enumerate() {
        assert_close(r, -0.1 + 3.0 + 10.0, &format!("reward of agent {i}"));
    }
    assert!(!out.terminated[0] && !out.truncated[0]);

    // One agent steps off landmark 0 (now single); one leaves landmark 2 (now double).
    let agents = [-0.6, 0.0, -0.3, 0.3, 0.03, -0.04, 0.6, 0.0, 0.62, 0.0, 0.9, 0.9];
    env.set_state(0, &agents, &[0.0; 12], &landmarks).unwrap();
    env.step(Actions::Discrete(&[STOP; 6]), &mut out).unwrap();
    assert_close(out.reward[0], -0.1 + 2.0 * 3.0 + 10.0, "two singles and a double");

    // Nobody anywhere near a landmark.
    let agents = [0.9, 0.9, 0.9, -0.9, -0.9, 0.9, -0.9, -0.9, 0.3, 0.3, 0.3, -0.3];
    env.set_state(0, &agents, &[0.0; 12], &landmarks).unwrap();
    env.step(Actions::Discrete(&[STOP; 6]), &mut out).unwrap();
    assert_close(out.reward[0], -0.1, "no landmark occupied");
}

/// Steps env 0 with stop actions `k` times (agents at rest stay where they are).
fn stop_steps(env: &mut CnVecEnv, out: &mut StepBuffers, k: usize) {
    let n = env.info().n_agents;
    for _ in 0..k {
        env.step(Actions::Discrete(&vec![STOP; n]), out).unwrap();
    }
}

#[test]
fn bonus_mode_ends_when_all_double_and_pays_the_steps_left() {
    let (mut env, mut out) = env_with(config(2, CnActions::Discrete, OnSolved::Bonus), 1);
    env.set_state(0, &AWAY_4, &[0.0; 8], &LANDMARKS_2).unwrap();
    stop_steps(&mut env, &mut out, 3);
    assert!(out.episodes.is_empty());
    env.set_state(0, &ALL_DOUBLE_4, &[0.0; 8], &LANDMARKS_2).unwrap();
    let mut before = StepBuffers::new(env.info(), 1);
    env.observe(&mut before).unwrap();
    stop_steps(&mut env, &mut out, 1);

    let all_double = -0.1 + 2.0 * 10.0;
    assert!(out.terminated[0] && !out.truncated[0]);
    assert_close(out.reward[0], all_double + 21.0 * all_double, "last reward with bonus");
    assert_eq!(out.episodes.len(), 1);
    let ep = out.episodes[0];
    assert_eq!((ep.length, ep.end_step, ep.success, ep.env_index), (4, 4, true, 0));
    assert!((ep.episode_return - (-0.3 + 22.0 * all_double as f64)).abs() < 1e-3, "{}", ep.episode_return);
    // The final state is the solved one; obs and state already show the next episode.
    assert_eq!(&out.final_state[..out.obs.len()], &before.state[..out.obs.len()]);
    // The next episode: every agent at rest, all the time left.
    assert!(out.obs.chunks_exact(env.info().obs_dim).all(|o| o[0] == 0.0 && o[1] == 0.0));
    let d = out.obs.len();
    assert_eq!(&out.state[..d], &out.obs[..], "the state is the concatenation of the observations");
    assert_eq!((out.state[d], out.final_state[d]), (1.0, 21.0 / 25.0), "then the time left");
}

#[test]
fn end_mode_ends_without_bonus() {
    let (mut env, mut out) = env_with(config(2, CnActions::Discrete, OnSolved::End), 1);
    env.set_state(0, &ALL_DOUBLE_4, &[0.0; 8], &LANDMARKS_2).unwrap();
    stop_steps(&mut env, &mut out, 1);
    assert!(out.terminated[0]);
    assert_close(out.reward[0], 19.9, "all double, no bonus");
    let ep = out.episodes[0];
    assert_eq!((ep.length, ep.end_step, ep.success), (1, 1, true));
}

#[test]
fn continue_mode_runs_to_the_limit_and_keeps_the_first_solved_step() {
    let (mut env, mut out) = env_with(config(2, CnActions::Discrete, OnSolved::Continue), 1);
    env.set_state(0, &AWAY_4, &[0.0; 8], &LANDMARKS_2).unwrap();
    stop_steps(&mut env, &mut out, 4);
    env.set_state(0, &ALL_DOUBLE_4, &[0.0; 8], &LANDMARKS_2).unwrap();
    stop_steps(&mut env, &mut out, 3); // solved at step 5, still double at 6 and 7
    env.set_state(0, &AWAY_4, &[0.0; 8], &LANDMARKS_2).unwrap();
    for t in 8..25 {
        stop_steps(&mut env, &mut out, 1);
        assert!(!out.terminated[0] && !out.truncated[0] && out.episodes.is_empty(), "ended early at step {t}");
    }
    stop_steps(&mut env, &mut out, 1);
    assert!(out.truncated[0] && !out.terminated[0]);
    let ep = out.episodes[0];
    assert_eq!((ep.length, ep.end_step, ep.success), (25, 5, true));
    assert!((ep.episode_return - (22.0 * -0.1 + 3.0 * 19.9)).abs() < 1e-3, "{}", ep.episode_return);
}

#[test]
fn unsolved_episodes_are_cut_at_the_limit_with_end_step_25() {
    let (mut env, mut out) = env_with(config(2, CnActions::Discrete, OnSolved::Bonus), 1);
    env.set_state(0, &AWAY_4, &[0.0; 8], &LANDMARKS_2).unwrap();
    stop_steps(&mut env, &mut out, 24);
    assert!(out.episodes.is_empty());
    let before_last = out.state.clone();
    out.final_state.fill(f32::NAN);
    stop_steps(&mut env, &mut out, 1);
    assert!(out.truncated[0] && !out.terminated[0]);
    // The final state is the one the episode was cut in (agents at rest did not move), with no
    // time left; the state already shows the next episode, all its time left.
    let s = env.info().state_dim;
    assert_eq!(out.final_state[..s - 1], before_last[..s - 1]);
    assert_eq!((before_last[s - 1], out.final_state[s - 1], out.state[s - 1]), (1.0 / 25.0, 0.0, 1.0));
    let ep = out.episodes[0];
    assert_eq!((ep.length, ep.end_step, ep.success), (25, 25, false));
    assert!((ep.episode_return + 2.5).abs() < 1e-4);
    // The next episode starts from rest at fresh positions inside [-1, 1]^2.
    assert!(env.agent_positions(0).iter().chain(env.landmark_positions(0)).all(|p| (-1.0..=1.0).contains(p)));
    assert!(out.obs[..2].iter().all(|&v| v == 0.0), "velocity is zero after a reset");
}

#[test]
fn solving_at_the_last_step_terminates_with_no_bonus_left() {
    let (mut env, mut out) = env_with(config(2, CnActions::Discrete, OnSolved::Bonus), 1);
    env.set_state(0, &AWAY_4, &[0.0; 8], &LANDMARKS_2).unwrap();
    stop_steps(&mut env, &mut out, 24);
    env.set_state(0, &ALL_DOUBLE_4, &[0.0; 8], &LANDMARKS_2).unwrap();
    stop_steps(&mut env, &mut out, 1);
    assert!(out.terminated[0] && !out.truncated[0], "solved at the limit is solved, not cut");
    assert_close(out.reward[0], 19.9, "all double and no step left to pay for");
    let ep = out.episodes[0];
    assert_eq!((ep.length, ep.end_step, ep.success), (25, 25, true));
    let s = env.info().state_dim;
    assert_eq!(out.final_state[s - 1], 0.0, "the final state has no time left");
}

#[test]
fn continuous_forces_are_clipped_on_both_sides() {
    let (mut env, mut out) = env_with(config(2, CnActions::Continuous, OnSolved::Bonus), 1);
    let agents = [0.2, -0.3, 0.0, 0.0, 0.5, 0.5, -0.5, -0.5];
    env.set_state(0, &agents, &[0.0; 8], &[0.9, 0.9, -0.9, -0.9]).unwrap();
    // (-2.0, -0.5) is clipped to (-1.0, -0.5); (0.3, 5.0) to (0.3, 1.0).
    env.step(Actions::Continuous(&[-2.0, -0.5, 0.3, 5.0, 0.0, 0.0, 0.0, 0.0]), &mut out).unwrap();
    let p = env.agent_positions(0);
    assert_close(p[0], 0.2 - 0.1 * 0.5, "x after a force below -1 (clipped to -1)");
    assert_close(p[1], -0.3 + 0.1 * (0.5 * -0.5), "y inside the range");
    assert_close(p[3], 0.1 * 0.5, "y of agent 1 after a force above 1");
    assert_close(p[2], 0.1 * 0.5 * 0.3, "x of agent 1 inside the range");
}

#[test]
fn set_state_refuses_what_does_not_fit_and_changes_nothing() {
    let (mut env, _) = env_with(config(2, CnActions::Discrete, OnSolved::Bonus), 2);
    let before = env.agent_positions(1).to_vec();
    let err = env.set_state(2, &AWAY_4, &[0.0; 8], &LANDMARKS_2).unwrap_err().to_string();
    assert!(err.contains("environment 2 does not exist in a batch of 2"), "{err}");
    let err = env.set_state(1, &AWAY_4[..6], &[0.0; 8], &LANDMARKS_2).unwrap_err().to_string();
    assert!(err.contains("expected 8 agent coordinates"), "{err}");
    let err = env.set_state(1, &AWAY_4, &[0.0; 8], &LANDMARKS_2[..2]).unwrap_err().to_string();
    assert!(err.contains("expected 4 landmark coordinates"), "{err}");
    assert_eq!(env.agent_positions(1), &before[..]);
}

#[test]
fn one_physics_step_matches_hand_computation_for_both_action_kinds() {
    // Discrete: agent 0 pushes right from velocity (0.4, 1.0); agent 1 stops from rest.
    let (mut env, mut out) = env_with(config(2, CnActions::Discrete, OnSolved::Bonus), 1);
    let agents = [0.2, -0.3, 0.0, 0.0, 0.5, 0.5, -0.5, -0.5];
    let vel = [0.4, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
    env.set_state(0, &agents, &vel, &[0.9, 0.9, -0.9, -0.9]).unwrap();
    env.step(Actions::Discrete(&[RIGHT, STOP, STOP, STOP]), &mut out).unwrap();
    // v' = 0.75 v + 5 * 0.1 * u; p' = p + 0.1 v'
    let (vx, vy) = (0.75 * 0.4 + 0.5, 0.75 * 1.0);
    let p = env.agent_positions(0);
    assert_close(p[0], 0.2 + 0.1 * vx, "x after right");
    assert_close(p[1], -0.3 + 0.1 * vy, "y after right");
    assert_close(p[2], 0.0, "agent 1 stays");
    assert_close(out.obs[0], vx, "observed vx");
    assert_close(out.obs[1], vy, "observed vy");

    // Continuous: (2.0, -0.5) is clipped to (1.0, -0.5).
    let (mut env, mut out) = env_with(config(2, CnActions::Continuous, OnSolved::Bonus), 1);
    env.set_state(0, &agents, &vel, &[0.9, 0.9, -0.9, -0.9]).unwrap();
    env.step(Actions::Continuous(&[2.0, -0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]), &mut out).unwrap();
    let (vx, vy) = (0.75 * 0.4 + 0.5, 0.75 * 1.0 - 0.25);
    let p = env.agent_positions(0);
    assert_close(p[0], 0.2 + 0.1 * vx, "x after continuous force");
    assert_close(p[1], -0.3 + 0.1 * vy, "y after continuous force");
}

#[test]
fn observation_layout_entry_by_entry() {
    let (mut env, mut out) = env_with(config(2, CnActions::Discrete, OnSolved::Bonus), 2);
    let agents = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8];
    let vel = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0];
    let landmarks = [-0.1, -0.2, -0.3, -0.4];
    env.set_state(1, &agents, &vel, &landmarks).unwrap();
    env.observe(&mut out).unwrap();
    let d = env.info().obs_dim;
    assert_eq!(d, 14);
    // Agent 2 of env 1: vel, pos, landmarks - pos, other agents (0, 1, 3) - pos.
    let want = [5.0, 6.0, 0.5, 0.6, -0.6, -0.8, -0.8, -1.0, -0.4, -0.4, -0.2, -0.2, 0.2, 0.2];
    let got = &out.obs[(4 + 2) * d..(4 + 3) * d];
    for (k, (&g, &w)) in got.iter().zip(&want).enumerate() {
        assert_close(g, w, &format!("obs entry {k}"));
    }
    let s = env.info().state_dim;
    assert_eq!(s, 4 * d + 1);
    assert_eq!(&out.state[s..s + 4 * d], &out.obs[4 * d..8 * d], "state of env 1 = its agents' observations");
    assert_eq!(out.state[2 * s - 1], 1.0, "then the time left, all of it before the first step");
}

#[test]
fn the_time_left_counts_down_in_the_state_and_optionally_in_the_observation() {
    let cfg = CnConfig { obs_time: true, obs_agent_id: true, ..config(2, CnActions::Discrete, OnSolved::Bonus) };
    let (mut env, mut out) = env_with(cfg, 1);
    let (d, s) = (env.info().obs_dim, env.info().state_dim);
    // 14 geometric entries, the 4-agent one-hot, the time left.
    assert_eq!((d, s), (14 + 4 + 1, 4 * (14 + 4 + 1) + 1));
    env.set_state(0, &AWAY_4, &[0.0; 8], &LANDMARKS_2).unwrap();
    for t in 1..=24 {
        stop_steps(&mut env, &mut out, 1);
        let left = (25 - t) as f32 / 25.0;
        assert_close(out.state[s - 1], left, &format!("state's time left after step {t}"));
        for i in 0..4 {
            let agent = &out.obs[i * d..(i + 1) * d];
            let id: Vec<f32> = (0..4).map(|k| if k == i { 1.0 } else { 0.0 }).collect();
            assert_eq!(&agent[14..18], &id[..], "agent {i}'s one-hot");
            assert_close(agent[18], left, &format!("agent {i}'s time left after step {t}"));
        }
    }
    // The limit: the final state has no time left, the next episode all of it.
    stop_steps(&mut env, &mut out, 1);
    assert!(out.truncated[0]);
    assert_eq!((out.final_state[s - 1], out.state[s - 1], out.obs[18]), (0.0, 1.0, 1.0));
    assert!(env.info().limit_ends_task, "CN's limit is part of its task");
}

#[test]
fn occupancy_and_rank_one_hots_follow_each_observations_landmark_order_and_the_states_index_order() {
    let cfg = CnConfig {
        obs_occupancy: true,
        obs_rank: true,
        state_occupancy: true,
        obs_time: true,
        obs_order: ObsOrder::Nearest,
        ..config(3, CnActions::Continuous, OnSolved::Bonus)
    };
    let (mut env, mut out) = env_with(cfg, 1);
    let (d, s) = (env.info().obs_dim, env.info().state_dim);
    // 20 geometric entries, 3 landmarks x 4 occupancy classes, 3 x 4 rank classes, the time
    // left; the state adds the 12 occupancy entries once more before its time left.
    assert_eq!((d, s), (20 + 12 + 12 + 1, 6 * 45 + 12 + 1));
    let landmarks = [-0.6, 0.0, 0.0, 0.0, 0.6, 0.0];
    // Landmark 0 double, landmark 1 single, landmark 2 crowded (three agents).
    let agents = [-0.6, 0.0, -0.55, 0.02, 0.03, -0.04, 0.6, 0.0, 0.62, 0.0, 0.6, 0.05];
    env.set_state(0, &agents, &[0.0; 12], &landmarks).unwrap();
    env.observe(&mut out).unwrap();
    let (empty, single, double, crowded) = ([1., 0., 0., 0.], [0., 1., 0., 0.], [0., 0., 1., 0.], [0., 0., 0., 1.]);
    // Agent 2 sits on landmark 1; landmark 2 (0.57 away) is nearer to it than landmark 0 (0.63).
    let agent2 = &out.obs[2 * d..3 * d];
    assert_eq!(&agent2[20..32], &[single, crowded, double].concat()[..], "agent 2: nearest first");
    // Nobody is nearer to landmark 1 than agent 2; three agents are to landmark 2, two to landmark 0.
    let (zero, three) = (empty, crowded);
    assert_eq!(&agent2[32..44], &[zero, three, double].concat()[..], "agent 2's ranks: nearest first");
    assert_eq!(agent2[44], 1.0, "then the time left");
    // Agent 0 sits on landmark 0: then landmark 1, then landmark 2.
    assert_eq!(&out.obs[20..32], &[double, single, crowded].concat()[..], "agent 0: nearest first");
    // Agent 0's ranks: first at landmark 0; agents 1 and 2 nearer to landmark 1 (agent 3, as far
    // as agent 0, is not nearer); five nearer to landmark 2.
    assert_eq!(&out.obs[32..44], &[zero, double, three].concat()[..], "agent 0's ranks");
    assert_eq!(&out.state[6 * d..6 * d + 12], &[double, single, crowded].concat()[..], "the state: index order");
    assert_eq!(out.state[s - 1], 1.0, "the state still ends with the time left");

    // Everyone leaves: every landmark empty, in the observations and in the state.
    let away = [0.9, 0.9, 0.9, -0.9, -0.9, 0.9, -0.9, -0.9, 0.3, 0.3, 0.3, -0.3];
    env.set_state(0, &away, &[0.0; 12], &landmarks).unwrap();
    env.observe(&mut out).unwrap();
    let all_empty = [empty, empty, empty].concat();
    for i in 0..6 {
        assert_eq!(&out.obs[i * d + 20..i * d + 32], &all_empty[..], "agent {i}");
    }
    assert_eq!(&out.state[6 * d..6 * d + 12], &all_empty[..]);
    // Off (the default), neither the observation nor the state has them.
    // The ranks follow the positions: agent 0's nearest landmark is now landmark 2, to which
    // agents 4 and 5 are nearer (agent 1, at (0.9, -0.9), is as far).
    assert_eq!(&out.obs[32..36], &double[..], "agent 0's rank at its nearest landmark");
    let plain = config(3, CnActions::Continuous, OnSolved::Bonus).info();
    assert_eq!((plain.obs_dim, plain.state_dim), (20, 6 * 20 + 1));
}

fn random_discrete(rng: &mut u64, len: usize) -> Vec<i64> {
    (0..len)
        .map(|_| {
            *rng = rng.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((*rng >> 33) % 5) as i64
        })
        .collect()
}

/// Obs, rewards, dones and episodes of `steps` random steps.
fn trajectory(seed: u64, num_envs: usize, first_index: u64, steps: usize) -> Vec<(StepBuffers, Vec<i64>)> {
    let cfg = config(2, CnActions::Discrete, OnSolved::Bonus);
    let mut env = CnVecEnv::with_first_index(cfg, num_envs, seed, first_index, Stream::Env).unwrap();
    let mut out = StepBuffers::new(env.info(), num_envs);
    env.reset(&mut out).unwrap();
    let mut actions_rng = 5u64;
    let mut frames = vec![(out.clone(), vec![])];
    for _ in 0..steps {
        let actions = random_discrete(&mut actions_rng, num_envs * 4);
        env.step(Actions::Discrete(&actions), &mut out).unwrap();
        frames.push((out.clone(), actions));
    }
    frames
}

#[test]
fn the_same_seed_gives_the_same_trajectory() {
    let a = trajectory(3, 4, 0, 60);
    assert_eq!(a, trajectory(3, 4, 0, 60));
    let b = trajectory(4, 4, 0, 60);
    assert_ne!(a[0].0.obs, b[0].0.obs, "another seed starts elsewhere");
    assert!(a.iter().any(|(out, _)| !out.episodes.is_empty()), "the trajectory crosses an episode end");
}

#[test]
fn batched_stepping_equals_stepping_each_environment_alone() {
    // The same actions per environment: the batch draws them for 3 envs; alone, env e gets its slice.
    let batch = trajectory(9, 3, 0, 60);
    let cfg = config(2, CnActions::Discrete, OnSolved::Bonus);
    for e in 0..3 {
        let mut env = CnVecEnv::with_first_index(cfg.clone(), 1, 9, e as u64, Stream::Env).unwrap();
        let mut out = StepBuffers::new(env.info(), 1);
        env.reset(&mut out).unwrap();
        let (n, d) = (4, env.info().obs_dim);
        for (t, (batch_out, actions)) in batch.iter().enumerate() {
            if t > 0 {
                env.step(Actions::Discrete(&actions[e * n..(e + 1) * n]), &mut out).unwrap();
            }
            assert_eq!(out.obs, batch_out.obs[e * n * d..(e + 1) * n * d], "obs of env {e} at step {t}");
            assert_eq!(out.reward, batch_out.reward[e * n..(e + 1) * n], "reward of env {e} at step {t}");
            assert_eq!(out.terminated[0], batch_out.terminated[e]);
            assert_eq!(out.truncated[0], batch_out.truncated[e]);
            let mine: Vec<_> = batch_out.episodes.iter().filter(|ep| ep.env_index == e).collect();
            assert_eq!(out.episodes.len(), mine.len());
            for (alone, batched) in out.episodes.iter().zip(mine) {
                assert_eq!(
                    (alone.episode_return, alone.end_step, alone.length),
                    (batched.episode_return, batched.end_step, batched.length)
                );
            }
        }
    }
}

#[test]
fn invalid_actions_are_errors_that_change_nothing() {
    let (mut env, mut out) = env_with(config(2, CnActions::Discrete, OnSolved::Bonus), 2);
    let (mut reference, mut ref_out) = env_with(config(2, CnActions::Discrete, OnSolved::Bonus), 2);
    let bad: [(&[i64], &str); 3] = [
        (&[0, 1, 2, 3, 4, 5, 0, 0], "discrete action 5 of agent 1 in env 1 is out of range"),
        (&[0, -1, 2, 3, 4, 0, 0, 0], "discrete action -1 of agent 1 in env 0 is out of range"),
        (&[0, 1, 2], "action buffer has 3 entries"),
    ];
    for (actions, message) in bad {
        let err = env.step(Actions::Discrete(actions), &mut out).unwrap_err().to_string();
        assert!(err.contains(message), "{err}");
    }
    let err = env.step(Actions::Continuous(&[0.0; 16]), &mut out).unwrap_err().to_string();
    assert!(err.contains("continuous actions given"), "{err}");
    let good = [0, 1, 2, 3, 4, 0, 1, 2];
    env.step(Actions::Discrete(&good), &mut out).unwrap();
    reference.step(Actions::Discrete(&good), &mut ref_out).unwrap();
    assert_eq!(out, ref_out, "the rejected actions left no trace");

    let (mut env, mut out) = env_with(config(2, CnActions::Continuous, OnSolved::Bonus), 1);
    for value in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
        let mut actions = [0.5f32; 8];
        actions[5] = value;
        let err = env.step(Actions::Continuous(&actions), &mut out).unwrap_err().to_string();
        assert!(err.contains("continuous action of agent 2 in env 0") && err.contains("finite"), "{err}");
    }
}

#[test]
fn buffers_of_the_wrong_shape_are_refused() {
    let (mut env, _) = env_with(config(2, CnActions::Discrete, OnSolved::Bonus), 2);
    let mut wrong = StepBuffers::new(env.info(), 3);
    let err = env.reset(&mut wrong).unwrap_err().to_string();
    assert!(err.contains("StepBuffers::new"), "{err}");
}
