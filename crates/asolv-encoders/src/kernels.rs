//! CPU kernels for the ViT's inference hot spots, where burn-flex spends time outside its
//! matmul: GELU (libm `erff` per element), attention (scalar `expf` in its softmax, plus the
//! permute copies around it) and linear layers (each output allocated as bytes, zeroed, then
//! copied to realign it). Under perf these were a third of a ViT forward's time.
//!
//! They run only on f32 tensors outside an autodiff graph (inference, the frozen backbone; an
//! untracked tensor on an autodiff device comes back on it, untracked): a tracked tensor,
//! another dtype or a masked attention goes through burn's own ops, so training's gradients are
//! untouched. The loops are plain Rust that LLVM vectorises; each is compiled a second time for
//! AVX-512 and for AVX2 + FMA and picked at run time. Matmuls go through [`matmul`]: to the
//! gemm crate (burn-flex's own, called directly) in f32, or, with [`set_matmul`]`(Bf16)`, in
//! bf16 on AMX ([`amx`]) or on AVX-512 BF16 ([`dpbf16`]).

pub(crate) mod amx;
pub(crate) mod bf16;
pub(crate) mod binder;
pub mod conv;
pub(crate) mod dpbf16;
mod weight_cache;
pub(crate) mod winograd;

use std::cell::RefCell;
use std::sync::atomic::{AtomicU8, AtomicU64, Ordering};
use std::thread::LocalKey;

use bf16::{Bias, LeftOperand, PackedA, RightOperand, Strided};
use burn::nn::Linear;
use burn::tensor::activation;
use burn::tensor::{DType, Tensor, TensorData};
use burn_flex::{Flex, FlexTensor};
use rayon::prelude::*;

