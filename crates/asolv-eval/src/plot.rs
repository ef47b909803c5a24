//! Plots for reports: bar plots with error bars (mean +- std over agents) and loss curves.
//!
//! A plot is laid out once as a [`Figure`], a few shapes (rectangles, polylines, text) in pixel
//! coordinates, and then drawn twice: to PNG, with anti-aliased text in DejaVu Sans (embedded
//! in the binary, so nothing depends on the machine's fonts), and to SVG, with the same
//! geometry and the text left as text. Layout measures every label with the font's own advances,
//! so the figure is sized to its content and labels wrap between words, never inside one.

use std::fmt::Write as _;
use std::path::Path;

use ab_glyph::{Font, FontRef, PxScale, ScaleFont, point};
use image::{Rgb, RgbImage};

const BLACK: [u8; 3] = [0, 0, 0];
const GRID: [u8; 3] = [215, 215, 215];
const AXIS_TEXT: [u8; 3] = [60, 60, 60];

/// The colour of curves: the first, then the second of [`curves_plot`].
pub const LINE: [u8; 3] = [0, 90, 200];
pub const LINE_2: [u8; 3] = [220, 110, 0];

const TITLE_SIZE: f32 = 17.0;
const LABEL_SIZE: f32 = 13.0;
const TICK_SIZE: f32 = 12.0;
const MARGIN: f32 = 16.0;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Anchor {
    Start,
    Middle,
    End,
}

#[derive(Debug, Clone, PartialEq)]
pub enum Shape {
    Rect { x: f32, y: f32, w: f32, h: f32, colour: [u8; 3] },
    Polyline { points: Vec<(f32, f32)>, width: f32, colour: [u8; 3] },
    /// `y` is the baseline.
    Text { x: f32, y: f32, size: f32, bold: bool, anchor: Anchor, text: String, colour: [u8; 3] },
}

/// A laid-out plot, drawn by [`Figure::to_png`] and [`Figure::to_svg`].
#[derive(Debug, Clone, PartialEq)]
pub struct Figure {
    pub width: u32,
    pub height: u32,
    pub shapes: Vec<Shape>,
}

fn font(bold: bool) -> FontRef<'static> {
    let bytes = if bold { dejavu::sans::bold() } else { dejavu::sans::regular() };
    FontRef::try_from_slice(bytes).expect("the embedded DejaVu Sans parses")
}

/// Width of `text` set in `size`-pixel DejaVu Sans, kerning included.
pub fn text_width(text: &str, size: f32, bold: bool) -> f32 {
    let font = font(bold);
    let scaled = font.as_scaled(PxScale::from(size));
    let mut width = 0.0;
    let mut previous = None;
    for c in text.chars() {
        let id = scaled.glyph_id(c);
        if let Some(p) = previous {
            width += scaled.kern(p, id);
        }
        width += scaled.h_advance(id);
        previous = Some(id);
    }
    width
}

/// Greedy word wrap into lines no wider than `max_width`; a word wider than that stays whole
/// on its own line (callers size the space from the widest word, so that does not happen).
pub fn wrap(text: &str, size: f32, max_width: f32) -> Vec<String> {
    let mut lines: Vec<String> = Vec::new();
    for word in text.split_whitespace() {
        match lines.last_mut() {
            Some(line) if text_width(&format!("{line} {word}"), size, false) <= max_width => {
                line.push(' ');
                line.push_str(word);
            }
            _ => lines.push(word.to_string()),
        }
    }
    lines
}

impl Figure {
    fn new(width: f32, height: f32) -> Self {
        Figure { width: width.ceil() as u32, height: height.ceil() as u32, shapes: Vec::new() }
    }

    fn rect(&mut self, x: f32, y: f32, w: f32, h: f32, colour: [u8; 3]) {
        self.shapes.push(Shape::Rect { x, y, w, h, colour });
    }

    fn text(&mut self, x: f32, y: f32, size: f32, anchor: Anchor, text: impl Into<String>, colour: [u8; 3]) {
        self.shapes.push(Shape::Text { x, y, size, bold: false, anchor, text: text.into(), colour });
    }

    fn title(&mut self, x: f32, y: f32, text: &str) {
        self.shapes.push(Shape::Text { x, y, size: TITLE_SIZE, bold: true, anchor: Anchor::Start, text: text.into(), colour: BLACK });
    }

