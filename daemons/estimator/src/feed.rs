//! One mode's estimation: the pairwise estimator fed one measurement at a
//! time, and the linearisation it estimates at.

use crate::estimate_kind;
use efc_bus::clock::now_ns;
use efc_bus::schema::{EstimateHeader, MeasureRequest, MeasureRole};
use efc_kit::LoopKit;
use efc_kit::ahead::Ahead;
use efc_wfsc::engine::Linearization;
use efc_wfsc::estimator::{Estimator, Measurement, PairwiseEstimator, Sign, Step};
use nalgebra::DVector;

/// The estimation state of one mode.
#[derive(Default)]
pub struct Feed {
    /// The Jacobian at the command of the iteration being estimated,
    /// computed when that command was published.
    pub lin: Ahead<Linearization>,
    /// (iteration, the estimators of its bands, first request, the
    /// unprobed DM state it estimates: its `dm/applied` sequence number).
    pub current: Option<(u64, Vec<Band>, u64, u64)>,
    /// The elements whose channel saturated in a reading of the current
    /// iteration: left out of its estimate (zero: no change asked of them).
    pub excluded: Vec<bool>,
}

/// An estimate: its header (`seq` still 0) and the field, (re, im) pairs.
pub type Answer = Option<(EstimateHeader, Vec<f64>)>;

/// One pairwise estimate of an iteration: of every element read at once
/// (`band` None), or of one band's elements alone (a per-band plan,
/// `[control.probes] per_band`), in the order the plan runs them.
pub struct Band {
    /// The band its probes are read in (`MeasureRequest::band`), or None.
    band: Option<usize>,
    /// Its elements' rows among the reading's values.
    rows: std::ops::Range<usize>,
    est: PairwiseEstimator,
}

/// Feeds one measurement (`values` in model units, one per sensed element;
/// `saturated`: the elements whose channel saturated, or empty) of request
/// `req`; returns the estimate when it completes an iteration.
pub fn feed(
    kit: &LoopKit,
    f: &mut Feed,
    command: &DVector<f64>,
    req: &MeasureRequest,
    values: Vec<f64>,
    saturated: &[bool],
) -> anyhow::Result<Answer> {
    let role = MeasureRole::from_u32(req.role);
    if role == Some(MeasureRole::Unprobed) {
        f.excluded = vec![false; values.len()];
    }
    for (e, &s) in f.excluded.iter_mut().zip(saturated) {
        *e |= s;
    }
    match role {
        Some(MeasureRole::Unprobed) => {
            let l = f.lin.for_iteration(
                req.iteration,
                |i, h| kit.relinearize(i, h),
                || kit.engine.linearize(command),
            )?;
            let n = values.len();
            // One control channel: its block; several (a spectrometer's
            // wavelengths), every channel read at once: the stacked
            // Jacobian, one probe amplitude for all; or per band, each
            // band's block at its own amplitude, as the supervisor plans.
            let plans = if l.blocks.len() > 1 && kit.engine.control().probes.per_band {
                (kit.engine.per_band_plans(l, &values).into_iter())
                    .map(|(c, rows, plan)| (Some(c), rows, plan))
                    .collect()
            } else if l.blocks.len() == 1 {
                vec![(None, 0..n, kit.engine.probe_plan(&l.blocks[0], &values))]
            } else {
                let g = efc_wfsc::engine::LoopModel::stacked(l);
                vec![(None, 0..n, kit.engine.probe_plan(&g, &values))]
            };
            let mut bands = Vec::with_capacity(plans.len());
            for (band, rows, plan) in plans {
                let mut est = PairwiseEstimator::new(rows.len(), kit.engine.pairs());
                est.begin(plan.responses);
                if let Err(e) = est.update(&Measurement::Intensity {
                    step: Step::Unprobed,
                    values: values[rows.clone()].to_vec(),
                }) {
                    return dropped(f, req, &e);
                }
                bands.push(Band { band, rows, est });
            }
            f.current = Some((req.iteration, bands, req.req_seq, req.dm_applied_seq));
            Ok(None)
        }
        Some(MeasureRole::Probe) => probe(kit, f, req, values),
        _ => Ok(None),
    }
}

