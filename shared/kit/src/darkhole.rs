//! The camera side of the loop: the dark-hole pixels of the model's camera
//! grid, the reduction of a `camera/frame` to normalized intensities at
//! those pixels, and the exposure that keeps them below the full well.
//!
//! **Layout.** A frame (efc-bus `FrameHeader` + `[f32]`) is row-major, row 0
//! at the bottom (y up), width fastest: pixel (r, c) of the model's camera
//! grid `bench.channels()[0].camera.output()` — at x = `grid.x(c)`, y =
//! `grid.y(r)` [λ0/D], the grid `efc_wfsc::jacobian::pixels_in_disc` lays
//! the dark hole on — is `px[r·width + c]`. That is how efc-plant emits its
//! camera irradiance and the simulated camera exposes it; the tests below
//! prove it with the model's own pixel read-out, a DM sine's satellite
//! spots and a tip-tilt offset.
//!
//! **Reduction.** 1 ADU = 1 e⁻ (efc-hw's `CameraModel`); the normalized
//! intensity (intensity / the non-coronagraphic peak) of a pixel is
//! NI = (ADU − offset) / e_peak(exposure), offset = bias + mean dark, e_peak
//! the electrons at the peak for that exposure — the reduction the
//! in-process simulation's camera noise model inverts. The pixel-mode
//! estimator takes NI × the model's non-coronagraphic peak
//! (`LoopModel::norm(0)` in pixel mode): see `LoopKit::frame_power`.

use efc_bus::schema::FrameHeader;
use efc_hw::detectors::CameraModel;
use efc_optics::Bench;
use efc_wfsc::engine::ProbePlan;
use efc_wfsc::jacobian::pixels_in_disc;
use efc_wfsc::noise::CameraNoise;

/// Fraction of the full well (above bias and dark) that
/// [`DarkHole::exposure_for`] gives the brightest dark-hole pixel.
pub const FULL_WELL_FILL: f64 = 0.5;

/// Shortest exposure [`DarkHole::exposure_for`] and the retakes go to, as a
/// fraction of the configured exposure.
pub const MIN_EXPOSURE_FRACTION: f64 = 1e-4;

/// The dark hole on the camera and the camera's calibration.
#[derive(Debug, Clone, PartialEq)]
pub struct DarkHole {
    pixels: Vec<(usize, usize)>,
    size: usize,
    camera: CameraModel,
    full_well_e: Option<f64>,
    exposure_s: f64,
}

/// A frame reduced to the dark hole.
#[derive(Debug, Clone, PartialEq)]
pub struct DarkHoleFrame {
    /// Normalized intensity of each dark-hole pixel (intensity / the
    /// non-coronagraphic peak), in [`DarkHole::pixels`] order.
    pub ni: Vec<f64>,
    /// Dark-hole pixels at the full well.
    pub saturated: usize,
    /// The frame's exposure [s].
    pub exposure_s: f64,
}

impl efc_sequencer::model::DarkHoleStats for DarkHoleFrame {
    fn saturated(&self) -> usize {
        self.saturated
    }
    fn pixels(&self) -> usize {
        self.ni.len()
    }
    fn mean_ni(&self) -> f64 {
        DarkHoleFrame::mean_ni(self)
    }
    fn max_ni(&self) -> f64 {
        DarkHoleFrame::max_ni(self)
    }
    fn exposure_s(&self) -> f64 {
        self.exposure_s
    }
}

impl DarkHoleFrame {
    /// Mean normalized intensity over the dark hole (NaN if it is empty).
    pub fn mean_ni(&self) -> f64 {
        self.ni.iter().sum::<f64>() / self.ni.len() as f64
    }

    /// Largest normalized intensity in the dark hole (−∞ if it is empty).
    pub fn max_ni(&self) -> f64 {
        self.ni.iter().copied().fold(f64::NEG_INFINITY, f64::max)
    }
}

