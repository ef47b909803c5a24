//! Slot masks made visible: each pixel coloured by the slot whose (bilinearly upsampled) mask
//! is largest there, blended over the frame, with slot borders drawn dark. Where the decoder
//! has a background layer, the weight the slots leave (1 less their sum) is the background's:
//! pixels where it is at least half (the slots together cover less than half of the layer
//! behind them) are background, left untinted.

use image::{Rgb, RgbImage};

/// Distinct colours for up to 8 slots (repeats after).
pub const PALETTE: [[u8; 3]; 8] = [
    [230, 25, 75],
    [60, 180, 75],
    [255, 225, 25],
    [0, 130, 200],
    [245, 130, 48],
    [145, 30, 180],
    [70, 240, 240],
    [240, 50, 230],
];

/// Slot index per pixel of a `width` x `height` image from masks over a (rows, cols) token grid,
/// or K where what the slots leave (1 less their sum: the decoder's background layer) is at
/// least half. masks: K * rows * cols floats, slot-major. Without a background layer the masks
/// sum to 1 and no pixel gets K.
pub fn assign_pixels(masks: &[f32], k: usize, grid: (usize, usize), width: u32, height: u32) -> Vec<u8> {
    let (rows, cols) = grid;
    let sample = |slot: usize, y: f32, x: f32| {
        // Bilinear with align_corners=False, edges clamped (as F.interpolate).
        let fy = ((y + 0.5) * rows as f32 / height as f32 - 0.5).clamp(0.0, (rows - 1) as f32);
        let fx = ((x + 0.5) * cols as f32 / width as f32 - 0.5).clamp(0.0, (cols - 1) as f32);
        let (y0, x0) = (fy as usize, fx as usize);
        let (y1, x1) = ((y0 + 1).min(rows - 1), (x0 + 1).min(cols - 1));
        let (ty, tx) = (fy - y0 as f32, fx - x0 as f32);
        let at = |r: usize, c: usize| masks[(slot * rows + r) * cols + c];
        (1.0 - ty) * ((1.0 - tx) * at(y0, x0) + tx * at(y0, x1)) + ty * ((1.0 - tx) * at(y1, x0) + tx * at(y1, x1))
    };
    let mut out = Vec::with_capacity((width * height) as usize);
    for y in 0..height {
        for x in 0..width {
            // The strongest slot and the slots' total in one pass, no per-pixel buffer.
            let (best, _, total) = (0..k).fold((0, f32::NEG_INFINITY, 0.0f32), |(best, top, total), s| {
                let w = sample(s, y as f32, x as f32);
                if w > top { (s, w, total + w) } else { (best, top, total + w) }
            });
            out.push(if 1.0 - total >= 0.5 { k as u8 } else { best as u8 });
        }
    }
    out
}

/// The frame with each slot's region tinted in its palette colour (alpha 0.5).
pub fn overlay(frame: &RgbImage, masks: &[f32], k: usize, grid: (usize, usize)) -> RgbImage {
    let (w, h) = frame.dimensions();
    let labels = assign_pixels(masks, k, grid, w, h);
    let mut out = frame.clone();
    for (x, y, px) in out.enumerate_pixels_mut() {
        let i = (y * w + x) as usize;
        let l = labels[i];
        let border = (x + 1 < w && labels[i + 1] != l) || (y + 1 < h && labels[i + w as usize] != l);
        let c = PALETTE[l as usize % PALETTE.len()];
        *px = if border {
            Rgb([0, 0, 0])
        } else if l as usize == k {
            *px
        } else {
            Rgb(std::array::from_fn(|j| ((px.0[j] as u16 + c[j] as u16) / 2) as u8))
        };
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pixels_follow_the_strongest_mask() {
        // Two slots on a 1x2 grid: slot 0 owns the left token, slot 1 the right.
        let masks = [0.9, 0.1, 0.1, 0.9];
        let labels = assign_pixels(&masks, 2, (1, 2), 4, 1);
        assert_eq!(labels, vec![0, 0, 1, 1]);
        let frame = RgbImage::from_pixel(4, 1, Rgb([0, 0, 0]));
        let o = overlay(&frame, &masks, 2, (1, 2));
        assert_eq!(o.get_pixel(0, 0).0, [115, 12, 37]);
        assert_eq!(o.get_pixel(1, 0).0, [0, 0, 0]); // border between the two regions
        assert_eq!(o.get_pixel(3, 0).0, [30, 90, 37]);
    }

    #[test]
    fn what_the_slots_leave_is_the_background_where_it_is_half_or_more() {
        // Four tokens; the slots leave 0.7, 0.6, 0.3 and 0.4 of them to a background layer.
        let masks = [0.2, 0.1, 0.6, 0.1, 0.1, 0.3, 0.1, 0.5];
        assert_eq!(assign_pixels(&masks, 2, (1, 4), 4, 1), vec![2, 2, 0, 1]);
        let frame = RgbImage::from_pixel(4, 1, Rgb([10, 20, 30]));
        let o = overlay(&frame, &masks, 2, (1, 4));
        assert_eq!(o.get_pixel(0, 0).0, [10, 20, 30], "the background is not tinted");
    }
}
