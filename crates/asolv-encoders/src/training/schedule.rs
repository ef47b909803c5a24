//! SOLV's schedules: learning rate (linear warm-up, then exponential decay halving every third
//! of the remaining steps), the merger's training-time skip probability, and gradient clipping
//! by the global norm (`torch.nn.utils.clip_grad_norm_`).

use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::GradientsParams;
use burn::tensor::Tensor;

/// Learning rate at `step` (0-based) of `total`, warm-up over `warmup` steps.
pub fn learning_rate(base: f64, step: usize, total: usize, warmup: usize) -> f64 {
    if step < warmup {
        return base * (step + 1) as f64 / warmup as f64;
    }
    let decay_steps = (total.saturating_sub(warmup) as f64 / 3.0).max(1.0);
    base * 0.5f64.powf((step - warmup) as f64 / decay_steps)
}

/// Probability that a sample skips the merger in `epoch` (0-based) of `epochs`:
/// `1 - ln(epoch + 1) / ln(epochs)`, so always at first and never in the last epoch.
pub fn merge_skip_probability(epoch: usize, epochs: usize) -> f64 {
    if epochs <= 1 {
        return 0.0;
    }
    (1.0 - ((epoch + 1) as f64).ln() / (epochs as f64).ln()).clamp(0.0, 1.0)
}

/// Scales all gradients by `min(1, max_norm / total_norm)`; returns the norm before clipping.
pub fn clip_global_norm<M: Module>(module: &M, grads: &mut GradientsParams, max_norm: f32) -> f32 {
    struct SumSquares<'a> {
        grads: &'a GradientsParams,
        sum: Option<Tensor<1>>,
    }
    impl ModuleVisitor for SumSquares<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if let Some(g) = self.grads.get::<D>(param.id) {
                let s = g.powi_scalar(2).sum();
                self.sum = Some(match self.sum.take() {
                    Some(acc) => acc + s,
                    None => s,
                });
            }
        }
    }
    struct Scale<'a> {
        grads: &'a mut GradientsParams,
        factor: f32,
    }
    impl ModuleVisitor for Scale<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if let Some(g) = self.grads.remove::<D>(param.id) {
                self.grads.register(param.id, g * self.factor);
            }
        }
    }
    let mut s = SumSquares { grads, sum: None };
    module.visit(&mut s);
    let norm = s.sum.map_or(0.0, |t| t.into_scalar::<f32>().sqrt());
    if norm > max_norm {
        // PyTorch: clip_coef = max_norm / (total_norm + 1e-6), applied when below 1.
        module.visit(&mut Scale { grads, factor: max_norm / (norm + 1e-6) });
    }
    norm
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn learning_rate_warms_up_then_halves_every_third_of_the_rest() {
        let (base, total, warm) = (4e-4, 1000, 50);
        assert!((learning_rate(base, 0, total, warm) - base / 50.0).abs() < 1e-12);
        assert!((learning_rate(base, 49, total, warm) - base).abs() < 1e-12);
        assert!((learning_rate(base, 50, total, warm) - base).abs() < 1e-12);
        let third = (1000.0 - 50.0) / 3.0;
        let at = |k: f64| learning_rate(base, 50 + (k * third).round() as usize, total, warm);
        assert!((at(1.0) / base - 0.5).abs() < 1e-3, "{}", at(1.0) / base);
        assert!((at(2.0) / base - 0.25).abs() < 1e-3);
    }

    #[test]
    fn merge_is_always_skipped_first_and_never_last() {
        assert_eq!(merge_skip_probability(0, 180), 1.0);
        assert_eq!(merge_skip_probability(179, 180), 0.0);
        let mid = merge_skip_probability(12, 180); // 1 - ln 13 / ln 180
        assert!((mid - (1.0 - 13f64.ln() / 180f64.ln())).abs() < 1e-12);
    }
}
