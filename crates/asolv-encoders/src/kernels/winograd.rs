//! 3x3 stride-1 convolutions by Winograd's minimal filtering F(2x2, 3x3) (Lavin and Gray, "Fast
//! Algorithms for Convolutional Neural Networks", 2016): each 2x2 block of outputs ("tile")
//! comes from a 4x4 patch of input in 16 multiply-adds per channel pair instead of 36. The
//! patch and the 3x3 filter are taken to a 4x4 domain (V = Bᵀ d B, U = G g Gᵀ), where the
//! convolution is 16 independent matrix products M_ξ = U_ξ V_ξ over (output channel, input
//! channel, tile), and M comes back as Y = Aᵀ M A. The transforms' coefficients are 0, ±1 and
//! ±1/2, exact in binary, so the result differs from the direct sum by rounding only.
//! ResNet-18's convolutions are almost all of this kind, and half of ResNet-50's multiply-adds;
//! oneDNN runs them direct.

use std::cell::RefCell;

use rayon::prelude::*;

use super::bf16::{Bias, Strided};
use super::{SyncPtr, dispatch_simd, matmul_uncounted, split_by_parity, with_scratch};

/// Points of the transformed domain: a 4x4 patch.
const POINTS: usize = 16;

/// The filters taken to the transformed domain, U_ξ = (G g Gᵀ)_ξ for every (output, input)
/// channel pair, laid out (16, C_out, C_in) so that each U_ξ is one row-major matrix. Computed
/// once per convolution and kept with its weights.
pub(crate) struct WinogradWeights {
    u: Vec<f32>,
    c_out: usize,
    c_in: usize,
}

impl WinogradWeights {
    /// From burn's (C_out, C_in, 3, 3) weights, row-major.
    pub(crate) fn new(weights: &[f32], c_out: usize, c_in: usize) -> Self {
        assert_eq!(weights.len(), c_out * c_in * 9, "3x3 weights for {c_out} x {c_in} channels");
        let mut u = vec![0.0f32; POINTS * c_out * c_in];
        // G = [[1, 0, 0], [1/2, 1/2, 1/2], [1/2, -1/2, 1/2], [0, 0, 1]], applied to a triple.
        let g = |a: f32, b: f32, c: f32| [a, 0.5 * (a + b + c), 0.5 * (a - b + c), c];
        for (pair, f) in weights.chunks_exact(9).enumerate() {
            // G g: each of the filter's three columns, then Gᵀ on each of the four rows.
            let cols = [g(f[0], f[3], f[6]), g(f[1], f[4], f[7]), g(f[2], f[5], f[8])];
            for i in 0..4 {
                for (j, v) in g(cols[0][i], cols[1][i], cols[2][i]).into_iter().enumerate() {
                    u[(i * 4 + j) * c_out * c_in + pair] = v;
                }
            }
        }
        WinogradWeights { u, c_out, c_in }
    }
}

/// Tiles per block: the product's width. A block's V and M should stay in about a core's L2
/// share (`BLOCK_FLOATS`) between the transforms and the products, while the products stay at
/// least `MIN_BLOCK_TILES` wide: narrower ones run the gemm's slowest microkernel (16 rows),
/// which measured 1.5x slower per multiply-add.
const BLOCK_FLOATS: usize = 1 << 18;
const MIN_BLOCK_TILES: usize = 96;

/// Whether a convolution on an (h, w) plane goes this way: the F(2x2, 3x3) geometry, and
/// enough tiles that the 16 products are wide enough to pay for the transforms.
pub(crate) fn applies(kernel: usize, stride: usize, padding: usize, h: usize, w: usize) -> bool {
    const MIN_TILES: usize = 16;
    kernel == 3 && stride == 1 && padding == 1 && h.div_ceil(2) * w.div_ceil(2) >= MIN_TILES
}

