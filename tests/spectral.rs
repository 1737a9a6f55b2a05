//! Broadband light over the bus: a spectrometer behind the fiber reads
//! every wavelength of the band at once (`efcctl demo --band broad`), and
//! photodiodes behind several fibers read each port; the loop nulls every
//! channel together, `iterations.csv` reports each, and the recording
//! carries the spectra (`photodiode/spectrum`).

use crate::common::{
    TestBus, demo_of, efcctl_output, iterations_csv as csv, n64_config, refused_at_up, set_broad,
    short_demo_with, up_instance,
};
use efc_bus::schema::{READING_NOT_READ, SPECTRUM_FIELDS, SpectrumHeader};
use efc_bus::topics::PdSpectrum;

/// The messages of slice topic `T` (its payload of f64) recorded in the
/// run's `bus.efcrec`: (header, payload).
fn recorded<T>(out: &std::path::Path) -> Vec<(T::Header, Vec<f64>)>
where
    T: efc_bus::topics::SliceTopic,
{
    efc_bus::recording::open_file(&out.join("bus.efcrec"))
        .unwrap()
        .map(|r| r.unwrap())
        .filter(|r| r.topic == T::ID)
        .map(|r| {
            let h: T::Header = bytemuck::pod_read_unaligned(&r.header);
            (
                h,
                r.payload
                    .chunks_exact(8)
                    .map(|b| f64::from_le_bytes(b.try_into().unwrap()))
                    .collect(),
            )
        })
        .collect()
}

/// The spectra recorded in the run's `bus.efcrec`: (header, payload).
fn spectra(out: &std::path::Path) -> Vec<(SpectrumHeader, Vec<f64>)> {
    recorded::<PdSpectrum>(out)
}

/// With the shipped noisy plant (leakage, the other polarization) in the
/// 8 % band at N = 64: the spectrometer reads 5 channels a DM state, each
/// reported; every channel's SMF NI falls, the band's by ≥ 30× in 4
/// iterations (measured: 1.3e-4 → ≈ 4e-7 at N = 128, RESULTS.md), and the
/// null's spectrum is plotted.
#[test]
fn a_spectrometer_run_over_the_bus_nulls_every_wavelength() {
    let tb = TestBus::new("spec");
    let (out, _clean) = short_demo_with(&tb, "spec", 4, &["--band", "broad"]);
    every_wavelength_nulled(&out, 4);
}

/// The same behind a filter stepped through the band for each reading
/// (`"sim-filter"`, 20 ms a move): the photodiode reads the 5 bands one
/// after another, the loop nulls them as behind the spectrometer.
#[test]
fn a_filter_run_over_the_bus_nulls_every_wavelength() {
    let tb = TestBus::new("filter");
    let cfg = n64_config(&tb, |t| set_broad(t, "sim-filter"));
    let (out, _clean) = demo_of(&tb, cfg, "filter", 4, &[]);
    every_wavelength_nulled(&out, 4);
}

/// Behind the filter with `[control.probes] per_band` and the shipped
/// noisy plant: the unprobed state read in every band, each probed state
/// in its band alone (the other channels answered not read, their means
/// NaN), every band probed in every iteration; the loop nulls every
/// wavelength as with one amplitude for all.
#[test]
fn a_per_band_filter_run_over_the_bus_nulls_every_wavelength() {
    let tb = TestBus::new("perband");
    let cfg = n64_config(&tb, |t| {
        set_broad(t, "sim-filter");
        (t["control"]["probes"].as_table_mut().unwrap()).insert("per_band".into(), true.into());
    });
    let (out, _clean) = demo_of(&tb, cfg, "perband", 4, &[]);
    every_wavelength_nulled(&out, 4);
    let s = spectra(&out);
    let mut bands = std::collections::BTreeMap::<usize, usize>::new();
    for (h, p) in s.iter().filter(|(h, _)| h.flags & READING_NOT_READ != 0) {
        let read: Vec<usize> = (p.chunks(SPECTRUM_FIELDS).enumerate())
            .filter(|(_, c)| c[2].is_finite())
            .map(|(k, _)| k)
            .collect();
        assert_eq!(
            read.len(),
            1,
            "request {}: channels {read:?} read",
            h.req_seq
        );
        *bands.entry(read[0]).or_default() += 1;
    }
    // 4 iterations × 2 pairs × ± in each of the 5 bands, at least.
    assert_eq!(bands.len(), 5, "{bands:?}");
    assert!(bands.values().all(|&n| n >= 16), "{bands:?}");
    let whole = s
        .iter()
        .filter(|(h, _)| h.flags & READING_NOT_READ == 0)
        .count();
    assert!(
        whole >= 5,
        "the unprobed states read in every band: {whole}"
    );
}

