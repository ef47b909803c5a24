//! bf16 matrix products on Intel AMX (Sapphire Rapids and later), whose tile unit multiplies
//! bf16 matrices into f32 accumulators several times faster per core than AVX-512 FMAs do f32:
//! the inputs are rounded to bf16 (8 significant bits), products are summed in f32, as under
//! PyTorch's bf16 autocast.
//!
//! A is packed row-major in bf16, B in the pair-interleaved layout of [`super::bf16`] (16-column
//! panels, each row holding two consecutive k of 16 columns). One kernel call keeps a 32 x 32 block of C in four
//! tiles and streams 32-deep slices of A and B through the other four, over all of K; the block
//! of B for 256 columns stays in L2 while every row block of A passes. C goes through a scratch
//! block in L1 to the output, the bias added on the way.
//!
//! (Tried and dropped: f32 accuracy as "bf16x3", each input split into three bf16 terms and
//! the six largest cross products summed. It was as accurate as f32 but 2.3x slower than the
//! gemm crate's f32 on a 2056 x 384 x 1152 product, against bf16's 3.4x faster.)

use std::arch::asm;
use std::sync::OnceLock;

use super::SyncPtr;
use super::bf16::{Bias, Layout, PackedB, write_block};

/// Rows and columns of C one kernel call computes, and the bf16 depth of one tile step.
const BLOCK: usize = 32;
/// Columns of C per pass over the rows: their block of B (K x 256 bf16, 768 KiB for ViT-S's
/// widest K of 1536) stays in L2 while every row block of A passes.
const COLUMNS: usize = 256;

/// Whether this CPU has AMX-BF16 and Linux lets the process use its tile registers (asked once).
pub fn available() -> bool {
    static AVAILABLE: OnceLock<bool> = OnceLock::new();
    *AVAILABLE.get_or_init(request_tiles)
}

#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
fn request_tiles() -> bool {
    // CPUID leaf 7: EDX bit 22 AMX-BF16, bit 24 AMX-TILE.
    let leaf = std::arch::x86_64::__cpuid_count(7, 0);
    if leaf.edx & (1 << 22) == 0 || leaf.edx & (1 << 24) == 0 {
        return false;
    }
    // The tile data state is off until asked for (Linux 5.16+): arch_prctl(ARCH_REQ_XCOMP_PERM,
    // XFEATURE_XTILEDATA). It fails where the kernel or the hypervisor does not offer it.
    const ARCH_REQ_XCOMP_PERM: libc::c_long = 0x1023;
    const XFEATURE_XTILEDATA: libc::c_long = 18;
    // SAFETY: a plain system call with integer arguments.
    unsafe { libc::syscall(libc::SYS_arch_prctl, ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA) == 0 }
}

#[cfg(not(all(target_arch = "x86_64", target_os = "linux")))]
fn request_tiles() -> bool {
    false
}

/// AMX's 64-byte tile configuration: palette 1, tiles 0-7 all 16 rows of 64 bytes.
#[repr(C, align(64))]
struct TileConfig {
    palette: u8,
    start_row: u8,
    reserved: [u8; 14],
    colsb: [u16; 16],
    rows: [u8; 16],
}

impl TileConfig {
    fn full() -> Self {
        let mut c = TileConfig { palette: 1, start_row: 0, reserved: [0; 14], colsb: [0; 16], rows: [0; 16] };
        for t in 0..8 {
            c.colsb[t] = 64;
            c.rows[t] = 16;
        }
        c
    }
}

