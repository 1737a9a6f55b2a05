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
        "must be a finite number, got NaN",
    );
    rejects(
        &replace(&t, "adc_bits = 16", "adc_bits = 0"),
        "plant.photodiode.adc_bits",
        "must be in 1..=32",
    );
}

/// `[control.hold]` (the EKF hold's readings): the shipped commented
/// table is valid, and each bad value names its key.
#[test]
fn hold_values_name_the_key() {
    let t = shipped();
    let table = "[control.hold]\npair_differences = true\nunprobed = false\n\
                 min_amplitude_nm = 1.0\nactuator_sigma_m = 0.0\n";
    let shipped_table = "# [control.hold]\n# pair_differences = true\n# unprobed = false\n\
                         # min_amplitude_nm = 1.0\n# actuator_sigma_m = 0.0\n";
    let on = replace(&t, shipped_table, table);
    let cfg = Config::from_toml(&on, "test.toml").unwrap();
    assert!(cfg.control.hold.pair_differences && !cfg.control.hold.unprobed);
    assert_eq!(cfg.control.hold.min_amplitude_nm, Some(1.0));
    rejects(
        &replace(
            &on,
            "min_amplitude_nm = 1.0\nactuator",
            "min_amplitude_nm = 0.0\nactuator",
        ),
        "control.hold.min_amplitude_nm",
        "must be in (0, probes.max_amplitude_nm = 10] nm, got 0",
    );
    rejects(
        &replace(
            &on,
            "min_amplitude_nm = 1.0\nactuator",
            "min_amplitude_nm = 11.0\nactuator",
        ),
        "control.hold.min_amplitude_nm",
        "got 11",
    );
    rejects(
        &replace(
            &on,
            "\nactuator_sigma_m = 0.0",
            "\nactuator_sigma_m = -1e-12",
        ),
        "control.hold.actuator_sigma_m",
        "must be in [0, 1e-9] m",
    );
    rejects(
        &replace(&on, "\nactuator_sigma_m = 0.0", "\nactuator_sigma_m = nan"),
        "control.hold.actuator_sigma_m",
        "NaN",
    );
    rejects(
        &replace(
            &on,
            "\npair_differences = true",
            "\npair_differences = false",
        ),
        "control.hold.unprobed",
        "set pair_differences = true",
    );
    let no_unprobed = replace(&on, "\nunprobed = false", "\nunprobed = true");
    rejects(
        &replace(
            &no_unprobed,
            "\npair_differences = true",
            "\npair_differences = false",
        ),
        "control.hold.min_amplitude_nm",
        "set pair_differences = true",
    );
    // The daemons' keys: pairs within probes.pairs, a drift rate ≥ 0.
    let daemons = replace(
        &on,
        "\nunprobed = false",
        "\nunprobed = true\npairs = 2\nfrom_iteration = 40\ndrift_ni_per_s = 3e-10",
    );
    let cfg = Config::from_toml(&daemons, "test.toml").unwrap();
    let h = &cfg.control.hold;
    assert_eq!(
        (h.pairs, h.from_iteration, h.drift_ni_per_s),
        (Some(2), 40, Some(3e-10))
    );
    rejects(
        &replace(&daemons, "\npairs = 2\nfrom", "\npairs = 3\nfrom"),
        "control.hold.pairs",
        "must be in 1..=probes.pairs = 2, got 3",
    );
    rejects(
        &replace(&daemons, "\npairs = 2\nfrom", "\npairs = 0\nfrom"),
        "control.hold.pairs",
        "got 0",
    );
    rejects(
        &replace(
            &daemons,
            "drift_ni_per_s = 3e-10",
            "drift_ni_per_s = -3e-10",
        ),
        "control.hold.drift_ni_per_s",
        "must be finite and ≥ 0",
    );
    rejects(
        &replace(
            &replace(
                &daemons,
                "\npair_differences = true",
                "\npair_differences = false",
            ),
            "\nmin_amplitude_nm = 1.0",
            "",
        ),
        "control.hold.pairs",
        "set pair_differences = true",
    );
    rejects(
        &replace(&on, "\nunprobed = false", "\nunprobed = false\nturns = 2"),
        "control.hold.turns",
        "unknown",
    );
}

