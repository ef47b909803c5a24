//! Adam in one pass over each parameter. burn's `Adam` updates a parameter in about fourteen
//! tensor operations, each a full pass over memory on one core; for BC's 2048x2048 layer that
//! was most of a training step (perf: scalar and binary ops above the matmuls). Here one
//! parallel loop reads the parameter, gradient and both moments once and writes them back.
//!
//! The arithmetic is burn's, operation for operation and in the same f32 rounding, and the
//! state is burn's `AdamState`, so results and checkpoints are those of `AdamConfig` with the
//! same settings (tested bit for bit). Tensors that are not contiguous f32 flex buffers go to
//! burn's `Adam`.

use burn::optim::{Adam, AdamConfig, AdamState, AdaptiveMomentumState, LearningRate, ModuleOptimizer, Optimizer};
use burn::tensor::{Device, Tensor, TensorData};
use burn_flex::{Flex, FlexTensor};
use rayon::prelude::*;

use crate::kernels::{contiguous_f32, dispatch_simd, untracked_flex, x_from};

/// PyTorch's Adam defaults (betas 0.9 and 0.999, no weight decay) with its eps, 1e-8: how
/// asolv trains every model.
pub fn adam() -> ModuleOptimizer {
    ModuleOptimizer::from(FusedAdam { beta_1: 0.9, beta_2: 0.999, epsilon: 1e-8, fallback: AdamConfig::new().with_epsilon(1e-8).build() })
}

#[derive(Clone)]
struct FusedAdam {
    beta_1: f32,
    beta_2: f32,
    epsilon: f32,
    /// The same settings in burn's `Adam`, for parameters the fused loop does not take.
    fallback: Adam,
}

/// The scalars of step t, derived from t as burn's `AdaptiveMomentum` does.
#[derive(Clone, Copy)]
struct StepScalars {
    beta_1: f32,
    beta_2: f32,
    /// sqrt(1 - beta_2^t) / (1 - beta_1^t): both bias corrections folded together.
    combined: f32,
    /// epsilon sqrt(1 - beta_2^t).
    epsilon: f32,
    lr: f32,
}

#[inline(always)]
fn adam_slice(p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], s: StepScalars) {
    let (f1, f2) = (1.0 - s.beta_1, 1.0 - s.beta_2);
    for (((p, &g), m), v) in p.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
        *m = *m * s.beta_1 + g * f1;
        *v = *v * s.beta_2 + g * g * f2;
        *p -= *m * s.combined / (v.sqrt() + s.epsilon) * s.lr;
    }
}

/// A plain (not autodiff) f32 tensor as its contiguous flex buffer of `n` values; otherwise
/// the tensor back.
fn flex_buffer<const D: usize>(t: Tensor<D>, n: usize) -> Result<FlexTensor, Tensor<D>> {
    match untracked_flex(t)? {
        (f, false) if contiguous_f32(&f, n).is_some() => Ok(f),
        (f, autodiff) => Err(x_from(f, autodiff)),
    }
}

/// `t` itself when nothing else holds its buffer, else a copy that can be written.
fn unshared(mut t: FlexTensor, shape: Vec<usize>) -> FlexTensor {
    if t.try_storage_mut::<f32>().is_some() {
        return t;
    }
    FlexTensor::from_data(TensorData::new(t.as_slice::<f32>().expect("contiguous").to_vec(), shape))
}

impl Optimizer for FusedAdam {
    type State<const D: usize> = AdamState<D>;

    fn step<const D: usize>(&self, lr: LearningRate, tensor: Tensor<D>, grad: Tensor<D>, state: Option<AdamState<D>>) -> (Tensor<D>, Option<AdamState<D>>) {
        let shape = tensor.dims();
        let n = shape.iter().product::<usize>();
        // No state yet is zero moments at step 0: the first update then gives exactly burn's.
        let (done, m, v) = match state {
            Some(s) => (s.momentum.time, s.momentum.moment_1, s.momentum.moment_2),
            None => (0, Tensor::zeros(shape, &tensor.device()), Tensor::zeros(shape, &tensor.device())),
        };
        let (mut p, g, mut m, mut v) = match (flex_buffer(tensor, n), flex_buffer(grad, n), flex_buffer(m, n), flex_buffer(v, n)) {
            (Ok(p), Ok(g), Ok(m), Ok(v)) => (unshared(p, shape.to_vec()), g, unshared(m, shape.to_vec()), unshared(v, shape.to_vec())),
            (p, g, m, v) => {
                let back = |r: Result<FlexTensor, Tensor<D>>| r.map_or_else(|t| t, Tensor::from_primitive::<Flex>);
                let state = AdamState::new(AdaptiveMomentumState::new(done, back(m), back(v)));
                return self.fallback.step(lr, back(p), back(g), Some(state));
            }
        };
        let t = done as i32 + 1;
        let bias_2 = (1.0 - self.beta_2.powi(t)).sqrt();
        let s = StepScalars { beta_1: self.beta_1, beta_2: self.beta_2, combined: bias_2 / (1.0 - self.beta_1.powi(t)), epsilon: self.epsilon * bias_2, lr: lr as f32 };
        let writable = "made unshared above";
        let (ps, ms, vs) = (p.try_storage_mut::<f32>().expect(writable), m.try_storage_mut::<f32>().expect(writable), v.try_storage_mut::<f32>().expect(writable));
        let gs = g.as_slice::<f32>().expect("contiguous");
        const CHUNK: usize = 1 << 15;
        ps.par_chunks_mut(CHUNK)
            .zip(gs.par_chunks(CHUNK))
            .zip(ms.par_chunks_mut(CHUNK))
            .zip(vs.par_chunks_mut(CHUNK))
            .for_each(|(((p, g), m), v)| dispatch_simd!(adam_slice(p, g, m, v, s)));
        let momentum = AdaptiveMomentumState::new(t as usize, x_from(m, false), x_from(v, false));
        (x_from(p, false), Some(AdamState::new(momentum)))
    }

