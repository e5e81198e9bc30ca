//! One gfootball environment behind the bridge's `Engine` class. Arrays come back through the
//! buffer protocol and are copied once, straight into the caller's buffers.

use std::path::Path;

use anyhow::{bail, Context, Result};
use pyo3::{buffer::PyBuffer, prelude::*};

use super::{to_error, with_bridge};
use crate::scenario::GrfConfig;

/// Length of a `simple115v2` observation.
pub const OBS_DIM: usize = 115;
/// gfootball's default action set.
pub const ACTIONS: usize = 19;
/// Its actions' names, in order (`gfootball.env.football_action_set.action_set_v1`).
pub const ACTION_NAMES: [&str; ACTIONS] = [
    "idle",
    "left",
    "top_left",
    "top",
    "top_right",
    "right",
    "bottom_right",
    "bottom",
    "bottom_left",
    "long_pass",
    "high_pass",
    "short_pass",
    "shot",
    "sprint",
    "release_direction",
    "release_sprint",
    "sliding",
    "dribble",
    "release_dribble",
];

/// What one engine step reports besides the arrays it wrote.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EngineStep {
    pub done: bool,
    /// +1 for a goal by us, -1 for one against us, 0 otherwise (gfootball's `score_reward`).
    pub score_reward: f32,
}

/// A gfootball environment living in this process's embedded interpreter.
pub struct Engine {
    handle: Py<PyAny>,
    players: usize,
}

impl Engine {
    /// Creates the environment; `dump_dir` asks gfootball to write episode dumps there.
    pub fn new(config: &GrfConfig, dump_dir: Option<&Path>) -> Result<Engine> {
        let dump = dump_dir.map(|d| d.to_string_lossy().into_owned());
        let handle = with_bridge(|_py, bridge| {
            let engine = bridge.getattr("Engine")?.call1((
                &config.engine_scenario,
                config.controlled_players,
                &config.representation,
                &config.rewards,
                dump,
            ))?;
            Ok(engine.unbind())
        })
        .with_context(|| {
            format!(
                "cannot create the gfootball environment {:?} (if gfootball is missing or broken: {})",
                config.engine_scenario,
                super::SETUP_HINT
            )
        })?;
        Ok(Engine { handle, players: config.controlled_players })
    }

    /// Starts an episode from engine seed `seed`, writing the observations `[players, 115]`.
    pub fn reset(&mut self, seed: u64, obs: &mut [f32]) -> Result<()> {
        self.check(obs, None)?;
        // The engine takes a C int; the seed is already a hash, its low bits are as good.
        let seed = seed & 0x7fff_ffff;
        attach(|py| {
            let array = self.handle.bind(py).call_method1("reset", (seed,))?;
            copy_into(py, &array, obs)
        })
    }

    /// Steps with one action index per controlled player, writing the observations and rewards.
    pub fn step(&mut self, actions: &[i64], obs: &mut [f32], reward: &mut [f32]) -> Result<EngineStep> {
        self.check(obs, Some(reward))?;
        if actions.len() != self.players {
            bail!("{} actions for {} controlled players", actions.len(), self.players);
        }
        if let Some(a) = actions.iter().find(|&&a| !(0..ACTIONS as i64).contains(&a)) {
            bail!("action {a} is outside gfootball's 0..{ACTIONS}");
        }
        attach(|py| {
            let out = self.handle.bind(py).call_method1("step", (actions.to_vec(),))?;
            copy_into(py, &out.get_item(0)?, obs)?;
            copy_into(py, &out.get_item(1)?, reward)?;
            Ok(EngineStep { done: out.get_item(2)?.extract()?, score_reward: out.get_item(3)?.extract()? })
        })
    }

    fn check(&self, obs: &[f32], reward: Option<&[f32]>) -> Result<()> {
        if obs.len() != self.players * OBS_DIM || reward.is_some_and(|r| r.len() != self.players) {
            bail!("engine buffers must hold {} observations of {OBS_DIM} and {} rewards", self.players, self.players);
        }
        Ok(())
    }
}

fn attach<R>(f: impl for<'py> FnOnce(Python<'py>) -> PyResult<R>) -> Result<R> {
    Python::attach(|py| f(py).map_err(|e| to_error(py, e)))
}

/// Copies a C-contiguous float32 array of exactly `target.len()` values into `target`.
fn copy_into(py: Python<'_>, array: &Bound<'_, PyAny>, target: &mut [f32]) -> PyResult<()> {
    PyBuffer::<f32>::get(array)?.copy_to_slice(py, target)
}
