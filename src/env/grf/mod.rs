//! Google Research Football as a [`VecEnv`]: E gfootball engines spread over W worker processes
//! (or run in this process), each engine seeded per episode from the run seed.
//!
//! - Observations: each controlled player's `simple115v2` vector (115 floats).
//! - Global state for the critic: the part of `simple115v2` that every player shares, i.e. all
//!   of it but the active-player one-hot (entries 97..108): 104 floats. The players' vectors
//!   differ only in that one-hot, so concatenating them (the CN choice) would repeat the same
//!   104 numbers N times; marlbenchmark/on-policy gives its critic each agent's own vector, which
//!   suits a per-agent value, while ours is one value per environment.
//! - Reward: the team reward, the sum of the controlled players' `scoring,checkpoints` rewards,
//!   written into every player's slot (the [`VecEnv`] convention).
//! - An episode ends on a goal, a lost ball or possession, or at the engine's 400 steps. Only the
//!   last is a truncation (the value is bootstrapped there): the simple115v2 observation carries
//!   no clock, so to the policy that cut is not part of the task.
//! - A worker that dies or hangs is replaced; the episodes it held are dropped (counted in
//!   [`GrfVecEnv::health`], never reported as episodes), and those environments start afresh.

pub mod batch;
pub mod pool;
pub mod protocol;
pub mod worker;

use std::ops::Range;

use anyhow::{bail, Result};

use crate::env::{
    check_action_shape, check_buffers, ActionSpace, Actions, EnvInfo, EpisodeStats, Health, Score, StepBuffers, VecEnv,
};
use crate::python::engine::{ACTIONS, OBS_DIM};
use crate::scenario::GrfConfig;
use crate::seeding::{self, Stream};
use batch::{BatchStep, EngineBatch};
use pool::{Outcome, PoolOptions, WorkerPool};
use protocol::{Reply, Request};

/// The active-player one-hot of simple115v2, left out of the global state.
const ACTIVE_PLAYER: Range<usize> = 97..108;
pub const STATE_DIM: usize = OBS_DIM - (ACTIVE_PLAYER.end - ACTIVE_PLAYER.start);

/// The shapes of a GRF scenario.
pub fn info(config: &GrfConfig) -> EnvInfo {
    EnvInfo {
        n_agents: config.controlled_players,
        obs_dim: OBS_DIM,
        state_dim: STATE_DIM,
        action_space: ActionSpace::Discrete { n: ACTIONS },
        episode_limit: config.episode_limit,
        // The engine's clock is not in simple115v2: the 400-step limit cuts an episode.
        limit_ends_task: false,
    }
}

/// Writes the global state (see the module notes) of one environment from its first player's
/// observation.
pub fn global_state(first_player_obs: &[f32], state: &mut [f32]) {
    let (head, tail) = state.split_at_mut(ACTIVE_PLAYER.start);
    head.copy_from_slice(&first_player_obs[..ACTIVE_PLAYER.start]);
    tail.copy_from_slice(&first_player_obs[ACTIVE_PLAYER.end..OBS_DIM]);
}

/// Where the engines run.
#[derive(Clone, Debug)]
pub enum Placement {
    /// In this process, one after another (no parallelism; for evaluation of a few episodes,
    /// tests and the bridge benchmark).
    InProcess,
    /// In `workers` worker processes, the environments split as evenly as possible.
    Workers { workers: usize, options: PoolOptions },
}

impl Placement {
    /// The default: four workers per core (at most one per environment). A worker steps its
    /// environments one after another and an engine reset costs 5 to 10 steps; with several
    /// workers per core some are always ready to run while others wait for their next actions
    /// (the runner acts on the ones that have answered); `docs/benchmarks.md` has the figures.
    pub fn oversubscribed(options: PoolOptions) -> Placement {
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        Placement::Workers { workers: 4 * cores, options }
    }
}

enum Backend {
    InProcess(EngineBatch),
    Workers { pool: WorkerPool, ranges: Vec<Range<usize>> },
}

