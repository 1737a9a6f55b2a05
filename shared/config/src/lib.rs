//! # efc-config: the one configuration file of an efc bench
//!
//! A bench is described by one TOML file (see `config/hcst-t.toml`). This
//! crate composes the parameter structs that each domain crate owns (the
//! optical model's [`BenchParams`] under `[optics]`, the spectral bands under
//! `[bands]`, the control loop's [`ControlParams`] under `[control]` and the
//! simulated truth's [`PlantParams`] under `[plant]`) and validates them.
//! Every error names the file, the dotted key and the reason, e.g.
//! `config/x.toml: optics.dm.coupling: must be in (0, 1), got 1.5`; unknown
//! keys are rejected, so a typo never silently falls back to a default.
//!
//! ```
//! let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../../config/hcst-t.toml")).unwrap();
//! let cfg = efc_config::Config::from_toml(&text, "hcst-t.toml").unwrap();
//! assert_eq!(cfg.optics.dm.n_act, 12);
//! let broad = cfg.band(efc_config::BandKind::Broad).unwrap();
//! assert_eq!(broad.wavelengths_m.len(), 5);
//! ```
#![deny(missing_docs)]

use efc_bus::{BusParams, Sizing};
use efc_hw::devices::{CameraParams, DmWriterParams, PhotodiodeParams};
use efc_optics::{Band, BandParams, BenchParams, ParamError};
use efc_wfsc::sim::{ControlParams, PlantParams};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Descriptive metadata of the bench.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BenchMeta {
    /// Human-readable bench name (e.g. "HCST-T").
    pub name: String,
}

/// The light sources: a monochromatic laser and a broadband source.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Bands {
    /// The monochromatic case (the laser).
    pub mono: BandParams,
    /// The broadband case.
    pub broad: BandParams,
}

/// Which band to use.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BandKind {
    /// `[bands.mono]`.
    Mono,
    /// `[bands.broad]`.
    Broad,
}

impl std::str::FromStr for BandKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "mono" => Ok(BandKind::Mono),
            "broad" => Ok(BandKind::Broad),
            other => Err(format!("unknown band `{other}` (expected mono or broad)")),
        }
    }
}

/// The whole configuration file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// `[bench]`: metadata.
    pub bench: BenchMeta,
    /// `[optics]`: the optical model of the bench.
    pub optics: BenchParams,
    /// `[bands]`: spectral bands.
    pub bands: Bands,
    /// `[control]`: estimation and control settings.
    pub control: ControlParams,
    /// `[plant]`: the simulated truth bench (absent: truth = model, noiseless).
    #[serde(default)]
    pub plant: PlantParams,
    /// `[bus]`: where the daemons' bus lives (instance, iceoryx2 prefix and root).
    #[serde(default)]
    pub bus: BusParams,
    /// `[dm]`: the DM writer (limits, settle time, safe state, watched daemons).
    #[serde(default)]
    pub dm: DmWriterParams,
    /// `[photodiode]`: the photodiode sampler.
    #[serde(default)]
    pub photodiode: PhotodiodeParams,
    /// `[camera]`: the camera grabber.
    #[serde(default)]
    pub camera: CameraParams,
}

/// A configuration that could not be read or is invalid.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("{path}: cannot read: {source}")]
    Io {
        /// The file.
        path: String,
        /// Why.
        source: std::io::Error,
    },
    /// The TOML is malformed or does not match the schema (wrong type,
    /// missing or unknown key).
    #[error("{path}: {key}: {reason}")]
    Parse {
        /// The file.
        path: String,
        /// Dotted key (as far as it can be located), or `<document>`.
        key: String,
        /// The parser's explanation, with the line and column.
        reason: String,
    },
    /// A value is out of range or inconsistent with another.
    #[error("{path}: {key}: {reason}")]
    Invalid {
        /// The file.
        path: String,
        /// Dotted key.
        key: String,
        /// Why the value is rejected.
        reason: String,
    },
}

impl ConfigError {
    /// The dotted key the error is about (`<document>` when none applies).
    pub fn key(&self) -> &str {
        match self {
            ConfigError::Io { .. } => "<document>",
            ConfigError::Parse { key, .. } | ConfigError::Invalid { key, .. } => key,
        }
    }
}