/// Compiles `$body` (an `#[inline(always)]` function over slices) for the widest vector unit
/// the CPU has, picked once per call.
macro_rules! dispatch_simd {
    ($body:ident($($arg:expr),*)) => {{
        #[cfg(target_arch = "x86_64")]
        {
            #[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl,fma")]
            unsafe fn avx512<F: FnOnce()>(f: F) { f() }
            #[target_feature(enable = "avx2,fma")]
            unsafe fn avx2<F: FnOnce()>(f: F) { f() }
            if std::arch::is_x86_feature_detected!("avx512f")
                && std::arch::is_x86_feature_detected!("avx512bw")
                && std::arch::is_x86_feature_detected!("avx512dq")
                && std::arch::is_x86_feature_detected!("avx512vl")
                && std::arch::is_x86_feature_detected!("fma")
            {
                // SAFETY: the features were detected on this CPU.
                unsafe { avx512(#[inline(always)] || $body($($arg),*)) }
            } else if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
                // SAFETY: as above.
                unsafe { avx2(#[inline(always)] || $body($($arg),*)) }
            } else {
                $body($($arg),*)
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            $body($($arg),*)
        }
    }};
}
pub(crate) use dispatch_simd;

/// e^x in f32 for x in [-87, 88] (clamped outside): e^x = 2^n e^r with n = round(x / ln 2) and
/// |r| <= ln(2)/2, e^r by its Taylor series to r^7 (truncation error below 6e-9).
#[inline(always)]
fn exp(x: f32) -> f32 {
    // Adding 1.5 * 2^23 rounds to an integer held in the low mantissa bits.
    const ROUND: f32 = 12_582_912.0;
    // ln 2 split in two (Cody and Waite) so that n * LN2_HI is exact.
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    let x = x.max(-87.0).min(88.0);
    let t = x.mul_add(std::f32::consts::LOG2_E, ROUND);
    let n = t - ROUND;
    let r = n.mul_add(-LN2_LO, n.mul_add(-LN2_HI, x));
    let mut p: f32 = 1.0 / 5040.0;
    for c in [1.0 / 720.0, 1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5, 1.0, 1.0] {
        p = p.mul_add(r, c);
    }
    let exponent = t.to_bits().wrapping_sub(ROUND.to_bits()).wrapping_add(127) << 23;
    p * f32::from_bits(exponent)
}

/// GELU with the exact (erf) form, x * Φ(x), as PyTorch's default and DINOv2 use it.
/// Φ comes from erfc(|x|/√2) by the Chebyshev fit of Numerical Recipes (§6.2, fractional error
/// below 1.2e-7 everywhere), which keeps the negative tail accurate too.
#[inline(always)]
fn gelu_scalar(x: f32) -> f32 {
    const ERFC: [f32; 10] = [
        0.170_872_77, -0.822_152_23, 1.488_515_87, -1.135_203_98, 0.278_868_07,
        -0.186_288_06, 0.096_784_18, 0.374_091_96, 1.000_023_68, -1.265_512_23,
    ];
    let z = x.abs() * std::f32::consts::FRAC_1_SQRT_2;
    let t = 1.0 / 0.5f32.mul_add(z, 1.0);
    let mut p = 0.0f32;
    for c in ERFC {
        p = p.mul_add(t, c);
    }
    let half_erfc = 0.5 * t * exp(p - z * z);
    x * if x >= 0.0 { 1.0 - half_erfc } else { half_erfc }
}

#[inline(always)]
fn gelu_slice(v: &mut [f32]) {
    for x in v {
        *x = gelu_scalar(*x);
    }
}

/// CLIP's QuickGELU, x * sigmoid(1.702 x).
#[inline(always)]
fn quick_gelu_scalar(x: f32) -> f32 {
    x / (1.0 + exp(-1.702 * x))
}

#[inline(always)]
fn quick_gelu_slice(v: &mut [f32]) {
    for x in v {
        *x = quick_gelu_scalar(*x);
    }
}

/// gelu(x + b) on whole rows of `bias.len()` values.
#[inline(always)]
fn bias_gelu_rows(rows: &mut [f32], bias: &[f32]) {
    for row in rows.chunks_exact_mut(bias.len()) {
        for (x, b) in row.iter_mut().zip(bias) {
            *x = gelu_scalar(*x + b);
        }
    }
}

#[inline(always)]
fn bias_quick_gelu_rows(rows: &mut [f32], bias: &[f32]) {
    for row in rows.chunks_exact_mut(bias.len()) {
        for (x, b) in row.iter_mut().zip(bias) {
            *x = quick_gelu_scalar(*x + b);
        }
    }
}

#[inline(always)]
fn add_bias_rows(rows: &mut [f32], bias: &[f32]) {
    for row in rows.chunks_exact_mut(bias.len()) {
        row.iter_mut().zip(bias).for_each(|(x, b)| *x += b);
    }
}

/// residual + (x + b) * scale on whole rows (scale 1 where there is none).
#[inline(always)]
fn bias_residual_rows(rows: &mut [f32], bias: &[f32], residual: &[f32], scale: Option<&[f32]>) {
    let n = bias.len();
    for (row, res) in rows.chunks_exact_mut(n).zip(residual.chunks_exact(n)) {
        match scale {
            Some(s) => row.iter_mut().zip(bias).zip(res).zip(s).for_each(|(((x, b), r), s)| *x = (*x + b).mul_add(*s, *r)),
            None => row.iter_mut().zip(bias).zip(res).for_each(|((x, b), r)| *x = *x + b + r),
        }
    }
}

/// Softmax of each row, in place; returns nothing to normalise later: the row sums to 1.
#[inline(always)]
fn softmax_rows(rows: &mut [f32], len: usize) {
    for row in rows.chunks_exact_mut(len) {
        let inv = exp_row(row);
        row.iter_mut().for_each(|x| *x *= inv);
    }
}

/// Softmax of each row rounded to bf16 into `out`'s rows, `stride` apart (their values past
/// `len` left as they are), for a product to read: `rows` is left holding e^(x - max).
#[inline(always)]
fn softmax_rows_rounded(rows: &mut [f32], len: usize, out: &mut [u16], stride: usize) {
    for (row, out) in rows.chunks_exact_mut(len).zip(out.chunks_mut(stride)) {
        let inv = exp_row(row);
        out[..len].iter_mut().zip(row.iter()).for_each(|(o, &x)| *o = bf16::to_bf16(x * inv));
    }
}

/// e^(x - max) of a row, in place, and 1 / their sum.
#[inline(always)]
fn exp_row(row: &mut [f32]) -> f32 {
    const LANES: usize = 16;
    // Lane-wise partial maxima and sums so that the reductions vectorise.
    let mut lanes = [f32::NEG_INFINITY; LANES];
    let mut chunks = row.chunks_exact(LANES);
    for c in &mut chunks {
        for i in 0..LANES {
            lanes[i] = lanes[i].max(c[i]);
        }
    }
    let max = chunks.remainder().iter().chain(&lanes).fold(f32::NEG_INFINITY, |a, &b| a.max(b));
    let mut sums = [0.0f32; LANES];
    let mut chunks = row.chunks_exact_mut(LANES);
    for c in &mut chunks {
        for i in 0..LANES {
            c[i] = exp(c[i] - max);
            sums[i] += c[i];
        }
    }
    let mut sum: f32 = sums.iter().sum();
    for x in chunks.into_remainder() {
        *x = exp(*x - max);
        sum += *x;
    }
    1.0 / sum
}

/// An f32 tensor outside any autodiff graph, as the flex tensor holding it, and whether it
/// lives on an autodiff device; otherwise the tensor back, for burn's ops.
pub(crate) fn untracked_flex<const D: usize>(x: Tensor<D>) -> Result<(FlexTensor, bool), Tensor<D>> {
    untracked_flex_of(x, DType::F32)
}

/// [`untracked_flex`] for a tensor of `dtype`.
fn untracked_flex_of<const D: usize>(x: Tensor<D>, dtype: DType) -> Result<(FlexTensor, bool), Tensor<D>> {
    if x.dtype() != dtype || x.is_tracked() {
        return Err(x);
    }
    let autodiff = x.is_autodiff();
    let plain = x.without_autodiff();
    match plain.clone().try_into_primitive::<Flex>() {
        Ok(flex) => Ok((flex, autodiff)),
        Err(_) => Err(if autodiff { plain.autodiff() } else { plain }),
    }
}

/// The `n` f32 values of a flex tensor that holds exactly them, contiguously from its start.
pub(crate) fn contiguous_f32(t: &FlexTensor, n: usize) -> Option<&[f32]> {
    t.as_slice::<f32>().filter(|v| v.len() == n && t.bytes().len() == 4 * n)
}

/// A kernel's output as a tensor on the input's kind of device.
fn to_tensor<const D: usize>(values: Vec<f32>, shape: [usize; D], autodiff: bool) -> Tensor<D> {
    x_from(FlexTensor::from_data(TensorData::new(values, shape)), autodiff)
}

/// A flex tensor back as a tensor, on an autodiff device if it came from one.
pub(crate) fn x_from<const D: usize>(flex: FlexTensor, autodiff: bool) -> Tensor<D> {
    let out = Tensor::from_primitive::<Flex>(flex);
    if autodiff { out.autodiff() } else { out }
}

/// GELU (erf form). Same values as `burn::tensor::activation::gelu` within 2e-7 relative.
pub fn gelu<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    map_in_place(x, activation::gelu, |_, v| dispatch_simd!(gelu_slice(v)))
}

/// CLIP's QuickGELU, x * sigmoid(1.702 x).
pub fn quick_gelu<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    map_in_place(x, |x| x.clone() * activation::sigmoid(x * 1.702), |_, v| dispatch_simd!(quick_gelu_slice(v)))
}

/// Values per parallel job of an elementwise kernel.
const MAP_CHUNK: usize = 1 << 14;

/// An elementwise kernel over the tensor's values, in place when its buffer is not shared;
/// `fallback` (burn's ops) where the kernels do not apply. The kernel gets each chunk's offset
/// in the flat values with the chunk.
fn map_in_place<const D: usize>(x: Tensor<D>, fallback: impl FnOnce(Tensor<D>) -> Tensor<D>, kernel: impl Fn(usize, &mut [f32]) + Sync) -> Tensor<D> {
    let shape = x.dims();
    let (mut flex, autodiff) = match untracked_flex(x) {
        Ok(f) => f,
        Err(x) => return fallback(x),
    };
    let n = shape.iter().product::<usize>();
    let apply = |v: &mut [f32]| v.par_chunks_mut(MAP_CHUNK).enumerate().for_each(|(i, v)| kernel(i * MAP_CHUNK, v));
    if contiguous_f32(&flex, n).is_some() && let Some(values) = flex.try_storage_mut::<f32>() {
        apply(values);
        return x_from(flex, autodiff);
    }
    let mut values = flex.to_contiguous().as_slice::<f32>().expect("contiguous").to_vec();
    apply(&mut values);
    to_tensor(values, shape, autodiff)
}

/// How the kernels compute f32 matrix products.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Matmul {
    /// f32 FMAs on the vector units (the gemm crate). The default.
    F32,
    /// Inputs rounded to bf16, products summed in f32, as PyTorch's bf16 autocast does: on AMX's
    /// tiles, else on AVX-512 BF16's dot products, else (neither) with FMAs on rounded copies.
    /// About 3 significant digits per input.
    Bf16,
}

/// "f32" or "bf16", as `--matmul` and the Python bindings take it.
impl std::str::FromStr for Matmul {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "f32" => Ok(Matmul::F32),
            "bf16" => Ok(Matmul::Bf16),
            other => Err(format!("{other:?}: f32 or bf16")),
        }
    }
}

static MATMUL: AtomicU8 = AtomicU8::new(0);

/// Sets how every later matrix product in the process is computed.
pub fn set_matmul(mode: Matmul) {
    MATMUL.store(mode as u8, Ordering::Relaxed);
}

pub fn matmul_mode() -> Matmul {
    if MATMUL.load(Ordering::Relaxed) == 0 { Matmul::F32 } else { Matmul::Bf16 }
}

/// Whether this CPU multiplies bf16 in hardware (AMX or AVX-512 BF16), so that
/// [`Matmul::Bf16`] is faster than f32.
pub fn bf16_hardware() -> bool {
    amx::available() || dpbf16::available()
}

/// The bf16 kernels, AMX's tiles first.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Bf16Kernel {
    Amx,
    DotProducts,
}

