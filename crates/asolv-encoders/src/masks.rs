//! Slot masks at pixel resolution and made visible: each pixel goes to one slot, by its
//! (bilinearly upsampled) masks alone or by their posterior given the pixel's chromaticity, and
//! is coloured by that slot over the frame, with slot borders drawn dark. Where the decoder has
//! a background layer, the weight the slots leave (1 less their sum) is the background's:
//! pixels where it is at least half (the slots together cover less than half of the layer
//! behind them) are background, left untinted.

use image::{Rgb, RgbImage};

use crate::slots::PixelReadout;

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

/// Slot index per pixel of `frame` from masks over a (rows, cols) token grid, or K where what
/// the slots leave (1 less their sum: the decoder's background layer) is at least half.
/// masks: K * rows * cols floats, slot-major. Without a background layer the masks sum to 1
/// and no pixel gets K. The masks are upsampled bilinearly to the frame; `readout` says how a
/// pixel's slot is read from them ([`PixelReadout`]).
/// `moving` is [`PixelReadout::MovingColour`]'s moving mask at the frame's size (row-major, in
/// [0, 1]); without it every pixel counts as moving, which is the chromaticity readout.
pub fn assign_pixels(masks: &[f32], k: usize, grid: (usize, usize), frame: &RgbImage, readout: PixelReadout, moving: Option<&[f32]>) -> Vec<u8> {
    let priors = upsample(masks, k, grid, frame.width(), frame.height());
    match readout {
        PixelReadout::Upsampled => priors.chunks(k).map(|p| slot_or_background(p, argmax(p.iter().copied()))).collect(),
        PixelReadout::Chromaticity => {
            let values: Vec<[f32; 3]> = frame.pixels().map(|px| chromaticity(px.0)).collect();
            posterior_labels(&priors, &values, k)
        }
        PixelReadout::MovingColour => {
            let moving_at = |i: usize| MOVING_WEIGHT * moving.map_or(1.0, |m| m[i]);
            let values: Vec<[f32; 4]> = frame.pixels().enumerate().map(|(i, px)| { let c = chromaticity(px.0); [c[0], c[1], c[2], moving_at(i)] }).collect();
            posterior_labels(&priors, &values, k)
        }
    }
}

/// Slot `best` for a pixel whose K slot priors are `p`, or K (no slot) where they leave at
/// least half of it uncovered.
fn slot_or_background(p: &[f32], best: usize) -> u8 {
    if 1.0 - p.iter().sum::<f32>() >= 0.5 { p.len() as u8 } else { best as u8 }
}

/// The moving mask's weight beside the 3 chromaticity channels in
/// [`PixelReadout::MovingColour`]. Chosen on the validation frames (seeds 3,500,000..) from
/// 0.15 to 2 (docs/experiments.md): larger weights pull the container's and the cup's pixels
/// into the robot's slot, smaller ones leave the robot's edges to the table's.
const MOVING_WEIGHT: f32 = 0.25;

/// Each pixel's slot of largest posterior in the mixture of `values` whose prior is `priors`
/// (pixel-major, K per pixel), as [`slot_or_background`] labels it.
fn posterior_labels<const N: usize>(priors: &[f32], values: &[[f32; N]], k: usize) -> Vec<u8> {
    let (centroids, variance) = mixture(priors, values, k);
    priors
        .chunks(k)
        .zip(values)
        .map(|(p, c)| slot_or_background(p, argmax((0..k).map(|s| p[s].max(1e-6).ln() - squared_distance(c, &centroids[s]) / (2.0 * variance)))))
        .collect()
}

/// The masks sampled at every pixel centre: (height * width) * K, pixel-major.
fn upsample(masks: &[f32], k: usize, grid: (usize, usize), width: u32, height: u32) -> Vec<f32> {
    let (rows, cols) = grid;
    // Bilinear with align_corners=False, edges clamped (as F.interpolate).
    let taps = |x: u32, size: u32, cells: usize| {
        let f = ((x as f32 + 0.5) * cells as f32 / size as f32 - 0.5).clamp(0.0, (cells - 1) as f32);
        let i = f as usize;
        (i, (i + 1).min(cells - 1), f - i as f32)
    };
    let mut out = Vec::with_capacity((width * height) as usize * k);
    for y in 0..height {
        let (y0, y1, ty) = taps(y, height, rows);
        for x in 0..width {
            let (x0, x1, tx) = taps(x, width, cols);
            for slot in 0..k {
                let at = |r: usize, c: usize| masks[(slot * rows + r) * cols + c];
                out.push((1.0 - ty) * ((1.0 - tx) * at(y0, x0) + tx * at(y0, x1)) + ty * ((1.0 - tx) * at(y1, x0) + tx * at(y1, x1)));
            }
        }
    }
    out
}

