//! Quick-look PNG renderings of images (PSFs, DM maps, aberration maps).
//!
//! Orientation is that of a FITS viewer: image row 0 is the bottom row of the
//! PNG (y up), column 0 the left column.

use crate::fits::Image;
use std::path::{Path, PathBuf};

/// Colour of non-finite pixels.
pub const NAN_GREY: [u8; 3] = [128, 128, 128];
/// Colour of marker outlines.
pub const MARKER_CYAN: [u8; 3] = [0, 255, 255];
/// Largest PNG rendered, in pixels (after upscaling).
pub const MAX_PIXELS: usize = 1 << 26;

/// Errors of PNG rendering.
#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    /// Bad arguments: inconsistent or empty image, bad scale, zero upscale.
    #[error("cannot render: {0}")]
    Invalid(String),
    /// The PNG encoder failed.
    #[error("PNG encoding failed: {0}")]
    Png(#[from] png::EncodingError),
    /// Writing the file failed.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file concerned.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
}

/// Mapping of pixel values onto the colour map; values outside clamp.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Scale {
    /// Logarithmic: `min` and `max` are **decades** (log10 of the value), e.g.
    /// from [`auto_log_range`]. Values ≤ 0 get the bottom colour.
    Log10 {
        /// log10 of the value drawn with the bottom colour.
        min: f64,
        /// log10 of the value drawn with the top colour.
        max: f64,
    },
    /// Linear from `min` (bottom colour) to `max` (top colour).
    Linear {
        /// Value drawn with the bottom colour.
        min: f64,
        /// Value drawn with the top colour.
        max: f64,
    },
    /// Linear from `-max_abs` to `max_abs`, zero in the middle (for
    /// [`Colormap::Diverging`] and signed maps such as DM strokes).
    SymmetricLinear {
        /// Magnitude drawn with the extreme colours.
        max_abs: f64,
    },
}

impl Scale {
    /// Position in [0, 1] of the finite value `v`.
    fn level(self, v: f64) -> f64 {
        let t = match self {
            Scale::Log10 { .. } if v <= 0.0 => 0.0,
            Scale::Log10 { min, max } => (v.log10() - min) / (max - min),
            Scale::Linear { min, max } => (v - min) / (max - min),
            Scale::SymmetricLinear { max_abs } => (v + max_abs) / (2.0 * max_abs),
        };
        t.clamp(0.0, 1.0)
    }
}

/// Colour map (the `colorous` crate's, after matplotlib and ColorBrewer).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Colormap {
    /// Perceptually uniform dark → bright: matplotlib's inferno.
    Inferno,
    /// Blue → white → red: ColorBrewer's RdBu, reversed (low values blue).
    Diverging,
}

impl Colormap {
    /// Colour at `t` in [0, 1] (clamped).
    pub fn rgb(self, t: f64) -> [u8; 3] {
        let t = t.clamp(0.0, 1.0);
        let c = match self {
            Colormap::Inferno => colorous::INFERNO.eval_continuous(t),
            Colormap::Diverging => colorous::RED_BLUE.eval_continuous(1.0 - t),
        };
        [c.r, c.g, c.b]
    }
}

/// A circle drawn over the image, in image pixel coordinates: `x` = column,
/// `y` = row; the centre of pixel (c, r) is at (c, r). `radius` is in image
/// pixels. Markers with non-finite or negative fields are not drawn.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Marker {
    /// Column of the centre.
    pub x: f64,
    /// Row of the centre.
    pub y: f64,
    /// Radius in image pixels.
    pub radius: f64,
}

/// Renders `image` as an 8-bit RGB PNG of `width * upscale` × `height *
/// upscale` pixels, row 0 at the bottom. Non-finite values are drawn in
/// [`NAN_GREY`]; markers are 1-pixel circles in [`MARKER_CYAN`] drawn at the
/// upscaled resolution. Fails on an inconsistent or empty image, an empty
/// or non-finite scale range, `upscale == 0` or more than [`MAX_PIXELS`].
pub fn render_png(
    image: &Image,
    scale: Scale,
    cmap: Colormap,
    markers: &[Marker],
    upscale: usize,
) -> Result<Vec<u8>, RenderError> {
    let (rgb, w, h) = render_rgb(image, scale, cmap, markers, upscale)?;
    encode_rgb(&rgb, w, h)
}