/// A filter that takes longer to move than `filter_timeout_ms`: each
/// reading times out (the filter named in the photodiode's log), the
/// supervisor starts the iteration again as for a DM state not seen, and
/// gives the run up after its retries, saying why; nothing panics.
#[test]
fn a_filter_that_does_not_reach_its_band_times_the_reading_out() {
    let tb = TestBus::new("stuck");
    let cfg = n64_config(&tb, |t| {
        set_broad(t, "sim-filter");
        let pd = t["photodiode"].as_table_mut().unwrap();
        pd.insert("filter_move_ms".into(), toml::Value::Float(200.0));
        pd.insert("filter_timeout_ms".into(), toml::Value::Float(30.0));
    });
    let out = std::env::temp_dir().join(format!("{}-stuck", tb.params.prefix));
    let (args, _clean) = up_instance(&tb, &cfg, vec![out.clone()]);
    let run = efcctl_output(
        "run",
        &args,
        &["--iterations", "1", "--out", out.to_str().unwrap()],
    );
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(!run.status.success(), "{err}");
    assert!(
        err.contains("flagged 0x2") && err.contains("gave up after restarting"),
        "{err}"
    );
    assert!(!err.contains("panicked"), "{err}");
}

/// The checks of a broadband run in `out` of `iterations` (see
/// [`a_spectrometer_run_over_the_bus_nulls_every_wavelength`]).
fn every_wavelength_nulled(out: &std::path::Path, iterations: u32) {
    let (header, rows) = csv(out);
    let channels: Vec<&String> = header.iter().filter(|h| h.starts_with("smf_ni_")).collect();
    assert_eq!(
        channels,
        [
            "smf_ni_600.0nm",
            "smf_ni_612.5nm",
            "smf_ni_625.0nm",
            "smf_ni_637.5nm",
            "smf_ni_650.0nm"
        ]
    );
    let (first, last) = (&rows[0], rows.last().unwrap());
    assert_eq!(last[0], f64::from(iterations), "the last row");
    let band_gain = first[1] / last[1];
    assert!(band_gain >= 30.0, "band SMF NI {} → {}", first[1], last[1]);
    for k in 7..7 + channels.len() {
        assert!(
            last[k] < first[k] / 5.0,
            "{}: {} → {}",
            header[k],
            first[k],
            last[k]
        );
    }
    // The band's SMF NI is the weighted mean of the channels' (the shipped
    // band's weights are uniform): equal to the summary's rounding.
    for r in &rows {
        let mean: f64 = r[7..].iter().sum::<f64>() / 5.0;
        assert!((mean - r[1]).abs() <= 1e-6 * r[1], "{mean} vs {}", r[1]);
    }
    assert!(out.join("spectrum.png").exists());
    // The supervisor's loop/spectrum: each iteration's channels as
    // iterations.csv has them (λ centre, fiber, SMF NI a channel).
    let reported: Vec<(u64, Vec<f64>)> = recorded::<efc_bus::topics::LoopSpectrum>(out)
        .into_iter()
        .map(|(h, p)| (h.iteration, p.chunks(3).map(|c| c[2]).collect()))
        .collect();
    assert_eq!(reported.len(), rows.len(), "a loop/spectrum per row");
    for ((it, ni), row) in reported.iter().zip(&rows) {
        assert_eq!(*it as f64, row[0]);
        for (a, b) in ni.iter().zip(&row[7..]) {
            assert!(
                (a - b).abs() <= 1e-12 * b.abs(),
                "iteration {it}: {a} vs {b}"
            );
        }
    }
    // Each channel's sample blocks number its own samples, one after another.
    let mut next: std::collections::BTreeMap<u32, u64> = Default::default();
    let mut blocks = 0;
    for (h, _) in recorded::<efc_bus::topics::PdSamples>(out) {
        assert_eq!(h.n_channels, 5);
        if let Some(&want) = next.get(&h.channel) {
            assert_eq!(h.first_seq, want, "channel {}'s samples", h.channel);
        }
        next.insert(h.channel, h.first_seq + u64::from(h.n));
        blocks += 1;
    }
    assert!(
        next.len() == 5 && blocks > 5,
        "{blocks} blocks of {} channels",
        next.len()
    );
    let s = spectra(out);
    let states = header.iter().position(|h| h == "dm_states").unwrap();
    assert!(
        s.len() as f64 >= last[states],
        "a spectrum per DM state: {} spectra, {} DM states",
        s.len(),
        last[states]
    );
    for (h, p) in &s {
        assert_eq!((h.n_channels, h.n_fibers), (5, 1));
        assert_eq!(p.len(), 5 * SPECTRUM_FIELDS);
        // The bands tile 600 ± 6.25 … 650 ± 6.25 nm.
        assert!((p[0] - 593.75e-9).abs() < 1e-15 && (p[21] - 656.25e-9).abs() < 1e-15);
    }
}

