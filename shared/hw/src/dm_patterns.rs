//! What the operator's DM tools put on the DM (`efcctl poke`, `efcctl
//! flat`): a poke of one actuator, a sinusoid across the pupil, nothing, or
//! a flat read from a FITS image of n×n heights [m]; every pattern is n²
//! heights [m], actuator k = row·n + col. A request that does not fit the DM
//! is a [`HwError::Input`].

use crate::devices::HwError;
use std::path::Path;

/// A pattern of heights on the DM.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Pattern {
    /// All zero.
    Zero,
    /// One actuator (row·n + col) at the height, the others at 0.
    Poke(usize),
    /// cos(2π (fx·x + fy·y)) times the height, (fx, fy) in cycles per pupil
    /// diameter, x and y in pupil diameters from the DM's centre.
    Sine([f64; 2]),
}

impl Pattern {
    /// The pattern `efcctl poke`'s flags ask for: `--zero`, else
    /// `--actuator K`, else `--sine FX,FY` (which must be two values).
    pub fn from_flags(
        zero: bool,
        actuator: Option<usize>,
        sine: Option<&[f64]>,
    ) -> Result<Pattern, HwError> {
        match (zero, actuator, sine) {
            (true, ..) => Ok(Pattern::Zero),
            (_, Some(k), _) => Ok(Pattern::Poke(k)),
            (_, _, Some(&[fx, fy])) => Ok(Pattern::Sine([fx, fy])),
            (_, _, Some(f)) => Err(HwError::Input(format!(
                "--sine takes FX,FY, got {} values",
                f.len()
            ))),
            _ => Err(HwError::Input(
                "poke needs --actuator K, --sine FX,FY or --zero".into(),
            )),
        }
    }
}

/// The heights [m] of `pattern` of height `height_m` [m] on an `n`×`n` DM
/// with `act_across_pupil` actuators across D.
pub fn heights(
    pattern: Pattern,
    n: usize,
    act_across_pupil: f64,
    height_m: f64,
) -> Result<Vec<f64>, HwError> {
    let nn = n * n;
    Ok(match pattern {
        Pattern::Zero => vec![0.0; nn],
        Pattern::Poke(k) if k >= nn => {
            return Err(HwError::Input(format!(
                "actuator {k} outside the {n}×{n} DM"
            )));
        }
        Pattern::Poke(k) => (0..nn)
            .map(|i| if i == k { height_m } else { 0.0 })
            .collect(),
        Pattern::Sine([fx, fy]) => {
            let c = (n as f64 - 1.0) / 2.0;
            (0..nn)
                .map(|k| {
                    let x = ((k % n) as f64 - c) / act_across_pupil;
                    let y = ((k / n) as f64 - c) / act_across_pupil;
                    height_m * (2.0 * std::f64::consts::PI * (fx * x + fy * y)).cos()
                })
                .collect()
        }
    })
}

/// Whether a height of ±`nm` [nm] is beyond the stroke `lo_nm` … `hi_nm`
/// [nm] both ways (the DM writer then clips it).
pub fn beyond_stroke(nm: f64, lo_nm: f64, hi_nm: f64) -> bool {
    nm.is_finite() && !(lo_nm..=hi_nm).contains(&nm) && !(lo_nm..=hi_nm).contains(&-nm)
}

/// The operator's warning when a height of ±`nm` [nm] is beyond the stroke
/// `lo_nm` … `hi_nm` [nm] both ways (none: within it).
pub fn stroke_note(nm: f64, lo_nm: f64, hi_nm: f64) -> Option<String> {
    beyond_stroke(nm, lo_nm, hi_nm).then(|| {
        format!(
            "--nm {nm} is beyond the DM's stroke ({lo_nm} … {hi_nm} nm, [dm] stroke_min_nm, \
             stroke_max_nm): the DM writer clips it"
        )
    })
}

/// The heights [m] of the FITS image at `path`, which must be `n`×`n`
/// (x fastest, actuator k = row·n + col).
pub fn read_flat(path: &Path, n: usize) -> Result<Vec<f64>, HwError> {
    let (img, _) =
        efc_io::fits::read(path).map_err(|e| HwError::Input(format!("{}: {e}", path.display())))?;
    if img.width != n || img.height != n {
        return Err(HwError::Input(format!(
            "{}: {}×{} image for a {n}×{n} DM",
            path.display(),
            img.width,
            img.height
        )));
    }
    Ok((0..n * n)
        .map(|k| img.get(k % n, k / n).unwrap_or(f64::NAN))
        .collect())
}

/// Plane `plane` (0 first) of a FITS cube of n×n heights [m] in its
/// primary HDU (`dm_commands.fits`: a plane per iteration), as
/// [`read_flat`] reads an image; a 2-D image is one plane. Refuses,
/// naming the file, a cube of another n×n or a plane it does not have.
pub fn read_flat_plane(path: &Path, n: usize, plane: usize) -> Result<Vec<f64>, HwError> {
    let named = |why: String| HwError::Input(format!("{}: {why}", path.display()));
    let hdus = efc_io::fits_hdus::read_hdus(path).map_err(|e| named(e.to_string()))?;
    let Some(efc_io::fits_hdus::HduData::Image(cube, _)) = hdus.first().map(|h| &h.data) else {
        return Err(named("no image in the primary HDU".into()));
    };
    let (w, h, planes) = match cube.axes[..] {
        [w, h] => (w, h, 1),
        [w, h, p] => (w, h, p),
        _ => {
            return Err(named(format!(
                "{} axes, not an image or cube",
                cube.axes.len()
            )));
        }
    };
    if w != n || h != n {
        return Err(named(format!("{w}×{h} planes for a {n}×{n} DM")));
    }
    if plane >= planes {
        return Err(named(format!(
            "no plane {plane}: {planes} plane(s), 0 to {}",
            planes - 1
        )));
    }
    Ok(cube.data[plane * n * n..(plane + 1) * n * n].to_vec())
}

