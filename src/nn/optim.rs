//! Adam and AdamW over one part of a `VarStore`, written out so that its moments can be saved in
//! a checkpoint and a resumed run continues with the optimiser exactly where it stopped.

use std::collections::HashMap;

use anyhow::{bail, Result};
use tch::{nn::VarStore, Kind, Tensor};

pub struct Adam {
    /// The parameters whose names start with `prefix.`, sorted by name.
    params: Vec<(String, Tensor)>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    prefix: String,
    pub lr: f64,
    beta1: f64,
    beta2: f64,
    eps: f64,
    /// Decoupled weight decay (AdamW); 0 gives Adam.
    weight_decay: f64,
    /// Steps taken by each parameter, counted from its first gradient (as `torch.optim.Adam`
    /// does): a network that joins late (the GCP after the jump) starts with the bias
    /// correction of a first step, not with that of every step before it.
    steps: Vec<i64>,
}

impl Adam {
    pub fn new(vs: &VarStore, prefix: &str, lr: f64, eps: f64, weight_decay: f64) -> Adam {
        let mut params: Vec<(String, Tensor)> = vs
            .variables()
            .into_iter()
            .filter(|(name, t)| name.starts_with(&format!("{prefix}.")) && t.requires_grad())
            .collect();
        params.sort_by(|a, b| a.0.cmp(&b.0));
        let zeros = |p: &(String, Tensor)| p.1.zeros_like();
        Adam {
            steps: vec![0; params.len()],
            m: params.iter().map(zeros).collect(),
            v: params.iter().map(zeros).collect(),
            params,
            prefix: prefix.to_string(),
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps,
            weight_decay,
        }
    }

    pub fn zero_grad(&mut self) {
        for (_, p) in &mut self.params {
            p.zero_grad();
        }
    }

    /// Clips the gradients to a total L2 norm of `max_norm`, applies one Adam step, and returns
    /// the norm before clipping.
    pub fn clip_and_step(&mut self, max_norm: f64) -> f64 {
        let grads: Vec<Tensor> = self.params.iter().map(|(_, p)| p.grad()).collect();
        let defined: Vec<&Tensor> = grads.iter().filter(|g| g.defined()).collect();
        if defined.is_empty() {
            return 0.0;
        }
        let norm = Tensor::stack(&defined.iter().map(|g| g.square().sum(Kind::Float)).collect::<Vec<_>>(), 0)
            .sum(Kind::Float)
            .sqrt()
            .double_value(&[]);
        let scale = if norm > max_norm { max_norm / (norm + 1e-6) } else { 1.0 };
        let (b1, b2) = (self.beta1, self.beta2);
        tch::no_grad(|| {
            for (k, (_, p)) in self.params.iter_mut().enumerate() {
                let g = &grads[k];
                if !g.defined() {
                    continue;
                }
                self.steps[k] += 1;
                let bias1 = 1.0 - b1.powi(self.steps[k] as i32);
                let bias2 = 1.0 - b2.powi(self.steps[k] as i32);
                let g = g * scale;
                let m = &self.m[k] * b1 + &g * (1.0 - b1);
                let v = &self.v[k] * b2 + g.square() * (1.0 - b2);
                self.m[k].copy_(&m);
                self.v[k].copy_(&v);
                let update = (&self.m[k] / bias1) / ((&self.v[k] / bias2).sqrt() + self.eps);
                let decayed =
                    if self.weight_decay > 0.0 { &*p * (1.0 - self.lr * self.weight_decay) } else { p.shallow_clone() };
                p.copy_(&(decayed - update * self.lr));
            }
        });
        norm
    }

    /// The optimiser's state as named tensors, for a checkpoint.
    pub fn state(&self) -> Vec<(String, Tensor)> {
        let mut out = vec![(format!("optim.{}.steps", self.prefix), Tensor::from_slice(&self.steps))];
        for (k, (name, _)) in self.params.iter().enumerate() {
            out.push((format!("optim.m.{name}"), self.m[k].shallow_clone()));
            out.push((format!("optim.v.{name}"), self.v[k].shallow_clone()));
        }
        out
    }

