//! The channels of the fiber detector: what one reading measures. A
//! photodiode reads each fiber's band-integrated light (one channel per
//! fiber); a spectrometer (`[photodiode] backend = "sim-spectrometer"`)
//! reads each wavelength of `[bands] broad` in each fiber, every channel at
//! once, each with its share of the photons. Channels are ordered
//! wavelength-major, then fiber (channel = wavelength index × fibers +
//! fiber): the order of the model's elements across its control channels,
//! so that a reading's values line up with the stacked Jacobian's rows.

use efc_bus::schema::{
    PhotodiodeReading, READING_CHANNEL_SATURATED, READING_NOT_READ, SPECTRUM_FIELDS, SpectrumHeader,
};
use efc_hw::detectors::PhotodiodeModel;
use efc_hw::devices::{PdChannel, PhotodiodeParams, is_spectrometer};
use efc_optics::Band;
use efc_wfsc::noise::PhotodiodeNoise;

/// The channels one reading of the fiber detector carries, with their
/// calibrations and wavelength bands.
#[derive(Debug, Clone, PartialEq)]
pub struct Channels {
    /// What each channel senses and its detector, in channel order.
    pub specs: Vec<PdChannel>,
    /// Each channel's wavelength band (start, end) [m]: the band's whole
    /// span for a photodiode, the half-way points to the neighbouring
    /// wavelengths for a spectrometer's channel.
    pub bands_m: Vec<(f64, f64)>,
    /// Each channel's weight in the band (its wavelength's; Σ over one
    /// fiber's channels = 1).
    pub weights: Vec<f64>,
    /// Fibers read.
    pub n_fibers: usize,
    /// Wavelengths read per fiber (1 for a photodiode).
    pub n_wavelengths: usize,
    /// The detector of a reading's summary: the photodiode model of the
    /// whole band (`[plant.photodiode]`), whose ADU the summary's mean is in.
    pub summary_model: PhotodiodeModel,
}

impl Channels {
    /// The channels of `[photodiode]` `p` behind `n_fibers` fibers, with the
    /// detector noise `noise` (`[plant.photodiode]`; None: noiseless) over
    /// `p.samples_per_reading` samples; a spectrometer resolves `broad`
    /// (`[bands] broad`), a photodiode integrates `band` (the run's light).
    pub fn new(
        p: &PhotodiodeParams,
        noise: Option<&PhotodiodeNoise>,
        n_fibers: usize,
        band: &Band,
        broad: &Band,
    ) -> Channels {
        let spr = p.samples_per_reading;
        let n_fibers = n_fibers.max(1);
        let summary_model = PhotodiodeModel::new(noise, spr);
        if !is_spectrometer(&p.backend) {
            let span = span(&band.wavelengths_m);
            return Channels {
                specs: (0..n_fibers)
                    .map(|fiber| PdChannel {
                        fiber,
                        wavelength: None,
                        model: summary_model.clone(),
                    })
                    .collect(),
                bands_m: vec![span; n_fibers],
                weights: vec![1.0; n_fibers],
                n_fibers,
                n_wavelengths: 1,
                summary_model,
            };
        }
        let edges = channel_bands(&broad.wavelengths_m);
        let (mut specs, mut bands_m, mut weights) = (Vec::new(), Vec::new(), Vec::new());
        for (w, (&weight, &edge)) in broad.weights.iter().zip(&edges).enumerate() {
            for fiber in 0..n_fibers {
                specs.push(PdChannel {
                    fiber,
                    wavelength: Some(w),
                    model: PhotodiodeModel::new(noise.map(|n| n.channel(weight)).as_ref(), spr),
                });
                bands_m.push(edge);
                weights.push(weight);
            }
        }
        Channels {
            specs,
            bands_m,
            weights,
            n_fibers,
            n_wavelengths: broad.wavelengths_m.len(),
            summary_model,
        }
    }

    /// Number of channels.
    pub fn len(&self) -> usize {
        self.specs.len()
    }

    /// Whether there is no channel (never, for channels built by [`Self::new`]).
    pub fn is_empty(&self) -> bool {
        self.specs.is_empty()
    }

    /// Whether a reading is one channel's (a photodiode behind one fiber):
    /// its summary is the reading itself, and no spectrum is published.
    pub fn is_single(&self) -> bool {
        self.specs.len() == 1
    }