    fn to_device<const D: usize>(state: AdamState<D>, device: &Device) -> AdamState<D> {
        <Adam as Optimizer>::to_device(state, device)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::module::{Module, Param, ParamId};
    use burn::nn::Linear;
    use burn::optim::GradientsParams;

    fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
        t.into_data().convert::<f32>().try_to_vec::<f32>().unwrap()
    }

    /// Values in [-1, 1) from a formula, the same in every call.
    fn pattern(n: usize, salt: usize) -> Vec<f32> {
        (0..n).map(|i| ((i * 7919 + salt * 104_729) % 2003) as f32 / 1001.5 - 1.0).collect()
    }

    /// Weights and biases after `steps` steps of `optim` on a fixed linear regression, with
    /// more weights than one parallel chunk so that the chunked loop is exercised.
    fn train(mut optim: ModuleOptimizer, steps: usize) -> (Vec<f32>, Vec<f32>) {
        let device = Device::flex().autodiff();
        let (d_in, d_out) = (37, 1100);
        let weight = Tensor::<2>::from_data(TensorData::new(pattern(d_in * d_out, 1), [d_in, d_out]), &device).require_grad();
        let bias = Tensor::<1>::from_data(TensorData::new(pattern(d_out, 2), [d_out]), &device).require_grad();
        let mut layer = Linear { weight: Param::initialized(ParamId::from(1), weight), bias: Some(Param::initialized(ParamId::from(2), bias)) };
        for step in 0..steps {
            let x = Tensor::<2>::from_data(TensorData::new(pattern(5 * d_in, 3 + step), [5, d_in]), &device);
            let loss = layer.forward(x).powf_scalar(2.0).mean();
            let grads = GradientsParams::from_grads(loss.backward(), &layer);
            layer = optim.step(1e-2, layer, grads);
        }
        let layer = layer.valid();
        (values(layer.weight.val()), values(layer.bias.expect("bias").val()))
    }

    #[test]
    fn takes_plain_f32_parameters_and_leaves_the_rest_to_burn() {
        let plain = Tensor::<2>::from_data(TensorData::new(pattern(6, 0), [2, 3]), &Device::flex());
        assert!(flex_buffer(plain.clone(), 6).is_ok());
        assert!(flex_buffer(plain.clone().transpose(), 6).is_err(), "a strided view is burn's");
        assert!(flex_buffer(plain.autodiff(), 6).is_err());
    }

    #[test]
    fn matches_burns_adam_bit_for_bit() {
        let fused = train(adam(), 6);
        assert_eq!(fused, train(AdamConfig::new().with_epsilon(1e-8).init(), 6));
        // The steps moved the weights: the comparison is not between two untouched layers.
        assert_ne!(fused, train(adam(), 1));
    }

    #[test]
    fn resumes_from_a_saved_state_as_if_never_stopped() {
        let dir = std::env::temp_dir().join(format!("asolv-adam-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let device = Device::flex().autodiff();
        let w = || Tensor::<2>::from_data(TensorData::new(pattern(12, 4), [3, 4]), &device).require_grad();
        let run = |optim: &mut ModuleOptimizer, mut layer: Linear, from: usize, to: usize| {
            for step in from..to {
                let x = Tensor::<2>::from_data(TensorData::new(pattern(6, 9 + step), [2, 3]), &device);
                let grads = GradientsParams::from_grads(layer.forward(x).powf_scalar(2.0).sum().backward(), &layer);
                layer = optim.step(1e-1, layer, grads);
            }
            layer
        };
        let fresh = || Linear { weight: Param::initialized(ParamId::from(1), w()), bias: None };
        let whole = run(&mut adam(), fresh(), 0, 4);
        let mut first = adam();
        let half = run(&mut first, fresh(), 0, 2);
        first.save(dir.join("adam")).unwrap();
        let mut resumed = adam().load(dir.join("adam")).unwrap();
        let rest = run(&mut resumed, half, 2, 4);
        assert_eq!(values(whole.weight.val()), values(rest.weight.val()));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