pub struct GrfVecEnv {
    info: EnvInfo,
    backend: Backend,
    /// Per environment: the seed of its stream, and how many episodes it has started.
    env_seeds: Vec<u64>,
    episodes_started: Vec<u64>,
    episode_return: Vec<f64>,
    episode_length: Vec<usize>,
    score: Vec<Score>,
    health: Health,
    /// The last error a lost worker reported, for the log.
    last_loss: Option<String>,
    /// Per worker, how many times in a row it was lost (a good reply sets it back to 0).
    losses_in_a_row: Vec<u32>,
    /// Outcomes not yet taken by `receive`: in-process parts run as they are sent, and a worker
    /// that cannot be written to is lost at once.
    settled: Vec<(usize, Outcome)>,
}

impl GrfVecEnv {
    /// `num_envs` environments of `config`; environment `i`'s episodes are seeded from the
    /// stream `(seed, stream, i)`.
    pub fn new(
        config: &GrfConfig,
        num_envs: usize,
        seed: u64,
        stream: Stream,
        placement: Placement,
    ) -> Result<GrfVecEnv> {
        config.validate()?;
        if num_envs == 0 {
            bail!("a GRF batch needs at least one environment");
        }
        let backend = match placement {
            Placement::InProcess => Backend::InProcess(EngineBatch::new(config, num_envs)?),
            Placement::Workers { workers, options } => {
                let ranges = split(num_envs, workers.clamp(1, num_envs));
                let sizes: Vec<usize> = ranges.iter().map(|r| r.len()).collect();
                Backend::Workers { pool: WorkerPool::start(config, &sizes, options)?, ranges }
            }
        };
        Ok(GrfVecEnv {
            info: info(config),
            backend,
            env_seeds: (0..num_envs as u64).map(|i| seeding::derive_seed(seed, stream, i)).collect(),
            episodes_started: vec![0; num_envs],
            episode_return: vec![0.0; num_envs],
            episode_length: vec![0; num_envs],
            score: vec![Score::default(); num_envs],
            health: Health::default(),
            last_loss: None,
            losses_in_a_row: Vec::new(),
            settled: Vec::new(),
        })
    }

    /// What the last lost worker died of.
    pub fn last_loss(&self) -> Option<&str> {
        self.last_loss.as_deref()
    }

    /// Worker process ids (empty in-process).
    pub fn worker_pids(&self) -> Vec<u32> {
        match &self.backend {
            Backend::InProcess(_) => Vec::new(),
            Backend::Workers { pool, .. } => pool.pids(),
        }
    }

    /// The seed for the next episode of environment `e` (advancing its count).
    fn next_seed(&mut self, e: usize) -> u64 {
        self.episodes_started[e] += 1;
        seeding::episode_seed(self.env_seeds[e], self.episodes_started[e] - 1)
    }

    fn begin_episode(&mut self, e: usize) {
        self.episode_return[e] = 0.0;
        self.episode_length[e] = 0;
        self.score[e] = Score::default();
    }

    /// The seeds each environment will start its next episode from if this step ends it (the
    /// count advances only for those that do end).
    fn peek_seeds(&self, range: Range<usize>) -> Vec<u64> {
        range.map(|e| seeding::episode_seed(self.env_seeds[e], self.episodes_started[e])).collect()
    }

    fn reset_seeds(&mut self, range: Range<usize>) -> Vec<u64> {
        range
            .map(|e| {
                self.begin_episode(e);
                self.next_seed(e)
            })
            .collect()
    }

    /// The environments of each part of the batch (one per worker; all of them in-process).
    fn ranges(&self) -> Vec<Range<usize>> {
        match &self.backend {
            Backend::InProcess(batch) => std::iter::once(0..batch.len()).collect(),
            Backend::Workers { ranges, .. } => ranges.clone(),
        }
    }

    fn range(&self, p: usize) -> Range<usize> {
        match &self.backend {
            Backend::InProcess(batch) => 0..batch.len(),
            Backend::Workers { ranges, .. } => ranges[p].clone(),
        }
    }

