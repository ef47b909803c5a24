//! From image files to normalised model input.

use std::path::Path;

use burn::tensor::{Device, Tensor, TensorData};
use image::RgbImage;
use image::imageops::FilterType;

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
pub fn normalised(img: &RgbImage, size: (usize, usize), mean: [f32; 3], std: [f32; 3]) -> Vec<f32> {
    let (h, w) = size;
    let mut data = vec![0.0f32; 3 * h * w];
    let resized;
    let img = if img.dimensions() == (w as u32, h as u32) {
        img
    } else {
        resized = image::imageops::resize(img, w as u32, h as u32, FilterType::Triangle);
        &resized
    };
    for (x, y, px) in img.enumerate_pixels() {
        for c in 0..3 {
            let v = px.0[c] as f32 / 255.0;
            data[(c * h + y as usize) * w + x as usize] = (v - mean[c]) / std[c];
        }
    }
    data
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
