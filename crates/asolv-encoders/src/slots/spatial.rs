//! SOLV's spatial binder: invariant slot attention (Biza et al.) over one frame's tokens, with a
//! learned position (`S_p`) and scale (`S_s`) per slot and keys/values computed on token
//! positions relative to each slot.

use burn::module::{Module, Param};
use burn::nn::{Dropout, DropoutConfig, LayerNorm, Linear};
use burn::tensor::activation::{relu, sigmoid, softmax, tanh};
use burn::tensor::{Int, Tensor};

use super::{SlotConfig, abs_grid_values};
use crate::kernels::binder::RelativeAttention;
use crate::weights::{Init, ParamLoader};

/// SOLV's `sigma`: relative positions are divided by `S_s * 5`.
const SIGMA: f32 = 5.0;
const EPSILON: f32 = 1e-8;
const LN_EPS: f64 = 1e-5;

/// PyTorch's `nn.GRUCell` (gate order r, z, n), two matmuls per step.
#[derive(Module, Debug)]
pub struct GruCell {
    ih: Linear,
    hh: Linear,
}

impl GruCell {
    fn load(l: &mut ParamLoader, dim: usize) -> Self {
        GruCell {
            ih: l.linear_from("weight_ih", Some("bias_ih"), dim, 3 * dim),
            hh: l.linear_from("weight_hh", Some("bias_hh"), dim, 3 * dim),
        }
    }

    /// x, h: (.., D) -> (.., D)
    pub fn forward<const R: usize>(&self, x: Tensor<R>, h: Tensor<R>) -> Tensor<R> {
        let gi = self.ih.forward(x).chunk(3, R - 1);
        let gh = self.hh.forward(h.clone()).chunk(3, R - 1);
        let r = sigmoid(gi[0].clone() + gh[0].clone());
        let z = sigmoid(gi[1].clone() + gh[1].clone());
        let n = tanh(gi[2].clone() + r * gh[2].clone());
        (z.clone().neg() + 1.0) * n + z * h
    }
}

/// SOLV's residual pre-norm MLP: `x + dropout(layer2(relu(layer1(norm(x)))))`.
#[derive(Module, Debug)]
pub struct ResidualMlp {
    norm: LayerNorm,
    layer1: Linear,
    layer2: Linear,
    dropout: Dropout,
}

impl ResidualMlp {
    fn load(l: &mut ParamLoader, dim: usize, hidden: usize) -> Self {
        ResidualMlp {
            norm: l.layer_norm("norm", dim, LN_EPS),
            layer1: l.linear("layer1", dim, hidden, true),
            layer2: l.linear("layer2", hidden, dim, true),
            dropout: DropoutConfig::new(0.1).init(),
        }
    }

    fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let h = self.layer2.forward(relu(self.layer1.forward(self.norm.forward(x.clone()))));
        x + self.dropout.forward(h)
    }
}

/// Each slot's attention-weighted mean position on the grid (`S_p`) and spread (`S_s`):
/// attn (B, S, 1, N'), grid (B, S, N', 2) -> both (B, S, 1, 2).
pub(crate) fn position_and_spread(attn: Tensor<4>, grid: Tensor<4>) -> (Tensor<4>, Tensor<4>) {
    let s_p = attn.clone().matmul(grid.clone());
    let s_s = attn.matmul((grid - s_p.clone()).powi_scalar(2)).sqrt();
    (s_p, s_s)
}

/// The spread of a slot that attends to every token of `grid` (B, 1, N, 2) alike: (B, 1, 1, 2).
fn whole_spread(grid: Tensor<4>) -> Tensor<4> {
    let [b, _, n, _] = grid.dims();
    let uniform = Tensor::<4>::ones([b, 1, 1, n], &grid.device()) / n as f32;
    position_and_spread(uniform, grid).1
}

/// Grid positions relative to each slot, in units of `sigma * S_s`: `(grid - S_p) / (S_s * 5)`.
pub(crate) fn relative(grid: Tensor<4>, s_p: Tensor<4>, s_s: Tensor<4>) -> Tensor<4> {
    (grid - s_p) / (s_s * SIGMA)
}