    /// Runs `request_of(range)` on every part of the batch and returns each part's outcome,
    /// replacing lost workers (their parts come back reset, marked `lost`).
    fn run(&mut self, request_of: &dyn Fn(&GrfVecEnv, Range<usize>) -> Request) -> Result<Vec<Part>> {
        let ranges = self.ranges();
        let requests: Vec<Option<Request>> = ranges.iter().map(|r| Some(request_of(self, r.clone()))).collect();
        let outcomes: Vec<Option<Outcome>> = match &mut self.backend {
            Backend::InProcess(batch) => {
                let step = batch.serve(requests[0].as_ref().expect("one request"))?;
                vec![Some(Outcome::Done(Reply::Batch(step.clone())))]
            }
            Backend::Workers { pool, .. } => {
                let timeout = match requests[0] {
                    Some(Request::Reset { .. }) => pool.start_timeout(),
                    _ => pool.step_timeout(),
                };
                pool.round(&requests, timeout)
            }
        };
        let mut parts = Vec::with_capacity(ranges.len());
        for (w, outcome) in outcomes.into_iter().enumerate() {
            let Some(outcome) = outcome else { bail!("no outcome for worker {w}") };
            parts.push(self.part(w, outcome)?);
        }
        Ok(parts)
    }

    /// What part `w`'s outcome amounts to; a lost worker is replaced and its environments reset.
    /// What part `w`'s outcome amounts to; a lost worker is replaced and its environments reset,
    /// unless a stop was asked for (the workers died with the process group, and the trainer is
    /// ending) or it was lost too many times in a row.
    fn part(&mut self, w: usize, outcome: Outcome) -> Result<Part> {
        let range = self.range(w);
        if self.losses_in_a_row.len() <= w {
            self.losses_in_a_row.resize(w + 1, 0);
        }
        let outcome = match outcome {
            Outcome::Done(Reply::Batch(step)) if !step.has_shape(range.len(), self.info.n_agents) => {
                let Backend::Workers { pool, .. } = &mut self.backend else {
                    bail!("the engines answered with arrays of the wrong sizes")
                };
                Outcome::Lost(pool.lose(w, "it answered with arrays of the wrong sizes"))
            }
            other => other,
        };
        let (reply, lost) = match outcome {
            Outcome::Done(reply) => {
                self.losses_in_a_row[w] = 0;
                (reply, false)
            }
            Outcome::Lost(why) => {
                if crate::stop::requested().is_some() {
                    return Err(crate::stop::Interrupted.into());
                }
                self.health.restarts += 1;
                self.health.dropped_episodes += range.len() as u64;
                self.losses_in_a_row[w] += 1;
                let seeds = self.reset_seeds(range.clone());
                let Backend::Workers { pool, .. } = &mut self.backend else { unreachable!("only workers are lost") };
                let losses = self.losses_in_a_row[w];
                if losses >= pool.max_consecutive_losses() {
                    bail!("worker {w} was lost {losses} times in a row, the last time: {why}");
                }
                self.last_loss = Some(why);
                (pool.restart(w, seeds)?, true)
            }
        };
        match reply {
            Reply::Batch(step) if step.has_shape(range.len(), self.info.n_agents) => Ok(Part { range, step, lost }),
            Reply::Batch(_) => bail!("worker {w}'s replacement answered with arrays of the wrong sizes"),
            Reply::Failed { message } => bail!("the gfootball engine failed: {message}"),
        }
    }

