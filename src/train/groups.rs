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
use tch::Kind;

use super::evaluation::{run_episodes, splits_of, write_evaluation, EvaluationFiles};
use super::group_measures::group_labels;
use super::RunConfig;
use crate::algo::{ppo::policy::Policy, q::QActor, Actor, Rollout};

/// The points of a run's group picture: one `z` per agent-step of the window, its group, and the
/// marked centres (`entries` of them) with how often each group was chosen.
struct Points {
    z: Vec<f32>,
    dim: usize,
    group: Vec<i64>,
    centres: Vec<f32>,
    window: i64,
}

/// CoS: the encoder output `z_e` of the last `group_window` steps and the codebook entry each
/// chose, the codebook as the centres.
fn vq_points(run: &RunConfig, policy: &dyn Actor, rollout: &Rollout) -> Result<Option<Points>> {
    let vq = policy.as_any().downcast_ref::<Policy>().and_then(|p| p.vq.as_ref());
    let (Some(vq), Some(tokens)) = (vq, &rollout.tokens) else { return Ok(None) };
    let window = run.train.vq.group_window.clamp(1, rollout.steps) as i64;
    let first = rollout.steps as i64 - window;
    let q = tch::no_grad(|| vq.forward(&tokens.narrow(0, first, window).flatten(0, 1)));
    let codebook = tch::no_grad(|| vq.codebook.detach().flatten(0, -1));
    Ok(Some(Points {
        z: Vec::<f32>::try_from(q.z_e.to_kind(Kind::Float).flatten(0, -1))?,
        dim: q.z_e.size()[1] as usize,
        group: Vec::<i64>::try_from(&q.index)?,
        centres: Vec::<f32>::try_from(codebook)?,
        window,
    }))
}

/// ROMA: each agent's role (the mean of its role distribution) over the last `group_window`
/// steps, grouped by agent (roles are continuous: the picture shows whether the agents' roles
/// part), each agent's mean role as its centre. The first step of the rollout is left out: its
/// previous action, an input of the role encoder, belongs to the rollout before.
fn role_points(run: &RunConfig, policy: &dyn Actor, rollout: &Rollout) -> Result<Option<Points>> {
    let Some(agent) = policy.as_any().downcast_ref::<QActor>().map(|q| &q.agent) else { return Ok(None) };
    let Some(roma) = agent.roma() else { return Ok(None) };
    if rollout.steps < 2 {
        return Ok(None);
    }
    let window = run.train.vq.group_window.clamp(1, rollout.steps - 1);
    let (window, first) = (window as i64, (rollout.steps - window) as i64);
    let previous = rollout.actions.narrow(0, first - 1, window);
    let masks = rollout.masks.narrow(0, first, window);
    let inputs = agent.inputs(&rollout.obs.narrow(0, first, window), &previous, &masks);
    let mean = tch::no_grad(|| roma.role(&inputs).mean);
    let (b, n) = (rollout.envs * rollout.agents, rollout.agents as i64);
    let group: Vec<i64> = (0..window as usize * b).map(|row| row as i64 % n).collect();
    let centres = tch::no_grad(|| mean.view([-1, n, roma.shape.latent_dim]).mean_dim(0i64, false, Kind::Float));
    Ok(Some(Points {
        z: Vec::<f32>::try_from(mean.flatten(0, -1))?,
        dim: roma.shape.latent_dim as usize,
        group,
        centres: Vec::<f32>::try_from(centres.flatten(0, -1))?,
        window,
    }))
}

/// Writes the group files of a finished run into `dir`.
pub fn save(dir: &Path, run: &RunConfig, policy: &dyn Actor, rollout: &Rollout, step: u64) -> Result<()> {
    let points = match vq_points(run, policy, rollout)? {
        Some(points) => Some(points),
        None => role_points(run, policy, rollout)?,
    };
    match points {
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
    let Some(rode) = policy.as_any().downcast_ref::<QActor>().and_then(|q| q.agent.rode()) else { return Ok(()) };
    let spaces = tch::no_grad(|| rode.role_spaces.to_device(tch::Device::Cpu));
    let in_use = Vec::<f32>::try_from(&rode.roles_in_use.to_device(tch::Device::Cpu))?;
    let mut text = String::from("role,in_use,actions\n");
    for (k, used) in in_use.iter().enumerate() {
        let row = Vec::<f32>::try_from(spaces.get(k as i64))?;
        let actions: Vec<String> =
            row.iter().enumerate().filter(|(_, &x)| x > 0.5).map(|(a, _)| a.to_string()).collect();
        text += &format!("{k},{},{}\n", *used > 0.5, actions.join(" "));
    }
    crate::io::write_atomic(&dir.join("role_actions.csv"), text.as_bytes())
}

fn write_points(dir: &Path, points: Points, rollout: &Rollout, step: u64) -> Result<()> {
    let Points { z, dim, group, centres, window } = points;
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
