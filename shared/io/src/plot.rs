//! Line plots as PNG: normalized intensity versus iteration (log y axis), NI
//! versus fiber displacement, and the like.
//!
//! The plot has a white background, a black axes box with ticks, tick labels
//! and light grid lines, a title, axis labels (the y label is written
//! horizontally above the axis) and a legend in the upper right corner. Text
//! uses the 5×7 bitmap font of `font.rs`. Pixel coordinates here are y down,
//! row 0 at the top, as the PNG stores them.

use crate::font::{self, ADVANCE, GLYPH_H};
use crate::render::RenderError;
use std::path::Path;

/// Distinct colours for successive series: red, blue, green, orange, purple,
/// brown, cyan, pink.
pub const PALETTE: [[u8; 3]; 8] = [
    [214, 39, 40],
    [31, 119, 180],
    [44, 160, 44],
    [255, 127, 14],
    [148, 103, 189],
    [140, 86, 75],
    [23, 190, 207],
    [227, 119, 194],
];

const BLACK: [u8; 3] = [0, 0, 0];
const WHITE: [u8; 3] = [255, 255, 255];
const GRID: [u8; 3] = [225, 225, 225];
/// Fraction of the data span added on each side of an axis range.
const MARGIN: f64 = 0.05;
/// Length of tick marks and padding around the image, in pixels.
const TICK: i64 = 5;
const PAD: i64 = 8;
/// Smallest and largest accepted width or height.
const SIZES: std::ops::RangeInclusive<usize> = 100..=8000;
/// Clip rectangle of [`Canvas`] that lets everything through.
const NO_CLIP: [i64; 4] = [0, 0, i64::MAX, i64::MAX];

/// One curve of a line plot.
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    /// Text of the legend entry.
    pub label: String,
    /// Abscissae; as many as `y`.
    pub x: Vec<f64>,
    /// Ordinates. Points with a non-finite coordinate (or, on a log axis,
    /// y ≤ 0) are skipped and break the line.
    pub y: Vec<f64>,
    /// Colour of the line, markers and legend entry (e.g. from [`PALETTE`]).
    pub color: [u8; 3],
    /// Whether to draw a filled 5-pixel square at each point.
    pub marker: bool,
}

/// Size, texts and y scale of a line plot.
#[derive(Debug, Clone, PartialEq)]
pub struct PlotOptions {
    /// Image width in pixels, 100 to 8000.
    pub width: usize,
    /// Image height in pixels, 100 to 8000.
    pub height: usize,
    /// Title, centred at the top.
    pub title: String,
    /// Label of the x axis, below it.
    pub x_label: String,
    /// Label of the y axis, written horizontally above its top-left corner.
    pub y_label: String,
    /// Logarithmic (log10) y axis with a tick at each decade.
    pub log_y: bool,
}

impl Default for PlotOptions {
    /// An 800 × 500 plot with a linear y axis and no texts.
    fn default() -> Self {
        PlotOptions {
            width: 800,
            height: 500,
            title: String::new(),
            x_label: String::new(),
            y_label: String::new(),
            log_y: false,
        }
    }
}

