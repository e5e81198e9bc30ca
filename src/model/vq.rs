//! Vector-quantised group consensus (VQGC): a history encoder, a codebook of K group embeddings,
//! nearest-entry quantisation with a straight-through gradient, a decoder that reconstructs the
//! history from the chosen entry, and the VQ-VAE losses plus the Poincaré regulariser.

use std::collections::VecDeque;

use tch::{nn, Kind, Tensor};

use super::poincare;

#[derive(Clone, Copy, Debug)]
pub struct VqShape {
    /// Length of one history token: observation, previous action, previous reward.
    pub token_dim: i64,
    /// Tokens per window (c).
    pub context: i64,
    /// Group embedding size D.
    pub dim: i64,
    pub heads: i64,
    /// Codebook entries K.
    pub entries: i64,
}

/// What quantising a batch of histories gives.
#[derive(Debug)]
pub struct Quantised {
    /// `[B, D]` encoder output.
    pub z_e: Tensor,
    /// `[B]` index j of the nearest entry.
    pub index: Tensor,
    /// `[B, D]` the entries `e^j` themselves (gradient reaches the codebook).
    pub entry: Tensor,
    /// `[B, D]` `z_e + sg[e^j - z_e]`: the value of `e^j` with the gradient of `z_e`.
    pub straight_through: Tensor,
}

/// The VQGC losses of one batch.
#[derive(Debug)]
pub struct VqLosses {
    pub total: Tensor,
    pub recon: f64,
    pub codebook: f64,
    pub commit: f64,
    pub poincare: f64,
}

#[derive(Debug)]
pub struct Vqgc {
    pub shape: VqShape,
    token_in: nn::Linear,
    position: Tensor,
    norm: nn::LayerNorm,
    qkv: nn::Linear,
    out: nn::Linear,
    pub codebook: Tensor,
    /// 1 once the codebook has been initialised from data (saved with the parameters).
    initialised: Tensor,
    decoder: nn::Sequential,
    /// The last L codebooks, detached, for the Poincaré regulariser.
    snapshots: VecDeque<Tensor>,
    snapshot_capacity: usize,
}

impl Vqgc {
    pub fn new(p: nn::Path, shape: VqShape, snapshot_capacity: usize) -> Vqgc {
        let VqShape { token_dim, context, dim, entries, .. } = shape;
        let hidden = 64;
        let decoder = nn::seq()
            .add(nn::linear(&p / "dec1", dim, hidden, Default::default()))
            .add_fn(|x| x.relu())
            .add(nn::linear(&p / "dec2", hidden, hidden, Default::default()))
            .add_fn(|x| x.relu())
            .add(nn::linear(&p / "dec3", hidden, context * token_dim, Default::default()));
        Vqgc {
            shape,
            token_in: nn::linear(&p / "token_in", token_dim, dim, Default::default()),
            position: p.var("position", &[context, dim], nn::Init::Randn { mean: 0.0, stdev: 0.02 }),
            norm: nn::layer_norm(&p / "norm", vec![dim], Default::default()),
            qkv: nn::linear(&p / "qkv", dim, 3 * dim, Default::default()),
            out: nn::linear(&p / "attn_out", dim, dim, Default::default()),
            codebook: p.var(
                "codebook",
                &[entries, dim],
                nn::Init::Uniform { lo: -1.0 / entries as f64, up: 1.0 / entries as f64 },
            ),
            initialised: p.zeros_no_train("initialised", &[1]),
            decoder,
            snapshots: VecDeque::new(),
            snapshot_capacity,
        }
    }

    /// The history encoder: one causal self-attention layer over the c tokens `[B, c, token]`;
    /// `z_e` is the output at the last (current) position.
    pub fn encode(&self, tokens: &Tensor) -> Tensor {
        self.encode_positions(tokens).select(1, self.shape.context - 1)
    }

    /// The attention layer's output at every position, `[B, c, D]`.
    fn encode_positions(&self, tokens: &Tensor) -> Tensor {
        let x = tokens.apply(&self.token_in) + &self.position;
        let mixed = if self.shape.context == 1 {
            // One token attends to itself alone with weight 1: the layer's output is its value
            // projection (q and k get no gradient either way), so only that third is computed.
            let d = self.shape.dim;
            let v_rows = |t: &Tensor| t.narrow(0, 2 * d, d);
            let bias = self.qkv.bs.as_ref().map(v_rows);
            x.apply(&self.norm).linear(&v_rows(&self.qkv.ws), bias.as_ref())
        } else {
            self.attention(&x)
        };
        &x + mixed.apply(&self.out).relu()
    }

