//! Invariant slot attention's keys and values on positions relative to each slot, fused for
//! inference. burn's ops build them as (B, S, N, D) tensors, `relu(k0 + r)` and `relu(v0 + r)`
//! with `r` each token's relative position mapped to D channels, several such tensors per
//! pass (100 MB each for the embedded default's batch of 32), and then reduce each to a score
//! per token or a value per slot. That traffic was half the embedded encoder's time. Here
//! each (frame, slot) pair makes its keys and values one token at a time and reduces them at
//! once, so nothing of size B x S x N x D exists. Training's tracked tensors keep burn's ops.

use burn::tensor::Tensor;
use rayon::prelude::*;

use super::{dispatch_simd, to_tensor, untracked_flex};

/// The per-token parts of a binder's keys and values and how relative positions enter them,
/// read once per forward pass.
pub(crate) struct RelativeAttention {
    /// f0(K x) and f0(V x), (B, N, D).
    keys: Vec<f32>,
    values: Vec<f32>,
    /// Each frame's token positions, (B, N, 2).
    grid: Vec<f32>,
    /// The relative position's x and y rows and its bias, mapped to D channels: (3, D).
    code: Vec<f32>,
    shape: (usize, usize, usize),
    sigma: f32,
    autodiff: bool,
}

/// A flex f32 tensor's values in row-major order, when it is outside any autodiff graph.
fn untracked_values<const R: usize>(x: &Tensor<R>) -> Option<Vec<f32>> {
    untracked_flex(x.clone()).ok()?;
    x.clone().into_data().try_into_vec::<f32>().ok()
}

impl RelativeAttention {
    /// keys, values: (B, 1, N, D); grid: (B, 1, N, 2); code: the x row, the y row and the bias
    /// of the relative positions' map, each (1, 1, 1, D); relative positions are
    /// `(grid - S_p) / (S_s * sigma)`. None where a tensor is tracked (training) or not f32.
    pub(crate) fn new(keys: &Tensor<4>, values: &Tensor<4>, grid: &Tensor<4>, code: [&Tensor<4>; 3], sigma: f32) -> Option<Self> {
        let [b, _, n, d] = keys.dims();
        let mut rows = Vec::with_capacity(3 * d);
        for part in code {
            rows.extend(untracked_values(part)?);
        }
        Some(RelativeAttention {
            keys: untracked_values(keys)?,
            values: untracked_values(values)?,
            grid: untracked_values(grid)?,
            code: rows,
            shape: (b, n, d),
            sigma,
            autodiff: keys.is_autodiff(),
        })
    }

    /// Each slot's query against every token's key, `relu(k0 + r) · q`: queries (B, S, D) ->
    /// (B, S, N). None for tracked queries.
    pub(crate) fn scores(&self, s_p: &Tensor<4>, s_s: &Tensor<4>, queries: &Tensor<3>) -> Option<Tensor<3>> {
        self.per_slot(&self.keys, s_p, s_s, queries, self.shape.1, |row, keys, grid, slot, q| dispatch_simd!(score_row(row, keys, grid, &self.code, slot, q)))
    }

    /// Each slot's values pooled by its attention, `sum_n a_n relu(v0 + r)_n`: attention
    /// (B, S, N) -> (B, S, D). None for tracked weights.
    pub(crate) fn pooled_values(&self, s_p: &Tensor<4>, s_s: &Tensor<4>, attention: &Tensor<3>) -> Option<Tensor<3>> {
        self.per_slot(&self.values, s_p, s_s, attention, self.shape.2, |pooled, values, grid, slot, a| dispatch_simd!(pool_row(pooled, values, grid, &self.code, slot, a)))
    }

    /// One output row of `width` per (frame, slot) pair, in parallel: `row(out, the frame's
    /// per-token part of `tokens` (N, D), its grid (N, 2), the slot, the pair's row of `per_slot`)`.
    fn per_slot(&self, tokens: &[f32], s_p: &Tensor<4>, s_s: &Tensor<4>, per_slot: &Tensor<3>, width: usize, row: impl Fn(&mut [f32], &[f32], &[f32], Slot, &[f32]) + Sync) -> Option<Tensor<3>> {
        let (b, n, d) = self.shape;
        let [_, s, stride] = per_slot.dims();
        let (positions, spreads, inputs) = (untracked_values(s_p)?, untracked_values(s_s)?, untracked_values(per_slot)?);
        let mut out = vec![0.0f32; b * s * width];
        out.par_chunks_mut(width).enumerate().for_each(|(pair, out)| {
            let frame = pair / s;
            let slot = Slot { x: positions[2 * pair], y: positions[2 * pair + 1], sx: spreads[2 * pair] * self.sigma, sy: spreads[2 * pair + 1] * self.sigma };
            row(out, &tokens[frame * n * d..(frame + 1) * n * d], &self.grid[frame * n * 2..(frame + 1) * n * 2], slot, &inputs[pair * stride..(pair + 1) * stride]);
        });
        Some(to_tensor(out, [b, s, width], self.autodiff))
    }
}

/// A slot's position and the divisors of its relative coordinates, `S_s * sigma`.
#[derive(Clone, Copy)]
struct Slot {
    x: f32,
    y: f32,
    sx: f32,
    sy: f32,
}

/// A token's relative-position code added to its per-token part, through a relu, into `out`:
/// relu(base + (rx * code_x + ry * code_y + bias)), the order of burn's ops.
#[inline(always)]
fn relative_row(out: &mut [f32], base: &[f32], code: &[f32], rx: f32, ry: f32) {
    let d = base.len();
    let (cx, rest) = code.split_at(d);
    let (cy, bias) = rest.split_at(d);
    for ((((o, &k), &x), &y), &c) in out.iter_mut().zip(base).zip(cx).zip(cy).zip(bias) {
        *o = (k + (rx * x + ry * y + c)).max(0.0);
    }
}

const LANES: usize = 16;

#[inline(always)]
fn score_row(row: &mut [f32], keys: &[f32], grid: &[f32], code: &[f32], slot: Slot, q: &[f32]) {
    let d = q.len();
    let mut key = vec![0.0f32; d];
    for ((score, k), g) in row.iter_mut().zip(keys.chunks_exact(d)).zip(grid.chunks_exact(2)) {
        relative_row(&mut key, k, code, (g[0] - slot.x) / slot.sx, (g[1] - slot.y) / slot.sy);
        // Lane-wise partial sums so that the dot product vectorises.
        let mut lanes = [0.0f32; LANES];
        let (mut kc, mut qc) = (key.chunks_exact(LANES), q.chunks_exact(LANES));
        for (kc, qc) in (&mut kc).zip(&mut qc) {
            for i in 0..LANES {
                lanes[i] = kc[i].mul_add(qc[i], lanes[i]);
            }
        }
        let tail: f32 = kc.remainder().iter().zip(qc.remainder()).map(|(k, q)| k * q).sum();
        *score = lanes.iter().sum::<f32>() + tail;
    }
}

#[inline(always)]
fn pool_row(pooled: &mut [f32], values: &[f32], grid: &[f32], code: &[f32], slot: Slot, a: &[f32]) {
    let d = pooled.len();
    let mut value = vec![0.0f32; d];
    for ((&w, v), g) in a.iter().zip(values.chunks_exact(d)).zip(grid.chunks_exact(2)) {
        relative_row(&mut value, v, code, (g[0] - slot.x) / slot.sx, (g[1] - slot.y) / slot.sy);
        pooled.iter_mut().zip(&value).for_each(|(p, v)| *p = w.mul_add(*v, *p));
    }
}