/// Renders `series` as an 8-bit RGB PNG line plot. Ranges are computed from
/// all plotted points with a 5% margin (a constant range is widened by ±1, or
/// ±1 decade on a log axis). Fails on zero series, a series whose `x` and `y`
/// lengths differ, a size outside 100..=8000 pixels, or data whose range or
/// labels do not fit.
pub fn line_plot_png(series: &[Series], opts: &PlotOptions) -> Result<Vec<u8>, RenderError> {
    let f = Frame::new(series, opts)?;
    let (s, si) = (f.scale, f.scale as i64);
    let (ch, gap) = (GLYPH_H as i64 * si, 3 * si);
    let mut c = Canvas::new(opts.width, opts.height);
    let inner = [f.left + 1, f.top + 1, f.right - 1, f.bottom - 1];
    c.framed([f.left, f.top, f.right, f.bottom]);
    c.clip = inner;
    for (v, _) in &f.x.ticks {
        let x = f.x_px(*v).round() as i64;
        c.fill([x, f.top, x, f.bottom], GRID);
    }
    for (v, _) in &f.y.ticks {
        let y = f.y_px(*v).round() as i64;
        c.fill([f.left, y, f.right, y], GRID);
    }
    for sr in series {
        let pts: Vec<_> =
            sr.x.iter()
                .zip(&sr.y)
                .map(|(&x, &y)| f.pixel(x, y))
                .collect();
        for run in pts.split(Option::is_none) {
            if let [Some(p)] = run {
                c.line(*p, *p, sr.color);
            }
            for pair in run.windows(2) {
                if let [Some(a), Some(b)] = pair {
                    c.line(*a, *b, sr.color);
                }
            }
        }
        for (x, y) in pts.iter().flatten().filter(|_| sr.marker) {
            c.marker(*x, *y, sr.color);
        }
    }
    c.clip = NO_CLIP;
    for (v, label) in &f.x.ticks {
        let x = f.x_px(*v).round() as i64;
        c.fill([x, f.bottom + 1, x, f.bottom + TICK], BLACK);
        if let Some(l) = label {
            let half = font::text_width(l, s) as i64 / 2;
            c.text(l, x - half, f.bottom + TICK + gap, s, BLACK);
        }
    }
    for (v, label) in &f.y.ticks {
        let y = f.y_px(*v).round() as i64;
        c.fill([f.left - TICK, y, f.left - 1, y], BLACK);
        if let Some(l) = label {
            let x = f.left - TICK - gap - font::text_width(l, s) as i64;
            c.text(l, x, y - ch / 2, s, BLACK);
        }
    }
    // The legend stays inside the axes box, clipped if it does not fit.
    c.clip = inner;
    let [x0, y0, ..] = f.legend;
    c.framed(f.legend);
    for (i, sr) in series.iter().enumerate() {
        let top = y0 + gap + i as i64 * (ch + gap);
        let (mid, sw) = (top + ch / 2, 10 * si);
        c.fill([x0 + gap, mid - 1, x0 + gap + sw, mid], sr.color);
        if sr.marker {
            c.marker((x0 + gap + sw / 2) as f64, mid as f64 - 0.5, sr.color);
        }
        c.text(&sr.label, x0 + 2 * gap + sw, top, s, BLACK);
    }
    c.clip = NO_CLIP;
    let centred = |t: &str, mid: i64| mid - font::text_width(t, s) as i64 / 2;
    let w = opts.width as i64;
    c.text(&opts.title, centred(&opts.title, w / 2), PAD, s, BLACK);
    c.text(&opts.y_label, PAD, f.top - gap - ch, s, BLACK);
    let x_mid = (f.left + f.right) / 2;
    let y = opts.height as i64 - PAD - ch;
    c.text(&opts.x_label, centred(&opts.x_label, x_mid), y, s, BLACK);

    let mut out = Vec::new();
    // Both sizes are at most 8000 (checked by `Frame::new`), so they fit u32.
    let mut encoder = png::Encoder::new(&mut out, opts.width as u32, opts.height as u32);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder.write_header()?;
    writer.write_image_data(&c.rgb)?;
    writer.finish()?;
    Ok(out)
}

/// Renders (see [`line_plot_png`]) and writes a PNG file atomically (via
/// `<path>.tmp`, renamed onto `path`).
pub fn write_line_plot(
    path: &Path,
    series: &[Series],
    opts: &PlotOptions,
) -> Result<(), RenderError> {
    let bytes = line_plot_png(series, opts)?;
    crate::write_atomic(path, &bytes).map_err(|source| RenderError::Io {
        path: path.into(),
        source,
    })
}

