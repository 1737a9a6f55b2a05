//! Quick-look figures of images: the image as [`crate::render`] draws it
//! (colours, markers, upscaling, row 0 at the bottom), framed, with
//! labelled axes in physical units (e.g. λ0/D) and a colorbar labelled in
//! the image's unit. Text uses the 5×7 bitmap font of the line plots
//! (ASCII: "lam0/D" for λ0/D).

use crate::fits::Image;
use crate::font;
use crate::plot::Axis;
use crate::render::{Colormap, Marker, RenderError, Scale, encode_rgb, render_rgb};
use std::path::Path;

/// The physical axes of an image: pixel (c, r) centred at
/// (`origin[0]` + c · `step`, `origin[1]` + r · `step`) [`label` units].
#[derive(Debug, Clone, PartialEq)]
pub struct ImageAxes {
    /// Value at the centre of pixel (0, 0), x then y [unit].
    pub origin: [f64; 2],
    /// Pixel pitch [unit per pixel].
    pub step: f64,
    /// Both axes' label, e.g. "x [lam0/D]" / "y [lam0/D]" from "lam0/D".
    pub unit: String,
}

/// What a figure shows besides the image.
#[derive(Debug, Clone, PartialEq)]
pub struct FigureSpec<'a> {
    /// Value → colour position.
    pub scale: Scale,
    /// Colours.
    pub cmap: Colormap,
    /// Circles over the image (image pixels).
    pub markers: &'a [Marker],
    /// Screen pixels per image pixel.
    pub upscale: usize,
    /// The axes; None: pixel indices.
    pub axes: Option<ImageAxes>,
    /// The colorbar's label (the image's unit), above it.
    pub bar_label: &'a str,
}

/// Font scale of the labels (10 × 14 pixel glyphs).
const S: usize = 2;
const TICK: i64 = 5;
const BAR_W: i64 = 18;
const GAP: i64 = 16;
const BLACK: [u8; 3] = [0, 0, 0];

/// The layout of a figure: the image's top-left corner and size, the
/// colorbar's left edge, the canvas size [pixels].
#[derive(Debug, Clone, Copy, PartialEq)]
struct Layout {
    x0: i64,
    y0: i64,
    w: i64,
    h: i64,
    bar_x: i64,
    width: usize,
    height: usize,
}

/// Renders `image` as a PNG figure (see the module doc). Fails as
/// [`crate::render::render_png`] does, or on a non-finite or zero axis step.
pub fn render_figure(image: &Image, spec: &FigureSpec<'_>) -> Result<Vec<u8>, RenderError> {
    let (rgb, w, h) = render_rgb(image, spec.scale, spec.cmap, spec.markers, spec.upscale)?;
    let axes = spec.axes.clone().unwrap_or(ImageAxes {
        origin: [0.0, 0.0],
        step: 1.0,
        unit: "pixel".into(),
    });
    if !(axes.step.is_finite() && axes.step != 0.0 && axes.origin.iter().all(|v| v.is_finite())) {
        return Err(RenderError::Invalid(
            "axis step and origin must be finite, the step non-zero".into(),
        ));
    }
    let u = spec.upscale as f64;
    let range = |o: f64, n: usize| {
        let (a, b) = (o - 0.5 * axes.step, o + (n as f64 - 0.5) * axes.step);
        (a.min(b), a.max(b))
    };
    let (xl, xh) = range(axes.origin[0], image.width);
    let (yl, yh) = range(axes.origin[1], image.height);
    let (xa, ya) = (Axis::linear(xl, xh, 5), Axis::linear(yl, yh, 5));
    let bar = bar_axis(spec.scale);
    let label_w = |a: &Axis| {
        (a.ticks.iter())
            .filter_map(|t| t.1.as_deref())
            .map(|l| font::text_width(l, S))
            .max()
            .unwrap_or(0) as i64
    };
    let glyph_h = (font::GLYPH_H * S) as i64;
    let l = Layout {
        x0: 2 * GAP + glyph_h + label_w(&ya) + TICK,
        y0: GAP + glyph_h + 8,
        w: w as i64,
        h: h as i64,
        bar_x: 0,
        width: 0,
        height: 0,
    };
    let bar_x = l.x0 + l.w + GAP;
    let width = bar_x
        + BAR_W
        + TICK
        + 4
        + label_w(&bar).max(font::text_width(spec.bar_label, S) as i64 - BAR_W)
        + GAP;
    let height = l.y0 + l.h + TICK + 4 + 2 * glyph_h + 2 * GAP;
    let l = Layout {
        bar_x,
        width: width as usize,
        height: height as usize,
        ..l
    };
    let mut c = Canvas::new(l.width, l.height);
    // The image, then its frame.
    for row in 0..h {
        let from = row * w * 3;
        let to = ((l.y0 as usize + row) * l.width + l.x0 as usize) * 3;
        c.rgb[to..to + w * 3].copy_from_slice(&rgb[from..from + w * 3]);
    }
    c.frame([l.x0 - 1, l.y0 - 1, l.x0 + l.w, l.y0 + l.h]);
    // x ticks below, y ticks to the left, at the pixel centres' positions.
    let px = |v: f64, o: f64| ((v - o) / axes.step + 0.5) * u;
    for (v, label) in &xa.ticks {
        let x = l.x0 + px(*v, axes.origin[0]).round() as i64;
        c.fill([x, l.y0 + l.h, x, l.y0 + l.h + TICK], BLACK);
        if let Some(t) = label {
            let tw = font::text_width(t, S) as i64;
            c.text(t, x - tw / 2, l.y0 + l.h + TICK + 4);
        }
    }
    for (v, label) in &ya.ticks {
        let y = l.y0 + l.h - px(*v, axes.origin[1]).round() as i64;
        c.fill([l.x0 - 1 - TICK, y, l.x0 - 1, y], BLACK);
        if let Some(t) = label {
            let tw = font::text_width(t, S) as i64;
            c.text(t, l.x0 - 1 - TICK - 4 - tw, y - glyph_h / 2);
        }
    }
    let xlabel = format!("x [{}]", axes.unit);
    let xw = font::text_width(&xlabel, S) as i64;
    c.text(
        &xlabel,
        l.x0 + l.w / 2 - xw / 2,
        l.y0 + l.h + TICK + 4 + glyph_h + GAP / 2,
    );
    c.text(&format!("y [{}]", axes.unit), GAP / 2, GAP / 2);
    // The colorbar: t = 0 at the bottom to 1 at the top, with its ticks.
    for y in 0..l.h {
        let t = (l.h - 1 - y) as f64 / (l.h - 1).max(1) as f64;
        c.fill(
            [l.bar_x, l.y0 + y, l.bar_x + BAR_W - 1, l.y0 + y],
            spec.cmap.rgb(t),
        );
    }
    c.frame([l.bar_x - 1, l.y0 - 1, l.bar_x + BAR_W, l.y0 + l.h]);
    for (v, label) in &bar.ticks {
        let t = (v - bar.lo) / (bar.hi - bar.lo);
        let y = l.y0 + l.h - 1 - (t * (l.h - 1) as f64).round() as i64;
        c.fill([l.bar_x + BAR_W, y, l.bar_x + BAR_W + TICK, y], BLACK);
        if let Some(t) = label {
            c.text(t, l.bar_x + BAR_W + TICK + 4, y - glyph_h / 2);
        }
    }
    c.text(spec.bar_label, l.bar_x, l.y0 - glyph_h - 6);
    encode_rgb(&c.rgb, l.width, l.height)
}

