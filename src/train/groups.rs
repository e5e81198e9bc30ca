//! What a run leaves for the pictures of its groups, written at its end (VQ variants):
//! - `embeddings.csv`: the encoder output `z_e` and the group of every agent over the last
//!   `group_window` steps of the last rollout: `step, env, agent, group, z0 .. z{D-1}`;
//! - `codebook.csv`: the entries with how often each was chosen in that window:
//!   `group, used, e0 .. e{D-1}`;
//! - `final_episode/`: one evaluation episode traced step by step (`episodes.csv`,
//!   `summary.csv`, `groups.csv`: positions and groups), as `eval --trace` writes it.

use std::path::Path;

use anyhow::Result;
use tch::{Kind, Tensor};

use super::evaluation::{run_episodes, write_evaluation, EvaluationFiles};
use super::rollout::Rollout;
use super::RunConfig;
use crate::model::policy::Policy;

/// Writes the three group files of a finished run into `dir`.
pub fn save(dir: &Path, run: &RunConfig, policy: &Policy, rollout: &Rollout, step: u64) -> Result<()> {
    let (Some(vq), Some(tokens)) = (&policy.vq, &rollout.tokens) else { return Ok(()) };
    let window = run.train.group_window.clamp(1, rollout.steps) as i64;
    let first = rollout.steps as i64 - window;
    let (b, agents) = ((rollout.envs * rollout.agents) as i64, rollout.agents as i64);
    let q = tch::no_grad(|| vq.forward(&tokens.narrow(0, first, window).flatten(0, 1)));
    let z = Vec::<f32>::try_from(q.z_e.to_kind(Kind::Float).flatten(0, -1))?;
    let index = Vec::<i64>::try_from(&q.index)?;
    let dim = q.z_e.size()[1] as usize;
    let mut text = String::from("step,env,agent,group");
    (0..dim).for_each(|d| text += &format!(",z{d}"));
    text.push('\n');
    for (row, group) in index.iter().enumerate() {
        let (t, slot) = (row as i64 / b, row as i64 % b);
        // The rollout ended at `step`: its step t of the window is that many steps before.
        let at = step as i64 - (window - t);
        text += &format!("{at},{},{},{group}", slot / agents, slot % agents);
        z[row * dim..(row + 1) * dim].iter().for_each(|v| text += &format!(",{v}"));
        text.push('\n');
    }
    crate::io::write_atomic(&dir.join("embeddings.csv"), text.as_bytes())?;

    let codebook: &Tensor = &vq.codebook;
    let entries = codebook.size()[0] as usize;
    let values = Vec::<f32>::try_from(tch::no_grad(|| codebook.detach().flatten(0, -1)))?;
    let mut text = String::from("group,used");
    (0..dim).for_each(|d| text += &format!(",e{d}"));
    text.push('\n');
    for j in 0..entries {
        let used = index.iter().filter(|&&i| i == j as i64).count();
        text += &format!("{j},{used}");
        values[j * dim..(j + 1) * dim].iter().for_each(|v| text += &format!(",{v}"));
        text.push('\n');
    }
    crate::io::write_atomic(&dir.join("codebook.csv"), text.as_bytes())?;

    let config = &run.train;
    let episode = run_episodes(&run.scenario, policy, config, 1, config.eval_greedy, step, true)?;
    let files = EvaluationFiles {
        dir: &dir.join("final_episode"),
        scenario: &run.scenario,
        seed: config.eval_seed,
        step,
        greedy: config.eval_greedy,
    };
    write_evaluation(&files, &episode)?;
    Ok(())
}