/// Range of one axis (in decades on a log axis) and its ticks, each with a
/// label or none.
#[derive(Debug)]
/// An axis: its range and ticks (value, label).
pub(crate) struct Axis {
    pub(crate) lo: f64,
    pub(crate) hi: f64,
    pub(crate) ticks: Vec<(f64, Option<String>)>,
}

impl Axis {
    pub(crate) fn linear(lo: f64, hi: f64, target: usize) -> Axis {
        let ticks = nice_ticks(lo, hi, target);
        let step = match ticks.as_slice() {
            [a, b, ..] => b - a,
            _ => hi - lo,
        };
        let big = ticks.iter().fold(0.0, |m: f64, t| m.max(t.abs()));
        let label = |t: f64| {
            if big < 1e5 && step >= 1e-3 {
                let decimals = (-(step.log10() + 1e-9).floor()).clamp(0.0, 15.0);
                return format!("{:.*}", decimals as usize, t);
            } else if t == 0.0 {
                return "0".to_string();
            }
            // Scientific, with as many digits as the step needs: 2e-5, 1.5e6.
            let digits = (big.log10().floor() - step.log10().floor()).clamp(0.0, 15.0);
            let s = format!("{:.*e}", digits as usize, t);
            let (mantissa, exp) = s.split_once('e').unwrap_or((&s, "0"));
            let mantissa = match mantissa.contains('.') {
                true => mantissa.trim_end_matches('0').trim_end_matches('.'),
                false => mantissa,
            };
            format!("{mantissa}e{exp}")
        };
        let ticks = ticks.into_iter().map(|t| (t, Some(label(t)))).collect();
        Axis { lo, hi, ticks }
    }

    pub(crate) fn log(lo: f64, hi: f64, max_labels: usize) -> Axis {
        let ticks = log_ticks(lo, hi, max_labels)
            .into_iter()
            .map(|(k, labelled)| (k as f64, labelled.then(|| format!("1e{k}"))))
            .collect();
        Axis { lo, hi, ticks }
    }

    /// Position of `v` along the axis, 0 at `lo` and 1 at `hi`.
    fn frac(&self, v: f64) -> f64 {
        (v - self.lo) / (self.hi - self.lo)
    }

    fn widest_label(&self, scale: usize) -> usize {
        let labels = self.ticks.iter().filter_map(|(_, l)| l.as_deref());
        labels
            .map(|l| font::text_width(l, scale))
            .max()
            .unwrap_or(0)
    }
}

/// About `target` ticks at multiples of 1, 2 or 5 × 10^k within [lo, hi].
fn nice_ticks(lo: f64, hi: f64, target: usize) -> Vec<f64> {
    let raw = (hi - lo) / target.max(1) as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let f = raw / mag;
    let nice = [(1.5, 1.0), (3.0, 2.0), (7.0, 5.0)]
        .iter()
        .find(|l| f < l.0);
    let step = mag * nice.map_or(10.0, |l| l.1);
    if !(step > 0.0 && step.is_finite()) {
        return Vec::new();
    }
    let eps = 1e-9;
    let first = (lo / step - eps).ceil() as i64;
    let last = (hi / step + eps).floor() as i64;
    let ticks = (first..=last).take(100).map(|i| i as f64 * step);
    let ticks = ticks.map(|t| if t.abs() < step * eps { 0.0 } else { t });
    let inside = |t: &f64| *t >= lo - step * eps && *t <= hi + step * eps;
    ticks.filter(inside).collect()
}

/// The decades k in [lo, hi] (log10 units), each with whether it is labelled:
/// every `n`-th decade, with `n` the smallest keeping at most `max_labels`
/// labels (every decade up to 8 decades, every 2nd up to 16 when `max_labels`
/// is 8).
fn log_ticks(lo: f64, hi: f64, max_labels: usize) -> Vec<(i64, bool)> {
    let (first, last) = ((lo - 1e-9).ceil() as i64, (hi + 1e-9).floor() as i64);
    let max = max_labels.max(1) as i64;
    let stride = ((last - first + 1 + max - 1) / max).max(1);
    (first..=last)
        .map(|k| (k, k.rem_euclid(stride) == 0))
        .collect()
}