#[test]
fn non_finite_numbers_name_their_exact_key() {
    let t = shipped();
    // Checks that lump several fields under one key are preceded by the
    // finiteness check, which names the field itself.
    rejects(
        &replace(&t, "read_noise_e = 10.0", "read_noise_e = inf"),
        "plant.photodiode.read_noise_e",
        "must be a finite number, got inf",
    );
    rejects(
        &replace(&t, "full_well_e = 1.0e5", "full_well_e = -inf"),
        "plant.camera.full_well_e",
        "got -inf",
    );
    rejects(
        &replace(
            &t,
            "knee_cycles_per_d = 5.0\nseed = 3\n",
            "knee_cycles_per_d = nan\nseed = 3\n",
        ),
        "optics.aberrations.surfaces[2].knee_cycles_per_d",
        "got NaN",
    );
    rejects(
        &replace(&t, "log10reg = [-3.0]", "log10reg = [-3.0, nan]"),
        "control.log10reg[1]",
        "got NaN",
    );
    rejects(
        &format!("{t}\n[photodiode]\nrate_hz = nan\n"),
        "photodiode.rate_hz",
        "got NaN",
    );
}

#[test]
fn arrays_of_tables_are_named_with_their_index() {
    let t = shipped();
    rejects(
        &replace(&t, "seed = 4\n", "seed = 4\nsede = 4\n"),
        "optics.aberrations.surfaces[3].sede",
        "unknown field",
    );
    rejects(
        &replace(&t, "mode_fwhm_lam0_d = 1.4", "mode_fwhm_lam0_d = \"wide\""),
        "optics.fibers[0].mode_fwhm_lam0_d",
        "invalid type",
    );
}

#[test]
fn the_truth_bench_must_be_a_valid_bench() {
    let t = shipped();
    // Within the plant's ±0.1 D, but the 0.9 D stop then leaves the pupil grid.
    rejects(
        &replace(&t, "lyot_shift = [0.005, 0.0]", "lyot_shift = [0.08, 0.0]"),
        "plant.lyot_shift",
        "inside the pupil grid",
    );
    let own = "\n[[plant.aberrations.surfaces]]\nrms_nm = -3.0\nindex = 3.0\nseed = 1\n";
    rejects(
        &replace(
            &t,
            "\n[plant.photodiode]",
            &format!("{own}\n[plant.photodiode]"),
        ),
        "plant.aberrations.surfaces[0].rms_nm",
        "in [0, 10000] nm",
    );
}

#[test]
fn samples_per_reading_must_fit_the_bus() {
    rejects(
        &format!(
            "{}\n[photodiode]\nsamples_per_reading = 5000000000\n",
            shipped()
        ),
        "photodiode.samples_per_reading",
        "32-bit",
    );
}

#[test]
fn syntax_errors_give_line_and_column() {
    let t = replace(&shipped(), "coupling = 0.15", "coupling = = 0.15");
    let line = t.lines().position(|l| l.contains("= = 0.15")).unwrap() + 1;
    let err = Config::from_toml(&t, "test.toml").unwrap_err();
    assert!(matches!(err, ConfigError::Parse { .. }), "{err}");
    assert_eq!(err.key(), "optics.dm.coupling", "{err}");
    assert!(
        err.to_string()
            .contains(&format!("(line {line}, column 12)")),
        "{err}"
    );
    // Columns count characters, not bytes.
    let err = Config::from_toml("[bench]\nname = \"λλ\" x\n", "test.toml").unwrap_err();
    assert!(err.to_string().contains("(line 2, column 13)"), "{err}");
}

#[test]
fn missing_keys_are_named_wherever_the_table_is() {
    let t = shipped();
    // A missing section: the error has no table span.
    let start = t.find("# Wavefront sensing and control").unwrap();
    let end = t.find("# The simulated truth").unwrap();
    let without_control = format!("{}{}", &t[..start], &t[end..]);
    rejects(&without_control, "control", "missing field `control`");
    // The same when the file starts with a table header (e.g. as
    // `toml::to_string` orders tables) rather than with `[bench]`.
    let bands_first = format!("[bands.mono]\nwavelengths_nm = [635.0]\n\n{without_control}")
        .replacen("\n[bands.mono]\nwavelengths_nm = [635.0]\n", "\n", 1);
    rejects(&bands_first, "control", "missing field `control`");
    rejects("", "bench", "missing field `bench`");
    // A missing key of an inline table.
    let inline = replace(
        &replace(
            &t,
            "pupil_samples = 128\n",
            "pupil_samples = 128\nmetrics = {}\n",
        ),
        "[optics.metrics]\n",
        "",
    )
    .replacen("aperture_radius_lam0_d = 0.7\n", "", 1);
    rejects(
        &inline,
        "optics.metrics.aperture_radius_lam0_d",
        "missing field",
    );
}