/// 8-bit RGB `rgb` of `w` × `h` pixels (top row first) as a PNG.
pub(crate) fn encode_rgb(rgb: &[u8], w: usize, h: usize) -> Result<Vec<u8>, RenderError> {
    let (Ok(w32), Ok(h32)) = (u32::try_from(w), u32::try_from(h)) else {
        return Err(RenderError::Invalid("image too large".into()));
    };
    let mut out = Vec::new();
    let mut encoder = png::Encoder::new(&mut out, w32, h32);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder.write_header()?;
    writer.write_image_data(rgb)?;
    writer.finish()?;
    Ok(out)
}

/// [`render_png`]'s pixels before encoding: (RGB top row first, width,
/// height) [pixels].
pub(crate) fn render_rgb(
    image: &Image,
    scale: Scale,
    cmap: Colormap,
    markers: &[Marker],
    upscale: usize,
) -> Result<(Vec<u8>, usize, usize), RenderError> {
    let invalid = |s: &str| Err(RenderError::Invalid(s.into()));
    if let Err(e) = image.check() {
        return invalid(&e.to_string());
    }
    let ok = match scale {
        Scale::Log10 { min, max } | Scale::Linear { min, max } => {
            max > min && (max - min).is_finite()
        }
        Scale::SymmetricLinear { max_abs } => max_abs > 0.0 && (2.0 * max_abs).is_finite(),
    };
    if !ok {
        return invalid("scale range must be finite and non-empty");
    }
    if upscale == 0 || image.width == 0 || image.height == 0 {
        return invalid("image and upscale must be non-zero");
    }
    let (w, h) = (
        image.width.saturating_mul(upscale),
        image.height.saturating_mul(upscale),
    );
    let n = w.saturating_mul(h);
    if n > MAX_PIXELS || u32::try_from(w).is_err() || u32::try_from(h).is_err() {
        return invalid("upscaled image larger than MAX_PIXELS");
    }
    let mut rgb = vec![0u8; n * 3];
    // (x, y) in upscaled pixels, y up; the PNG stores the top row first.
    let mut put = |x: usize, y: usize, c: [u8; 3]| {
        let p = ((h - 1 - y) * w + x) * 3;
        rgb[p..p + 3].copy_from_slice(&c);
    };
    for (i, &v) in image.data.iter().enumerate() {
        let finite = v.is_finite();
        let c = if finite {
            cmap.rgb(scale.level(v))
        } else {
            NAN_GREY
        };
        let (col, row) = (i % image.width, i / image.width);
        for y in row * upscale..(row + 1) * upscale {
            for x in col * upscale..(col + 1) * upscale {
                put(x, y, c);
            }
        }
    }
    let u = upscale as f64;
    for m in markers {
        if !(m.x.is_finite() && m.y.is_finite() && m.radius.is_finite() && m.radius >= 0.0) {
            continue;
        }
        // Centre of upscaled pixel X is at X; image pixel c covers c*u..(c+1)*u.
        let (cx, cy, r) = ((m.x + 0.5) * u - 0.5, (m.y + 0.5) * u - 0.5, m.radius * u);
        // Float-to-int casts saturate, so these ranges are always in bounds.
        let range = |c: f64, n: usize| (c - r - 1.0) as usize..=((c + r + 1.0) as usize).min(n - 1);
        for y in range(cy, h) {
            for x in range(cx, w) {
                let d = (x as f64 - cx).hypot(y as f64 - cy);
                if (d - r).abs() <= 0.5 {
                    put(x, y, MARKER_CYAN);
                }
            }
        }
    }
    Ok((rgb, w, h))
}