/// `y` in axis units (log10 on a log axis), `None` if it cannot be plotted.
fn axis_value(y: f64, log: bool) -> Option<f64> {
    let v = match log {
        true if y > 0.0 => y.log10(),
        true => return None,
        false => y,
    };
    v.is_finite().then_some(v)
}

/// [min, max] of `values` widened by [`MARGIN`] of the span (or, if constant,
/// by max(1, |value| × `MARGIN`)); [0, 1] if empty; `None` if not finite.
fn padded_range(values: impl Iterator<Item = f64>) -> Option<(f64, f64)> {
    let (min, max) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
        (a.min(v), b.max(v))
    });
    if min > max {
        return Some((0.0, 1.0));
    }
    let span = max - min;
    let d = if span > 0.0 {
        span * MARGIN
    } else {
        1f64.max(min.abs() * MARGIN)
    };
    let (lo, hi) = (min - d, max + d);
    ((hi - lo).is_finite() && hi > lo).then_some((lo, hi))
}

/// Layout of a plot: the axes box (its border lines), axes, legend box and
/// text scale.
#[derive(Debug)]
struct Frame {
    left: i64,
    top: i64,
    right: i64,
    bottom: i64,
    x: Axis,
    y: Axis,
    log_y: bool,
    legend: [i64; 4],
    scale: usize,
}

impl Frame {
    fn new(series: &[Series], opts: &PlotOptions) -> Result<Frame, RenderError> {
        let invalid = |m: String| Err(RenderError::Invalid(m));
        if series.is_empty() {
            return invalid("no series to plot".into());
        }
        let mismatch = series
            .iter()
            .enumerate()
            .find(|(_, s)| s.x.len() != s.y.len());
        if let Some((i, s)) = mismatch {
            let (nx, ny, l) = (s.x.len(), s.y.len(), &s.label);
            return invalid(format!("series {i} ({l:?}): {nx} x but {ny} y values"));
        }
        let (w, h) = (opts.width, opts.height);
        if !SIZES.contains(&w) || !SIZES.contains(&h) {
            return invalid(format!("plot size {w}x{h} outside 100..=8000 pixels"));
        }
        let log = opts.log_y;
        let points = || {
            let all = series.iter().flat_map(|s| s.x.iter().zip(&s.y));
            all.filter_map(move |(&x, &y)| Some((axis_value(x, false)?, axis_value(y, log)?)))
        };
        let too_wide = |a: &str| RenderError::Invalid(format!("{a} data range too wide to plot"));
        let (x_lo, x_hi) = padded_range(points().map(|p| p.0)).ok_or_else(|| too_wide("x"))?;
        let (y_lo, y_hi) = padded_range(points().map(|p| p.1)).ok_or_else(|| too_wide("y"))?;

        let scale = if w >= 400 && h >= 300 { 2 } else { 1 };
        let (w, h, si) = (w as i64, h as i64, scale as i64);
        let (ch, gap) = (GLYPH_H as i64 * si, 3 * si);
        let top = PAD + 2 * ch + 3 * gap;
        let bottom = h - 1 - (TICK + 2 * ch + 3 * gap + PAD);
        let y = if log && y_hi.floor() - y_lo.ceil() < 1.0 {
            // Fewer than two decades inside: round out to whole decades.
            Axis::log(y_lo.floor(), y_hi.ceil(), 8)
        } else if log {
            Axis::log(y_lo, y_hi, ((bottom - top) / (2 * ch)).clamp(2, 8) as usize)
        } else {
            Axis::linear(y_lo, y_hi, ((bottom - top) / (3 * ch)).clamp(2, 8) as usize)
        };
        let left = PAD + y.widest_label(scale) as i64 + gap + TICK;
        let room = w - left - PAD;
        let fits = |a: &Axis| {
            let each = a.widest_label(scale) as i64 + (3 * ADVANCE) as i64 * si;
            each * a.ticks.len() as i64 <= room
        };
        let x = (2..=10)
            .rev()
            .map(|t| Axis::linear(x_lo, x_hi, t))
            .find(fits)
            .unwrap_or_else(|| Axis::linear(x_lo, x_hi, 2));
        let right = w - 1 - PAD.max(x.widest_label(scale) as i64 / 2 + 2);
        if right - left < 20 || bottom - top < 20 {
            return invalid(format!("{w}x{h} pixels leave no room for the plot"));
        }
        let label_w = series.iter().map(|s| font::text_width(&s.label, scale));
        let lw = 4 * gap + 10 * si + label_w.max().unwrap_or(0) as i64;
        let lh = gap + series.len() as i64 * (ch + gap);
        let x0 = (right - 6 - lw).max(left + 2);
        let legend = [x0, top + 6, right - 6, top + 6 + lh];
        Ok(Frame {
            left,
            top,
            right,
            bottom,
            x,
            y,
            log_y: log,
            legend,
            scale,
        })
    }