    /// Channel `k`'s mean reading `mean_adu` [ADU] as SMF NI (its power
    /// relative to its wavelength's P0).
    pub fn ni(&self, k: usize, mean_adu: f64) -> f64 {
        self.specs[k].model.relative_power(mean_adu)
    }

    /// The summary of the channels' readings `readings` (one per channel,
    /// in channel order, of one request): the band's SMF NI of fiber 0,
    /// Σ weight × NI over its channels, as a reading of the band's
    /// photodiode ([`Self::summary_model`], the unit of the supervisor's
    /// and the run products' SMF NI); its variance propagated from the
    /// channels' (independent); the flags of every channel. A channel with
    /// saturated samples sets [`READING_CHANNEL_SATURATED`] (its values are
    /// left out of the estimate, the others are used); the saturated
    /// samples are counted only when every channel has some (the reading
    /// then measures the ADC's range, not the light). Channels not read
    /// ([`READING_NOT_READ`]: a request of one band) are left out, the
    /// weights of those read renormalised to 1, and the flag kept. One
    /// channel: that channel's reading, unchanged.
    pub fn summary(&self, readings: &[PhotodiodeReading]) -> PhotodiodeReading {
        let first = readings.first().copied().unwrap_or_default();
        if readings.len() <= 1 {
            return first;
        }
        let sm = &self.summary_model;
        // d ADU / d NI of the summary, and of channel k.
        let gain = |m: &PhotodiodeModel| m.electrons_at_p0 / m.electrons_per_adu();
        let read = |r: &&PhotodiodeReading| r.flags & READING_NOT_READ == 0;
        // A request of one band: the weights of its channels, renormalised.
        let partial = !readings.iter().all(|r| read(&r));
        let w_read: f64 = (readings.iter().enumerate())
            .filter(|(k, r)| read(r) && self.specs.get(*k).is_some_and(|s| s.fiber == 0))
            .map(|(k, _)| self.weights[k])
            .sum();
        let (mut ni, mut var) = (0.0, 0.0);
        for (k, r) in readings.iter().enumerate() {
            if self.specs.get(k).is_none_or(|s| s.fiber != 0) || !read(&r) {
                continue;
            }
            let w = if partial {
                self.weights[k] / w_read
            } else {
                self.weights[k]
            };
            ni += w * self.ni(k, r.mean);
            let scale = w * gain(sm) / gain(&self.specs[k].model);
            var += scale * scale * r.variance;
        }
        if partial && w_read <= 0.0 {
            (ni, var) = (f64::NAN, f64::NAN);
        }
        let all = readings.iter().filter(read).all(|r| r.saturated > 0);
        let some = readings.iter().any(|r| r.saturated > 0);
        let flags = readings.iter().fold(0, |f, r| f | r.flags);
        PhotodiodeReading {
            mean: (ni * sm.electrons_at_p0 + sm.dark_e) / sm.electrons_per_adu(),
            variance: var,
            // The whole reading's span: the channels read (behind a
            // filter, one after another).
            t0_ns: readings
                .iter()
                .filter(read)
                .map(|r| r.t0_ns)
                .min()
                .unwrap_or(0),
            t1_ns: readings
                .iter()
                .filter(read)
                .map(|r| r.t1_ns)
                .max()
                .unwrap_or(0),
            saturated: if all {
                readings.iter().map(|r| r.saturated).sum()
            } else {
                0
            },
            flags: if some && !all {
                flags | READING_CHANNEL_SATURATED
            } else {
                flags
            },
            fiber: 0,
            ..first
        }
    }

    /// The `photodiode/spectrum` message of the channels' readings
    /// `readings` (channel order) of one request: its header and payload
    /// ([`SPECTRUM_FIELDS`] values a channel).
    pub fn spectrum(&self, readings: &[PhotodiodeReading]) -> (SpectrumHeader, Vec<f64>) {
        let first = readings.first().copied().unwrap_or_default();
        let h = SpectrumHeader {
            seq: first.seq,
            req_seq: first.req_seq,
            dm_applied_seq: first.dm_applied_seq,
            t0_ns: readings.iter().map(|r| r.t0_ns).min().unwrap_or(0),
            t1_ns: readings.iter().map(|r| r.t1_ns).max().unwrap_or(0),
            t_write_ns: 0,
            n_channels: readings.len() as u32,
            n_fibers: self.n_fibers as u32,
            n: readings.iter().map(|r| r.n).min().unwrap_or(0),
            flags: readings.iter().fold(0, |f, r| f | r.flags),
        };
        let mut payload = Vec::with_capacity(SPECTRUM_FIELDS * readings.len());
        for (r, &(lo, hi)) in readings.iter().zip(&self.bands_m) {
            payload.extend([lo, hi, r.mean, r.variance, f64::from(r.saturated)]);
        }
        (h, payload)
    }

