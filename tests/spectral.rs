//! Broadband light over the bus: a spectrometer behind the fiber reads
//! every wavelength of the band at once (`efcctl demo --band broad`), and
//! photodiodes behind several fibers read each port; the loop nulls every
//! channel together, `iterations.csv` reports each, and the recording
//! carries the spectra (`photodiode/spectrum`).

use crate::common::{Cleanup, TestBus, demo_of, n64_config, short_demo_with};
use efc_bus::schema::{SPECTRUM_FIELDS, SpectrumHeader};
use efc_bus::topics::{PdSpectrum, Topic};
use std::process::Command;

/// `iterations.csv`'s header and rows (as numbers).
fn csv(out: &std::path::Path) -> (Vec<String>, Vec<Vec<f64>>) {
    let text = std::fs::read_to_string(out.join("iterations.csv")).unwrap();
    let mut lines = text.lines();
    let header = lines.next().unwrap().split(',').map(String::from).collect();
    let rows = lines
        .map(|l| l.split(',').map(|v| v.parse().unwrap()).collect())
        .collect();
    (header, rows)
}

/// The spectra recorded in the run's `bus.efcrec`: (header, payload).
fn spectra(out: &std::path::Path) -> Vec<(SpectrumHeader, Vec<f64>)> {
    efc_bus::recording::open_file(&out.join("bus.efcrec"))
        .unwrap()
        .map(|r| r.unwrap())
        .filter(|r| r.topic == PdSpectrum::ID)
        .map(|r| {
            let h: SpectrumHeader = bytemuck::pod_read_unaligned(&r.header);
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

/// With the shipped noisy plant (leakage, the other polarization) in the
/// 8 % band at N = 64: the spectrometer reads 5 channels a DM state, each
/// reported; every channel's SMF NI falls, the band's by ≥ 30× in 4
/// iterations (measured: 1.3e-4 → ≈ 4e-7 at N = 128, RESULTS.md), and the
/// null's spectrum is plotted.
#[test]
fn a_spectrometer_run_over_the_bus_nulls_every_wavelength() {
    let tb = TestBus::new("spec");
    let (out, _clean) = short_demo_with(&tb, "spec", 4, &["--band", "broad"]);
    let (header, rows) = csv(&out);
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
    assert_eq!(last[0], 4.0, "the last row is iteration 4");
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
    let s = spectra(&out);
    assert!(s.len() >= 4 * 5, "a spectrum per DM state: {}", s.len());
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
    let tb = TestBus::new("ports");
    let cfg = n64_config(&tb, |t| {
        let fibers = t["optics"]["fibers"].as_array_mut().unwrap();
        let mut second = fibers[0].clone();
        second["position_lam0_d"] =
            toml::Value::Array(vec![toml::Value::Float(-2.5), toml::Value::Float(3.0)]);
        fibers.push(second);
    });
    let (out, _clean) = demo_of(&tb, cfg, "ports", 3, &[]);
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

/// The EKF reads one channel a reading: with a spectrometer it is refused
/// at start, naming the key, and nothing runs.
#[test]
fn the_ekf_behind_a_spectrometer_is_refused_naming_the_key() {
    let tb = TestBus::new("ekfspec");
    let cfg = n64_config(&tb, |t| {
        t.entry("photodiode")
            .or_insert_with(|| toml::Value::Table(Default::default()))
            .as_table_mut()
            .unwrap()
            .insert("backend".into(), "sim-spectrometer".into());
        t["estimator"]["kind"] = "ekf".into();
    });
    let mut args = vec!["--config".to_string(), cfg.display().to_string()];
    args.extend(tb.args());
    let _clean = Cleanup {
        args: args.clone(),
        files: vec![cfg.clone()],
        stopped: vec![],
    };
    let up = Command::new(env!("CARGO_BIN_EXE_efcctl"))
        .arg("up")
        .args(&args)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&up.stderr);
    assert!(!up.status.success(), "must be refused: {err}");
    assert!(
        err.contains("estimator.kind") && err.contains("sim-spectrometer"),
        "{err}"
    );
}
