//! `efcctl calibrate --measured` on a bench over the bus: the pokes and
//! probes of [`crate::measured`] on the instance's DM writer (its user
//! channel) and read by its photodiode, one measurement request per DM
//! state, while the loop is idle; the user channel is zeroed afterwards,
//! whatever happened.

use crate::RunsError;
use crate::align_bus::{Reader, check_reader};
use crate::measured::{Measured, PokeParams, Probing, model_fields, model_row, pairwise_field};
use efc_bus::Bus;
use efc_bus::schema::ChannelRole;
use efc_config::{BandKind, Config};
use efc_hw::dm_client::send;
use efc_optics::C64;
use efc_wfsc::engine::LoopModel;
use efc_wfsc::jacobian_file::JacobianFile;
use efc_wfsc::sim::Mode;
use nalgebra::DVector;

/// Measures fiber `p.fiber`'s Jacobian on `cfg`'s bench through `bus`
/// (see [`crate::measured`]). The loop must be idle (a run's probes would
/// mix with the pokes). `progress` sees each actuator done (its index
/// among the controlled, their count).
pub fn measure(
    bus: &Bus,
    cfg: &Config,
    p: &PokeParams,
    mut progress: impl FnMut(usize, usize),
) -> Result<Measured, RunsError> {
    p.validate()?;
    let input = |e: &dyn std::fmt::Display| RunsError::Input(e.to_string());
    check_reader(cfg, p.fiber)?;
    let band = cfg.band(BandKind::Mono).map_err(|e| input(&e))?;
    let model =
        LoopModel::new(&cfg.optics, &band, &cfg.control, Mode::Fiber).map_err(|e| input(&e))?;
    let n = model.bench().dm().n_actuators();
    let controlled = model.controlled().to_vec();
    let g_model = model_row(&model, p.fiber)?;
    let mut reader = Reader::new(bus, cfg, p.fiber, "a smaller --poke-nm")?;
    let zero = DVector::zeros(n);
    let result = (|| {
        let i0 = reader.at(bus, zero.as_slice())?;
        // The probes' amplitude: the loop's own schedule at the unpoked
        // intensity (model power units).
        let lin = model
            .linearize(&zero)
            .map_err(|e| RunsError::Failed(crate::chain(&e)))?;
        let row = lin.blocks[0].rows(p.fiber, 1).into_owned();
        let plan = model.probe_plan(&row, &[i0 * model.norm(0)]);
        let probing = Probing {
            shapes: model.shapes().to_vec(),
            amplitude_m: plan.amplitude_m,
        };
        let mut states = 1usize;
        let mut estimate = |reader: &mut Reader, u: &DVector<f64>| -> Result<C64, RunsError> {
            let at = probing.states(u);
            let readings = (at.iter())
                .map(|s| reader.at(bus, s.as_slice()))
                .collect::<Result<Vec<f64>, RunsError>>()?;
            states += at.len();
            pairwise_field(&readings, &model_fields(&model, p.fiber, &at)).ok_or_else(|| {
                RunsError::Failed(
                    "the probes do not span the fibxel's field (their responses are parallel)"
                        .into(),
                )
            })
        };
        let repeats = (0..p.repeats)
            .map(|_| estimate(&mut reader, &zero))
            .collect::<Result<Vec<C64>, RunsError>>()?;
        let mut columns = Vec::with_capacity(controlled.len());
        for (i, &k) in controlled.iter().enumerate() {
            let mut poked = |sign: f64| {
                let mut u = zero.clone();
                u[k] = sign * p.poke_m;
                estimate(&mut reader, &u)
            };
            let (plus, minus) = (poked(1.0)?, poked(-1.0)?);
            columns.push((plus - minus) / (2.0 * p.poke_m));
            progress(i + 1, controlled.len());
        }
        Ok::<_, RunsError>((columns, repeats, probing.amplitude_m, states))
    })();
    // The user channel back to zero, whatever happened.
    let zeroed = send(bus, ChannelRole::User, zero.as_slice());
    let (columns, repeats, probe_m, states) = result?;
    zeroed.map_err(|e| RunsError::Failed(format!("zeroing the user channel: {e}")))?;
    let log10reg = cfg.control.log10reg.first().copied().unwrap_or(-3.0);
    Measured::new(
        p.fiber, controlled, &columns, &g_model, &repeats, p.poke_m, probe_m, states,
    )
    .with_efc(log10reg, cfg.control.gain)
}

/// The measured Jacobian `m` as the controller's `[control]
/// jacobian_file` for `cfg`'s bench (the model's power units, its
/// provenance): the loop then controls with the bench's Jacobian. Only a
/// bench of one fiber at one wavelength, whose whole Jacobian is the one
/// row measured.
pub fn jacobian_file(cfg: &Config, m: &Measured) -> Result<JacobianFile, RunsError> {
    let input = |e: &dyn std::fmt::Display| RunsError::Input(e.to_string());
    let band = cfg.band(BandKind::Mono).map_err(|e| input(&e))?;
    let model =
        LoopModel::new(&cfg.optics, &band, &cfg.control, Mode::Fiber).map_err(|e| input(&e))?;
    if cfg.optics.fibers.len() != 1 || model.bench().channels().len() != 1 {
        return Err(RunsError::Input(
            "a Jacobian file of the measured row needs one fiber and one wavelength \
             ([[optics.fibers]], [bands.mono])"
                .into(),
        ));
    }
    if model.controlled() != m.actuators.as_slice() {
        return Err(RunsError::Input(
            "the measurement's actuators are not the configuration's controlled ones".into(),
        ));
    }
    let root = model.norm(0).sqrt();
    let g = m.jacobian().map(|v| v * root);
    let optics =
        serde_json::to_string(&cfg.optics).map_err(|e| RunsError::Failed(e.to_string()))?;
    Ok(JacobianFile::new(&model, &g, &cfg.bench.name, &optics))
}
