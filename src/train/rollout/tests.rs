use super::*;
use crate::algo::ppo::policy::Policy;
use crate::config::{TrainConfig, Variant};
use crate::env::ActionSpace;
use crate::env::EpisodeStats;
use tch::nn::VarStore;

/// Two environments of one agent whose episodes end on a script: env 0 terminates after 3
/// steps, env 1 is cut at its limit after 5. The state is the step count within the episode.
struct Scripted {
    info: EnvInfo,
    t: [usize; 2],
}

impl Scripted {
    fn new(limit_ends_task: bool) -> Scripted {
        let info = EnvInfo {
            n_agents: 1,
            obs_dim: 2,
            state_dim: 1,
            action_space: ActionSpace::Discrete { n: 2 },
            episode_limit: 5,
            limit_ends_task,
        };
        Scripted { info, t: [0, 0] }
    }
}

impl VecEnv for Scripted {
    fn info(&self) -> &EnvInfo {
        &self.info
    }
    fn num_envs(&self) -> usize {
        2
    }
    fn reset(&mut self, out: &mut StepBuffers) -> Result<()> {
        self.t = [0, 0];
        out.state.fill(0.0);
        Ok(())
    }
    fn step(&mut self, _: Actions<'_>, out: &mut StepBuffers) -> Result<()> {
        out.episodes.clear();
        for e in 0..2 {
            self.t[e] += 1;
            out.reward[e] = 1.0;
            out.terminated[e] = e == 0 && self.t[e] == 3;
            out.truncated[e] = e == 1 && self.t[e] == 5;
            if out.done(e) {
                out.final_state[e] = self.t[e] as f32;
                self.t[e] = 0;
            }
            out.state[e] = self.t[e] as f32;
        }
        Ok(())
    }
}

/// A MAPPO policy whose critic says `value` for every state.
fn constant_critic(info: &EnvInfo, value: f64) -> (VarStore, Policy) {
    let vs = VarStore::new(tch::Device::Cpu);
    let policy = Policy::new(&vs.root(), info, &TrainConfig { variant: Variant::Mappo, ..Default::default() });
    tch::no_grad(|| {
        for (name, mut t) in vs.variables() {
            match name.as_str() {
                "critic.out.weight" => drop(t.fill_(0.0)),
                "critic.out.bias" => drop(t.fill_(value)),
                _ => {}
            }
        }
    });
    (vs, policy)
}

/// The next values of 10 steps of the scripted envs, `[T][E]`.
fn next_values(limit_ends_task: bool, bootstrap_truncated: bool) -> Vec<[f32; 2]> {
    let env = Scripted::new(limit_ends_task);
    let (_vs, policy) = constant_critic(&env.info, 0.5);
    let mut runner = Runner::new(env, &policy, 1).unwrap();
    let (rollout, _) = runner.collect(&policy, 10, Acting::default(), None, bootstrap_truncated, None).unwrap();
    assert_eq!(rollout.values, vec![0.5; 20]);
    rollout.next_values.chunks_exact(2).map(|v| [v[0], v[1]]).collect()
}

#[test]
fn episode_ends_bootstrap_as_their_kind_says() {
    let v = 0.5;
    // Env 0 terminates at steps 3, 6, 9 (indices 2, 5, 8): nothing past a terminal state.
    // Env 1 is cut at steps 5 and 10 (indices 4, 9): V(final state) when bootstrapping.
    let want = |cut: f32| -> Vec<[f32; 2]> {
        (0..10)
            .map(|t| {
                let env0 = if t % 3 == 2 { 0.0 } else { v };
                let env1 = if t % 5 == 4 { cut } else { v };
                [env0, env1]
            })
            .collect()
    };
    assert_eq!(next_values(false, true), want(v), "a cut episode bootstraps from its final state");
    assert_eq!(next_values(false, false), want(0.0), "bootstrap_truncated = false: a cut ends the returns");
    // A limit that is part of the task (CN) ends the returns whatever bootstrap_truncated says.
    assert_eq!(next_values(true, true), want(0.0), "the limit ends the task");
}

#[test]
fn a_cn_episode_at_its_limit_is_not_bootstrapped() {
    // dcn-2 with actions that never solve it: every 25th step ends the episode at its limit.
    let scenario = crate::scenario::Scenario::load("dcn-2").unwrap();
    let env = crate::train::make_env(&scenario, 2, 0, crate::seeding::Stream::Env, &Default::default()).unwrap();
    let (_vs, policy) = constant_critic(env.info(), 2.0);
    let mut runner = Runner::new(env, &policy, 1).unwrap();
    let (rollout, episodes) = runner.collect(&policy, 50, Acting::default(), None, true, None).unwrap();
    let unsolved: Vec<_> = episodes.iter().filter(|e| !e.success).collect();
    assert!(!unsolved.is_empty(), "some episode reaches the limit");
    for (k, (&next, &done)) in rollout.next_values.iter().zip(&rollout.dones).enumerate() {
        let want = if done { 0.0 } else { 2.0 };
        assert_eq!(next, want, "next value at step {} of env {}", k / 2, k % 2);
    }
}