/// Two fibers, monochromatic: one photodiode each, both ports nulled
/// together over the bus (the run of several ports that the supervisor
/// refused before spectral channels), each reported.
#[test]
fn two_fibers_are_read_and_nulled_together_over_the_bus() {
    two_fibers_nulled("ports", false);
}

/// The same in the broad band's light, each photodiode integrating it
/// (the λ0 model): the photodiode's channels are those the estimator and
/// the supervisor check its spectra against. Before, the photodiode
/// described its channels by the light's span (600–650 nm) and the kits by
/// the mono band's (635 nm): every spectrum was refused and the run ended
/// at its first iteration.
#[test]
fn two_fibers_in_broadband_light_are_nulled_together_over_the_bus() {
    two_fibers_nulled("portsb", true);
}

/// Two fibers, photodiodes (in the broad band's light when `broad`),
/// 3 iterations: both ports' SMF NI fall 10×.
fn two_fibers_nulled(tag: &str, broad: bool) {
    let tb = TestBus::new(tag);
    let cfg = n64_config(&tb, |t| {
        let fibers = t["optics"]["fibers"].as_array_mut().unwrap();
        let mut second = fibers[0].clone();
        second["position_lam0_d"] =
            toml::Value::Array(vec![toml::Value::Float(-2.5), toml::Value::Float(3.0)]);
        fibers.push(second);
        if broad {
            set_broad(t, "sim");
        }
    });
    let (out, _clean) = demo_of(&tb, cfg, tag, 3, &[]);
    let (header, rows) = csv(&out);
    assert_eq!(header[7..], ["smf_ni_f0", "smf_ni_f1"]);
    let (first, last) = (&rows[0], rows.last().unwrap());
    for k in [7, 8] {
        assert!(
            last[k] < first[k] / 10.0,
            "{}: {} → {}",
            header[k],
            first[k],
            last[k]
        );
    }
    // The summary is fiber 0's.
    for r in &rows {
        assert!((r[7] - r[1]).abs() <= 1e-6 * r[1], "{} vs {}", r[7], r[1]);
    }
    assert!(spectra(&out).iter().all(|(h, _)| h.n_channels == 2));
}

