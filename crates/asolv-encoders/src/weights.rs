//! Building models from weight files by their official parameter names.
//!
//! Every model constructor asks a [`ParamLoader`] for each parameter by name and shape. Loading
//! from a [`StateDict`] records every missing, mis-shaped and (at [`ParamLoader::finish`])
//! unexpected key, so one error lists them all with shapes; nothing falls back to random values.
//! The same constructors build randomly initialised models (`ParamLoader::random`), so there is
//! one code path from names to modules.
//!
//! Each parameter's id is derived from its full official name, so ids are the same in every
//! run (optimizer state saved by one run loads in the next), and the loader records how each
//! parameter is stored, so a trained module is written back under the same names
//! ([`export_state_dict`]).

use std::collections::BTreeSet;
use std::fmt;

use asolv_formats::{HostData, HostTensor, StateDict};
use burn::module::{Module, ModuleVisitor, Param, ParamId};
use burn::nn::{LayerNorm, LayerNormConfig, Linear};
use burn::tensor::{Device, Tensor, TensorData};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

/// How a parameter is initialised when no weight file is given (PyTorch's defaults per layer).
#[derive(Debug, Clone)]
pub enum Init {
    Zeros,
    Ones,
    Const(f32),
    /// N(0, std), as `trunc_normal_`/`normal_` in the original code.
    Normal(f32),
    /// U(-b, b), e.g. `nn.Linear`'s `1/sqrt(fan_in)`.
    Uniform(f32),
    /// Fixed values (e.g. SOLV's `abs_grid` meshgrid), row-major.
    Values(Vec<f32>),
}

#[derive(Debug, Clone, PartialEq)]
pub struct LoadError {
    pub missing: Vec<(String, Vec<usize>)>,
    pub unexpected: Vec<(String, Vec<usize>)>,
    /// (name, expected shape, found shape)
    pub mis_shaped: Vec<(String, Vec<usize>, Vec<usize>)>,
    /// (name, reason): e.g. integers where floats were expected, or NaN values.
    pub invalid: Vec<(String, String)>,
}

impl fmt::Display for LoadError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "the weight file does not match the model:")?;
        for (name, shape) in &self.missing {
            writeln!(f, "  missing     {name} (expected shape {shape:?})")?;
        }
        for (name, shape) in &self.unexpected {
            writeln!(f, "  unexpected  {name} (shape {shape:?})")?;
        }
        for (name, want, got) in &self.mis_shaped {
            writeln!(f, "  mis-shaped  {name}: expected {want:?}, found {got:?}")?;
        }
        for (name, why) in &self.invalid {
            writeln!(f, "  invalid     {name}: {why}")?;
        }
        Ok(())
    }
}

impl std::error::Error for LoadError {}

enum Source<'a> {
    Dict(&'a StateDict),
    Random(ChaCha8Rng),
}

/// How one parameter is stored in the weight file.
#[derive(Debug, Clone, PartialEq)]
pub struct ParamRecord {
    pub name: String,
    pub id: ParamId,
    /// Shape in the file (e.g. PyTorch's (out, in) for a linear weight).
    pub shape: Vec<usize>,
    /// The module holds the transpose of the file's (out, in) matrix (burn's `Linear`).
    pub transposed: bool,
}

pub struct ParamLoader<'a> {
    source: Source<'a>,
    records: Vec<ParamRecord>,
    device: Device,
    prefix: Vec<String>,
    used: BTreeSet<String>,
    /// Names in the dict that the model knows but does not use (e.g. DINOv2's `mask_token`).
    ignored: BTreeSet<String>,
    error: LoadError,
}

impl<'a> ParamLoader<'a> {
    pub fn from_dict(dict: &'a StateDict, device: &Device) -> Self {
        Self::new(Source::Dict(dict), device)
    }

    pub fn random(seed: u64, device: &Device) -> Self {
        Self::new(Source::Random(ChaCha8Rng::seed_from_u64(seed)), device)
    }