/// CN environments in parts that answer latest-sent-part first, one part at a time: the
/// first part waits until the others have taken every step of the rollout.
struct Starving {
    parts: Vec<crate::env::cn::CnVecEnv>,
    buffers: Vec<StepBuffers>,
    pending: Vec<Option<Vec<i64>>>,
    starts: Vec<usize>,
    info: EnvInfo,
    envs: usize,
}

impl Starving {
    fn new(sizes: &[usize]) -> Starving {
        let scenario = crate::scenario::Scenario::load("dcn-2").unwrap();
        let crate::scenario::EnvConfig::Cn(cn) = scenario.env else { unreachable!("dcn-2 is CN") };
        let mut starts = vec![0];
        for size in sizes {
            starts.push(starts.last().unwrap() + size);
        }
        let parts: Vec<_> = sizes
            .iter()
            .zip(&starts)
            .map(|(&size, &start)| {
                crate::env::cn::CnVecEnv::with_first_index(
                    cn.clone(),
                    size,
                    3,
                    start as u64,
                    crate::seeding::Stream::Env,
                )
                .unwrap()
            })
            .collect();
        let info = parts[0].info().clone();
        let buffers = sizes.iter().map(|&size| StepBuffers::new(&info, size)).collect();
        Starving { pending: vec![None; sizes.len()], buffers, parts, envs: starts.pop().unwrap(), starts, info }
    }

    /// Copies part `p`'s buffers into its rows of `out`.
    fn write(&self, p: usize, out: &mut StepBuffers) {
        let (b, e0) = (&self.buffers[p], self.starts[p]);
        let (n, o, s) = (self.info.n_agents, self.info.obs_dim, self.info.state_dim);
        let rows = b.num_envs;
        out.obs[e0 * n * o..(e0 + rows) * n * o].copy_from_slice(&b.obs);
        out.state[e0 * s..(e0 + rows) * s].copy_from_slice(&b.state);
        out.final_state[e0 * s..(e0 + rows) * s].copy_from_slice(&b.final_state);
        out.reward[e0 * n..(e0 + rows) * n].copy_from_slice(&b.reward);
        out.terminated[e0..e0 + rows].copy_from_slice(&b.terminated);
        out.truncated[e0..e0 + rows].copy_from_slice(&b.truncated);
        out.episodes.extend(b.episodes.iter().map(|ep| EpisodeStats { env_index: ep.env_index + e0, ..*ep }));
    }
}

impl VecEnv for Starving {
    fn info(&self) -> &EnvInfo {
        &self.info
    }
    fn num_envs(&self) -> usize {
        self.envs
    }
    fn reset(&mut self, out: &mut StepBuffers) -> Result<()> {
        out.episodes.clear();
        for p in 0..self.parts.len() {
            self.parts[p].reset(&mut self.buffers[p])?;
            self.write(p, out);
        }
        Ok(())
    }
    fn step(&mut self, _: Actions<'_>, _: &mut StepBuffers) -> Result<()> {
        unreachable!("the runner steps parts")
    }
    fn parts(&self) -> Vec<Range<usize>> {
        self.starts.iter().zip(&self.parts).map(|(&s, p)| s..s + p.num_envs()).collect()
    }
    fn send(&mut self, part: usize, actions: Actions<'_>, _: &mut StepBuffers) -> Result<()> {
        let Actions::Discrete(actions) = actions else { unreachable!("dcn is discrete") };
        assert!(self.pending[part].is_none(), "part {part} was sent twice");
        self.pending[part] = Some(actions.to_vec());
        Ok(())
    }
    fn receive(&mut self, out: &mut StepBuffers) -> Result<Vec<usize>> {
        out.episodes.clear();
        let p = (0..self.parts.len()).rev().find(|&p| self.pending[p].is_some()).expect("a part was sent");
        let actions = self.pending[p].take().unwrap();
        self.parts[p].step(Actions::Discrete(&actions), &mut self.buffers[p])?;
        self.write(p, out);
        Ok(vec![p])
    }
}

/// `envs` dcn-2 environments stepped together, seeded as [`Starving`]'s parts are.
fn lockstep_dcn2(envs: usize) -> crate::env::cn::CnVecEnv {
    let scenario = crate::scenario::Scenario::load("dcn-2").unwrap();
    let crate::scenario::EnvConfig::Cn(cn) = scenario.env else { unreachable!("dcn-2 is CN") };
    crate::env::cn::CnVecEnv::with_first_index(cn, envs, 3, 0, crate::seeding::Stream::Env).unwrap()
}