#[test]
fn the_supervisors_wakeup_latency_bound_is_checked() {
    // The shipped bench holds 0 µs during runs; each case rewrites that line.
    let t = shipped();
    let line = "cpu_wakeup_latency_us = 0\n";
    assert!(t.contains(line), "the shipped [supervisor] holds 0 µs");
    let with = |l: &str| replace(&t, line, l);
    let shipped_cfg = Config::from_toml(&t, "x.toml").unwrap();
    assert_eq!(shipped_cfg.supervisor.cpu_wakeup_latency_us, Some(0));
    let off = Config::from_toml(&with(""), "x.toml").unwrap();
    assert_eq!(off.supervisor.cpu_wakeup_latency_us, None, "key removed");
    let ok = Config::from_toml(&with("cpu_wakeup_latency_us = 20\n"), "x.toml").unwrap();
    assert_eq!(ok.supervisor.cpu_wakeup_latency_us, Some(20));
    rejects(
        &with("cpu_wakeup_latency_us = 2000000\n"),
        "supervisor.cpu_wakeup_latency_us",
        "at most 1000000",
    );
    rejects(
        &with("cpu_wakeup_latency_us = -1\n"),
        "supervisor.cpu_wakeup_latency_us",
        "",
    );
    rejects(
        &with("latency = 0\n"),
        "supervisor.latency",
        "unknown field",
    );
}

#[test]
fn a_cpu_placement_is_checked_under_its_key() {
    // The shipped bench places the DM writer and the plant on CPU 1, every
    // other process on CPU 0; each case rewrites those lines.
    let t = shipped();
    let lines = "dm = [1]\nplant = [1]\nphotodiode = [0]\ncamera = [0]\nestimator = [0]\n\
                 controller = [0]\nsupervisor = [0]\nrecorder = [0]\nefcctl = [0]\n";
    let with = |l: &str| replace(&t, lines, l);
    let cfg = Config::from_toml(&t, "x.toml").unwrap();
    assert_eq!(cfg.cpus.of("efc-dm"), Some(&[1][..]));
    assert_eq!(cfg.cpus.of("efc-plant"), Some(&[1][..]));
    assert_eq!(cfg.cpus.of("efc-photodiode"), Some(&[0][..]));
    assert_eq!(cfg.cpus.of("efcctl"), Some(&[0][..]));
    let cfg = Config::from_toml(&with("dm = [1]\n"), "x.toml").unwrap();
    assert_eq!(cfg.cpus.of("efc-photodiode"), None, "not placed");
    let cfg = Config::from_toml(&with("dm = [2]\nplant = [1, 2]\n"), "x.toml").unwrap();
    assert_eq!(cfg.cpus.of("efc-dm"), Some(&[2][..]));
    assert_eq!(cfg.cpus.of("efc-plant"), Some(&[1, 2][..]));
    let none = Config::from_toml(&with(""), "x.toml").unwrap();
    assert_eq!(none.cpus, efc_config::CpuPlacement::default());
    rejects(&with("dm = []\n"), "cpus.dm", "at least one CPU");
    rejects(
        &with("supervisor = [0, 4096]\n"),
        "cpus.supervisor",
        "CPU 4096",
    );
    rejects(&with("daemon = [0]\n"), "cpus.daemon", "unknown field");
    rejects(&with("dm = [-1]\n"), "cpus.dm", "");
}

#[test]
fn every_device_backend_defaults_to_the_simulation_and_is_checked() {
    let t = shipped();
    let cfg = Config::from_toml(&t, "x.toml").unwrap();
    assert_eq!(cfg.dm.backend, "sim");
    assert_eq!(cfg.dm.ttm_backend, "sim");
    assert_eq!(cfg.camera.backend, "sim");
    assert_eq!(cfg.photodiode.backend, "sim");
    let named = Config::from_toml(
        &format!(
            "{t}\n[dm]\nbackend = \"sim\"\nttm_backend = \"sim\"\n[camera]\nbackend = \"sim\"\n"
        ),
        "x.toml",
    )
    .unwrap();
    assert_eq!(named.dm, cfg.dm);
    // An unknown driver is refused under its key, with the known ones
    // (the photodiode's: sim, sim-spectrometer).
    for (section, key, device) in [
        ("dm", "backend", "DM"),
        ("dm", "ttm_backend", "tip-tilt mirror"),
        ("camera", "backend", "camera"),
        ("photodiode", "backend", "photodiode"),
    ] {
        rejects(
            &format!("{t}\n[{section}]\n{key} = \"bmc\"\n"),
            &format!("{section}.{key}"),
            &format!("`bmc` is no {device} backend of efc (one of sim"),
        );
    }
    rejects(
        &format!("{t}\n[camera]\nbackend = 3\n"),
        "camera.backend",
        "invalid type",
    );
}