#[derive(Module, Debug)]
pub struct SpatialBinder {
    abs_grid: Param<Tensor<4>>,
    slots: Param<Tensor<3>>,
    s_p: Param<Tensor<4>>,
    s_s: Param<Tensor<4>>,
    /// Maps relative positions for the decoder (`s_bind.h`, used by SOLV's `get_rel_grid`).
    pub(crate) h: Linear,
    q: Linear,
    k: Linear,
    v: Linear,
    g: Linear,
    f0: Linear,
    f2: Linear,
    norm: LayerNorm,
    gru: GruCell,
    mlp: ResidualMlp,
    init_ln0: LayerNorm,
    init_fc1: Linear,
    init_fc3: Linear,
    init_ln4: LayerNorm,
    final_layer: Linear,
    iters: usize,
    slot_dim: usize,
    /// [`SlotConfig::seeded_starts`].
    seeded: bool,
}

/// One pass over one batch of frames.
pub struct SpatialOutput {
    /// (B, S, D_slot)
    pub slots: Tensor<3>,
    /// Last pass's attention, normalised over tokens: (B, S, N').
    pub attn: Tensor<3>,
    /// Last pass's assignment of each token to the slots, the attention's softmax over slots
    /// before it is normalised over tokens: (B, S, N'), summing to 1 over S.
    pub assign: Tensor<3>,
}

impl SpatialBinder {
    /// Loads `abs_grid, slots, S_s, S_p, h, Q, norm, gru, mlp, K, V, g, f.{0,2}, initial_mlp.{0,1,3,4},
    /// final_layer` (SOLV's `s_bind.*` without the prefix).
    pub fn load(l: &mut ParamLoader, c: &SlotConfig) -> Self {
        let d = c.slot_dim;
        let s = c.num_slots;
        let n = c.tokens();
        let bound = (6.0 / (s + d) as f32).sqrt(); // xavier_uniform_ on (1, S, D)
        // Seeded starts replace the learned ones, which then stay as loaded, untrained.
        let learned = !c.seeded_starts;
        SpatialBinder {
            // SOLV's abs_grid is a parameter with requires_grad=False: saved, never trained.
            abs_grid: l.param("abs_grid", [1, 1, n, 2], Init::Values(abs_grid_values(c.grid.0, c.grid.1))).set_require_grad(false),
            slots: l.param("slots", [1, s, d], Init::Uniform(bound)).set_require_grad(learned),
            s_s: l.param("S_s", [1, s, 1, 2], Init::Normal(0.02)).set_require_grad(learned),
            s_p: l.param("S_p", [1, s, 1, 2], Init::Normal(0.02)).set_require_grad(learned),
            h: l.linear("h", 2, d, true),
            q: l.linear("Q", d, d, false),
            k: l.linear("K", d, d, false),
            v: l.linear("V", d, d, false),
            g: l.linear("g", 2, d, true),
            f0: l.linear("f.0", d, d, true),
            f2: l.linear("f.2", d, d, true),
            norm: l.layer_norm("norm", d, LN_EPS),
            gru: l.scope("gru", |l| GruCell::load(l, d)),
            mlp: l.scope("mlp", |l| ResidualMlp::load(l, d, 4 * d)),
            init_ln0: l.layer_norm("initial_mlp.0", c.input_dim, LN_EPS),
            init_fc1: l.linear("initial_mlp.1", c.input_dim, c.input_dim, true),
            init_fc3: l.linear("initial_mlp.3", c.input_dim, d, true),
            init_ln4: l.layer_norm("initial_mlp.4", d, LN_EPS),
            final_layer: l.linear("final_layer", d, d, true),
            iters: c.iters,
            slot_dim: d,
            seeded: c.seeded_starts,
        }
    }

    /// Every slot's first pass placed at the grid's centre with the whole grid's spread, fixed
    /// instead of learned: the first attention then tells slots apart by content alone, and
    /// positions follow from it. (Learned starting positions, under a fixed camera, let each
    /// slot claim a region of the frame whatever is in it; asolv's from-scratch default.)
    pub fn with_centred_start(mut self) -> Self {
        let spreads = whole_spread(self.abs_grid.val()).repeat_dim(1, self.s_s.dims()[1]); // (1, S, 1, 2)
        self.s_s = Param::initialized(self.s_s.id, spreads).set_require_grad(false);
        self.s_p = Param::initialized(self.s_p.id, self.s_p.val().zeros_like()).set_require_grad(false);
        self
    }