    /// Which channels of spectrum payload `payload` had saturated samples.
    pub fn saturated(payload: &[f64]) -> Vec<bool> {
        payload
            .chunks(SPECTRUM_FIELDS)
            .map(|c| c[4] > 0.0)
            .collect()
    }

    /// Checks that spectrum `h` with `payload` is one of these channels':
    /// its channel count, fibers, length and bands; the reason if not.
    pub fn check(&self, h: &SpectrumHeader, payload: &[f64]) -> Result<(), String> {
        if h.n_channels as usize != self.len() || h.n_fibers as usize != self.n_fibers {
            return Err(format!(
                "a spectrum of {} channels and {} fibers, the detector has {} channels of {} fibers",
                h.n_channels,
                h.n_fibers,
                self.len(),
                self.n_fibers
            ));
        }
        if payload.len() != SPECTRUM_FIELDS * self.len() {
            return Err(format!(
                "a spectrum payload of {} values, {} channels need {}",
                payload.len(),
                self.len(),
                SPECTRUM_FIELDS * self.len()
            ));
        }
        for (k, (c, &(lo, hi))) in payload
            .chunks(SPECTRUM_FIELDS)
            .zip(&self.bands_m)
            .enumerate()
        {
            let close = |a: f64, b: f64| (a - b).abs() <= 1e-6 * b.abs().max(1e-12);
            if !close(c[0], lo) || !close(c[1], hi) {
                return Err(format!(
                    "channel {k} spans {:.2}–{:.2} nm, the configured one {:.2}–{:.2} nm",
                    c[0] * 1e9,
                    c[1] * 1e9,
                    lo * 1e9,
                    hi * 1e9
                ));
            }
        }
        Ok(())
    }
}

/// Collects the channels' readings of each request into the request's
/// whole set (every channel integrates the same samples of the same
/// requests, but each channel's integrator answers on its own).
#[derive(Debug, Default)]
pub struct Gather {
    n: usize,
    pending: std::collections::BTreeMap<u64, Vec<Option<PhotodiodeReading>>>,
}

/// Requests a [`Gather`] keeps waiting for their other channels, at most
/// (the oldest is dropped beyond it).
const GATHER_KEEP: usize = 64;

impl Gather {
    /// A gatherer of `n` channels' readings.
    pub fn new(n: usize) -> Gather {
        Gather {
            n: n.max(1),
            pending: Default::default(),
        }
    }

    /// Takes channel `k`'s reading `r`; returns the readings of `r`'s
    /// request, in channel order, once every channel's is in. A channel
    /// index out of range is ignored.
    pub fn add(&mut self, k: usize, r: PhotodiodeReading) -> Option<Vec<PhotodiodeReading>> {
        if k >= self.n {
            return None;
        }
        if self.n == 1 {
            return Some(vec![r]);
        }
        let slot = self
            .pending
            .entry(r.req_seq)
            .or_insert_with(|| vec![None; self.n]);
        slot[k] = Some(r);
        let done = slot.iter().all(Option::is_some);
        if done {
            let set = self.pending.remove(&r.req_seq)?;
            return set.into_iter().collect();
        }
        while self.pending.len() > GATHER_KEEP {
            self.pending.pop_first();
        }
        None
    }

    /// Requests waiting for some of their channels.
    pub fn waiting(&self) -> usize {
        self.pending.len()
    }
}

/// The span (shortest, longest) of `wavelengths` [m].
fn span(wavelengths: &[f64]) -> (f64, f64) {
    let lo = wavelengths.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = wavelengths
        .iter()
        .copied()
        .fold(f64::NEG_INFINITY, f64::max);
    (lo, hi)
}

