//! What the two bf16 matrix-product kernels share: [`amx`](super::amx) on Intel's tile unit and
//! [`dpbf16`](super::dpbf16) on AVX-512 BF16's dot-product instruction. Both take f32 views,
//! round them to bf16 (8 significant bits) while packing, and sum the products in f32, as
//! PyTorch's bf16 autocast does; both read B in the same pair-interleaved layout (each u32 one
//! column's values at two consecutive k), which is what both instructions multiply.

use std::mem::MaybeUninit;

use rayon::prelude::*;

use super::{SyncPtr, dispatch_simd};

/// A bias added to the product: one value per column of C (a linear layer's) or per row (a
/// convolution's, one per output channel).
#[derive(Clone, Copy)]
pub(crate) enum Bias<'a> {
    None,
    Columns(&'a [f32]),
    Rows(&'a [f32]),
}

impl Bias<'_> {
    /// out = c + the bias of row i at columns j..j + out.len().
    #[inline(always)]
    fn add(self, i: usize, j: usize, out: &mut [f32], c: &[f32]) {
        match self {
            Bias::None => out.copy_from_slice(c),
            Bias::Columns(b) => out.iter_mut().zip(c).zip(&b[j..]).for_each(|((o, c), b)| *o = c + b),
            Bias::Rows(b) => out.iter_mut().zip(c).for_each(|(o, c)| *o = c + b[i]),
        }
    }
}

/// f32 -> bf16 bits, rounding to nearest even (NaN stays NaN). Branch-free, so loops over it
/// vectorise.
#[inline(always)]
pub(crate) fn to_bf16(x: f32) -> u16 {
    let bits = x.to_bits();
    let rounded = bits.wrapping_add(((bits >> 16) & 1) + 0x7fff) >> 16;
    let quiet_nan = (bits >> 16) | 0x40;
    (if x.is_nan() { quiet_nan } else { rounded }) as u16
}

#[inline(always)]
fn from_bf16(h: u16) -> f32 {
    f32::from_bits((h as u32) << 16)
}

/// `x` rounded to bf16 and back: what the bf16 kernels multiply.
pub(crate) fn round_to_bf16(x: f32) -> f32 {
    from_bf16(to_bf16(x))
}

/// A strided f32 matrix: element (i, j) at `ptr[i * row_stride + j * col_stride]`.
#[derive(Clone, Copy)]
pub(crate) struct Strided {
    pub ptr: *const f32,
    pub row_stride: isize,
    pub col_stride: isize,
}

// SAFETY: read-only views shared by the packing jobs.
unsafe impl Send for Strided {}
unsafe impl Sync for Strided {}

impl Strided {
    /// Column j's first `len` values, when the rows are one apart.
    /// SAFETY: column j must have at least `len` values and `row_stride` must be 1.
    unsafe fn column<'a>(self, j: usize, len: usize) -> &'a [f32] {
        // SAFETY: the caller's contract.
        unsafe { std::slice::from_raw_parts(self.ptr.offset(j as isize * self.col_stride), len) }
    }

    /// Row i's first `len` values: borrowed where the columns are contiguous, else gathered
    /// into `scratch`.
    /// SAFETY: row i must have at least `len` values.
    unsafe fn row<'a>(self, i: usize, len: usize, scratch: &'a mut Vec<f32>) -> &'a [f32] {
        let start = unsafe { self.ptr.offset(i as isize * self.row_stride) };
        if self.col_stride == 1 {
            // SAFETY: the caller's contract; the matrix outlives the packing that reads it.
            return unsafe { std::slice::from_raw_parts(start, len) };
        }
        scratch.clear();
        // SAFETY: as above.
        scratch.extend((0..len).map(|j| unsafe { *start.offset(j as isize * self.col_stride) }));
        scratch
    }

    /// SAFETY: (i, j) must lie inside the matrix the view was made from.
    #[inline(always)]
    pub(crate) unsafe fn at(self, i: usize, j: usize) -> f32 {
        unsafe { *self.ptr.offset(i as isize * self.row_stride + j as isize * self.col_stride) }
    }
}