    /// `abs_grid` rows of the given tokens: (B, 1, N', 2); all tokens when `token_indices` is None.
    pub(crate) fn token_grid(&self, batch: usize, token_indices: Option<Tensor<2, Int>>) -> Tensor<4> {
        let grid = self.abs_grid.val();
        let n = grid.dims()[2];
        match token_indices {
            None => grid.expand([batch, 1, n, 2]),
            Some(idx) => {
                let [b, n_keep] = idx.dims();
                grid.reshape([n, 2]).select(0, idx.reshape([b * n_keep])).reshape([b, 1, n_keep, 2])
            }
        }
    }

    /// The full grid: (1, 1, N, 2).
    pub(crate) fn full_grid(&self) -> Tensor<4> {
        self.abs_grid.val()
    }

    /// Each frame's starting slots: (B, S, D_slot), positions and spreads (B, S, 1, 2). SOLV's
    /// are learned, one set for every frame. Seeded, slot `k` starts as the embedded features
    /// `x` (B, N', D_slot) of the frame's `k`-th farthest token ([`farthest_tokens`] of its
    /// `inputs`), at that token's grid position with the whole grid's spread: every slot then
    /// begins on something different in the frame, a small object included, where learned
    /// starts share the frame by position and leave small objects inside larger slots.
    fn starts(&self, inputs: Option<Tensor<3>>, x: Tensor<3>, grid: Tensor<4>) -> (Tensor<3>, Tensor<4>, Tensor<4>) {
        let [b, n, d] = x.dims();
        let s = self.slots.dims()[1];
        let Some(inputs) = inputs else {
            return (self.slots.val().expand([b, s, d]), self.s_p.val().expand([b, s, 1, 2]), self.s_s.val().expand([b, s, 1, 2]));
        };
        let seeds = farthest_tokens(super::standardised_tokens(inputs.detach()), s).unsqueeze_dim::<3>(2); // (B, S, 1)
        let slots = x.gather(1, seeds.clone().expand([b, s, d]));
        let s_p = grid.clone().reshape([b, n, 2]).gather(1, seeds.expand([b, s, 2])).reshape([b, s, 1, 2]);
        (slots, s_p, whole_spread(grid).expand([b, s, 1, 2]))
    }

