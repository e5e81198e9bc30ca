//! The GRF bridge on the real gfootball engine: shapes, per-player rewards, how episodes end,
//! seeding, workers that die or hang, and a short training run that `eval` loads.

mod common;

use std::path::PathBuf;
use std::time::Duration;

use common::alive;
use cos_grf::algo::Acting;
use cos_grf::config::TrainConfig;
use cos_grf::env::grf::{pool::PoolOptions, GrfVecEnv, Placement, STATE_DIM};
use cos_grf::env::{Actions, EpisodeStats, StepBuffers, VecEnv};
use cos_grf::python::engine::{Engine, OBS_DIM};
use cos_grf::scenario::{EnvConfig, GrfConfig, Scenario};
use cos_grf::seeding::Stream;

// gfootball's default action set.
const IDLE: i64 = 0;
const LEFT: i64 = 1;
const RIGHT: i64 = 5;
const SHOT: i64 = 12;

fn grf(name: &str) -> GrfConfig {
    match Scenario::load(name).unwrap().env {
        EnvConfig::Grf(grf) => grf,
        EnvConfig::Cn(_) => panic!("{name} is a GRF scenario"),
    }
}

/// libtorch's random generator is one per process and tests run on parallel threads: a test that
/// seeds it and relies on what it draws (weights, sampled actions) holds this, and so does any
/// other test that draws from it meanwhile.
static LIBTORCH_GENERATOR: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn workers(n: usize, step_timeout: Duration) -> Placement {
    let options =
        PoolOptions { exe: Some(PathBuf::from(env!("CARGO_BIN_EXE_cos-grf"))), step_timeout, ..PoolOptions::default() };
    Placement::Workers { workers: n, options }
}

type Ended = (EpisodeStats, bool, bool);

/// Steps `env` with every player of every environment doing `action(t)` (t: the step within
/// its episode) until `episodes` episodes have ended; returns them with their end flags.
fn play(env: &mut GrfVecEnv, episodes: usize, action: impl Fn(usize) -> i64) -> Vec<Ended> {
    play_until(env, episodes, action, |_| false)
}

/// As [`play`], stopping early once `enough` says so of the episodes so far.
fn play_until(
    env: &mut GrfVecEnv,
    episodes: usize,
    action: impl Fn(usize) -> i64,
    enough: impl Fn(&[Ended]) -> bool,
) -> Vec<Ended> {
    let (info, envs) = (env.info().clone(), env.num_envs());
    let mut out = StepBuffers::new(&info, envs);
    env.reset(&mut out).unwrap();
    let mut t = vec![0usize; envs];
    let mut ended = Vec::new();
    while ended.len() < episodes && !enough(&ended) {
        let actions: Vec<i64> = (0..envs * info.n_agents).map(|row| action(t[row / info.n_agents])).collect();
        // Cleared every step, so a final state seen below was written by this step.
        out.final_state.fill(0.0);
        env.step(Actions::Discrete(&actions), &mut out).unwrap();
        for (e, t) in t.iter_mut().enumerate() {
            *t = if out.done(e) { 0 } else { *t + 1 };
        }
        for ep in &out.episodes {
            let e = ep.env_index;
            assert!(out.terminated[e] != out.truncated[e], "an episode ends one way");
            if out.truncated[e] {
                let final_state = &out.final_state[e * STATE_DIM..(e + 1) * STATE_DIM];
                assert!(final_state.iter().any(|&x| x != 0.0), "a truncated episode keeps its final state");
            }
            ended.push((*ep, out.terminated[e], out.truncated[e]));
        }
    }
    ended
}