/// B (K, N) packed in 16-column panels of `kp / 2` rows of 16 interleaved pairs, zero-padded
/// to `kp` rows and `np` columns (the multiples a kernel asks for).
pub(crate) struct PackedB {
    pub data: Vec<u32>,
    pub kp: usize,
    pub np: usize,
}

impl PackedB {
    /// u32s from one 16-column panel to the next.
    pub fn panel(&self) -> usize {
        self.kp / 2 * 16
    }
}

/// SAFETY: `b` must be a valid (k, n) view; `k_multiple` must be even and `n_multiple` a
/// multiple of 16.
pub(super) unsafe fn pack_b(b: Strided, k: usize, n: usize, k_multiple: usize, n_multiple: usize) -> PackedB {
    let kp = k.next_multiple_of(k_multiple);
    let np = n.next_multiple_of(n_multiple);
    // Each u32 holds one column's pair of rows (2r, 2r + 1), low half first.
    let mut data = vec![0u32; kp / 2 * np];
    let panel = kp / 2 * 16;
    let pairs = k.div_ceil(2);
    if b.row_stride == 1 && b.col_stride != 1 {
        // Columns are contiguous (a transposed matrix, attention's keys): one job per panel,
        // reading its 16 columns whole.
        data.par_chunks_mut(panel.max(1)).enumerate().for_each_init(
            || vec![0u16; 2 * pairs],
            |rounded, (p, out)| {
                // SAFETY: columns p * 16.. < n of the view, k contiguous values each.
                let columns: Vec<&[f32]> = (p * 16..n.min(p * 16 + 16)).map(|j| unsafe { b.column(j, k) }).collect();
                dispatch_simd!(pack_columns(out, rounded, &columns));
            },
        );
    } else {
        // One job per pair of rows: it writes 16 consecutive pairs in every panel.
        let out = SyncPtr(data.as_mut_ptr());
        (0..pairs).into_par_iter().for_each_init(
            || (vec![0u16; n], vec![0u16; n], vec![0u32; n], Vec::new()),
            |(row0, row1, both, scratch), r| {
                for (row, kk) in [(&mut *row0, 2 * r), (&mut *row1, 2 * r + 1)] {
                    if kk < k {
                        // SAFETY: kk < k, the view's row count.
                        let values = unsafe { b.row(kk, n, scratch) };
                        dispatch_simd!(round_row(row, values));
                    } else {
                        row.fill(0);
                    }
                }
                dispatch_simd!(interleave(both, row0, row1));
                for (p, run) in both.chunks(16).enumerate() {
                    // SAFETY: pair row r < kp / 2 of panel p < np / 16: inside data, this job's.
                    // A whole run as one 64-byte value (a call to memmove per run cost 3% of a
                    // ViT-B forward).
                    unsafe {
                        match <&[u32; 16]>::try_from(run) {
                            Ok(run) => out.at(p * panel + r * 16).cast::<[u32; 16]>().write_unaligned(*run),
                            Err(_) => std::ptr::copy_nonoverlapping(run.as_ptr(), out.at(p * panel + r * 16), run.len()),
                        }
                    }
                }
            },
        );
    }
    PackedB { data, kp, np }
}

/// One panel from its (up to 16) columns of k values each: out[r * 16 + c] = column c's values
/// 2r and 2r + 1 in bf16, through `rounded` (2 ceil(k / 2) long; its last value, past an odd
/// k, stays 0).
#[inline(always)]
fn pack_columns(out: &mut [u32], rounded: &mut [u16], columns: &[&[f32]]) {
    for (c, column) in columns.iter().enumerate() {
        round_row(&mut rounded[..column.len()], column);
        for (r, pair) in rounded.chunks_exact(2).enumerate() {
            out[r * 16 + c] = pair[0] as u32 | (pair[1] as u32) << 16;
        }
    }
}

/// dst[c] = low[c] | high[c] << 16: two rows' bf16 values as pairs.
#[inline(always)]
fn interleave(dst: &mut [u32], low: &[u16], high: &[u16]) {
    dst.iter_mut().zip(low.iter().zip(high)).for_each(|(d, (&l, &h))| *d = l as u32 | (h as u32) << 16);
}

/// out[j] = bf16(values[j]) for every j.
#[inline(always)]
fn round_row(out: &mut [u16], values: &[f32]) {
    out.iter_mut().zip(values).for_each(|(o, &x)| *o = to_bf16(x));
}

