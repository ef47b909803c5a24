//! PNG bar plots with error bars (mean +- std over agents), drawn directly: bars, whiskers,
//! axis ticks, and labels in a built-in 5x7 pixel font.

use image::{Rgb, RgbImage};

const WHITE: Rgb<u8> = Rgb([255, 255, 255]);
const BLACK: Rgb<u8> = Rgb([0, 0, 0]);
const GREY: Rgb<u8> = Rgb([200, 200, 200]);

/// 5x7 glyphs, one byte a row (low 5 bits, leftmost pixel the highest bit).
fn glyph(c: char) -> [u8; 7] {
    match c.to_ascii_uppercase() {
        'A' => [14, 17, 17, 31, 17, 17, 17],
        'B' => [30, 17, 17, 30, 17, 17, 30],
        'C' => [14, 17, 16, 16, 16, 17, 14],
        'D' => [30, 17, 17, 17, 17, 17, 30],
        'E' => [31, 16, 16, 30, 16, 16, 31],
        'F' => [31, 16, 16, 30, 16, 16, 16],
        'G' => [14, 17, 16, 23, 17, 17, 15],
        'H' => [17, 17, 17, 31, 17, 17, 17],
        'I' => [14, 4, 4, 4, 4, 4, 14],
        'J' => [7, 2, 2, 2, 2, 18, 12],
        'K' => [17, 18, 20, 24, 20, 18, 17],
        'L' => [16, 16, 16, 16, 16, 16, 31],
        'M' => [17, 27, 21, 21, 17, 17, 17],
        'N' => [17, 17, 25, 21, 19, 17, 17],
        'O' => [14, 17, 17, 17, 17, 17, 14],
        'P' => [30, 17, 17, 30, 16, 16, 16],
        'Q' => [14, 17, 17, 17, 21, 18, 13],
        'R' => [30, 17, 17, 30, 20, 18, 17],
        'S' => [15, 16, 16, 14, 1, 1, 30],
        'T' => [31, 4, 4, 4, 4, 4, 4],
        'U' => [17, 17, 17, 17, 17, 17, 14],
        'V' => [17, 17, 17, 17, 17, 10, 4],
        'W' => [17, 17, 17, 21, 21, 21, 10],
        'X' => [17, 17, 10, 4, 10, 17, 17],
        'Y' => [17, 17, 10, 4, 4, 4, 4],
        'Z' => [31, 1, 2, 4, 8, 16, 31],
        '0' => [14, 17, 19, 21, 25, 17, 14],
        '1' => [4, 12, 4, 4, 4, 4, 14],
        '2' => [14, 17, 1, 2, 4, 8, 31],
        '3' => [31, 2, 4, 2, 1, 17, 14],
        '4' => [2, 6, 10, 18, 31, 2, 2],
        '5' => [31, 16, 30, 1, 1, 17, 14],
        '6' => [6, 8, 16, 30, 17, 17, 14],
        '7' => [31, 1, 2, 4, 8, 8, 8],
        '8' => [14, 17, 17, 14, 17, 17, 14],
        '9' => [14, 17, 17, 15, 1, 2, 12],
        '-' => [0, 0, 0, 31, 0, 0, 0],
        '+' => [0, 4, 4, 31, 4, 4, 0],
        '.' => [0, 0, 0, 0, 0, 12, 12],
        ',' => [0, 0, 0, 0, 12, 4, 8],
        ':' => [0, 12, 12, 0, 12, 12, 0],
        '%' => [24, 25, 2, 4, 8, 19, 3],
        '(' => [2, 4, 8, 8, 8, 4, 2],
        ')' => [8, 4, 2, 2, 2, 4, 8],
        '/' => [0, 1, 2, 4, 8, 16, 0],
        '_' => [0, 0, 0, 0, 0, 0, 31],
        '=' => [0, 0, 31, 0, 31, 0, 0],
        _ => [0; 7],
    }
}

