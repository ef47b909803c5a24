//! The image augmentations of the self-supervised baselines (BYOL, MoCo v2), as torchvision
//! computes them, drawn from an explicit random generator so that a run is deterministic:
//! a random resized crop (`RandomResizedCrop`, scale 0.08-1, ratio 3/4-4/3), a horizontal flip,
//! colour jitter (brightness, contrast, saturation, then hue: a fixed order, where torchvision
//! draws one per view), grayscale, and a Gaussian blur.
//! Output: a normalised (3, S, S) image, row-major, as the networks read it.

use burn::tensor::{Device, Tensor, TensorData};
use image::imageops::FilterType;
use image::{RgbImage, imageops};
use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::preprocess::{IMAGENET_MEAN, IMAGENET_STD};

/// Probabilities and strengths; [`Augmentations::byol`] is byol-pytorch's default pipeline.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Augmentations {
    /// Output side S.
    pub side: usize,
    /// Smallest crop area, as a fraction of the frame.
    pub min_scale: f64,
    pub flip: f64,
    /// Colour jitter: probability, then the strengths of brightness, contrast, saturation, hue.
    pub jitter: f64,
    pub jitter_strength: [f64; 4],
    pub grayscale: f64,
    /// Gaussian blur: probability, the range its sigma is drawn from (pixels of the view), and
    /// the kernel's half-width (None: 3 sigma, the extent of PIL's Gaussian).
    pub blur: f64,
    pub blur_sigma: [f64; 2],
    pub blur_radius: Option<usize>,
}

impl Augmentations {
    /// byol-pytorch's `DEFAULT_AUG`: jitter (0.8, 0.8, 0.8, 0.2) with p 0.3, grayscale 0.2,
    /// flip 0.5, blur 0.2, a crop of 8-100% of the frame.
    pub fn byol(side: usize) -> Self {
        Augmentations { side, min_scale: 0.08, flip: 0.5, jitter: 0.3, jitter_strength: [0.8, 0.8, 0.8, 0.2], grayscale: 0.2, blur: 0.2, blur_sigma: [1.0, 2.0], blur_radius: Some(1) }
    }

    /// MoCo v2's `augmentation` (`--aug-plus` of facebookresearch/moco's `main_moco.py`): a crop
    /// of 20-100% of the frame, jitter (0.4, 0.4, 0.4, 0.1) with p 0.8, grayscale 0.2, PIL's
    /// Gaussian blur with sigma 0.1-2 and p 0.5, flip 0.5. MoCo blurs 224-pixel views; the sigma
    /// range is scaled to `side`, so that a view is blurred as much for its size.
    pub fn moco_v2(side: usize) -> Self {
        let scale = side as f64 / 224.0;
        Augmentations { side, min_scale: 0.2, flip: 0.5, jitter: 0.8, jitter_strength: [0.4, 0.4, 0.4, 0.1], grayscale: 0.2, blur: 0.5, blur_sigma: [0.1 * scale, 2.0 * scale], blur_radius: None }
    }

    /// One augmented view of `frame`: (3, S, S) floats normalised by ImageNet's statistics.
    pub fn view(&self, frame: &RgbImage, rng: &mut impl Rng) -> Vec<f32> {
        let (x, y, w, h) = crop_box(frame.width() as usize, frame.height() as usize, self.min_scale, rng);
        let crop = imageops::crop_imm(frame, x as u32, y as u32, w as u32, h as u32).to_image();
        let side = self.side as u32;
        let mut img = imageops::resize(&crop, side, side, FilterType::Triangle);
        if rng.random::<f64>() < self.flip {
            imageops::flip_horizontal_in_place(&mut img);
        }
        let mut px: Vec<[f32; 3]> = img.pixels().map(|p| p.0.map(|c| c as f32 / 255.0)).collect();
        if rng.random::<f64>() < self.jitter {
            let [b, c, s, h] = self.jitter_strength;
            let factor = |rng: &mut dyn rand::RngCore, strength: f64| rng.random_range((1.0 - strength).max(0.0)..=1.0 + strength) as f32;
            let (fb, fc, fs) = (factor(rng, b), factor(rng, c), factor(rng, s));
            let hue = rng.random_range(-h..=h) as f32;
            jitter(&mut px, fb, fc, fs, hue);
        }
        if rng.random::<f64>() < self.grayscale {
            px.iter_mut().for_each(|p| *p = [gray(*p); 3]);
        }
        if rng.random::<f64>() < self.blur {
            let sigma = rng.random_range(self.blur_sigma[0]..=self.blur_sigma[1]) as f32;
            let radius = self.blur_radius.unwrap_or((3.0 * sigma).ceil().max(1.0) as usize);
            px = blur(&px, self.side, sigma, radius);
        }
        let n = self.side * self.side;
        let mut out = vec![0.0; 3 * n];
        for (i, p) in px.iter().enumerate() {
            for c in 0..3 {
                out[c * n + i] = (p[c] - IMAGENET_MEAN[c]) / IMAGENET_STD[c];
            }
        }
        out
    }
}