fn argmax(values: impl Iterator<Item = f32>) -> usize {
    values.enumerate().fold((0, f32::NEG_INFINITY), |(best, top), (i, v)| if v > top { (i, v) } else { (best, top) }).0
}

/// Added to the channels' sum (in [0, 3]) before dividing by it: keeps black pixels, which have
/// no colour to speak of, from dividing by zero. The clustering loss uses the same.
pub(crate) const CHROMATICITY_FLOOR: f32 = 1e-2;

/// A pixel's colour over its brightness, grey = (1, 1, 1), as the clustering loss computes it.
pub(crate) fn chromaticity(rgb: [u8; 3]) -> [f32; 3] {
    chromaticity_of(rgb.map(|v| v as f32 / 255.0))
}

/// Chromaticity of a colour in [0, 1].
fn chromaticity_of(c: [f32; 3]) -> [f32; 3] {
    let sum = c.iter().sum::<f32>() + CHROMATICITY_FLOOR;
    c.map(|v| 3.0 * v / sum)
}

fn squared_distance<const N: usize>(a: &[f32; N], b: &[f32; N]) -> f32 {
    (0..N).map(|j| (a[j] - b[j]).powi(2)).sum()
}

/// The M-step of a mixture of isotropic Gaussians with shared variance under per-pixel
/// weights `priors` (pixel-major, K per pixel): each slot's centroid is its weighted mean
/// chromaticity, the variance the weighted mean squared distance per channel.
fn mixture<const N: usize>(priors: &[f32], chroma: &[[f32; N]], k: usize) -> (Vec<[f32; N]>, f32) {
    let mut mass = vec![0.0f64; k];
    let mut sums = vec![[0.0f64; N]; k];
    for (p, c) in priors.chunks(k).zip(chroma) {
        for s in 0..k {
            mass[s] += p[s] as f64;
            (0..N).for_each(|j| sums[s][j] += (p[s] * c[j]) as f64);
        }
    }
    let centroids: Vec<[f32; N]> = (0..k).map(|s| sums[s].map(|v| (v / mass[s].max(1e-9)) as f32)).collect();
    let spread: f64 = priors.chunks(k).zip(chroma).map(|(p, c)| (0..k).map(|s| (p[s] * squared_distance(c, &centroids[s])) as f64).sum::<f64>()).sum();
    let variance = spread / (N as f64 * mass.iter().sum::<f64>()).max(1e-9);
    (centroids, (variance as f32).max(1e-6))
}

/// A non-learned reference segmentation: k-means (Lloyd's, k-means++ starts, the best of three
/// runs by inertia, seeded) of the chromaticity of the frame's mean colour over the blocks of a
/// `grid` = (rows, cols) (the frame itself when it has that size), each pixel labelled by its
/// block's cluster. What colour alone separates, for comparison with learned slots. At most
/// 255 clusters (labels are bytes), and no more than there are blocks.
pub fn kmeans_labels(frame: &RgbImage, k: usize, grid: (usize, usize), seed: u64) -> Vec<u8> {
    let (w, h) = (frame.width() as usize, frame.height() as usize);
    let (rows, cols) = (grid.0.clamp(1, h), grid.1.clamp(1, w));
    // Block edges as the probe's area average: [i * H / rows, (i + 1) * H / rows).
    let (ys, xs): (Vec<usize>, Vec<usize>) = ((0..=rows).map(|i| i * h / rows).collect(), (0..=cols).map(|j| j * w / cols).collect());
    let blocks: Vec<[f32; 3]> = (0..rows * cols)
        .map(|b| {
            let (r, c) = (b / cols, b % cols);
            let mut sum = [0.0f64; 3];
            for y in ys[r]..ys[r + 1] {
                for x in xs[c]..xs[c + 1] {
                    (0..3).for_each(|j| sum[j] += frame.get_pixel(x as u32, y as u32).0[j] as f64);
                }
            }
            let n = ((ys[r + 1] - ys[r]) * (xs[c + 1] - xs[c])).max(1) as f64;
            chromaticity_of(sum.map(|v| (v / n / 255.0) as f32))
        })
        .collect();
    let points: Vec<Vec<f32>> = blocks.iter().map(|b| b.to_vec()).collect();
    block_labels_per_pixel(&kmeans(&points, k.min(255), seed), (rows, cols), (h, w))
}