    /// Causal multi-head self-attention over `x [B, c, D]`, before the output projection.
    fn attention(&self, x: &Tensor) -> Tensor {
        let VqShape { context: c, dim: d, heads: h, .. } = self.shape;
        let b = x.size()[0];
        let qkv = x.apply(&self.norm).apply(&self.qkv).view([b, c, 3, h, d / h]).permute([2, 0, 3, 1, 4]);
        let (q, k, v) = (qkv.get(0), qkv.get(1), qkv.get(2));
        let causal = Tensor::ones([c, c], (Kind::Bool, x.device())).triu(1);
        let scores = q.matmul(&k.transpose(-2, -1)) / ((d / h) as f64).sqrt();
        let attention = scores.masked_fill(&causal, f64::NEG_INFINITY).softmax(-1, Kind::Float);
        attention.matmul(&v).permute([0, 2, 1, 3]).reshape([b, c, d])
    }

    /// Nearest codebook entry of each row of `z_e [B, D]`.
    pub fn quantise(&self, z_e: &Tensor) -> Quantised {
        let distances = z_e.square().sum_dim_intlist(1i64, true, Kind::Float) - z_e.matmul(&self.codebook.tr()) * 2.0
            + self.codebook.square().sum_dim_intlist(1i64, false, Kind::Float).unsqueeze(0);
        let index = distances.argmin(1, false);
        let entry = self.codebook.index_select(0, &index);
        let straight_through = z_e + (&entry - z_e).detach();
        Quantised { z_e: z_e.shallow_clone(), index, entry, straight_through }
    }

    pub fn forward(&self, tokens: &Tensor) -> Quantised {
        self.quantise(&self.encode(tokens))
    }

    /// What the policies are given of `e^j`: the entry mapped into the Poincaré ball (the space the
    /// regulariser shapes). Its norm stays below 1, so it never drowns the observation in the
    /// GGP's input whatever scale the encoder settles on. Detached unless the policy loss is
    /// meant to reach the VQ module (then through the straight-through estimator).
    pub fn policy_embedding(&self, q: &Quantised, rl_grad: bool) -> Tensor {
        if rl_grad {
            poincare::to_ball(&q.straight_through)
        } else {
            poincare::to_ball(&q.entry.detach())
        }
    }

    /// The first time it sees data, sets the codebook to K distinct encoder outputs, so that no
    /// entry starts out of reach of every history (the usual cause of dead entries).
    pub fn initialise_from(&mut self, tokens: &Tensor) {
        if self.initialised.double_value(&[0]) > 0.0 {
            return;
        }
        tch::no_grad(|| {
            let z = self.encode(tokens);
            let b = z.size()[0];
            let k = self.shape.entries;
            let pick = Tensor::randperm(b, (Kind::Int64, z.device())).narrow(0, 0, k.min(b));
            let rows = z.index_select(0, &pick);
            self.codebook.narrow(0, 0, rows.size()[0]).shallow_clone().copy_(&rows);
            let _ = self.initialised.fill_(1.0);
        });
    }

    /// `recon + ||sg[z_e] - e||^2 + beta ||z_e - sg[e]||^2 + poincare_coef * L_P`, from a batch of
    /// token windows `[B, c, token]`.
    pub fn losses(&self, tokens: &Tensor, beta: f64, poincare_coef: f64, form: poincare::PoincareForm) -> VqLosses {
        let q = self.forward(tokens);
        let b = tokens.size()[0];
        let recon =
            q.straight_through.apply(&self.decoder).mse_loss(&tokens.view([b, -1]).detach(), tch::Reduction::Mean);
        let codebook = q.entry.mse_loss(&q.z_e.detach(), tch::Reduction::Mean);
        let commit = q.z_e.mse_loss(&q.entry.detach(), tch::Reduction::Mean);
        let poincare = match self.snapshot_tensor() {
            Some(snapshots) if poincare_coef > 0.0 => poincare::regulariser(&self.codebook, &snapshots, form),
            _ => Tensor::zeros([], (Kind::Float, tokens.device())),
        };
        let total = &recon + &codebook + &commit * beta + &poincare * poincare_coef;
        VqLosses {
            recon: recon.double_value(&[]),
            codebook: codebook.double_value(&[]),
            commit: commit.double_value(&[]),
            poincare: poincare.double_value(&[]),
            total,
        }
    }

