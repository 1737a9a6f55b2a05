//! Conversions between the optical model's matrices and FITS images.
//!
//! Matrices are indexed `(row, col) = (y, x)` with row 0 at the smallest y;
//! a FITS image stores NAXIS1 = x fastest with its first row at the bottom,
//! so row 0 of the matrix is the FITS file's first row.

use crate::RunsError;
use efc_io::Image;
use efc_io::fits::{self, Bitpix, Card, CardValue};
use nalgebra::DMatrix;
use std::path::Path;

/// A matrix as a FITS-ordered image.
pub fn to_image(m: &DMatrix<f64>) -> Image {
    let (h, w) = (m.nrows(), m.ncols());
    let data = (0..h)
        .flat_map(|r| (0..w).map(move |c| m[(r, c)]))
        .collect();
    Image {
        width: w,
        height: h,
        data,
    }
}

/// A FITS-ordered image as a matrix.
pub fn from_image(img: &Image) -> DMatrix<f64> {
    DMatrix::from_fn(img.height, img.width, |r, c| img.data[r * img.width + c])
}

/// The map of `what` (`phase`, `amplitude`) in the FITS file at `path`, which
/// must sample the pupil grid of `n` × `n` cell-centred samples spanning D;
/// a [`RunsError::Input`] names the file and says why not.
pub fn read_pupil_map(path: &Path, what: &str, n: usize) -> Result<DMatrix<f64>, RunsError> {
    let (img, _) = fits::read(path)
        .map_err(|e| RunsError::Input(format!("{what} map {}: {e}", path.display())))?;
    if img.width != n || img.height != n {
        return Err(RunsError::Input(format!(
            "{what} map {} is {}×{} (width×height) but optics.pupil_samples is {n}: \
             the map must sample the pupil grid, {n}×{n} cell-centred samples spanning D",
            path.display(),
            img.width,
            img.height
        )));
    }
    Ok(from_image(&img))
}

/// Write `m` as a 64-bit float FITS image with header `cards`.
pub fn write_fits(path: &Path, m: &DMatrix<f64>, cards: &[Card]) -> Result<(), fits::FitsError> {
    fits::write(path, &to_image(m), Bitpix::F64, cards)
}

/// A header card (convenience).
pub fn card(key: &str, value: CardValue, comment: &str) -> Card {
    Card::new(key, value, comment)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_matrix_round_trips_through_the_fits_order() {
        let m = DMatrix::from_fn(2, 3, |r, c| (10 * r + c) as f64);
        let img = to_image(&m);
        assert_eq!((img.width, img.height), (3, 2));
        // Row 0 (smallest y) first, x fastest.
        assert_eq!(img.data, [0.0, 1.0, 2.0, 10.0, 11.0, 12.0]);
        assert_eq!(from_image(&img), m);
        let dir = std::env::temp_dir().join(format!("efc-maps-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("m.fits");
        write_fits(&path, &m, &[]).unwrap();
        let e = read_pupil_map(&path, "phase", 3).unwrap_err();
        assert!(e.is_input() && e.to_string().contains("3×2"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