    fn x_px(&self, v: f64) -> f64 {
        self.left as f64 + self.x.frac(v) * (self.right - self.left) as f64
    }

    fn y_px(&self, v: f64) -> f64 {
        self.bottom as f64 - self.y.frac(v) * (self.bottom - self.top) as f64
    }

    /// Pixel position of the data point (x, y), `None` if it is skipped.
    fn pixel(&self, x: f64, y: f64) -> Option<(f64, f64)> {
        let (x, y) = (axis_value(x, false)?, axis_value(y, self.log_y)?);
        Some((self.x_px(x), self.y_px(y)))
    }
}

/// An RGB image, top row first, drawn into through a clip rectangle.
struct Canvas {
    w: usize,
    h: usize,
    rgb: Vec<u8>,
    /// Inclusive [x0, y0, x1, y1] outside which nothing is drawn.
    clip: [i64; 4],
}

impl Canvas {
    fn new(w: usize, h: usize) -> Canvas {
        let (rgb, clip) = (vec![255; w * h * 3], NO_CLIP);
        Canvas { w, h, rgb, clip }
    }

    /// Fills the inclusive rectangle [x0, y0, x1, y1] (clipped).
    fn fill(&mut self, [x0, y0, x1, y1]: [i64; 4], c: [u8; 3]) {
        let (w, h) = (self.w as i64, self.h as i64);
        let [cx0, cy0, cx1, cy1] = self.clip;
        for y in y0.max(cy0).max(0)..=y1.min(cy1).min(h - 1) {
            for x in x0.max(cx0).max(0)..=x1.min(cx1).min(w - 1) {
                let p = (y * w + x) as usize * 3;
                self.rgb[p..p + 3].copy_from_slice(&c);
            }
        }
    }

    /// A white rectangle with a 1-pixel black border.
    fn framed(&mut self, [x0, y0, x1, y1]: [i64; 4]) {
        self.fill([x0, y0, x1, y1], BLACK);
        self.fill([x0 + 1, y0 + 1, x1 - 1, y1 - 1], WHITE);
    }

    /// A 2-pixel-thick line from `a` to `b` (a 2×2 dot if they coincide).
    fn line(&mut self, a: (f64, f64), b: (f64, f64), c: [u8; 3]) {
        let (dx, dy) = (b.0 - a.0, b.1 - a.1);
        let n = dx.abs().max(dy.abs()).ceil().min(1e5) as usize;
        for i in 0..=n {
            let t = if n == 0 { 0.0 } else { i as f64 / n as f64 };
            let (x, y) = ((a.0 + t * dx - 0.5).floor(), (a.1 + t * dy - 0.5).floor());
            let (x, y) = (x as i64, y as i64);
            self.fill([x, y, x + 1, y + 1], c);
        }
    }

