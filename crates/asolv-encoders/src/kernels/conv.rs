//! 2-D convolution for inference, as the ResNet baselines run it: per image, an im2col matrix
//! a few output rows at a time (the 1x1 stride-1 case reads the input as it is) and a gemm with
//! the weight, straight from burn's (C_out, C_in, k, k) layout, into an output that starts as
//! the bias rows; optionally ReLU while those outputs are still in cache. Images go to the two
//! cores in parallel, or a single image's output channels in halves. burn-flex's conv2d converts to NHWC, im2cols in tiles, allocates each tile's
//! product and copies it out: under perf half of a ResNet-50 forward was outside its matmul.
//! In f32, 3x3 stride-1 convolutions go to [`winograd`] instead (2.25x fewer multiply-adds).

use std::cell::RefCell;

use burn::tensor::module::conv2d as burn_conv2d;
use burn::tensor::ops::ConvOptions;
use burn::tensor::{Tensor, activation};
use rayon::prelude::*;

use super::bf16::{Bias, Strided};
use super::winograd::{self, WinogradWeights};
use super::{Matmul, PackedLhs, dispatch_simd, weight_cache, contiguous_f32, count_flops, map_in_place, matmul, matmul_mode, matmul_packed, to_tensor, split_by_parity, untracked_flex, with_scratch};

/// A square convolution's geometry.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConvGeometry {
    pub kernel: usize,
    pub stride: usize,
    pub padding: usize,
}

impl ConvGeometry {
    fn out(&self, size: usize) -> usize {
        (size + 2 * self.padding - self.kernel) / self.stride + 1
    }

    /// The output positions along an axis of `size` inputs whose kernel tap `tap` reads an
    /// input inside it, position o reading o stride + tap - padding; where there are any, the
    /// first reads index start stride + tap - padding >= 0.
    fn inside(&self, size: usize, tap: usize) -> std::ops::Range<usize> {
        let (s, p, out) = (self.stride, self.padding, self.out(size));
        let lo = p.saturating_sub(tap).div_ceil(s).min(out);
        lo..(size + p).saturating_sub(tap).div_ceil(s).clamp(lo, out)
    }
}