    /// inputs: (B, N', D_in) backbone tokens; token_indices: (B, N') their grid positions
    /// (None = all N tokens in order). Returns slots (B, S, D_slot) and attention (B, S, N').
    pub fn forward(&self, inputs: Tensor<3>, token_indices: Option<Tensor<2, Int>>) -> SpatialOutput {
        let [b, n, _] = inputs.dims();
        let d = self.slot_dim;
        let s = self.slots.dims()[1];
        let seed_inputs = self.seeded.then(|| inputs.clone());
        let x = self.init_fc1.forward(self.init_ln0.forward(inputs));
        let embedded = self.init_ln4.forward(self.init_fc3.forward(relu(x))); // (B, N', D)
        let x = embedded.clone().unsqueeze_dim::<4>(1); // (B, 1, N', D)
        // SOLV computes keys f(K x + g(rel)) and values f(V x + g(rel)) for every slot and
        // token, f = f2 . relu . f0. Everything but the relu is affine, which gives the same
        // result in far fewer operations:
        // - f0(K x + g(rel)) = f0(K x) + rel (W_g W_0) + b_g W_0: f0 runs once per token, not
        //   once per slot, token and iteration;
        // - a key only enters through k . q = relu(..) (W_2 q) + b_2 . q, so f2 is applied to
        //   the query, not to every key;
        // - the attention over tokens sums to 1, so sum_n a_n f2(h_n) = f2(sum_n a_n h_n): f2
        //   runs on the update, not on every value.
        let k0 = self.f0.forward(self.k.forward(x.clone())); // (B, 1, N', D)
        let v0 = self.f0.forward(self.v.forward(x));
        let w0 = self.f0.weight.val(); // (D, D), burn's (in, out)
        let rel_weight = self.g.weight.val().matmul(w0.clone()); // (2, D): rows for x and y
        let rel_x = rel_weight.clone().narrow(0, 0, 1).reshape([1, 1, 1, d]);
        let rel_y = rel_weight.narrow(0, 1, 1).reshape([1, 1, 1, d]);
        let rel_bias = self.g.bias.as_ref().expect("g has a bias").val().unsqueeze_dim::<2>(0).matmul(w0).reshape([1, 1, 1, d]);
        let w2_t = self.f2.weight.val().transpose(); // (out, in)
        let b2 = self.f2.bias.as_ref().expect("f.2 has a bias").val();
        let grid = self.token_grid(b, token_indices); // (B, 1, N', 2)
        // Inference builds keys and values token by token; training, burn's (B, S, N', D) tensors.
        let fused = RelativeAttention::new(&k0, &v0, &grid, [&rel_x, &rel_y, &rel_bias], SIGMA);

        let (mut slots, mut s_p, mut s_s) = self.starts(seed_inputs, embedded, grid.clone());
        let mut last = None;
        for t in 0..=self.iters {
            let prev = slots.clone();
            slots = self.norm.forward(slots);
            let q = self.q.forward(slots.clone()); // (B, S, D)
            let q_in = q.clone().reshape([b * s, d]).matmul(w2_t.clone()).reshape([b, s, d]); // W_2 q
            let q_b = (q * b2.clone().unsqueeze::<3>()).sum_dim(2); // b_2 . q, (B, S, 1)
            // Each token's position relative to each slot, mapped to D channels: (B, S, N', D).
            let code = |s_p: &Tensor<4>, s_s: &Tensor<4>| {
                let rel = relative(grid.clone(), s_p.clone(), s_s.clone()); // (B, S, N', 2)
                rel.clone().narrow(3, 0, 1) * rel_x.clone() + rel.narrow(3, 1, 1) * rel_y.clone() + rel_bias.clone()
            };
            let (scores, hv) = match fused.as_ref().and_then(|f| f.scores(&s_p, &s_s, &q_in).map(|scores| (f, scores))) {
                Some((f, scores)) => (scores, Err(f)),
                None => {
                    let rel = code(&s_p, &s_s);
                    let hk = relu(k0.clone() + rel.clone());
                    (hk.matmul(q_in.unsqueeze_dim::<4>(3)).reshape([b, s, n]), Ok(relu(v0.clone() + rel)))
                }
            };
            let dots = (scores + q_b) * (d as f32).powf(-0.5);
            let assign = softmax(dots, 1);
            let a = assign.clone() + EPSILON;
            let a = a.clone() / a.sum_dim(2); // (B, S, N')
            let a4 = a.clone().unsqueeze_dim::<4>(2); // (B, S, 1, N')
            let pooled = match hv {
                Ok(hv) => a4.clone().matmul(hv).reshape([b, s, d]),
                Err(f) => f.pooled_values(&s_p, &s_s, &a).unwrap_or_else(|| a4.clone().matmul(relu(v0.clone() + code(&s_p, &s_s))).reshape([b, s, d])),
            };
            let updates = self.f2.forward(pooled);
            (s_p, s_s) = position_and_spread(a4, grid.clone().expand([b, s, n, 2]));
            if t != self.iters {
                slots = self.gru.forward(updates, prev);
                slots = self.mlp.forward(slots);
            }
            last = Some((a, assign));
        }
        let (attn, assign) = last.expect("at least one pass");
        SpatialOutput { slots: self.final_layer.forward(slots), attn, assign }
    }
}

