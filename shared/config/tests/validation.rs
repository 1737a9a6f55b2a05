//! Every malformed configuration is rejected with the key it concerns and a
//! reason; the shipped configuration is valid.

use efc_config::{BandKind, Config, ConfigError};

fn shipped() -> String {
    std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../config/hcst-t.toml"
    ))
    .unwrap()
}

fn replace(text: &str, from: &str, to: &str) -> String {
    assert!(text.contains(from), "fixture lacks `{from}`");
    text.replacen(from, to, 1)
}

fn rejects(text: &str, key: &str, reason_part: &str) {
    let err = Config::from_toml(text, "test.toml").expect_err("must be rejected");
    assert_eq!(err.key(), key, "wrong key in: {err}");
    let msg = err.to_string();
    assert!(msg.starts_with("test.toml: "), "{msg}");
    assert!(msg.contains(reason_part), "`{reason_part}` not in: {msg}");
}

#[test]
fn shipped_config_is_valid() {
    let cfg = Config::from_toml(&shipped(), "hcst-t.toml").unwrap();
    assert_eq!(cfg.bench.name, "HCST-T");
    assert_eq!(cfg.optics.dm.n_act, 12);
    assert_eq!(cfg.optics.coronagraph.vortex.charge, 4);
    assert_eq!(cfg.optics.fibers[0].position_lam0_d, [4.0, 0.0]);
    let mono = cfg.band(BandKind::Mono).unwrap();
    assert_eq!(mono.wavelengths_m.len(), 1);
    assert!((mono.wavelengths_m[0] - 635e-9).abs() < 1e-20);
    let broad = cfg.band(BandKind::Broad).unwrap();
    let (lo, hi) = (broad.wavelengths_m[0], broad.wavelengths_m[4]);
    assert!((lo - 600e-9).abs() < 1e-15 && (hi - 650e-9).abs() < 1e-15);
    assert!((broad.weights.iter().sum::<f64>() - 1.0).abs() < 1e-15);
}

#[test]
fn out_of_range_values_name_the_key() {
    let t = shipped();
    rejects(
        &replace(&t, "coupling = 0.15", "coupling = 1.5"),
        "optics.dm.coupling",
        "(0, 1)",
    );
    rejects(
        &replace(&t, "coupling = 0.15", "coupling = nan"),
        "optics.dm.coupling",
        "NaN",
    );
    rejects(
        &replace(&t, "lambda0_nm = 635.0", "lambda0_nm = -635.0"),
        "optics.lambda0_nm",
        "wavelength",
    );
    rejects(
        &replace(&t, "pupil_samples = 128", "pupil_samples = 127"),
        "optics.pupil_samples",
        "even",
    );
    rejects(
        &replace(&t, "diameter = 0.9", "diameter = 1.2"),
        "optics.coronagraph.lyot.diameter",
        "fraction",
    );
    rejects(
        &replace(&t, "mode_fwhm_lam0_d = 1.4", "mode_fwhm_lam0_d = inf"),
        "optics.fibers[0].mode_fwhm_lam0_d",
        "inf",
    );
    rejects(
        &replace(
            &t,
            "fractional_bandwidth = 0.08",
            "fractional_bandwidth = 1.5",
        ),
        "bands.broad.fractional_bandwidth",
        "[0, 1)",
    );
    rejects(
        &replace(&t, "wavelengths_nm = [635.0]", "wavelengths_nm = []"),
        "bands.mono.wavelengths_nm",
        "empty",
    );
}

#[test]
fn dm_bigger_than_its_array_is_rejected() {
    let t = replace(
        &shipped(),
        "act_across_pupil = 10.0",
        "act_across_pupil = 14.0",
    );
    rejects(&t, "optics.dm.act_across_pupil", "do not fit on a 12×12 DM");
}

#[test]
fn schema_errors_name_the_key() {
    let t = shipped();
    // Negative size: not a usize.
    rejects(
        &replace(&t, "n_act = 12", "n_act = -12"),
        "optics.dm.n_act",
        "line",
    );
    // Wrong type.
    rejects(
        &replace(&t, "coupling = 0.15", "coupling = \"strong\""),
        "optics.dm.coupling",
        "invalid type",
    );
    // Unknown key (a typo must not fall back to a default).
    rejects(
        &replace(&t, "coupling = 0.15", "coupling = 0.15\ncuopling = 0.2"),
        "optics.dm.cuopling",
        "unknown field",
    );
    // Missing key.
    rejects(
        &replace(&t, "coupling = 0.15\n", ""),
        "optics.dm.coupling",
        "missing field",
    );
    // Not TOML at all.
    let err = Config::from_toml("this is = = not toml", "test.toml").unwrap_err();
    assert!(matches!(err, ConfigError::Parse { .. }), "{err}");
}

#[test]
fn missing_file_is_an_io_error() {
    let err = Config::load(std::path::Path::new("/nonexistent/efc.toml")).unwrap_err();
    assert!(matches!(err, ConfigError::Io { .. }));
    assert!(err.to_string().contains("/nonexistent/efc.toml"));
}

#[test]
fn control_and_plant_values_name_the_key() {
    let t = shipped();
    rejects(
        &replace(&t, "gain = 1.0", "gain = -1.0"),
        "control.gain",
        "(0, 1.5]",
    );
    rejects(
        &replace(&t, "pairs = 2", "pairs = 7"),
        "control.probes.pairs",
        "2 or 3",
    );
    rejects(
        &replace(&t, "log10reg = [-3.0]", "log10reg = []"),
        "control.log10reg",
        "at least one",
    );
    rejects(
        &replace(&t, "frozen_actuators = []", "frozen_actuators = [200]"),
        "control.frozen_actuators",
        "does not exist",
    );
    rejects(
        &replace(&t, "actuator_gain_rms = 0.05", "actuator_gain_rms = nan"),
        "plant.actuator_gain_rms",
        "[0, 0.5)",
    );
    rejects(
        &replace(&t, "adc_bits = 16", "adc_bits = 0"),
        "plant.photodiode",
        "adc_bits",
    );
}
