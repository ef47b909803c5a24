//! `--matmul bf16`: the ViT's and the convolutions' products with bf16 inputs, on whichever
//! kernel this CPU runs (AMX, AVX-512 BF16, or FMAs on rounded inputs). The setting is
//! process-wide, so it is tested in a binary of its own.

use std::sync::{Mutex, PoisonError};

use asolv_encoders::burn::module::{Module, ModuleMapper, Param};
use asolv_encoders::burn::tensor::{Device, Tensor, TensorData};
use asolv_encoders::conformance::relative_error;
use asolv_encoders::dinov2::{DinoV2, DinoV2Config};
use asolv_encoders::weights::ParamLoader;
use asolv_encoders::{Baseline, BaselineEncoder, Matmul, set_matmul};
use rand::{Rng, SeedableRng};

fn images(shape: [usize; 4]) -> Tensor<4> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let v: Vec<f32> = (0..shape.iter().product()).map(|_| rng.random_range(-2.0..2.0)).collect();
    Tensor::from_data(TensorData::new(v, shape), &Device::flex())
}

/// A small random ViT-S/14 (96 wide, 3 heads) of `depth` blocks.
fn small_vit(depth: usize, seed: u64) -> DinoV2 {
    let config = DinoV2Config { embed_dim: 96, depth, num_heads: 3, pos_grid: 4, ..DinoV2Config::vit_s14() };
    DinoV2::load(&mut ParamLoader::random(seed, &Device::flex()), &config)
}

/// Its pre-norm patch tokens for `x`.
fn tokens(vit: &DinoV2, x: &Tensor<4>) -> Vec<f32> {
    vit.forward(x.clone()).patch_prenorm.into_data().try_into_vec::<f32>().unwrap()
}

/// Held while a test changes the process-wide setting.
static MODE: Mutex<()> = Mutex::new(());

fn both(mut f: impl FnMut() -> Vec<f32>) -> (Vec<f32>, Vec<f32>) {
    let _mode = MODE.lock().unwrap_or_else(PoisonError::into_inner);
    set_matmul(Matmul::F32);
    let exact = f();
    set_matmul(Matmul::Bf16);
    let reduced = f();
    set_matmul(Matmul::F32);
    (exact, reduced)
}

#[test]
fn bf16_products_keep_the_vit_and_the_resnet_within_bf16_error_of_f32() {
    let vit = small_vit(3, 0);
    let x = images([2, 3, 56, 70]);
    let (exact, reduced) = both(|| tokens(&vit, &x));
    let e = relative_error(&reduced, &exact);
    // bf16 keeps 8 significant bits (relative rounding up to 2^-9 per input): errors of a few
    // parts in a thousand, and never none.
    assert!(e > 1e-4 && e < 2e-2, "ViT: relative error {e:e}");

    let resnet = BaselineEncoder::random(Baseline::parse("byol").unwrap(), 0, &Device::flex());
    // One image (its channels shared between the cores) and two (one image per core).
    for batch in [1, 2] {
        let x = images([batch, 3, 64, 64]);
        let (exact, reduced) = both(|| resnet.forward(x.clone()).unwrap().into_data().try_into_vec::<f32>().unwrap());
        let e = relative_error(&reduced, &exact);
        assert!(e > 1e-4 && e < 2e-2, "ResNet-18, batch {batch}: relative error {e:e}");
    }
}

/// Scales every float parameter, as an optimiser's step replaces them. burn-flex writes a
/// tensor that only one owner holds in place, so the weights may come back in the same buffer.
struct Scale(f32);

impl ModuleMapper for Scale {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        param.map(|t| t.mul_scalar(self.0))
    }
}

#[test]
fn bf16_products_follow_weights_changed_after_they_were_packed() {
    let vit = small_vit(2, 3);
    let x = images([1, 3, 56, 56]);
    let _mode = MODE.lock().unwrap_or_else(PoisonError::into_inner);
    set_matmul(Matmul::Bf16);
    // The first forward packs the weights for the bf16 kernel and keeps them.
    let before = tokens(&vit, &x);
    let vit = vit.map(&mut Scale(1.5));
    let after = tokens(&vit, &x);
    set_matmul(Matmul::F32);
    let exact = tokens(&vit, &x);
    let (e_after, e_before) = (relative_error(&after, &exact), relative_error(&before, &exact));
    assert!(e_after < 2e-2, "the new weights in bf16: relative error {e_after:e}");
    assert!(e_before > 0.2, "the old weights should be far off: {e_before:e}");
}