/// (B, C_in, H, W) -> (B, C_out, H', W'): `conv(x, weight) + bias`, then ReLU if asked, the
/// weights as the kernel prepares them (packed for bf16, or in Winograd's domain) kept between
/// forwards. Tracked tensors and other dtypes go through burn's conv2d.
pub fn conv2d(x: Tensor<4>, weight: &Tensor<4>, bias: &Tensor<1>, g: ConvGeometry, relu: bool) -> Tensor<4> {
    let burn = |x: Tensor<4>| {
        let options = ConvOptions::new([g.stride; 2], [g.padding; 2], [1, 1], 1);
        let y = burn_conv2d(x, weight.clone(), Some(bias.clone()), options);
        if relu { activation::relu(y) } else { y }
    };
    let [b, c_in, h, w] = x.dims();
    let [c_out, w_in, kh, kw] = weight.dims();
    let (x_flex, autodiff) = match untracked_flex(x) {
        Ok(f) => f,
        Err(x) => return burn(x),
    };
    let weights = untracked_flex(weight.clone()).ok().map(|(w, _)| w);
    let biases = untracked_flex(bias.clone()).ok().map(|(b, _)| b);
    let k = c_in * g.kernel * g.kernel;
    let (Some(xs), Some((weights, ws)), Some(bs)) = (
        contiguous_f32(&x_flex, b * c_in * h * w),
        weights.as_ref().and_then(|t| Some((t, contiguous_f32(t, c_out * k)?))),
        biases.as_ref().and_then(|t| contiguous_f32(t, c_out)),
    ) else {
        return burn(super::x_from(x_flex, autodiff));
    };
    assert_eq!((w_in, kh, kw), (c_in, g.kernel, g.kernel), "weight {:?} for {c_in} channels and kernel {}", weight.dims(), g.kernel);
    let (ho, wo) = (g.out(h), g.out(w));
    let plane = ho * wo;
    if matmul_mode() == Matmul::F32 && winograd::applies(g.kernel, g.stride, g.padding, h, w) {
        let u = weight_cache::prepared(weights, ws, (c_out, c_in), 0, |ws| WinogradWeights::new(ws, c_out, c_in));
        count_flops(2 * (b * c_out * plane * k) as u64);
        // SAFETY: conv3x3 writes all of the fresh buffer.
        let out = unsafe { super::written_by(b * c_out * plane, |out| winograd::conv3x3(xs, [b, c_in, h, w], &u, bs, relu, out)) };
        return to_tensor(out, [b, c_out, ho, wo], autodiff);
    }
    let direct = g.kernel == 1 && g.stride == 1 && g.padding == 0;
    // In bf16, the weights rounded and packed once for every block of every image.
    let packed_weights = PackedLhs::of_weight(weights, ws, c_out, k);
    let mut out: Vec<f32> = Vec::with_capacity(b * c_out * plane);
    // One image per job; a single image's output channels are split between the cores instead.
    // Each job's matmuls write all of its image's values (the bias first), so nothing is zeroed.
    out.spare_capacity_mut()[..b * c_out * plane].par_chunks_mut(c_out * plane).enumerate().for_each(|(i, out)| {
        let image = &xs[i * c_in * h * w..(i + 1) * c_in * h * w];
        let out: *mut f32 = out.as_mut_ptr().cast();
        // Output columns [first, first + n) of every channel from the (k, n) patch matrix rhs.
        let product = |first: usize, n: usize, rhs: &[f32]| {
            let cols_view = Strided { ptr: rhs.as_ptr(), row_stride: n as isize, col_stride: 1 };
            // Output channels [c0, c1), one single-threaded gemm. A single image's channels go
            // to the two cores in halves: the gemm's own threading synchronises too often on
            // a ResNet's small late-stage products (batch 1 took 0.072 s that way, 0.057 so).
            let out_addr = out as usize;
            let channels = |c0: usize, c1: usize| {
                let out = out_addr as *mut f32;
                // SAFETY: out is this image's (c_out, plane), row-major, and first + n <= plane;
                // ws is (c_out, k) and rhs (k, n), both row-major and of exactly those lengths;
                // c0 <= c1 <= c_out.
                let w_view = Strided { ptr: unsafe { ws.as_ptr().add(c0 * k) }, row_stride: k as isize, col_stride: 1 };
                unsafe { matmul(c1 - c0, n, k, out.add(c0 * plane + first), plane, Bias::Rows(&bs[c0..c1]), w_view, cols_view, false) };
            };
            if let Some(weights) = &packed_weights {
                // SAFETY: as in `channels`. A single image's channels are shared between the
                // cores by the bf16 product itself, which packs rhs once for both.
                unsafe { matmul_packed(c_out, n, k, out.add(first), plane, Bias::Rows(bs), weights, cols_view, b == 1) };
            } else if b == 1 {
                // Halves on a multiple of 16 rows, the microkernel's height.
                let half = (c_out.div_ceil(32) * 16).min(c_out);
                rayon::join(|| channels(0, half), || channels(half, c_out));
            } else {
                channels(0, c_out);
            }
            if relu {
                for ch in 0..c_out {
                    // SAFETY: the matmul has just written these n values of channel ch.
                    let row = unsafe { std::slice::from_raw_parts_mut(out.add(ch * plane + first), n) };
                    dispatch_simd!(relu_slice(row));
                }
            }
        };
        if direct {
            product(0, plane, image);
        } else {
            // The patch matrix a few output rows at a time, so that it is still in cache when
            // the gemm reads it (a whole ResNet stage-1 image's is 7 MB).
            let rows = block_rows(k, ho, wo);
            // im2col writes every value of a block.
            with_scratch(&PATCHES, k * rows * wo, |cols| {
                for first_row in (0..ho).step_by(rows) {
                    let n = rows.min(ho - first_row) * wo;
                    let block = &mut cols[..k * n];
                    im2col(image, [c_in, h, w], g, wo, first_row..first_row + n / wo, block, b == 1);
                    product(first_row * wo, n, block);
                }
            });
        }
    });
    // SAFETY: every image's values were written above.
    unsafe { out.set_len(b * c_out * plane) };
    to_tensor(out, [b, c_out, ho, wo], autodiff)
}