    /// Moves every entry that no row of `index` chose (a rollout's choices) to the encoder output
    /// of a randomly drawn window of `tokens [B, c, token]`, in the codebook and in every
    /// snapshot (the regulariser would otherwise pull it back to where it lay unused). Returns
    /// how many entries moved. The usual cure for dead entries (Zeghidour et al. 2021's codebook
    /// restart): an entry no history reaches gets no gradient from the codebook loss.
    pub fn restart_unused(&mut self, index: &Tensor, tokens: &Tensor) -> usize {
        let counts = index.flatten(0, -1).bincount::<Tensor>(None, self.shape.entries);
        let unused = counts.eq(0).nonzero().squeeze_dim(-1);
        let n = unused.size()[0];
        if n == 0 {
            return 0;
        }
        tch::no_grad(|| {
            let rows = tokens.size()[0];
            let pick = Tensor::randint(rows, [n], (Kind::Int64, tokens.device()));
            let fresh = self.encode(&tokens.index_select(0, &pick));
            let _ = self.codebook.index_copy_(0, &unused, &fresh);
            for snapshot in self.snapshots.iter_mut() {
                let _ = snapshot.index_copy_(0, &unused, &fresh);
            }
        });
        n as usize
    }

    /// Records the current codebook for the regulariser (after each update).
    pub fn push_snapshot(&mut self) {
        if self.snapshots.len() == self.snapshot_capacity {
            self.snapshots.pop_front();
        }
        self.snapshots.push_back(self.codebook.detach().copy());
    }

    /// `[L, K, D]`, or `None` before the first snapshot.
    pub fn snapshot_tensor(&self) -> Option<Tensor> {
        (!self.snapshots.is_empty()).then(|| Tensor::stack(&self.snapshots.iter().collect::<Vec<_>>(), 0))
    }

    /// Replaces the snapshot buffer (when resuming from a checkpoint).
    pub fn set_snapshots(&mut self, stacked: &Tensor) {
        let device = self.codebook.device();
        self.snapshots = (0..stacked.size()[0]).map(|l| stacked.get(l).to_device(device).copy()).collect();
    }
}