/// Per frame of tokens (B, N, D), `count` of them chosen one after another, each the farthest
/// (squared distance) from those chosen before, the first the farthest from the frame's mean:
/// (B, count) token indices. Deterministic (farthest-point sampling, the greedy half of
/// k-means++ seeding): the far tokens of a frame are its distinct things, however few tokens
/// each covers.
pub fn farthest_tokens(tokens: Tensor<3>, count: usize) -> Tensor<2, Int> {
    let [b, n, d] = tokens.dims();
    let distance_to = |point: Tensor<3>| (tokens.clone() - point).powi_scalar(2).sum_dim(2).reshape([b, n]);
    let mut nearest = distance_to(tokens.clone().mean_dim(1));
    let mut chosen = Vec::with_capacity(count);
    for k in 0..count {
        let pick = nearest.clone().argmax(1); // (B, 1)
        let point = tokens.clone().gather(1, pick.clone().unsqueeze_dim::<3>(2).expand([b, 1, d]));
        let distance = distance_to(point);
        nearest = if k == 0 { distance } else { nearest.min_pair(distance) };
        chosen.push(pick);
    }
    Tensor::cat(chosen, 1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::slots::SlotConfig;

    #[test]
    fn inference_builds_keys_and_values_as_burns_ops_do() {
        use rand::{Rng, SeedableRng};
        let flex = burn::tensor::Device::flex();
        let autodiff = flex.clone().autodiff();
        let c = SlotConfig { num_slots: 5, slot_dim: 40, iters: 3, grid: (6, 7), input_dim: 24, context_frames: 0, decoder_hidden: 8, target_dim: 8, background_layer: false, segmentation: Default::default(), pixels: Default::default(), seeded_starts: false };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let values: Vec<f32> = (0..2 * 42 * 24).map(|_| rng.random_range(-2.0..2.0)).collect();
        let kept: Vec<i64> = (0..2).flat_map(|f| (0..42).filter(move |t| (t + f) % 3 != 0)).collect(); // 28 of 42 per frame
        for indices in [None, Some(kept)] {
            let n = indices.as_ref().map_or(42, |k| k.len() / 2);
            let run = |device: &burn::tensor::Device| {
                let mut inputs = Tensor::<3>::from_data(burn::tensor::TensorData::new(values.clone(), [2, 42, 24]), device);
                let indices = indices.clone().map(|k| Tensor::<2, Int>::from_data(burn::tensor::TensorData::new(k, [2, n]), device));
                if let Some(idx) = &indices {
                    inputs = inputs.gather(1, idx.clone().unsqueeze_dim::<3>(2).expand([2, n, 24]));
                }
                let mut binder = SpatialBinder::load(&mut ParamLoader::random(3, device), &c);
                binder.mlp.dropout = DropoutConfig::new(0.0).init(); // active on an autodiff device
                binder.forward(inputs, indices)
            };
            let (fused, burn_ops) = (run(&flex), run(&autodiff));
            assert!(burn_ops.slots.is_tracked() && !fused.slots.is_tracked(), "training's tensors take burn's ops, inference's the fused kernels");
            for (name, a, b) in [("slots", fused.slots, burn_ops.slots), ("attention", fused.attn, burn_ops.attn), ("assignment", fused.assign, burn_ops.assign)] {
                let (a, b) = (a.into_data().try_into_vec::<f32>().unwrap(), b.into_data().try_into_vec::<f32>().unwrap());
                let scale = b.iter().fold(0.0f32, |m, v| m.max(v.abs()));
                let err = a.iter().zip(&b).fold(0.0f32, |m, (x, y)| m.max((x - y).abs()));
                assert!(err <= 1e-5 * scale, "{name}, {n} tokens: max difference {err} against values up to {scale}");
            }
        }
    }

    #[test]
    fn farthest_tokens_are_chosen_one_after_another_farthest_from_those_before() {
        let device = burn::tensor::Device::flex();
        // One frame of five 1-d tokens: 0, 0, 1, 10, 9 (mean 4). Farthest from the mean: 10
        // (token 3); then from 10: 0 (token 0, the first of two); then from {10, 0}: 1 or 9
        // both at 1, the first (token 2); then 9 (token 4, at 1 from 10).
        let tokens = Tensor::<3>::from_data(burn::tensor::TensorData::new(vec![0.0f32, 0.0, 1.0, 10.0, 9.0], [1, 5, 1]), &device);
        let picked: Vec<i64> = farthest_tokens(tokens, 4).try_into_vec_as::<i64>().unwrap();
        assert_eq!(picked, vec![3, 0, 2, 4]);
    }

    #[test]
    fn seeded_slots_start_as_the_farthest_tokens_at_their_positions() {
        let device = burn::tensor::Device::flex();
        let c = SlotConfig { num_slots: 2, slot_dim: 8, iters: 1, grid: (2, 2), input_dim: 8, context_frames: 0, decoder_hidden: 8, target_dim: 8, background_layer: false, segmentation: Default::default(), pixels: Default::default(), seeded_starts: true };
        let binder = SpatialBinder::load(&mut ParamLoader::random(1, &device), &c);
        assert!(!binder.slots.is_require_grad() && !binder.s_p.is_require_grad() && !binder.s_s.is_require_grad(), "the learned starts are not trained");
        // Four tokens of +-1 (already standardised), at squared distances 8.5, 4.5, 4.5, 4.5
        // from their mean and 0, 16, 16, 24 from token 0: the seeds are tokens 0 and 3.
        let inputs: Vec<f32> = [[1, 1, -1, 1, 1, -1, -1, -1], [1, -1, 1, -1, 1, -1, -1, 1], [1, 1, -1, -1, -1, -1, 1, 1], [1, -1, 1, -1, -1, -1, 1, 1]].iter().flatten().map(|&v| v as f32).collect();
        let inputs = Tensor::<3>::from_data(burn::tensor::TensorData::new(inputs, [1, 4, 8]), &device);
        let x = Tensor::<3>::from_data(burn::tensor::TensorData::new((0..32).map(|i| i as f32).collect::<Vec<f32>>(), [1, 4, 8]), &device);
        let (slots, s_p, s_s) = binder.starts(Some(inputs), x, binder.token_grid(1, None));
        let slots: Vec<f32> = slots.try_into_vec_as::<f32>().unwrap();
        assert_eq!(slots[..8], (0..8).map(|i| i as f32).collect::<Vec<_>>()[..], "slot 0 is token 0's embedding");
        assert_eq!(slots[8..], (24..32).map(|i| i as f32).collect::<Vec<_>>()[..], "slot 1 is token 3's");
        // abs_grid puts token 0 at (x, y) = (-1, -1) and token 3 at (1, 1); the grid's spread
        // is 1 along each.
        let s_p: Vec<f32> = s_p.try_into_vec_as::<f32>().unwrap();
        assert_eq!(s_p, vec![-1.0, -1.0, 1.0, 1.0]);
        let s_s: Vec<f32> = s_s.try_into_vec_as::<f32>().unwrap();
        assert!(s_s.iter().all(|v| (v - 1.0).abs() < 1e-6), "the whole grid's spread: {s_s:?}");
    }

    #[test]
    fn a_centred_start_places_every_slot_at_the_grid_centre_with_its_spread_untrained() {
        let device = burn::tensor::Device::flex();
        let c = SlotConfig { num_slots: 3, slot_dim: 8, iters: 1, grid: (3, 4), input_dim: 8, context_frames: 0, decoder_hidden: 8, target_dim: 8, background_layer: false, segmentation: Default::default(), pixels: Default::default(), seeded_starts: false };
        let binder = SpatialBinder::load(&mut ParamLoader::random(1, &device), &c).with_centred_start();
        let s_p: Vec<f32> = binder.s_p.val().try_into_vec_as::<f32>().unwrap();
        let s_s: Vec<f32> = binder.s_s.val().try_into_vec_as::<f32>().unwrap();
        assert!(s_p.iter().all(|&v| v == 0.0));
        // Columns at -1, -1/3, 1/3, 1 and rows at -1, 0, 1: standard deviations sqrt(5/9), sqrt(2/3).
        for pair in s_s.chunks(2) {
            assert!((pair[0] - (5.0f32 / 9.0).sqrt()).abs() < 1e-6 && (pair[1] - (2.0f32 / 3.0).sqrt()).abs() < 1e-6, "{pair:?}");
        }
        assert!(!binder.s_p.is_require_grad() && !binder.s_s.is_require_grad());
    }
}