/// Refuses heights that are not all finite, naming the first.
pub fn check_finite(heights: &[f64]) -> Result<(), HwError> {
    match heights.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        Some((i, v)) => Err(HwError::Input(format!("height {i} is {v}: not sent"))),
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use efc_io::fits::{Bitpix, Image};

    #[test]
    fn a_plane_of_a_cube_reads_as_that_plane_and_a_missing_one_is_refused() {
        use efc_io::fits_hdus::{Cube, Hdu, HduData, write_hdus};
        let n = 3;
        let data: Vec<f64> = (0..2 * n * n).map(|k| k as f64 * 1e-9).collect();
        let dir = std::env::temp_dir().join(format!("efc-plane-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("cube.fits");
        let cube = Cube::new(n, n, 2, data.clone()).unwrap();
        let hdu = Hdu {
            name: String::new(),
            data: HduData::Image(cube, Bitpix::F64),
            cards: Vec::new(),
        };
        write_hdus(&path, &[hdu]).unwrap();
        assert_eq!(read_flat_plane(&path, n, 1).unwrap(), data[n * n..]);
        assert_eq!(read_flat_plane(&path, n, 0).unwrap(), data[..n * n]);
        let e = read_flat_plane(&path, n, 2).unwrap_err().to_string();
        assert!(
            e.contains("no plane 2: 2 plane(s), 0 to 1") && e.contains("cube.fits"),
            "{e}"
        );
        let e = read_flat_plane(&path, 4, 0).unwrap_err().to_string();
        assert!(e.contains("3×3 planes for a 4×4 DM"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_poke_is_one_actuator_and_a_sine_is_centred() {
        let p = heights(Pattern::Poke(5), 3, 3.0, 1e-9).unwrap();
        assert_eq!(p.iter().filter(|v| **v != 0.0).count(), 1);
        assert_eq!(p[5], 1e-9);
        let e = heights(Pattern::Poke(9), 3, 3.0, 1e-9).unwrap_err();
        assert_eq!(e.to_string(), "actuator 9 outside the 3×3 DM");
        assert!(e.is_input());
        assert_eq!(heights(Pattern::Zero, 2, 2.0, 1.0).unwrap(), [0.0; 4]);
        // The centre actuator of an odd DM sits at x = y = 0: cos 0 = 1.
        let s = heights(Pattern::Sine([1.0, 0.0]), 3, 2.0, 2.0).unwrap();
        assert!((s[4] - 2.0).abs() < 1e-12);
        // Half a period along x from the centre (x = ±1/2 D): −1.
        assert!((s[3] + 2.0).abs() < 1e-12 && (s[5] + 2.0).abs() < 1e-12);
        // Rows are constant for fy = 0.
        assert!((s[0] - s[6]).abs() < 1e-12);
    }

    #[test]
    fn the_stroke_and_the_finite_check() {
        assert!(!beyond_stroke(5.0, -10.0, 10.0));
        assert!(!beyond_stroke(15.0, -20.0, 10.0));
        assert!(beyond_stroke(15.0, -10.0, 10.0));
        assert!(!beyond_stroke(f64::NAN, -10.0, 10.0));
        assert_eq!(stroke_note(5.0, -10.0, 10.0), None);
        assert_eq!(
            stroke_note(15.5, -10.0, 10.0).unwrap(),
            "--nm 15.5 is beyond the DM's stroke (-10 … 10 nm, [dm] stroke_min_nm, \
             stroke_max_nm): the DM writer clips it"
        );
        assert_eq!(
            Pattern::from_flags(true, Some(1), None).unwrap(),
            Pattern::Zero
        );
        assert_eq!(
            Pattern::from_flags(false, Some(1), None).unwrap(),
            Pattern::Poke(1)
        );
        let sine = Pattern::from_flags(false, None, Some(&[3.0, 2.0])).unwrap();
        assert_eq!(sine, Pattern::Sine([3.0, 2.0]));
        let e = Pattern::from_flags(false, None, Some(&[3.0])).unwrap_err();
        assert_eq!(e.to_string(), "--sine takes FX,FY, got 1 values");
        assert!(
            Pattern::from_flags(false, None, None)
                .unwrap_err()
                .is_input()
        );
        assert!(check_finite(&[0.0, 1.0]).is_ok());
        let e = check_finite(&[0.0, f64::NAN]).unwrap_err();
        assert_eq!(e.to_string(), "height 1 is NaN: not sent");
    }

    #[test]
    fn a_flat_is_read_in_actuator_order_and_its_size_checked() {
        let dir = std::env::temp_dir().join(format!("efc-dm-patterns-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("flat.fits");
        let img = Image {
            width: 2,
            height: 2,
            data: vec![1.0, 2.0, 3.0, 4.0],
        };
        efc_io::fits::write(&path, &img, Bitpix::F64, &[]).unwrap();
        assert_eq!(read_flat(&path, 2).unwrap(), [1.0, 2.0, 3.0, 4.0]);
        let e = read_flat(&path, 3).unwrap_err();
        assert!(
            e.is_input() && e.to_string().ends_with("2×2 image for a 3×3 DM"),
            "{e}"
        );
        let e = read_flat(&dir.join("none.fits"), 2).unwrap_err();
        assert!(e.is_input() && e.to_string().contains("none.fits"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