impl Config {
    /// Read and validate the file at `path`.
    pub fn load(path: &Path) -> Result<Config, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_toml(&text, &path.display().to_string())
    }

    /// Parse and validate TOML text; `origin` names it in errors.
    pub fn from_toml(text: &str, origin: &str) -> Result<Config, ConfigError> {
        let cfg: Config = toml::from_str(text).map_err(|e| {
            let key = locate_key(text, &e);
            ConfigError::Parse {
                path: origin.to_string(),
                key,
                reason: e.message().to_string() + &location(text, &e),
            }
        })?;
        cfg.validate().map_err(|e| ConfigError::Invalid {
            path: origin.to_string(),
            key: e.key,
            reason: e.reason,
        })?;
        Ok(cfg)
    }

    /// Check all values and cross-section rules.
    pub fn validate(&self) -> Result<(), ParamError> {
        if self.bench.name.trim().is_empty() {
            return Err(ParamError::new("bench.name", "must not be empty"));
        }
        self.optics.validate().map_err(|e| e.prefixed("optics"))?;
        self.bands
            .mono
            .resolve()
            .map_err(|e| e.prefixed("bands.mono"))?;
        self.bands
            .broad
            .resolve()
            .map_err(|e| e.prefixed("bands.broad"))?;
        self.control
            .validate(self.optics.dm.n_act.pow(2))
            .map_err(|e| e.prefixed("control"))?;
        self.plant.validate().map_err(|e| e.prefixed("plant"))?;
        self.dm.validate().map_err(|e| e.prefixed("dm"))?;
        self.photodiode
            .validate()
            .map_err(|e| e.prefixed("photodiode"))?;
        self.camera.validate().map_err(|e| e.prefixed("camera"))?;
        self.bus.validate().map_err(|e| match e {
            efc_bus::BusError::InvalidName { what, reason, .. } => {
                ParamError::new(format!("bus.{what}"), reason)
            }
            other => ParamError::new("bus", other.to_string()),
        })?;
        Ok(())
    }

    /// The bus's slice sizes for this bench: DM actuators, camera pixels,
    /// photodiode block, and the largest estimate (camera pixels × the
    /// broad band's wavelengths, the pixel-mode worst case).
    pub fn bus_sizing(&self) -> Sizing {
        let n_wl = self
            .bands
            .broad
            .resolve()
            .map(|b| b.wavelengths_m.len())
            .unwrap_or(1)
            .max(1);
        let px = self.optics.camera.n_pixels.pow(2);
        Sizing {
            actuators: self.optics.dm.n_act.pow(2),
            frame_pixels: px,
            photodiode_block: self.photodiode.block,
            estimate_values: (px * n_wl).max(self.optics.fibers.len() * n_wl),
            fibers: self.optics.fibers.len(),
        }
    }

    /// The resolved band `kind` (wavelengths [m] and weights).
    pub fn band(&self, kind: BandKind) -> Result<Band, ParamError> {
        match kind {
            BandKind::Mono => self
                .bands
                .mono
                .resolve()
                .map_err(|e| e.prefixed("bands.mono")),
            BandKind::Broad => self
                .bands
                .broad
                .resolve()
                .map_err(|e| e.prefixed("bands.broad")),
        }
    }
}

/// " (line L, column C)" of the error's span, if any.
fn location(text: &str, e: &toml::de::Error) -> String {
    match e.span() {
        Some(span) => {
            let (line, col) = line_col(text, span.start);
            format!(" (line {line}, column {col})")
        }
        None => String::new(),
    }
}

fn line_col(text: &str, offset: usize) -> (usize, usize) {
    let before = &text[..offset.min(text.len())];
    let line = before.matches('\n').count() + 1;
    let col = before
        .rfind('\n')
        .map_or(before.len(), |p| before.len() - p - 1)
        + 1;
    (line, col)
}

/// Best-effort dotted key of a TOML error: the table header in force at the
/// error's position, plus the key on its line or the field the message names.
fn locate_key(text: &str, e: &toml::de::Error) -> String {
    let Some(span) = e.span() else {
        return "<document>".to_string();
    };
    let start = span.start.min(text.len());
    let mut table = String::new();
    let mut line_key: Option<String> = None;
    let mut offset = 0;
    for line in text.split_inclusive('\n') {
        let trimmed = line.trim();
        let line_end = offset + line.len();
        if offset > start {
            break;
        }
        if trimmed.starts_with('[') {
            table = trimmed
                .trim_matches(|c| c == '[' || c == ']')
                .trim()
                .to_string();
            line_key = None;
        } else if start < line_end
            && let Some((k, _)) = trimmed.split_once('=')
        {
            line_key = Some(k.trim().to_string());
        }
        offset = line_end;
    }
    // "missing field `x`" / "unknown field `x`": the field the message names.
    let named = e
        .message()
        .split('`')
        .nth(1)
        .filter(|_| e.message().contains("field"))
        .map(str::to_string);
    let leaf = line_key.or(named);
    match (table.is_empty(), leaf) {
        (true, Some(k)) => k,
        (true, None) => "<document>".to_string(),
        (false, Some(k)) => format!("{table}.{k}"),
        (false, None) => table,
    }
}