/// Text at (x, y) (top-left), each font pixel `scale` pixels wide.
fn text(img: &mut RgbImage, x: i64, y: i64, s: &str, scale: i64, colour: Rgb<u8>) {
    for (i, c) in s.chars().enumerate() {
        for (row, bits) in glyph(c).iter().enumerate() {
            for col in 0..5 {
                if bits & (1 << (4 - col)) != 0 {
                    fill(img, x + (i as i64 * 6 + col) * scale, y + row as i64 * scale, scale, scale, colour);
                }
            }
        }
    }
}

fn text_width(s: &str, scale: i64) -> i64 {
    s.chars().count() as i64 * 6 * scale
}

fn fill(img: &mut RgbImage, x: i64, y: i64, w: i64, h: i64, colour: Rgb<u8>) {
    for yy in y.max(0)..(y + h).min(img.height() as i64) {
        for xx in x.max(0)..(x + w).min(img.width() as i64) {
            img.put_pixel(xx as u32, yy as u32, colour);
        }
    }
}

/// One bar per label with a whisker of +- std; the y axis runs from 0 to `y_max`.
pub fn bar_plot(title: &str, labels: &[String], means: &[f64], stds: &[f64], y_max: f64, colours: &[[u8; 3]]) -> RgbImage {
    let (bar_w, gap, left, top, plot_h) = (60i64, 40i64, 70i64, 50i64, 300i64);
    let n = labels.len() as i64;
    let width = (left + n * (bar_w + gap) + gap).max(left + text_width(title, 2) + 20);
    let longest = labels.iter().map(|l| text_width(l, 1)).max().unwrap_or(0);
    let height = top + plot_h + 30 + longest.min(400) / 2 + 40;
    let mut img = RgbImage::from_pixel(width as u32, height as u32, WHITE);
    text(&mut img, left, 15, title, 2, BLACK);
    let y_of = |v: f64| top + plot_h - ((v / y_max).clamp(0.0, 1.0) * plot_h as f64).round() as i64;
    for k in 0..=4 {
        let v = y_max * k as f64 / 4.0;
        let y = y_of(v);
        fill(&mut img, left, y, n * (bar_w + gap) + gap, 1, GREY);
        let label = format!("{v:.0}");
        text(&mut img, left - 8 - text_width(&label, 1), y - 3, &label, 1, BLACK);
    }
    fill(&mut img, left, top, 1, plot_h + 1, BLACK);
    for (i, label) in labels.iter().enumerate() {
        let x = left + gap + i as i64 * (bar_w + gap);
        let colour = Rgb(colours[i % colours.len()]);
        let y = y_of(means[i]);
        fill(&mut img, x, y, bar_w, top + plot_h - y, colour);
        // Whisker: mean +- std.
        let (lo, hi) = (y_of(means[i] - stds[i]), y_of(means[i] + stds[i]));
        fill(&mut img, x + bar_w / 2, hi, 2, lo - hi + 1, BLACK);
        fill(&mut img, x + bar_w / 2 - 8, hi, 18, 2, BLACK);
        fill(&mut img, x + bar_w / 2 - 8, lo, 18, 2, BLACK);
        let value = format!("{:.1}", means[i]);
        text(&mut img, x + (bar_w - text_width(&value, 1)) / 2, hi - 12, &value, 1, BLACK);
        // Labels wrap into lines of at most 16 characters under the bar.
        let chars: Vec<char> = label.chars().collect();
        for (line, piece) in chars.chunks(16).enumerate() {
            let s: String = piece.iter().collect();
            text(&mut img, x + (bar_w - text_width(&s, 1)) / 2, top + plot_h + 10 + line as i64 * 10, &s, 1, BLACK);
        }
    }
    img
}