    /// Writes one part's step into `out` and appends the episodes that ended in it.
    fn absorb(&mut self, Part { range, step, lost }: Part, out: &mut StepBuffers) {
        let n = self.info.n_agents;
        let width = n * OBS_DIM;
        for (k, e) in range.enumerate() {
            let obs = &step.obs[k * width..(k + 1) * width];
            if lost {
                // A lost worker: the step never happened. The episode is cut where the last
                // observation left it (bootstrapped as a truncation), and dropped.
                let state = out.state[e * STATE_DIM..(e + 1) * STATE_DIM].to_vec();
                out.final_state[e * STATE_DIM..(e + 1) * STATE_DIM].copy_from_slice(&state);
                out.reward[e * n..(e + 1) * n].fill(0.0);
                out.terminated[e] = false;
                out.truncated[e] = true;
                self.write_obs(e, obs, out);
                continue;
            }
            let team: f32 = step.reward[k * n..(k + 1) * n].iter().sum();
            out.reward[e * n..(e + 1) * n].fill(team);
            self.episode_return[e] += f64::from(team);
            self.episode_length[e] += 1;
            let score = step.score_reward[k];
            if score > 0.0 {
                self.score[e].goals_for += 1;
            } else if score < 0.0 {
                self.score[e].goals_against += 1;
            }
            let done = step.done[k];
            let truncated = done && self.episode_length[e] >= self.info.episode_limit && score == 0.0;
            out.terminated[e] = done && !truncated;
            out.truncated[e] = truncated;
            if done {
                global_state(
                    &step.final_obs[k * width..(k + 1) * width],
                    &mut out.final_state[e * STATE_DIM..(e + 1) * STATE_DIM],
                );
                out.episodes.push(EpisodeStats {
                    env_index: e,
                    episode_return: self.episode_return[e],
                    length: self.episode_length[e],
                    end_step: self.episode_length[e],
                    success: score > 0.0,
                    score: Some(self.score[e]),
                });
                self.begin_episode(e);
                self.next_seed(e);
            }
            self.write_obs(e, obs, out);
        }
    }

    /// Takes the parts whose steps are done (waiting for one if none is), writes them into
    /// `out` and appends their episodes; returns the parts.
    fn take_done(&mut self, out: &mut StepBuffers) -> Result<Vec<usize>> {
        let mut outcomes = std::mem::take(&mut self.settled);
        if let Backend::Workers { pool, .. } = &mut self.backend {
            outcomes.extend(if outcomes.is_empty() { pool.receive() } else { pool.receive_ready() });
        }
        let mut parts = Vec::with_capacity(outcomes.len());
        for (w, outcome) in outcomes {
            let part = self.part(w, outcome)?;
            self.absorb(part, out);
            parts.push(w);
        }
        out.episodes.sort_by_key(|e| e.env_index);
        Ok(parts)
    }

    /// `actions` for `envs` environments, checked: their shape, and each one of gfootball's.
    fn checked_actions<'a>(&self, envs: usize, actions: Actions<'a>) -> Result<&'a [i64]> {
        check_action_shape(&self.info, envs, actions)?;
        let Actions::Discrete(actions) = actions else { unreachable!("checked: GRF actions are discrete") };
        if let Some(a) = actions.iter().find(|&&a| !(0..ACTIONS as i64).contains(&a)) {
            bail!("action {a} is not one of gfootball's {ACTIONS} actions (0..{ACTIONS})");
        }
        Ok(actions)
    }

    /// Starts a step of part `p` with its environments' actions (already checked).
    fn send_part(&mut self, p: usize, actions: &[i64]) -> Result<()> {
        let request = Request::Step {
            actions: actions.iter().map(|&a| a as u8).collect(),
            next_seeds: self.peek_seeds(self.range(p)),
        };
        match &mut self.backend {
            Backend::InProcess(batch) => {
                let step = batch.serve(&request)?;
                self.settled.push((p, Outcome::Done(Reply::Batch(step.clone()))));
            }
            Backend::Workers { pool, .. } => {
                let timeout = pool.step_timeout();
                if let Some(lost) = pool.send(p, &request, timeout) {
                    self.settled.push((p, lost));
                }
            }
        }
        Ok(())
    }

    fn write_obs(&self, e: usize, obs: &[f32], out: &mut StepBuffers) {
        let width = self.info.n_agents * OBS_DIM;
        out.obs[e * width..(e + 1) * width].copy_from_slice(obs);
        global_state(obs, &mut out.state[e * STATE_DIM..(e + 1) * STATE_DIM]);
    }
}