/// The EKF behind the spectrometer, with the shipped noisy plant: one
/// filter over the 5 channels' fibxels, each spectrum an update with each
/// channel's own variance; every channel falls as with pairwise probing,
/// and the estimates carry a covariance per channel.
///
/// Once the null is dug most of each channel's reading is light the DM
/// does not modulate; in some runs the filter's b is found wrong at
/// iteration 3 and every element is reset. The run must go on: before the
/// reset prior's b was widened to the whole reading
/// (`EkfEstimator::refresh_priors`), every retry diverged again and the
/// run ended at iteration 3 in about one run in six.
#[test]
fn the_ekf_behind_a_spectrometer_nulls_every_wavelength() {
    let tb = TestBus::new("ekfspec");
    let cfg = n64_config(&tb, |t| {
        set_broad(t, "sim-spectrometer");
        t["estimator"]["kind"] = "ekf".into();
    });
    let (out, _clean) = demo_of(&tb, cfg, "ekfspec", 4, &[]);
    every_wavelength_nulled(&out, 4);
    let estimates = recorded::<efc_bus::topics::Estimate>(&out);
    assert!(!estimates.is_empty());
    for (h, p) in &estimates {
        assert_eq!((h.n, h.n_wavelengths, h.has_covariance), (5, 5, 1), "{h:?}");
        assert_eq!(p.len(), 5 * 5, "a field and a covariance per channel");
    }
}

/// A spectrometer (or filter) reads the broad band's wavelengths: with the
/// simulated bench shining the mono band (`[bands] light` left out) the
/// photodiode refuses to start, naming the key, and `efcctl up` fails
/// (exit 2: not restarted).
#[test]
fn a_spectrometer_without_broadband_light_is_refused_naming_the_key() {
    refused_at_up(
        "speclight",
        |t| {
            set_broad(t, "sim-spectrometer");
            t["bands"].as_table_mut().unwrap().remove("light");
        },
        &["bands.light", "light = \"broad\""],
    );
}

/// `efcctl status` behind the spectrometer: the loop's latest status with
/// each channel's SMF NI (`loop/spectrum` of that status) — in the JSON
/// (`bus.loop.channels`: wavelength, fiber, NI) equal to the last row of
/// `iterations.csv`, and in the text.
#[test]
fn status_shows_each_channels_ni_of_the_latest_iteration() {
    let tb = TestBus::new("specst");
    let cfg = n64_config(&tb, |t| set_broad(t, "sim-spectrometer"));
    let out = std::env::temp_dir().join(format!("{}-specst", tb.params.prefix));
    let (args, _clean) = up_instance(&tb, &cfg, vec![out.clone()]);
    let run = efcctl_output(
        "run",
        &args,
        &["--iterations", "2", "--out", out.to_str().unwrap()],
    );
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let st = efcctl_output("status", &args, &["--json"]);
    let j: serde_json::Value = serde_json::from_slice(&st.stdout).unwrap();
    let lp = &j["bus"]["loop"];
    assert_eq!(lp["iteration"], 2, "{j}");
    let channels = lp["channels"].as_array().unwrap();
    assert_eq!(channels.len(), 5, "{lp}");
    let (head, rows) = csv(&out);
    let last = rows.last().unwrap();
    for c in channels {
        let name = format!("smf_ni_{:.1}nm", c["wavelength_nm"].as_f64().unwrap());
        let col = head
            .iter()
            .position(|h| *h == name)
            .unwrap_or_else(|| panic!("{name}"));
        assert_eq!(c["fiber"], 0);
        assert_eq!(
            c["smf_ni"].as_f64().unwrap().to_bits(),
            last[col].to_bits(),
            "{name}"
        );
    }
    let text = efcctl_output("status", &args, &[]);
    let text = String::from_utf8_lossy(&text.stdout);
    assert!(text.contains("(channels: 600.0 nm fiber 0: "), "{text}");
}