/// `values` rounded to bf16 into `out` (as long, written without being read), as the kernels
/// round their f32 operands.
pub(crate) fn round_into(out: &mut [MaybeUninit<u16>], values: &[f32]) {
    dispatch_simd!(round_row_uninit(out, values))
}

#[inline(always)]
fn round_row_uninit(out: &mut [MaybeUninit<u16>], values: &[f32]) {
    out.iter_mut().zip(values).for_each(|(o, &x)| {
        o.write(to_bf16(x));
    });
}

/// Rows `rows` of A (row-major bf16, `kp` wide) into `out` (zeroed, `rows.len() * kp` long),
/// leaving zeros past k and past row m. Read as u32s, each row is k's pairs in order.
/// SAFETY: `a` must be a valid (m, k) view.
unsafe fn pack_a(a: Strided, m: usize, k: usize, rows: std::ops::Range<usize>, kp: usize, out: &mut [u16]) {
    let mut scratch = Vec::new();
    for (r, i) in rows.enumerate() {
        if i >= m {
            break;
        }
        // SAFETY: i < m, the view's row count.
        let values = unsafe { a.row(i, k, &mut scratch) };
        dispatch_simd!(round_row(&mut out[r * kp..r * kp + k], values));
    }
}

/// How a kernel takes its operands: K padded to a multiple of `k_multiple`, N to one of
/// `n_multiple`, A's rows in blocks of `rows`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct Layout {
    pub k_multiple: usize,
    pub n_multiple: usize,
    pub rows: usize,
}

/// A (m, k) rounded to bf16 and packed once, row-major and `kp` wide, padded with zero rows to
/// a whole block: for a left operand that many products share (a convolution's weights, which
/// every block of every image multiplies), instead of packing it in each.
pub(crate) struct PackedA {
    data: Vec<u16>,
    kp: usize,
    layout: Layout,
}

impl PackedA {
    /// SAFETY: `a` must be a valid (m, k) view.
    pub unsafe fn new(a: Strided, m: usize, k: usize, layout: Layout) -> Self {
        let kp = k.next_multiple_of(layout.k_multiple);
        let mut data = vec![0u16; m.next_multiple_of(layout.rows) * kp];
        data.par_chunks_mut((layout.rows * kp).max(1)).enumerate().for_each(|(block, out)| {
            let first = block * layout.rows;
            // SAFETY: the caller's contract.
            unsafe { pack_a(a, m, k, first..first + layout.rows, kp, out) };
        });
        PackedA { data, kp, layout }
    }
}