thread_local! {
    /// A thread's patch matrix for [`with_scratch`], kept between images and convolutions: a
    /// fresh zeroed one per image was 4% of a bf16 ResNet-18 forward (memset) under perf.
    static PATCHES: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// Patch-matrix floats per block: about a core's L2 share, while a block keeps at least
/// `MIN_BLOCK_COLUMNS` columns (the gemm packs the weights once per block; fewer columns than
/// that would spend more time packing than multiplying).
const BLOCK_FLOATS: usize = 1 << 17;
const MIN_BLOCK_COLUMNS: usize = 256;

/// Output rows per patch-matrix block for K = C k k patch rows and `wo` output columns.
fn block_rows(k: usize, ho: usize, wo: usize) -> usize {
    (BLOCK_FLOATS / (k * wo)).max(MIN_BLOCK_COLUMNS.div_ceil(wo)).clamp(1, ho)
}

/// One image (C, H, W) -> its patch matrix for the output rows `rows` (each `wo` wide), rows of
/// the matrix ordered (channel, ky, kx) as the weight's columns are; zeros where a patch
/// overlaps the padding. Every value of `cols` is written. Rows are filled in parallel when
/// `parallel` (a batch of one image; otherwise the images are the parallel jobs).
fn im2col(image: &[f32], dims: [usize; 3], g: ConvGeometry, wo: usize, rows: std::ops::Range<usize>, cols: &mut [f32], parallel: bool) {
    let n = rows.len() * wo;
    let fill = |(r, row): (usize, &mut [f32])| im2col_row(image, dims, g, wo, rows.clone(), r, row);
    if parallel {
        cols.par_chunks_mut(n).enumerate().for_each(fill);
    } else {
        cols.chunks_mut(n).enumerate().for_each(fill);
    }
}

/// Row `r` = (channel, ky, kx) of the patch matrix: for each output position in output rows
/// `rows`, the input value under kernel tap (ky, kx), or 0 in the padding.
fn im2col_row(image: &[f32], [_, h, w]: [usize; 3], g: ConvGeometry, wo: usize, rows: std::ops::Range<usize>, r: usize, row: &mut [f32]) {
    let (k, s, p) = (g.kernel, g.stride, g.padding);
    let (ch, ky, kx) = (r / (k * k), r / k % k, r % k);
    let plane = &image[ch * h * w..(ch + 1) * h * w];
    // Output columns whose input column ox s + kx - p lies inside the image.
    let std::ops::Range { start: lo, end: hi } = g.inside(w, kx);
    if lo == hi {
        return row.fill(0.0);
    }
    for (oy, dst) in rows.zip(row.chunks_exact_mut(wo)) {
        let Some(iy) = (oy * s + ky).checked_sub(p).filter(|&iy| iy < h) else {
            dst.fill(0.0);
            continue;
        };
        let src = &plane[iy * w..(iy + 1) * w];
        let first = lo * s + kx - p;
        dst[..lo].fill(0.0);
        dst[hi..].fill(0.0);
        let dst = &mut dst[lo..hi];
        if s == 1 {
            dst.copy_from_slice(&src[first..first + dst.len()]);
        } else {
            dst.iter_mut().zip(src[first..].iter().step_by(s)).for_each(|(d, &v)| *d = v);
        }
    }
}

/// `relu(x + residual)`, a residual block's end, in one pass into `x`'s buffer where nothing
/// else holds it.
pub fn add_relu(x: Tensor<4>, residual: Tensor<4>) -> Tensor<4> {
    let shape = x.dims();
    let n = shape.iter().product::<usize>();
    let held = untracked_flex(residual.clone()).ok().filter(|(r, _)| residual.dims() == shape && contiguous_f32(r, n).is_some());
    let Some((r, _)) = held else {
        return activation::relu(x + residual);
    };
    let rs = contiguous_f32(&r, n).expect("checked above");
    map_in_place(x, |x| activation::relu(x + residual.clone()), |offset, v| {
        dispatch_simd!(add_relu_slice(v, &rs[offset..]));
    })
}

/// One plane (h, w) -> its max pool `out` (h', w'): for each row the maximum over each window's
/// columns, one kernel tap at a time, then over each window's rows. Before, the columns were
/// folded window by window, scalar: 8% of a bf16 ResNet-18 forward under perf.
#[inline(always)]
fn max_pool_plane(plane: &[f32], [h, w]: [usize; 2], g: ConvGeometry, out: &mut [f32]) {
    let (ho, wo) = (g.out(h), g.out(w));
    let (k, s, p) = (g.kernel, g.stride, g.padding);
    let mut rows = vec![f32::NEG_INFINITY; h * wo];
    // At stride 2 each row split by parity first, so that every tap reads a contiguous run.
    let (mut even, mut odd) = (vec![0.0f32; w.div_ceil(2)], vec![0.0f32; w / 2]);
    for (row, src) in rows.chunks_exact_mut(wo).zip(plane.chunks_exact(w)) {
        if s == 2 {
            split_by_parity(src, &mut even, &mut odd);
        }
        for kx in 0..k {
            // Output columns whose tap kx, column ox s + kx - p, lies inside the row.
            let std::ops::Range { start: lo, end: hi } = g.inside(w, kx);
            if lo == hi {
                continue;
            }
            let (dst, first) = (&mut row[lo..hi], lo * s + kx - p);
            let taps = match s {
                1 => &src[first..],
                2 if first % 2 == 0 => &even[first / 2..],
                2 => &odd[first / 2..],
                _ => {
                    dst.iter_mut().zip(src[first..].iter().step_by(s)).for_each(|(d, &v)| *d = d.max(v));
                    continue;
                }
            };
            dst.iter_mut().zip(taps).for_each(|(d, &v)| *d = d.max(v));
        }
    }
    for (oy, dst) in out.chunks_exact_mut(wo).enumerate().take(ho) {
        let (a, e) = ((oy * s).saturating_sub(p), (oy * s + k - p).min(h));
        dst.fill(f32::NEG_INFINITY);
        for row in rows[a * wo..e * wo].chunks_exact(wo) {
            dst.iter_mut().zip(row).for_each(|(d, &v)| *d = d.max(v));
        }
    }
}

/// v = max(v, 0), compiled for the CPU's vector unit by `dispatch_simd!`: as a plain loop,
/// SSE2's, the ReLU and residual passes were 8% of a bf16 ResNet-18 forward under perf.
#[inline(always)]
fn relu_slice(v: &mut [f32]) {
    v.iter_mut().for_each(|x| *x = x.max(0.0));
}

/// v = max(v + r, 0), as [`relu_slice`].
#[inline(always)]
fn add_relu_slice(v: &mut [f32], r: &[f32]) {
    v.iter_mut().zip(r).for_each(|(v, &r)| *v = (*v + r).max(0.0));
}

/// (B, C, H, W) -> (B, C, H', W'): the maximum over each window (padding never wins), as
/// `max_pool2d` computes it for finite inputs; a horizontal then a vertical pass per plane, so
/// the second vectorises. burn-flex's pooling is a scalar loop, a tenth of a ResNet-50 forward.
pub fn max_pool2d(x: Tensor<4>, g: ConvGeometry) -> Tensor<4> {
    let [b, c, h, w] = x.dims();
    let burn = |x: Tensor<4>| {
        use burn::tensor::ops::MaxPoolOptions;
        burn::tensor::module::max_pool2d(x, MaxPoolOptions::new([g.kernel; 2]).with_stride([g.stride; 2]).with_padding([g.padding; 2]))
    };
    let (flex, autodiff) = match untracked_flex(x) {
        Ok(f) => f,
        Err(x) => return burn(x),
    };
    let Some(xs) = contiguous_f32(&flex, b * c * h * w) else {
        return burn(super::x_from(flex, autodiff));
    };
    let (ho, wo) = (g.out(h), g.out(w));
    let mut out = vec![0.0f32; b * c * ho * wo];
    out.par_chunks_mut(ho * wo).zip(xs.par_chunks(h * w)).for_each(|(out, plane)| dispatch_simd!(max_pool_plane(plane, [h, w], g, out)));
    to_tensor(out, [b, c, ho, wo], autodiff)
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Device, TensorData};
    use rand::{Rng, SeedableRng};

    fn random<const D: usize>(shape: [usize; D], seed: u64) -> Tensor<D> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let v: Vec<f32> = (0..shape.iter().product()).map(|_| rng.random_range(-1.0..1.0)).collect();
        Tensor::from_data(TensorData::new(v, shape), &Device::flex())
    }

    #[test]
    fn matches_burns_conv2d_for_every_resnet_shape() {
        // Stem (7x7 / 2), 3x3 at stride 1 and 2, 1x1 direct and strided (downsample), one
        // image and several, odd sizes so that padding meets both edges unevenly; the last two
        // are wide enough for the patch matrix to come in blocks of output rows, the last
        // block shorter; single images with more than 16 output channels split them unevenly
        // between the cores (32 + 8, 32 + 21).
        let cases = [
            (2, 3, 8, 23, 7, 2),
            (3, 5, 6, 9, 3, 1),
            (1, 4, 7, 11, 3, 2),
            (2, 6, 5, 8, 1, 1),
            (1, 6, 4, 9, 1, 2),
            (2, 64, 4, 30, 3, 1),
            (1, 64, 5, 61, 3, 2),
            (1, 8, 40, 9, 3, 1),
            (1, 8, 53, 10, 1, 1),
        ];
        assert_eq!((block_rows(576, 30, 32), block_rows(576, 31, 32)), (8, 8), "several blocks in the last two cases");
        for (i, (b, c_in, c_out, size, kernel, stride)) in cases.into_iter().enumerate() {
            let g = ConvGeometry { kernel, stride, padding: kernel / 2 };
            let x = random([b, c_in, size, size + 2], i as u64);
            let w = random([c_out, c_in, kernel, kernel], 10 + i as u64);
            let bias = random([c_out], 20 + i as u64);
            for relu in [false, true] {
                let ours = conv2d(x.clone(), &w, &bias, g, relu);
                let options = ConvOptions::new([stride; 2], [g.padding; 2], [1, 1], 1);
                let mut theirs = burn_conv2d(x.clone(), w.clone(), Some(bias.clone()), options);
                if relu {
                    theirs = activation::relu(theirs);
                }
                assert_eq!(ours.dims(), theirs.dims());
                let (a, e) = (ours.into_data().try_into_vec::<f32>().unwrap(), theirs.into_data().try_into_vec::<f32>().unwrap());
                let err = a.iter().zip(&e).map(|(a, e)| (a - e).abs()).fold(0.0f32, f32::max);
                // Relative to the outputs' scale: sums of 576 products round differently.
                let scale = e.iter().fold(1.0f32, |m, v| m.max(v.abs()));
                assert!(err < 1e-6 * scale, "case {i} relu {relu}: max error {err} at scale {scale}");
            }
        }
    }

    #[test]
    fn planes_narrower_than_the_kernel_match_burns_conv2d() {
        // Width 1 under a 7x7 stride-2 kernel: the first taps read no column at all.
        let g = ConvGeometry { kernel: 7, stride: 2, padding: 3 };
        let (x, w, bias) = (random([1, 2, 3, 1], 50), random([4, 2, 7, 7], 51), random([4], 52));
        let ours = conv2d(x.clone(), &w, &bias, g, false);
        let theirs = burn_conv2d(x, w, Some(bias), ConvOptions::new([2; 2], [3; 2], [1, 1], 1));
        assert_eq!(ours.dims(), theirs.dims());
        let (a, e) = (ours.into_data().try_into_vec::<f32>().unwrap(), theirs.into_data().try_into_vec::<f32>().unwrap());
        assert!(a.iter().zip(&e).all(|(a, e)| (a - e).abs() < 1e-5), "{a:?} against {e:?}");
    }

    #[test]
    fn add_relu_matches_burns() {
        let (x, r) = (random([2, 3, 4, 5], 40), random([2, 3, 4, 5], 41));
        let theirs = activation::relu(x.clone() + r.clone()).into_data().try_into_vec::<f32>().unwrap();
        // Shared (a clone is alive) and unshared input buffers.
        assert_eq!(add_relu(x.clone(), r.clone()).into_data().try_into_vec::<f32>().unwrap(), theirs);
        assert_eq!(add_relu(x, r).into_data().try_into_vec::<f32>().unwrap(), theirs);
    }

    #[test]
    fn max_pool_matches_burns() {
        // Strides 1, 2 and 3 (the three column paths), widths of both parities, and a plane
        // narrower than the padding (taps with no column inside).
        for (i, (h, w, kernel, stride)) in [(112, 113, 3, 2), (9, 10, 3, 2), (8, 9, 3, 1), (10, 11, 2, 2), (11, 12, 3, 3), (2, 1, 5, 1)].into_iter().enumerate() {
            let g = ConvGeometry { kernel, stride, padding: kernel / 2 };
            let x = random([2, 3, h, w], 30 + i as u64);
            let options = burn::tensor::ops::MaxPoolOptions::new([kernel; 2]).with_stride([stride; 2]).with_padding([g.padding; 2]);
            let theirs = burn::tensor::module::max_pool2d(x.clone(), options);
            let ours = max_pool2d(x, g);
            assert_eq!(ours.dims(), theirs.dims(), "case {i}");
            assert_eq!(ours.into_data().try_into_vec::<f32>().unwrap(), theirs.into_data().try_into_vec::<f32>().unwrap(), "case {i}");
        }
    }

    #[test]
    fn tracked_inputs_keep_burns_conv() {
        let device = Device::flex().autodiff();
        let x = random([1, 2, 5, 5], 1).autodiff().require_grad();
        let (w, b) = (random([3, 2, 3, 3], 2).autodiff(), random([3], 3).autodiff());
        let y = conv2d(x, &w, &b, ConvGeometry { kernel: 3, stride: 1, padding: 1 }, true);
        assert!(y.is_tracked());
        assert_eq!(y.device(), device);
    }
}
