//! File formats of efc.
//!
//! The wavefront-control loop produces focal-plane images (PSFs), deformable
//! mirror maps and aberration maps. This crate stores them in two forms:
//!
//! * [`fits`]: a minimal, self-contained FITS codec (primary HDU, 2-D images,
//!   `BITPIX` -32/-64 on output). Other codes of the field (HCIPy, FALCO,
//!   PROPER, astropy, ds9) read these files directly, so efc results can be
//!   compared with, or fed to, them.
//! * [`fits_hdus`]: multi-HDU FITS files (cubes, image extensions, binary
//!   tables) for the per-iteration run products.
//! * [`render`]: 8-bit RGB PNG renderings for a quick look by humans, in the
//!   same orientation a FITS viewer uses (row 0 at the bottom).
//! * [`plot`]: PNG line plots (e.g. normalized intensity versus iteration on a
//!   log axis), with a small built-in bitmap font.
//!
//! All writers are atomic: they write `<path>.tmp` and rename it onto `path`,
//! so a reader never sees a half-written file.
#![deny(missing_docs)]
#![forbid(unsafe_code)]

pub mod figure;
pub mod fits;
pub mod fits_checksum;
pub mod fits_hdus;
mod font;
pub mod plot;
pub mod render;

pub use fits::Image;

use std::{ffi::OsString, fs, io::Write, path::Path};

/// Writes `bytes` to `<path>.tmp`, syncs it and renames it onto `path`.
pub(crate) fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let mut tmp = OsString::from(path.as_os_str());
    tmp.push(".tmp");
    let tmp = Path::new(&tmp);
    let result = fs::File::create(tmp)
        .and_then(|mut f| f.write_all(bytes).and_then(|()| f.sync_all()))
        .and_then(|()| fs::rename(tmp, path));
    if result.is_err() {
        // Best effort: the original error is what the caller needs to see.
        let _ = fs::remove_file(tmp);
    }
    result
}