#[test]
fn an_evaluation_on_parts_that_answer_one_at_a_time_is_the_lockstep_one() {
    // Each evaluation step must take every part's answer before the next: a part sent again
    // before its answer was taken (what half-received steps did) panics in `Starving`.
    for variant in [Variant::Mappo, Variant::Cos] {
        let config = {
            let mut c = TrainConfig { variant, ..Default::default() };
            c.vq.context_length = 2;
            c
        };
        let vs = VarStore::new(tch::Device::Cpu);
        let lockstep = lockstep_dcn2(5);
        tch::manual_seed(5);
        let policy = Policy::new(&vs.root(), lockstep.info(), &config);
        let mut a = Runner::new(lockstep, &policy, 2).unwrap();
        let mut b = Runner::new(Starving::new(&[2, 1, 2]), &policy, 2).unwrap();
        for greedy in [true, false] {
            let acting = Acting { gcp_weight: 1.0, ..Acting::default() };
            tch::manual_seed(7);
            let ours = a.evaluate(&policy, 10, acting, greedy, None).unwrap();
            tch::manual_seed(7);
            let theirs = b.evaluate(&policy, 10, acting, greedy, None).unwrap();
            assert_eq!(ours.len(), 10);
            assert_eq!(ours, theirs, "{} (greedy: {greedy}): the same episodes", variant.name());
            a.reset().unwrap();
            b.reset().unwrap();
        }
    }
}

#[test]
fn parts_that_answer_in_any_order_make_the_lockstep_rollout_to_the_bit() {
    // ROMA and RODE draw roles while acting: from the rollout's noise too.
    for variant in [Variant::Mappo, Variant::Cos, Variant::Roma, Variant::Rode] {
        let lockstep = lockstep_dcn2(5);
        let config = {
            let mut c = TrainConfig { variant, ..Default::default() };
            c.vq.context_length = 2;
            c.rode.role_interval = 2;
            c
        };
        let vs = VarStore::new(tch::Device::Cpu);
        tch::manual_seed(5);
        let family: Box<dyn crate::algo::Family> = if variant == Variant::Rode {
            let family = crate::algo::q::QFamily::new(&vs, lockstep.info(), &config).unwrap();
            let rode = family.actor.agent.rode().unwrap();
            // Until the clustering every action (and every role) has the same value: exact
            // ties that rounding breaks, and differently for batches of different sizes. The
            // order of the parts may only change what the draws do, so the draws must decide.
            rode.cluster(&Tensor::randn(rode.action_repr.size(), (Kind::Float, tch::Device::Cpu)));
            Box::new(family)
        } else {
            crate::algo::new_family(&vs, lockstep.info(), &config).unwrap()
        };
        let policy = family.actor();
        let mut rollouts = Vec::new();
        let mut a = Runner::new(lockstep, policy, 2).unwrap();
        let mut b = Runner::new(Starving::new(&[2, 1, 2]), policy, 2).unwrap();
        for _ in 0..2 {
            tch::manual_seed(11);
            let acting = Acting { gcp_weight: 1.0, epsilon: 0.5, ..Acting::default() };
            let (r, ep_a) = a.collect(policy, 30, acting, None, true, None).unwrap();
            tch::manual_seed(11);
            let (s, ep_b) = b.collect(policy, 30, acting, None, true, None).unwrap();
            let (mut ep_a, mut ep_b) = (ep_a, ep_b);
            ep_a.sort_by_key(|e| (e.env_index, e.length));
            ep_b.sort_by_key(|e| (e.env_index, e.length));
            assert_eq!(ep_a, ep_b, "{}: the same episodes", variant.name());
            rollouts.push((r, s));
        }
        for (r, s) in &rollouts {
            let name = variant.name();
            // To the bit: the networks see the whole batch whichever parts act.
            assert_eq!(r.actions, s.actions, "{name}: actions");
            assert_eq!(r.obs, s.obs, "{name}: observations");
            assert_eq!(r.state, s.state, "{name}: states");
            assert_eq!(r.hidden, s.hidden, "{name}: recurrent states");
            assert_eq!(r.log_probs, s.log_probs, "{name}: log-probs");
            assert_eq!(r.masks, s.masks, "{name}: masks");
            assert_eq!(r.rewards, s.rewards, "{name}: rewards");
            assert_eq!(r.dones, s.dones, "{name}: dones");
            assert_eq!((&r.values, &r.next_values), (&s.values, &s.next_values), "{name}: values");
            assert_eq!(r.group_index, s.group_index, "{name}: groups or roles");
            assert_eq!(r.tokens, s.tokens, "{name}: history tokens");
            assert_eq!(r.group, s.group, "{name}: e^j");
        }
        assert!(rollouts[0].0.dones.iter().any(|&d| d), "some episode ends within the rollouts");
    }
}
