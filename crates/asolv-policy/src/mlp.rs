//! TOTO's BC network (`toto_benchmark/agents/BCAgent.py`, `Policy`): two `DeepMLPBlock`s
//! (Linear -> ReLU -> Dropout) and a final Linear, with Xavier-normal weights and PyTorch's
//! default biases. Parameters carry TOTO's names: `fc1.fc.weight`, `fc1.fc.bias`,
//! `fc2.fc.weight`, `fc2.fc.bias`, `final.weight`, `final.bias` (PyTorch layout, (out, in)).

use asolv_encoders::weights::{Init, ParamLoader};
use burn::module::{Module, Param, ParamId};
use burn::nn::Linear;
use burn::tensor::activation::relu;
use burn::tensor::{Tensor, TensorData};
use rand::Rng;

#[derive(Module, Debug)]
pub struct Mlp {
    fc1: Linear,
    fc2: Linear,
    last: Linear,
}

/// Dropout masks, drawn from the caller's generator so that training is reproducible and
/// resumable (one mask per hidden activation, scaled by 1 / keep as `nn.Dropout` does).
pub struct Dropout<'a, R: Rng> {
    pub prob: f32,
    pub rng: &'a mut R,
}

impl Mlp {
    /// `ids` numbers the parameters (1..=6) so that optimizer state saved in a checkpoint finds
    /// its parameters again when the network is rebuilt.
    pub fn build(l: &mut ParamLoader, in_dim: usize, hidden: usize, out_dim: usize) -> Self {
        let mut id = 0u64;
        let mut linear = |l: &mut ParamLoader, name: &str, d_in: usize, d_out: usize| {
            let xavier = (2.0 / (d_in + d_out) as f32).sqrt();
            let bound = 1.0 / (d_in as f32).sqrt();
            // Stored (out, in) as PyTorch does; burn's Linear holds (in, out). Transposed on the
            // host so that the tensor is contiguous, as it is after an optimizer step: a
            // reloaded policy then computes exactly what the trained one did.
            let stored = l.values(&format!("{name}.weight"), &[d_out, d_in], Init::Normal(xavier));
            let w_t: Vec<f32> = (0..d_in * d_out).map(|k| stored[(k % d_out) * d_in + k / d_out]).collect();
            let w = Tensor::<2>::from_data(TensorData::new(w_t, [d_in, d_out]), l.device());
            let b: Tensor<1> = l.tensor(&format!("{name}.bias"), [d_out], Init::Uniform(bound));
            id += 2;
            // Trainable on an autodiff device; plain tensors for inference.
            let trainable = l.device().is_autodiff();
            Linear {
                weight: Param::initialized(ParamId::from(id - 1), if trainable { w.require_grad() } else { w }),
                bias: Some(Param::initialized(ParamId::from(id), if trainable { b.require_grad() } else { b })),
            }
        };
        let fc1 = linear(l, "fc1.fc", in_dim, hidden);
        let fc2 = linear(l, "fc2.fc", hidden, hidden);
        let last = linear(l, "final", hidden, out_dim);
        Mlp { fc1, fc2, last }
    }

    /// (B, in) normalised inputs -> (B, out) normalised outputs; dropout only when given.
    pub fn forward<R: Rng>(&self, x: Tensor<2>, mut dropout: Option<Dropout<'_, R>>) -> Tensor<2> {
        let mut drop = |h: Tensor<2>| match dropout.as_mut() {
            Some(d) if d.prob > 0.0 => {
                let [b, n] = h.dims();
                let keep = 1.0 - d.prob;
                let mask: Vec<f32> = (0..b * n).map(|_| if d.rng.random::<f32>() < keep { 1.0 / keep } else { 0.0 }).collect();
                let mask = Tensor::<2>::from_data(TensorData::new(mask, [b, n]), &h.device());
                h * mask
            }
            _ => h,
        };
        let h = drop(relu(self.fc1.forward(x)));
        let h = drop(relu(self.fc2.forward(h)));
        self.last.forward(h)
    }

    /// Parameters by TOTO's names, PyTorch layout (weights (out, in)), row-major.
    pub fn named_params(&self) -> Vec<(String, Vec<usize>, Vec<f32>)> {
        let mut out = Vec::new();
        for (name, layer) in [("fc1.fc", &self.fc1), ("fc2.fc", &self.fc2), ("final", &self.last)] {
            let w = layer.weight.val().transpose();
            out.push((format!("{name}.weight"), w.dims().to_vec(), w.into_data().convert::<f32>().try_into_vec::<f32>().expect("f32 weights")));
            if let Some(b) = &layer.bias {
                let b = b.val();
                out.push((format!("{name}.bias"), b.dims().to_vec(), b.into_data().convert::<f32>().try_into_vec::<f32>().expect("f32 biases")));
            }
        }
        out
    }
}