/// The outcome for one worker's share of the batch.
struct Part {
    range: Range<usize>,
    step: BatchStep,
    /// The worker was lost and replaced: `step` holds the new episodes' first observations.
    lost: bool,
}

/// `n` items in `parts` contiguous ranges whose sizes differ by at most one.
fn split(n: usize, parts: usize) -> Vec<Range<usize>> {
    let mut start = 0;
    (0..parts)
        .map(|p| {
            let len = n / parts + usize::from(p < n % parts);
            start += len;
            start - len..start
        })
        .collect()
}

impl VecEnv for GrfVecEnv {
    fn info(&self) -> &EnvInfo {
        &self.info
    }

    fn num_envs(&self) -> usize {
        self.env_seeds.len()
    }

    fn reset(&mut self, out: &mut StepBuffers) -> Result<()> {
        check_buffers(&self.info, self.num_envs(), out)?;
        let seeds = self.reset_seeds(0..self.num_envs());
        let parts = self.run(&|_, range| Request::Reset { seeds: seeds[range].to_vec() })?;
        let width = self.info.n_agents * OBS_DIM;
        for Part { range, step, .. } in parts {
            for (k, e) in range.enumerate() {
                self.write_obs(e, &step.obs[k * width..(k + 1) * width], out);
            }
        }
        out.reward.fill(0.0);
        out.terminated.fill(false);
        out.truncated.fill(false);
        out.episodes.clear();
        Ok(())
    }

    fn step(&mut self, actions: Actions<'_>, out: &mut StepBuffers) -> Result<()> {
        check_buffers(&self.info, self.num_envs(), out)?;
        // Every action is checked before any part is sent: an invalid one changes nothing.
        let actions = self.checked_actions(self.num_envs(), actions)?;
        let n = self.info.n_agents;
        let ranges = self.ranges();
        for (p, range) in ranges.iter().enumerate() {
            self.send_part(p, &actions[range.start * n..range.end * n])?;
        }
        out.episodes.clear();
        let mut left = ranges.len();
        while left > 0 {
            left -= self.take_done(out)?.len();
        }
        Ok(())
    }

    fn parts(&self) -> Vec<Range<usize>> {
        self.ranges()
    }

    fn send(&mut self, part: usize, actions: Actions<'_>, out: &mut StepBuffers) -> Result<()> {
        check_buffers(&self.info, self.num_envs(), out)?;
        let parts = self.ranges().len();
        if part >= parts {
            bail!("no part {part} in this batch of {parts} parts");
        }
        let awaited = match &self.backend {
            Backend::Workers { pool, .. } => pool.awaits(part),
            Backend::InProcess(_) => false,
        };
        if awaited || self.settled.iter().any(|(p, _)| *p == part) {
            // A second request would step its engines twice and its first reply would be taken
            // for the second's: the batch would no longer know where its episodes stand.
            bail!("part {part} was sent a step before its last one was received; receive it first");
        }
        let actions = self.checked_actions(self.range(part).len(), actions)?;
        self.send_part(part, actions)
    }

    fn receive(&mut self, out: &mut StepBuffers) -> Result<Vec<usize>> {
        out.episodes.clear();
        self.take_done(out)
    }

    fn health(&self) -> Health {
        self.health
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn split_is_even_and_covers_everything() {
        assert_eq!(split(7, 3), vec![0..3, 3..5, 5..7]);
        assert_eq!(split(4, 4), vec![0..1, 1..2, 2..3, 3..4]);
        assert_eq!(split(5, 1), vec![0..5]);
    }

    #[test]
    fn global_state_drops_only_the_active_player_one_hot() {
        let obs: Vec<f32> = (0..OBS_DIM).map(|i| i as f32).collect();
        let mut state = vec![0.0; STATE_DIM];
        global_state(&obs, &mut state);
        assert_eq!(STATE_DIM, 104);
        assert_eq!(state[96], 96.0);
        assert_eq!(state[97], 108.0, "entries 97..108 (the active player) are skipped");
        assert_eq!(state[103], 114.0);
    }
}
