//! The networks, their distributions and their optimiser, all on libtorch.

pub mod ddpg;
pub mod dist;
pub mod gru;
pub mod hyper;
pub mod intention;
pub mod kmeans;
pub mod layers;
pub mod optim;
pub mod poincare;
pub mod policy;
pub mod qnet;
pub mod rode;
pub mod roma;
pub mod vq;
