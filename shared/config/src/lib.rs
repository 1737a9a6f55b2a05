//! # efc-config: the one configuration file of an efc bench
//!
//! A bench is described by one TOML file (see `config/hcst-t.toml`). This
//! crate composes the parameter structs that each domain crate owns (the
//! optical model's [`BenchParams`] under `[optics]`, the spectral bands under
//! `[bands]`, the control loop's [`ControlParams`] under `[control]` and the
//! simulated truth's [`PlantParams`] under `[plant]`) and validates them.
//! Every error names the file, the dotted key and the reason, e.g.
//! `config/x.toml: optics.dm.coupling: must be in (0, 1), got 1.5`; unknown
//! keys are rejected, so a typo never silently falls back to a default. No
//! key takes a non-finite number: a TOML `nan`, `inf` or `-inf` anywhere is
//! rejected with its full key path (array elements as `[i]`). Syntax errors
//! carry the line and column (1-based, columns in characters). Files the
//! configuration names (the measured aberration maps, [`maps`]) are read
//! when it is loaded, relative to its directory.
//! [`Config::from_toml`] is the entry point from text (the fuzz target
//! `config_parse` drives it); it never panics, whatever the text.
//!
//! ```
//! let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../../config/hcst-t.toml")).unwrap();
//! let cfg = efc_config::Config::from_toml(&text, "hcst-t.toml").unwrap();
//! assert_eq!(cfg.optics.dm.n_act, 12);
//! let broad = cfg.band(efc_config::BandKind::Broad).unwrap();
//! assert_eq!(broad.wavelengths_m.len(), 5);
//! ```
#![deny(missing_docs)]

pub mod maps;

use efc_bus::{BusParams, Sizing};
use efc_hw::devices::{CameraParams, DmWriterParams, PhotodiodeParams};
use efc_optics::{Band, BandParams, BenchParams, ParamError};
use efc_wfsc::plant::PlantParams;
use efc_wfsc::sim::{ControlParams, EstimatorParams};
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
    /// The light the simulated bench (efc-plant) shines over the bus:
    /// `"mono"` (default) or `"broad"`. A spectrometer behind the fiber
    /// (`[photodiode] backend = "sim-spectrometer"`) resolves the broad
    /// band, so a broadband run over the bus sets `light = "broad"`.
    #[serde(default = "mono_light")]
    pub light: BandKind,
}

fn mono_light() -> BandKind {
    BandKind::Mono
}

/// Which band to use.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum BandKind {
    /// `[bands.mono]`.
    Mono,
    /// `[bands.broad]`.
    Broad,
}

impl std::fmt::Display for BandKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            BandKind::Mono => "mono",
            BandKind::Broad => "broad",
        })
    }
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
    /// `[estimator]`: how the daemons estimate the field (`kind = "pairwise"`
    /// or `"ekf"`; absent: pairwise).
    #[serde(default)]
    pub estimator: EstimatorParams,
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
    /// `[supervisor]`: the loop supervisor (what it asks of the machine during a run).
    #[serde(default)]
    pub supervisor: SupervisorParams,
    /// `[cpus]`: which CPUs each daemon runs on (absent: wherever the kernel puts it).
    #[serde(default)]
    pub cpus: CpuPlacement,
}

/// `[cpus]`: the CPUs each process is confined to, by daemon (the CPU
/// numbers of `/proc/cpuinfo`). A daemon applies its own set to all its
/// threads at start (`sched_setaffinity`), as `CPUAffinity=` of its
/// systemd unit would; a set the machine cannot honour (a CPU it lacks) is
/// logged and the daemon runs where the kernel puts it. Absent: no
/// confinement.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CpuPlacement {
    /// efc-dm, the DM writer.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dm: Option<Vec<usize>>,
    /// efc-plant, the simulated bench (the simulated DM's device side).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub plant: Option<Vec<usize>>,
    /// efc-photodiode, the sampler.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub photodiode: Option<Vec<usize>>,
    /// efc-camera, the grabber.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera: Option<Vec<usize>>,
    /// efc-estimator.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub estimator: Option<Vec<usize>>,
    /// efc-controller.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub controller: Option<Vec<usize>>,
    /// efc-supervisor.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub supervisor: Option<Vec<usize>>,
    /// efc-recorder.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub recorder: Option<Vec<usize>>,
    /// `efcctl run` (and `demo`) while it follows and records a run.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub efcctl: Option<Vec<usize>>,
}

