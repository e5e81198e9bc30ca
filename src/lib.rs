//! cos-grf: CoS (the consensus-oriented strategy of "Learning to Collaborate by Grouping") and its
//! baselines, trained in Rust on libtorch, on Google Research Football and cooperative navigation.
//!
//! Layout: `env` (the batched environment interface and its implementations), `scenario`
//! (scenario files), `python` (the one crossing into the embedded gfootball engine), `bench`
//! (benchmarks against peers), `device` (CPU or CUDA for the learner), `seeding` (every random stream), `io` (atomic files), `cli`.

pub mod algo;
pub mod bench;
pub mod cli;
pub mod config;
pub mod device;
pub mod env;
pub mod fault;
pub mod io;
pub mod nn;
pub mod python;
pub mod report;
pub mod scenario;
pub mod seeding;
pub mod stop;
pub mod sweep;
pub mod threads;
pub mod train;