/// Two views of each of `batch` frames drawn at random: (2B, 3, S, S), the first views then
/// the second, as the two-view objectives (BYOL, MoCo) take them.
pub fn paired_views(frames: &[RgbImage], augment: &Augmentations, batch: usize, rng: &mut impl Rng, device: &Device) -> Tensor<4> {
    let picks: Vec<usize> = (0..batch).map(|_| rng.random_range(0..frames.len())).collect();
    let views: Vec<[Vec<f32>; 2]> = picks.iter().map(|&i| [augment.view(&frames[i], rng), augment.view(&frames[i], rng)]).collect();
    let s = augment.side;
    let data: Vec<f32> = (0..2).flat_map(|v| views.iter().flat_map(move |pair| pair[v].iter().copied())).collect();
    Tensor::from_data(TensorData::new(data, [2 * batch, 3, s, s]), device)
}

/// torchvision's `RandomResizedCrop.get_params`: ten tries at an area of
/// U(min_scale, 1) of the frame with a log-uniform aspect ratio in [3/4, 4/3], then the
/// centre crop of the ratio clamped into that range. (x, y, w, h).
fn crop_box(width: usize, height: usize, min_scale: f64, rng: &mut impl Rng) -> (usize, usize, usize, usize) {
    let area = (width * height) as f64;
    let (lo, hi) = ((3.0f64 / 4.0).ln(), (4.0f64 / 3.0).ln());
    for _ in 0..10 {
        let target = area * rng.random_range(min_scale..=1.0);
        let ratio = rng.random_range(lo..=hi).exp();
        let w = (target * ratio).sqrt().round() as usize;
        let h = (target / ratio).sqrt().round() as usize;
        if 0 < w && w <= width && 0 < h && h <= height {
            return (rng.random_range(0..=width - w), rng.random_range(0..=height - h), w, h);
        }
    }
    let ratio = width as f64 / height as f64;
    let (w, h) = if ratio < 3.0 / 4.0 {
        (width, (width as f64 / (3.0 / 4.0)).round() as usize)
    } else if ratio > 4.0 / 3.0 {
        ((height as f64 * 4.0 / 3.0).round() as usize, height)
    } else {
        (width, height)
    };
    ((width - w) / 2, (height - h) / 2, w, h)
}

/// ITU-R 601-2 luma, as torchvision's `rgb_to_grayscale`.
fn gray([r, g, b]: [f32; 3]) -> f32 {
    0.299 * r + 0.587 * g + 0.114 * b
}

/// torchvision's `adjust_brightness`, `adjust_contrast` (towards the image's mean gray),
/// `adjust_saturation` (towards each pixel's gray) and `adjust_hue` (a shift of the hue by
/// `hue` turns), each clamped to [0, 1].
fn jitter(px: &mut [[f32; 3]], brightness: f32, contrast: f32, saturation: f32, hue: f32) {
    let blend = |a: f32, b: f32, f: f32| (f * a + (1.0 - f) * b).clamp(0.0, 1.0);
    px.iter_mut().for_each(|p| *p = p.map(|c| (c * brightness).clamp(0.0, 1.0)));
    let mean = px.iter().map(|&p| gray(p)).sum::<f32>() / px.len().max(1) as f32;
    px.iter_mut().for_each(|p| *p = p.map(|c| blend(c, mean, contrast)));
    px.iter_mut().for_each(|p| {
        let g = gray(*p);
        *p = p.map(|c| blend(c, g, saturation));
    });
    if hue != 0.0 {
        px.iter_mut().for_each(|p| {
            let (h, s, v) = rgb_to_hsv(*p);
            *p = hsv_to_rgb((h + hue).rem_euclid(1.0), s, v);
        });
    }
}

fn rgb_to_hsv([r, g, b]: [f32; 3]) -> (f32, f32, f32) {
    let (max, min) = (r.max(g).max(b), r.min(g).min(b));
    let d = max - min;
    let h = if d == 0.0 {
        0.0
    } else if max == r {
        ((g - b) / d).rem_euclid(6.0) / 6.0
    } else if max == g {
        ((b - r) / d + 2.0) / 6.0
    } else {
        ((r - g) / d + 4.0) / 6.0
    };
    (h, if max == 0.0 { 0.0 } else { d / max }, max)
}

fn hsv_to_rgb(h: f32, s: f32, v: f32) -> [f32; 3] {
    let i = (h * 6.0).floor();
    let f = h * 6.0 - i;
    let (p, q, t) = (v * (1.0 - s), v * (1.0 - s * f), v * (1.0 - s * (1.0 - f)));
    match i as i32 % 6 {
        0 => [v, t, p],
        1 => [q, v, p],
        2 => [p, v, t],
        3 => [p, q, v],
        4 => [t, p, v],
        _ => [v, p, q],
    }
}