    /// Restores what [`Adam::state`] saved.
    pub fn load_state(&mut self, saved: &HashMap<String, Tensor>) -> Result<()> {
        let steps_key = format!("optim.{}.steps", self.prefix);
        let Some(steps) = saved.get(&steps_key) else { bail!("checkpoint lacks {steps_key}") };
        self.steps = match steps.size().as_slice() {
            // Checkpoints before per-parameter counts kept one count for all.
            [] => vec![steps.int64_value(&[]); self.params.len()],
            [n] if *n == self.params.len() as i64 => Vec::<i64>::try_from(steps)?,
            shape => bail!("checkpoint {steps_key} has shape {shape:?}, expected [{}]", self.params.len()),
        };
        for (k, (name, _)) in self.params.iter().enumerate() {
            for (moment, store) in [("m", &mut self.m[k]), ("v", &mut self.v[k])] {
                let key = format!("optim.{moment}.{name}");
                match saved.get(&key) {
                    Some(t) if t.size() == store.size() => tch::no_grad(|| store.copy_(t)),
                    Some(t) => bail!("checkpoint {key} has shape {:?}, expected {:?}", t.size(), store.size()),
                    None => bail!("checkpoint lacks {key}"),
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{nn, Device};

    #[test]
    fn adam_matches_the_textbook_update_and_clips_the_norm() {
        let vs = nn::VarStore::new(Device::Cpu);
        let w = vs.root().sub("actor").var_copy("w", &Tensor::from_slice(&[1.0f32, -2.0]));
        let mut opt = Adam::new(&vs, "actor", 0.1, 1e-8, 0.0);
        // loss = 3 w0 + 4 w1: gradient (3, 4), norm 5, clipped to norm 1 -> (0.6, 0.8).
        opt.zero_grad();
        (&w * Tensor::from_slice(&[3.0f32, 4.0])).sum(Kind::Float).backward();
        let norm = opt.clip_and_step(1.0);
        assert!((norm - 5.0).abs() < 1e-5);
        // First Adam step moves each coordinate by lr * sign(g) (bias-corrected m / sqrt(v)).
        let got = Vec::<f32>::try_from(&w).unwrap();
        assert!((got[0] - 0.9).abs() < 1e-5 && (got[1] + 2.1).abs() < 1e-5, "{got:?}");
    }

    #[test]
    fn adamw_decays_weights_and_state_round_trips() {
        let vs = nn::VarStore::new(Device::Cpu);
        let w = vs.root().sub("vq").var_copy("w", &Tensor::from_slice(&[2.0f32]));
        let mut opt = Adam::new(&vs, "vq", 0.1, 1e-8, 0.5);
        opt.zero_grad();
        (&w * 0.0).sum(Kind::Float).backward();
        opt.clip_and_step(10.0);
        // Zero gradient: only the decay acts, w <- w (1 - lr wd).
        assert!((w.double_value(&[0]) - 2.0 * 0.95).abs() < 1e-5);
        let saved: HashMap<_, _> = opt.state().into_iter().collect();
        let mut fresh = Adam::new(&vs, "vq", 0.1, 1e-8, 0.5);
        fresh.load_state(&saved).unwrap();
        assert_eq!(fresh.steps, vec![1]);
        let missing = fresh.load_state(&HashMap::new()).unwrap_err().to_string();
        assert!(missing.contains("optim.vq.steps"), "{missing}");
    }

    #[test]
    fn a_parameter_that_joins_late_takes_a_first_step_of_lr() {
        // `late` gets no gradient for 50 steps (the GCP before the jump), then one. torch's Adam
        // counts its steps from its first gradient: bias-corrected, that step is lr * sign(g).
        let vs = nn::VarStore::new(Device::Cpu);
        let early = vs.root().sub("actor").var_copy("early", &Tensor::from_slice(&[0.0f32]));
        let late = vs.root().sub("actor").var_copy("late", &Tensor::from_slice(&[0.0f32]));
        let mut opt = Adam::new(&vs, "actor", 0.01, 1e-8, 0.0);
        for _ in 0..50 {
            opt.zero_grad();
            (&early * 2.0).sum(Kind::Float).backward();
            opt.clip_and_step(10.0);
        }
        opt.zero_grad();
        (&early * 2.0 + &late * 3.0).sum(Kind::Float).backward();
        opt.clip_and_step(10.0);
        assert!((late.double_value(&[0]) + 0.01).abs() < 1e-6, "late moved {}", late.double_value(&[0]));
        assert_eq!(opt.steps, vec![51, 1], "steps per parameter, in name order");
        // The counts survive a checkpoint.
        let saved: HashMap<_, _> = opt.state().into_iter().collect();
        let mut fresh = Adam::new(&vs, "actor", 0.01, 1e-8, 0.0);
        fresh.load_state(&saved).unwrap();
        assert_eq!(fresh.steps, vec![51, 1]);
    }
}