/// Renders ([`render_figure`]) and writes a PNG file atomically.
pub fn write_figure(path: &Path, image: &Image, spec: &FigureSpec<'_>) -> Result<(), RenderError> {
    let bytes = render_figure(image, spec)?;
    crate::write_atomic(path, &bytes).map_err(|source| RenderError::Io {
        path: path.into(),
        source,
    })
}

/// The colorbar's axis of `scale`: decades (labels 1e-k) for a log scale.
fn bar_axis(scale: Scale) -> Axis {
    match scale {
        Scale::Log10 { min, max } => Axis::log(min, max, 8),
        Scale::Linear { min, max } => Axis::linear(min, max, 5),
        Scale::SymmetricLinear { max_abs } => Axis::linear(-max_abs, max_abs, 5),
    }
}

/// A white RGB canvas, y down.
struct Canvas {
    w: usize,
    h: usize,
    rgb: Vec<u8>,
}

impl Canvas {
    fn new(w: usize, h: usize) -> Canvas {
        Canvas {
            w,
            h,
            rgb: vec![255; w * h * 3],
        }
    }

    /// Fills the inclusive rectangle [x0, y0, x1, y1] (clipped).
    fn fill(&mut self, [x0, y0, x1, y1]: [i64; 4], c: [u8; 3]) {
        let (w, h) = (self.w as i64, self.h as i64);
        for y in y0.max(0)..=y1.min(h - 1) {
            for x in x0.max(0)..=x1.min(w - 1) {
                let p = (y * w + x) as usize * 3;
                self.rgb[p..p + 3].copy_from_slice(&c);
            }
        }
    }

    /// A 1-pixel black outline of the inclusive rectangle.
    fn frame(&mut self, [x0, y0, x1, y1]: [i64; 4]) {
        for r in [
            [x0, y0, x1, y0],
            [x0, y1, x1, y1],
            [x0, y0, x0, y1],
            [x1, y0, x1, y1],
        ] {
            self.fill(r, BLACK);
        }
    }

