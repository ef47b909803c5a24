//! The two-hidden-layer MLP of TOTO's BC network (`toto_benchmark/agents/BCAgent.py`,
//! `Policy`: two `DeepMLPBlock`s, Linear -> ReLU -> Dropout, and a final Linear, Xavier-normal
//! weights, PyTorch's default biases), also used by IQL's critics and actor (PyTorch's default
//! initialisation, no dropout). Parameters carry TOTO's names: `fc1.fc.weight`, `fc1.fc.bias`,
//! `fc2.fc.weight`, `fc2.fc.bias`, `final.weight`, `final.bias` (PyTorch layout, (out, in)).

use asolv_encoders::weights::{Init, ParamLoader, transposed};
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

/// How weights are initialised when the loader draws them (biases: PyTorch's U(+-1/sqrt(in))).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum WeightInit {
    /// `nn.init.xavier_normal_`, as TOTO's BC.
    XavierNormal,
    /// `nn.Linear`'s default (Kaiming-uniform with a = sqrt(5): U(+-1/sqrt(in))), as d3rlpy.
    TorchDefault,
}

impl Mlp {
    /// The parameters are numbered `first_id..first_id + 6` so that optimizer state saved in a
    /// checkpoint finds its parameters again when the network is rebuilt.
    pub fn build(l: &mut ParamLoader, in_dim: usize, hidden: usize, out_dim: usize, init: WeightInit, first_id: u64) -> Self {
        let mut id = first_id;
        let mut linear = |l: &mut ParamLoader, name: &str, d_in: usize, d_out: usize| {
            let bound = 1.0 / (d_in as f32).sqrt();
            let weight_init = match init {
                WeightInit::XavierNormal => Init::Normal((2.0 / (d_in + d_out) as f32).sqrt()),
                WeightInit::TorchDefault => Init::Uniform(bound),
            };
            // Stored (out, in) as PyTorch does; burn's Linear holds (in, out). Transposed on the
            // host so that the tensor is contiguous, as it is after an optimizer step: a
            // reloaded policy then computes exactly what the trained one did.
            let stored = l.values(&format!("{name}.weight"), &[d_out, d_in], weight_init);
            let w = Tensor::<2>::from_data(TensorData::new(transposed(&stored, d_out, d_in), [d_in, d_out]), l.device());
            let b: Tensor<1> = l.tensor(&format!("{name}.bias"), [d_out], Init::Uniform(bound));
            id += 2;
            // Trainable on an autodiff device; plain tensors for inference.
            let trainable = l.device().is_autodiff();
            Linear {
                weight: Param::initialized(ParamId::from(id - 2), if trainable { w.require_grad() } else { w }),
                bias: Some(Param::initialized(ParamId::from(id - 1), if trainable { b.require_grad() } else { b })),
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

    /// Polyak averaging for target networks: `self * (1 - tau) + online * tau`, parameter by
    /// parameter, keeping this network's parameter ids; the result is not trainable.
    pub fn soft_update(&self, online: &Mlp, tau: f32) -> Mlp {
        let mix = |t: &Linear, o: &Linear| {
            let w = t.weight.val().detach() * (1.0 - tau) + o.weight.val().detach() * tau;
            let b = t.bias.as_ref().zip(o.bias.as_ref()).map(|(tb, ob)| Param::initialized(tb.id, tb.val().detach() * (1.0 - tau) + ob.val().detach() * tau));
            Linear { weight: Param::initialized(t.weight.id, w), bias: b }
        };
        Mlp { fc1: mix(&self.fc1, &online.fc1), fc2: mix(&self.fc2, &online.fc2), last: mix(&self.last, &online.last) }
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
