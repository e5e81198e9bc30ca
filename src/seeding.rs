//! All seeding in one place: every random stream of a run is derived from the run seed, the
//! purpose of the stream and an index, so that environment `i` sees the same numbers whether it
//! runs alone, in a batch, or in another worker process.

use rand::SeedableRng;
use rand_pcg::Pcg64Mcg;

/// The generator used for every stream: small, fast, and with a stream that does not change
/// between releases of the crate.
pub type Rng = Pcg64Mcg;

/// What a stream is for; each purpose gets streams independent of the others.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stream {
    /// Environment dynamics and resets, one stream per environment index.
    Env,
    /// Evaluation environments, kept apart from training ones.
    EvalEnv,
    /// Anything a benchmark draws (random actions).
    Bench,
    /// libtorch's generator (action sampling, minibatch order), one stream per run segment.
    Torch,
    /// Training environments of a resumed run segment.
    Resume,
    /// libtorch's generator for sampled evaluation actions (`cos-grf eval`, and a run's own
    /// sampled evaluations), from the evaluation seed: the same evaluation of the same policy
    /// gives the same episodes with the same actions.
    EvalActions,
    /// The replaced groups of `eval --groups shuffle`, apart from the actions' stream, so that
    /// the same episodes are played with the same action noise whatever the groups.
    Groups,
}

impl Stream {
    fn tag(self) -> u64 {
        match self {
            Stream::Env => 0x656e_7600,
            Stream::EvalEnv => 0x6576_616c,
            Stream::Bench => 0x6265_6e63,
            Stream::Torch => 0x746f_7263,
            Stream::Resume => 0x7265_7375,
            Stream::EvalActions => 0x6576_6163,
            Stream::Groups => 0x6772_6f75,
        }
    }
}

/// SplitMix64's finaliser: a bijection on u64 that spreads nearby inputs far apart.
fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// The 64-bit seed of stream `(purpose, index)` of the run seeded with `run_seed`.
pub fn derive_seed(run_seed: u64, purpose: Stream, index: u64) -> u64 {
    mix(mix(mix(run_seed) ^ purpose.tag()) ^ index)
}

/// The seed of episode `episode` of the environment whose stream seed is `env_seed` (engines
/// that are seeded per episode, such as gfootball, take one of these at every reset).
pub fn episode_seed(env_seed: u64, episode: u64) -> u64 {
    mix(mix(env_seed) ^ episode)
}

/// A generator for stream `(purpose, index)` of the run seeded with `run_seed`.
pub fn rng(run_seed: u64, purpose: Stream, index: u64) -> Rng {
    Rng::seed_from_u64(derive_seed(run_seed, purpose, index))
}

/// Seeds libtorch's generators (every device's) with stream `(purpose, index)`.
pub fn seed_torch(run_seed: u64, purpose: Stream, index: u64) {
    tch::manual_seed(derive_seed(run_seed, purpose, index) as i64);
}

/// Runs `f` on the sampled-action stream of `cos-grf eval` with `eval_seed`, so that a run's own
/// sampled evaluation of a checkpoint is the one `cos-grf eval --checkpoint` makes of it. libtorch
/// cannot hand back its generator's state, so the interrupted stream goes on from a seed drawn
/// from it before: what follows is still a function of the run's seed alone.
pub fn on_eval_actions<T>(eval_seed: u64, f: impl FnOnce() -> T) -> T {
    let resume = tch::Tensor::randint(i64::MAX, [1], (tch::Kind::Int64, tch::Device::Cpu)).int64_value(&[0]);
    seed_torch(eval_seed, Stream::EvalActions, 0);
    let out = f();
    tch::manual_seed(resume);
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::RngExt;

    #[test]
    fn streams_are_deterministic_and_distinct() {
        let draw = |seed, purpose, index| rng(seed, purpose, index).random::<u64>();
        assert_eq!(draw(7, Stream::Env, 3), draw(7, Stream::Env, 3));
        let mut seen = std::collections::HashSet::new();
        for seed in 0..4 {
            for purpose in
                [Stream::Env, Stream::EvalEnv, Stream::Bench, Stream::Torch, Stream::Resume, Stream::EvalActions]
            {
                for index in 0..64 {
                    assert!(seen.insert(draw(seed, purpose, index)), "stream collision");
                }
            }
        }
    }
}
