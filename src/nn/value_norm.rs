//! The running normaliser of value targets (MAPPO's ValueNorm).

use std::collections::HashMap;

use anyhow::{Context, Result};
use tch::Tensor;

/// Running mean and variance of value targets (MAPPO's ValueNorm: debiased exponential
/// averages), so the critic learns on a unit scale whatever the reward scale.
#[derive(Debug)]
pub struct ValueNorm {
    mean: f64,
    mean_sq: f64,
    debias: f64,
    beta: f64,
}

impl Default for ValueNorm {
    fn default() -> Self {
        ValueNorm { mean: 0.0, mean_sq: 0.0, debias: 0.0, beta: 0.99999 }
    }
}

impl ValueNorm {
    pub fn update(&mut self, xs: &[f32]) {
        let n = xs.len() as f64;
        let batch_mean = xs.iter().map(|&x| x as f64).sum::<f64>() / n;
        let batch_sq = xs.iter().map(|&x| (x as f64).powi(2)).sum::<f64>() / n;
        // MAPPO weights a whole batch like one sample of the average: beta per update.
        let w = self.beta;
        self.mean = w * self.mean + (1.0 - w) * batch_mean;
        self.mean_sq = w * self.mean_sq + (1.0 - w) * batch_sq;
        self.debias = w * self.debias + (1.0 - w);
    }

    fn stats(&self) -> (f64, f64) {
        let d = self.debias.max(1e-5);
        let mean = self.mean / d;
        let var = (self.mean_sq / d - mean * mean).max(1e-2);
        (mean, var.sqrt())
    }

    pub fn normalize(&self, x: f32) -> f32 {
        let (mean, std) = self.stats();
        ((x as f64 - mean) / std) as f32
    }

    pub fn denormalize(&self, x: f32) -> f32 {
        let (mean, std) = self.stats();
        (x as f64 * std + mean) as f32
    }

    pub fn state(&self) -> Vec<(String, Tensor)> {
        vec![("value_norm".to_string(), Tensor::from_slice(&[self.mean, self.mean_sq, self.debias]))]
    }

    pub fn load_state(&mut self, saved: &HashMap<String, Tensor>) -> Result<()> {
        let t = saved.get("value_norm").context("checkpoint lacks value_norm")?;
        let v = Vec::<f64>::try_from(t)?;
        (self.mean, self.mean_sq, self.debias) = (v[0], v[1], v[2]);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn value_norm_tracks_mean_and_scale() {
        let mut norm = ValueNorm { beta: 0.9, ..Default::default() };
        for _ in 0..200 {
            norm.update(&[10.0, 14.0, 6.0, 10.0]);
        }
        assert!((norm.denormalize(0.0) - 10.0).abs() < 1e-3);
        assert!((norm.normalize(10.0 + 8f32.sqrt()) - 1.0).abs() < 1e-3);
        assert!((norm.denormalize(norm.normalize(3.0)) - 3.0).abs() < 1e-4);
    }
}