/// A loss curve: `values[i]` at x = i + 1, on a log10 y axis when every value is positive
/// (training losses span decades), linear otherwise.
pub fn line_plot(title: &str, values: &[f64], x_label: &str) -> RgbImage {
    let (left, top, plot_w, plot_h) = (80i64, 50i64, 480i64, 260i64);
    let mut img = RgbImage::from_pixel((left + plot_w + 30) as u32, (top + plot_h + 50) as u32, WHITE);
    text(&mut img, left, 15, title, 2, BLACK);
    let finite: Vec<f64> = values.iter().copied().filter(|v| v.is_finite()).collect();
    if finite.is_empty() {
        return img;
    }
    let log = finite.iter().all(|&v| v > 0.0);
    let f = |v: f64| if log { v.log10() } else { v };
    let (lo, hi) = finite.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| (a.min(f(v)), b.max(f(v))));
    let (lo, hi) = if hi - lo < 1e-12 { (lo - 0.5, hi + 0.5) } else { (lo, hi) };
    let y_of = |v: f64| top + plot_h - ((f(v) - lo) / (hi - lo) * plot_h as f64).round() as i64;
    let n = values.len().max(2) as f64;
    let x_of = |i: usize| left + (i as f64 / (n - 1.0) * plot_w as f64).round() as i64;
    for k in 0..=4 {
        let t = lo + (hi - lo) * k as f64 / 4.0;
        let y = top + plot_h - (plot_h as f64 * k as f64 / 4.0).round() as i64;
        fill(&mut img, left, y, plot_w, 1, GREY);
        let label = if log { format!("{:.1e}", 10f64.powf(t)) } else { format!("{t:.3}") };
        text(&mut img, left - 6 - text_width(&label, 1), y - 3, &label, 1, BLACK);
    }
    fill(&mut img, left, top, 1, plot_h + 1, BLACK);
    fill(&mut img, left, top + plot_h, plot_w, 1, BLACK);
    let label = format!("{x_label} 1-{}", values.len());
    text(&mut img, left + (plot_w - text_width(&label, 1)) / 2, top + plot_h + 15, &label, 1, BLACK);
    let colour = Rgb(LINE);
    let points: Vec<(i64, i64)> = values.iter().enumerate().filter(|(_, v)| v.is_finite()).map(|(i, &v)| (x_of(i), y_of(v))).collect();
    for w in points.windows(2) {
        let ((x0, y0), (x1, y1)) = (w[0], w[1]);
        let steps = (x1 - x0).abs().max((y1 - y0).abs()).max(1);
        for s in 0..=steps {
            let x = x0 + (x1 - x0) * s / steps;
            let y = y0 + (y1 - y0) * s / steps;
            fill(&mut img, x - 1, y - 1, 3, 3, colour);
        }
    }
    if let [(x, y)] = points[..] {
        fill(&mut img, x - 2, y - 2, 5, 5, colour);
    }
    img
}

/// The colour of curves.
pub const LINE: [u8; 3] = [0, 90, 200];

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bars_have_the_heights_of_their_values() {
        let img = bar_plot("T", &["A".into(), "B".into()], &[50.0, 100.0], &[0.0, 0.0], 100.0, &[[255, 0, 0], [0, 0, 255]]);
        // Column through the middle of each bar: count its coloured pixels.
        let count = |x: u32, c: [u8; 3]| (0..img.height()).filter(|&y| img.get_pixel(x, y).0 == c).count();
        let (first, second) = (70 + 40 + 10, 70 + 40 + 100 + 10);
        assert_eq!(count(first, [255, 0, 0]), 150);
        assert_eq!(count(second, [0, 0, 255]), 300);
    }

    #[test]
    fn a_falling_loss_curve_runs_from_the_top_left_to_the_bottom_right() {
        let img = line_plot("LOSS", &[1.0, 0.1, 0.01], "EPOCH");
        let rows_at = |x: u32| (0..img.height()).filter(|&y| img.get_pixel(x, y).0 == LINE).collect::<Vec<_>>();
        // First point at the top of the plot (y = 50), last at the bottom (y = 310); log axis:
        // the middle point is half-way.
        assert!(rows_at(80).contains(&50), "{:?}", rows_at(80));
        assert!(rows_at(80 + 480).contains(&310), "{:?}", rows_at(560));
        assert!(rows_at(80 + 240).contains(&180), "{:?}", rows_at(320));
        // Nothing to draw is not an error.
        let empty = line_plot("LOSS", &[f64::NAN], "EPOCH");
        assert!(empty.pixels().all(|p| p.0 != LINE));
    }
}
