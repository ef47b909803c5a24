//! PyTorch's `F.interpolate` (align_corners=False, no antialias) as separable matrices.
//!
//! A 2-D resize is `out = Wy · in · Wxᵀ`; building `Wy`/`Wx` here, with PyTorch's own float32
//! index arithmetic, makes the result match `F.interpolate` and keeps it differentiable and
//! batched (one matmul per axis) in any backend.

/// PyTorch's `area_pixel_compute_scale`: `1/scale_factor` when one was given, else `in/out`,
/// in float32 like its CPU kernels.
fn source_scale(input: usize, output: usize, scale_factor: Option<f64>) -> f32 {
    match scale_factor {
        Some(s) if s > 0.0 => (1.0 / s) as f32,
        _ => input as f32 / output as f32,
    }
}

/// Bicubic (A = -0.75) resampling matrix, `(output, input)`, row-major.
pub fn bicubic_matrix(input: usize, output: usize, scale_factor: Option<f64>) -> Vec<f32> {
    const A: f32 = -0.75;
    let near = |x: f32| ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0;
    let far = |x: f32| ((A * x - 5.0 * A) * x + 8.0 * A) * x - 4.0 * A;
    let scale = source_scale(input, output, scale_factor);
    let mut m = vec![0.0f32; output * input];
    for o in 0..output {
        let real = scale * (o as f32 + 0.5) - 0.5;
        let base = real.floor();
        let t = real - base;
        let weights = [far(t + 1.0), near(t), near(1.0 - t), far(2.0 - t)];
        for (k, w) in weights.iter().enumerate() {
            // Taps outside the input repeat the border (upsample_get_value_bounded).
            let i = (base as i64 - 1 + k as i64).clamp(0, input as i64 - 1) as usize;
            m[o * input + i] += w;
        }
    }
    m
}

/// Bilinear resampling matrix, `(output, input)`, row-major (output size given).
pub fn bilinear_matrix(input: usize, output: usize) -> Vec<f32> {
    let scale = source_scale(input, output, None);
    let mut m = vec![0.0f32; output * input];
    for o in 0..output {
        let real = (scale * (o as f32 + 0.5) - 0.5).max(0.0);
        let i0 = (real as usize).min(input - 1);
        let i1 = if i0 < input - 1 { i0 + 1 } else { i0 };
        let l1 = (real - i0 as f32).clamp(0.0, 1.0);
        m[o * input + i0] += 1.0 - l1;
        m[o * input + i1] += l1;
    }
    m
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_sum_to_one_and_identity_resize_is_identity() {
        for (m, cols) in [(bicubic_matrix(37, 24, Some(24.1 / 37.0)), 37), (bilinear_matrix(36, 10), 36)] {
            for row in m.chunks(cols) {
                assert!((row.iter().sum::<f32>() - 1.0).abs() < 1e-6);
            }
        }
        let id = bicubic_matrix(5, 5, None);
        for o in 0..5 {
            for i in 0..5 {
                assert!((id[o * 5 + i] - (o == i) as i32 as f32).abs() < 1e-7);
            }
        }
    }

    #[test]
    fn bilinear_downscale_by_two_averages_pairs() {
        // Halving: each output sits between two inputs, with weights 1/2 (PyTorch gives the same).
        let m = bilinear_matrix(4, 2);
        assert_eq!(m, vec![0.5, 0.5, 0.0, 0.0, 0.0, 0.0, 0.5, 0.5]);
    }

    #[test]
    fn bicubic_upscale_by_two_matches_pytorch_weights() {
        // F.interpolate(eye(4)[None,None], size=(8, 4), mode='bicubic') first rows, by hand:
        // real = 0.5*(o+0.5)-0.5 -> o=0: -0.25, t=0.75, taps at -2..1 clamped.
        let m = bicubic_matrix(4, 8, None);
        let row0 = &m[0..4];
        let expect_t = |t: f32| {
            let a = -0.75f32;
            let near = |x: f32| ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0;
            let far = |x: f32| ((a * x - 5.0 * a) * x + 8.0 * a) * x - 4.0 * a;
            [far(t + 1.0), near(t), near(1.0 - t), far(2.0 - t)]
        };
        let w = expect_t(0.75);
        assert!((row0[0] - (w[0] + w[1] + w[2])).abs() < 1e-7);
        assert!((row0[1] - w[3]).abs() < 1e-7);
    }
}