    fn new(source: Source<'a>, device: &Device) -> Self {
        ParamLoader {
            source,
            records: Vec::new(),
            device: device.clone(),
            prefix: Vec::new(),
            used: BTreeSet::new(),
            ignored: BTreeSet::new(),
            error: LoadError { missing: vec![], unexpected: vec![], mis_shaped: vec![], invalid: vec![] },
        }
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    fn full_name(&self, name: &str) -> String {
        let mut parts = self.prefix.clone();
        parts.push(name.to_string());
        parts.join(".")
    }

    /// The full name `name` has in the current scope (`layer1.0.bn1`).
    pub fn name_of(&self, name: &str) -> String {
        self.full_name(name)
    }

    /// Runs `f` with `scope.` prepended to every name it asks for.
    pub fn scope<R>(&mut self, scope: impl fmt::Display, f: impl FnOnce(&mut Self) -> R) -> R {
        self.prefix.push(scope.to_string());
        let r = f(self);
        self.prefix.pop();
        r
    }

    /// Marks a name as known but unused, so it is not reported as unexpected.
    pub fn ignore(&mut self, name: &str) {
        let full = self.full_name(name);
        self.ignored.insert(full);
    }

    /// Whether the dict holds `name` (always false for random initialisation).
    pub fn contains(&self, name: &str) -> bool {
        match &self.source {
            Source::Dict(d) => d.get(&self.full_name(name)).is_some(),
            Source::Random(_) => false,
        }
    }

    /// The values of a float parameter, row-major, checked against `shape`.
    pub fn values(&mut self, name: &str, shape: &[usize], init: Init) -> Vec<f32> {
        let full = self.full_name(name);
        let numel: usize = shape.iter().product();
        match &mut self.source {
            Source::Random(rng) => match init {
                Init::Zeros => vec![0.0; numel],
                Init::Ones => vec![1.0; numel],
                Init::Const(c) => vec![c; numel],
                Init::Normal(std) => (0..numel).map(|_| rng.sample::<f32, _>(StandardNormal) * std).collect(),
                Init::Uniform(b) => (0..numel).map(|_| rng.random_range(-b..=b)).collect(),
                Init::Values(v) => v,
            },
            Source::Dict(dict) => {
                self.used.insert(full.clone());
                let Some(t) = dict.get(&full) else {
                    self.error.missing.push((full, shape.to_vec()));
                    return vec![0.0; numel];
                };
                if t.shape != shape {
                    self.error.mis_shaped.push((full, shape.to_vec(), t.shape.clone()));
                    return vec![0.0; numel];
                }
                match &t.data {
                    HostData::F32(v) if v.iter().all(|x| x.is_finite()) => v.clone(),
                    HostData::F32(_) => {
                        self.error.invalid.push((full, "holds NaN or infinite values".into()));
                        vec![0.0; numel]
                    }
                    HostData::I64(_) => {
                        self.error.invalid.push((full, "holds integers, expected floats".into()));
                        vec![0.0; numel]
                    }
                }
            }
        }
    }

    pub fn tensor<const D: usize>(&mut self, name: &str, shape: [usize; D], init: Init) -> Tensor<D> {
        let v = self.values(name, &shape, init);
        Tensor::from_data(TensorData::new(v, shape), &self.device)
    }

    pub fn param<const D: usize>(&mut self, name: &str, shape: [usize; D], init: Init) -> Param<Tensor<D>> {
        let t = self.tensor(name, shape, init);
        self.register(name, t, shape.to_vec(), false)
    }

    /// A parameter with the id of its full name, recorded for [`export_state_dict`].
    fn register<const D: usize>(&mut self, name: &str, t: Tensor<D>, stored: Vec<usize>, transposed: bool) -> Param<Tensor<D>> {
        let full = self.full_name(name);
        let id = name_id(&full);
        self.records.push(ParamRecord { name: full, id, shape: stored, transposed });
        let mut p = Param::from_tensor(t);
        p.id = id;
        p
    }

    /// `nn.Linear(d_in, d_out)` stored PyTorch-style as `NAME.weight (out, in)`, `NAME.bias (out)`.
    pub fn linear(&mut self, name: &str, d_in: usize, d_out: usize, bias: bool) -> Linear {
        let (w, b) = (format!("{name}.weight"), format!("{name}.bias"));
        self.linear_from(&w, bias.then_some(b.as_str()), d_in, d_out)
    }

    /// A linear layer whose weight and bias have names of their own (e.g. PyTorch attention's
    /// `in_proj_weight`).
    pub fn linear_from(&mut self, weight: &str, bias: Option<&str>, d_in: usize, d_out: usize) -> Linear {
        self.linear_stored(weight, &[d_out, d_in], bias, d_in, d_out)
    }

    /// A linear layer whose weight is stored as `stored`, a shape holding (out, in) row-major
    /// (e.g. a patch convolution's (out, 3, p, p)). burn's `Linear` keeps (in, out): the weight
    /// is transposed on the host so that it is contiguous, as it is after an optimizer step,
    /// and a reloaded model computes exactly what the trained one did.
    pub fn linear_stored(&mut self, weight: &str, stored: &[usize], bias: Option<&str>, d_in: usize, d_out: usize) -> Linear {
        let bound = 1.0 / (d_in as f32).sqrt();
        let w = self.values(weight, stored, Init::Uniform(bound));
        let w_t = Tensor::<2>::from_data(TensorData::new(transposed(&w, d_out, d_in), [d_in, d_out]), &self.device);
        let weight = self.register(weight, w_t, stored.to_vec(), true);
        let bias = bias.map(|b| self.param(b, [d_out], Init::Uniform(bound)));
        Linear { weight, bias }
    }

    /// `nn.LayerNorm(dim, eps)`: `weight` and `bias`.
    pub fn layer_norm(&mut self, name: &str, dim: usize, eps: f64) -> LayerNorm {
        let mut ln = LayerNormConfig::new(dim).with_epsilon(eps).init(&self.device);
        self.scope(name, |l| {
            ln.gamma = l.param("weight", [dim], Init::Ones);
            ln.beta = Some(l.param("bias", [dim], Init::Zeros));
        });
        ln
    }

    /// Every parameter built so far, in order, with its name and stored layout.
    pub fn records(&self) -> &[ParamRecord] {
        &self.records
    }

    /// Reports every problem found, including keys of the dict under `root` that nothing asked for.
    pub fn finish(mut self) -> Result<(), LoadError> {
        if let Source::Dict(dict) = &self.source {
            for (name, t) in &dict.tensors {
                if !self.used.contains(name) && !self.ignored.contains(name) {
                    self.error.unexpected.push((name.clone(), t.shape.clone()));
                }
            }
        }
        let e = self.error;
        if e.missing.is_empty() && e.unexpected.is_empty() && e.mis_shaped.is_empty() && e.invalid.is_empty() {
            Ok(())
        } else {
            Err(e)
        }
    }
}

/// The transpose of a row-major (rows, cols) matrix, row-major (cols, rows): PyTorch's
/// (out, in) linear weights to burn's (in, out) and back.
pub fn transposed(values: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    (0..rows * cols).map(|k| values[(k % rows) * cols + k / rows]).collect()
}

/// A parameter id derived from its full name (FNV-1a), stable across runs and processes.
pub fn name_id(name: &str) -> ParamId {
    let hash = name.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3));
    ParamId::from(hash)
}