impl Bf16Kernel {
    /// The kernel [`matmul`] runs now: none in f32 or without bf16 hardware.
    fn current() -> Option<Self> {
        match matmul_mode() {
            Matmul::F32 => None,
            Matmul::Bf16 if amx::available() => Some(Bf16Kernel::Amx),
            Matmul::Bf16 if dpbf16::available() => Some(Bf16Kernel::DotProducts),
            Matmul::Bf16 => None,
        }
    }

    fn layout(self) -> bf16::Layout {
        match self {
            Bf16Kernel::Amx => amx::LAYOUT,
            Bf16Kernel::DotProducts => dpbf16::LAYOUT,
        }
    }

    /// SAFETY: as [`bf16::product`] says.
    #[allow(clippy::too_many_arguments)]
    unsafe fn product(self, dims: (usize, usize, usize), dst: *mut f32, dst_stride: usize, bias: Bias, lhs: LeftOperand, rhs: RightOperand, parallel: bool) {
        let job: bf16::RowsJob = match self {
            Bf16Kernel::Amx => amx::rows_job,
            Bf16Kernel::DotProducts => dpbf16::rows_job,
        };
        // SAFETY: the caller's contract; `current` checked that the kernel runs on this CPU.
        unsafe { bf16::product(self.layout(), job, dims, dst, dst_stride, bias, lhs, rhs, parallel) }
    }
}

/// What [`matmul_mode`] runs on this CPU, for reports.
pub fn matmul_description() -> &'static str {
    match (matmul_mode(), Bf16Kernel::current()) {
        (Matmul::F32, _) => "f32 (FMA)",
        (Matmul::Bf16, Some(Bf16Kernel::Amx)) => "bf16 (AMX)",
        (Matmul::Bf16, Some(Bf16Kernel::DotProducts)) => "bf16 (AVX-512 BF16)",
        (Matmul::Bf16, None) => "bf16 (FMA on rounded inputs)",
    }
}

static MATMUL_FLOPS: AtomicU64 = AtomicU64::new(0);

/// Floating-point operations (2 m n k per product) of every matrix product [`matmul`] has
/// computed in this process, for `asolv bench`'s GFLOP/s. It is the whole work of a ViT or
/// ResNet forward (linear layers, attention, convolutions); burn's own products (autodiff, the
/// slot model's small ones, a few tiny ones like CLIP's final projection) are not counted.
pub fn matmul_flops() -> u64 {
    MATMUL_FLOPS.load(Ordering::Relaxed)
}

/// dst (m, n) = lhs (m, k) rhs (k, n) + bias, as [`matmul_mode`] says;
/// dst's rows are `dst_stride` apart and its columns contiguous. `parallel` shares the rows
/// among the rayon threads (a single product); jobs that are already parallel pass false.
///
/// SAFETY: the views must be valid for (m, k) and (k, n) reads and dst for (m, n) writes,
/// not overlapping them; a bias must have n (columns) or m (rows) values.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn matmul(m: usize, n: usize, k: usize, dst: *mut f32, dst_stride: usize, bias: Bias, lhs: Strided, rhs: Strided, parallel: bool) {
    count_flops(2 * (m * n * k) as u64);
    // SAFETY: the caller's contract.
    unsafe { matmul_uncounted(m, n, k, dst, dst_stride, bias, lhs, rhs, parallel) }
}

/// Adds `flops` to [`matmul_flops`]: what a product stands for where it is computed by fewer
/// operations (a Winograd convolution counts its direct sum's 2 m n k).
pub(crate) fn count_flops(flops: u64) {
    MATMUL_FLOPS.fetch_add(flops, Ordering::Relaxed);
}

/// [`matmul`] without counting its FLOPs.
/// SAFETY: as [`matmul`] says.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn matmul_uncounted(m: usize, n: usize, k: usize, dst: *mut f32, dst_stride: usize, bias: Bias, lhs: Strided, rhs: Strided, parallel: bool) {
    if let Some(kernel) = Bf16Kernel::current() {
        // SAFETY: the caller's contract.
        return unsafe { kernel.product((m, n, k), dst, dst_stride, bias, LeftOperand::Values(lhs), RightOperand::Values(rhs), parallel) };
    }
    // gemm writes the product, or adds it to dst's values where they start as the bias.
    let accumulate = !matches!(bias, Bias::None);
    if accumulate {
        for i in 0..m {
            // SAFETY: row i of dst, n values.
            let row = unsafe { std::slice::from_raw_parts_mut(dst.add(i * dst_stride), n) };
            match bias {
                Bias::Columns(b) => row.copy_from_slice(&b[..n]),
                Bias::Rows(b) => row.fill(b[i]),
                Bias::None => {}
            }
        }
    }
    // SAFETY (both arms): the caller's contract.
    match matmul_mode() {
        Matmul::F32 => unsafe { fma_matmul(m, n, k, dst, dst_stride, accumulate, lhs, rhs, parallel) },
        Matmul::Bf16 => {
            // No bf16 hardware: the same rounding, with FMAs.
            let rounded = |v: Strided, rows: usize, cols: usize| -> Vec<f32> { (0..rows * cols).map(|i| bf16::round_to_bf16(unsafe { v.at(i / cols, i % cols) })).collect() };
            let (l, r) = (rounded(lhs, m, k), rounded(rhs, k, n));
            let contiguous = |v: &[f32], cols: usize| Strided { ptr: v.as_ptr(), row_stride: cols as isize, col_stride: 1 };
            unsafe { fma_matmul(m, n, k, dst, dst_stride, accumulate, contiguous(&l, k), contiguous(&r, n), parallel) }
        }
    }
}

/// A left operand that many products share (a convolution's weights, which every block of
/// every image multiplies), rounded and packed once for the bf16 kernel that runs now.
pub(crate) struct PackedLhs {
    kernel: Bf16Kernel,
    a: PackedA,
}

impl PackedLhs {
    /// The (m, k) weight matrix `values` (those of `weight`) packed for the bf16 kernel that runs
    /// now, kept between forwards ([`weight_cache`]); None where products run in f32 (nothing
    /// to pack: the gemm crate packs as it goes) or without bf16 hardware.
    pub(crate) fn of_weight(weight: &FlexTensor, values: &[f32], m: usize, k: usize) -> Option<std::sync::Arc<Self>> {
        let kernel = Bf16Kernel::current()?;
        assert_eq!(values.len(), m * k, "a ({m}, {k}) weight");
        let view = Strided { ptr: values.as_ptr(), row_stride: k as isize, col_stride: 1 };
        // SAFETY: `values` is (m, k), row-major, as asserted.
        Some(weight_cache::prepared(weight, values, (m, k), kernel as u8, |_| PackedLhs { kernel, a: unsafe { PackedA::new(view, m, k, kernel.layout()) } }))
    }
}