    /// Black `text` with its top-left corner at (x, y).
    fn text(&mut self, text: &str, x: i64, y: i64) {
        let s = S as i64;
        font::for_each_dot(text, x, y, S, |x, y| {
            self.fill([x, y, x + s - 1, y + s - 1], BLACK)
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    struct Png {
        w: usize,
        rgb: Vec<u8>,
    }

    fn decode(bytes: &[u8]) -> Png {
        let mut r = png::Decoder::new(std::io::Cursor::new(bytes))
            .read_info()
            .unwrap();
        let mut buf = vec![0; r.output_buffer_size().unwrap()];
        let info = r.next_frame(&mut buf).unwrap();
        buf.truncate(info.buffer_size());
        Png {
            w: info.width as usize,
            rgb: buf,
        }
    }

    impl Png {
        fn at(&self, x: usize, y: usize) -> [u8; 3] {
            let p = (y * self.w + x) * 3;
            [self.rgb[p], self.rgb[p + 1], self.rgb[p + 2]]
        }
    }

    fn ramp() -> Image {
        let (w, h) = (16, 12);
        Image::new(
            w,
            h,
            (0..w * h)
                .map(|i| (i % w) as f64 / (w - 1) as f64)
                .collect(),
        )
        .unwrap()
    }

    /// `img` as [`spec`] renders it, before the figure is laid out.
    fn rendered(img: &Image) -> (Vec<u8>, usize, usize) {
        let lin = Scale::Linear { min: 0.0, max: 1.0 };
        render_rgb(img, lin, Colormap::Inferno, &[], 4).unwrap()
    }

    fn spec(axes: Option<ImageAxes>) -> FigureSpec<'static> {
        FigureSpec {
            scale: Scale::Linear { min: 0.0, max: 1.0 },
            cmap: Colormap::Inferno,
            markers: &[],
            upscale: 4,
            axes,
            bar_label: "NI",
        }
    }

    /// Finds the image inside the figure: the block of the upscaled image's
    /// pixels, bit for bit where `render_rgb` put them.
    fn image_origin(fig: &Png, img: &[u8], w: usize) -> (usize, usize) {
        let first = [img[0], img[1], img[2]];
        for y in 0..fig.rgb.len() / 3 / fig.w {
            for x in 0..fig.w {
                if fig.at(x, y) == first
                    && (0..w)
                        .all(|k| fig.at(x + k, y) == [img[3 * k], img[3 * k + 1], img[3 * k + 2]])
                {
                    return (x, y);
                }
            }
        }
        panic!("the image is not in the figure");
    }

    #[test]
    fn the_image_is_in_the_figure_as_rendered_with_its_colorbar() {
        let img = ramp();
        let (rgb, w, h) = rendered(&img);
        let fig = decode(&render_figure(&img, &spec(None)).unwrap());
        let (x0, y0) = image_origin(&fig, &rgb, w);
        for y in 0..h {
            for x in 0..w {
                let p = (y * w + x) * 3;
                assert_eq!(fig.at(x0 + x, y0 + y), [rgb[p], rgb[p + 1], rgb[p + 2]]);
            }
        }
        // The colorbar right of the image: the bottom colour at its bottom
        // row, the top colour at its top row.
        let bar_x = x0 + w + GAP as usize + BAR_W as usize / 2;
        assert_eq!(fig.at(bar_x, y0 + h - 1), Colormap::Inferno.rgb(0.0));
        assert_eq!(fig.at(bar_x, y0), Colormap::Inferno.rgb(1.0));
    }

    /// With axes centred on the image (origin −(n−1)/2 · step), the x tick
    /// at 0 sits below the image's middle: at the centre between columns
    /// 7 and 8 of 16 (× upscale 4: 32 pixels from the image's left edge).
    #[test]
    fn ticks_sit_at_their_values() {
        let img = ramp();
        let step = 0.25;
        let axes = ImageAxes {
            origin: [-7.5 * step, -5.5 * step],
            step,
            unit: "lam0/D".into(),
        };
        let (rgb, w, h) = rendered(&img);
        let fig = decode(&render_figure(&img, &spec(Some(axes))).unwrap());
        let (x0, y0) = image_origin(&fig, &rgb, w);
        // Below the frame (at y0 + h), the tick mark's pixels are black at
        // x0 + 32 and white beside it.
        let below = y0 + h + 2;
        assert_eq!(fig.at(x0 + 32, below), BLACK);
        assert_eq!(fig.at(x0 + 30, below), [255, 255, 255]);
        // y: 0 at 24 pixels above the image's bottom edge.
        let left = x0 - 3;
        assert_eq!(fig.at(left, y0 + h - 24), BLACK);
        assert_eq!(fig.at(left, y0 + h - 22), [255, 255, 255]);
    }

    #[test]
    fn a_bad_axis_is_refused() {
        let axes = ImageAxes {
            origin: [0.0, f64::NAN],
            step: 1.0,
            unit: "x".into(),
        };
        assert!(render_figure(&ramp(), &spec(Some(axes))).is_err());
        let zero = ImageAxes {
            origin: [0.0, 0.0],
            step: 0.0,
            unit: "x".into(),
        };
        assert!(render_figure(&ramp(), &spec(Some(zero))).is_err());
    }
}
