//! `efcctl calibrate --measured` on a bench over the bus: the pokes and
//! probes of [`crate::measured`] on the instance's DM writer (its user
//! channel) and read by its photodiode, one measurement request per DM
//! state, while the loop is idle; the user channel is zeroed afterwards,
//! whatever happened.

use crate::RunsError;
use crate::align_bus::Reader;
use crate::measured::{
    Measured, PokeParams, Probing, Row, model_fields, pairwise_field, row_roots, scale_rows,
};
use efc_bus::Bus;
use efc_bus::schema::ChannelRole;
use efc_config::{BandKind, Config};
use efc_hw::dm_client::send;
use efc_optics::C64;
use efc_wfsc::engine::LoopModel;
use efc_wfsc::jacobian_file::JacobianFile;
use efc_wfsc::sim::Mode;
use nalgebra::{DMatrix, DVector};

/// Measures every fibxel's Jacobian row on `cfg`'s bench through `bus`
/// (see [`crate::measured`]; several fibers, and a spectrometer's
/// wavelengths, are read at once, each its own channel). The loop must be
/// idle (a run's probes would mix with the pokes). `progress` sees each
/// actuator done (its index among the controlled, their count). Returns
/// the measurement and the measured Jacobian as the controller's
/// `[control] jacobian_file` (the model's power units, its provenance):
/// the loop then controls with the bench's Jacobian.
pub fn measure(
    bus: &Bus,
    cfg: &Config,
    p: &PokeParams,
    mut progress: impl FnMut(usize, usize),
) -> Result<(Measured, JacobianFile), RunsError> {
    p.validate()?;
    let model = detector_model(cfg)?;
    let n = model.bench().dm().n_actuators();
    // The rows: every fiber of each wavelength the detector resolves, in
    // its channel order.
    let fibers = cfg.optics.fibers.len();
    let rows: Vec<Row> = (model.bench().channels().iter())
        .flat_map(|ch| {
            (0..fibers).map(move |fiber| Row {
                fiber,
                wavelength_m: ch.wavelength_m,
            })
        })
        .collect();
    let controlled = model.controlled().to_vec();
    let zero = DVector::zeros(n);
    // The model's Jacobian at the flat DM [√power / m], and in √NI / m.
    let lin = model
        .linearize(&zero)
        .map_err(|e| RunsError::Failed(crate::chain(&e)))?;
    let g_power = LoopModel::stacked(&lin);
    let roots = row_roots(&model, &lin);
    let g_model = scale_rows(&g_power, &roots.iter().map(|r| 1.0 / r).collect::<Vec<_>>());
    let mut reader = Reader::new(bus, cfg, 0, "a smaller --poke-nm")?;
    let result = (|| {
        let i0 = reader.at_all(bus, zero.as_slice())?;
        // The probes' amplitude: the loop's own schedule at the unpoked
        // intensities (model power units; several fibxels: the smallest of
        // their own).
        if i0.len() != rows.len() {
            return Err(RunsError::Failed(format!(
                "the detector reads {} channels, the model has {} fibxels",
                i0.len(),
                rows.len()
            )));
        }
        let i0: Vec<f64> = i0.iter().zip(&roots).map(|(i, r)| i * r * r).collect();
        let plan = model.probe_plan(&g_power, &i0);
        let probing = Probing {
            shapes: model.shapes().to_vec(),
            amplitude_m: plan.amplitude_m,
        };
        let mut states = 1usize;
        // Every fiber's field [√NI] at command `u`.
        let mut estimate = |reader: &mut Reader, u: &DVector<f64>| -> Result<Vec<C64>, RunsError> {
            let at = probing.states(u);
            let readings = (at.iter())
                .map(|s| reader.at_all(bus, s.as_slice()))
                .collect::<Result<Vec<Vec<f64>>, RunsError>>()?;
            states += at.len();
            let fields = model_fields(&model, &at);
            (0..rows.len())
                .map(|f| {
                    let r: Vec<f64> = readings.iter().map(|v| v[f]).collect();
                    let m: Vec<C64> = fields.iter().map(|v| v[f]).collect();
                    pairwise_field(&r, &m).ok_or_else(|| {
                        RunsError::Failed(format!(
                            "the probes do not span fibxel {f}'s field (their responses are \
                             parallel)"
                        ))
                    })
                })
                .collect()
        };
        let mut repeats = vec![Vec::with_capacity(p.repeats); rows.len()];
        for _ in 0..p.repeats {
            for (f, x) in estimate(&mut reader, &zero)?.into_iter().enumerate() {
                repeats[f].push(x);
            }
        }
        let mut g = DMatrix::zeros(rows.len(), controlled.len());
        for (i, &k) in controlled.iter().enumerate() {
            let mut poked = |sign: f64| {
                let mut u = zero.clone();
                u[k] = sign * p.poke_m;
                estimate(&mut reader, &u)
            };
            let (plus, minus) = (poked(1.0)?, poked(-1.0)?);
            for f in 0..rows.len() {
                g[(f, i)] = (plus[f] - minus[f]) / (2.0 * p.poke_m);
            }
            progress(i + 1, controlled.len());
        }
        Ok::<_, RunsError>((g, repeats, probing.amplitude_m, states))
    })();
    // The user channel back to zero, whatever happened.
    let zeroed = send(bus, ChannelRole::User, zero.as_slice());
    let (g, repeats, probe_m, states) = result?;
    zeroed.map_err(|e| RunsError::Failed(format!("zeroing the user channel: {e}")))?;
    let optics =
        serde_json::to_string(&cfg.optics).map_err(|e| RunsError::Failed(e.to_string()))?;
    let file = JacobianFile::new(&model, &scale_rows(&g, &roots), &cfg.bench.name, &optics);
    let log10reg = cfg.control.log10reg.first().copied().unwrap_or(-3.0);
    let m = Measured::new(
        rows, controlled, &g, &g_model, &repeats, p.poke_m, probe_m, states,
    )
    .with_efc(log10reg, cfg.control.gain)?;
    Ok((m, file))
}

/// The model of what `cfg`'s detector resolves: the fibers at `[bands.mono]`
/// behind photodiodes, at each wavelength of `[bands.broad]` behind a
/// spectrometer or a stepped filter (the loop's fiber kit's band).
fn detector_model(cfg: &Config) -> Result<LoopModel, RunsError> {
    let input = |e: &dyn std::fmt::Display| RunsError::Input(e.to_string());
    let kind = if efc_hw::devices::is_spectrometer(&cfg.photodiode.backend) {
        BandKind::Broad
    } else {
        BandKind::Mono
    };
    let band = cfg.band(kind).map_err(|e| input(&e))?;
    LoopModel::new(&cfg.optics, &band, &cfg.control, Mode::Fiber).map_err(|e| input(&e))
}