#[test]
fn observations_and_per_player_rewards_have_the_engine_shapes() {
    for (name, players) in [("3vs1", 3), ("counterattack_easy", 4)] {
        let config = grf(name);
        let mut engine = Engine::new(&config, None).unwrap();
        let mut obs = vec![0.0; players * OBS_DIM];
        let mut reward = vec![0.0; players];
        engine.reset(1, &mut obs).unwrap();
        for p in 0..players {
            let o = &obs[p * OBS_DIM..(p + 1) * OBS_DIM];
            assert!(o[..22].iter().all(|x| (-1.05..=1.05).contains(x)), "{name}: left team positions");
            let active: f32 = o[97..108].iter().sum();
            assert_eq!(active, 1.0, "{name}: one active player in each observation");
        }
        // The three players' vectors differ in the active-player one-hot only.
        assert_eq!(obs[..97], obs[OBS_DIM..OBS_DIM + 97]);
        assert_ne!(obs[97..108], obs[OBS_DIM + 97..OBS_DIM + 108]);
        // Checkpoint rewards are per player: paid to the one that owns the ball, in 0.1 steps.
        let mut uneven = false;
        for _ in 0..30 {
            let step = engine.step(&vec![RIGHT; players], &mut obs, &mut reward).unwrap();
            for r in &reward {
                assert!((r * 10.0 - (r * 10.0).round()).abs() < 1e-4, "{name}: reward {r} is not a multiple of 0.1");
            }
            uneven |= reward.iter().any(|&r| r != reward[0]);
            if step.done {
                break;
            }
        }
        assert!(uneven, "{name}: some step paid one player and not the others");
    }
    let mut engine = Engine::new(&grf("3vs1"), None).unwrap();
    let mut obs = vec![0.0; 3 * OBS_DIM];
    let err = engine.step(&[0, 19, 0], &mut obs, &mut [0.0; 3]).unwrap_err().to_string();
    assert!(err.contains("action 19"), "{err}");
}

#[test]
fn a_goal_a_lost_ball_and_the_step_limit_end_episodes_as_the_engine_says() {
    let config = grf("3vs1");
    let mut env = GrfVecEnv::new(&config, 1, 0, Stream::Env, Placement::InProcess).unwrap();
    assert_eq!(env.info().state_dim, STATE_DIM);

    // A goal: gfootball's empty-goal academy (one player, the ball at his feet), shooting.
    let empty_goal =
        GrfConfig { engine_scenario: "academy_empty_goal_close".into(), controlled_players: 1, ..config.clone() };
    let mut shooting = GrfVecEnv::new(&empty_goal, 1, 0, Stream::Env, Placement::InProcess).unwrap();
    for (ep, terminated, truncated) in play(&mut shooting, 2, |t| if t < 3 { SHOT } else { IDLE }) {
        assert!(terminated && !truncated && ep.success && ep.length < 20, "{ep:?}");
        assert_eq!((ep.score.unwrap().goals_for, ep.score.unwrap().goals_against), (1, 0));
        // 1 for the goal, and the checkpoints not yet claimed (all 10 of them) paid at once.
        assert!((ep.episode_return - 2.0).abs() < 1e-5, "{}", ep.episode_return);
    }

    // Running right with the ball loses it (out of play or to the keeper) without a goal.
    let lost = play(&mut env, 2, |_| RIGHT);
    for (ep, terminated, truncated) in &lost {
        assert!(*terminated && !truncated && ep.length < 401 && !ep.success, "{ep:?}");
        assert_eq!(ep.score.unwrap().goals_for, 0);
    }

    // Running left towards our own goal ends in an own goal: a goal against.
    let own = play(&mut env, 1, |_| LEFT);
    let (ep, terminated, _) = &own[0];
    assert!(*terminated && !ep.success);
    assert_eq!((ep.score.unwrap().goals_for, ep.score.unwrap().goals_against), (0, 1));

    // Standing still: in some episodes the defence never takes the ball (the engine's team
    // processing order, drawn from the seed, decides), and the 400-step duration (401 step()
    // calls) ends them: a truncation, bootstrapped.
    let idle = play_until(&mut env, 16, |_| IDLE, |ended| ended.iter().any(|e| e.2));
    let timed_out: Vec<_> = idle.iter().filter(|(_, _, truncated)| *truncated).collect();
    assert!(!timed_out.is_empty(), "{idle:?}");
    for (ep, terminated, _) in timed_out {
        assert!(!terminated);
        assert_eq!(ep.length, 401);
    }
}