/// Renders (see [`render_png`]) and writes a PNG file atomically (via
/// `<path>.tmp`, renamed onto `path`).
pub fn write_png(
    path: &Path,
    image: &Image,
    scale: Scale,
    cmap: Colormap,
    markers: &[Marker],
    upscale: usize,
) -> Result<(), RenderError> {
    let bytes = render_png(image, scale, cmap, markers, upscale)?;
    crate::write_atomic(path, &bytes).map_err(|source| RenderError::Io {
        path: path.into(),
        source,
    })
}

/// `(log10(max) - decades, log10(max))` over the finite positive values of
/// `image`, for [`Scale::Log10`]. With no such value, `max` is taken as 1.
pub fn auto_log_range(image: &Image, decades: f64) -> (f64, f64) {
    let positive = image
        .data
        .iter()
        .copied()
        .filter(|v| v.is_finite() && *v > 0.0);
    let max = positive.fold(0.0, f64::max);
    let top = if max > 0.0 { max.log10() } else { 0.0 };
    (top - decades, top)
}

#[cfg(test)]
mod tests {
    use super::*;

    const LIN: Scale = Scale::Linear { min: 0.0, max: 1.0 };

    /// A decoded PNG: width, height, RGB bytes with the top row first.
    struct Png(usize, usize, Vec<u8>);

    impl Png {
        fn decode(bytes: &[u8]) -> Png {
            let decoder = png::Decoder::new(std::io::Cursor::new(bytes));
            let mut reader = decoder.read_info().unwrap();
            let mut buf = vec![0; reader.output_buffer_size().unwrap()];
            let info = reader.next_frame(&mut buf).unwrap();
            assert_eq!(info.color_type, png::ColorType::Rgb);
            assert_eq!(info.bit_depth, png::BitDepth::Eight);
            Png(info.width as usize, info.height as usize, buf)
        }

        /// The colour at PNG column `col`, counting rows from the **bottom**.
        fn at(&self, col: usize, row_from_bottom: usize) -> [u8; 3] {
            let p = ((self.1 - 1 - row_from_bottom) * self.0 + col) * 3;
            [self.2[p], self.2[p + 1], self.2[p + 2]]
        }
    }

    fn render(image: &Image, scale: Scale, cmap: Colormap, m: &[Marker], up: usize) -> Png {
        Png::decode(&render_png(image, scale, cmap, m, up).unwrap())
    }

    /// The colour maps against matplotlib's tables (`inferno` at 0, 0.5, 1:
    /// its `_inferno_data` rows 0, 128, 255 × 255) and ColorBrewer's RdBu
    /// ends (blue 5, 48, 97; red 103, 0, 31), to ±3 levels (the crate
    /// interpolates its own control points); RdBu's centre is near white
    /// (every channel ≥ 235: d3's smooth interpolation of it gives 241, 239,
    /// 237, not ColorBrewer's 247, 247, 247).
    #[test]
    fn colour_maps_are_matplotlibs_and_colorbrewers() {
        let close = |a: [u8; 3], b: [u8; 3]| a.iter().zip(b).all(|(x, y)| x.abs_diff(y) <= 3);
        for (t, want) in [
            (0.0, [0, 0, 4]),
            (0.5, [188, 55, 84]),
            (1.0, [252, 255, 164]),
        ] {
            let got = Colormap::Inferno.rgb(t);
            assert!(
                close(got, want),
                "inferno({t}) {got:?}, matplotlib {want:?}"
            );
        }
        for (t, want) in [(0.0, [5, 48, 97]), (1.0, [103, 0, 31])] {
            let got = Colormap::Diverging.rgb(t);
            assert!(close(got, want), "diverging({t}) {got:?}, RdBu {want:?}");
        }
        let mid = Colormap::Diverging.rgb(0.5);
        assert!(mid.iter().all(|&c| c >= 235), "diverging(0.5) {mid:?}");
    }