/// Each pixel of an (H, W) frame labelled by the block of a (rows, cols) grid it falls in.
pub fn block_labels_per_pixel(labels: &[usize], (rows, cols): (usize, usize), (h, w): (usize, usize)) -> Vec<u8> {
    (0..h * w).map(|i| labels[(i / w * rows / h) * cols + (i % w) * cols / w] as u8).collect()
}

/// k-means of points of any dimension (Lloyd's, k-means++ starts, the best of three runs by
/// inertia, seeded): each point's cluster, at most `k` and no more than there are points.
pub fn kmeans(points: &[Vec<f32>], k: usize, seed: u64) -> Vec<usize> {
    use rand::{Rng, SeedableRng};
    if points.is_empty() {
        return Vec::new();
    }
    let k = k.clamp(1, points.len());
    let distance = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum::<f32>();
    let nearest = |p: &[f32], centres: &[Vec<f32>]| (0..centres.len()).map(|c| (c, distance(p, &centres[c]))).fold((0, f32::INFINITY), |a, b| if b.1 < a.1 { b } else { a });
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut best: Option<(f64, Vec<usize>)> = None;
    for _ in 0..3 {
        // k-means++: each next start drawn with probability proportional to its squared
        // distance from the starts so far.
        let mut centres = vec![points[rng.random_range(0..points.len())].clone()];
        while centres.len() < k {
            let d: Vec<f64> = points.iter().map(|p| nearest(p, &centres).1 as f64).collect();
            let total: f64 = d.iter().sum();
            let mut t = rng.random::<f64>() * total;
            let pick = d.iter().position(|&x| {
                t -= x;
                t <= 0.0
            });
            centres.push(points[pick.unwrap_or(points.len() - 1)].clone());
        }
        let mut labels = vec![usize::MAX; points.len()];
        for _ in 0..100 {
            let next: Vec<usize> = points.iter().map(|p| nearest(p, &centres).0).collect();
            if next == labels {
                break;
            }
            labels = next;
            for (c, centre) in centres.iter_mut().enumerate() {
                let members: Vec<&Vec<f32>> = points.iter().zip(&labels).filter(|(_, l)| **l == c).map(|(p, _)| p).collect();
                if !members.is_empty() {
                    *centre = (0..centre.len()).map(|j| members.iter().map(|p| p[j]).sum::<f32>() / members.len() as f32).collect();
                }
            }
        }
        let inertia: f64 = points.iter().zip(&labels).map(|(p, &l)| distance(p, &centres[l]) as f64).sum();
        if best.as_ref().is_none_or(|(b, _)| inertia < *b) {
            best = Some((inertia, labels));
        }
    }
    best.expect("three runs").1
}

