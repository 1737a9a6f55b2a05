//! Broadband fiber EFC read by a spectrometer behind the fiber
//! ([`Readout::Spectrometer`]): every DM state is read once, and the
//! reading carries one power per control channel (wavelength) and fibxel,
//! so each probe has one amplitude for all channels.
//!
//! One pairwise estimate of every channel per iteration, with the stacked
//! Jacobian G = [G₀; G₁; …] ([`LoopModel::stacked`]) as the Jacobian of
//! the spectrum: the unprobed spectrum i₀ (channel 0's readings first, each
//! channel in its own model power units, NI_c × P0_c), the probe plan of
//! [`spectrometer_plan`] (one amplitude for every channel, the smallest of
//! the elements' own schedules, [`LoopModel::probe_plan`]), then each pair
//! ± measured as whole spectra. The daemons' estimator and supervisor do
//! the same arithmetic over the bus ([`LoopModel::stacked`] and
//! [`LoopModel::probe_plan`] of the spectrum's values, which
//! [`spectrometer_plan`] makes in one call), so that the bus loop equals
//! this one.
//!
//! With `[estimator] kind = "ekf"` the same DM states feed one EKF over
//! the stacked Jacobian's rows ([`Simulation::spectrometer_ekf_estimate`]):
//! every channel's fibxel is an element of its own (in its channel's power
//! units), every spectrum one update, the probe amplitude the smallest of
//! the elements' own ([`crate::ekf::fiber_probe_amplitude`]). A channel
//! that saturated is left out of that update; the estimator daemon does the
//! same with the `photodiode/spectrum` it receives. With a model of both
//! polarizations (`[control] opposite_polarization` η > 0) the filter is
//! the 5-state one over the stacked G₊ and G₋
//! ([`Simulation::spectrometer_pol_estimate`]), every pair every
//! iteration; a spectrum with a saturated channel is then refused whole.

use super::{EstimatorKind, Mode, Readout, SimError, Simulation};
use crate::engine::{Linearization, LoopModel, ProbePlan};

use efc_optics::C64;
use nalgebra::{DMatrix, DVector};

/// The spectrometer's Jacobian and probe plan at linearisation `lin`:
/// G = [`LoopModel::stacked`]`(lin)` [√power / m] (every channel's block,
/// channel 0's rows first) and [`LoopModel::probe_plan`]`(G, i0)`, whose
/// amplitude [m] is scheduled from the unprobed spectrum `i0` (in fiber
/// mode the smallest of its elements' own schedules) [model power units
/// of each channel: NI_c × P0_c of the model],
/// `G.nrows()` values in G's row order. The estimate of its pairs is in
/// G's row order too, the order of the per-channel estimates concatenated.
pub fn spectrometer_plan(
    engine: &LoopModel,
    lin: &Linearization,
    i0: &[f64],
) -> (DMatrix<C64>, ProbePlan) {
    let g = LoopModel::stacked(lin);
    let plan = engine.probe_plan(&g, i0);
    (g, plan)
}

impl Simulation {
    /// Whether this run's estimates are one spectrometer pairwise estimate
    /// of every channel per iteration (fiber mode, pairwise, a
    /// spectrometer).
    pub(super) fn spectrometer_pairwise(&self) -> bool {
        self.reads_spectra() && self.settings.estimator == EstimatorKind::Pairwise
    }

    /// Whether this run's estimates are per-band pairwise estimates (fiber
    /// mode, pairwise, [`Readout::PerBand`]).
    pub(super) fn per_band_pairwise(&self) -> bool {
        self.settings.mode == Mode::Fiber
            && self.settings.readout == Readout::PerBand
            && self.settings.estimator == EstimatorKind::Pairwise
    }

    /// Whether this run's estimates are one spectrometer EKF of every
    /// channel (fiber mode, the EKF, a spectrometer).
    pub(super) fn spectrometer_ekf(&self) -> bool {
        self.reads_spectra() && self.settings.estimator == EstimatorKind::Ekf
    }

    /// Whether the fiber's light is read by a spectrometer (fiber mode,
    /// [`Readout::Spectrometer`]).
    pub(super) fn reads_spectra(&self) -> bool {
        self.settings.mode == Mode::Fiber && self.settings.readout == Readout::Spectrometer
    }

    /// The spectrum of command `u` [model power units of each channel]:
    /// one DM state, every control channel's readings in channel order
    /// (each by its own detector, [`Self::photodiode`], its own noise
    /// draws).
    pub fn measure_spectrum(&mut self, u: &DVector<f64>) -> Vec<f64> {
        self.states += 1;
        let n = self.engine.bench().channels().len();
        (0..n).flat_map(|c| self.read(c, u)).collect()
    }