/// dst (m, n) = lhs (m, k) weight (k, n) + bias on `kernel` (f32 where there is none), for a
/// model's weight matrix `values` (those of `weight`, row-major): in bf16 its packing is kept
/// between forwards ([`weight_cache`]).
/// SAFETY: `values` must be (k, n), `lhs` (m, k) and bf16 only with a kernel; the rest as
/// [`matmul`] says.
#[allow(clippy::too_many_arguments)]
unsafe fn matmul_by_weight(kernel: Option<Bf16Kernel>, m: usize, n: usize, k: usize, dst: *mut f32, dst_stride: usize, bias: Bias, lhs: LeftOperand, weight: &FlexTensor, values: &[f32], parallel: bool) {
    let view = Strided { ptr: values.as_ptr(), row_stride: n as isize, col_stride: 1 };
    let Some(kernel) = kernel else {
        let LeftOperand::Values(lhs) = lhs else { panic!("bf16 activations without a bf16 kernel") };
        // SAFETY: the caller's contract.
        return unsafe { matmul(m, n, k, dst, dst_stride, bias, lhs, view, parallel) };
    };
    count_flops(2 * (m * n * k) as u64);
    let layout = kernel.layout();
    // SAFETY: `values` is (k, n), row-major.
    let packed = weight_cache::prepared(weight, values, (k, n), kernel as u8, |_| unsafe { bf16::pack_b(view, k, n, layout.k_multiple, layout.n_multiple) });
    // SAFETY: the caller's contract; `packed` is (k, n) in the kernel's layout.
    unsafe { kernel.product((m, n, k), dst, dst_stride, bias, lhs, RightOperand::Packed(&packed), parallel) }
}

/// [`matmul`] with the left operand packed beforehand: dst (m, n) = lhs (m, k) rhs (k, n) +
/// bias, rows shared among the rayon threads when `parallel`.
/// SAFETY: `lhs` must be (m, k); the rest as [`matmul`] says.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn matmul_packed(m: usize, n: usize, k: usize, dst: *mut f32, dst_stride: usize, bias: Bias, lhs: &PackedLhs, rhs: Strided, parallel: bool) {
    count_flops(2 * (m * n * k) as u64);
    // SAFETY: the caller's contract.
    unsafe { lhs.kernel.product((m, n, k), dst, dst_stride, bias, LeftOperand::Packed(&lhs.a), RightOperand::Values(rhs), parallel) }
}

/// even[i] = src[2i] and odd[i] = src[2i + 1], for every i inside src: a row split by parity,
/// so that stride-2 reads become contiguous runs (strided loads do not vectorise). `even` needs
/// at least ceil(len / 2) values and `odd` len / 2; the rest of each is left as it is.
#[inline(always)]
pub(crate) fn split_by_parity(src: &[f32], even: &mut [f32], odd: &mut [f32]) {
    let pairs = src.chunks_exact(2);
    if let [last] = pairs.remainder() {
        even[src.len() / 2] = *last;
    }
    for ((e, o), pair) in even.iter_mut().zip(odd.iter_mut()).zip(pairs) {
        (*e, *o) = (pair[0], pair[1]);
    }
}

/// `f` on `len` floats of this thread's buffer `slot` (a `thread_local!` kept between calls),
/// holding stale values: `f` must write each before reading it. Taken out while in use, so
/// that a nested job on the same thread finds none and allocates its own.
pub(crate) fn with_scratch<R>(slot: &'static LocalKey<RefCell<Vec<f32>>>, len: usize, f: impl FnOnce(&mut [f32]) -> R) -> R {
    let mut buffer = slot.take();
    buffer.resize(len, 0.0);
    let result = f(&mut buffer[..len]);
    slot.set(buffer);
    result
}

/// A fresh buffer of `len` values, written by `fill` through its pointer: [`matmul`] writes
/// every value of its dst (the bias first, or gemm without reading dst), so the buffer is not
/// zeroed first, a pass over the output saved.
///
/// SAFETY: `fill` must write all `len` values.
pub(crate) unsafe fn written_by(len: usize, fill: impl FnOnce(*mut f32)) -> Vec<f32> {
    let mut out = Vec::with_capacity(len);
    fill(out.as_mut_ptr());
    // SAFETY: the caller's contract: all `len` values are written.
    unsafe { out.set_len(len) };
    out
}

/// Multiply-adds below which a parallel product stays on one core: a split pays only where
/// each part is large (the slot model's products are far below; the ViTs' far above). A
/// round figure, not a measured break-even.
const SPLIT_MIN_WORK: usize = 1 << 20;

/// dst = lhs rhs (+= with `accumulate`) on the gemm crate. A parallel product's output
/// columns are split between the rayon threads, each part one single-threaded gemm on a
/// multiple of 16 columns (the microkernel's width): the gemm's own threading synchronises
/// within the product, which measured slower on the ViTs' (865, 768) x (768, 768..3072).
#[allow(clippy::too_many_arguments)]
unsafe fn fma_matmul(m: usize, n: usize, k: usize, dst: *mut f32, dst_stride: usize, accumulate: bool, lhs: Strided, rhs: Strided, parallel: bool) {
    let threads = if parallel && m * n * k >= SPLIT_MIN_WORK { rayon::current_num_threads() } else { 1 };
    let width = n.div_ceil(threads).div_ceil(16) * 16;
    let dst = SyncPtr(dst);
    let part = |c0: usize| {
        // Whole views, not their raw fields, are what the threads share.
        let (lhs, rhs) = (lhs, rhs);
        let cols = width.min(n - c0);
        let rhs_part = Strided { ptr: rhs.ptr.wrapping_offset(c0 as isize * rhs.col_stride), ..rhs };
        // SAFETY: the caller's contract; columns [c0, c0 + cols) of dst and rhs, which no other
        // part touches.
        unsafe {
            gemm::gemm(m, cols, k, dst.at(c0), 1, dst_stride as isize, accumulate, lhs.ptr, lhs.col_stride, lhs.row_stride, rhs_part.ptr, rhs_part.col_stride, rhs_part.row_stride, if accumulate { 1.0 } else { 0.0 }, 1.0, false, false, false, gemm::Parallelism::None);
        }
    };
    if width >= n {
        return part(0);
    }
    (0..n).step_by(width).collect::<Vec<_>>().into_par_iter().for_each(part);
}

/// x (..., in) -> x W + b (..., out) for a burn `Linear` (weight stored (in, out)): one
/// [`matmul`] into a fresh f32 buffer, never zeroed.
pub fn linear<const D: usize>(layer: &Linear, x: Tensor<D>) -> Tensor<D> {
    match product(layer, x, true) {
        Ok(p) => p.with_bias(),
        Err(x) => layer.forward(x),
    }
}

/// gelu(x W + b), the input of an MLP's second product: the bias is added in GELU's pass over
/// the output, so the product writes its output once instead of starting from a copy of the
/// bias. Under the bf16 kernels the result is a bf16 tensor, rounded in that pass as the next
/// product would round it on packing, for [`linear_residual`] (or [`linear`]) to take as it is.
pub fn linear_gelu<const D: usize>(layer: &Linear, x: Tensor<D>) -> Tensor<D> {
    match product(layer, x, false) {
        Ok(p) => p.map_rows_for_product(|row, bias| dispatch_simd!(bias_gelu_rows(row, bias))),
        Err(x) => gelu(layer.forward(x)),
    }
}

/// quick_gelu(x W + b), as [`linear_gelu`].
pub fn linear_quick_gelu<const D: usize>(layer: &Linear, x: Tensor<D>) -> Tensor<D> {
    match product(layer, x, false) {
        Ok(p) => p.map_rows_for_product(|row, bias| dispatch_simd!(bias_quick_gelu_rows(row, bias))),
        Err(x) => quick_gelu(layer.forward(x)),
    }
}

