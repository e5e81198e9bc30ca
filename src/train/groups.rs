//! What a run leaves for the pictures of its groups, written at its end (VQ variants, and ROMA's
//! roles, grouped by agent):
//! - `embeddings.csv`: the encoder output `z_e` (ROMA: the role's mean) and the group (ROMA: the
//!   agent) of every agent over the last `group_window` steps of the last rollout:
//!   `step, env, agent, group, z0 .. z{D-1}`;
//! - `codebook.csv`: the entries (ROMA: each agent's mean role) with how often each was chosen
//!   in that window: `group, used, e0 .. e{D-1}`;
//! - RODE instead: `role_actions.csv`, each role's actions (its roles are in the traced episode);
//! - `final_episode/`: one evaluation episode traced step by step (`episodes.csv`,
//!   `summary.csv`, `groups.csv`: positions and groups), as `eval --trace` writes it;
//! - `group_labels.csv` (VQ variants): over a traced evaluation of `eval_episodes` episodes, the
//!   groups against what the agents were doing (`group_measures::group_labels`).

use std::path::Path;

use anyhow::Result;

use super::evaluation::{run_episodes, splits_of, write_evaluation, EvaluationFiles};
use super::group_measures::group_labels;
use super::RunConfig;
use crate::algo::{family::GroupPoints, Actor, Rollout};

/// Writes the group files of a finished run into `dir`.
pub fn save(dir: &Path, run: &RunConfig, policy: &dyn Actor, rollout: &Rollout, step: u64) -> Result<()> {
    match policy.group_points(rollout, run.train.vq.group_window)? {
        Some(points) => write_points(dir, points, rollout, step)?,
        None if policy.chooses_roles() => write_role_spaces(dir, policy)?,
        None => return Ok(()),
    }
    let config = &run.train;
    // With a codebook, a whole evaluation is traced, for its groups against what the agents did.
    let entries = policy.group_count().map(|k| k as usize);
    let traced = if entries.is_some() { config.eval_episodes } else { 1 };
    let episodes = run_episodes(&run.scenario, policy, config, traced, config.eval_greedy, step, true)?;
    let episode = &episodes[..1];
    let files = EvaluationFiles {
        dir: &dir.join("final_episode"),
        scenario: &run.scenario,
        seed: config.eval_seed,
        step,
        greedy: config.eval_greedy,
        entries: None,
    };
    write_evaluation(&files, episode, &splits_of(&run.scenario, episode))?;
    if let Some(labels) = entries.and_then(|k| group_labels(&run.scenario.env, &episodes, k)) {
        super::write_csv(&dir.join("group_labels.csv"), &labels.rows())?;
    }
    Ok(())
}

/// RODE: `role_actions.csv`, each role's actions as the clustering left them (`role, in_use,
/// actions`, the actions by index separated by spaces; every action in every role before it).
fn write_role_spaces(dir: &Path, policy: &dyn Actor) -> Result<()> {
    let mut text = String::from("role,in_use,actions\n");
    for (k, role) in policy.role_spaces()?.iter().enumerate() {
        let actions: Vec<String> = role.actions.iter().map(|a| a.to_string()).collect();
        text += &format!("{k},{},{}\n", role.in_use, actions.join(" "));
    }
    crate::io::write_atomic(&dir.join("role_actions.csv"), text.as_bytes())
}

fn write_points(dir: &Path, points: GroupPoints, rollout: &Rollout, step: u64) -> Result<()> {
    let GroupPoints { z, dim, group, centres, window } = points;
    let (b, agents) = ((rollout.envs * rollout.agents) as i64, rollout.agents as i64);
    let mut text = String::from("step,env,agent,group");
    (0..dim).for_each(|d| text += &format!(",z{d}"));
    text.push('\n');
    for (row, g) in group.iter().enumerate() {
        let (t, slot) = (row as i64 / b, row as i64 % b);
        // The rollout ended at `step`: its step t of the window is that many steps before.
        let at = step as i64 - (window - t);
        text += &format!("{at},{},{},{g}", slot / agents, slot % agents);
        z[row * dim..(row + 1) * dim].iter().for_each(|v| text += &format!(",{v}"));
        text.push('\n');
    }
    crate::io::write_atomic(&dir.join("embeddings.csv"), text.as_bytes())?;

    let mut text = String::from("group,used");
    (0..dim).for_each(|d| text += &format!(",e{d}"));
    text.push('\n');
    for j in 0..centres.len() / dim {
        let used = group.iter().filter(|&&i| i == j as i64).count();
        text += &format!("{j},{used}");
        centres[j * dim..(j + 1) * dim].iter().for_each(|v| text += &format!(",{v}"));
        text.push('\n');
    }
    crate::io::write_atomic(&dir.join("codebook.csv"), text.as_bytes())
}