/// Feeds a probed measurement; the estimate when it is the last probe's.
fn probe(
    kit: &LoopKit,
    f: &mut Feed,
    req: &MeasureRequest,
    values: Vec<f64>,
) -> anyhow::Result<Answer> {
    let pairs = kit.engine.pairs();
    let Some((it, bands, first, unprobed)) = f.current.as_mut() else {
        return Ok(None);
    };
    if *it != req.iteration || req.probe_index < 0 {
        return Ok(None);
    }
    if req.req_seq < *first {
        // Asked before this iteration's unprobed measurement: a probe of an
        // attempt the supervisor started again.
        tracing::info!(
            req = req.req_seq,
            "probe reading of an abandoned attempt ignored"
        );
        return Ok(None);
    }
    let sign = if req.probe_sign > 0 {
        Sign::Plus
    } else {
        Sign::Minus
    };
    let band = usize::try_from(req.band).ok();
    let Some(at) = bands.iter().position(|b| b.band == band) else {
        let why = efc_wfsc::estimator::EstimatorError::Unexpected(format!(
            "a probe read in band {} of a plan of bands {:?}",
            req.band,
            bands.iter().map(|b| b.band).collect::<Vec<_>>()
        ));
        return dropped(f, req, &why);
    };
    let b = &mut bands[at];
    let Some(values) = values.get(b.rows.clone()) else {
        let why = efc_wfsc::estimator::EstimatorError::Unexpected(format!(
            "{} values, band {:?} has rows {:?}",
            values.len(),
            b.band,
            b.rows
        ));
        return dropped(f, req, &why);
    };
    if let Err(e) = b.est.update(&Measurement::Intensity {
        step: Step::Probe {
            k: req.probe_index as usize,
            sign,
        },
        values: values.to_vec(),
    }) {
        return dropped(f, req, &e);
    }
    if at + 1 != bands.len() || req.probe_index as usize != pairs - 1 || sign != Sign::Minus {
        return Ok(None);
    }
    // Every band's estimate, in row order (the plan ran the last first).
    let mut order: Vec<&Band> = bands.iter().collect();
    order.sort_by_key(|b| b.rows.start);
    let mut field = Vec::new();
    let mut quality = Vec::new();
    for b in order {
        match b.est.estimate() {
            Ok(e) => {
                field.extend(e.field);
                quality.extend(e.quality.first().copied());
            }
            Err(e) => return dropped(f, req, &e),
        }
    }
    let excluded: Vec<usize> = (f.excluded.iter().enumerate())
        .filter_map(|(j, &x)| x.then_some(j))
        .collect();
    if !excluded.is_empty() {
        tracing::warn!(
            iteration = *it,
            elements = ?excluded,
            "saturated channels left out of this estimate (their fibxels held)"
        );
        for &j in &excluded {
            if let Some(x) = field.get_mut(j) {
                *x = efc_optics::C64::new(0.0, 0.0);
            }
        }
    }
    // One estimate: its quality, as before; per band, the worst band's.
    let q = quality
        .into_iter()
        .reduce(|a, b| if b.condition > a.condition { b } else { a });
    let h = EstimateHeader {
        seq: 0,
        iteration: *it,
        t_write_ns: now_ns(),
        first_req_seq: *first,
        last_req_seq: req.req_seq,
        // The field estimated is the unprobed state's, not the last probe's.
        dm_applied_seq: *unprobed,
        condition: q.map_or(f64::NAN, |q| q.condition),
        residual: q.map_or(f64::NAN, |q| q.residual),
        kind: estimate_kind(kit.mode(), 1) as u32,
        n: field.len() as u32,
        n_wavelengths: kit.engine.bench().channels().len() as u32,
        has_covariance: 0,
    };
    let data: Vec<f64> = field.iter().flat_map(|z| [z.re, z.im]).collect();
    f.current = None;
    Ok(Some((h, data)))
}

/// A measurement that does not fit the iteration being estimated (a probe
/// of another plan, a pair missing after a retried step, a non-finite
/// value): the iteration's estimate is abandoned, saying why, and the
/// estimator goes on with the next unprobed measurement (the supervisor,
/// which then hears no control update, says so).
fn dropped(
    f: &mut Feed,
    req: &MeasureRequest,
    why: &efc_wfsc::estimator::EstimatorError,
) -> anyhow::Result<Answer> {
    tracing::error!(
        req = req.req_seq,
        iteration = req.iteration,
        "no estimate for this iteration: {why}"
    );
    f.current = None;
    Ok(None)
}