    /// The figure as an image: white background, shapes in order.
    pub fn to_png(&self) -> RgbImage {
        let mut img = RgbImage::from_pixel(self.width, self.height, Rgb([255, 255, 255]));
        for shape in &self.shapes {
            match shape {
                Shape::Rect { x, y, w, h, colour } => fill(&mut img, *x, *y, *w, *h, *colour),
                Shape::Polyline { points, width, colour } => polyline(&mut img, points, *width, *colour),
                Shape::Text { x, y, size, bold, anchor, text, colour } => draw_text(&mut img, *x, *y, *size, *bold, *anchor, text, *colour),
            }
        }
        img
    }

    /// The same figure as an SVG document.
    pub fn to_svg(&self) -> String {
        let (w, h) = (self.width, self.height);
        let mut s = format!(
            "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" viewBox=\"0 0 {w} {h}\">\n<rect width=\"{w}\" height=\"{h}\" fill=\"#ffffff\"/>\n"
        );
        for shape in &self.shapes {
            match shape {
                Shape::Rect { x, y, w, h, colour } => {
                    let _ = writeln!(s, "<rect x=\"{x:.1}\" y=\"{y:.1}\" width=\"{w:.1}\" height=\"{h:.1}\" fill=\"{}\"/>", hex(*colour));
                }
                Shape::Polyline { points, width, colour } => {
                    let pts: Vec<String> = points.iter().map(|(x, y)| format!("{x:.1},{y:.1}")).collect();
                    let _ = writeln!(
                        s,
                        "<polyline points=\"{}\" fill=\"none\" stroke=\"{}\" stroke-width=\"{width}\" stroke-linejoin=\"round\"/>",
                        pts.join(" "),
                        hex(*colour)
                    );
                }
                Shape::Text { x, y, size, bold, anchor, text, colour } => {
                    let anchor = match anchor {
                        Anchor::Start => "start",
                        Anchor::Middle => "middle",
                        Anchor::End => "end",
                    };
                    let weight = if *bold { " font-weight=\"bold\"" } else { "" };
                    let _ = writeln!(
                        s,
                        "<text x=\"{x:.1}\" y=\"{y:.1}\" font-family=\"DejaVu Sans, Verdana, sans-serif\" font-size=\"{size}\"{weight} text-anchor=\"{anchor}\" fill=\"{}\">{}</text>",
                        hex(*colour),
                        escape(text)
                    );
                }
            }
        }
        s.push_str("</svg>\n");
        s
    }

    /// Writes `path` (PNG) and the SVG beside it (same name, `.svg`).
    pub fn save(&self, path: impl AsRef<Path>) -> std::io::Result<()> {
        let path = path.as_ref();
        self.to_png().save(path).map_err(std::io::Error::other)?;
        std::fs::write(path.with_extension("svg"), self.to_svg())
    }
}

fn hex([r, g, b]: [u8; 3]) -> String {
    format!("#{r:02x}{g:02x}{b:02x}")
}

fn escape(text: &str) -> String {
    text.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;")
}

fn fill(img: &mut RgbImage, x: f32, y: f32, w: f32, h: f32, colour: [u8; 3]) {
    let (x0, y0) = (x.round().max(0.0) as u32, y.round().max(0.0) as u32);
    let (x1, y1) = (((x + w).round().max(0.0) as u32).min(img.width()), ((y + h).round().max(0.0) as u32).min(img.height()));
    for yy in y0..y1 {
        for xx in x0..x1 {
            img.put_pixel(xx, yy, Rgb(colour));
        }
    }
}