/// A Gaussian blur over (2 radius + 1)^2 pixels with reflected borders (torchvision's
/// `gaussian_blur` pads by reflection); the radius is at most side - 1.
fn blur(px: &[[f32; 3]], side: usize, sigma: f32, radius: usize) -> Vec<[f32; 3]> {
    let r = radius.min(side - 1) as isize;
    let k: Vec<f32> = (-r..=r).map(|o| (-0.5 * (o * o) as f32 / (sigma * sigma)).exp()).collect();
    let sum: f32 = k.iter().sum();
    let k: Vec<f32> = k.iter().map(|x| x / sum).collect();
    let reflect = |i: isize| -> usize {
        let n = side as isize;
        (if i < 0 { -i } else if i >= n { 2 * n - 2 - i } else { i }) as usize
    };
    let pass = |src: &[[f32; 3]], horizontal: bool| -> Vec<[f32; 3]> {
        (0..side * side)
            .map(|idx| {
                let (y, x) = ((idx / side) as isize, (idx % side) as isize);
                let mut acc = [0.0; 3];
                for (o, &w) in (-r..=r).zip(&k) {
                    let j = if horizontal { y as usize * side + reflect(x + o) } else { reflect(y + o) * side + x as usize };
                    (0..3).for_each(|c| acc[c] += w * src[j][c]);
                }
                acc
            })
            .collect()
    };
    pass(&pass(px, true), false)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn hsv_round_trips_and_a_hue_shift_of_a_third_turns_red_green() {
        for p in [[0.2, 0.5, 0.9], [1.0, 0.0, 0.0], [0.3, 0.3, 0.3], [0.0, 0.7, 0.1]] {
            let (h, s, v) = rgb_to_hsv(p);
            let q = hsv_to_rgb(h, s, v);
            assert!(p.iter().zip(q).all(|(a, b)| (a - b).abs() < 1e-5), "{p:?} {q:?}");
        }
        let mut px = vec![[1.0, 0.0, 0.0]];
        jitter(&mut px, 1.0, 1.0, 1.0, 1.0 / 3.0);
        assert!((px[0][1] - 1.0).abs() < 1e-5 && px[0][0].abs() < 1e-5, "{:?}", px[0]);
    }

    #[test]
    fn jitter_factors_of_one_change_nothing_and_zero_saturation_is_gray() {
        let orig = vec![[0.2, 0.5, 0.9], [0.6, 0.1, 0.3]];
        let mut px = orig.clone();
        jitter(&mut px, 1.0, 1.0, 1.0, 0.0);
        assert_eq!(px, orig);
        jitter(&mut px, 1.0, 1.0, 0.0, 0.0);
        assert!(px.iter().zip(&orig).all(|(p, o)| p.iter().all(|&c| (c - gray(*o)).abs() < 1e-6)));
    }

    #[test]
    fn a_blur_keeps_a_flat_image_and_spreads_a_point_symmetrically() {
        let flat = vec![[0.5; 3]; 9];
        assert!(blur(&flat, 3, 1.5, 1).iter().all(|p| p.iter().all(|&c| (c - 0.5).abs() < 1e-6)));
        let mut point = vec![[0.0; 3]; 25];
        point[12] = [1.0; 3];
        let b = blur(&point, 5, 1.0, 1);
        assert!((b[7][0] - b[11][0]).abs() < 1e-7 && (b[11][0] - b[13][0]).abs() < 1e-7 && b[12][0] > b[7][0] && b[0][0] == 0.0);
        assert!((b.iter().map(|p| p[0]).sum::<f32>() - 1.0).abs() < 1e-5, "mass is kept away from the border");
        // A wider kernel: the 3x3 neighbours of the centre by hand, e^(-1/2) and e^(-1) of the
        // centre's weight for sigma 1, and mass two pixels out.
        let mut point = vec![[0.0; 3]; 49];
        point[24] = [1.0; 3];
        let b = blur(&point, 7, 1.0, 2);
        assert!((b[23][0] / b[24][0] - (-0.5f32).exp()).abs() < 1e-5 && (b[16][0] / b[24][0] - (-1.0f32).exp()).abs() < 1e-5);
        assert!(b[22][0] > 0.0 && b[21][0] == 0.0, "radius 2 reaches two pixels, not three");
        assert!((b.iter().map(|p| p[0]).sum::<f32>() - 1.0).abs() < 1e-5);
    }

    #[test]
    fn crops_lie_in_the_frame_and_views_are_deterministic_per_seed() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        for _ in 0..200 {
            let (x, y, w, h) = crop_box(320, 240, 0.08, &mut rng);
            assert!(w > 0 && h > 0 && x + w <= 320 && y + h <= 240);
            let (ratio, area) = (w as f64 / h as f64, (w * h) as f64 / (320.0 * 240.0));
            assert!((0.74..=1.34).contains(&ratio) || (x, y, w, h) == (0, 0, 320, 240), "{ratio}");
            assert!(area >= 0.07, "{area}");
        }
        let frame = RgbImage::from_fn(320, 240, |x, y| image::Rgb([(x % 256) as u8, (y % 256) as u8, 90]));
        let aug = Augmentations::byol(32);
        let a = aug.view(&frame, &mut ChaCha8Rng::seed_from_u64(7));
        assert_eq!(a.len(), 3 * 32 * 32);
        assert_eq!(a, aug.view(&frame, &mut ChaCha8Rng::seed_from_u64(7)));
        assert_ne!(a, aug.view(&frame, &mut ChaCha8Rng::seed_from_u64(8)));
    }
}