#[test]
fn the_estimator_kind_is_pairwise_or_ekf() {
    use efc_wfsc::sim::EstimatorKind;
    let t = shipped();
    let cfg = Config::from_toml(&t, "x.toml").unwrap();
    assert_eq!(cfg.estimator.kind, EstimatorKind::Pairwise);
    // Absent: pairwise.
    let without = replace(
        &replace(&t, "[estimator]\n", ""),
        "kind = \"pairwise\"\n",
        "",
    );
    let cfg = Config::from_toml(&without, "x.toml").unwrap();
    assert_eq!(cfg.estimator.kind, EstimatorKind::Pairwise);
    let ekf = replace(&t, "kind = \"pairwise\"", "kind = \"ekf\"");
    let cfg = Config::from_toml(&ekf, "x.toml").unwrap();
    assert_eq!(cfg.estimator.kind, EstimatorKind::Ekf);
    rejects(
        &replace(&t, "kind = \"pairwise\"", "kind = \"kalman\""),
        "estimator.kind",
        "unknown variant `kalman`, expected one of `perfect`, `pairwise`, `ekf`",
    );
    rejects(
        &replace(&t, "kind = \"pairwise\"", "kind = \"perfect\""),
        "estimator.kind",
        "`perfect` reads the truth's field, which the daemons do not have",
    );
    rejects(
        &replace(&t, "kind = \"pairwise\"", "kind = \"ekf\"\ntypo = 1"),
        "estimator.typo",
        "unknown field `typo`, expected `kind`",
    );
}

/// A step-index fiber's mode (issue 18): parsed from the `mode` table,
/// refused when it is not guided at a wavelength of a band (the key, the
/// wavelength and the cutoff), or when both mode kinds are given.
#[test]
fn fiber_mode_tables_are_checked_against_the_bands() {
    let gaussian = "mode_fwhm_lam0_d = 1.4\n";
    let lp01 =
        "mode = { kind = \"step_index\", core_radius_um = 1.853, na = 0.12, f_number = 4.03 }\n";
    let cfg = Config::from_toml(&replace(&shipped(), gaussian, lp01), "test.toml").unwrap();
    let s = cfg.optics.fibers[0]
        .step_index()
        .expect("a step-index fiber");
    assert_eq!((s.l, s.m), (0, 1));
    // LP11 with V = 2.429 at 635 nm is cut off (V < 2.405) at 650 nm, the
    // broad band's red end.
    let lp11 = "mode = { kind = \"step_index\", core_radius_um = 2.0455, na = 0.12, f_number = 4.03, l = 1 }\n";
    rejects(
        &replace(&shipped(), gaussian, lp11),
        "optics.fibers[0].mode",
        "LP11 is not guided at 650.00 nm: V = 2.3727 is below its cutoff V = 2.4048",
    );
    rejects(
        &replace(&shipped(), gaussian, &format!("{gaussian}{lp01}")),
        "optics.fibers[0].mode",
        "not both",
    );
    rejects(
        &replace(&shipped(), gaussian, &lp01.replace("na = 0.12", "na = 0.9")),
        "optics.fibers[0].mode.na",
        "weakly guiding",
    );
}

/// `[control.probes] per_band` needs a detector of several wavelengths
/// (the shipped photodiode reads one band) and pairwise probing.
#[test]
fn per_band_probing_needs_bands_and_pairwise() {
    let t = replace(
        &shipped(),
        "pixel_region_lam0_d = 4.0",
        "pixel_region_lam0_d = 4.0\nper_band = true",
    );
    rejects(
        &t,
        "control.probes.per_band",
        "needs a detector of several wavelengths",
    );
    let filter =
        format!("{t}\n[photodiode]\nbackend = \"sim-filter\"\n[bands]\nlight = \"broad\"\n");
    Config::from_toml(&filter, "test.toml").expect("per band behind a filter");
    let ekf = replace(&filter, "kind = \"pairwise\"", "kind = \"ekf\"");
    rejects(&ekf, "control.probes.per_band", "is pairwise probing's");
}
