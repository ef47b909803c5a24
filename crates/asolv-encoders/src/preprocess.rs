//! From image files to normalised model input.

use std::path::Path;

use burn::tensor::{Device, Tensor, TensorData};
use image::RgbImage;

use crate::EncoderError;

/// ImageNet statistics (DINOv2, SOLV, the ResNet baselines).
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// Decodes a PNG or JPEG file; anything else, or a damaged file, is an error naming the file.
pub fn load_image(path: &Path) -> Result<RgbImage, EncoderError> {
    let bad = |reason: String| EncoderError::Image { path: path.to_path_buf(), reason };
    let reader = image::ImageReader::open(path)
        .map_err(|e| bad(e.to_string()))?
        .with_guessed_format()
        .map_err(|e| bad(e.to_string()))?;
    let img = reader.decode().map_err(|e| bad(format!("cannot decode: {e}")))?;
    if img.width() == 0 || img.height() == 0 {
        return Err(bad("image has no pixels".into()));
    }
    Ok(img.to_rgb8())
}

/// Resizes (bilinear, antialiased when shrinking, like PIL's), scales to [0, 1] and normalises:
/// (B, 3, H, W).
pub fn to_tensor(images: &[RgbImage], size: (usize, usize), mean: [f32; 3], std: [f32; 3], device: &Device) -> Tensor<4> {
    let (h, w) = size;
    let data: Vec<f32> = images.iter().flat_map(|img| normalised(img, size, mean, std)).collect();
    Tensor::from_data(TensorData::new(data, [images.len(), 3, h, w]), device)
}

/// One image resized to `size` (H, W) and normalised: 3 * H * W floats, channel-major.
///
/// The resize is torchvision's `Resize` on a float tensor with antialiasing (PIL's triangle
/// filter, its support widened by the shrink factor), computed in f32 from the 8-bit pixels
/// without rounding in between, as TOTO's `ToTensor()` then `Resize((224, 224))` does.
pub fn normalised(img: &RgbImage, size: (usize, usize), mean: [f32; 3], std: [f32; 3]) -> Vec<f32> {
    let (in_w, in_h) = (img.width() as usize, img.height() as usize);
    let mut data = Vec::with_capacity(3 * size.0 * size.1);
    for c in 0..3 {
        let plane: Vec<f32> = img.pixels().map(|p| p.0[c] as f32 / 255.0).collect();
        data.extend(resize_plane(&plane, (in_h, in_w), size).into_iter().map(|v| (v - mean[c]) / std[c]));
    }
    data
}

/// One channel (row-major, `in_size` = (H, W)) resized to `size` with [`normalised`]'s
/// antialiased triangle filter: for maps that are not colours, such as depth.
pub fn resize_plane(plane: &[f32], in_size: (usize, usize), size: (usize, usize)) -> Vec<f32> {
    let ((in_h, in_w), (h, w)) = (in_size, size);
    let columns = triangle_weights(in_w, w);
    let rows = triangle_weights(in_h, h);
    let mut wide = vec![0.0f32; in_h * w]; // resized along x only
    for y in 0..in_h {
        for (x, (first, weights)) in columns.iter().enumerate() {
            wide[y * w + x] = weights.iter().enumerate().map(|(k, wt)| wt * plane[y * in_w + first + k]).sum();
        }
    }
    let mut out = vec![0.0f32; h * w];
    for (y, (first, weights)) in rows.iter().enumerate() {
        for x in 0..w {
            out[y * w + x] = weights.iter().enumerate().map(|(k, wt)| wt * wide[(first + k) * w + x]).sum();
        }
    }
    out
}

/// For each of `n_out` output samples, the first input index and the normalised weights of
/// the inputs it averages (PIL's `precompute_coeffs` for the bilinear filter).
fn triangle_weights(n_in: usize, n_out: usize) -> Vec<(usize, Vec<f32>)> {
    let scale = n_in as f64 / n_out as f64;
    let stretch = scale.max(1.0);
    (0..n_out)
        .map(|i| {
            let center = (i as f64 + 0.5) * scale;
            let first = ((center - stretch + 0.5).floor().max(0.0)) as usize;
            let last = ((center + stretch + 0.5).floor() as usize).min(n_in);
            let weights: Vec<f64> = (first..last).map(|j| (1.0 - ((j as f64 + 0.5 - center) / stretch).abs()).max(0.0)).collect();
            let total: f64 = weights.iter().sum();
            (first, weights.iter().map(|wt| (wt / total) as f32).collect())
        })
        .collect()
}

/// Image files under `inputs`: files as given, folders' PNG/JPEG files in name order.
pub fn collect_image_paths(inputs: &[std::path::PathBuf]) -> Result<Vec<std::path::PathBuf>, EncoderError> {
    let mut out = Vec::new();
    for p in inputs {
        if p.is_dir() {
            let mut files: Vec<_> = std::fs::read_dir(p)
                .map_err(|e| EncoderError::Image { path: p.clone(), reason: e.to_string() })?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|f| {
                    f.extension()
                        .and_then(|x| x.to_str())
                        .is_some_and(|x| matches!(x.to_ascii_lowercase().as_str(), "png" | "jpg" | "jpeg"))
                })
                .collect();
            files.sort();
            out.extend(files);
        } else if p.exists() {
            out.push(p.clone());
        } else {
            return Err(EncoderError::Image { path: p.clone(), reason: "no such file or folder".into() });
        }
    }
    Ok(out)
}