/// residual + (x W + b) * scale, a residual branch's output projection (`scale` per output
/// column: DINOv2's LayerScale; none for CLIP's plain sum), in one pass over the product.
pub fn linear_residual<const D: usize>(layer: &Linear, x: Tensor<D>, residual: Tensor<D>, scale: Option<Tensor<1>>) -> Tensor<D> {
    let unfused = |h: Tensor<D>, residual: Tensor<D>, scale: Option<Tensor<1>>| match scale {
        Some(s) => residual + h * s.unsqueeze::<D>(),
        None => residual + h,
    };
    let p = match product(layer, x, false) {
        Ok(p) => p,
        Err(x) => return unfused(layer.forward(x), residual, scale),
    };
    let n = p.values.len();
    let plain = |t: Tensor<1>| untracked_flex(t).ok().map(|(f, _)| f);
    let scale_flex = scale.clone().map(plain);
    let res = untracked_flex(residual.clone()).ok().map(|(f, _)| f);
    let r = res.as_ref().and_then(|r| contiguous_f32(r, n)).filter(|_| residual.dims()[..] == p.shape[..]);
    let s = scale_flex.as_ref().map(|s| s.as_ref().and_then(|s| contiguous_f32(s, p.cols)));
    let (Some(r), None | Some(Some(_))) = (r, s) else {
        return unfused(p.with_bias(), residual, scale);
    };
    let s = s.flatten();
    let cols = p.cols;
    p.map_rows_at(|row, first, bias| {
        let r = &r[first * cols..first * cols + row.len()];
        dispatch_simd!(bias_residual_rows(row, bias, r, s))
    })
}

/// x W (+ b) of a [`product`], before its bias where that was left out.
struct Product {
    values: Vec<f32>,
    shape: Vec<usize>,
    cols: usize,
    autodiff: bool,
    /// The layer's bias where the product left it out.
    bias: Option<FlexTensor>,
    /// The bf16 kernel that computed it, if any.
    kernel: Option<Bf16Kernel>,
}

impl Product {
    fn into_tensor<const D: usize>(self) -> Tensor<D> {
        let shape: [usize; D] = self.shape.try_into().expect("the input's rank");
        to_tensor(self.values, shape, self.autodiff)
    }

    /// `f(rows, first row, bias)` on blocks of whole rows in parallel (the bias is zeros where
    /// the layer has none or the product added it), then the result as a tensor.
    fn map_rows_at<const D: usize>(self, f: impl Fn(&mut [f32], usize, &[f32]) + Sync) -> Tensor<D> {
        let Product { mut values, shape, cols, autodiff, bias, .. } = self;
        let zeros = vec![0.0; if bias.is_some() { 0 } else { cols }];
        let b = bias.as_ref().and_then(|b| contiguous_f32(b, cols)).unwrap_or(&zeros);
        let rows_per_job = (MAP_CHUNK / cols).max(1);
        values.par_chunks_mut(rows_per_job * cols).enumerate().for_each(|(i, block)| f(block, i * rows_per_job, b));
        Product { values, shape, cols, autodiff, bias: None, kernel: None }.into_tensor()
    }

    fn map_rows<const D: usize>(self, f: impl Fn(&mut [f32], &[f32]) + Sync) -> Tensor<D> {
        self.map_rows_at(|rows, _, bias| f(rows, bias))
    }

    /// [`Self::map_rows`] for values that only a product will read: under the bf16 kernels,
    /// rounded to bf16 in the same pass (a bf16 tensor, which [`product`] reads in place
    /// instead of rounding it while packing); else f32.
    fn map_rows_for_product<const D: usize>(self, f: impl Fn(&mut [f32], &[f32]) + Sync) -> Tensor<D> {
        if self.kernel.is_none() {
            return self.map_rows(f);
        }
        let Product { mut values, shape, cols, autodiff, bias, .. } = self;
        let zeros = vec![0.0; if bias.is_some() { 0 } else { cols }];
        let b = bias.as_ref().and_then(|b| contiguous_f32(b, cols)).unwrap_or(&zeros);
        let chunk = (MAP_CHUNK / cols).max(1) * cols;
        let n = values.len();
        let mut rounded: Vec<burn::tensor::bf16> = Vec::with_capacity(n);
        // SAFETY: bf16 is a transparent wrapper of its u16 bits; the n values are uninitialised
        // memory that round_into only writes.
        let out = unsafe { std::slice::from_raw_parts_mut(rounded.spare_capacity_mut().as_mut_ptr().cast::<std::mem::MaybeUninit<u16>>(), n) };
        values.par_chunks_mut(chunk).zip(out.par_chunks_mut(chunk)).for_each(|(block, out)| {
            f(block, b);
            bf16::round_into(out, block);
        });
        // SAFETY: every one of the n values was written above.
        unsafe { rounded.set_len(n) };
        drop(values);
        let shape: [usize; D] = shape.try_into().expect("the input's rank");
        x_from(FlexTensor::from_data(TensorData::new(rounded, shape)), autodiff)
    }

    /// x W + b as a tensor, the bias added now where the product left it out.
    fn with_bias<const D: usize>(self) -> Tensor<D> {
        if self.bias.is_none() {
            return self.into_tensor();
        }
        self.map_rows(|rows, bias| dispatch_simd!(add_bias_rows(rows, bias)))
    }
}

/// x W (+ b with `with_bias`) on the kernels, or x back when burn's ops must run it (tracked
/// tensors, other dtypes). x may be f32, or bf16 from [`Product::map_rows_for_product`].
fn product<const D: usize>(layer: &Linear, x: Tensor<D>, with_bias: bool) -> Result<Product, Tensor<D>> {
    let mut shape = x.dims();
    let [d_in, d_out] = layer.weight.dims();
    let kernel = Bf16Kernel::current();
    // bf16 activations go to the bf16 kernels as they are; without one (the setting changed
    // since they were made) as f32, like any input; tracked ones back to burn as f32.
    let x = if x.dtype() == DType::BF16 && kernel.is_none() { x.cast(DType::F32) } else { x };
    let (x_flex, autodiff) = match x.dtype() {
        DType::BF16 => untracked_flex_of(x, DType::BF16).map_err(|x| x.cast(DType::F32))?,
        _ => untracked_flex(x)?,
    };
    let back = |x_flex: FlexTensor| Err(x_from::<D>(x_flex, autodiff).cast(DType::F32));
    // The weight, and the bias where there is one, must be plain f32 values too.
    let weight = untracked_flex(layer.weight.val()).ok().map(|(w, _)| w);
    let bias = layer.bias.as_ref().map(|b| untracked_flex(b.val()).ok().map(|(b, _)| b));
    let w = weight.as_ref().and_then(|t| Some((t, t.as_slice::<f32>()?)));
    let (Some(lhs), Some((weight, w)), None | Some(Some(_))) = (left_operand(&x_flex, d_in), w, bias.as_ref().map(|b| b.as_ref().and_then(|b| contiguous_f32(b, d_out)))) else {
        return back(x_flex);
    };
    let bias = bias.flatten();
    let in_product = match (&bias, with_bias) {
        (Some(b), true) => Bias::Columns(contiguous_f32(b, d_out).expect("checked above")),
        _ => Bias::None,
    };
    let rows = x_flex.layout().shape().num_elements() / d_in.max(1);
    // SAFETY: (rows, d_in) and (d_in, d_out) row-major values of exactly those lengths, into a
    // (rows, d_out) buffer that matmul writes in full.
    let values = unsafe { written_by(rows * d_out, |dst| matmul_by_weight(kernel, rows, d_out, d_in, dst, d_out, in_product, lhs, weight, w, true)) };
    shape[D - 1] = d_out;
    Ok(Product { values, shape: shape.to_vec(), cols: d_out, autodiff, bias: if with_bias { None } else { bias }, kernel })
}

