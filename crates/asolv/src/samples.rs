//! Synthetic sample frames for the demo: a table, a container, a cup and coloured spheres at
//! positions that vary per frame, drawn at the simulator camera's 320x240. They stand in for
//! real frames until the simulator renders them.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use image::{Rgb, RgbImage};

const W: u32 = 320;
const H: u32 = 240;

/// A small deterministic hash -> [0, 1), so frames depend only on their index.
fn unit(i: u32, salt: u32) -> f32 {
    let mut x = i.wrapping_mul(0x9E37_79B9) ^ salt.wrapping_mul(0x85EB_CA6B);
    x ^= x >> 15;
    x = x.wrapping_mul(0x2C1B_3C6D);
    x ^= x >> 12;
    (x % 10_000) as f32 / 10_000.0
}

fn fill(img: &mut RgbImage, x0: i32, y0: i32, x1: i32, y1: i32, c: [u8; 3]) {
    for y in y0.max(0)..y1.min(H as i32) {
        for x in x0.max(0)..x1.min(W as i32) {
            img.put_pixel(x as u32, y as u32, Rgb(c));
        }
    }
}

fn disc(img: &mut RgbImage, cx: f32, cy: f32, r: f32, c: [u8; 3]) {
    for y in (cy - r) as i32..=(cy + r) as i32 {
        for x in (cx - r) as i32..=(cx + r) as i32 {
            let (dx, dy) = (x as f32 - cx, y as f32 - cy);
            if dx * dx + dy * dy <= r * r && (0..W as i32).contains(&x) && (0..H as i32).contains(&y) {
                // Simple shading so spheres look round.
                let s = 1.0 - 0.4 * ((dx + dy) / (2.0 * r)).clamp(-1.0, 1.0).max(0.0);
                img.put_pixel(x as u32, y as u32, Rgb(c.map(|v| (v as f32 * s) as u8)));
            }
        }
    }
}

pub fn frame(i: u32) -> RgbImage {
    let mut img = RgbImage::from_fn(W, H, |_, y| {
        let g = 150 + (y * 60 / H) as u8;
        Rgb([g, g, g.saturating_add(8)])
    });
    fill(&mut img, 0, 120, W as i32, H as i32, [150, 110, 70]); // table
    let tx = 60 + (unit(i, 1) * 180.0) as i32; // container
    let ty = 140 + (unit(i, 2) * 50.0) as i32;
    fill(&mut img, tx, ty, tx + 64, ty + 40, [40, 70, 150]);
    fill(&mut img, tx + 6, ty + 6, tx + 58, ty + 34, [70, 110, 190]);
    let cx = 40 + (unit(i, 3) * 220.0) as i32; // cup held above the table
    let cy = 30 + (unit(i, 4) * 60.0) as i32;
    fill(&mut img, cx, cy, cx + 30, cy + 38, [235, 235, 225]);
    fill(&mut img, cx + 30, cy + 10, cx + 38, cy + 26, [210, 210, 200]);
    for b in 0..12 {
        let in_tank = unit(i * 31 + b, 5) < 0.5;
        let (bx, by) = if in_tank {
            (tx as f32 + 10.0 + unit(i * 31 + b, 6) * 44.0, ty as f32 + 10.0 + unit(i * 31 + b, 7) * 20.0)
        } else {
            (cx as f32 + 6.0 + unit(i * 31 + b, 6) * 18.0, cy as f32 + 6.0 + unit(i * 31 + b, 7) * 24.0)
        };
        disc(&mut img, bx, by, 4.0, [200, 30, 40]);
    }
    img
}

/// Writes `count` frames as `DIR/frame_NNN.png`.
pub fn write(dir: &Path, count: u32) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    (0..count)
        .map(|i| {
            let p = dir.join(format!("frame_{i:03}.png"));
            frame(i).save(&p).with_context(|| format!("writing {}", p.display()))?;
            Ok(p)
        })
        .collect()
}