    /// A filled 5×5 square centred on (x, y).
    fn marker(&mut self, x: f64, y: f64, c: [u8; 3]) {
        let (x, y) = (x.round() as i64, y.round() as i64);
        self.fill([x - 2, y - 2, x + 2, y + 2], c);
    }

    /// `text` with its top-left corner at (x, y), font pixels `scale` wide.
    fn text(&mut self, text: &str, x: i64, y: i64, scale: usize, c: [u8; 3]) {
        let s = scale as i64;
        font::for_each_dot(text, x, y, scale, |x, y| {
            self.fill([x, y, x + s - 1, y + s - 1], c)
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const RED: [u8; 3] = [255, 0, 0];

    /// Decodes an RGB PNG into (width, height, pixels top row first).
    fn decode(bytes: &[u8]) -> (usize, usize, Vec<[u8; 3]>) {
        let mut reader = png::Decoder::new(std::io::Cursor::new(bytes))
            .read_info()
            .unwrap();
        let mut buf = vec![0; reader.output_buffer_size().unwrap()];
        let info = reader.next_frame(&mut buf).unwrap();
        assert_eq!(info.color_type, png::ColorType::Rgb);
        let px = buf.chunks(3).map(|c| [c[0], c[1], c[2]]).collect();
        (info.width as usize, info.height as usize, px)
    }

    fn red(label: &str, x: Vec<f64>, y: Vec<f64>) -> Series {
        let (label, color, marker) = (label.to_string(), RED, false);
        Series {
            label,
            x,
            y,
            color,
            marker,
        }
    }

    fn opts(width: usize, height: usize, log_y: bool) -> PlotOptions {
        let title = "NI vs iteration, λ = 650 nm".to_string();
        let (x_label, y_label) = ("Iteration".to_string(), "Normalized intensity".to_string());
        PlotOptions {
            width,
            height,
            title,
            x_label,
            y_label,
            log_y,
        }
    }

    /// Rows (from the top) of the red pixels of column `x`.
    fn red_rows(png: &(usize, usize, Vec<[u8; 3]>), x: i64) -> Vec<i64> {
        let rows = (0..png.1).filter(|r| png.2[r * png.0 + x as usize] == RED);
        rows.map(|r| r as i64).collect()
    }

    #[test]
    fn size_and_red_only_inside_the_axes_box() {
        let x: Vec<f64> = (0..40).map(f64::from).collect();
        let y = x.iter().map(|v| (v / 5.0).sin()).collect();
        let series = [red("sin(x/5)", x, y)];
        for (w, h) in [(640, 480), (100, 100), (123, 457), (1000, 300)] {
            let o = opts(w, h, false);
            let png = decode(&line_plot_png(&series, &o).unwrap());
            assert_eq!((png.0, png.1), (w, h));
            let f = Frame::new(&series, &o).unwrap();
            let [lx0, ly0, lx1, ly1] = f.legend;
            let (mut inside, mut legend) = (0, 0);
            for (i, _) in png.2.iter().enumerate().filter(|(_, c)| **c == RED) {
                let (x, y) = ((i % w) as i64, (i / w) as i64);
                assert!(
                    x > f.left && x < f.right && y > f.top && y < f.bottom,
                    "{w}x{h}: red at ({x}, {y})"
                );
                inside += 1;
                legend += usize::from(x >= lx0 && x <= lx1 && y >= ly0 && y <= ly1);
            }
            assert!(
                inside - legend > 100 && legend > 0,
                "{w}x{h}: {inside} red, {legend} in legend"
            );
            assert_eq!(png.2[(f.top as usize + 1) * w + f.left as usize], BLACK);
        }
    }

    #[test]
    fn log_y_decades_fall_on_a_straight_diagonal() {
        let x: Vec<f64> = (0..=8).map(f64::from).collect();
        let y = x.iter().map(|k| 10f64.powf(-k)).collect();
        let series = [red("dark hole", x, y)];
        let o = opts(600, 600, true);
        let png = decode(&line_plot_png(&series, &o).unwrap());
        let f = Frame::new(&series, &o).unwrap();
        assert!((f.y.lo + 8.4).abs() < 1e-12 && (f.y.hi - 0.4).abs() < 1e-12);
        // x spans [0, 8] and y 8 decades, each widened by 5% (0.4) per side:
        // point k is at (0.4 + k) / 8.8 of the box from the left and the top.
        let (box_w, box_h) = ((f.right - f.left) as f64, (f.bottom - f.top) as f64);
        for k in [0.0, 4.0, 8.0] {
            let x = (f.left as f64 + box_w * (0.4 + k) / 8.8).round() as i64;
            let rows = red_rows(&png, x);
            assert!(!rows.is_empty(), "no red in column {x}");
            let mean = rows.iter().sum::<i64>() as f64 / rows.len() as f64;
            let want = f.top as f64 + box_h * (0.4 + k) / 8.8;
            assert!(
                (mean - want).abs() <= 3.0,
                "k = {k}: line at row {mean}, want {want}"
            );
        }
        let labels: Vec<_> = f.y.ticks.iter().filter_map(|(_, l)| l.clone()).collect();
        assert_eq!(labels, ["1e-8", "1e-6", "1e-4", "1e-2", "1e0"]);
        assert_eq!(f.y.ticks.len(), 9);
    }

    #[test]
    fn skipped_points_break_the_line_without_panicking() {
        let x: Vec<f64> = (0..6).map(f64::from).collect();
        for (log_y, bad) in [(true, [0.0, f64::NAN]), (false, [f64::NAN, f64::INFINITY])] {
            let y = vec![1e-2, 1e-1, bad[0], bad[1], 1e-1, 1e-2];
            let series = [red("broken", x.clone(), y)];
            let o = opts(640, 480, log_y);
            let png = decode(&line_plot_png(&series, &o).unwrap());
            let f = Frame::new(&series, &o).unwrap();
            let (a, b) = (f.x_px(1.0) as i64 + 3, f.x_px(4.0) as i64 - 3);
            for x in [f.x_px(0.5) as i64, f.x_px(4.5) as i64] {
                assert!(
                    !red_rows(&png, x).is_empty(),
                    "log {log_y}: no line at column {x}"
                );
            }
            for x in a..b {
                assert!(
                    red_rows(&png, x).is_empty(),
                    "log {log_y}: red in the gap at {x}"
                );
            }
        }
        // Nothing plottable at all, a lone point and a huge constant still plot.
        let nan = red("none", vec![f64::NAN, 1.0], vec![1.0, -1.0]);
        let lone = red("lone", vec![3.0], vec![1e20]);
        assert!(line_plot_png(&[nan, lone], &opts(300, 200, true)).is_ok());
        let huge = red("huge", vec![f64::MAX, -f64::MAX], vec![1.0, 2.0]);
        assert!(line_plot_png(&[huge], &opts(300, 200, false)).is_err());
    }

    #[test]
    fn nice_and_decade_ticks() {
        assert_eq!(nice_ticks(0.0, 10.0, 5), [0.0, 2.0, 4.0, 6.0, 8.0, 10.0]);
        let t = nice_ticks(-0.33, 0.71, 5);
        let want = [-0.2, 0.0, 0.2, 0.4, 0.6];
        assert!(
            t.len() == 5 && t.iter().zip(want).all(|(a, b)| (a - b).abs() < 1e-12),
            "{t:?}"
        );
        assert_eq!(nice_ticks(0.0, 7.0, 3), [0.0, 2.0, 4.0, 6.0]);
        assert!(nice_ticks(3.0, 3.0, 5).is_empty() && nice_ticks(0.0, 1e-320, 5).len() < 100);
        let all: Vec<_> = (-6..=0).map(|k| (k, true)).collect();
        assert_eq!(log_ticks(-6.2, 0.3, 8), all);
        let every2: Vec<_> = (-12..=0).map(|k| (k, k % 2 == 0)).collect();
        assert_eq!(log_ticks(-12.5, 0.5, 8), every2);
        let labels = |a: Axis| {
            a.ticks
                .into_iter()
                .map(|(_, l)| l.unwrap())
                .collect::<Vec<_>>()
        };
        assert_eq!(labels(Axis::log(-6.5, -4.5, 8)), ["1e-6", "1e-5"]);
        assert_eq!(
            labels(Axis::linear(0.0, 10.0, 5)),
            ["0", "2", "4", "6", "8", "10"]
        );
        assert_eq!(
            labels(Axis::linear(-0.05, 0.1, 3)),
            ["-0.05", "0.00", "0.05", "0.10"]
        );
        assert_eq!(labels(Axis::linear(0.0, 4e-5, 2)), ["0", "2e-5", "4e-5"]);
        assert_eq!(labels(Axis::linear(1e6, 3e6, 2)), ["1e6", "2e6", "3e6"]);
        assert_eq!(
            labels(Axis::linear(1e5, 1.2e5, 2)),
            ["1e5", "1.1e5", "1.2e5"]
        );
    }

    #[test]
    fn glyphs_and_fallback_box() {
        for c in
            "0123456789ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz.,-+()[]/%=:_λ".chars()
        {
            assert_ne!(font::glyph(c), font::glyph('\u{263A}'), "{c:?} is missing");
        }
        assert_eq!(font::glyph(' '), [0; 7]);
        assert_eq!(font::text_width("ab", 2), 22);
        let draw = |c: char, scale: usize| {
            let mut canvas = Canvas::new(12, 16);
            canvas.text(&c.to_string(), 0, 0, scale, BLACK);
            let lit: Vec<bool> = canvas.rgb.chunks(3).map(|p| p[0] == 0).collect();
            lit
        };
        // 'e' at scale 2 lights a 2×2 block per font pixel.
        let (e, rows) = (draw('e', 2), font::glyph('e'));
        let bits: u32 = rows.iter().map(|r| r.count_ones()).sum();
        assert_eq!(e.iter().filter(|&&l| l).count(), 4 * bits as usize);
        assert!(e[2 * 2 * 12 + 2] && !e[0], "row 2 of 'e' is .###.");
        // An unknown character draws the fallback box.
        let unknown = draw('\u{263A}', 1);
        let row = |y: usize| (0..5).fold(0, |b, x| b << 1 | u8::from(unknown[y * 12 + x]));
        let drawn: Vec<u8> = (0..7).map(row).collect();
        assert_eq!(drawn, [0, 0x1F, 0x11, 0x11, 0x11, 0x1F, 0]);
    }

    #[test]
    fn bad_arguments_are_errors_and_files_are_written() {
        let ok = red("a", vec![1.0, 2.0], vec![3.0, 4.0]);
        let err = |s: &[Series], o: &PlotOptions| match line_plot_png(s, o) {
            Err(RenderError::Invalid(m)) => m,
            other => panic!("expected Invalid, got {other:?}"),
        };
        assert!(err(&[], &opts(640, 480, false)).contains("no series"));
        let bad = red("b", vec![1.0], vec![]);
        assert!(err(&[ok.clone(), bad], &opts(640, 480, false)).contains("series 1"));
        for (w, h) in [(99, 480), (640, 8001), (0, 0), (usize::MAX, 100)] {
            assert!(
                err(std::slice::from_ref(&ok), &opts(w, h, false)).contains("outside 100..=8000")
            );
        }
        let path = std::env::temp_dir().join(format!("efc-io-plot-{}.png", std::process::id()));
        let curves = [
            ok.clone(),
            Series {
                color: PALETTE[1],
                marker: true,
                ..ok
            },
        ];
        write_line_plot(&path, &curves, &PlotOptions::default()).unwrap();
        assert_eq!(decode(&std::fs::read(&path).unwrap()).0, 800);
        std::fs::remove_file(&path).unwrap();
    }
}