/// A module's current parameter values under the names and layouts of `records` (as
/// [`ParamLoader::records`] gave them when the module was built).
pub fn export_state_dict<M: Module>(module: &M, records: &[ParamRecord]) -> StateDict {
    struct Collect(std::collections::HashMap<ParamId, (Vec<usize>, Vec<f32>)>);
    impl ModuleVisitor for Collect {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let t = param.val();
            let shape = t.dims().to_vec();
            let values = t.try_into_vec_as::<f32>().unwrap_or_default();
            self.0.insert(param.id, (shape, values));
        }
    }
    let mut c = Collect(Default::default());
    module.visit(&mut c);
    let mut dict = StateDict::default();
    for r in records {
        let Some((shape, values)) = c.0.get(&r.id) else { continue };
        let values = if r.transposed {
            // The module holds (in, out); the file (out, in).
            transposed(values, shape[0], shape[1])
        } else {
            values.clone()
        };
        dict.insert(r.name.clone(), HostTensor::f32(r.shape.clone(), values));
    }
    dict
}

/// The names and shapes a model constructor asks for, in order: what a weight file for it
/// must hold (used to write checkpoints and to test loaders).
pub fn expected_params(build: impl FnOnce(&mut ParamLoader)) -> Vec<(String, Vec<usize>)> {
    let empty = StateDict::default();
    let mut l = ParamLoader::from_dict(&empty, &Device::flex());
    build(&mut l);
    match l.finish() {
        Ok(()) => Vec::new(),
        Err(e) => e.missing,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use asolv_formats::HostTensor;

    #[test]
    fn reports_missing_unexpected_and_mis_shaped_keys_with_shapes() {
        let mut dict = StateDict::default();
        dict.insert("a.weight", HostTensor::f32(vec![3, 2], vec![0.0; 6]));
        dict.insert("a.bias", HostTensor::f32(vec![4], vec![0.0; 4]));
        dict.insert("stray", HostTensor::f32(vec![5], vec![0.0; 5]));
        dict.insert("n", HostTensor::f32(vec![1], vec![f32::NAN]));
        let device = Device::flex();
        let mut l = ParamLoader::from_dict(&dict, &device);
        let _ = l.linear("a", 2, 3, true);
        let _ = l.tensor("b", [7], Init::Zeros);
        let _ = l.tensor("n", [1], Init::Zeros);
        let e = l.finish().unwrap_err();
        assert_eq!(e.missing, vec![("b".to_string(), vec![7])]);
        assert_eq!(e.unexpected, vec![("stray".to_string(), vec![5])]);
        assert_eq!(e.mis_shaped, vec![("a.bias".to_string(), vec![3], vec![4])]);
        assert_eq!(e.invalid.len(), 1);
        let text = e.to_string();
        assert!(text.contains("missing     b (expected shape [7])"), "{text}");
        assert!(text.contains("unexpected  stray (shape [5])"), "{text}");
    }

    #[test]
    fn random_init_is_deterministic() {
        let device = Device::flex();
        let a = ParamLoader::random(7, &device).values("w", &[10], Init::Normal(1.0));
        let b = ParamLoader::random(7, &device).values("w", &[10], Init::Normal(1.0));
        let c = ParamLoader::random(8, &device).values("w", &[10], Init::Normal(1.0));
        assert_eq!(a, b);
        assert_ne!(a, c);
    }
}