/// Fraction of the K entries chosen at least once, and the perplexity of the choices.
pub fn codebook_usage(index: &Tensor, entries: i64) -> (f64, f64) {
    let counts = index.flatten(0, -1).bincount::<Tensor>(None, entries).to_kind(Kind::Float);
    let used = counts.gt(0.0).to_kind(Kind::Float).mean(Kind::Float).double_value(&[]);
    let p = &counts / counts.sum(Kind::Float).clamp_min(1.0);
    let entropy = -(&p * p.clamp_min(1e-12).log()).sum(Kind::Float).double_value(&[]);
    (used, entropy.exp())
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    fn module(vs: &nn::VarStore, context: i64) -> Vqgc {
        let shape = VqShape { token_dim: 5, context, dim: 8, heads: 4, entries: 3 };
        Vqgc::new(vs.root() / "vq", shape, 4)
    }

    #[test]
    fn quantisation_picks_the_nearest_entry() {
        let vs = nn::VarStore::new(Device::Cpu);
        let mut vq = module(&vs, 1);
        tch::no_grad(|| {
            vq.codebook.copy_(&Tensor::from_slice(&[0.0f32, 0.0, 1.0, 0.0, 0.0, 1.0]).view([3, 2]).pad(
                [0, 6],
                "constant",
                None,
            ))
        });
        let z = Tensor::from_slice(&[0.9f32, 0.1, 0.1, 0.1, 0.2, 0.7, -0.3, 0.0]).view([4, 2]).pad(
            [0, 6],
            "constant",
            None,
        );
        let q = vq.quantise(&z);
        assert_eq!(Vec::<i64>::try_from(&q.index).unwrap(), vec![1, 0, 2, 0]);
        assert!(q.straight_through.allclose(&q.entry, 1e-6, 1e-6, false), "forward value is e^j");
    }

    #[test]
    fn unused_entries_restart_at_encoder_outputs_and_used_ones_stay() {
        let vs = nn::VarStore::new(Device::Cpu);
        let mut vq = module(&vs, 1);
        let tokens = Tensor::randn([8, 1, 5], (Kind::Float, Device::Cpu));
        let z = vq.encode(&tokens);
        // Entry 0 at the first window's encoding, entry 1 near the others, entry 2 far away:
        // no window chooses entry 2.
        tch::no_grad(|| {
            vq.codebook.get(0).copy_(&z.get(0));
            vq.codebook.get(1).copy_(&z.narrow(0, 1, 7).mean_dim(0, false, Kind::Float));
            let _ = vq.codebook.get(2).fill_(100.0);
        });
        vq.push_snapshot();
        let index = vq.forward(&tokens).index;
        let before = vq.codebook.detach().copy();
        assert_eq!(Vec::<i64>::try_from(index.bincount::<Tensor>(None, 3)).unwrap()[2], 0);
        assert_eq!(vq.restart_unused(&index, &tokens), 1);
        // The used entries did not move; the unused one is now some window's encoding, in the
        // snapshots too.
        assert!(vq.codebook.narrow(0, 0, 2).allclose(&before.narrow(0, 0, 2), 0.0, 0.0, false));
        let gap = (&z - vq.codebook.get(2)).abs().amax([1], false).min().double_value(&[]);
        assert!(gap < 1e-5, "the restarted entry is no window's encoding: {gap}");
        let snapshot = vq.snapshot_tensor().unwrap().get(0);
        assert!(snapshot.allclose(&vq.codebook.detach(), 0.0, 0.0, false), "the snapshot kept the dead entry");
        // Every entry in use: nothing moves.
        let all = Tensor::from_slice(&[0i64, 1, 2, 1]);
        let before = vq.codebook.detach().copy();
        assert_eq!(vq.restart_unused(&all, &tokens), 0);
        assert!(vq.codebook.allclose(&before, 0.0, 0.0, false));
    }

    #[test]
    fn the_straight_through_gradient_reaches_the_encoder() {
        let vs = nn::VarStore::new(Device::Cpu);
        let vq = module(&vs, 3);
        let tokens = Tensor::randn([6, 3, 5], (Kind::Float, Device::Cpu));
        let q = vq.forward(&tokens);
        let loss = q.straight_through.square().sum(Kind::Float);
        let w = &vq.token_in.ws;
        let grad = Tensor::run_backward(&[loss], &[w, &vq.codebook], true, false);
        assert!(grad[0].abs().sum(Kind::Float).double_value(&[]) > 0.0, "no gradient reached the encoder");
        // Through the straight-through path the codebook gets nothing: only its own losses train it.
        assert!(!grad[1].defined() || grad[1].abs().sum(Kind::Float).double_value(&[]) == 0.0);
    }

    #[test]
    fn one_token_attends_to_itself_alone_and_the_shortcut_is_the_full_layer() {
        let vs = nn::VarStore::new(Device::Cpu);
        let vq = module(&vs, 1);
        let tokens = Tensor::randn([6, 1, 5], (Kind::Float, Device::Cpu));
        let x = tokens.apply(&vq.token_in) + &vq.position;
        let full = &x + vq.attention(&x).apply(&vq.out).relu();
        assert!(vq.encode_positions(&tokens).allclose(&full, 1e-5, 1e-6, false));
    }

    #[test]
    fn attention_is_causal() {
        let vs = nn::VarStore::new(Device::Cpu);
        let vq = module(&vs, 3);
        let a = Tensor::randn([2, 3, 5], (Kind::Float, Device::Cpu));
        let b = a.copy();
        let _ = b.get(0).get(2).fill_(7.0);
        let (ya, yb) = (vq.encode_positions(&a), vq.encode_positions(&b));
        // The changed last token changes z_e, the output at the last position...
        assert!(!ya.get(0).get(2).allclose(&yb.get(0).get(2), 1e-6, 1e-6, false));
        // ...and nothing at earlier positions: the future never leaks backwards.
        assert!(ya.get(0).narrow(0, 0, 2).allclose(&yb.get(0).narrow(0, 0, 2), 1e-6, 1e-6, false));
        // An earlier token does reach the last position.
        let c = a.copy();
        let _ = c.get(0).get(0).fill_(7.0);
        assert!(!ya.get(0).get(2).allclose(&vq.encode_positions(&c).get(0).get(2), 1e-6, 1e-6, false));
    }

    #[test]
    fn the_losses_train_encoder_decoder_and_codebook() {
        tch::manual_seed(1);
        let vs = nn::VarStore::new(Device::Cpu);
        let mut vq = module(&vs, 1);
        let tokens = Tensor::randn([64, 1, 5], (Kind::Float, Device::Cpu));
        vq.initialise_from(&tokens);
        let mut opt = crate::model::optim::Adam::new(&vs, "vq", 5e-3, 1e-8, 0.0);
        let first = vq.losses(&tokens, 1.0, 1.0, poincare::PoincareForm::Literal);
        for _ in 0..300 {
            vq.push_snapshot();
            let l = vq.losses(&tokens, 1.0, 1.0, poincare::PoincareForm::Literal);
            opt.zero_grad();
            l.total.backward();
            opt.clip_and_step(10.0);
        }
        let last = vq.losses(&tokens, 1.0, 1.0, poincare::PoincareForm::Literal);
        assert!(last.recon < 0.7 * first.recon, "reconstruction {} -> {}", first.recon, last.recon);
        let (used, _) = codebook_usage(&vq.forward(&tokens).index, 3);
        assert!(used > 0.6, "codebook usage {used}");
    }

    #[test]
    fn usage_counts_distinct_entries() {
        let (used, perplexity) = codebook_usage(&Tensor::from_slice(&[0i64, 0, 2, 2]), 4);
        assert_eq!(used, 0.5);
        assert!((perplexity - 2.0).abs() < 1e-6);
    }
}
