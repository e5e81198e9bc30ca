//! Vector-quantised group consensus (VQGC): a history encoder, a codebook of K group embeddings,
//! nearest-entry quantisation with a straight-through gradient, a decoder that reconstructs the
//! history from the chosen entry, and the VQ-VAE losses plus the Poincaré regulariser.

use std::collections::VecDeque;

use tch::{nn, Kind, Tensor};

use crate::config::{CodebookUpdate, PolicyInput, VqInit, VqSpace};
use crate::nn::{kmeans, poincare};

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

/// How the module quantises and learns: the run's `[train.vq]` table.
pub use crate::config::VqSettings;

/// How a batch of token windows lies, for the assignment terms: `[steps, envs * agents]` rows
/// in time order (rows of one env-step side by side, agent by agent), with `masks [steps,
/// envs * agents]` (0 where an episode starts: that step does not continue the one before).
pub struct Layout<'a> {
    pub steps: i64,
    pub agents: i64,
    pub masks: &'a Tensor,
}

/// What quantising a batch of histories gives.
#[derive(Debug)]
pub struct Quantised {
    /// `[B, D]` encoder output, in the space where it is quantised (on the sphere with
    /// `vq_space = "sphere"`).
    pub z_e: Tensor,
    /// `[B, K]` squared distances from `z_e` to every entry.
    pub distances: Tensor,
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
    /// The assignment terms, unweighted (0 when their weight is).
    pub usage: f64,
    pub split: f64,
    pub consistency: f64,
    /// The batch's encoder outputs and choices (detached), for the EMA codebook.
    pub z_e: Tensor,
    pub index: Tensor,
    pub distances: Tensor,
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
    pub settings: VqSettings,
    /// The EMA codebook's moving counts `[K]` and sums `[K, D]` (saved with the parameters).
    ema: Option<(Tensor, Tensor)>,
}

/// Laplace smoothing of the EMA counts (VQ-VAE's epsilon).
const EMA_EPS: f64 = 1e-5;

impl Vqgc {
    pub fn new(p: nn::Path, shape: VqShape, snapshot_capacity: usize, settings: VqSettings) -> Vqgc {
        let VqShape { token_dim, context, dim, entries, .. } = shape;
        let hidden = 64;
        // Reconstructing: the entry alone gives the window. Predicting: the entry and the present
        // token give the token ahead (or the episode's last).
        let (decoder_in, decoder_out) = match settings.predicts() {
            false => (dim, context * token_dim),
            true => (dim + token_dim, token_dim),
        };
        let decoder = nn::seq()
            .add(nn::linear(&p / "dec1", decoder_in, hidden, Default::default()))
            .add_fn(|x| x.relu())
            .add(nn::linear(&p / "dec2", hidden, hidden, Default::default()))
            .add_fn(|x| x.relu())
            .add(nn::linear(&p / "dec3", hidden, decoder_out, Default::default()));
        // Created in this order: each draws its start from libtorch's generator, so the order
        // decides every value a seeded run starts from.
        let token_in = nn::linear(&p / "token_in", token_dim, dim, Default::default());
        let position = p.var("position", &[context, dim], nn::Init::Randn { mean: 0.0, stdev: 0.02 });
        let norm = nn::layer_norm(&p / "norm", vec![dim], Default::default());
        let qkv = nn::linear(&p / "qkv", dim, 3 * dim, Default::default());
        let out = nn::linear(&p / "attn_out", dim, dim, Default::default());
        let (lo, up) = (-1.0 / entries as f64, 1.0 / entries as f64);
        // The EMA codebook learns no gradient: it is not among the optimiser's parameters.
        let (codebook, ema) = match settings.codebook_update {
            CodebookUpdate::Gradient => (p.var("codebook", &[entries, dim], nn::Init::Uniform { lo, up }), None),
            CodebookUpdate::Ema => {
                let codebook = p.zeros_no_train("codebook", &[entries, dim]);
                let _ = tch::no_grad(|| codebook.shallow_clone().uniform_(lo, up));
                let ema = (p.zeros_no_train("ema_count", &[entries]), p.zeros_no_train("ema_sum", &[entries, dim]));
                (codebook, Some(ema))
            }
        };
        Vqgc {
            shape,
            token_in,
            position,
            norm,
            qkv,
            out,
            codebook,
            initialised: p.zeros_no_train("initialised", &[1]),
            decoder,
            snapshots: VecDeque::new(),
            snapshot_capacity,
            settings,
            ema,
        }
    }

