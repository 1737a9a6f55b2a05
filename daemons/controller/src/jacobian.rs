//! The calibrated Jacobian of `control.jacobian_file`, for the first
//! iteration: `efcctl calibrate` writes fibxel Jacobians; a pixel one (its
//! rows the dark-hole pixels) is kept for the pixel model.

use crate::{ConfigInvalid, DaemonArgs};
use efc_kit::LoopKit;
use efc_wfsc::engine::Linearization;
use efc_wfsc::jacobian_file::JacobianFile;
use std::path::Path;

/// What the file holds: a fiber-mode linearisation, or a pixel-mode
/// Jacobian to check against the pixel model once it is built.
pub enum FileJacobian {
    /// The fiber model's linearisation from the file.
    Fiber(Linearization),
    /// A pixel-mode Jacobian (rows: dark-hole pixels × channels).
    Pixel(JacobianFile),
}

/// Reads and checks the Jacobian file at `path` against the fiber kit
/// `fiber` (the fiber and pixel models share the DM, the controlled
/// actuators, the wavelengths and the optics, JSON `optics`).
pub fn load(
    args: &DaemonArgs,
    path: &Path,
    fiber: &LoopKit,
    optics: &str,
) -> anyhow::Result<FileJacobian> {
    let bad = |why: String| {
        ConfigInvalid(format!(
            "{}: control.jacobian_file {}: {why}",
            args.config.display(),
            path.display()
        ))
    };
    let text = std::fs::read_to_string(path).map_err(|e| bad(e.to_string()))?;
    let file: JacobianFile = serde_json::from_str(&text).map_err(|e| bad(e.to_string()))?;
    file.check(&fiber.engine, optics).map_err(bad)?;
    let channels = fiber.engine.bench().channels().len();
    let fiber_rows: usize = fiber
        .engine
        .elements()
        .iter()
        .map(|e| e.elements.len())
        .sum();
    let pixel_rows = fiber.dark_hole.pixels().len() * channels;
    if file.rows == fiber_rows {
        tracing::info!("fiber-mode Jacobian from {}", path.display());
        Ok(FileJacobian::Fiber(
            fiber.engine.linearization_from(&file.matrix())?,
        ))
    } else if file.rows == pixel_rows {
        tracing::info!(
            "pixel-mode Jacobian from {} (for the first pixel-mode iteration)",
            path.display()
        );
        Ok(FileJacobian::Pixel(file))
    } else {
        Err(bad(format!(
            "{} rows: a fiber-mode Jacobian of this bench has {fiber_rows}, a pixel-mode one {pixel_rows}",
            file.rows
        ))
        .into())
    }
}

/// On the first pixel-mode estimate: the pixel Jacobian of the file, if it
/// held one (checked against the pixel model `kit`), or a note of where the
/// pixel Jacobian comes from.
pub fn first_pixel(
    file: Option<JacobianFile>,
    path: Option<&Path>,
    kit: &LoopKit,
    optics: &str,
) -> anyhow::Result<Option<Linearization>> {
    match (file, path) {
        (Some(file), Some(path)) => {
            file.check(&kit.engine, optics).map_err(|why| {
                ConfigInvalid(format!("control.jacobian_file {}: {why}", path.display()))
            })?;
            Ok(Some(kit.engine.linearization_from(&file.matrix())?))
        }
        (None, Some(path)) => {
            tracing::info!(
                "control.jacobian_file {} holds a fiber-mode Jacobian: pixel mode \
                 computes the pixel Jacobian from the model",
                path.display()
            );
            Ok(None)
        }
        _ => {
            tracing::info!("pixel mode: the pixel Jacobian from the model");
            Ok(None)
        }
    }
}