/// A product's left operand: f32 values, packed by each job; bf16 values that a kernel rounded
/// as it wrote them (activations: m rows `stride` apart, row i's values at
/// `values[i * stride..][..k]`, read in place where `stride` is the packing's width, and then
/// zero past k); or packed already.
#[derive(Clone, Copy)]
pub(crate) enum LeftOperand<'a> {
    Values(Strided),
    Rounded { values: &'a [u16], stride: usize },
    Packed(&'a PackedA),
}

/// A product's right operand: f32 values, packed by the product, or packed already (a model's
/// weight matrix, kept packed between forwards).
#[derive(Clone, Copy)]
pub(crate) enum RightOperand<'a> {
    Values(Strided),
    Packed(&'a PackedB),
}

/// One kernel's work on a job's rows: rows `rows` of C (clipped to m) from those rows of A,
/// packed (`rows.len() * kp` values), and all of B.
pub(super) type RowsJob = unsafe fn(a_rows: &[u16], rows: std::ops::Range<usize>, dims: (usize, usize), packed: &PackedB, dst: SyncPtr<f32>, dst_stride: usize, bias: Bias);

/// dst (m, n), row stride `dst_stride`, = A (m, k) B (k, n) + bias on one of the bf16 kernels
/// (its `layout` and `job`): B packed once (unless it comes packed), A's rows shared among the
/// rayon threads when `parallel`.
///
/// SAFETY: the kernel must run on this CPU; `a`, `b` must be valid (m, k) and (k, n) views (a
/// packed one of those rows and columns, in `layout`) and `dst` valid for (m, n) writes at
/// `dst_stride`, not overlapping them; a bias must have n (columns) or m (rows) values.
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn product(layout: Layout, job: RowsJob, (m, n, k): (usize, usize, usize), dst: *mut f32, dst_stride: usize, bias: Bias, a: LeftOperand, b: RightOperand, parallel: bool) {
    if m == 0 || n == 0 {
        return;
    }
    let owned;
    let packed = match b {
        // SAFETY: the caller's contract.
        RightOperand::Values(b) => {
            owned = unsafe { pack_b(b, k, n, layout.k_multiple, layout.n_multiple) };
            &owned
        }
        RightOperand::Packed(b) => b,
    };
    let kp = packed.kp;
    assert!(kp == k.next_multiple_of(layout.k_multiple) && packed.np == n.next_multiple_of(layout.n_multiple), "packed B {kp} x {} for a ({k}, {n}) product in {layout:?}", packed.np);
    if let LeftOperand::Packed(a) = a {
        assert!(a.layout == layout && a.kp == kp && a.data.len() >= m.next_multiple_of(layout.rows) * kp, "packed A in {:?}, {} wide, for a product in {layout:?}, {kp} wide", a.layout, a.kp);
    }
    if let LeftOperand::Rounded { values, stride } = a {
        assert!(stride >= k && values.len() >= m * stride, "{} bf16 values {stride} apart for a ({m}, {k}) left operand", values.len());
    }
    let dst = SyncPtr(dst);
    split_rows(m, layout.rows, parallel, |rows| {
        // SAFETY (every job call): the caller's contract; each job writes only its rows of dst.
        let job = |a_rows: &[u16], rows| unsafe { job(a_rows, rows, (m, n), packed, dst, dst_stride, bias) };
        match a {
            LeftOperand::Values(a) => {
                let mut scratch = vec![0; rows.len() * kp];
                // SAFETY: the caller's contract.
                unsafe { pack_a(a, m, k, rows.clone(), kp, &mut scratch) };
                job(&scratch, rows)
            }
            LeftOperand::Packed(a) => job(&a.data[rows.start * kp..rows.end * kp], rows),
            LeftOperand::Rounded { values, stride } => {
                // Whole blocks of rows already kp apart are read in place; the rest (a last block
                // that passes m, or rows another width apart) is copied with zeros around it.
                let in_place = if stride == kp { (rows.end.min(m) - rows.start) / layout.rows * layout.rows } else { 0 };
                let copied = rows.start + in_place..rows.end;
                if in_place > 0 {
                    job(&values[rows.start * kp..copied.start * kp], rows.start..copied.start);
                }
                if !copied.is_empty() {
                    let mut scratch = vec![0; copied.len() * kp];
                    for (out, i) in scratch.chunks_exact_mut(kp.max(1)).zip(copied.start..copied.end.min(m)) {
                        out[..k].copy_from_slice(&values[i * stride..i * stride + k]);
                    }
                    job(&scratch, copied)
                }
            }
        }
    });
}

/// Shares the product's rows among the rayon threads (when `parallel`) in runs of whole
/// `block`-row blocks, and calls `job` once per run with its rows (which may pass m, up to
/// the next block).
fn split_rows(m: usize, block: usize, parallel: bool, job: impl Fn(std::ops::Range<usize>) + Sync) {
    let blocks = m.div_ceil(block);
    let jobs = if parallel { rayon::current_num_threads().min(blocks) } else { 1 };
    let per_job = blocks.div_ceil(jobs.max(1));
    let run = |j: usize| {
        let (first, last) = (j * per_job * block, ((j + 1) * per_job * block).min(blocks * block));
        if first < last {
            job(first..last)
        }
    };
    if jobs > 1 { (0..jobs).into_par_iter().for_each(run) } else { run(0) }
}


/// Writes a kernel's scratch block c (rows `c_stride` apart) to dst at rows row0.., columns
/// j.., with the bias, clipped to (m, n).
/// SAFETY: dst must be valid for (m, n) writes at `dst_stride`, these rows and columns this
/// job's; c must hold `rows` rows of at least `width` values.
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn write_block(dst: SyncPtr<f32>, dst_stride: usize, bias: Bias, (m, n): (usize, usize), row0: usize, rows: usize, j: usize, width: usize, c: &[f32], c_stride: usize) {
    let width = width.min(n.saturating_sub(j));
    for r in 0..rows.min(m.saturating_sub(row0)) {
        // SAFETY: row row0 + r < m of dst, columns j..j + width <= n, this job's.
        let out = unsafe { std::slice::from_raw_parts_mut(dst.at((row0 + r) * dst_stride + j), width) };
        dispatch_simd!(add_bias(bias, row0 + r, j, out, &c[r * c_stride..r * c_stride + width]));
    }
}

#[inline(always)]
fn add_bias(bias: Bias, i: usize, j: usize, out: &mut [f32], c: &[f32]) {
    bias.add(i, j, out, c)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::{amx, dpbf16};
    use rand::{Rng, SeedableRng};

    /// The bf16 kernels, as (name, whether this CPU runs it, its layout, its job).
    fn kernels() -> [(&'static str, bool, Layout, RowsJob); 2] {
        [("AMX", amx::available(), amx::LAYOUT, amx::rows_job), ("AVX-512 BF16", dpbf16::available(), dpbf16::LAYOUT, dpbf16::rows_job)]
    }

    fn random(n: usize, seed: u64) -> Vec<f32> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..n).map(|_| rng.random_range(-2.0f32..2.0)).collect()
    }

    /// Row-major (m, k) A times (k, n) B (stored transposed when `bt`) in f64, each input
    /// through `round` first.
    fn reference(a: &[f32], b: &[f32], m: usize, n: usize, k: usize, bt: bool, round: fn(f32) -> f32) -> Vec<f64> {
        let mut out = vec![0.0f64; m * n];
        for i in 0..m {
            for j in 0..n {
                out[i * n + j] = (0..k).map(|kk| round(a[i * k + kk]) as f64 * round(if bt { b[j * k + kk] } else { b[kk * n + j] }) as f64).sum();
            }
        }
        out
    }

    /// How a test hands the kernel its operands.
    #[derive(Clone, Copy, Debug, PartialEq)]
    enum Operands {
        /// f32 values, packed by the product.
        Values,
        /// A rounded to bf16 beforehand, its rows k apart, or kp apart with zeros between
        /// (`padded`), B as values.
        RoundedA { padded: bool },
        /// Both packed beforehand.
        Packed,
    }

    /// A (m, k) B (k, n) + bias on one kernel, its operands given as `how` says.
    #[allow(clippy::too_many_arguments)]
    fn multiply((layout, job): (Layout, RowsJob), a: &[f32], b: &[f32], (m, n, k): (usize, usize, usize), bt: bool, parallel: bool, bias: Bias, how: Operands) -> Vec<f32> {
        let mut out = vec![f32::NAN; m * n];
        let av = Strided { ptr: a.as_ptr(), row_stride: k as isize, col_stride: 1 };
        let bv = if bt { Strided { ptr: b.as_ptr(), row_stride: 1, col_stride: k as isize } } else { Strided { ptr: b.as_ptr(), row_stride: n as isize, col_stride: 1 } };
        let stride = match how {
            Operands::RoundedA { padded: true } => k.next_multiple_of(layout.k_multiple),
            _ => k,
        };
        let mut rounded = vec![0u16; m * stride];
        for (out, row) in rounded.chunks_exact_mut(stride.max(1)).zip(a.chunks_exact(k.max(1))) {
            out[..k].iter_mut().zip(row).for_each(|(o, &x)| *o = to_bf16(x));
        }
        // SAFETY: the kernel runs on this CPU (checked by the callers); the views and the output
        // match (m, k), (k, n) and (m, n).
        unsafe {
            let packed = (how == Operands::Packed).then(|| (PackedA::new(av, m, k, layout), pack_b(bv, k, n, layout.k_multiple, layout.n_multiple)));
            let a = match (&packed, how) {
                (Some((a, _)), _) => LeftOperand::Packed(a),
                (None, Operands::RoundedA { .. }) => LeftOperand::Rounded { values: &rounded, stride },
                (None, _) => LeftOperand::Values(av),
            };
            let b = packed.as_ref().map_or(RightOperand::Values(bv), |(_, b)| RightOperand::Packed(b));
            product(layout, job, (m, n, k), out.as_mut_ptr(), n, bias, a, b, parallel)
        };
        out
    }

    #[test]
    fn bf16_rounds_to_nearest_even_and_keeps_specials() {
        assert_eq!(round_to_bf16(1.0 + 2f32.powi(-8)), 1.0, "a tie goes to even");
        assert_eq!(round_to_bf16(1.0 + 3.0 * 2f32.powi(-8)), 1.0 + 2f32.powi(-6), "a tie goes to even, upwards");
        assert_eq!(round_to_bf16(1.0 + 2f32.powi(-8) + 2f32.powi(-12)), 1.0 + 2f32.powi(-7), "above the tie rounds up");
        assert_eq!(round_to_bf16(-0.0).to_bits(), (-0.0f32).to_bits());
        assert_eq!(round_to_bf16(f32::INFINITY), f32::INFINITY);
        assert!(round_to_bf16(f32::NAN).is_nan());
        for x in random(1000, 9) {
            assert!((round_to_bf16(x) - x).abs() <= x.abs() * 2f32.powi(-8), "{x}: half a unit of the last of 8 bits");
        }
    }

    #[test]
    fn products_are_exact_products_of_the_rounded_inputs_at_every_edge_size() {
        for (name, available, layout, job) in kernels() {
            if !available {
                eprintln!("no {name} on this machine: its kernel is not tested here");
                continue;
            }
            for (m, n, k, bt) in [(1, 1, 1, false), (3, 5, 0, false), (2, 17, 0, true), (17, 33, 5, false), (7, 80, 3, true), (64, 64, 64, true), (100, 70, 300, false), (33, 257, 64, true), (257, 64, 257, false), (40, 600, 1100, false)] {
                let (a, b) = (random(m * k, m as u64), random(k * n, n as u64 + 7));
                let exact = reference(&a, &b, m, n, k, bt, round_to_bf16);
                let (columns, rows) = (random(n, 1), random(m, 2));
                for (parallel, bias) in [(false, Bias::None), (true, Bias::None), (true, Bias::Columns(&columns)), (false, Bias::Rows(&rows))] {
                    let got = multiply((layout, job), &a, &b, (m, n, k), bt, parallel, bias, Operands::Values);
                    let expected = |i: usize, j: usize| {
                        exact[i * n + j]
                            + match bias {
                                Bias::None => 0.0,
                                Bias::Columns(c) => c[j] as f64,
                                Bias::Rows(r) => r[i] as f64,
                            }
                    };
                    // Products of bf16 are exact in f32; summing k of them (each below 4) in
                    // f32 errs by well under k * 4 * 2^-23.
                    let bound = (k + 1) as f64 * 4.0 * 2f64.powi(-23);
                    let worst = (0..m * n).map(|e| (got[e] as f64 - expected(e / n, e % n)).abs()).fold(0.0, f64::max);
                    assert!(worst <= bound, "{name} ({m}, {n}, {k}, bt {bt}, parallel {parallel}): error {worst:e} > {bound:e}");
                    // A rounded beforehand (read in place, or copied where its rows are not kp
                    // apart or pass m), and A and B packed beforehand, give the same sums in the
                    // same order.
                    for how in [Operands::RoundedA { padded: false }, Operands::RoundedA { padded: true }, Operands::Packed] {
                        let other = multiply((layout, job), &a, &b, (m, n, k), bt, parallel, bias, how);
                        assert!(got.iter().zip(&other).all(|(x, y)| x.to_bits() == y.to_bits()), "{name} ({m}, {n}, {k}): {how:?} differs");
                    }
                }
            }
            // And the rounding is really there: against the unrounded inputs the error is far
            // larger.
            let (m, n, k) = (45, 50, 700);
            let (a, b) = (random(m * k, 3), random(k * n, 4));
            let got = multiply((layout, job), &a, &b, (m, n, k), false, true, Bias::None, Operands::Values);
            let unrounded = reference(&a, &b, m, n, k, false, |x| x);
            let worst = got.iter().zip(&unrounded).map(|(g, e)| (*g as f64 - e).abs()).fold(0.0, f64::max);
            assert!(worst > 100.0 * k as f64 * 4.0 * 2f64.powi(-23), "{name}: {worst:e}");
        }
    }
}