/// Each wavelength's channel band [m]: from half-way to the wavelength
/// before to half-way to the one after (the outer channels as wide on
/// their open side); a single wavelength is a channel of no width.
fn channel_bands(wavelengths: &[f64]) -> Vec<(f64, f64)> {
    let n = wavelengths.len();
    (0..n)
        .map(|i| {
            let l = wavelengths[i];
            let before = (i > 0).then(|| (l - wavelengths[i - 1]) / 2.0);
            let after = (i + 1 < n).then(|| (wavelengths[i + 1] - l) / 2.0);
            let (b, a) = match (before, after) {
                (Some(b), Some(a)) => (b, a),
                (Some(b), None) => (b, b),
                (None, Some(a)) => (a, a),
                (None, None) => (0.0, 0.0),
            };
            (l - b, l + a)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params(backend: &str) -> PhotodiodeParams {
        let mut p: PhotodiodeParams = toml::from_str("").expect("defaults");
        p.backend = backend.into();
        p
    }

    fn broad() -> Band {
        Band {
            wavelengths_m: vec![600e-9, 625e-9, 650e-9],
            weights: vec![0.25, 0.5, 0.25],
        }
    }

    fn noise() -> PhotodiodeNoise {
        PhotodiodeNoise {
            electrons_at_p0: 1e9,
            read_noise_e: 3.0,
            dark_e: 10.0,
            adc_bits: 16,
            full_scale_e: 1e9,
        }
    }

    #[test]
    fn a_spectrometer_reads_every_wavelength_of_every_fiber_in_order() {
        let c = Channels::new(&params("sim-spectrometer"), None, 2, &broad(), &broad());
        assert_eq!((c.len(), c.n_wavelengths, c.n_fibers), (6, 3, 2));
        let order: Vec<_> = c.specs.iter().map(|s| (s.wavelength, s.fiber)).collect();
        assert_eq!(order[..3], [(Some(0), 0), (Some(0), 1), (Some(1), 0)]);
        // Bands meet half-way and the outer ones are as wide as their
        // neighbour gap (to the rounding of 25 nm / 2 in metres).
        let near =
            |a: (f64, f64), b: (f64, f64)| (a.0 - b.0).abs() < 1e-18 && (a.1 - b.1).abs() < 1e-18;
        assert!(
            near(c.bands_m[0], (587.5e-9, 612.5e-9)),
            "{:?}",
            c.bands_m[0]
        );
        assert_eq!(c.bands_m[2].0, c.bands_m[0].1);
        assert!(
            near(c.bands_m[5], (637.5e-9, 662.5e-9)),
            "{:?}",
            c.bands_m[5]
        );
    }

    #[test]
    fn a_photodiode_reads_one_band_integrated_channel_per_fiber() {
        let c = Channels::new(&params("sim"), None, 1, &broad(), &broad());
        assert!(c.is_single());
        assert_eq!(c.bands_m, vec![(600e-9, 650e-9)]);
    }

    #[test]
    fn a_channel_gets_its_weight_of_the_photons() {
        let n = noise();
        let c = Channels::new(&params("sim-spectrometer"), Some(&n), 1, &broad(), &broad());
        let spr = params("sim").samples_per_reading as f64;
        for (s, w) in c.specs.iter().zip(&c.weights) {
            let want = n.electrons_at_p0 * w / spr;
            assert!((s.model.electrons_at_p0 - want).abs() <= 1e-9 * want);
            assert_eq!(s.model.read_noise_e, c.summary_model.read_noise_e);
        }
    }

    /// The summary is the band's SMF NI (Σ weight × NI) in the band
    /// photodiode's ADU, with the variance propagated: checked against the
    /// values computed by hand from the calibrations.
    #[test]
    fn the_summary_is_the_band_weighted_ni_of_fiber_0() {
        let n = noise();
        let c = Channels::new(&params("sim-spectrometer"), Some(&n), 1, &broad(), &broad());
        let ni = [1e-4, 2e-4, 4e-4];
        let readings: Vec<PhotodiodeReading> = (0..3)
            .map(|k| {
                let m = &c.specs[k].model;
                let (mean, var) = m.expected(ni[k]);
                PhotodiodeReading {
                    req_seq: 7,
                    mean,
                    variance: var,
                    n: 100,
                    saturated: k as u32,
                    ..Default::default()
                }
            })
            .collect();
        let s = c.summary(&readings);
        let band: f64 = ni.iter().zip(&c.weights).map(|(a, w)| a * w).sum();
        let got = c.summary_model.relative_power(s.mean);
        assert!((got - band).abs() <= 1e-12 * band, "{got} vs {band}");
        // Channels 1 and 2 saturated, channel 0 not: flagged, not counted.
        assert_eq!((s.req_seq, s.saturated), (7, 0));
        assert_eq!(s.flags, READING_CHANNEL_SATURATED);
        let (_, payload) = c.spectrum(&readings);
        assert_eq!(Channels::saturated(&payload), [false, true, true]);
        let mut every = readings.clone();
        every[0].saturated = 4;
        let s = c.summary(&every);
        assert_eq!((s.saturated, s.flags), (7, 0), "every channel: counted");
        // Var(Σ w NI_k) in the summary's ADU², from each channel's variance.
        let g = |m: &PhotodiodeModel| m.electrons_at_p0 / m.electrons_per_adu();
        let want: f64 = (0..3)
            .map(|k| {
                (c.weights[k] * g(&c.summary_model) / g(&c.specs[k].model)).powi(2)
                    * readings[k].variance
            })
            .sum();
        assert!((s.variance - want).abs() <= 1e-12 * want);
        // One channel: the reading itself.
        let one = Channels::new(&params("sim"), Some(&n), 1, &broad(), &broad());
        assert_eq!(one.summary(&readings[..1]), readings[0]);
    }

    /// A reading of one band (the others not read): its summary is that
    /// band's SMF NI of fiber 0, flagged; the others' NaN means unused.
    #[test]
    fn the_summary_of_one_band_is_that_bands_ni() {
        let n = noise();
        let c = Channels::new(&params("sim-filter"), Some(&n), 1, &broad(), &broad());
        let ni = 3e-5;
        let readings: Vec<PhotodiodeReading> = (0..3)
            .map(|k| {
                if k != 1 {
                    return PhotodiodeReading {
                        mean: f64::NAN,
                        flags: READING_NOT_READ,
                        t0_ns: 1,
                        ..Default::default()
                    };
                }
                let (mean, variance) = c.specs[k].model.expected(ni);
                PhotodiodeReading {
                    mean,
                    variance,
                    n: 100,
                    t0_ns: 50,
                    t1_ns: 60,
                    ..Default::default()
                }
            })
            .collect();
        let s = c.summary(&readings);
        let got = c.summary_model.relative_power(s.mean);
        assert!((got - ni).abs() <= 1e-12 * ni, "{got} vs {ni}");
        assert_eq!((s.flags, s.t0_ns, s.t1_ns), (READING_NOT_READ, 50, 60));
        assert!(s.variance.is_finite() && s.variance > 0.0);
        let none: Vec<_> = readings
            .iter()
            .map(|r| PhotodiodeReading {
                flags: READING_NOT_READ,
                ..*r
            })
            .collect();
        assert!(c.summary(&none).mean.is_nan(), "nothing read: no value");
    }

    #[test]
    fn a_request_is_whole_once_every_channel_answered_it() {
        let mut g = Gather::new(3);
        let r = |req_seq, mean| PhotodiodeReading {
            req_seq,
            mean,
            ..Default::default()
        };
        assert_eq!(g.add(2, r(5, 2.0)), None);
        assert_eq!(g.add(0, r(6, 0.5)), None);
        assert_eq!(g.add(0, r(5, 0.0)), None);
        assert_eq!(g.add(7, r(5, 9.0)), None, "no channel 7");
        let set = g.add(1, r(5, 1.0)).expect("request 5 whole");
        assert_eq!(
            set.iter().map(|r| r.mean).collect::<Vec<_>>(),
            [0.0, 1.0, 2.0]
        );
        assert_eq!(g.waiting(), 1, "request 6 waits for channels 1 and 2");
        assert_eq!(Gather::new(1).add(0, r(1, 3.0)), Some(vec![r(1, 3.0)]));
    }

    #[test]
    fn a_spectrum_of_other_channels_is_refused_saying_why() {
        let c = Channels::new(&params("sim-spectrometer"), None, 1, &broad(), &broad());
        let r = vec![PhotodiodeReading::default(); 3];
        let (h, p) = c.spectrum(&r);
        assert_eq!(c.check(&h, &p), Ok(()));
        let mut bad = h;
        bad.n_channels = 2;
        assert!(c.check(&bad, &p).unwrap_err().contains("2 channels"));
        let mut shifted = p.clone();
        shifted[0] += 5e-9;
        assert!(
            c.check(&h, &shifted)
                .unwrap_err()
                .contains("channel 0 spans")
        );
        assert!(c.check(&h, &p[..5]).unwrap_err().contains("payload"));
    }
}