    #[test]
    fn size_orientation_and_extreme_colours() {
        // 4x3 image: pixel (0, 0) is the max, everything else the min.
        let mut data = vec![0.0; 12];
        data[0] = 1.0;
        let png = render(
            &Image::new(4, 3, data).unwrap(),
            LIN,
            Colormap::Inferno,
            &[],
            2,
        );
        assert_eq!((png.0, png.1), (8, 6));
        for (col, row) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
            assert_eq!(
                png.at(col, row),
                Colormap::Inferno.rgb(1.0),
                "bottom-left block"
            );
        }
        for (col, row) in [(0, 5), (2, 0), (7, 2), (7, 5)] {
            assert_eq!(png.at(col, row), Colormap::Inferno.rgb(0.0));
        }
    }

    #[test]
    fn scales_clamp_and_nan_is_grey() {
        let image = Image::new(5, 1, vec![-1.0, 1e-9, 1e3, f64::NAN, f64::INFINITY]).unwrap();
        let log = Scale::Log10 {
            min: -6.0,
            max: 2.0,
        };
        let png = render(&image, log, Colormap::Inferno, &[], 1);
        let got: Vec<_> = (0..5).map(|c| png.at(c, 0)).collect();
        assert_eq!(
            got,
            [
                Colormap::Inferno.rgb(0.0),
                Colormap::Inferno.rgb(0.0),
                Colormap::Inferno.rgb(1.0),
                NAN_GREY,
                NAN_GREY
            ]
        );
        let signed = Image::new(3, 1, vec![-5.0, 0.0, 2.0]).unwrap();
        let sym = Scale::SymmetricLinear { max_abs: 2.0 };
        let png = render(&signed, sym, Colormap::Diverging, &[], 1);
        let got: Vec<_> = (0..3).map(|c| png.at(c, 0)).collect();
        assert_eq!(got, [0.0, 0.5, 1.0].map(|t| Colormap::Diverging.rgb(t)));
    }

    #[test]
    fn marker_is_drawn_at_upscaled_position() {
        let image = Image::new(10, 8, vec![0.0; 80]).unwrap();
        let marker = |x, y, radius| Marker { x, y, radius };
        let markers = [
            marker(5.0, 3.0, 2.0),
            marker(f64::NAN, 0.0, 1.0),
            marker(-1e300, 1e300, 1e300),
        ];
        let png = render(&image, LIN, Colormap::Inferno, &markers, 3);
        // Centre of image pixel (5, 3) is upscaled pixel (16, 10); radius 6.
        assert_eq!(png.at(22, 10), MARKER_CYAN);
        assert_eq!(png.at(16, 16), MARKER_CYAN);
        assert_eq!(png.at(16, 10), Colormap::Inferno.rgb(0.0));
        assert_eq!(png.at(16, 5), Colormap::Inferno.rgb(0.0)); // inside the ring
        let cyan = png.2.chunks(3).filter(|c| *c == MARKER_CYAN).count();
        assert!((20..60).contains(&cyan), "{cyan} marker pixels");
    }

    #[test]
    fn bad_arguments_are_errors_and_files_are_written() {
        let image = Image::new(2, 2, vec![1.0, 10.0, 100.0, 0.5]).unwrap();
        let fails =
            |im: &Image, scale, up| render_png(im, scale, Colormap::Inferno, &[], up).is_err();
        assert!(fails(&image, LIN, 0));
        assert!(fails(&image, LIN, usize::MAX));
        assert!(fails(&image, Scale::Linear { min: 1.0, max: 1.0 }, 1));
        assert!(fails(
            &image,
            Scale::SymmetricLinear { max_abs: f64::NAN },
            1
        ));
        assert!(fails(
            &Image {
                width: 3,
                height: 3,
                data: vec![]
            },
            LIN,
            1
        ));
        assert_eq!(auto_log_range(&image, 3.0), (-1.0, 2.0));
        let blank = Image::new(1, 1, vec![f64::NAN]).unwrap();
        assert_eq!(auto_log_range(&blank, 2.0), (-2.0, 0.0));
        let path = std::env::temp_dir().join(format!("efc-io-render-{}.png", std::process::id()));
        let (min, max) = auto_log_range(&image, 3.0);
        write_png(
            &path,
            &image,
            Scale::Log10 { min, max },
            Colormap::Inferno,
            &[],
            4,
        )
        .unwrap();
        assert_eq!(Png::decode(&std::fs::read(&path).unwrap()).0, 8);
        std::fs::remove_file(&path).unwrap();
    }
}
