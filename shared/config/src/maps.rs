//! The measured aberration maps a configuration names: each `phase_map`
//! and `amplitude_map` of `[optics.aberrations]`, `[plant.aberrations]` and
//! `[plant.extra_aberrations]` is read from its FITS file (a relative
//! `file` is relative to the configuration's directory) into the map's
//! [`LoadedMap`], which efc-optics checks and resamples (its
//! [`efc_optics::measured`] says how). A file that cannot be read or is no
//! 2-D FITS image is an error naming the `file` key, the path and why.

use crate::Config;
use efc_optics::ParamError;
use efc_optics::measured::LoadedMap;
use efc_optics::params::AberrationParams;
use nalgebra::DMatrix;
use std::path::Path;
use std::sync::Arc;

/// The largest map file read [bytes] (512 MiB: a 8192 × 8192 map of 64-bit
/// floats).
pub const MAX_MAP_BYTES: u64 = 512 << 20;

/// Reads every map file `cfg` names, relative to `dir`.
pub fn read_all(cfg: &mut Config, dir: &Path) -> Result<(), ParamError> {
    let tables = [
        ("optics.aberrations", Some(&mut cfg.optics.aberrations)),
        ("plant.aberrations", cfg.plant.aberrations.as_mut()),
        (
            "plant.extra_aberrations",
            cfg.plant.extra_aberrations.as_mut(),
        ),
    ];
    for (key, table) in tables {
        if let Some(ab) = table {
            read_table(ab, key, dir)?;
        }
    }
    Ok(())
}

/// Reads the map files of one aberrations table (`key` its dotted key).
pub fn read_table(ab: &mut AberrationParams, key: &str, dir: &Path) -> Result<(), ParamError> {
    if let Some(m) = &mut ab.phase_map {
        m.loaded = Some(read(dir, &m.file, &format!("{key}.phase_map.file"))?);
    }
    if let Some(m) = &mut ab.amplitude_map {
        m.loaded = Some(read(dir, &m.file, &format!("{key}.amplitude_map.file"))?);
    }
    Ok(())
}

/// The FITS image at `dir`/`file` (`file` as it is if absolute) as a
/// matrix, row 0 the image's first row; errors under `key`.
pub fn read(dir: &Path, file: &Path, key: &str) -> Result<LoadedMap, ParamError> {
    let path = dir.join(file);
    let refuse = |why: String| ParamError::new(key, format!("{}: {why}", path.display()));
    // Only a regular file of a bounded size is read (not a device that
    // never ends, as /dev/zero).
    let meta = std::fs::metadata(&path).map_err(|e| refuse(format!("cannot read: {e}")))?;
    if !meta.is_file() {
        return Err(refuse("cannot read: not a regular file".into()));
    }
    if meta.len() > MAX_MAP_BYTES {
        return Err(refuse(format!(
            "cannot read: {} bytes, more than the {MAX_MAP_BYTES} a map file may have",
            meta.len()
        )));
    }
    let (img, _) = efc_io::fits::read(&path).map_err(|e| {
        let why = match e {
            // The I/O error names the path itself.
            efc_io::fits::FitsError::Io { source, .. } => format!("cannot read: {source}"),
            other => other.to_string(),
        };
        refuse(why)
    })?;
    let pixels = DMatrix::from_fn(img.height, img.width, |r, c| img.data[r * img.width + c]);
    Ok(LoadedMap {
        path,
        pixels: Arc::new(pixels),
    })
}
