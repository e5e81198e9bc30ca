//! Benchmarks: commands that print figures, with ratios against peers measured in the same run.

pub mod cn;
pub mod grf;
pub mod train;