/// The frame with each slot's region tinted in its palette colour (alpha 0.5): `labels` from
/// [`assign_pixels`], K for background (untinted).
pub fn overlay(frame: &RgbImage, labels: &[u8], k: usize) -> RgbImage {
    let (w, h) = frame.dimensions();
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
    fn kmeans_finds_colour_regions_whatever_their_brightness() {
        // Left half red (a bright and a dark band), right half grey: K = 2 splits by colour, not
        // brightness; on 2 x 2 blocks each pixel takes its block's cluster.
        let frame = RgbImage::from_fn(8, 4, |x, y| match (x < 4, y < 2) {
            (true, true) => Rgb([240, 20, 20]),
            (true, false) => Rgb([120, 10, 10]),
            (false, true) => Rgb([200, 200, 200]),
            (false, false) => Rgb([60, 60, 60]),
        });
        for grid in [(4, 8), (2, 2)] {
            let labels = kmeans_labels(&frame, 2, grid, 0);
            let left = labels[0];
            for (i, &l) in labels.iter().enumerate() {
                assert_eq!(l == left, i % 8 < 4, "grid {grid:?} pixel {i}: {labels:?}");
            }
            assert_eq!(kmeans_labels(&frame, 2, grid, 0), labels, "the same seed gives the same labels");
        }
        // More clusters than blocks: one per block at most.
        assert!(kmeans_labels(&frame, 9, (1, 2), 0).iter().all(|&l| l < 2));
    }

    #[test]
    fn pixels_follow_the_strongest_mask() {
        // Two slots on a 1x2 grid: slot 0 owns the left token, slot 1 the right.
        let masks = [0.9, 0.1, 0.1, 0.9];
        let frame = RgbImage::from_pixel(4, 1, Rgb([0, 0, 0]));
        let labels = assign_pixels(&masks, 2, (1, 2), &frame, PixelReadout::Upsampled, None);
        assert_eq!(labels, vec![0, 0, 1, 1]);
        let o = overlay(&frame, &labels, 2);
        assert_eq!(o.get_pixel(0, 0).0, [115, 12, 37]);
        assert_eq!(o.get_pixel(1, 0).0, [0, 0, 0]); // border between the two regions
        assert_eq!(o.get_pixel(3, 0).0, [30, 90, 37]);
    }

    #[test]
    fn what_the_slots_leave_is_the_background_where_it_is_half_or_more() {
        // Four tokens; the slots leave 0.7, 0.6, 0.3 and 0.4 of them to a background layer.
        let masks = [0.2, 0.1, 0.6, 0.1, 0.1, 0.3, 0.1, 0.5];
        let frame = RgbImage::from_pixel(4, 1, Rgb([10, 20, 30]));
        for readout in [PixelReadout::Upsampled, PixelReadout::Chromaticity] {
            assert_eq!(assign_pixels(&masks, 2, (1, 4), &frame, readout, None), vec![2, 2, 0, 1], "{readout:?}");
        }
        let o = overlay(&frame, &assign_pixels(&masks, 2, (1, 4), &frame, PixelReadout::Upsampled, None), 2);
        assert_eq!(o.get_pixel(0, 0).0, [10, 20, 30], "the background is not tinted");
    }

    #[test]
    fn the_chromaticity_posterior_moves_an_edge_inside_a_token_to_where_the_colour_changes() {
        // A 1x2 token grid over 8 pixels: red in pixels 0-2, grey in 3-7. The token masks say
        // slot 0 (red) on the left token, slot 1 (grey) on the right, so upsampling splits at
        // pixel 4 whatever the colours; the posterior follows the colours, shading and all.
        let masks = [0.8, 0.2, 0.2, 0.8];
        let mut frame = RgbImage::from_pixel(8, 1, Rgb([120, 120, 120]));
        for (x, c) in [(0, [200, 20, 20]), (1, [100, 10, 10]), (2, [220, 30, 25]), (6, [40, 40, 40])] {
            frame.put_pixel(x, 0, Rgb(c));
        }
        assert_eq!(assign_pixels(&masks, 2, (1, 2), &frame, PixelReadout::Upsampled, None), vec![0, 0, 0, 0, 1, 1, 1, 1]);
        assert_eq!(assign_pixels(&masks, 2, (1, 2), &frame, PixelReadout::Chromaticity, None), vec![0, 0, 0, 1, 1, 1, 1, 1]);
        // A dark grey pixel is grey: chromaticity (1, 1, 1), less what the floor takes.
        let dark = chromaticity([40, 40, 40]);
        assert!(dark[0] == dark[1] && dark[1] == dark[2] && (0.97..1.0).contains(&dark[0]), "{dark:?}");
    }

    #[test]
    fn the_moving_colour_posterior_splits_one_grey_where_the_motion_stops() {
        // Grey everywhere: a grey arm (pixels 0-2, moving) over a grey table (3-7, static).
        // Chromaticity cannot see the edge, so the token masks place it at pixel 4; the moving
        // mask puts it at pixel 3.
        let masks = [0.8, 0.2, 0.2, 0.8];
        let frame = RgbImage::from_pixel(8, 1, Rgb([120, 120, 120]));
        let moving = [1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        assert_eq!(assign_pixels(&masks, 2, (1, 2), &frame, PixelReadout::Chromaticity, None), vec![0, 0, 0, 0, 1, 1, 1, 1]);
        assert_eq!(assign_pixels(&masks, 2, (1, 2), &frame, PixelReadout::MovingColour, Some(&moving)), vec![0, 0, 0, 1, 1, 1, 1, 1]);
        // Without a moving mask every pixel counts as moving: the chromaticity readout.
        assert_eq!(assign_pixels(&masks, 2, (1, 2), &frame, PixelReadout::MovingColour, None), vec![0, 0, 0, 0, 1, 1, 1, 1]);
    }

    #[test]
    fn the_mixture_is_the_weighted_mean_and_spread_of_the_chromaticities() {
        // Two pixels, two slots: slot 0 weighs them 1 and 0, slot 1 0.5 and 0.5.
        let priors = [1.0, 0.5, 0.0, 0.5];
        let chroma = [[3.0, 0.0, 0.0], [1.0, 1.0, 1.0]];
        let (centroids, variance) = mixture(&priors, &chroma, 2);
        assert_eq!(centroids, vec![[3.0, 0.0, 0.0], [2.0, 0.5, 0.5]]);
        // Spreads: slot 0 0; slot 1 0.5 * 1.5 twice; over 3 channels and a mass of 2.
        assert!((variance - 1.5 / 6.0).abs() < 1e-6, "{variance}");
    }
}