/// The highest CPU number a placement may name (the kernel's `CPU_SETSIZE` − 1).
pub const MAX_CPU: usize = 1023;

impl CpuPlacement {
    /// Every entry, by its key (the daemon's name without `efc-`).
    fn entries(&self) -> [(&'static str, &Option<Vec<usize>>); 9] {
        [
            ("dm", &self.dm),
            ("plant", &self.plant),
            ("photodiode", &self.photodiode),
            ("camera", &self.camera),
            ("estimator", &self.estimator),
            ("controller", &self.controller),
            ("supervisor", &self.supervisor),
            ("recorder", &self.recorder),
            ("efcctl", &self.efcctl),
        ]
    }

    /// The set of the process named `name` (`efc-dm`, `efcctl`, …), if placed.
    pub fn of(&self, name: &str) -> Option<&[usize]> {
        let key = name.strip_prefix("efc-").unwrap_or(name);
        self.entries()
            .into_iter()
            .find(|(k, _)| *k == key)
            .and_then(|(_, set)| set.as_deref())
    }

    /// Checks every set (keys relative to `[cpus]`): not empty, CPU numbers
    /// up to [`MAX_CPU`].
    pub fn validate(&self) -> Result<(), ParamError> {
        for (key, set) in self.entries() {
            let Some(set) = set else { continue };
            if set.is_empty() {
                return Err(ParamError::new(key, "must name at least one CPU"));
            }
            if let Some(c) = set.iter().find(|&&c| c > MAX_CPU) {
                return Err(ParamError::new(
                    key,
                    format!("CPU {c} is beyond the kernel's CPU numbers (0–{MAX_CPU})"),
                ));
            }
        }
        Ok(())
    }
}

/// `[supervisor]`: the loop supervisor.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SupervisorParams {
    /// Bound on the CPUs' wake-up latency [µs] that the supervisor asks of
    /// the kernel (PM QoS, `/dev/cpu_dma_latency`) while a run is in
    /// progress, and withdraws when it ends; absent: none asked. 0 keeps
    /// idle CPUs polling instead of sleeping, which shortens every bus hop
    /// of the loop (BENCHMARKS.md) at the cost of idle CPUs spinning in the
    /// kernel during a run. The device must be writable by the supervisor.
    #[serde(default)]
    pub cpu_wakeup_latency_us: Option<u32>,
}

/// The largest wake-up latency bound accepted [µs] (1 s: beyond it the
/// request bounds nothing).
pub const MAX_WAKEUP_LATENCY_US: u32 = 1_000_000;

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

/// The configuration at `path` as a TOML table for a derived copy written
/// elsewhere (e.g. a run directory): every relative path it names (a key
/// `file` or ending in `_file`) made absolute against `path`'s directory,
/// so that the copy names the same files.
pub fn derived_table(path: &Path) -> Result<toml::Table, ConfigError> {
    let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
        path: path.display().to_string(),
        source,
    })?;
    let mut t: toml::Table = toml::from_str(&text).map_err(|e| ConfigError::Parse {
        path: path.display().to_string(),
        key: locate_key(&text, &e),
        reason: e.message().to_string() + &location(&text, &e),
    })?;
    let dir = path.parent().unwrap_or(Path::new("."));
    let dir = std::fs::canonicalize(dir).unwrap_or_else(|_| dir.to_path_buf());
    absolutize(&mut t, &dir);
    Ok(t)
}

/// Makes every relative path under a key `file` or `*_file` in `t` absolute
/// against `dir` (recursively, in tables and arrays of tables).
fn absolutize(t: &mut toml::Table, dir: &Path) {
    for (k, v) in t.iter_mut() {
        match v {
            toml::Value::String(s)
                if (k == "file" || k.ends_with("_file")) && Path::new(s.as_str()).is_relative() =>
            {
                *s = dir.join(s.as_str()).display().to_string();
            }
            toml::Value::Table(sub) => absolutize(sub, dir),
            toml::Value::Array(items) => {
                for item in items {
                    if let toml::Value::Table(sub) = item {
                        absolutize(sub, dir);
                    }
                }
            }
            _ => {}
        }
    }
}