/// (B, C_in, H, W) images `xs` -> (B, C_out, H, W) into `out`, every value written and none
/// read (a fresh buffer needs no zeroing): the 3x3 convolution with padding 1 of `u`'s
/// filters, plus `bias`, then ReLU if `relu`. The batch's tile rows, image after image, are
/// cut into blocks, the parallel jobs; where there is one block alone, its transforms and
/// products are shared between the threads.
///
/// SAFETY: `out` must be valid for B C_out H W writes, not overlapping `xs`.
pub(crate) unsafe fn conv3x3(xs: &[f32], [b, c_in, h, w]: [usize; 4], u: &WinogradWeights, bias: &[f32], relu: bool, out: *mut f32) {
    let c_out = u.c_out;
    assert_eq!((u.c_in, xs.len(), bias.len()), (c_in, b * c_in * h * w, c_out));
    let (th, tw) = (h.div_ceil(2), w.div_ceil(2));
    let geometry = Geometry { c_in, c_out, h, w, th, tw };
    let total = b * th;
    let tiles = (BLOCK_FLOATS / (POINTS * (c_in + c_out))).max(MIN_BLOCK_TILES);
    let threads = rayon::current_num_threads();
    // Whole rounds of jobs, so that the last round does not leave a core idle.
    let mut blocks = total.div_ceil(tiles.div_ceil(tw));
    if blocks > 1 || total * tw >= threads * MIN_BLOCK_TILES {
        blocks = blocks.div_ceil(threads) * threads;
    }
    let rows = total.div_ceil(blocks.min(total));
    // The jobs write disjoint output rows through this pointer, each making slices of the rows
    // it writes only.
    let out = SyncPtr(out);
    if rows >= total {
        return geometry.block(xs, u, bias, relu, out, 0..total, true);
    }
    (0..total).step_by(rows).collect::<Vec<_>>().into_par_iter().for_each(|first| geometry.block(xs, u, bias, relu, out, first..(first + rows).min(total), false));
}