/// A flex tensor's values, rows of `k`, as a product's left operand: f32 values, or bf16 ones
/// already rounded. None for other dtypes and non-contiguous layouts.
fn left_operand(x: &FlexTensor, k: usize) -> Option<LeftOperand<'_>> {
    if x.dtype() == DType::BF16 {
        let values = x.as_slice::<burn::tensor::bf16>()?;
        // SAFETY: bf16 is a transparent wrapper of its u16 bits.
        return Some(LeftOperand::Rounded { values: unsafe { std::slice::from_raw_parts(values.as_ptr().cast::<u16>(), values.len()) }, stride: k });
    }
    let values = x.as_slice::<f32>()?;
    Some(LeftOperand::Values(Strided { ptr: values.as_ptr(), row_stride: k as isize, col_stride: 1 }))
}
/// An output buffer shared by parallel jobs, each writing its own part: (query block, head) in
/// attention, column ranges in a split product, rows or pair rows in the bf16 kernels.
pub(crate) struct SyncPtr<T>(pub *mut T);
// SAFETY: the jobs write disjoint parts of the buffer.
unsafe impl<T> Send for SyncPtr<T> {}
unsafe impl<T> Sync for SyncPtr<T> {}
impl<T> Clone for SyncPtr<T> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<T> Copy for SyncPtr<T> {}

impl<T> SyncPtr<T> {
    /// Through a method, so closures capture the wrapper and not its raw field.
    pub fn at(self, offset: usize) -> *mut T {
        // SAFETY: callers pass offsets inside the buffer.
        unsafe { self.0.add(offset) }
    }
}

/// Query rows per job, about 256 split evenly: a block's scores (rows x T) stay in L2 between
/// the two matmuls, and gemm repacks a head's K and V once per block, so blocks much smaller
/// than that cost more in packing (attention 1.4x slower at 64 rows for ViT-B at 336x504).
fn query_block(t: usize) -> usize {
    const TARGET: usize = 256;
    t.div_ceil(t.div_ceil(TARGET).max(1)).max(1)
}

/// Unmasked attention straight from the fused q|k|v layout: qkv (B, T, 3D) -> (B, T, D), with
/// softmax(q kᵀ / sqrt(D/heads)) v per head. The tensor back when it must go through burn's ops.
pub fn fused_qkv_attention(qkv: Tensor<3>, heads: usize) -> Result<Tensor<3>, Tensor<3>> {
    let [b, t, d3] = qkv.dims();
    if !heads_tile(d3, heads) {
        return Err(qkv);
    }
    let (flex, autodiff) = untracked_flex(qkv)?;
    let Some(values) = contiguous_f32(&flex, b * t * d3) else {
        return Err(x_from(flex, autodiff));
    };
    Ok(to_tensor(attention_heads(values, [b, t, d3], heads, None), [b, t, d3 / 3], autodiff))
}

/// [`fused_qkv_attention`] of `qkv`'s projection of x (B, T, D), without ever adding the
/// projection's bias to its (B, T, 3D) output: k's bias adds q·b_k to all of a query's scores,
/// which softmax cancels, so it is dropped; v's comes out unchanged, the weights summing to 1,
/// and is added to the heads' outputs; q's goes into each job's copy of its queries.
pub fn qkv_attention(qkv: &Linear, x: Tensor<3>, heads: usize) -> Tensor<3> {
    let [b, t, _] = x.dims();
    let p = match product(qkv, x, false) {
        Ok(p) if heads_tile(p.cols, heads) => p,
        Ok(p) => return crate::attention::fused_qkv_attention(p.with_bias(), heads, None),
        Err(x) => return crate::attention::fused_qkv_attention(qkv.forward(x), heads, None),
    };
    let d3 = p.cols;
    let bias = p.bias.as_ref().and_then(|b| contiguous_f32(b, d3));
    to_tensor(attention_heads(&p.values, [b, t, d3], heads, bias), [b, t, d3 / 3], p.autodiff)
}

/// Whether `heads` heads of equal width make up q|k|v's 3D columns, as [`attention_heads`]
/// needs (burn's ops take the rest).
fn heads_tile(d3: usize, heads: usize) -> bool {
    heads > 0 && d3.is_multiple_of(3 * heads)
}