/// A frame that cannot be reduced.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FrameError {
    /// The frame's size is not the camera's.
    #[error("frame of {width}×{height} px with {len} values; the camera is {size}×{size}")]
    Size {
        /// Header width [px].
        width: u32,
        /// Header height [px].
        height: u32,
        /// Payload length.
        len: usize,
        /// The camera's side [px].
        size: usize,
    },
    /// The exposure is not a positive time.
    #[error("frame exposure {0} s is not a positive time")]
    Exposure(f64),
}

impl DarkHole {
    /// The pixels of `bench`'s camera grid within `radius_lam0_d` [λ0/D] of
    /// each of `fibers` (positions [λ0/D]), in the order the pixel-mode
    /// `LoopModel` senses them; the camera of `noise` (none: noiseless) with
    /// its flux defined for `exposure_s` [s] (`[camera] exposure_s`).
    pub fn new(
        bench: &Bench,
        fibers: &[[f64; 2]],
        radius_lam0_d: f64,
        noise: Option<&CameraNoise>,
        exposure_s: f64,
    ) -> DarkHole {
        DarkHole {
            pixels: fibers
                .iter()
                .flat_map(|&f| pixels_in_disc(bench, f, radius_lam0_d))
                .collect(),
            size: bench.channels()[0].camera.output().n,
            camera: CameraModel::new(noise, exposure_s),
            full_well_e: noise.map(|n| n.full_well_e),
            exposure_s,
        }
    }

    /// The dark hole of kit parameters `p` on their model bench `bench`: the
    /// pixels within the control's radius of each fiber.
    pub fn of(bench: &Bench, p: &crate::KitParams) -> DarkHole {
        let fibers: Vec<[f64; 2]> = p.optics.fibers.iter().map(|f| f.position_lam0_d).collect();
        DarkHole::new(
            bench,
            &fibers,
            p.control.dark_hole_radius_lam0_d,
            p.camera.as_ref(),
            p.exposure_s,
        )
    }

    /// The dark-hole pixels (row, col) of the camera grid.
    pub fn pixels(&self) -> &[(usize, usize)] {
        &self.pixels
    }

    /// The camera's side [px].
    pub fn size(&self) -> usize {
        self.size
    }

    /// The configured exposure [s].
    pub fn exposure_s(&self) -> f64 {
        self.exposure_s
    }

    /// The shortest exposure the loop uses [s].
    pub fn min_exposure_s(&self) -> f64 {
        self.exposure_s * MIN_EXPOSURE_FRACTION
    }

    /// Reduces frame `px` [ADU] (header `h`) to the dark hole's normalized
    /// intensities; counts the dark-hole pixels at the full well when the
    /// header reports saturated pixels.
    pub fn reduce(&self, h: &FrameHeader, px: &[f32]) -> Result<DarkHoleFrame, FrameError> {
        let n = self.size;
        if h.width as usize != n || h.height as usize != n || px.len() != n * n {
            return Err(FrameError::Size {
                width: h.width,
                height: h.height,
                len: px.len(),
                size: n,
            });
        }
        if !(h.exposure_s.is_finite() && h.exposure_s > 0.0) {
            return Err(FrameError::Exposure(h.exposure_s));
        }
        let e_peak = self.camera.electrons_at_peak(h.exposure_s);
        let offset = self.camera.offset_adu();
        let values: Vec<f32> = self.pixels.iter().map(|&(r, c)| px[r * n + c]).collect();
        // The simulated camera clips at the full well and rounds to whole ADU.
        let saturated = match self.full_well_e {
            Some(fw) if h.saturated > 0 => {
                let top = fw.round() as f32;
                values.iter().filter(|&&v| v >= top).count()
            }
            _ => 0,
        };
        Ok(DarkHoleFrame {
            ni: values
                .iter()
                .map(|&v| (v as f64 - offset) / e_peak)
                .collect(),
            saturated,
            exposure_s: h.exposure_s,
        })
    }