thread_local! {
    /// A thread's buffers for [`with_scratch`], kept between blocks and channels: fresh zeroed
    /// ones were 10% of the time (calloc's page faults, memset, free). One for a block's V and
    /// M, one for a transform's rows.
    static BLOCK_SCRATCH: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
    static TRANSFORM_SCRATCH: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// The convolution's sizes: channels, the plane, and its tiles (th rows of tw).
#[derive(Clone, Copy)]
struct Geometry {
    c_in: usize,
    c_out: usize,
    h: usize,
    w: usize,
    th: usize,
    tw: usize,
}

impl Geometry {
    /// The batch's tile rows `rows` (row g is tile row g % th of image g / th): transform
    /// their patches, multiply, transform back into `out` (the batch's (B, C_out, h, w), every
    /// value of it valid for writes), writing only these tile rows' output rows. With `parallel`, each stage is shared among
    /// the threads.
    #[allow(clippy::too_many_arguments)]
    fn block(self, xs: &[f32], u: &WinogradWeights, bias: &[f32], relu: bool, out: SyncPtr<f32>, rows: std::ops::Range<usize>, parallel: bool) {
        let Geometry { c_in, c_out, tw, .. } = self;
        let n = rows.len() * tw;
        // V: (16, C_in, n), then M: (16, C_out, n). The input transform writes all of V, and
        // the products all of M without reading it.
        with_scratch(&BLOCK_SCRATCH, POINTS * (c_in + c_out) * n, |scratch| self.block_in(xs, u, bias, relu, out, rows, parallel, scratch));
    }

    /// [`Self::block`] with V and M in `scratch`.
    #[allow(clippy::too_many_arguments)]
    fn block_in(self, xs: &[f32], u: &WinogradWeights, bias: &[f32], relu: bool, out: SyncPtr<f32>, rows: std::ops::Range<usize>, parallel: bool, scratch: &mut [f32]) {
        let Geometry { c_in, c_out, tw, .. } = self;
        let n = rows.len() * tw;
        let v_addr = SyncPtr(scratch.as_mut_ptr());
        let m_addr = SyncPtr(v_addr.at(POINTS * c_in * n));
        let input = |c: usize| {
            // SAFETY: channel c's values of each V_ξ, which no other job writes.
            let mut points: [&mut [f32]; POINTS] = std::array::from_fn(|xi| unsafe { std::slice::from_raw_parts_mut(v_addr.at((xi * c_in + c) * n), n) });
            dispatch_simd!(transform_input(self, xs, c, rows.clone(), &mut points));
        };
        let product = |xi: usize| {
            let lhs = Strided { ptr: u.u[xi * c_out * c_in..].as_ptr(), row_stride: c_in as isize, col_stride: 1 };
            let rhs = Strided { ptr: v_addr.at(xi * c_in * n), row_stride: n as isize, col_stride: 1 };
            // SAFETY: U_ξ is (C_out, C_in) and V_ξ (C_in, n), row-major and written; M_ξ is
            // (C_out, n), apart from V and written by this job alone.
            unsafe { matmul_uncounted(c_out, n, c_in, m_addr.at(xi * c_out * n), n, Bias::None, lhs, rhs, false) };
        };
        let output = |c: usize| {
            // SAFETY: channel c's values of each M_ξ, written by the products.
            let points: [&[f32]; POINTS] = std::array::from_fn(|xi| unsafe { std::slice::from_raw_parts(m_addr.at((xi * c_out + c) * n), n) });
            dispatch_simd!(transform_output(self, &points, c, bias[c], relu, rows.clone(), out));
        };
        if parallel {
            (0..c_in).into_par_iter().for_each(input);
            (0..POINTS).into_par_iter().for_each(product);
            (0..c_out).into_par_iter().for_each(output);
        } else {
            (0..c_in).for_each(input);
            (0..POINTS).for_each(product);
            (0..c_out).for_each(output);
        }
    }
}

/// Input channel c's patches in the batch's tile rows `rows`, transformed:
/// points[ξ][t] = (Bᵀ d_t B)_ξ for the block's t-th tile, d_t the 4x4 patch at
/// (2 ty - 1, 2 tx - 1) of its image, zero outside the plane. Bᵀ = [[1, 0, -1, 0],
/// [0, 1, 1, 0], [0, -1, 1, 0], [0, 1, 0, -1]] on the rows, then the same on the columns,
/// over the whole block at once so that the loops are long.
#[inline(always)]
fn transform_input(g: Geometry, xs: &[f32], c: usize, rows: std::ops::Range<usize>, points: &mut [&mut [f32]; POINTS]) {
    let Geometry { c_in, h, w, th, tw, .. } = g;
    let n = rows.len() * tw;
    // Patch row r of every tile, as a padded row p (p[j] = x[j - 1]) split by parity, even[i] =
    // p[2i] and odd[i] = p[2i + 1]: tile tx of tile row k reads taps[0..4][k tw + tx] =
    // even[tx], odd[tx], even[tx + 1], odd[tx + 1]. Gathered for the whole block first, so that
    // the arithmetic runs over all n tiles at once rather than tw at a time (7 to 28 on a
    // ResNet, mostly the vector loop's scalar remainder). part[r][j][t] is the patch rows'
    // transform.
    with_scratch(&TRANSFORM_SCRATCH, 2 * (tw + 1) + 20 * n, |scratch| {
        let (even, rest) = scratch.split_at_mut(tw + 1);
        let (odd, rest) = rest.split_at_mut(tw + 1);
        let (taps, part) = rest.split_at_mut(4 * n);
        for r in 0..4 {
            for (k, row) in rows.clone().enumerate() {
                let (image, ty) = (row / th, row % th);
                even.fill(0.0);
                odd.fill(0.0);
                if let Some(iy) = (2 * ty + r).checked_sub(1).filter(|&iy| iy < h) {
                    let line = &xs[((image * c_in + c) * h + iy) * w..][..w];
                    // x[2i] = p[2i + 1] is odd[i]; x[2i + 1] = p[2i + 2] is even[i + 1].
                    split_by_parity(line, odd, &mut even[1..]);
                }
                let at = k * tw;
                taps[at..at + tw].copy_from_slice(&even[..tw]);
                taps[n + at..n + at + tw].copy_from_slice(&odd[..tw]);
                taps[2 * n + at..2 * n + at + tw].copy_from_slice(&even[1..]);
                taps[3 * n + at..3 * n + at + tw].copy_from_slice(&odd[1..]);
            }
            let (d0, d1, d2, d3) = (&taps[..n], &taps[n..2 * n], &taps[2 * n..3 * n], &taps[3 * n..]);
            let (h0, rest) = part[r * 4 * n..(r + 1) * 4 * n].split_at_mut(n);
            let (h1, rest) = rest.split_at_mut(n);
            let (h2, h3) = rest.split_at_mut(n);
            for t in 0..n {
                (h0[t], h1[t], h2[t], h3[t]) = (d0[t] - d2[t], d1[t] + d2[t], d2[t] - d1[t], d1[t] - d3[t]);
            }
        }
        for j in 0..4 {
            let row = |r: usize| &part[(r * 4 + j) * n..(r * 4 + j + 1) * n];
            let [p0, p1, p2, p3] = points.get_disjoint_mut([j, 4 + j, 8 + j, 12 + j]).expect("distinct points");
            let (r0, r1, r2, r3) = (row(0), row(1), row(2), row(3));
            let (p0, p1, p2, p3) = (&mut p0[..n], &mut p1[..n], &mut p2[..n], &mut p3[..n]);
            for t in 0..n {
                (p0[t], p1[t], p2[t], p3[t]) = (r0[t] - r2[t], r1[t] + r2[t], r2[t] - r1[t], r1[t] - r3[t]);
            }
        }
    });
}

/// Output channel c's products in the batch's tile rows `rows` -> its planes in `out` (the
/// batch's (B, C_out, h, w)): Y_t = Aᵀ M_t A + bias (then ReLU), Aᵀ = [[1, 1, 1, 0],
/// [0, 1, -1, -1]], over the whole block at once, then written at output rows 2 ty, 2 ty + 1
/// and columns 2 tx, 2 tx + 1 where those lie inside the plane.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn transform_output(g: Geometry, points: &[&[f32]; POINTS], c: usize, bias: f32, relu: bool, rows: std::ops::Range<usize>, out: SyncPtr<f32>) {
    let Geometry { c_out, h, w, th, tw, .. } = g;
    let n = rows.len() * tw;
    // The column transform's two rows s[i][j][t], then each row's two outputs y[i][jj][t].
    with_scratch(&TRANSFORM_SCRATCH, 12 * n, |scratch| {
        let (s, y) = scratch.split_at_mut(8 * n);
        let (s0, s1) = s.split_at_mut(4 * n);
        for ((j, s0), s1) in s0.chunks_exact_mut(n).enumerate().zip(s1.chunks_exact_mut(n)) {
            let (m0, m1, m2, m3) = (&points[j][..n], &points[4 + j][..n], &points[8 + j][..n], &points[12 + j][..n]);
            for t in 0..n {
                (s0[t], s1[t]) = (m0[t] + m1[t] + m2[t], m1[t] - m2[t] - m3[t]);
            }
        }
        for (si, yi) in s.chunks_exact(4 * n).zip(y.chunks_exact_mut(2 * n)) {
            let (a, rest) = si.split_at(n);
            let (b, rest) = rest.split_at(n);
            let (c, d) = rest.split_at(n);
            let (y0, y1) = yi.split_at_mut(n);
            for t in 0..n {
                (y0[t], y1[t]) = (a[t] + b[t] + c[t] + bias, b[t] - c[t] - d[t] + bias);
            }
            if relu {
                yi.iter_mut().for_each(|v| *v = v.max(0.0));
            }
        }
        for (k, row) in rows.enumerate() {
            let (image, ty) = (row / th, row % th);
            for (oy, yi) in (2 * ty..h.min(2 * ty + 2)).zip(y.chunks_exact(2 * n)) {
                let (y0, y1) = (&yi[k * tw..(k + 1) * tw], &yi[n + k * tw..n + (k + 1) * tw]);
                // SAFETY: row oy of channel c of this image, inside the output; only this job
                // writes it (its tile row, its channel).
                let dst = unsafe { std::slice::from_raw_parts_mut(out.at(((image * c_out + c) * h + oy) * w), w) };
                let pairs = w / 2;
                let (even, odd) = (&y0[..pairs], &y1[..pairs]);
                let interleaved = &mut dst[..2 * pairs];
                for t in 0..pairs {
                    (interleaved[2 * t], interleaved[2 * t + 1]) = (even[t], odd[t]);
                }
                if w % 2 == 1 {
                    dst[w - 1] = y0[tw - 1];
                }
            }
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// The direct sum in f64: (B, C_in, h, w) with (C_out, C_in, 3, 3) filters, padding 1.
    fn direct(xs: &[f32], [b, c_in, h, w]: [usize; 4], weights: &[f32], bias: &[f32], relu: bool) -> Vec<f64> {
        let c_out = bias.len();
        let mut out = vec![0.0f64; b * c_out * h * w];
        for (i, o, y, x) in positions(b, c_out, h, w) {
            let mut sum = bias[o] as f64;
            for c in 0..c_in {
                for (ky, kx) in (0..3).flat_map(|ky| (0..3).map(move |kx| (ky, kx))) {
                    let (iy, ix) = ((y + ky).checked_sub(1), (x + kx).checked_sub(1));
                    if let (Some(iy), Some(ix)) = (iy.filter(|&v| v < h), ix.filter(|&v| v < w)) {
                        sum += xs[((i * c_in + c) * h + iy) * w + ix] as f64 * weights[((o * c_in + c) * 3 + ky) * 3 + kx] as f64;
                    }
                }
            }
            out[((i * c_out + o) * h + y) * w + x] = if relu { sum.max(0.0) } else { sum };
        }
        out
    }

    fn positions(a: usize, b: usize, c: usize, d: usize) -> impl Iterator<Item = (usize, usize, usize, usize)> {
        (0..a).flat_map(move |i| (0..b).flat_map(move |j| (0..c).flat_map(move |k| (0..d).map(move |l| (i, j, k, l)))))
    }

    #[test]
    fn matches_the_direct_sum_in_every_block_layout() {
        // (B, C_in, C_out, h, w): one block shared between the threads (one image, then three
        // in one block); several blocks of one image; blocks that end inside an image (five
        // 12x12 images, 30 tile rows in two blocks of 15); odd sizes, so that the last tile
        // row and column hang over the edge; and the smallest plane that goes this way.
        let cases = [(1, 5, 7, 9, 11), (3, 8, 6, 10, 13), (1, 64, 64, 40, 40), (5, 64, 64, 12, 12), (2, 16, 24, 31, 17), (1, 3, 4, 8, 8)];
        assert!(applies(3, 1, 1, 7, 7) && !applies(3, 1, 1, 6, 7) && !applies(3, 2, 1, 40, 40) && !applies(1, 1, 0, 40, 40));
        for (case, (b, c_in, c_out, h, w)) in cases.into_iter().enumerate() {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(case as u64);
            let mut random = |n: usize| -> Vec<f32> { (0..n).map(|_| rng.random_range(-1.0..1.0)).collect() };
            let (xs, weights, bias) = (random(b * c_in * h * w), random(c_out * c_in * 9), random(c_out));
            let u = WinogradWeights::new(&weights, c_out, c_in);
            for relu in [false, true] {
                let mut out = vec![f32::NAN; b * c_out * h * w];
                // SAFETY: out holds the batch's outputs.
                unsafe { conv3x3(&xs, [b, c_in, h, w], &u, &bias, relu, out.as_mut_ptr()) };
                let reference = direct(&xs, [b, c_in, h, w], &weights, &bias, relu);
                let scale = reference.iter().fold(1.0f64, |m, v| m.max(v.abs()));
                let err = out.iter().zip(&reference).map(|(&o, &r)| (o as f64 - r).abs()).fold(0.0f64, |m, e| if e.is_nan() || m.is_nan() { f64::NAN } else { m.max(e) });
                // f32 rounding of sums of 9 C_in products, a few times the direct gemm's.
                assert!(err < 2e-6 * scale, "case {case} relu {relu}: max error {err} at scale {scale}");
            }
        }
    }

    #[test]
    fn a_centred_unit_filter_passes_the_input_through() {
        // U of the identity filter is the transform of a delta: the convolution returns x.
        let (c, h, w) = (3, 6, 9);
        let mut weights = vec![0.0f32; c * c * 9];
        (0..c).for_each(|o| weights[(o * c + o) * 9 + 4] = 1.0);
        let xs: Vec<f32> = (0..c * h * w).map(|i| i as f32 * 0.25 - 7.0).collect();
        let mut out = vec![0.0f32; xs.len()];
        // SAFETY: out holds the image's outputs.
        unsafe { conv3x3(&xs, [1, c, h, w], &WinogradWeights::new(&weights, c, c), &[0.0; 3], false, out.as_mut_ptr()) };
        assert_eq!(out, xs);
    }
}