#[test]
fn seeded_resets_repeat_and_other_seeds_differ() {
    let config = grf("3vs1");
    let trajectory = |seed: u64| -> Vec<f32> {
        let mut env = GrfVecEnv::new(&config, 2, seed, Stream::Env, Placement::InProcess).unwrap();
        let mut out = StepBuffers::new(env.info(), 2);
        env.reset(&mut out).unwrap();
        let mut seen = out.obs.clone();
        for t in 0..40 {
            let actions: Vec<i64> = (0..6).map(|k| ((t * 7 + k * 3) % 19) as i64).collect();
            env.step(Actions::Discrete(&actions), &mut out).unwrap();
            seen.extend_from_slice(&out.obs);
        }
        seen
    };
    let a = trajectory(3);
    assert_eq!(a, trajectory(3), "the same seed and actions give the same observations");
    assert_ne!(a, trajectory(4));
}

#[test]
fn a_killed_or_hung_worker_is_replaced_and_the_rollout_completes() {
    let config = grf("3vs1");
    // The hang timeout is generous: a healthy worker on a loaded machine must never reach it.
    let env = GrfVecEnv::new(&config, 4, 0, Stream::Env, workers(2, Duration::from_secs(10))).unwrap();
    let first = env.worker_pids();
    assert_eq!(first.len(), 2);

    // Worker 0 (environments 0 and 1) is killed (SIGKILL) after 5 steps; the next step finds
    // it gone: its episodes are cut as truncations at their last state and dropped (no episode
    // reported), the other worker's go on, and a fresh worker takes their place.
    let mut env = env;
    let mut out = StepBuffers::new(env.info(), 4);
    env.reset(&mut out).unwrap();
    for _ in 0..5 {
        env.step(Actions::Discrete(&[IDLE; 12]), &mut out).unwrap();
    }
    let last_state = out.state.clone();
    // SAFETY: sending a signal to a child process id.
    unsafe { libc::kill(first[0] as i32, libc::SIGKILL) };
    while alive(first[0]) {
        std::thread::sleep(Duration::from_millis(10));
    }
    env.step(Actions::Discrete(&[IDLE; 12]), &mut out).unwrap();
    assert!(out.truncated[0] && out.truncated[1] && !out.terminated[0] && !out.terminated[1], "{:?}", out.truncated);
    assert!(!out.truncated[2] && !out.truncated[3], "the other worker's episodes go on");
    assert_eq!(out.final_state[..2 * STATE_DIM], last_state[..2 * STATE_DIM], "cut where the last state left them");
    assert!(out.episodes.iter().all(|ep| ep.env_index >= 2), "no stats of a dropped episode: {:?}", out.episodes);
    let health = env.health();
    assert_eq!((health.restarts, health.dropped_episodes), (1, 2), "{:?}", env.last_loss());
    assert!(env.last_loss().unwrap().contains("signal: 9"), "{:?}", env.last_loss());
    let second = env.worker_pids();
    assert_ne!(second[0], first[0]);
    assert_eq!(second[1], first[1]);
    assert!(!alive(first[0]), "the killed worker was reaped");

    // The learner's rollout over the replaced worker completes.
    let _generator = LIBTORCH_GENERATOR.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
    let train = TrainConfig { rollout_length: 20, ..TrainConfig::default() };
    let learner = cos_grf::train::Learner::new(env.info(), &train, tch::Device::Cpu).unwrap();
    let mut runner = cos_grf::train::rollout::Runner::new(env, learner.actor(), 1).unwrap();
    let (rollout, _) = runner.collect(learner.actor(), 20, Acting::default(), None, true, None).unwrap();
    assert_eq!(rollout.rewards.len(), 20 * 4, "the rollout completed");
    assert_eq!(runner.env.health().restarts, 1, "healthy workers are not restarted");

    // A worker that stops answering (SIGSTOP) is killed after the timeout and replaced.
    // SAFETY: as above.
    unsafe { libc::kill(second[1] as i32, libc::SIGSTOP) };
    let (rollout, _) = runner.collect(learner.actor(), 20, Acting::default(), None, true, None).unwrap();
    assert_eq!(rollout.rewards.len(), 20 * 4);
    assert_eq!(runner.env.health().restarts, 2);
    assert!(runner.env.last_loss().unwrap().contains("did not answer"), "{:?}", runner.env.last_loss());
    let third = runner.env.worker_pids();

    // A clean shutdown leaves no worker behind.
    drop(runner);
    for pid in first.iter().chain(&second).chain(&third) {
        assert!(!alive(*pid), "worker {pid} outlived its pool");
    }
}

