//! bf16 matrix products on AVX-512 BF16 (AMD Zen 4 and later, Intel Cooper Lake and Sapphire
//! Rapids), for CPUs without AMX's tiles: `vdpbf16ps` multiplies 16 pairs of bf16 values and
//! adds each pair's sum to an f32 lane, twice the multiply-adds of an f32 FMA for the same
//! instruction slot. Measured on a Zen 5 core: about 320 GFLOP/s in the kernel alone, against
//! about 170 for the gemm crate's f32.
//!
//! The blocking is the usual register-blocked one: a 6 x 64 block of C in 24 vector
//! accumulators, over all of K at once, each step one pair of k: four 16-column vectors of B
//! (the pair-interleaved panels of [`super::bf16`]) and six broadcast pairs of A (row-major
//! bf16, as AMX reads it). B's columns are taken in blocks that stay in L2 while every row of
//! A passes. A block inside C goes straight to the output with its bias added in registers; an
//! edge block goes through a scratch block, clipped on the way (the copy of every block through
//! scratch was 3.7% of a ViT-B/14 forward).

use std::arch::x86_64::*;

use super::SyncPtr;
use super::bf16::{Bias, Layout, PackedB, write_block};

/// Rows of C one kernel call computes.
const ROWS: usize = 6;
/// 16-column panels (vectors) of C one kernel call computes: 64 columns.
const PANELS: usize = 4;
const COLUMNS: usize = 16 * PANELS;
/// Bytes of packed B per block of columns, which stay in L2 (1 MiB or more a core on every CPU
/// with AVX-512 BF16) while every row of A passes.
const B_BLOCK_BYTES: usize = 512 << 10;

/// Whether this CPU has AVX-512 BF16 (asked once by the standard library's detection).
pub fn available() -> bool {
    is_x86_feature_detected!("avx512f") && is_x86_feature_detected!("avx512bf16")
}

/// How the kernel takes its operands: K in pairs, N padded to 16, A in 6-row blocks.
pub(super) const LAYOUT: Layout = Layout { k_multiple: 2, n_multiple: 16, rows: ROWS };

/// One job: rows `rows` (whole 6-row blocks) of the product.
/// SAFETY: [`available`] must have returned true; as [`super::bf16::product`] says.
pub(super) unsafe fn rows_job(a_rows: &[u16], rows: std::ops::Range<usize>, (m, n): (usize, usize), packed: &PackedB, dst: SyncPtr<f32>, dst_stride: usize, bias: Bias) {
    let (kp, np, panel) = (packed.kp, packed.np, packed.panel());
    let mut c = [0.0f32; ROWS * COLUMNS];
    if kp == 0 {
        // An empty sum: C is its bias.
        for i in (0..rows.len()).step_by(ROWS) {
            for j in (0..np).step_by(COLUMNS) {
                // SAFETY: this job's rows of dst, clipped to (m, n).
                unsafe { write_block(dst, dst_stride, bias, (m, n), rows.start + i, ROWS, j, COLUMNS, &c, COLUMNS) };
            }
        }
        return;
    }
    let b_block = (B_BLOCK_BYTES / (2 * kp).max(1)).max(COLUMNS) / COLUMNS * COLUMNS;
    for j0 in (0..np).step_by(b_block) {
        for i in (0..rows.len()).step_by(ROWS) {
            for j in (j0..(j0 + b_block).min(np)).step_by(COLUMNS) {
                // SAFETY: rows i..i + 6 of a_rows (kp / 2 pairs each), panels j / 16.. of
                // packed.data (at most four, all inside np), the scratch block c and this
                // job's rows of dst.
                unsafe {
                    let (a0, b0) = (a_rows.as_ptr().add(i * kp).cast::<u32>(), packed.data.as_ptr().add(j / 16 * panel));
                    let row0 = rows.start + i;
                    if row0 + ROWS <= m && j + COLUMNS <= n {
                        // A whole block inside C: straight to dst, the bias added in registers.
                        kernel::<PANELS>((a0, kp / 2, b0, panel), Out { ptr: dst.at(row0 * dst_stride + j), stride: dst_stride, bias, row0, col0: j });
                        continue;
                    }
                    // An edge block, through the scratch block and clipped.
                    let args = (a0, kp / 2, b0, panel);
                    let out = Out { ptr: c.as_mut_ptr(), stride: COLUMNS, bias: Bias::None, row0: 0, col0: 0 };
                    match (np - j) / 16 {
                        1 => kernel::<1>(args, out),
                        2 => kernel::<2>(args, out),
                        3 => kernel::<3>(args, out),
                        _ => kernel::<PANELS>(args, out),
                    }
                    write_block(dst, dst_stride, bias, (m, n), row0, ROWS, j, COLUMNS, &c, COLUMNS);
                }
            }
        }
    }
}

/// Where a kernel call writes its 6 x 16 P block: rows `stride` apart from `ptr`, with the
/// bias of C's rows row0.. and columns col0.. added.
struct Out<'a> {
    ptr: *mut f32,
    stride: usize,
    bias: Bias<'a>,
    row0: usize,
    col0: usize,
}

/// out (6 x 16 P) = six rows of A (`pairs` u32 pairs each, rows `pairs` apart, not necessarily
/// 4-byte aligned) times P panels of B (`panel` u32s apart), over all pairs, + the bias.
/// SAFETY: AVX-512 BF16 must be available; `pairs` must be at least 1; every address read must
/// lie in its buffer, and out must be valid for the block's writes (and its bias for its rows
/// and columns).
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn kernel<const P: usize>((a, pairs, b, panel): (*const u32, usize, *const u32, usize), out: Out) {
    // SAFETY: the caller's contract. Without it, the accumulators were zeroed in memory for the
    // loop that might not run: a call to memset in every block (1.5% of a ViT-B forward).
    unsafe { std::hint::assert_unchecked(pairs > 0) };
    let mut acc = [[_mm512_setzero_ps(); P]; ROWS];
    for p in 0..pairs {
        // SAFETY (the loads): pair p of panels 0..P and of rows 0..6, inside their buffers by
        // the caller's contract; a bf16 vector is 32 bf16 values, reinterpreted.
        let bv: [__m512bh; P] = std::array::from_fn(|v| unsafe { std::mem::transmute(_mm512_loadu_si512(b.add(v * panel + p * 16).cast())) });
        for (r, acc) in acc.iter_mut().enumerate() {
            let pair = unsafe { a.add(r * pairs + p).read_unaligned() };
            let av: __m512bh = unsafe { std::mem::transmute(_mm512_set1_epi32(pair as i32)) };
            for (acc, bv) in acc.iter_mut().zip(bv) {
                *acc = _mm512_dpbf16_ps(*acc, av, bv);
            }
        }
    }
    // The same f32 additions as write_block's, so a block gives the same bits either way.
    for (r, acc) in acc.iter().enumerate() {
        for (v, acc) in acc.iter().enumerate() {
            // SAFETY: the caller's contract: row r, columns 16 v.. of the block, and their bias.
            unsafe {
                let value = match out.bias {
                    Bias::None => *acc,
                    Bias::Columns(b) => _mm512_add_ps(*acc, _mm512_loadu_ps(b.as_ptr().add(out.col0 + v * 16))),
                    Bias::Rows(b) => _mm512_add_ps(*acc, _mm512_set1_ps(b[out.row0 + r])),
                };
                _mm512_storeu_ps(out.ptr.add(r * out.stride + v * 16), value);
            }
        }
    }
}