/// The attention of every head on contiguous q|k|v values (B, T, 3D), their projection's bias
/// (3D) where it has not been added: (B, T, D). Under a bf16 kernel, each head's keys and
/// values are rounded and packed once for all of its query blocks.
fn attention_heads(values: &[f32], [b, t, d3]: [usize; 3], heads: usize, bias: Option<&[f32]>) -> Vec<f32> {
    let (d, hd) = (d3 / 3, d3 / 3 / heads);
    // Every value is written, by the product of its (query block, head).
    let mut out: Vec<f32> = Vec::with_capacity(b * t * d);
    let out_ptr = SyncPtr(out.as_mut_ptr());
    let scale = 1.0 / (hd as f32).sqrt();
    let block_rows = query_block(t);
    let blocks = t.div_ceil(block_rows);
    // Head (image bi, head h)'s kᵀ (hd, T) and v (T, hd), inside `values`.
    let keys_and_values = |bh: usize| {
        let base = (bh / heads) * t * d3 + (bh % heads) * hd;
        (Strided { ptr: values[base + d..].as_ptr(), row_stride: 1, col_stride: d3 as isize }, Strided { ptr: values[base + 2 * d..].as_ptr(), row_stride: d3 as isize, col_stride: 1 })
    };
    let kernel = Bf16Kernel::current();
    let packed: Vec<(bf16::PackedB, bf16::PackedB)> = match kernel {
        Some(kernel) => {
            let layout = kernel.layout();
            (0..b * heads)
                .into_par_iter()
                .map(|bh| {
                    let (kt, v) = keys_and_values(bh);
                    // SAFETY: kᵀ is (hd, T) and v (T, hd) inside `values`.
                    unsafe { (bf16::pack_b(kt, hd, t, layout.k_multiple, layout.n_multiple), bf16::pack_b(v, t, hd, layout.k_multiple, layout.n_multiple)) }
                })
                .collect()
        }
        None => Vec::new(),
    };
    // Under a bf16 kernel, the softmax is rounded into rows as wide as the packing's, whose
    // padding stays zero.
    let rounded_stride = kernel.map_or(0, |kernel| t.next_multiple_of(kernel.layout().k_multiple));
    (0..b * heads * blocks).into_par_iter().for_each_init(
        || (vec![0.0f32; block_rows * t], vec![0.0f32; block_rows * hd], vec![0u16; block_rows * rounded_stride]),
        |(scores, queries, rounded), job| {
            let (bh, block) = (job / blocks, job % blocks);
            let (bi, h) = (bh / heads, bh % heads);
            let q0 = block * block_rows;
            let rows = block_rows.min(t - q0);
            let base = bi * t * d3 + h * hd;
            // The block's queries with their bias, scaled, contiguous: (rows, hd).
            let (q_bias, v_bias) = match bias {
                Some(bias) => (&bias[h * hd..(h + 1) * hd], Some(&bias[2 * d + h * hd..2 * d + (h + 1) * hd])),
                None => (&[][..], None),
            };
            let queries = &mut queries[..rows * hd];
            for (r, q) in queries.chunks_exact_mut(hd).enumerate() {
                let src = &values[base + (q0 + r) * d3..][..hd];
                match q_bias {
                    [] => q.iter_mut().zip(src).for_each(|(q, x)| *q = x * scale),
                    qb => q.iter_mut().zip(src).zip(qb).for_each(|((q, x), c)| *q = (x + c) * scale),
                }
            }
            let scores = &mut scores[..rows * t];
            let q_view = Strided { ptr: queries.as_ptr(), row_stride: hd as isize, col_stride: 1 };
            let s_view = Strided { ptr: scores.as_ptr(), row_stride: t as isize, col_stride: 1 };
            let block_out = out_ptr.at(bi * t * d + q0 * d + h * hd);
            let v_bias = v_bias.map_or(Bias::None, Bias::Columns);
            let (kt, v) = keys_and_values(bh);
            // SAFETY (all four products): every pointer and stride stays inside `values`,
            // `scores`, `queries` or this job's (rows, head) block of `out`, which no other job
            // touches; the packed operands are this head's kᵀ (hd, T) and v (T, hd).
            // scores (rows, T) = queries (rows, hd) · kᵀ (hd, T), then softmax; then
            // out (rows, hd) = scores (rows, T) · v (T, hd) + v's bias.
            match kernel {
                Some(kernel) => {
                    let (kt, v) = &packed[bh];
                    count_flops(4 * (rows * t * hd) as u64);
                    unsafe { kernel.product((rows, t, hd), scores.as_mut_ptr(), t, Bias::None, LeftOperand::Values(q_view), RightOperand::Packed(kt), false) };
                    let rounded = &mut rounded[..rows * rounded_stride];
                    dispatch_simd!(softmax_rows_rounded(scores, t, rounded, rounded_stride));
                    let weights = LeftOperand::Rounded { values: rounded, stride: rounded_stride };
                    unsafe { kernel.product((rows, hd, t), block_out, d, v_bias, weights, RightOperand::Packed(v), false) };
                }
                None => {
                    unsafe { matmul(rows, t, hd, scores.as_mut_ptr(), t, Bias::None, q_view, kt, false) };
                    dispatch_simd!(softmax_rows(scores, t));
                    unsafe { matmul(rows, hd, t, block_out, d, v_bias, s_view, v, false) };
                }
            }
        },
    );
    // SAFETY: the jobs above wrote all b t d values.
    unsafe { out.set_len(b * t * d) };
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Device;
    use rand::{Rng, SeedableRng};

    fn random(shape: [usize; 3], spread: f32, seed: u64) -> Tensor<3> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let n = shape.iter().product();
        let v: Vec<f32> = (0..n).map(|_| rng.random_range(-spread..spread)).collect();
        Tensor::from_data(TensorData::new(v, shape), &Device::flex())
    }

    fn max_abs_diff(a: Tensor<3>, b: Tensor<3>) -> f32 {
        let (a, b) = (a.into_data().try_into_vec::<f32>().unwrap(), b.into_data().try_into_vec::<f32>().unwrap());
        a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
    }

    #[test]
    fn exp_matches_std_over_its_range() {
        for i in 0..=20_000 {
            let x = -87.0 + 175.0 * i as f32 / 20_000.0;
            let (fast, exact) = (exp(x) as f64, (x as f64).exp());
            assert!(((fast - exact) / exact).abs() < 4e-7, "exp({x}) = {fast}, expected {exact}");
        }
    }

    #[test]
    fn gelu_matches_the_erf_form_including_the_tail() {
        for i in 0..=24_000 {
            // The reference at the f32 input, so input rounding is not counted as error.
            let x = (-12.0 + 24.0 * i as f64 / 24_000.0) as f32 as f64;
            let half_erfc = 0.5 * reference_erfc(x.abs() / std::f64::consts::SQRT_2);
            let exact = x * if x >= 0.0 { 1.0 - half_erfc } else { half_erfc };
            let fast = gelu_scalar(x as f32) as f64;
            let err = (fast - exact).abs() / exact.abs().max(f64::MIN_POSITIVE);
            // f32's rounding of z² grows the tail's relative error with x² (1e-5 at |x| = 12).
            assert!(err < 1e-6 * (1.0 + x * x) || x == 0.0 && fast == 0.0, "gelu({x}) = {fast}, expected {exact}");
        }
        // And against burn's GELU on a tensor, through the dispatch.
        let x = random([2, 33, 70], 6.0, 1);
        assert!(max_abs_diff(gelu(x.clone()), activation::gelu(x.clone())) < 1e-6);
        let quick = x.clone() * activation::sigmoid(x.clone() * 1.702);
        assert!(max_abs_diff(quick_gelu(x), quick) < 1e-6);
    }

    /// erfc in f64 for z >= 0, independent of the kernel under test: 1 - the Maclaurin series of
    /// erf below 2 (terms at most e^4, so 1e-14 accurate), the continued fraction
    /// erfc z = e^(-z²)/√π · 1/(z + (1/2)/(z + 1/(z + (3/2)/(z + ...)))) above.
    fn reference_erfc(z: f64) -> f64 {
        if z < 2.0 {
            let (mut term, mut sum) = (z, z);
            for n in 1..100 {
                term *= -z * z / n as f64;
                sum += term / (2 * n + 1) as f64;
            }
            return 1.0 - sum * 2.0 / std::f64::consts::PI.sqrt();
        }
        let mut k = z;
        for n in (1..400).rev() {
            k = z + (n as f64 / 2.0) / k;
        }
        (-z * z).exp() / (std::f64::consts::PI.sqrt() * k)
    }

    #[test]
    fn attention_matches_burns_for_uneven_blocks_and_heads() {
        // 301 tokens: two query blocks, the second one row short; 3 heads of 16.
        assert_eq!(query_block(301), 151);
        let qkv = random([2, 301, 144], 2.0, 2);
        let fast = fused_qkv_attention(qkv.clone(), 3).ok().expect("untracked f32 takes the fast path");
        let reference = crate::attention::fused_qkv_attention_burn(qkv, 3, None);
        assert!(max_abs_diff(fast, reference) < 1e-5);
    }

    #[test]
    fn heads_that_do_not_tile_the_width_are_left_to_burn() {
        // 10 columns per q, k and v cannot be 3 heads of equal width: no kernel leaves a column unwritten.
        assert!(fused_qkv_attention(random([1, 5, 30], 1.0, 11), 3).is_err());
        assert!(fused_qkv_attention(random([1, 5, 30], 1.0, 11), 2).is_ok());
    }

    #[test]
    fn attention_on_the_projection_leaves_its_bias_out_exactly() {
        // A large bias, so that dropping k's and moving v's would show if they were wrong.
        let device = Device::flex();
        let layer = burn::nn::LinearConfig::new(40, 144).init(&device);
        let bias = Tensor::<1>::from_data(TensorData::new((0..144).map(|i| (i % 7) as f32 - 3.0).collect::<Vec<f32>>(), [144]), &device);
        let layer = burn::nn::Linear { bias: Some(burn::module::Param::from_tensor(bias)), ..layer };
        let x = random([2, 301, 40], 1.0, 9);
        let reference = crate::attention::fused_qkv_attention_burn(layer.forward(x.clone()), 3, None);
        assert!(max_abs_diff(qkv_attention(&layer, x.clone(), 3), reference) < 1e-4);
        let no_bias = burn::nn::Linear { bias: None, ..layer };
        let reference = crate::attention::fused_qkv_attention_burn(no_bias.forward(x.clone()), 3, None);
        assert!(max_abs_diff(qkv_attention(&no_bias, x, 3), reference) < 1e-5);
    }

    #[test]
    fn linear_matches_burns_with_and_without_bias() {
        let device = Device::flex();
        let x = random([3, 17, 40], 1.0, 4);
        for bias in [true, false] {
            let layer = burn::nn::LinearConfig::new(40, 24).with_bias(bias).init(&device);
            let fast = linear(&layer, x.clone());
            assert_eq!(fast.dims(), [3, 17, 24]);
            assert!(max_abs_diff(fast, layer.forward(x.clone())) < 1e-5, "bias {bias}");
        }
        // Large enough to be split between the threads, on uneven column parts (64 + 36 on two).
        assert!(300 * 128 * 100 >= SPLIT_MIN_WORK);
        let x = random([1, 300, 128], 1.0, 8);
        for bias in [true, false] {
            let layer = burn::nn::LinearConfig::new(128, 100).with_bias(bias).init(&device);
            assert!(max_abs_diff(linear(&layer, x.clone()), layer.forward(x.clone())) < 1e-4, "bias {bias}");
        }
    }

    #[test]
    fn fused_epilogues_match_burns_ops() {
        let device = Device::flex();
        // 700 rows of 24: several parallel row blocks, the last one short.
        let x = random([2, 350, 40], 1.0, 5);
        let residual = random([2, 350, 24], 1.0, 6);
        let scale = Tensor::<1>::from_data(TensorData::new((0..24).map(|i| 0.1 * i as f32 - 1.0).collect::<Vec<f32>>(), [24]), &device);
        for bias in [true, false] {
            let layer = burn::nn::LinearConfig::new(40, 24).with_bias(bias).init(&device);
            let h = layer.forward(x.clone());
            assert!(max_abs_diff(linear_gelu(&layer, x.clone()), activation::gelu(h.clone())) < 1e-5, "gelu, bias {bias}");
            let quick = h.clone() * activation::sigmoid(h.clone() * 1.702);
            assert!(max_abs_diff(linear_quick_gelu(&layer, x.clone()), quick) < 1e-5, "quick gelu, bias {bias}");
            let scaled = residual.clone() + h.clone() * scale.clone().unsqueeze::<3>();
            assert!(max_abs_diff(linear_residual(&layer, x.clone(), residual.clone(), Some(scale.clone())), scaled) < 1e-5, "scaled residual, bias {bias}");
            assert!(max_abs_diff(linear_residual(&layer, x.clone(), residual.clone(), None), residual.clone() + h) < 1e-5, "residual, bias {bias}");
        }
        // A residual that is a strided view (not its buffer's values in order) takes burn's ops.
        let layer = burn::nn::LinearConfig::new(40, 24).init(&device);
        let wide = random([2, 350, 48], 1.0, 7);
        let view = wide.narrow(2, 8, 24);
        let expected = view.clone() + layer.forward(x.clone());
        assert!(max_abs_diff(linear_residual(&layer, x, view, None), expected) < 1e-5);
    }

    #[test]
    fn values_for_a_product_are_rounded_to_bf16_only_under_a_bf16_kernel() {
        let (rows, cols) = (700, 24);
        let values: Vec<f32> = (0..rows * cols).map(|i| (i as f32 * 0.37).sin() * 3.0).collect();
        let bias: Vec<f32> = (0..cols).map(|j| j as f32 * 0.1 - 1.0).collect();
        let product = |kernel| Product {
            values: values.clone(),
            shape: vec![rows, cols],
            cols,
            autodiff: false,
            bias: Some(FlexTensor::from_data(TensorData::new(bias.clone(), [cols]))),
            kernel,
        };
        let gelu_rows = |row: &mut [f32], b: &[f32]| dispatch_simd!(bias_gelu_rows(row, b));
        let f32_out: Tensor<2> = product(None).map_rows_for_product(gelu_rows);
        assert_eq!(f32_out.dtype(), DType::F32);
        let expected = f32_out.into_data().try_into_vec::<f32>().unwrap();
        let rounded: Tensor<2> = product(Some(Bf16Kernel::DotProducts)).map_rows_for_product(gelu_rows);
        assert_eq!(rounded.dtype(), DType::BF16);
        let got = rounded.into_data().convert::<f32>().try_into_vec::<f32>().unwrap();
        assert!(got.iter().zip(&expected).all(|(g, e)| g.to_bits() == bf16::round_to_bf16(*e).to_bits()), "the f32 values, rounded to nearest even");
    }

    #[test]
    fn bf16_inputs_without_a_bf16_kernel_are_multiplied_as_f32() {
        // This binary's products run in f32: a bf16 input is widened first.
        let layer = burn::nn::LinearConfig::new(40, 24).init(&Device::flex());
        let x = random([2, 30, 40], 1.0, 10);
        let reduced = x.cast(DType::BF16);
        let expected = linear(&layer, reduced.clone().cast(DType::F32));
        let got = linear_residual(&layer, reduced, expected.clone().zeros_like(), None);
        assert_eq!(got.dtype(), DType::F32);
        assert!(max_abs_diff(got, expected) < 1e-6);
    }

    #[test]
    fn tracked_tensors_keep_burns_ops() {
        let x = random([1, 4, 6], 1.0, 3);
        let tracked = Tensor::from_data(x.to_data(), &Device::flex().autodiff()).require_grad();
        assert!(fused_qkv_attention(tracked.clone(), 1).is_err());
        let y = gelu(tracked.clone());
        assert!(y.is_tracked(), "gelu must stay in the graph for training");
        let layer = burn::nn::LinearConfig::new(6, 5).init(&Device::flex().autodiff());
        let on_autodiff = Tensor::<3>::from_data(x.to_data(), &Device::flex().autodiff());
        assert!(linear(&layer, on_autodiff.clone()).is_tracked());
        assert!(linear_gelu(&layer, on_autodiff.clone()).is_tracked());
        let residual = Tensor::<3>::zeros([1, 4, 5], &Device::flex().autodiff());
        assert!(linear_residual(&layer, on_autodiff, residual, None).is_tracked());
        // Untracked on an autodiff device: the fast path, and the result stays on that device.
        let frozen = gelu(Tensor::<3>::from_data(x.to_data(), &Device::flex().autodiff()));
        assert!(frozen.is_autodiff() && !frozen.is_tracked());
    }
}