impl Config {
    /// Read and validate the file at `path`; the files it names (the
    /// measured aberration maps) are relative to its directory.
    pub fn load(path: &Path) -> Result<Config, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_toml(&text, &path.display().to_string())
    }

    /// Parse and validate TOML text; `origin` names it in errors and is the
    /// path the files it names are relative to (their directory is
    /// `origin`'s, as for [`Config::load`]).
    pub fn from_toml(text: &str, origin: &str) -> Result<Config, ConfigError> {
        let dir = Path::new(origin).parent().unwrap_or(Path::new(""));
        Self::from_toml_in(text, origin, dir)
    }

    /// Parse TOML text, read the files it names relative to `dir` (the
    /// aberration maps of `[optics.aberrations]`, `[plant.aberrations]` and
    /// `[plant.extra_aberrations]`, see [`maps`]) and validate; `origin`
    /// names the text in errors. The daemons give their `--config-dir`.
    pub fn from_toml_in(text: &str, origin: &str, dir: &Path) -> Result<Config, ConfigError> {
        let mut cfg: Config = toml::from_str(text).map_err(|e| {
            let key = locate_key(text, &e);
            ConfigError::Parse {
                path: origin.to_string(),
                key,
                reason: e.message().to_string() + &location(text, &e),
            }
        })?;
        let invalid = |e: ParamError| ConfigError::Invalid {
            path: origin.to_string(),
            key: e.key,
            reason: e.reason,
        };
        maps::read_all(&mut cfg, dir).map_err(invalid)?;
        cfg.validate().map_err(invalid)?;
        Ok(cfg)
    }

    /// Check all values and cross-section rules: first that no number is
    /// NaN or infinite (the error names the exact key), then each section's
    /// own rules, then the rules across sections (the truth bench of
    /// `[plant]` must itself be a valid bench; the photodiode's samples per
    /// reading must fit the bus's 32-bit sample count). A configuration
    /// that cannot be written as TOML (a `u64` beyond TOML's `i64`) is
    /// invalid too: runs save theirs as `config.toml`.
    pub fn validate(&self) -> Result<(), ParamError> {
        let tree = toml::Value::try_from(self).map_err(|e| {
            ParamError::new("<document>", format!("cannot be represented as TOML: {e}"))
        })?;
        check_finite(&tree, "")?;
        if self.bench.name.trim().is_empty() {
            return Err(ParamError::new("bench.name", "must not be empty"));
        }
        self.optics.validate().map_err(|e| e.prefixed("optics"))?;
        let mono = self
            .bands
            .mono
            .resolve()
            .map_err(|e| e.prefixed("bands.mono"))?;
        let broad = self
            .bands
            .broad
            .resolve()
            .map_err(|e| e.prefixed("bands.broad"))?;
        // Every fiber's mode is guided at every wavelength of both bands.
        for band in [&mono, &broad] {
            self.optics
                .check_guided(band)
                .map_err(|e| e.prefixed("optics"))?;
        }
        self.control
            .validate(self.optics.dm.n_act.pow(2))
            .map_err(|e| e.prefixed("control"))?;
        self.estimator
            .validate()
            .map_err(|e| e.prefixed("estimator"))?;
        self.plant.validate().map_err(|e| e.prefixed("plant"))?;
        self.validate_truth()?;
        self.dm.validate().map_err(|e| e.prefixed("dm"))?;
        self.photodiode
            .validate()
            .map_err(|e| e.prefixed("photodiode"))?;
        if u32::try_from(self.photodiode.samples_per_reading).is_err() {
            return Err(ParamError::new(
                "photodiode.samples_per_reading",
                format!(
                    "must be at most {} (the bus carries it as a 32-bit count), got {}",
                    u32::MAX,
                    self.photodiode.samples_per_reading
                ),
            ));
        }
        self.validate_per_band()?;
        self.camera.validate().map_err(|e| e.prefixed("camera"))?;
        self.validate_deadlines()?;
        self.cpus.validate().map_err(|e| e.prefixed("cpus"))?;
        if let Some(us) = self.supervisor.cpu_wakeup_latency_us
            && us > MAX_WAKEUP_LATENCY_US
        {
            return Err(ParamError::new(
                "supervisor.cpu_wakeup_latency_us",
                format!("must be at most {MAX_WAKEUP_LATENCY_US} µs, got {us}"),
            ));
        }
        self.bus.validate().map_err(|e| match e {
            efc_bus::BusError::InvalidName { what, reason, .. } => {
                ParamError::new(format!("bus.{what}"), reason)
            }
            other => ParamError::new("bus", other.to_string()),
        })?;
        Ok(())
    }

    /// `[control.probes] per_band` needs a detector of several
    /// wavelengths behind the fiber and pairwise probing.
    fn validate_per_band(&self) -> Result<(), ParamError> {
        if !self.control.probes.per_band {
            return Ok(());
        }
        let key = "control.probes.per_band";
        if !efc_hw::devices::is_spectrometer(&self.photodiode.backend) {
            return Err(ParamError::new(
                key,
                format!(
                    "needs a detector of several wavelengths behind the fiber ([photodiode] \
                     backend = \"sim-spectrometer\" or \"sim-filter\"), got \"{}\", which reads \
                     one band",
                    self.photodiode.backend
                ),
            ));
        }
        if self.estimator.kind == efc_wfsc::sim::EstimatorKind::Ekf {
            return Err(ParamError::new(
                key,
                "is pairwise probing's: the EKF ([estimator] kind = \"ekf\") chooses its own \
                 probes, one amplitude for every band",
            ));
        }
        Ok(())
    }

    /// The heartbeat deadlines against the periods they watch (efc-bus's
    /// `health::periods`; a deadline must span
    /// `MIN_PERIODS_PER_DEADLINE` of them):
    ///
    /// * every `dm.watch` entry is a daemon of efc other than efc-dm;
    /// * `dm.deadline_ms` spans 3 heartbeat periods of every watched daemon
    ///   (efc-camera's exposures, `camera.exposure_s` × (`camera.retries` +
    ///   1), block its heartbeats and count on top);
    /// * 3 × (`dm.heartbeat_ms` + `dm.settle_ms`) fits in the 1 s within
    ///   which efc-supervisor and `efcctl` declare a silent efc-dm lost
    ///   (a write and its settle time delay the writer's next beat);
    /// * a photodiode request waits long enough for its DM state to settle
    ///   and its reading to complete (`photodiode.request_timeout_ms` >
    ///   `dm.settle_ms` + `samples_per_reading` / `rate_hz`).
    fn validate_deadlines(&self) -> Result<(), ParamError> {
        use efc_bus::health::periods;
        let beats = f64::from(periods::MIN_PERIODS_PER_DEADLINE);
        let dm = &self.dm;
        for (i, name) in dm.watch.iter().enumerate() {
            let key = format!("dm.watch[{i}]");
            if name == periods::DM_WRITER {
                return Err(ParamError::new(key, "efc-dm cannot watch itself"));
            }
            let Some(period) = periods::fixed(name) else {
                let known: Vec<&str> = periods::FIXED.iter().map(|(n, _)| *n).collect();
                return Err(ParamError::new(
                    key,
                    format!("`{name}` is no daemon of efc (one of {})", known.join(", ")),
                ));
            };
            let period_ms = period.as_secs_f64() * 1e3;
            let (least, why) = if name == "efc-camera" {
                let exposures_ms =
                    self.camera.exposure_s * f64::from(self.camera.retries + 1) * 1e3;
                (
                    beats * period_ms + exposures_ms,
                    format!(
                        "{beats} heartbeat periods of efc-camera ({period_ms} ms each, fixed in \
                         code) plus its exposures (camera.exposure_s × (camera.retries + 1) = \
                         {exposures_ms} ms)"
                    ),
                )
            } else {
                (
                    beats * period_ms,
                    format!(
                        "{beats} heartbeat periods of {name} (its heartbeat period is \
                         {period_ms} ms, fixed in code)"
                    ),
                )
            };
            if dm.deadline_ms < least {
                return Err(ParamError::new(
                    "dm.deadline_ms",
                    format!(
                        "{} ms is shorter than {why}, the daemon {key} names: it would be \
                         declared lost between two healthy heartbeats; at least {least} ms",
                        dm.deadline_ms
                    ),
                ));
            }
        }
        // After the deadlines: the issue's 0.001 ms heartbeat with its
        // 0.002 ms deadline is refused for the deadline first.
        let min_hb = efc_hw::devices::MIN_HEARTBEAT_MS;
        if dm.heartbeat_ms < min_hb {
            return Err(ParamError::new(
                "dm.heartbeat_ms",
                format!(
                    "must be at least {min_hb} ms (the DM writer polls the watched daemons' \
                     health at this period), got {}",
                    dm.heartbeat_ms
                ),
            ));
        }
        let sup_ms = periods::SUPERVISOR_DEADLINE.as_secs_f64() * 1e3;
        if beats * (dm.heartbeat_ms + dm.settle_ms) > sup_ms {
            return Err(ParamError::new(
                "dm.heartbeat_ms",
                format!(
                    "{} ms (plus dm.settle_ms = {} ms) is too long: efc-supervisor declares \
                     efc-dm lost after {sup_ms} ms without a heartbeat (its deadline, fixed in \
                     code), which must span {beats} periods; at most {} ms",
                    dm.heartbeat_ms,
                    dm.settle_ms,
                    sup_ms / beats - dm.settle_ms
                ),
            ));
        }
        let pd = &self.photodiode;
        let reading_ms = pd.samples_per_reading as f64 / pd.rate_hz * 1e3;
        if pd.request_timeout_ms <= dm.settle_ms + reading_ms {
            return Err(ParamError::new(
                "photodiode.request_timeout_ms",
                format!(
                    "{} ms does not exceed dm.settle_ms ({} ms) plus a reading's duration \
                     (samples_per_reading / rate_hz = {reading_ms} ms): a request could never \
                     be answered",
                    pd.request_timeout_ms, dm.settle_ms
                ),
            ));
        }
        Ok(())
    }

    /// The truth bench (`[optics]` with `[plant]`'s aberrations, Lyot shift
    /// and fiber offset) must pass the same rules as the model, and its
    /// extra aberrations their own; the error names the `[plant]` key that
    /// broke it.
    fn validate_truth(&self) -> Result<(), ParamError> {
        if let Some(extra) = &self.plant.extra_aberrations {
            extra
                .validate(self.optics.pupil_samples)
                .map_err(|e| e.prefixed("plant.extra_aberrations"))?;
        }
        let Err(e) = self.plant.truth_params(&self.optics).validate() else {
            return Ok(());
        };
        // The model passed these rules, so the plant's changes broke them.
        let reason = format!("the truth bench is invalid: {}: {}", e.key, e.reason);
        Err(if e.key.starts_with("aberrations") {
            e.prefixed("plant")
        } else if e.key.starts_with("coronagraph.lyot") {
            ParamError::new("plant.lyot_shift", reason)
        } else if e.key.starts_with("fibers") {
            ParamError::new("plant.fiber_offset_lam0_d", reason)
        } else {
            ParamError::new("plant", reason)
        })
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
            wavelengths: n_wl,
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

/// The first NaN or infinite number in `v` (at dotted path `path`).
fn check_finite(v: &toml::Value, path: &str) -> Result<(), ParamError> {
    match v {
        toml::Value::Float(f) if !f.is_finite() => Err(ParamError::new(
            if path.is_empty() { "<document>" } else { path },
            format!("must be a finite number, got {f}"),
        )),
        toml::Value::Array(items) => items
            .iter()
            .enumerate()
            .try_for_each(|(i, item)| check_finite(item, &format!("{path}[{i}]"))),
        toml::Value::Table(t) => t.iter().try_for_each(|(k, item)| {
            let key = if path.is_empty() {
                k.clone()
            } else {
                format!("{path}.{k}")
            };
            check_finite(item, &key)
        }),
        _ => Ok(()),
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

/// 1-based line and column (in characters) of byte `offset` of `text`; an
/// offset past the end or inside a character counts as the character's start.
fn line_col(text: &str, offset: usize) -> (usize, usize) {
    let before = &text[..floor_char_boundary(text, offset)];
    let line = before.matches('\n').count() + 1;
    let line_start = before.rfind('\n').map_or(0, |p| p + 1);
    let col = before[line_start..].chars().count() + 1;
    (line, col)
}

/// The largest character boundary of `text` at or before `offset`.
fn floor_char_boundary(text: &str, offset: usize) -> usize {
    let mut i = offset.min(text.len());
    while !text.is_char_boundary(i) {
        i -= 1;
    }
    i
}

/// The dotted name of a table header line (`[a.b]`, `[[a.b]]`, with spaces
/// or quotes around the parts, and a trailing comment), and whether it is
/// an array-of-tables header; `None` if the line is not a header.
fn header_name(trimmed: &str) -> Option<(String, bool)> {
    let (inner, array) = if let Some(rest) = trimmed.strip_prefix("[[") {
        (rest.split("]]").next()?, true)
    } else {
        (trimmed.strip_prefix('[')?.split(']').next()?, false)
    };
    let name = inner
        .split('.')
        .map(|p| p.trim().trim_matches(|c| c == '"' || c == '\''))
        .collect::<Vec<_>>()
        .join(".");
    Some((name, array))
}

/// Best-effort dotted key of a TOML error: the table header in force at the
/// error's position (an array of tables with the index of its element, e.g.
/// `optics.fibers[0]`), plus the key on its line or the field the message
/// names.
fn locate_key(text: &str, e: &toml::de::Error) -> String {
    let Some(span) = e.span() else {
        return "<document>".to_string();
    };
    let start = span.start.min(text.len());
    let mut table = String::new();
    let mut line_key: Option<String> = None;
    // Elements seen so far of each array of tables.
    let mut elements: std::collections::HashMap<String, usize> = Default::default();
    let mut offset = 0;
    for line in text.split_inclusive('\n') {
        let trimmed = line.trim();
        let line_end = offset + line.len();
        if offset > start {
            break;
        }
        if let Some((name, array)) = header_name(trimmed) {
            table = if array {
                let n = elements.entry(name.clone()).or_insert(0);
                *n += 1;
                format!("{name}[{}]", *n - 1)
            } else {
                // A sub-table of an array element: `[a.b.c]` after `[[a.b]]`.
                elements
                    .iter()
                    .filter(|(arr, _)| name.starts_with(&format!("{arr}.")))
                    .max_by_key(|(arr, _)| arr.len())
                    .map_or(name.clone(), |(arr, n)| {
                        format!("{arr}[{}]{}", n - 1, &name[arr.len()..])
                    })
            };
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
    // A missing field's span is the table that lacks it: its header, an
    // inline table's value (on its key's line), or nothing for the root.
    let missing = e.message().starts_with("missing field");
    if span.is_empty() && span.start == 0 {
        table.clear();
        line_key = None;
    }
    let parts: Vec<String> = match (line_key, named) {
        (Some(k), Some(f)) if missing => vec![k, f],
        (Some(k), _) => vec![k],
        (None, f) => f.into_iter().collect(),
    };
    let key = std::iter::once(table)
        .chain(parts)
        .filter(|p| !p.is_empty())
        .collect::<Vec<_>>()
        .join(".");
    if key.is_empty() {
        "<document>".to_string()
    } else {
        key
    }
}

#[cfg(test)]
mod tests {
    use super::{header_name, line_col};

    #[test]
    fn line_col_counts_characters_and_never_splits_one() {
        let t = "a = 1\nλλ = x\n";
        assert_eq!(line_col(t, 0), (1, 1));
        assert_eq!(line_col(t, 6), (2, 1));
        // Byte 8 is the second λ; byte 9 is inside it.
        assert_eq!(line_col(t, 8), (2, 2));
        assert_eq!(line_col(t, 9), (2, 2));
        assert_eq!(line_col(t, 1000), (3, 1));
    }

    #[test]
    fn header_names() {
        assert_eq!(header_name("[a.b]"), Some(("a.b".into(), false)));
        assert_eq!(header_name("[[ a . b ]] # x"), Some(("a.b".into(), true)));
        assert_eq!(header_name("[\"a\".b] # [c]"), Some(("a.b".into(), false)));
        assert_eq!(header_name("a = [1]"), None);
    }
}
