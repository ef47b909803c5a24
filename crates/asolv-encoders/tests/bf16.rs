//! `--matmul bf16`: the ViT's and the convolutions' products with bf16 inputs, on whichever
//! kernel this CPU runs (AMX, AVX-512 BF16, or FMAs on rounded inputs). The setting is
//! process-wide, so it is tested in a binary of its own.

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

fn both(mut f: impl FnMut() -> Vec<f32>) -> (Vec<f32>, Vec<f32>) {
    set_matmul(Matmul::F32);
    let exact = f();
    set_matmul(Matmul::Bf16);
    let reduced = f();
    set_matmul(Matmul::F32);
    (exact, reduced)
}

#[test]
fn bf16_products_keep_the_vit_and_the_resnet_within_bf16_error_of_f32() {
    let device = Device::flex();
    let config = DinoV2Config { embed_dim: 96, depth: 3, num_heads: 3, pos_grid: 4, ..DinoV2Config::vit_s14() };
    let vit = DinoV2::load(&mut ParamLoader::random(0, &device), &config);
    let x = images([2, 3, 56, 70]);
    let (exact, reduced) = both(|| vit.forward(x.clone()).patch_prenorm.into_data().try_into_vec::<f32>().unwrap());
    let e = relative_error(&reduced, &exact);
    // bf16 keeps 8 significant bits (relative rounding up to 2^-9 per input): errors of a few
    // parts in a thousand, and never none.
    assert!(e > 1e-4 && e < 2e-2, "ViT: relative error {e:e}");

    let resnet = BaselineEncoder::random(Baseline::parse("byol").unwrap(), 0, &device);
    // One image (its channels shared between the cores) and two (one image per core).
    for batch in [1, 2] {
        let x = images([batch, 3, 64, 64]);
        let (exact, reduced) = both(|| resnet.forward(x.clone()).unwrap().into_data().try_into_vec::<f32>().unwrap());
        let e = relative_error(&reduced, &exact);
        assert!(e > 1e-4 && e < 2e-2, "ResNet-18, batch {batch}: relative error {e:e}");
    }
}