    /// Points of the encoder's space `[.., D]` in the space where quantisation happens.
    pub fn project(&self, x: &Tensor) -> Tensor {
        match self.settings.space {
            VqSpace::Raw => x.shallow_clone(),
            VqSpace::Sphere => x * (self.settings.radius / x.norm_scalaropt_dim(2.0, [-1], true).clamp_min(1e-8)),
        }
    }

    /// The entries `[K, D]` where quantisation happens (the codebook itself in the raw space).
    pub fn entries(&self) -> Tensor {
        self.project(&self.codebook)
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

    /// Nearest codebook entry of each row of `z_e [B, D]` (the encoder's output, projected first).
    pub fn quantise(&self, z_e: &Tensor) -> Quantised {
        let z_e = self.project(z_e);
        let codebook = self.entries();
        let distances = z_e.square().sum_dim_intlist(1i64, true, Kind::Float) - z_e.matmul(&codebook.tr()) * 2.0
            + codebook.square().sum_dim_intlist(1i64, false, Kind::Float).unsqueeze(0);
        let index = distances.argmin(1, false);
        let entry = codebook.index_select(0, &index);
        let straight_through = &z_e + (&entry - &z_e).detach();
        Quantised { z_e, distances, index, entry, straight_through }
    }

    pub fn forward(&self, tokens: &Tensor) -> Quantised {
        self.quantise(&self.encode(tokens))
    }

    /// What the policies are given of `e^j`: in the raw space, the entry mapped into the
    /// Poincaré ball (the space the regulariser shapes), so its norm stays below 1 and never
    /// drowns the observation in the GGP's input whatever scale the encoder settles on; on the
    /// sphere, the entry itself. Detached unless the policy loss is meant to reach the VQ module
    /// (then through the straight-through estimator).
    pub fn policy_embedding(&self, q: &Quantised, rl_grad: bool) -> Tensor {
        let e = if rl_grad { q.straight_through.shallow_clone() } else { q.entry.detach() };
        self.for_policies(&e)
    }

    /// An entry (or the straight-through value) as the policies see it: in the ball, or at unit
    /// size per component (`vq_policy_input`).
    fn for_policies(&self, e: &Tensor) -> Tensor {
        match (self.settings.policy_input, self.settings.space) {
            (PolicyInput::Ball, VqSpace::Raw) => poincare::to_ball(e),
            (PolicyInput::Ball, VqSpace::Sphere) => e.shallow_clone(),
            (PolicyInput::Unit, _) => {
                e * ((self.shape.dim as f64).sqrt() / e.norm_scalaropt_dim(2.0, [-1], true).clamp_min(1e-8))
            }
        }
    }

    /// What the policies are given of the entries `index [B]` (detached): as
    /// [`Vqgc::policy_embedding`] gives them, for groups chosen otherwise than by nearness
    /// (`eval --groups`).
    pub fn embedding_of(&self, index: &Tensor) -> Tensor {
        self.for_policies(&self.entries().detach().index_select(0, index))
    }

    /// The first time it sees data, sets the codebook from the encoder outputs of `tokens`, so
    /// that no entry starts out of reach of every history (the usual cause of dead entries): K
    /// distinct outputs drawn at random, or the centres of a k-means on them. The EMA codebook's
    /// counts start at a fair share of `rows_per_step` (the rows of one VQ minibatch).
    pub fn initialise_from(&mut self, tokens: &Tensor, rows_per_step: i64) {
        if self.initialised.double_value(&[0]) > 0.0 {
            return;
        }
        tch::no_grad(|| {
            let k = self.shape.entries;
            let rows = match self.settings.init {
                VqInit::Sample => {
                    let z = self.encode(tokens);
                    let b = z.size()[0];
                    let pick = Tensor::randperm(b, (Kind::Int64, z.device())).narrow(0, 0, k.min(b));
                    z.index_select(0, &pick)
                }
                VqInit::Kmeans => {
                    let z = self.project(&self.encode(tokens));
                    let radius = (self.settings.space == VqSpace::Sphere).then_some(self.settings.radius);
                    kmeans::kmeans(&z, k, KMEANS_ITERATIONS, radius)
                }
            };
            self.codebook.narrow(0, 0, rows.size()[0]).shallow_clone().copy_(&rows);
            if let Some((count, sum)) = &self.ema {
                let fair = rows_per_step as f64 / k as f64;
                let _ = count.shallow_clone().fill_(fair);
                sum.shallow_clone().copy_(&(&self.codebook * fair));
            }
            let _ = self.initialised.fill_(1.0);
        });
    }

    /// The decoder's loss: the window's reconstruction from `entries [B, D]` (straight through
    /// to the encoder), or with `predict_steps = k` the present token's successor k steps ahead
    /// from the entry and the present token, over the rows whose episode goes on that far, or
    /// with `predict_end` the token of the episode's last step, over the rows whose episode
    /// ends inside the batch.
    fn decoder_loss(&self, tokens: &Tensor, entries: &Tensor, layout: Option<&Layout<'_>>) -> Tensor {
        let b = tokens.size()[0];
        if !self.settings.predicts() {
            return entries.apply(&self.decoder).mse_loss(&tokens.view([b, -1]).detach(), tch::Reduction::Mean);
        }
        let layout =
            layout.expect("the decoder's prediction reads the batch's time layout (the configuration checks it)");
        let steps = layout.steps;
        let present = tokens.select(1, self.shape.context - 1).detach();
        let rows = b / steps;
        let by_step = |t: &Tensor| t.view([steps, rows, -1]);
        let (present, entries) = (by_step(&present), by_step(entries));
        // What each row predicts from its entry and present token, and which rows count.
        let (entries, present, target, counts) = if self.settings.predict_end {
            let (last, ends_inside) = episode_last_steps(layout.masks);
            let index = last.unsqueeze(-1).expand([steps, rows, present.size()[2]], false);
            let target = present.gather(0, &index, false);
            (entries, present, target, ends_inside.to_kind(Kind::Float))
        } else {
            let k = self.settings.predict_steps as i64;
            if steps <= k {
                return Tensor::zeros([], (Kind::Float, tokens.device()));
            }
            let ahead = present.narrow(0, k, steps - k);
            // A row counts when no episode starts in the k steps after it.
            let mut goes_on = Tensor::ones([steps - k, rows], (Kind::Float, tokens.device()));
            for j in 1..=k {
                goes_on *= layout.masks.narrow(0, j, steps - k).to_kind(Kind::Float);
            }
            (entries.narrow(0, 0, steps - k), present.narrow(0, 0, steps - k), ahead, goes_on)
        };
        let input = Tensor::cat(&[entries, present], -1);
        let error = (input.apply(&self.decoder) - target).square().mean_dim(-1, false, Kind::Float);
        (error * &counts).sum(Kind::Float) / counts.sum(Kind::Float).clamp_min(1.0)
    }

    /// `recon + ||sg[z_e] - e||^2 + beta ||z_e - sg[e]||^2 + poincare_coef * L_P` plus the
    /// weighted assignment terms, from a batch of token windows `[B, c, token]`. The codebook
    /// term and `L_P` train gradient codebooks only (the EMA codebook follows its data; its
    /// `L_P` is still measured). The assignment terms need the batch's [`Layout`]; `recon` is
    /// the decoder's loss ([`Vqgc::decoder_loss`]).
    pub fn losses(&self, tokens: &Tensor, layout: Option<&Layout<'_>>) -> VqLosses {
        let s = &self.settings;
        let q = self.forward(tokens);
        let recon = self.decoder_loss(tokens, &q.straight_through, layout);
        let codebook = q.entry.mse_loss(&q.z_e.detach(), tch::Reduction::Mean);
        let commit = q.z_e.mse_loss(&q.entry.detach(), tch::Reduction::Mean);
        let gradient = s.codebook_update == CodebookUpdate::Gradient;
        let poincare = match self.snapshot_tensor() {
            Some(snapshots) if s.poincare_coef > 0.0 => match s.space {
                VqSpace::Raw => poincare::regulariser(&self.codebook, &snapshots, s.poincare_form),
                VqSpace::Sphere => {
                    let used = q.index.bincount::<Tensor>(None, self.shape.entries).gt(0);
                    let entries = self.entries();
                    poincare::regulariser_in_ball(&entries, &self.project(&snapshots), s.poincare_form, Some(&used))
                }
            },
            _ => Tensor::zeros([], (Kind::Float, tokens.device())),
        };
        let mut total = if gradient {
            &recon + &codebook + &commit * s.beta + &poincare * s.poincare_coef
        } else {
            &recon + &commit * s.beta
        };
        let (mut usage, mut split, mut consistency) = (0.0, 0.0, 0.0);
        if let Some(layout) = layout.filter(|_| s.assignment_terms()) {
            let terms = assignment_terms(&q.distances, s.temperature, self.shape.entries, layout);
            total +=
                &terms.usage * s.usage_coef + &terms.split * s.split_coef + &terms.consistency * s.consistency_coef;
            usage = terms.usage.double_value(&[]);
            split = terms.split.double_value(&[]);
            consistency = terms.consistency.double_value(&[]);
        }
        VqLosses {
            recon: recon.double_value(&[]),
            codebook: if gradient { codebook.double_value(&[]) } else { 0.0 },
            commit: commit.double_value(&[]),
            poincare: poincare.double_value(&[]),
            usage,
            split,
            consistency,
            total,
            z_e: q.z_e.detach(),
            index: q.index,
            distances: q.distances.detach(),
        }
    }

    /// One EMA k-means step of the codebook from a batch's encoder outputs and choices (what
    /// [`Vqgc::losses`] returned), then the restart of dead entries; returns how many restarted.
    /// Nothing for a gradient codebook.
    pub fn ema_step(&self, losses: &VqLosses) -> usize {
        let Some((count, sum)) = &self.ema else { return 0 };
        let (count, sum) = (count.shallow_clone(), sum.shallow_clone());
        let k = self.shape.entries;
        let gamma = self.settings.ema_decay;
        tch::no_grad(|| {
            let one_hot = losses.index.one_hot(k).to_kind(Kind::Float);
            let counted = one_hot.sum_dim_intlist(0i64, false, Kind::Float);
            count.shallow_clone().copy_(&(&count * gamma + counted * (1.0 - gamma)));
            sum.shallow_clone().copy_(&(&sum * gamma + one_hot.tr().matmul(&losses.z_e) * (1.0 - gamma)));
            let n = count.sum(Kind::Float);
            let smoothed = (&count + EMA_EPS) / (&n + EMA_EPS * k as f64) * &n;
            self.codebook.shallow_clone().copy_(&(&sum / smoothed.unsqueeze(1)));
            self.restart_dead(&count, &sum, losses)
        })
    }

    /// Entries whose moving count fell below `dead_share` of a fair share restart at the batch's
    /// worst-quantised encoder outputs (one each, the worst first), with a fair share of count.
    fn restart_dead(&self, count: &Tensor, sum: &Tensor, losses: &VqLosses) -> usize {
        if self.settings.dead_share <= 0.0 {
            return 0;
        }
        let k = self.shape.entries;
        let fair = count.sum(Kind::Float).double_value(&[]) / k as f64;
        let dead = count.lt(self.settings.dead_share * fair).nonzero().squeeze_dim(-1);
        let n = dead.size()[0].min(losses.z_e.size()[0]);
        if n == 0 {
            return 0;
        }
        let dead = dead.narrow(0, 0, n);
        let own = losses.distances.gather(1, &losses.index.unsqueeze(1), false).squeeze_dim(1);
        let worst = own.topk(n, 0, true, true).1;
        let fresh = losses.z_e.index_select(0, &worst);
        let _ = self.codebook.shallow_clone().index_copy_(0, &dead, &fresh);
        let _ = sum.shallow_clone().index_copy_(0, &dead, &(&fresh * fair));
        let _ = count.shallow_clone().index_fill_(0, &dead, fair);
        n as usize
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

/// Lloyd iterations of the k-means that starts a codebook.
const KMEANS_ITERATIONS: usize = 25;

/// The assignment terms of one batch, unweighted.
struct AssignmentTerms {
    usage: Tensor,
    split: Tensor,
    consistency: Tensor,
}

/// For every row `[steps, rows]` of a batch laid out in time (`masks` 0 where an episode starts):
/// the step of the last row of its episode, and whether that episode ends inside the batch (a
/// later row starts the next one). Rows whose episode runs past the batch's end get their own
/// step and `false`.
fn episode_last_steps(masks: &Tensor) -> (Tensor, Tensor) {
    let steps = masks.size()[0];
    let device = masks.device();
    let time = Tensor::arange(steps, (Kind::Int64, device)).unsqueeze(-1).expand_as(masks);
    // Each row's next episode start after it: the smallest start step among the later rows
    // (`steps` where none is).
    let starts = time.where_self(&masks.eq(0), &Tensor::full_like(&time, steps));
    let from_here = starts.flip([0]).cummin(0).0.flip([0]);
    let beyond = Tensor::full([1, masks.size()[1]], steps, (Kind::Int64, device));
    let next_start = Tensor::cat(&[from_here.narrow(0, 1, steps - 1), beyond], 0);
    let ends_inside = next_start.lt(steps);
    let last = (next_start - 1).where_self(&ends_inside, &time);
    (last, ends_inside)
}

/// The assignment terms on the soft assignments `softmax(-distances / temperature)` of a batch
/// laid out as `layout` says (`distances [steps * envs * agents, K]`):
/// - usage: `log K - H(mean assignment)`, 0 when every entry is used alike;
/// - split: the mean over env-steps of `sum_k prod_i q_ik`, the probability that all agents of
///   the step share one group;
/// - consistency: the mean over an agent's consecutive steps of one episode of `1 - q_t . q_t+1`.
fn assignment_terms(distances: &Tensor, temperature: f64, entries: i64, layout: &Layout<'_>) -> AssignmentTerms {
    let q = (-distances / temperature).softmax(-1, Kind::Float);
    let mean = q.mean_dim(0i64, false, Kind::Float);
    let entropy = -(&mean * mean.clamp_min(1e-12).log()).sum(Kind::Float);
    let usage = -entropy + (entries as f64).ln();
    let (t, n) = (layout.steps, layout.agents);
    let per_step = q.view([t, -1, n, entries]);
    let split =
        per_step.prod_dim_int(2, false, Kind::Float).sum_dim_intlist(-1i64, false, Kind::Float).mean(Kind::Float);
    let consistency = if t > 1 {
        let q = q.view([t, -1, entries]);
        let kept = (q.narrow(0, 1, t - 1) * q.narrow(0, 0, t - 1)).sum_dim_intlist(-1i64, false, Kind::Float);
        let same_episode = layout.masks.narrow(0, 1, t - 1).to_kind(Kind::Float);
        let pairs = same_episode.sum(Kind::Float).clamp_min(1.0);
        let lost: Tensor = -kept + 1.0;
        (lost * &same_episode).sum(Kind::Float) / pairs
    } else {
        Tensor::zeros([], (Kind::Float, distances.device()))
    };
    AssignmentTerms { usage, split, consistency }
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
        Vqgc::new(
            vs.root() / "vq",
            shape,
            4,
            VqSettings { poincare_form: poincare::PoincareForm::Literal, ..Default::default() },
        )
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
        vq.initialise_from(&tokens, 64);
        let mut opt = crate::nn::optim::Adam::new(&vs, "vq", 5e-3, 1e-8, 0.0);
        let first = vq.losses(&tokens, None);
        for _ in 0..300 {
            vq.push_snapshot();
            let l = vq.losses(&tokens, None);
            opt.zero_grad();
            l.total.backward();
            opt.clip_and_step(10.0);
        }
        let last = vq.losses(&tokens, None);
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

    /// Tokens of `k` Gaussian clusters whose centres drift together along a fixed direction:
    /// `[rows, 1, dim]` with each row's cluster. `at` in [0, 1] is how far the drift has gone.
    fn drifting_clusters(k: i64, dim: i64, rows: i64, at: f64) -> (Tensor, Vec<i64>) {
        let opts = (Kind::Float, tch::Device::Cpu);
        // Centres 4 apart on the first k axes; the whole set drifts by 12 along the last axis.
        let centres = Tensor::eye(k, opts).pad([0, dim - k], "constant", None) * 4.0;
        let drift = Tensor::zeros([dim], opts);
        let _ = drift.get(dim - 1).fill_(12.0 * at);
        let labels = Tensor::arange(rows, (Kind::Int64, tch::Device::Cpu)).remainder(k);
        let x = centres.index_select(0, &labels) + drift + Tensor::randn([rows, dim], opts) * 0.3;
        (x.unsqueeze(1), Vec::<i64>::try_from(&labels).unwrap())
    }

    /// Trains a fresh module on drifting clusters for `updates` updates of 4 steps each (as the
    /// VQ epochs of a run: EMA step and snapshot after each), then returns, on fresh data at the
    /// end of the drift, the share of entries in use, the perplexity and NMI(code, cluster),
    /// and the same NMI on data of the halfway point, measured at the halfway update.
    fn fit(settings: VqSettings, updates: usize) -> (f64, f64, f64, f64) {
        // One thread: another count rounds otherwise, and the paper module's outcome moves with it.
        tch::set_num_threads(1);
        tch::manual_seed(7);
        let (k, dim) = (4, 8);
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let shape = VqShape { token_dim: dim, context: 1, dim: 16, heads: 4, entries: k };
        let mut vq = Vqgc::new(vs.root() / "vq", shape, 10, settings);
        let mut opt = crate::nn::optim::Adam::new(&vs, "vq", 5e-4, 1e-8, 0.01);
        let measure = |vq: &Vqgc, at: f64| {
            let (tokens, labels) = drifting_clusters(k, dim, 512, at);
            let index = tch::no_grad(|| vq.forward(&tokens).index);
            let codes = Vec::<i64>::try_from(&index).unwrap();
            let pairs: Vec<(i64, i64)> = codes.iter().copied().zip(labels).collect();
            let (used, perplexity) = codebook_usage(&index, k);
            (used, perplexity, crate::nn::information::nmi(&pairs))
        };
        let mut halfway = 0.0;
        for u in 0..updates {
            let at = u as f64 / updates as f64;
            let (tokens, _) = drifting_clusters(k, dim, 256, at);
            vq.initialise_from(&tokens, 256);
            // Rows of one agent each and no step following another: of the assignment terms,
            // only the usage term has anything to act on.
            let masks = Tensor::zeros([256, 1], (Kind::Float, tch::Device::Cpu));
            let layout = Layout { steps: 256, agents: 1, masks: &masks };
            for _ in 0..4 {
                let losses = vq.losses(&tokens, Some(&layout));
                opt.zero_grad();
                losses.total.backward();
                opt.clip_and_step(10.0);
                vq.ema_step(&losses);
            }
            vq.push_snapshot();
            if u == updates / 2 {
                halfway = measure(&vq, at).2;
            }
        }
        let (used, perplexity, nmi) = measure(&vq, 1.0);
        (used, perplexity, nmi, halfway)
    }

    /// Walkers on a line, `rows` of them for `steps` steps, each heading one way throughout
    /// (`x_t = x_0 + 0.3 d t`, `x_0` spread over [-3, 3], `d = +-1`): token windows of the last
    /// two positions `[steps * rows, 2, 1]` in time order, the masks (0 at each walk's start)
    /// and each row's heading.
    fn walkers(rows: i64, steps: i64) -> (Tensor, Tensor, Vec<i64>) {
        let opts = (Kind::Float, tch::Device::Cpu);
        let start = Tensor::rand([1, rows], opts) * 6.0 - 3.0;
        let heading = Tensor::arange(rows, (Kind::Int64, tch::Device::Cpu)).remainder(2);
        let d = heading.to_kind(Kind::Float) * 2.0 - 1.0;
        let t = Tensor::arange(steps + 1, opts).view([-1, 1]) - 1.0;
        let x = start + t * &d.view([1, rows]) * 0.3;
        let windows = Tensor::stack(&[x.narrow(0, 0, steps), x.narrow(0, 1, steps)], -1);
        let masks = Tensor::ones([steps, rows], opts);
        let _ = masks.get(0).fill_(0.0);
        let labels = Vec::<i64>::try_from(&heading.repeat([steps])).unwrap();
        (windows.view([steps * rows, 2, 1]), masks, labels)
    }

    /// Walkers on a line, `rows` of them for two episodes of `length` steps each and one step of
    /// a third (its start closes the second), each episode from `x_0` in [-1, 1] straight to a
    /// destination at -2 or +2 reached at its last step (and one step before its first on the
    /// same line, so that every window shows the heading): token windows of the last two positions
    /// `[steps * rows, 2, 1]` in time order, the masks (0 at each episode's start) and each row's
    /// destination (0: left, 1: right).
    fn walkers_to_destinations(rows: i64, length: i64) -> (Tensor, Tensor, Vec<i64>) {
        let opts = (Kind::Float, tch::Device::Cpu);
        let episode = || {
            let start = Tensor::rand([1, rows], opts) * 2.0 - 1.0;
            let right = Tensor::rand([1, rows], opts).gt(0.5).to_kind(Kind::Int64);
            let destination = right.to_kind(Kind::Float) * 4.0 - 2.0;
            // Positions at t = -1 (one step of the same walk before the first) through length - 1.
            let t = (Tensor::arange(length + 1, opts).view([-1, 1]) - 1.0) / (length - 1) as f64;
            let x = &start + t * (&destination - &start);
            let windows = Tensor::stack(&[x.narrow(0, 0, length), x.narrow(0, 1, length)], -1);
            (windows, right.expand([length, rows], false))
        };
        let (episodes, destinations): (Vec<Tensor>, Vec<Tensor>) = (0..3).map(|_| episode()).unzip();
        let steps = 2 * length + 1;
        let windows = Tensor::cat(&episodes, 0).narrow(0, 0, steps);
        let masks = Tensor::ones([steps, rows], opts);
        for start in [0, length, 2 * length] {
            let _ = masks.get(start).fill_(0.0);
        }
        let labels = Vec::<i64>::try_from(&Tensor::cat(&destinations, 0).narrow(0, 0, steps).flatten(0, 1)).unwrap();
        (windows.view([steps * rows, 2, 1]), masks, labels)
    }

    /// NMI(entry, label) of a two-entry module with `settings` (on the sphere, with the usage
    /// term) trained for 600 steps on fresh batches of `data` (token windows, masks, labels).
    fn trained_nmi(settings: VqSettings, data: impl Fn() -> (Tensor, Tensor, Vec<i64>)) -> f64 {
        tch::set_num_threads(1);
        tch::manual_seed(3);
        let settings = VqSettings { space: VqSpace::Sphere, usage_coef: 0.1, ..settings };
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let shape = VqShape { token_dim: 1, context: 2, dim: 16, heads: 4, entries: 2 };
        let mut vq = Vqgc::new(vs.root() / "vq", shape, 10, settings);
        let mut opt = crate::nn::optim::Adam::new(&vs, "vq", 5e-3, 1e-8, 0.0);
        for _ in 0..600 {
            let (tokens, masks, _) = data();
            let steps = masks.size()[0];
            vq.initialise_from(&tokens, masks.size()[1]);
            let layout = Layout { steps, agents: 1, masks: &masks };
            let losses = vq.losses(&tokens, Some(&layout));
            opt.zero_grad();
            losses.total.backward();
            opt.clip_and_step(10.0);
            vq.push_snapshot();
        }
        let (tokens, _, labels) = data();
        let codes = Vec::<i64>::try_from(&tch::no_grad(|| vq.forward(&tokens).index)).unwrap();
        crate::nn::information::nmi(&codes.into_iter().zip(labels).collect::<Vec<_>>())
    }

    /// NMI(entry, heading) of a module trained on walkers, predicting `predict_steps` ahead.
    fn heading_nmi(predict_steps: usize) -> f64 {
        trained_nmi(VqSettings { predict_steps, ..Default::default() }, || walkers(64, 10))
    }

    #[test]
    fn a_decoder_that_predicts_ahead_makes_the_entries_carry_the_heading_the_present_does_not_show() {
        // Predicting two steps ahead from the present position, the entry must say which way the
        // walker goes; reconstructing the window, two entries split it by where it is.
        let (ahead, window) = (heading_nmi(2), heading_nmi(0));
        assert!(ahead >= 0.8, "NMI(entry, heading) {ahead} predicting ahead");
        assert!(window < 0.5 * ahead, "reconstructing, NMI(entry, heading) {window} against {ahead} ahead");
    }

    #[test]
    fn each_row_is_told_the_last_step_of_its_episode_when_it_ends_inside_the_batch() {
        // Two rows over six steps: one with episodes starting at 0 and 3, one at 0, 2 and 5.
        let masks = Tensor::from_slice(&[0f32, 0., 1., 1., 1., 0., 0., 1., 1., 1., 1., 0.]).view([6, 2]);
        let (last, inside) = episode_last_steps(&masks);
        let last = Vec::<i64>::try_from(&last.flatten(0, 1)).unwrap();
        let inside = Vec::<bool>::try_from(&inside.flatten(0, 1)).unwrap();
        // Row 0: steps 0-2 end at 2; steps 3-5 run past the batch (their own step, not inside).
        // Row 1: steps 0-1 end at 1, steps 2-4 at 4; step 5 runs past the batch.
        assert_eq!(last, vec![2, 1, 2, 1, 2, 4, 3, 4, 4, 4, 5, 5]);
        assert_eq!(inside, vec![true, true, true, true, true, true, false, true, false, true, false, false]);
    }

    #[test]
    fn a_decoder_that_predicts_the_episode_end_makes_the_entries_name_the_destination() {
        // Where a walker ends is not in its present position; from a window of two it shows in
        // which way it goes, so the entry can carry it. Reconstructing the window, the two entries
        // split the walkers by where they are.
        let data = || walkers_to_destinations(64, 10);
        let end = trained_nmi(VqSettings { predict_end: true, ..Default::default() }, data);
        let window = trained_nmi(VqSettings::default(), data);
        let seen = format!("NMI(entry, destination) {end} predicting the episode's end, {window} reconstructing");
        assert!(end >= 0.8, "{seen}");
        assert!(window < 0.5 * end, "{seen}");
    }

    /// VQ-VAE's practice: the sphere, the EMA k-means codebook with restarts, commitment 0.25.
    fn ema_kmeans() -> VqSettings {
        VqSettings {
            space: VqSpace::Sphere,
            codebook_update: CodebookUpdate::Ema,
            init: VqInit::Kmeans,
            dead_share: 0.01,
            beta: 0.25,
            ..Default::default()
        }
    }

    #[test]
    fn the_ema_kmeans_module_keeps_every_entry_on_drifting_clusters_and_follows_them() {
        let (used, perplexity, nmi, halfway) = fit(ema_kmeans(), 200);
        assert_eq!(used, 1.0, "every entry in use");
        assert!(perplexity >= 0.9 * 4.0, "perplexity {perplexity}");
        assert!(nmi >= 0.9 && halfway >= 0.9, "NMI(code, cluster) {nmi} at the end, {halfway} halfway");
    }

    /// The `grouped` preset's module (the sphere, the paper's codebook loss and commitment, and
    /// the usage term; the split and consistency terms have no env-steps here to act on): every
    /// entry stays in use, unlike the paper's, but it merges clusters the EMA k-means module
    /// keeps apart.
    #[test]
    fn the_sphere_module_keeps_every_entry_but_merges_clusters() {
        let settings = VqSettings { space: VqSpace::Sphere, usage_coef: 0.1, ..Default::default() };
        let (used, perplexity, nmi, halfway) = fit(settings, 200);
        let seen = format!("used {used}, perplexity {perplexity}, NMI {nmi} (halfway {halfway})");
        assert!(used == 1.0 && perplexity > 2.5, "every entry in use: {seen}");
        assert!(perplexity < 0.9 * 4.0 && nmi < 0.9, "short of the EMA k-means module: {seen}");
    }

    /// What the paper's settings (raw space, gradient codebook, beta = 1, `L_P`) do on the same
    /// data: they lose entries, and the codes no longer tell the clusters apart (the grouped
    /// module's targets are missed on every count).
    #[test]
    fn the_paper_module_loses_entries_on_drifting_clusters() {
        let (used, perplexity, nmi, halfway) = fit(VqSettings::default(), 200);
        let seen = format!("used {used}, perplexity {perplexity}, NMI {nmi} (halfway {halfway})");
        assert!(used < 1.0 && perplexity < 0.9 * 4.0, "entries lost: {seen}");
        assert!(nmi < 0.9 && halfway < 0.9, "clusters merged: {seen}");
    }
}
