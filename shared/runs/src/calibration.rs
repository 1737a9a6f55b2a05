//! `efcctl calibrate`'s file: the model Jacobian of the fibxel at the flat
//! DM ([`jacobian`]), written as the JSON file the controller loads as
//! `[control] jacobian_file` ([`write`]).

use crate::RunsError;
use efc_config::{BandKind, Config};
use efc_optics::C64;
use efc_wfsc::engine::LoopModel;
use efc_wfsc::jacobian_file::JacobianFile;
use efc_wfsc::sim::Mode;
use nalgebra::DVector;
use std::path::Path;

/// The fiber-mode Jacobian of `cfg`'s model over `[bands.mono]` at the
/// flat DM, with its provenance (a band or model the configuration cannot
/// build is a [`RunsError::Input`]).
pub fn jacobian(cfg: &Config) -> Result<JacobianFile, RunsError> {
    let input = |e: &dyn std::fmt::Display| RunsError::Input(e.to_string());
    let band = cfg.band(BandKind::Mono).map_err(|e| input(&e))?;
    let model =
        LoopModel::new(&cfg.optics, &band, &cfg.control, Mode::Fiber).map_err(|e| input(&e))?;
    let lin = model
        .linearize(&DVector::zeros(model.bench().dm().n_actuators()))
        .map_err(|e| RunsError::Failed(crate::chain(&e)))?;
    let optics =
        serde_json::to_string(&cfg.optics).map_err(|e| RunsError::Failed(e.to_string()))?;
    let g = LoopModel::stacked(&lin);
    Ok(JacobianFile::new(&model, &g, &cfg.bench.name, &optics))
}

/// Writes `file` as JSON at `path`.
pub fn write(path: &Path, file: &JacobianFile) -> Result<(), RunsError> {
    let text = serde_json::to_string(file).map_err(|e| RunsError::Failed(e.to_string()))?;
    std::fs::write(path, text).map_err(RunsError::io(format!("writing {}", path.display())))
}

/// The Jacobian of `file` as NumPy's `.npy` bytes: complex128, shape
/// (rows, controlled actuators), C order [√power / m] — what
/// `numpy.load` gives a Python user (the JSON keeps the provenance).
pub fn npy(file: &JacobianFile) -> Result<Vec<u8>, RunsError> {
    let cols = file.controlled.len();
    let n = file.rows * cols;
    if file.re.len() != n || file.im.len() != n {
        return Err(RunsError::Input(format!(
            "a {}×{cols} Jacobian with {} real and {} imaginary parts",
            file.rows,
            file.re.len(),
            file.im.len()
        )));
    }
    let values = file
        .re
        .iter()
        .zip(&file.im)
        .map(|(re, im)| C64::new(*re, *im));
    npy_matrix(file.rows, cols, values)
}

/// The `rows` × `cols` complex matrix of `values` (row by row) as NumPy's
/// `.npy` bytes: complex128, C order.
pub fn npy_matrix(
    rows: usize,
    cols: usize,
    values: impl Iterator<Item = C64>,
) -> Result<Vec<u8>, RunsError> {
    use npyz::WriterBuilder;
    let fail = |e: std::io::Error| RunsError::Failed(format!("encoding the .npy: {e}"));
    let mut buf = Vec::new();
    let mut w = npyz::WriteOptions::new()
        .default_dtype()
        .shape(&[rows as u64, cols as u64])
        .writer(&mut buf)
        .begin_nd()
        .map_err(fail)?;
    for v in values {
        w.push(&v).map_err(fail)?;
    }
    w.finish().map_err(fail)?;
    Ok(buf)
}

/// Writes [`npy`] of `file` at `path`.
pub fn write_npy(path: &Path, file: &JacobianFile) -> Result<(), RunsError> {
    std::fs::write(path, npy(file)?).map_err(RunsError::io(format!("writing {}", path.display())))
}

#[cfg(test)]
mod tests {
    use super::*;
    use efc_wfsc::jacobian_file::JACOBIAN_FILE_VERSION;

    /// The `.npy` reads back (npyz's reader, which parses NumPy's header)
    /// as complex128 of the file's shape with its values bit for bit; a
    /// file of the wrong size is refused.
    #[test]
    fn the_npy_is_the_jacobian() {
        let mut file = JacobianFile {
            version: JACOBIAN_FILE_VERSION,
            bench: "b".into(),
            optics_digest: "0".into(),
            n_act: 2,
            controlled: vec![0, 1, 3],
            wavelengths_m: vec![650e-9],
            rows: 2,
            re: vec![1.0, -2.5, 3.0, 1e-300, 0.0, 7.0],
            im: vec![0.5, 0.0, -1.0, 2.0, -0.0, f64::MIN_POSITIVE],
        };
        let bytes = npy(&file).unwrap();
        let r = npyz::NpyFile::new(&bytes[..]).unwrap();
        assert_eq!(r.shape(), &[2, 3]);
        assert_eq!(r.order(), npyz::Order::C);
        assert_eq!(r.dtype().descr(), "'<c16'");
        let v: Vec<nalgebra::Complex<f64>> = r.into_vec().unwrap();
        for (k, z) in v.iter().enumerate() {
            assert_eq!(z.re.to_bits(), file.re[k].to_bits());
            assert_eq!(z.im.to_bits(), file.im[k].to_bits());
        }
        file.im.pop();
        assert!(npy(&file).is_err());
    }

    #[test]
    fn the_file_is_read_back_as_written() {
        let file = JacobianFile {
            version: JACOBIAN_FILE_VERSION,
            bench: "b".into(),
            optics_digest: "0".into(),
            n_act: 2,
            controlled: vec![0, 3],
            wavelengths_m: vec![650e-9],
            rows: 1,
            re: vec![0.1, -0.2],
            im: vec![1e-3, 0.0],
        };
        let dir = crate::scratch("calibration");
        let path = dir.join("j.json");
        write(&path, &file).unwrap();
        let back: JacobianFile =
            serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        assert_eq!(back, file);
        let e = write(&dir.join("none").join("j.json"), &file).unwrap_err();
        assert!(
            e.to_string().starts_with("writing ") && e.to_string().contains("none"),
            "{e}"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}
