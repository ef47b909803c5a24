//! `matmul_flops` counts every product of a ViT and a ResNet forward: the counts equal the
//! architectures' FLOPs worked out by hand (the ViT's by `DinoV2Config::forward_flops`, which
//! `asolv bench` uses where the kernels' counter does not run). The counter is process-wide, so
//! the checks share one test in a binary of their own.

use asolv_encoders::burn::tensor::{Device, Tensor};
use asolv_encoders::dinov2::{DinoV2, DinoV2Config};
use asolv_encoders::weights::ParamLoader;
use asolv_encoders::{Baseline, BaselineEncoder, matmul_flops};

fn flops_of(f: impl FnOnce()) -> u64 {
    let before = matmul_flops();
    f();
    matmul_flops() - before
}

/// torchvision's ResNet-18 without its classifier: 2 C_out H' W' C_in k^2 per convolution.
fn resnet18_flops(side: usize) -> u64 {
    let conv = |c_in: usize, c_out: usize, k: usize, out: usize| (2 * c_out * out * out * c_in * k * k) as u64;
    let mut total = conv(3, 64, 7, side / 2);
    let (mut c_in, mut size) = (64, side / 4); // after the stride-2 stem and max pool
    for (planes, stride) in [(64, 1), (128, 2), (256, 2), (512, 2)] {
        size /= stride;
        total += conv(c_in, planes, 3, size) + conv(planes, planes, 3, size) + 2 * conv(planes, planes, 3, size);
        if stride != 1 || c_in != planes {
            total += conv(c_in, planes, 1, size); // the first block's downsample
        }
        c_in = planes;
    }
    total
}

#[test]
fn the_count_is_every_product_of_a_vit_and_a_resnet() {
    let device = Device::flex();
    let config = DinoV2Config::vit_s14();
    let vit = DinoV2::load(&mut ParamLoader::random(0, &device), &config);
    let images = Tensor::<4>::zeros([2, 3, 28, 42], &device); // 2 x 3 patches
    assert_eq!(flops_of(|| drop(vit.forward(images))), config.forward_flops(2, 28, 42));
    // The figure asolv bench reports for the rows it cannot count (on a GPU).
    assert_eq!(DinoV2Config::vit_b14().forward_flops(1, 336, 504) / 1_000_000_000, 175);

    let byol = BaselineEncoder::random(Baseline::parse("byol").unwrap(), 0, &device);
    let expected = resnet18_flops(224);
    // The hand count is torchvision's published 1.81 GMACs (its 512 x 1000 classifier left out).
    assert!((expected as f64 / 2e9 - 1.814).abs() < 0.002, "{expected}");
    let images = Tensor::<4>::zeros([1, 3, 224, 224], &device);
    assert_eq!(flops_of(|| drop(byol.forward(images).unwrap())), expected);
}