/// C (32 x 32 f32 at `c`, rows `c_stride` bytes apart) = A rows (32 at `a`, `a_stride` bytes
/// apart) times two B panels, over `steps` 32-deep slices.
/// SAFETY: the tile configuration must be loaded on this thread; every address read or written
/// must lie in its buffer.
#[inline(always)]
unsafe fn kernel(a: *const u16, a_stride: usize, b0: *const u16, b1: *const u16, steps: usize, c: *mut f32, c_stride: usize) {
    let a1 = unsafe { a.byte_add(16 * a_stride) };
    let c_low = unsafe { c.byte_add(16 * c_stride) };
    unsafe {
        asm!("tilezero tmm0", "tilezero tmm1", "tilezero tmm2", "tilezero tmm3", options(nostack, nomem));
    }
    if steps > 0 {
        // SAFETY: as above.
        unsafe {
            asm!(
                "2:",
                "tileloadd tmm4, [{a0} + {stride_a} * 1]",
                "tileloadd tmm5, [{a1} + {stride_a} * 1]",
                "tileloadd tmm6, [{b0} + {stride_b} * 1]",
                "tileloadd tmm7, [{b1} + {stride_b} * 1]",
                "tdpbf16ps tmm0, tmm4, tmm6",
                "tdpbf16ps tmm1, tmm4, tmm7",
                "tdpbf16ps tmm2, tmm5, tmm6",
                "tdpbf16ps tmm3, tmm5, tmm7",
                "add {a0}, 64",
                "add {a1}, 64",
                "add {b0}, 1024",
                "add {b1}, 1024",
                "dec {n}",
                "jnz 2b",
                a0 = inout(reg) a => _, a1 = inout(reg) a1 => _,
                b0 = inout(reg) b0 => _, b1 = inout(reg) b1 => _,
                n = inout(reg) steps => _,
                stride_a = in(reg) a_stride, stride_b = in(reg) 64usize,
                options(nostack, readonly),
            );
        }
    }
    // SAFETY: as above.
    unsafe {
        asm!(
            "tilestored [{c} + {cs} * 1], tmm0",
            "tilestored [{c} + {cs} * 1 + 64], tmm1",
            "tilestored [{cl} + {cs} * 1], tmm2",
            "tilestored [{cl} + {cs} * 1 + 64], tmm3",
            c = in(reg) c, cl = in(reg) c_low, cs = in(reg) c_stride,
            options(nostack),
        );
    }
}

/// How the AMX kernel takes its operands: K and N padded to 32, A in 32-row blocks.
pub(super) const LAYOUT: Layout = Layout { k_multiple: BLOCK, n_multiple: BLOCK, rows: BLOCK };

/// One job: rows `rows` (whole 32-row blocks) of the product. Each 32 x 32 block of C is
/// computed over all of K at once into a scratch block in L1, then written to dst with the bias.
/// SAFETY: [`available`] must have returned true; as [`super::bf16::product`] says.
pub(super) unsafe fn rows_job(a_rows: &[u16], rows: std::ops::Range<usize>, (m, n): (usize, usize), packed: &PackedB, dst: SyncPtr<f32>, dst_stride: usize, bias: Bias) {
    let (kp, np, panel) = (packed.kp, packed.np, packed.panel());
    let mut c = [0.0f32; BLOCK * BLOCK];
    let config = TileConfig::full();
    // SAFETY: AMX is available (the caller's contract); the configuration is 64 valid bytes.
    unsafe { asm!("ldtilecfg [{}]", in(reg) &config, options(nostack, readonly)) };
    for j0 in (0..np).step_by(COLUMNS) {
        for i in (0..rows.len()).step_by(BLOCK) {
            for j in (j0..(j0 + COLUMNS).min(np)).step_by(BLOCK) {
                // SAFETY: row block i of a_rows, panels j/16 and j/16 + 1 of packed.data, the
                // scratch block c and this job's rows of dst, each within its length.
                unsafe {
                    let b0 = packed.data.as_ptr().add((j / 16) * panel);
                    kernel(a_rows.as_ptr().add(i * kp), kp * 2, b0.cast(), b0.add(panel).cast(), kp / BLOCK, c.as_mut_ptr(), BLOCK * 4);
                    write_block(dst, dst_stride, bias, (m, n), rows.start + i, BLOCK, j, BLOCK, &c, BLOCK);
                }
            }
        }
    }
    // SAFETY: releasing the tile state is always allowed once configured.
    unsafe { asm!("tilerelease", options(nostack, nomem)) };
}