    /// The exposure [s] for a dark hole whose brightest pixel is expected at
    /// normalized intensity `max_ni`: the configured exposure unless that
    /// would fill more than [`FULL_WELL_FILL`] of the well (above bias and
    /// dark), then the exposure that fills that much, at least
    /// [`DarkHole::min_exposure_s`]. A noiseless camera has no well: always
    /// the configured exposure.
    pub fn exposure_for(&self, max_ni: f64) -> f64 {
        let Some(fw) = self.full_well_e else {
            return self.exposure_s;
        };
        let rate = self.camera.electrons_at_peak(self.exposure_s) / self.exposure_s;
        let room = FULL_WELL_FILL * (fw - self.camera.offset_adu()).max(0.0);
        let t = room / (rate * max_ni.max(0.0));
        if t < self.exposure_s {
            t.max(self.min_exposure_s())
        } else {
            self.exposure_s
        }
    }
}

/// The brightest dark-hole normalized intensity expected under each probe
/// pair k of `plan` (either sign): max over the pixels p of
/// (√I0_p + |r_kp|)² / `norm`, the worst case of |E ± r|², with `i0` the
/// unprobed intensities and `plan.responses` the modelled probe fields,
/// both in the model's units, and `norm` the model's non-coronagraphic peak
/// in those units.
pub fn probed_peak_ni(i0: &[f64], plan: &ProbePlan, norm: f64) -> Vec<f64> {
    plan.responses
        .iter()
        .map(|r| {
            r.iter()
                .zip(i0)
                .map(|(r, &i)| (i.max(0.0).sqrt() + r.norm()).powi(2) / norm)
                .fold(0.0, f64::max)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use efc_hw::plant::Plant;
    use efc_optics::{C64, LinearOperator};
    use efc_wfsc::jacobian::Elements;
    use nalgebra::DVector;

    /// HCST-T at N = 64 with truth = model, noiseless (no `[plant]`).
    fn config() -> efc_config::Config {
        let text = std::fs::read_to_string(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../config/hcst-t.toml"
        ))
        .expect("the shipped config");
        let mut table: toml::Table = toml::from_str(&text).expect("TOML");
        table.remove("plant");
        table["optics"]["pupil_samples"] = toml::Value::Integer(64);
        efc_config::Config::from_toml(&toml::to_string(&table).expect("TOML"), "test")
            .expect("valid")
    }

    /// The kit parameters of `cfg`.
    fn params(cfg: &efc_config::Config) -> crate::KitParams {
        let band = |k| cfg.band(k).expect("band");
        let bands = crate::KitBands {
            mono: band(efc_config::BandKind::Mono),
            broad: band(efc_config::BandKind::Broad),
            light: band(cfg.bands.light),
        };
        crate::KitParams::new(
            &cfg.optics,
            bands,
            &cfg.control,
            &cfg.plant,
            &cfg.photodiode,
            &cfg.camera,
        )
    }

    /// What efc-camera publishes for the plant's light: noiseless, the
    /// configured exposure (2³⁰ ADU at the peak).
    fn frame(cfg: &efc_config::Config, irradiance: &[f64], n: usize) -> (FrameHeader, Vec<f32>) {
        let cam = CameraModel::new(None, cfg.camera.exposure_s);
        let mut rng = efc_optics::rng::SeededRng::new(1);
        let (px, saturated) = cam.expose(&mut rng, irradiance, cfg.camera.exposure_s);
        let h = FrameHeader {
            exposure_s: cfg.camera.exposure_s,
            width: n as u32,
            height: n as u32,
            saturated,
            ..Default::default()
        };
        (h, px)
    }

    /// The frame efc-plant + efc-camera produce, reduced at the dark hole,
    /// equals the model's own pixel read-out (`Elements::pixel_readout`,
    /// what the in-process simulation measures in pixel mode:
    /// |y|² / peak) at the same DM state, to the f32 rounding of the frame
    /// (relative 2⁻²⁴ per pixel; allowed 2·2⁻²⁴). The DM carries a poke
    /// that makes the dark hole asymmetric, and the same read-out at the
    /// transposed or mirrored pixels differs by far more, so this pins the
    /// (r, c) ↔ frame mapping.
    #[test]
    fn a_reduced_frame_equals_the_model_read_out_at_the_dark_hole() {
        let cfg = config();
        let band = efc_optics::Band::mono(cfg.optics.lambda0_nm);
        let bench = Bench::new(&cfg.optics, &band).expect("bench");
        let plant = Plant::new(&cfg.optics, &band, &cfg.plant, 1).expect("plant");
        let dh = DarkHole::of(&bench, &params(&cfg));
        assert!(dh.pixels().len() > 50, "{} pixels", dh.pixels().len());
        let n_act = bench.dm().n_actuators();
        let mut u = vec![0.0; n_act];
        u[5 * 12 + 7] = 5e-9;
        u[3 * 12 + 8] = -3e-9;
        let light = plant.light(&u, [0.0, 0.0]);
        let n = light.camera_size;
        let (h, px) = frame(&cfg, &light.camera, n);
        let got = dh.reduce(&h, &px).expect("reduce");
        assert_eq!(got.saturated, 0);

        let readout = |pixels: &[(usize, usize)]| -> Vec<f64> {
            let el = Elements::pixel_readout(&bench, 0, pixels);
            let surface = bench.dm().surface(&DVector::from_column_slice(&u));
            let vout = bench.vortex().forward(&bench.pupil_field(0, &surface));
            let peak = bench.channels()[0].peak;
            el.values(&vout)
                .iter()
                .map(|y: &C64| y.norm_sqr() / peak)
                .collect()
        };
        let want = readout(dh.pixels());
        let tol = 2.0 * f32::EPSILON as f64 / 2.0; // 2 · 2⁻²⁴
        for (i, (g, w)) in got.ni.iter().zip(&want).enumerate() {
            assert!(
                (g - w).abs() <= tol * w.abs() + 1e-300,
                "pixel {:?}: frame {g:e}, model {w:e}",
                dh.pixels()[i]
            );
        }
        let rel = |a: &[f64], b: &[f64]| -> f64 {
            let d: f64 = a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum();
            (d / b.iter().map(|y| y * y).sum::<f64>()).sqrt()
        };
        let transposed: Vec<(usize, usize)> = dh.pixels().iter().map(|&(r, c)| (c, r)).collect();
        let mirrored: Vec<(usize, usize)> =
            dh.pixels().iter().map(|&(r, c)| (n - 1 - r, c)).collect();
        let rotated: Vec<(usize, usize)> = dh
            .pixels()
            .iter()
            .map(|&(r, c)| (n - 1 - r, n - 1 - c))
            .collect();
        for (name, other) in [
            ("transposed", transposed),
            ("mirrored in y", mirrored),
            ("rotated by 180°", rotated),
        ] {
            let e = rel(&got.ni, &readout(&other));
            assert!(e > 0.1, "{name} pixels match too: {e}");
        }
    }

    /// A DM sine of (fx, fy) = (4, 2) cycles/D puts satellite spots at
    /// ±(4, 2) λ0/D (isolated from the static speckles by ±h frames); a
    /// tip-tilt of (3, 1) λ0/D moves the star's core there.
    /// The brightest frame pixels, mapped through the model's camera grid
    /// (x = grid.x(c), y = grid.y(r)), land within half a pixel of those spots.
    #[test]
    fn satellite_spots_and_tip_tilt_land_where_the_model_grid_says() {
        let cfg = config();
        let band = efc_optics::Band::mono(cfg.optics.lambda0_nm);
        let bench = Bench::new(&cfg.optics, &band).expect("bench");
        let plant = Plant::new(&cfg.optics, &band, &cfg.plant, 1).expect("plant");
        let grid = *bench.channels()[0].camera.output();
        let n_act = bench.dm().n_actuators();
        let pos = efc_wfsc::probes::actuator_positions(12, 10.0);
        let (fx, fy) = (4.0, 2.0);
        let sine: Vec<f64> = pos
            .iter()
            .map(|&(x, y)| 10e-9 * (2.0 * std::f64::consts::PI * (fx * x + fy * y)).cos())
            .collect();
        assert_eq!(sine.len(), n_act);
        let minus: Vec<f64> = sine.iter().map(|h| -h).collect();
        let flat = plant.light(&vec![0.0; n_act], [0.0, 0.0]);
        let plus = plant.light(&sine, [0.0, 0.0]);
        let minus = plant.light(&minus, [0.0, 0.0]);
        let n = flat.camera_size;
        let (h0, f0) = frame(&cfg, &flat.camera, n);
        let (h1, f1) = frame(&cfg, &plus.camera, n);
        let (_, f2) = frame(&cfg, &minus.camera, n);
        assert_eq!((h0.width, h1.width), (n as u32, n as u32));
        // The brightest pixel of the difference in each half plane x > 0, x < 0.
        let brightest = |img: &dyn Fn(usize) -> f64, half: f64| -> (f64, f64) {
            let mut best = (f64::NEG_INFINITY, 0.0, 0.0);
            for r in 0..n {
                for c in 0..n {
                    let (x, y) = (grid.x(c), grid.y(r));
                    if x * half > 1.0 && img(r * n + c) > best.0 {
                        best = (img(r * n + c), x, y);
                    }
                }
            }
            (best.1, best.2)
        };
        // I(+h) + I(−h) − 2 I(0) = 2 |E_spot|² (to second order in h): the
        // spots without their interference with the static speckles.
        let diff = |i: usize| f1[i] as f64 + f2[i] as f64 - 2.0 * f0[i] as f64;
        let px = 0.5 * grid.dx;
        for (half, want) in [(1.0, (fx, fy)), (-1.0, (-fx, -fy))] {
            let (x, y) = brightest(&diff, half);
            assert!(
                (x - want.0).abs() <= px && (y - want.1).abs() <= px,
                "satellite spot at ({x:.2}, {y:.2}) λ0/D, expected {want:?}"
            );
        }
        let tilted = plant.light(&vec![0.0; n_act], [3.0, 1.0]);
        let (_, ft) = frame(&cfg, &tilted.camera, n);
        let (x, y) = brightest(&|i| ft[i] as f64, 1.0);
        assert!(
            (x - 3.0).abs() <= px && (y - 1.0).abs() <= px,
            "tilted core at ({x:.2}, {y:.2}) λ0/D, expected (3, 1)"
        );
    }

    /// ADU → NI inverts the noisy camera's mean: bias + dark subtracted, the
    /// peak electrons of the frame's exposure; saturated dark-hole pixels
    /// are counted; `exposure_for` keeps the brightest pixel at half the
    /// well and never exceeds the configured exposure.
    #[test]
    fn reduction_and_exposure_of_a_noisy_camera() {
        let cfg = config();
        let band = efc_optics::Band::mono(cfg.optics.lambda0_nm);
        let bench = Bench::new(&cfg.optics, &band).expect("bench");
        let noise = CameraNoise {
            electrons_at_peak: 1e9,
            read_noise_e: 0.0,
            dark_e: 1.0,
            full_well_e: 1e5,
            bias_e: 100.0,
        };
        let t = 0.01;
        let dh = DarkHole::new(&bench, &[[4.0, 0.0]], 1.5, Some(&noise), t);
        let n = dh.size();
        let (r0, c0) = dh.pixels()[0];
        let (r1, c1) = dh.pixels()[1];
        let mut px = vec![101.0f32; n * n];
        // At 1 ms, e_peak = 1e8: NI 1e-5 is 1000 e⁻ above the offset.
        px[r0 * n + c0] = 1101.0;
        px[r1 * n + c1] = 1e5;
        let h = FrameHeader {
            exposure_s: 1e-3,
            width: n as u32,
            height: n as u32,
            saturated: 1,
            ..Default::default()
        };
        let f = dh.reduce(&h, &px).expect("reduce");
        assert!((f.ni[0] - 1e-5).abs() < 1e-15, "{}", f.ni[0]);
        assert_eq!(f.ni[2], 0.0);
        assert_eq!(f.saturated, 1);
        assert!(matches!(
            dh.reduce(&FrameHeader { width: 3, ..h }, &px),
            Err(FrameError::Size { .. })
        ));
        // Half the well above the offset: 0.5·(1e5 − 101) e⁻ at NI 1e-3 and
        // 1e11 e⁻/s at the peak.
        let want = 0.5 * (1e5 - 101.0) / (1e11 * 1e-3);
        assert!((dh.exposure_for(1e-3) / want - 1.0).abs() < 1e-12);
        assert_eq!(dh.exposure_for(1e-8), t);
        assert_eq!(dh.exposure_for(0.0), t);
        assert_eq!(dh.exposure_for(f64::NAN), t);
        assert_eq!(dh.exposure_for(1e3), dh.min_exposure_s());
        let noiseless = DarkHole::new(&bench, &[[4.0, 0.0]], 1.5, None, t);
        assert_eq!(noiseless.exposure_for(1.0), t);
    }

    /// The pixel kit, built in its thread by `Kits::prepare`, senses the
    /// dark hole in frame-reduction order, and its model units are NI × the
    /// model's non-coronagraphic peak; the fiber kit refuses camera input.
    #[test]
    fn the_pixel_kit_is_built_aside_and_takes_frames_in_peak_units() {
        let cfg = config();
        let mut kits = crate::Kits::new(&params(&cfg)).expect("fiber kit");
        assert!(kits.get(efc_wfsc::sim::Mode::Pixel).is_none());
        let t0 = std::time::Instant::now();
        while !kits.prepare(efc_wfsc::sim::Mode::Pixel).expect("pixel kit") {
            assert!(t0.elapsed().as_secs() < 120, "the pixel kit is not built");
            std::thread::sleep(std::time::Duration::from_millis(10));
        }
        let kit = kits.get(efc_wfsc::sim::Mode::Pixel).expect("built");
        assert_eq!(kit.mode(), efc_wfsc::sim::Mode::Pixel);
        assert_eq!(
            kit.engine.elements()[0].elements.len(),
            kit.dark_hole.pixels().len()
        );
        let peak = kit.engine.bench().channels()[0].peak;
        assert_eq!(kit.engine.norm(0), peak);
        let frame = DarkHoleFrame {
            ni: vec![1e-5; kit.dark_hole.pixels().len()],
            saturated: 0,
            exposure_s: 0.01,
        };
        let p = kit.frame_power(&frame).expect("pixel kit");
        assert!(p.iter().all(|&v| v == 1e-5 * peak));
        assert!(kits.fiber().frame_power(&frame).is_err());
    }

    /// The probed peak is the worst |E ± r|² = (|E| + |r|)² over the
    /// pixels, per probe, in NI: by hand for two pixels and two probes.
    #[test]
    fn probed_peak_is_the_worst_case_over_pixels() {
        let plan = ProbePlan {
            amplitude_m: 1e-9,
            shapes: vec![DVector::zeros(1), DVector::zeros(1)],
            responses: vec![
                vec![C64::new(3.0, 4.0), C64::new(0.0, 0.0)],
                vec![C64::new(0.0, 1.0), C64::new(0.0, -2.0)],
            ],
        };
        let i0 = [1.0, 9.0];
        let p = probed_peak_ni(&i0, &plan, 2.0);
        // probe 0: (1+5)² = 36, (3+0)² = 9; probe 1: (1+1)² = 4, (3+2)² = 25.
        assert_eq!(p, vec![18.0, 12.5]);
    }
}