#[test]
fn a_short_3vs1_run_writes_its_folder_and_eval_loads_it() {
    let dir = std::env::temp_dir().join(format!("cos-grf-grf-train-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let bin = env!("CARGO_BIN_EXE_cos-grf");
    let out = std::process::Command::new(bin)
        .args(["train", "3vs1", "--steps", "1600", "--num-envs", "4", "--eval-episodes", "4", "--quiet"])
        .args(["--set", "rollout_length=200", "--set", "workers=2", "--run-dir", dir.to_str().unwrap()])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    assert!(stdout.contains("steps: 1600") && stdout.contains("win rate"), "{stdout}");
    for file in ["config.toml", "train.csv", "eval.csv", "checkpoints/latest.safetensors", "checkpoints/latest.toml"] {
        assert!(dir.join(file).exists(), "{file} missing");
    }
    let train_csv = std::fs::read_to_string(dir.join("train.csv")).unwrap();
    let header = train_csv.lines().next().unwrap();
    assert!(header.contains("goal_diff_mean") && header.contains("worker_restarts"), "{header}");
    assert_eq!(train_csv.lines().count(), 1 + 2, "two updates of 800 steps");

    let csv = dir.join("evaluation").join("episodes.csv");
    let out = std::process::Command::new(bin)
        .args(["eval", "3vs1", "--checkpoint", dir.to_str().unwrap(), "--episodes", "4"])
        .arg("--out")
        .arg(dir.join("evaluation"))
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    assert!(stdout.contains("4 episodes") && stdout.contains("win rate") && stdout.contains("goals for"), "{stdout}");
    let rows = std::fs::read_to_string(&csv).unwrap();
    assert!(
        rows.starts_with("episode,seed,env,env_episode,return,length,end_step,success,goals_for,goals_against"),
        "{rows}"
    );
    assert_eq!(rows.lines().count(), 5);

    for other in ["counterattack_easy", "dcn-4"] {
        let out = std::process::Command::new(bin)
            .args(["eval", other, "--checkpoint", dir.to_str().unwrap(), "--episodes", "4"])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && err.contains("trained on 3vs1"), "{other}: {err}");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_broken_engine_install_names_the_set_up_command() {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_cos-grf"))
        .args(["eval", "3vs1", "--random", "--episodes", "1"])
        .env("COS_GRF_PYTHON", "/nonexistent/.venv/bin/python")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("make setup"), "{err}");
}

#[test]
fn ctrl_c_to_the_whole_group_stops_a_grf_run_with_its_checkpoint_and_no_stray_workers() {
    let dir = std::env::temp_dir().join(format!("cos-grf-grf-stop-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let args = ["3vs1", "--steps", "10000000", "--num-envs", "4", "--quiet", "--set", "rollout_length=200"];
    let args = [&args[..], &["--set", "workers=2", "--set", "eval_interval=100000000"]].concat();
    // The terminal's SIGINT reaches the workers too: they ignore it, the trainer stops them.
    let (out, workers) = common::train_then_signal(&args, &dir, 1, libc::SIGINT, Duration::from_secs(300));
    let step = common::assert_stopped_cleanly(&out, &dir, 130);
    assert_eq!(workers.len(), 2, "two workers were running: {workers:?}");
    assert!(workers.iter().all(|&pid| !alive(pid)), "no worker outlives the trainer: {workers:?}");
    let log = std::fs::read_to_string(dir.join("train.csv")).unwrap();
    assert!(log.lines().skip(1).all(|row| row.ends_with(",0,0")), "no worker counted as lost:\n{log}");
    assert_eq!(step % 800, 0);
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn worker_processes_give_the_trajectory_of_in_process_engines() {
    // The same seed and actions: identical observations, rewards and episode ends whether the
    // engines run in this process or in two workers (the claim `seeding.rs` makes).
    let config = grf("3vs1");
    let trajectory = |placement: Placement| {
        let mut env = GrfVecEnv::new(&config, 2, 7, Stream::Env, placement).unwrap();
        let mut out = StepBuffers::new(env.info(), 2);
        env.reset(&mut out).unwrap();
        let mut frames = vec![(out.obs.clone(), out.reward.clone(), vec![false; 2])];
        let mut rng = 11u64;
        for _ in 0..120 {
            let actions: Vec<i64> = (0..6)
                .map(|_| {
                    rng = rng.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                    ((rng >> 33) % 19) as i64
                })
                .collect();
            env.step(Actions::Discrete(&actions), &mut out).unwrap();
            frames.push((out.obs.clone(), out.reward.clone(), (0..2).map(|e| out.done(e)).collect()));
        }
        frames
    };
    let here = trajectory(Placement::InProcess);
    assert!(here.iter().any(|(_, _, done)| done.iter().any(|&d| d)), "the trajectory crosses an episode end");
    let there = trajectory(workers(2, Duration::from_secs(30)));
    for (t, (a, b)) in here.iter().zip(&there).enumerate() {
        assert!(a == b, "step {t}: in-process and worker engines differ");
    }
}

#[test]
fn asynchronous_workers_collect_the_rollout_of_lockstep_engines() {
    // Three workers of one engine each answer in whatever order the machine makes; the runner
    // acts on each as it answers. The rollout must be the one in-process engines stepped
    // together give: every step stored at its place, every action drawn from its own noise.
    use cos_grf::algo::ppo::policy::Policy;
    use cos_grf::config::Variant;
    use cos_grf::train::rollout::Runner;
    let config = grf("3vs1");
    let info = cos_grf::env::grf::info(&config);
    let train = TrainConfig { variant: Variant::Mappo, ..TrainConfig::default() };
    // The policy's initial weights decide whether an episode ends within the rollout, so they
    // are seeded too, with libtorch's generator held for the whole test.
    let _generator = LIBTORCH_GENERATOR.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
    tch::manual_seed(3);
    let vs = tch::nn::VarStore::new(tch::Device::Cpu);
    let policy = Policy::new(&vs.root(), &info, &train);
    let rollout = |placement: Placement| {
        let env = GrfVecEnv::new(&config, 3, 5, Stream::Env, placement).unwrap();
        let mut runner = Runner::new(env, &policy, 1).unwrap();
        tch::manual_seed(3);
        let (rollout, episodes) = runner.collect(&policy, 80, Acting::default(), None, true, None).unwrap();
        (rollout, episodes.len())
    };
    let (here, ended) = rollout(Placement::InProcess);
    assert!(ended > 0, "the rollout crosses an episode end");
    let (there, ended_there) = rollout(workers(3, Duration::from_secs(30)));
    assert_eq!(ended, ended_there, "the same episodes end");
    // To the bit: the policy acts on the whole batch whichever workers have answered.
    assert_eq!(here.actions, there.actions, "actions");
    assert_eq!(here.obs, there.obs, "observations");
    assert_eq!(here.rewards, there.rewards, "rewards");
    assert_eq!(here.dones, there.dones, "episode ends");
    assert_eq!(here.hidden, there.hidden, "recurrent states");
    assert_eq!(here.log_probs, there.log_probs, "log-probs");
    assert_eq!(here.values, there.values, "values");
}

#[test]
fn an_evaluation_on_workers_is_the_evaluation_on_in_process_engines() {
    // Every evaluation step takes every worker's answer before the next: a step taken before
    // all had answered sent the slow ones a second request, and their episodes came out of
    // order with the actions (an evaluation on several workers then differed run to run).
    use cos_grf::algo::ppo::policy::Policy;
    use cos_grf::config::Variant;
    use cos_grf::train::rollout::Runner;
    let config = grf("3vs1");
    let info = cos_grf::env::grf::info(&config);
    let train = TrainConfig { variant: Variant::Cos, ..TrainConfig::default() };
    let _generator = LIBTORCH_GENERATOR.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
    tch::manual_seed(3);
    let vs = tch::nn::VarStore::new(tch::Device::Cpu);
    let policy = Policy::new(&vs.root(), &info, &train);
    let evaluate = |placement: Placement, greedy: bool| {
        let env = GrfVecEnv::new(&config, 3, 5, Stream::EvalEnv, placement).unwrap();
        let mut runner = Runner::new(env, &policy, train.vq.context_length as i64).unwrap();
        tch::manual_seed(9);
        runner.evaluate(&policy, 6, Acting { gcp_weight: 1.0, ..Acting::default() }, greedy, None).unwrap()
    };
    for greedy in [true, false] {
        let here = evaluate(Placement::InProcess, greedy);
        let there = evaluate(workers(3, Duration::from_secs(30)), greedy);
        assert_eq!(here.len(), 6);
        assert_eq!(here, there, "greedy {greedy}: the same episodes, step for step");
    }
}

#[test]
fn a_grf_run_repeats_to_the_bit_whatever_order_its_workers_answer_in() {
    // Four workers of one engine each: collection acts on whichever have answered, evaluation
    // waits for all. Two runs of one seed must write the same weights and the same evaluation.
    let bin = env!("CARGO_BIN_EXE_cos-grf");
    let run = |k: usize| {
        let dir = std::env::temp_dir().join(format!("cos-grf-grf-repeat-{}-{k}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let out = std::process::Command::new(bin)
            .args(["train", "3vs1", "--variant", "cos", "--steps", "1600", "--num-envs", "4", "--quiet"])
            .args(["--eval-episodes", "8", "--set", "rollout_length=200", "--set", "workers=4"])
            .args(["--set", "eval_interval=800", "--set", "eval_both=true", "--run-dir", dir.to_str().unwrap()])
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let read = |file: &str| std::fs::read(dir.join(file)).unwrap();
        let got = (read("checkpoints/latest.safetensors"), read("eval.csv"), read("eval_greedy.csv"));
        std::fs::remove_dir_all(&dir).unwrap();
        got
    };
    let (weights, evaluations, greedy) = run(0);
    let (weights_again, evaluations_again, greedy_again) = run(1);
    let evaluations = String::from_utf8(evaluations).unwrap();
    assert_eq!(evaluations.lines().count(), 1 + 2, "two evaluations: {evaluations}");
    assert!(weights == weights_again, "the checkpoints differ");
    assert_eq!(evaluations, String::from_utf8(evaluations_again).unwrap(), "the evaluations differ");
    let greedy = String::from_utf8(greedy).unwrap();
    assert_eq!(greedy.lines().count(), 1 + 2, "two greedy evaluations: {greedy}");
    assert_eq!(greedy, String::from_utf8(greedy_again).unwrap(), "the greedy evaluations differ");
}