fn polyline(img: &mut RgbImage, points: &[(f32, f32)], width: f32, colour: [u8; 3]) {
    let half = width / 2.0;
    let dot = |img: &mut RgbImage, x: f32, y: f32| fill(img, x - half, y - half, width, width, colour);
    if let [(x, y)] = points {
        dot(img, *x, *y);
    }
    for w in points.windows(2) {
        let ((x0, y0), (x1, y1)) = (w[0], w[1]);
        let steps = (x1 - x0).abs().max((y1 - y0).abs()).ceil().max(1.0) as usize;
        for s in 0..=steps {
            let t = s as f32 / steps as f32;
            dot(img, x0 + (x1 - x0) * t, y0 + (y1 - y0) * t);
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn draw_text(img: &mut RgbImage, x: f32, baseline: f32, size: f32, bold: bool, anchor: Anchor, text: &str, colour: [u8; 3]) {
    let font = font(bold);
    let scaled = font.as_scaled(PxScale::from(size));
    let width = text_width(text, size, bold);
    let mut pen = match anchor {
        Anchor::Start => x,
        Anchor::Middle => x - width / 2.0,
        Anchor::End => x - width,
    };
    let mut previous = None;
    for c in text.chars() {
        let id = scaled.glyph_id(c);
        if let Some(p) = previous {
            pen += scaled.kern(p, id);
        }
        let glyph = id.with_scale_and_position(PxScale::from(size), point(pen, baseline));
        if let Some(outline) = font.outline_glyph(glyph) {
            let bounds = outline.px_bounds();
            outline.draw(|gx, gy, coverage| {
                let (px, py) = (bounds.min.x as i64 + gx as i64, bounds.min.y as i64 + gy as i64);
                if px < 0 || py < 0 || px >= img.width() as i64 || py >= img.height() as i64 {
                    return;
                }
                let p = img.get_pixel_mut(px as u32, py as u32);
                let a = coverage.clamp(0.0, 1.0);
                for (channel, &c) in p.0.iter_mut().zip(&colour) {
                    *channel = (*channel as f32 * (1.0 - a) + c as f32 * a).round() as u8;
                }
            });
        }
        pen += scaled.h_advance(id);
        previous = Some(id);
    }
}

/// One bar per label with a whisker of +- std; the y axis runs from 0 to `y_max`. Each bar's
/// slot is as wide as its label's widest word needs, labels wrap between words under it, and
/// the figure is as tall as its longest label.
pub fn bar_plot(title: &str, labels: &[String], means: &[f64], stds: &[f64], y_max: f64, colours: &[[u8; 3]]) -> Figure {
    let widest_word = labels.iter().flat_map(|l| l.split_whitespace()).map(|w| text_width(w, LABEL_SIZE, false)).fold(0.0, f32::max);
    let slot = (widest_word + 14.0).max(96.0);
    let bar = (slot * 0.55).min(70.0);
    let lines: Vec<Vec<String>> = labels.iter().map(|l| wrap(l, LABEL_SIZE, slot - 8.0)).collect();
    let line_height = LABEL_SIZE * 1.3;
    let tick_labels: Vec<String> = (0..=4).map(|k| format!("{:.0}", y_max * k as f64 / 4.0)).collect();
    let left = MARGIN + tick_labels.iter().map(|t| text_width(t, TICK_SIZE, false)).fold(0.0, f32::max) + 10.0;
    let (top, plot_h) = (MARGIN + TITLE_SIZE + 22.0, 300.0);
    let plot_w = slot * labels.len() as f32;
    let label_rows = lines.iter().map(Vec::len).max().unwrap_or(0) as f32;
    let width = (left + plot_w + MARGIN).max(2.0 * MARGIN + text_width(title, TITLE_SIZE, true));
    let height = top + plot_h + 10.0 + label_rows * line_height + MARGIN;
    let mut fig = Figure::new(width, height);
    fig.title(MARGIN, MARGIN + TITLE_SIZE, title);
    let y_of = |v: f64| top + plot_h - ((v / y_max).clamp(0.0, 1.0) as f32) * plot_h;
    for (k, tick) in tick_labels.iter().enumerate() {
        let y = y_of(y_max * k as f64 / 4.0);
        fig.rect(left, y, plot_w, 1.0, GRID);
        fig.text(left - 6.0, y + TICK_SIZE * 0.35, TICK_SIZE, Anchor::End, tick.clone(), AXIS_TEXT);
    }
    for (i, label_lines) in lines.iter().enumerate() {
        let centre = left + slot * (i as f32 + 0.5);
        let y = y_of(means[i]);
        fig.rect(centre - bar / 2.0, y, bar, top + plot_h - y, colours[i % colours.len()]);
        // Whisker: mean +- std.
        let (lo, hi) = (y_of(means[i] - stds[i]), y_of(means[i] + stds[i]));
        fig.rect(centre - 1.0, hi, 2.0, lo - hi + 1.0, BLACK);
        fig.rect(centre - 8.0, hi - 1.0, 16.0, 2.0, BLACK);
        fig.rect(centre - 8.0, lo - 1.0, 16.0, 2.0, BLACK);
        fig.text(centre, hi - 6.0, TICK_SIZE, Anchor::Middle, format!("{:.1}", means[i]), BLACK);
        for (row, line) in label_lines.iter().enumerate() {
            fig.text(centre, top + plot_h + 8.0 + LABEL_SIZE + row as f32 * line_height, LABEL_SIZE, Anchor::Middle, line.clone(), BLACK);
        }
    }
    fig.rect(left, top, 1.0, plot_h + 1.0, BLACK);
    fig.rect(left, top + plot_h, plot_w, 1.0, BLACK);
    fig
}

/// A loss curve: `values[i]` at x = i + 1, on a log10 y axis when every value is positive
/// (training losses span decades), linear otherwise.
pub fn line_plot(title: &str, values: &[f64], x_label: &str) -> Figure {
    curves_plot(title, &[("", values)], x_label)
}

/// Named curves on one axis as [`line_plot`] draws one, in [`LINE`] then [`LINE_2`], each
/// named in its colour at the top right (a single unnamed curve has no legend).
pub fn curves_plot(title: &str, curves: &[(&str, &[f64])], x_label: &str) -> Figure {
    let colours = [LINE, LINE_2];
    let finite: Vec<f64> = curves.iter().flat_map(|(_, v)| v.iter().copied()).filter(|v| v.is_finite()).collect();
    let log = !finite.is_empty() && finite.iter().all(|&v| v > 0.0);
    let f = |v: f64| if log { v.log10() } else { v };
    let (lo, hi) = finite.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| (a.min(f(v)), b.max(f(v))));
    let (lo, hi) = if finite.is_empty() { (0.0, 1.0) } else if hi - lo < 1e-12 { (lo - 0.5, hi + 0.5) } else { (lo, hi) };
    let tick_labels: Vec<String> = (0..=4)
        .map(|k| {
            let t = lo + (hi - lo) * k as f64 / 4.0;
            if log { format!("{:.1e}", 10f64.powf(t)) } else { format!("{t:.3}") }
        })
        .collect();
    let left = MARGIN + tick_labels.iter().map(|t| text_width(t, TICK_SIZE, false)).fold(0.0, f32::max) + 10.0;
    let (top, plot_w, plot_h) = (MARGIN + TITLE_SIZE + 18.0, 480.0, 260.0);
    let width = (left + plot_w + MARGIN + 10.0).max(2.0 * MARGIN + text_width(title, TITLE_SIZE, true));
    let height = top + plot_h + 12.0 + 2.0 * TICK_SIZE * 1.3 + MARGIN;
    let mut fig = Figure::new(width, height);
    fig.title(MARGIN, MARGIN + TITLE_SIZE, title);
    for (k, tick) in tick_labels.iter().enumerate() {
        let y = top + plot_h - plot_h * k as f32 / 4.0;
        fig.rect(left, y, plot_w, 1.0, GRID);
        fig.text(left - 6.0, y + TICK_SIZE * 0.35, TICK_SIZE, Anchor::End, tick.clone(), AXIS_TEXT);
    }
    fig.rect(left, top, 1.0, plot_h + 1.0, BLACK);
    fig.rect(left, top + plot_h, plot_w, 1.0, BLACK);
    let longest = curves.iter().map(|(_, v)| v.len()).max().unwrap_or(0);
    let n = longest.max(2) as f32;
    let x_of = |i: usize| left + i as f32 / (n - 1.0) * plot_w;
    let y_of = |v: f64| top + plot_h - ((f(v) - lo) / (hi - lo)) as f32 * plot_h;
    let below = top + plot_h + 6.0 + TICK_SIZE;
    fig.text(x_of(0), below, TICK_SIZE, Anchor::Middle, "1", AXIS_TEXT);
    if longest > 1 {
        fig.text(x_of(longest - 1), below, TICK_SIZE, Anchor::Middle, longest.to_string(), AXIS_TEXT);
    }
    fig.text(left + plot_w / 2.0, below + TICK_SIZE * 1.3, TICK_SIZE, Anchor::Middle, x_label, BLACK);
    for (k, ((name, values), colour)) in curves.iter().zip(colours.iter().cycle()).enumerate() {
        let points: Vec<(f32, f32)> = values.iter().enumerate().filter(|(_, v)| v.is_finite()).map(|(i, &v)| (x_of(i), y_of(v))).collect();
        if !points.is_empty() {
            fig.shapes.push(Shape::Polyline { points, width: 2.5, colour: *colour });
        }
        if !name.is_empty() {
            fig.text(left + plot_w - 6.0, top + LABEL_SIZE * (1.2 + 1.3 * k as f32), LABEL_SIZE, Anchor::End, name.to_string(), *colour);
        }
    }
    fig
}

#[cfg(test)]
mod tests {
    use super::*;

    fn texts(fig: &Figure) -> Vec<(f32, f32, String)> {
        fig.shapes.iter().filter_map(|s| if let Shape::Text { x, y, text, .. } = s { Some((*x, *y, text.clone())) } else { None }).collect()
    }

    /// Rows of the image with any pixel that is not white.
    fn inked_rows(img: &RgbImage) -> Vec<u32> {
        (0..img.height()).filter(|&y| (0..img.width()).any(|x| img.get_pixel(x, y).0 != [255, 255, 255])).collect()
    }

    #[test]
    fn bars_have_the_heights_of_their_values() {
        let (red, blue) = ([255, 0, 0], [0, 0, 255]);
        let fig = bar_plot("T", &["A".into(), "B".into()], &[50.0, 100.0], &[0.0, 0.0], 100.0, &[red, blue]);
        let bars: Vec<(f32, f32)> = fig
            .shapes
            .iter()
            .filter_map(|s| match s {
                Shape::Rect { x, w, h, colour, .. } if *colour == red || *colour == blue => Some((x + w / 2.0, *h)),
                _ => None,
            })
            .collect();
        assert_eq!(bars.iter().map(|b| b.1).collect::<Vec<_>>(), [150.0, 300.0]);
        // Drawn: a column through each bar (beside the whisker) holds that many pixels of its colour.
        let img = fig.to_png();
        let count = |x: f32, c: [u8; 3]| (0..img.height()).filter(|&y| img.get_pixel(x as u32, y).0 == c).count();
        assert_eq!(count(bars[0].0 + 10.0, red), 150);
        assert_eq!(count(bars[1].0 + 10.0, blue), 300);
    }

    #[test]
    fn labels_wrap_between_words_under_a_slot_as_wide_as_their_widest_word() {
        let labels = vec!["privileged (container position)".to_string(), "asolv-k4 (embedded default)".to_string(), "joints-only".to_string()];
        let fig = bar_plot("SUCCESS RATE (%)", &labels, &[85.0, 25.0, 15.0], &[5.0, 15.0, 5.0], 100.0, &[[1, 2, 3]]);
        // Label lines are the texts below the plot (whose bottom is the lowest black rule) and
        // its tick labels.
        let axis = fig.shapes.iter().filter_map(|s| if let Shape::Rect { y, colour: BLACK, w, .. } = s { (*w > 2.0).then_some(*y) } else { None }).fold(0.0, f32::max);
        let below: Vec<(f32, f32, String)> = texts(&fig).into_iter().filter(|(_, y, _)| *y > axis + TICK_SIZE).collect();
        let mut centres: Vec<f32> = below.iter().map(|t| t.0).collect();
        centres.dedup();
        assert_eq!(centres.len(), labels.len());
        for (label, centre) in labels.iter().zip(&centres) {
            // Each label's lines, in order, are its words: nothing is cut inside a word.
            let lines: Vec<&str> = below.iter().filter(|t| t.0 == *centre).map(|t| t.2.as_str()).collect();
            assert_eq!(lines.join(" "), *label);
            // And they fit between the neighbouring labels.
            let slot = if centres.len() > 1 { centres[1] - centres[0] } else { f32::MAX };
            assert!(lines.iter().all(|l| text_width(l, LABEL_SIZE, false) <= slot), "{lines:?}");
        }
        assert!(below.iter().filter(|t| t.0 == centres[0]).count() > 1, "the long label wraps");
        assert_eq!(wrap("a bb ccc", LABEL_SIZE, 1.0), ["a", "bb", "ccc"]);
    }

    #[test]
    fn figures_are_sized_to_their_content_and_the_text_is_drawn() {
        for labels in [vec!["joints-only".to_string()], vec!["a label of many words that wraps over several lines under its bar".to_string()]] {
            let fig = bar_plot("FINAL REWARD", &labels, &[40.0], &[3.0], 100.0, &[[200, 0, 0]]);
            let img = fig.to_png();
            let rows = inked_rows(&img);
            // Ink reaches to within about the margin of the bottom: no empty half.
            let last = *rows.last().unwrap();
            assert!(img.height() - last <= 2 * MARGIN as u32, "{} rows, last inked {last}", img.height());
            // The title's text is drawn in the font (anti-aliased: grey levels, not only black).
            let title_rows: Vec<u32> = rows.iter().copied().filter(|&y| (y as f32) < MARGIN + TITLE_SIZE + 5.0).collect();
            assert!(!title_rows.is_empty());
            let greys = (0..img.width()).flat_map(|x| title_rows.iter().map(move |&y| (x, y))).filter(|&(x, y)| {
                let p = img.get_pixel(x, y).0;
                p[0] > 0 && p[0] < 255
            });
            assert!(greys.count() > 10);
        }
    }

    #[test]
    fn the_svg_holds_the_same_shapes_with_text_as_text() {
        let fig = bar_plot("A & B <test>", &["x y".into()], &[10.0], &[1.0], 100.0, &[[255, 0, 0]]);
        let svg = fig.to_svg();
        assert!(svg.starts_with("<svg xmlns=\"http://www.w3.org/2000/svg\"") && svg.trim_end().ends_with("</svg>"));
        assert!(svg.contains(&format!("width=\"{}\" height=\"{}\"", fig.width, fig.height)));
        assert!(svg.contains(">A &amp; B &lt;test&gt;</text>"), "{svg}");
        assert_eq!(svg.matches("<text").count(), texts(&fig).len());
        assert_eq!(svg.matches("<rect").count(), 1 + fig.shapes.iter().filter(|s| matches!(s, Shape::Rect { .. })).count());
        assert!(svg.contains("fill=\"#ff0000\""));
    }

    #[test]
    fn a_falling_loss_curve_runs_from_the_top_left_to_the_bottom_right() {
        let fig = line_plot("LOSS", &[1.0, 0.1, 0.01], "epochs");
        let Some(Shape::Polyline { points, .. }) = fig.shapes.iter().find(|s| matches!(s, Shape::Polyline { .. })) else { panic!("no curve") };
        let top = MARGIN + TITLE_SIZE + 18.0;
        // First point at the top of the plot, last at the bottom; log axis: the middle point is
        // half-way.
        assert_eq!(points[0].1, top);
        assert_eq!(points[2].1, top + 260.0);
        assert_eq!(points[1].1, top + 130.0);
        assert!(points[0].0 < points[1].0 && points[1].0 < points[2].0);
        let img = fig.to_png();
        assert_eq!(img.get_pixel(points[1].0 as u32, points[1].1 as u32).0, LINE);
        // Nothing to draw is not an error.
        let empty = line_plot("LOSS", &[f64::NAN], "epochs");
        assert!(empty.to_png().pixels().all(|p| p.0 != LINE));
    }

    #[test]
    fn two_named_curves_share_the_axis_each_in_its_colour_with_its_name() {
        // 1 -> 0.01 and 0.1 -> 0.1 on one log axis from 0.01 to 1: the second curve is flat at
        // its middle.
        let fig = curves_plot("LOSS", &[("train", &[1.0, 0.1, 0.01]), ("held out", &[0.1, 0.1])], "epochs");
        let lines: Vec<(&Vec<(f32, f32)>, [u8; 3])> = fig.shapes.iter().filter_map(|s| if let Shape::Polyline { points, colour, .. } = s { Some((points, *colour)) } else { None }).collect();
        assert_eq!(lines.len(), 2);
        assert_eq!((lines[0].1, lines[1].1), (LINE, LINE_2));
        let top = MARGIN + TITLE_SIZE + 18.0;
        assert_eq!(lines[1].0.iter().map(|p| p.1).collect::<Vec<_>>(), vec![top + 130.0; 2]);
        assert_eq!(lines[1].0[1].0, lines[0].0[1].0, "the same x for the same epoch");
        let names: Vec<String> = texts(&fig).into_iter().map(|t| t.2).collect();
        assert!(names.contains(&"train".to_string()) && names.contains(&"held out".to_string()), "{names:?}");
    }
}