    /// Which values of spectrum `values` [model power units, channel
    /// order] sit at their channel detector's full scale (none without a
    /// detector model).
    pub(super) fn spectrum_saturation(&self, values: &[f64]) -> Vec<bool> {
        let n = self.engine.bench().channels().len().max(1);
        let per = (values.len() / n).max(1);
        (values.chunks(per).enumerate())
            .flat_map(|(c, v)| self.channel_saturation(c, v))
            .collect()
    }

    /// Which of control channel `c`'s readings `values` [model power
    /// units] sit at its detector's full scale (none without one).
    fn channel_saturation(&self, c: usize, values: &[f64]) -> Vec<bool> {
        let pd = self.photodiode(c);
        let norm = self.engine.norm(c);
        (values.iter())
            .map(|v| pd.as_ref().is_some_and(|pd| pd.saturated(v / norm)))
            .collect()
    }

    /// The spectrometer's pairwise estimate at linearisation `lin` (see the
    /// module doc): per control channel its field [model √power], the
    /// probe amplitude [m] and the worst condition number of H (at least 1).
    /// An element whose channel saturated in one of the iteration's
    /// spectra (but not every element) is left out, as over the bus: its
    /// field zero, so that EFC asks no change of it.
    pub(super) fn spectrometer_estimate(
        &mut self,
        lin: &Linearization,
    ) -> Result<(Vec<Vec<C64>>, f64, f64), SimError> {
        let u0 = self.command.clone();
        let i0 = self.measure_spectrum(&u0);
        let (_, plan) = spectrometer_plan(&self.engine, lin, &i0);
        let mut excluded = self.spectrum_saturation(&i0);
        let (mut field, worst) = self.probe_pairs(&plan, i0, |s, u| {
            let v = s.measure_spectrum(u);
            for (e, x) in excluded.iter_mut().zip(s.spectrum_saturation(&v)) {
                *e |= x;
            }
            v
        })?;
        leave_out(field.iter_mut(), &excluded);
        let mut field = field.into_iter();
        let per_channel = lin
            .blocks
            .iter()
            .map(|b| field.by_ref().take(b.nrows()).collect())
            .collect();
        Ok((per_channel, plan.amplitude_m, worst))
    }

    /// The per-band pairwise estimate at linearisation `lin`
    /// ([`Readout::PerBand`]): the unprobed spectrum read once (one DM
    /// state, every band), then band by band, the last first (behind a
    /// filter it is where the unprobed sweep ended), band c's plan from
    /// its own block and unprobed values ([`LoopModel::per_band_plans`])
    /// and each of its probes a DM state read in band c alone. The daemons do
    /// the same over the bus (the supervisor's plan, the estimator's
    /// feed). Returns per control channel its field [model √power], the
    /// largest band's probe amplitude [m] and the worst condition number
    /// of H (at least 1); saturated elements are left out as in
    /// [`Self::spectrometer_estimate`].
    pub fn per_band_estimate(
        &mut self,
        lin: &Linearization,
    ) -> Result<(Vec<Vec<C64>>, f64, f64), SimError> {
        let u0 = self.command.clone();
        let i0 = self.measure_spectrum(&u0);
        let mut excluded = self.spectrum_saturation(&i0);
        let mut per_channel = vec![Vec::new(); lin.blocks.len()];
        let (mut amplitude, mut worst) = (0.0f64, 1.0f64);
        for (c, rows, plan) in self.engine.per_band_plans(lin, &i0) {
            let (field, w) = self.probe_pairs(&plan, i0[rows.clone()].to_vec(), |s, u| {
                let v = s.measure(c, u);
                for (e, x) in excluded[rows.clone()]
                    .iter_mut()
                    .zip(s.channel_saturation(c, &v))
                {
                    *e |= x;
                }
                v
            })?;
            amplitude = amplitude.max(plan.amplitude_m);
            worst = worst.max(w);
            per_channel[c] = field;
        }
        leave_out(per_channel.iter_mut().flatten(), &excluded);
        Ok((per_channel, amplitude, worst))
    }
}

/// Zeroes the elements of `field` (in stacked order) that `excluded`
/// marks, so that EFC asks no change of them — unless every element is
/// excluded (the run then ends on the saturation, as over the bus).
fn leave_out<'a>(field: impl Iterator<Item = &'a mut C64>, excluded: &[bool]) {
    if excluded.iter().all(|&e| e) {
        return;
    }
    for (x, _) in field.zip(excluded).filter(|(_, e)| **e) {
        *x = C64::new(0.0, 0.0);
    }
}
