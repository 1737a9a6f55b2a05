//! The closed loop over the bus against the in-process simulation: every
//! daemon as its own process (`efcctl up`), 5 noiseless fiber-EFC iterations
//! with truth = model (`efcctl run`): every row of `iterations.csv` (SMF NI,
//! DM RMS and P-V bit for bit, the DM states measured as counted in-process) equal to efc-wfsc's `Simulation` with the same
//! config and seed, and every control command of the run's recording equal
//! bit for bit to the simulation's DM command after the same iteration: the
//! bus adds no error. Pixel mode likewise, to the f32 quantisation of the
//! camera frames; and both modes with the shipped, noisy HCST-T config
//! (`efcctl demo`).

use crate::common::*;
use efc_bus::recording;
use efc_bus::schema::{DmChannelHeader, NO_SEQ};
use efc_bus::topics::{DmControl, Topic};
use efc_wfsc::sim::{EstimatorKind, Mode, PlantParams, SimSettings, Simulation};
use std::process::Command;

/// The fields `names` of each row of a CSV text, by header name.
fn csv_columns(csv: &str, names: &[&str]) -> Vec<Vec<String>> {
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let idx: Vec<usize> = names
        .iter()
        .map(|n| {
            header
                .iter()
                .position(|h| h == n)
                .unwrap_or_else(|| panic!("no column {n}"))
        })
        .collect();
    lines
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            idx.iter().map(|&i| f[i].to_string()).collect()
        })
        .collect()
}

/// `efcctl down`, then the removal of the config it needs: always, even
/// when the test fails.
struct Down(Vec<String>, std::path::PathBuf);

impl Drop for Down {
    fn drop(&mut self) {
        let _ = Command::new(env!("CARGO_BIN_EXE_efcctl"))
            .arg("down")
            .args(&self.0)
            .status();
        let _ = std::fs::remove_file(&self.1);
    }
}

/// The in-process settings of a noiseless (truth = model) run of `cfg` in
/// `mode` with `kind`, `k` iterations, seed 1, read out so.
fn noiseless(
    cfg: &efc_config::Config,
    (mode, kind): (Mode, EstimatorKind),
    k: usize,
    readout: efc_wfsc::sim::Readout,
) -> SimSettings {
    SimSettings {
        mode,
        estimator: kind,
        iterations: k,
        control: cfg.control.clone(),
        plant: PlantParams::default(),
        seed: 1,
        readout,
    }
}

/// HCST-T at N = 64 with truth = model (no `[plant]`), its daemons up on
/// this test's bus: the parsed config, efcctl's `--config … --instance …`
/// arguments, and the guard that stops them.
fn up_noiseless(tb: &TestBus) -> (efc_config::Config, Vec<String>, Down) {
    up_noiseless_with(tb, EstimatorKind::Pairwise)
}

/// [`up_noiseless`] with `[estimator] kind` = `kind`.
fn up_noiseless_with(tb: &TestBus, kind: EstimatorKind) -> (efc_config::Config, Vec<String>, Down) {
    up_noiseless_edited(tb, kind, |_| {})
}

/// [`up_noiseless_with`], the configuration edited by `edit` too.
fn up_noiseless_edited(
    tb: &TestBus,
    kind: EstimatorKind,
    edit: impl Fn(&mut toml::Table),
) -> (efc_config::Config, Vec<String>, Down) {
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/config/hcst-t.toml"))
        .unwrap();
    let mut table: toml::Table = toml::from_str(&text).unwrap();
    table.remove("plant");
    table["optics"]["pupil_samples"] = toml::Value::Integer(64);
    table["estimator"]["kind"] = toml::Value::String(kind.to_string());
    edit(&mut table);
    let cfg_path = std::env::temp_dir().join(format!("{}.toml", tb.params.prefix));
    std::fs::write(&cfg_path, toml::to_string(&table).unwrap()).unwrap();
    let cfg = efc_config::Config::load(&cfg_path).unwrap();
    let mut args = s(&["--config", cfg_path.to_str().unwrap()]);
    args.extend(tb.args());
    let up = Command::new(env!("CARGO_BIN_EXE_efcctl"))
        .arg("up")
        .args(&args)
        .status()
        .unwrap();
    let down = Down(args.clone(), cfg_path);
    assert!(up.success(), "efcctl up failed");
    (cfg, args, down)
}

#[test]
fn five_iterations_over_the_bus_equal_the_in_process_loop() {
    bus_equals_in_process("loop", EstimatorKind::Pairwise, 1e4);
}

/// The same behind a spectrometer in the 8 % band (`[photodiode] backend =
/// "sim-spectrometer"`, `[bands] light = "broad"`): the in-process loop
/// with `Readout::Spectrometer` over the broad band, bit for bit.
#[test]
fn five_spectrometer_iterations_over_the_bus_equal_the_in_process_loop() {
    bus_equals_in_process("specloop", EstimatorKind::Pairwise, 1e2);
}

/// The same behind a filter stepped through the band for each reading
/// (`"sim-filter"`): the photodiode reads the bands one after another, the
/// values are the spectrometer's, so the loop is too, bit for bit.
#[test]
fn five_filter_iterations_over_the_bus_equal_the_in_process_loop() {
    bus_equals_in_process("filterloop", EstimatorKind::Pairwise, 1e2);
}

/// The same behind the filter with `[control.probes] per_band`: the
/// unprobed state read in every band, then each band's probes at its own
/// amplitude, each read in that band alone (the filter moved once a band):
/// the in-process loop with `Readout::PerBand`, bit for bit, and its DM
/// states (1 + 5 bands × 4 probes an iteration).
#[test]
fn five_per_band_filter_iterations_over_the_bus_equal_the_in_process_loop() {
    bus_equals_in_process("perbandloop", EstimatorKind::Pairwise, 1e2);
}

/// The same with two fibers, monochromatic (a photodiode each, nulled
/// together; the probes the sum of both fibers' sinusoids): fiber 0's row
/// (the reading's summary) and every control command, bit for bit.
#[test]
fn five_two_fiber_iterations_over_the_bus_equal_the_in_process_loop() {
    bus_equals_in_process("portloop", EstimatorKind::Pairwise, 1e2);
}

/// The same with `[estimator] kind = "ekf"`: the estimator daemon's filter,
/// kept across iterations and fed one reading at a time, chooses the
/// probes (both pairs as pair differences in the first iteration, a pair
/// per part of its plan; then one pair an iteration), and the supervisor
/// runs its plan: every row and every control command bit for bit equal to
/// the in-process loop's with `EstimatorKind::Ekf` (the nominal variance of
/// a noiseless reading on both sides, `efc_wfsc::ekf::nominal_variance`).
#[test]
fn five_ekf_iterations_over_the_bus_equal_the_in_process_loop() {
    bus_equals_in_process("ekfloop", EstimatorKind::Ekf, 1e2);
}

/// The same with a model of both circular polarizations (`[control]
/// opposite_polarization` = 0.5 %, 4 probe pairs): the estimator daemon's
/// 5-state filter takes every pair as a pair difference in every iteration
/// (a part of the plan each), publishes x₊ and x₋
/// (`EstimateKind::FibxelTwoPolarizations`), and the controller's EFC
/// nulls the total: bit for bit the in-process loop's.
#[test]
fn five_two_polarization_ekf_iterations_over_the_bus_equal_the_in_process_loop() {
    bus_equals_in_process("polloop", EstimatorKind::Ekf, 1e2);
}

/// The EKF behind the spectrometer in the 8 % band: one filter over every
/// channel's fibxel (the stacked Jacobian's rows, each in its wavelength's
/// P0), every spectrum one update with each channel's own variance, one
/// probe amplitude for all (the smallest of the elements' own): bit for
/// bit the in-process loop's with `Readout::Spectrometer` and the EKF.
#[test]
fn five_spectrometer_ekf_iterations_over_the_bus_equal_the_in_process_loop() {
    bus_equals_in_process("ekfspecloop", EstimatorKind::Ekf, 1e2);
}

/// Both polarizations behind the spectrometer (η = 0.5 %, 4 pairs): one
/// 5-state filter over every channel's x₊ and x₋ (the stacked G₊ and G₋),
/// every pair every iteration; the estimate every channel's x₊ then every
/// x₋, and the controller nulls the total in every channel: bit for bit
/// the in-process loop's.
#[test]
fn five_two_polarization_spectrometer_iterations_over_the_bus_equal_the_in_process_loop() {
    bus_equals_in_process("polspecloop", EstimatorKind::Ekf, 1e2);
}

/// The EKF with two fibers at λ0 (a photodiode each, read at once): one
/// filter of both fibxels, bit for bit the in-process loop's.
#[test]
fn five_two_fiber_ekf_iterations_over_the_bus_equal_the_in_process_loop() {
    bus_equals_in_process("ekfportloop", EstimatorKind::Ekf, 1e2);
}

/// 5 noiseless iterations of `kind` over the bus (test bus `tag`) against
/// the in-process loop, bit for bit; the in-process SMF NI must fall by
/// `gain` in 2 iterations. Test bus `polloop`: a model of both
/// polarizations.
fn bus_equals_in_process(tag: &str, kind: EstimatorKind, gain: f64) {
    let tb = TestBus::new(tag);
    let two = tag == "polloop" || tag == "polspecloop";
    let per_band = tag == "perbandloop";
    let filter = tag == "filterloop" || per_band;
    let spec = ["specloop", "ekfspecloop", "polspecloop"].contains(&tag) || filter;
    let ports = tag == "portloop" || tag == "ekfportloop";
    let (cfg, bus, _down) = up_noiseless_edited(&tb, kind, |t| {
        if spec {
            let mut pd = toml::Table::new();
            let backend = if filter {
                "sim-filter"
            } else {
                "sim-spectrometer"
            };
            pd.insert("backend".into(), toml::Value::String(backend.into()));
            t.insert("photodiode".into(), toml::Value::Table(pd));
            t["bands"]
                .as_table_mut()
                .unwrap()
                .insert("light".into(), toml::Value::String("broad".into()));
        }
        if per_band {
            t["control"]["probes"]
                .as_table_mut()
                .unwrap()
                .insert("per_band".into(), toml::Value::Boolean(true));
        }
        if ports {
            let fibers = t["optics"]["fibers"].as_array_mut().unwrap();
            let mut second = fibers[0].clone();
            second["position_lam0_d"] =
                toml::Value::Array(vec![toml::Value::Float(-2.5), toml::Value::Float(3.0)]);
            fibers.push(second);
        }
        if two {
            t["control"]["opposite_polarization"] = toml::Value::Float(0.005);
            t["control"]["probes"]["pairs"] = toml::Value::Integer(4);
        }
    });
    let out = std::env::temp_dir().join(format!("{}-run", tb.params.prefix));
    let efcctl = env!("CARGO_BIN_EXE_efcctl");
    let run = Command::new(efcctl)
        .arg("run")
        .args(&bus)
        .args(["--iterations", "5", "--out", out.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "efcctl run: {}",
        String::from_utf8_lossy(&run.stderr)
    );
    let bus_ni: Vec<f64> = if spec || ports {
        csv_columns(
            &std::fs::read_to_string(out.join("iterations.csv")).unwrap(),
            &["smf_ni"],
        )
        .iter()
        .map(|r| r[0].parse().unwrap())
        .collect()
    } else {
        ni_columns(&out).0
    };
    for f in [
        "config.toml",
        "ni.png",
        "ni_states.png",
        "ni_time.png",
        "dm.fits",
        "dm.png",
        "psf_before.fits",
        "psf_after.png",
        "bus.efcrec",
    ] {
        assert!(out.join(f).exists(), "run product {f} missing");
    }

    let band = cfg
        .band(if spec {
            efc_config::BandKind::Broad
        } else {
            efc_config::BandKind::Mono
        })
        .unwrap();
    // The in-process loop after k = 0..=5 iterations (a run of k iterations
    // ends in the same state as the first k of a longer one): its records
    // and the DM command it leaves.
    let mut sim_recs = Vec::new();
    let mut sim_states = Vec::new();
    let mut sim_cmds = Vec::new();
    for k in 0..=5 {
        let readout = if per_band {
            efc_wfsc::sim::Readout::PerBand
        } else if spec {
            efc_wfsc::sim::Readout::Spectrometer
        } else {
            efc_wfsc::sim::Readout::PerChannel
        };
        let settings = noiseless(&cfg, (Mode::Fiber, kind), k, readout);
        let mut sim = Simulation::new(&cfg.optics, &band, &band, settings).unwrap();
        let recs = sim.run(|_| {}).unwrap();
        if k == 5 {
            sim_recs = recs;
            sim_states = sim.dm_states().to_vec();
        }
        sim_cmds.push(sim.command.as_slice().to_vec());
    }
    let sim_ni: Vec<f64> = sim_recs.iter().map(|r| r.band.smf_ni[0]).collect();
    eprintln!("bus {bus_ni:?}\nsim {sim_ni:?}");
    assert_eq!(bus_ni.len(), 6);
    assert!(sim_ni[0] / sim_ni[2] > gain, "the loop converges");
    // Every row, bit for bit (efcctl writes shortest round-trip decimals):
    // the SMF NI, and the DM RMS and P-V [nm] as efcctl computes them from
    // the supervisor's [m].
    let csv = std::fs::read_to_string(out.join("iterations.csv")).unwrap();
    let states: Vec<usize> = csv_columns(&csv, &["dm_states"])
        .iter()
        .map(|r| r[0].parse().unwrap())
        .collect();
    // The DM states each iteration cost are the same; the bus also counts
    // the measurement of the state each row reports (in-process, the
    // record's NI is the truth's, not a measurement).
    let want: Vec<usize> = sim_states.iter().map(|s| s + 1).collect();
    assert_eq!(
        states, want,
        "DM states: bus {states:?}, in-process {sim_states:?}"
    );
    let rows = csv_columns(&csv, &["iteration", "smf_ni", "dm_rms_nm", "dm_pv_nm"]);
    assert_eq!(rows.len(), sim_recs.len(), "{csv}");
    let mut differ = Vec::new();
    for (row, rec) in rows.iter().zip(&sim_recs) {
        assert_eq!(row[0], rec.iteration.to_string(), "iteration column");
        let want = [rec.band.smf_ni[0], rec.dm.rms_m * 1e9, rec.dm.pv_m * 1e9];
        for (name, (text, w)) in ["smf_ni", "dm_rms_nm", "dm_pv_nm"]
            .iter()
            .zip(row[1..].iter().zip(want))
        {
            let got: f64 = text.parse().unwrap();
            if got.to_bits() != w.to_bits() {
                differ.push(format!(
                    "iteration {}: {name} bus {got:e}, in-process {w:e}",
                    rec.iteration
                ));
            }
        }
    }
    assert!(differ.is_empty(), "rows differ:\n{}", differ.join("\n"));
    // The control commands of the recording (the controller's start-up
    // zero aside), one per iteration, against the simulation's command
    // after that iteration.
    let controls: Vec<(u64, Vec<f64>)> = recording::open_file(&out.join("bus.efcrec"))
        .unwrap()
        .map(|r| r.expect("a valid recording"))
        .filter(|r| r.topic == DmControl::ID)
        .filter_map(|r| {
            let h: DmChannelHeader = bytemuck::pod_read_unaligned(&r.header);
            (h.seq != NO_SEQ).then(|| {
                let u = r
                    .payload
                    .chunks_exact(8)
                    .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
                    .collect();
                (h.iteration, u)
            })
        })
        .collect();
    assert_eq!(
        controls.iter().map(|c| c.0).collect::<Vec<_>>(),
        (0..5).collect::<Vec<u64>>(),
        "one control command per iteration"
    );
    for (it, u) in &controls {
        let want = &sim_cmds[*it as usize + 1];
        assert_eq!(u.len(), want.len(), "iteration {it}: command length");
        let n_diff = u
            .iter()
            .zip(want)
            .filter(|(a, b)| a.to_bits() != b.to_bits())
            .count();
        assert_eq!(
            n_diff,
            0,
            "iteration {it}: {n_diff} of {} heights differ from the in-process command",
            u.len()
        );
    }
    let elements = if spec {
        5
    } else if ports {
        2
    } else {
        1
    };
    check_plans_and_covariances(&out.join("bus.efcrec"), kind, two, elements);
    if tag == "loop" {
        reapply_the_solution(&cfg, &tb, &bus, &out, &controls[controls.len() - 1].1);
    }
    let _ = std::fs::remove_dir_all(&out);
}

/// The run's `dm_command.fits` is the DM's final command `last` [m] (the
/// flat channel is zero here, so the DM held the control command alone),
/// bit for bit, and `efcctl flat --file` reapplies it: the DM then holds
/// the control command plus the same heights on its flat channel, 2 × last
/// exactly.
fn reapply_the_solution(
    cfg: &efc_config::Config,
    tb: &TestBus,
    bus: &[String],
    out: &std::path::Path,
    last: &[f64],
) {
    use efc_bus::topics::DmApplied;
    let file = out.join("dm_command.fits");
    let n = cfg.optics.dm.n_act;
    let heights =
        efc_hw::dm_patterns::read_flat(&file, n).expect("dm_command.fits reads as a flat");
    assert_eq!(heights.len(), last.len());
    let differ = heights
        .iter()
        .zip(last)
        .filter(|(a, b)| a.to_bits() != b.to_bits())
        .count();
    assert_eq!(
        differ, 0,
        "dm_command.fits differs from the last control command"
    );
    // The last plane of the per-iteration cube is the same command.
    let cube = out.join("dm_commands.fits");
    let hdus = efc_io::fits_hdus::read_hdus(&cube).unwrap();
    let Some(efc_io::fits_hdus::HduData::Image(c, _)) = hdus.first().map(|h| &h.data) else {
        panic!("dm_commands.fits has no cube");
    };
    let plane = efc_hw::dm_patterns::read_flat_plane(&cube, n, c.axes[2] - 1).unwrap();
    assert!(
        plane
            .iter()
            .zip(last)
            .all(|(a, b)| a.to_bits() == b.to_bits()),
        "the cube's last plane is the last command"
    );
    let b = efc_bus::Bus::open(&tb.params, "test-reapply", cfg.bus_sizing()).unwrap();
    let applied = b.subscriber::<DmApplied>().unwrap();
    let flat = Command::new(env!("CARGO_BIN_EXE_efcctl"))
        .arg("flat")
        .args(bus)
        .args(["--file", file.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(
        flat.status.success(),
        "efcctl flat: {}",
        String::from_utf8_lossy(&flat.stderr)
    );
    let want: Vec<f64> = last.iter().map(|u| 2.0 * u).collect();
    let end = std::time::Instant::now() + std::time::Duration::from_secs(10);
    loop {
        while let Some(a) = applied.receive().unwrap() {
            if a.payload() == want.as_slice() {
                return;
            }
        }
        assert!(
            std::time::Instant::now() < end,
            "the DM never held control + the reapplied flat"
        );
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
}

/// The recording of a 5-iteration noiseless run with estimator `kind`:
/// with the EKF, its plans (iteration 0 in two parts, a pair each, the
/// first flagged `PLAN_MORE`; then one pair an iteration, `it mod 2`; with
/// `two` polarizations, every iteration in 4 parts, a pair each) and
/// estimates of `elements` fibxels with covariances (5 values per value);
/// pairwise, neither.
fn check_plans_and_covariances(
    rec: &std::path::Path,
    kind: EstimatorKind,
    two: bool,
    elements: u32,
) {
    use efc_bus::schema::{EstimateHeader, EstimateKind, EstimatePlanHeader, PLAN_MORE};
    use efc_bus::topics::{Estimate, EstimatePlan};
    let records: Vec<_> = recording::open_file(rec)
        .unwrap()
        .map(|r| r.expect("a valid recording"))
        .collect();
    // (iteration, more, pairs of the steps)
    let plans: Vec<(u64, bool, Vec<u64>)> = records
        .iter()
        .filter(|r| r.topic == EstimatePlan::ID)
        .map(|r| {
            let h: EstimatePlanHeader = bytemuck::pod_read_unaligned(&r.header);
            let p: Vec<f64> = r
                .payload
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
                .collect();
            let pairs = p.chunks_exact(3).map(|t| t[0] as u64).collect();
            (h.iteration, h.flags & PLAN_MORE != 0, pairs)
        })
        .filter(|p| p.0 < 5)
        .collect();
    let estimates: Vec<(EstimateHeader, usize)> = records
        .iter()
        .filter(|r| r.topic == Estimate::ID)
        .map(|r| (bytemuck::pod_read_unaligned(&r.header), r.payload.len() / 8))
        .collect();
    assert_eq!(estimates.len(), 5, "an estimate per iteration");
    if two {
        let want: Vec<(u64, bool, Vec<u64>)> = (0..5)
            .flat_map(|it| (0..4).map(move |k| (it, k < 3, vec![k, k])))
            .collect();
        assert_eq!(plans, want, "the two-polarization EKF's plans");
        for (h, len) in &estimates {
            assert_eq!(h.kind, EstimateKind::FibxelTwoPolarizations as u32);
            assert_eq!(h.n, 2 * elements, "x₊ and x₋ of every fibxel");
            assert_eq!(h.has_covariance, 1);
            assert_eq!(*len, 5 * h.n as usize, "values and covariances");
        }
    } else if kind == EstimatorKind::Ekf {
        let want: Vec<(u64, bool, Vec<u64>)> = vec![
            (0, true, vec![0, 0]),
            (0, false, vec![1, 1]),
            (1, false, vec![1, 1]),
            (2, false, vec![0, 0]),
            (3, false, vec![1, 1]),
            (4, false, vec![0, 0]),
        ];
        assert_eq!(plans, want, "the EKF's plans");
        for (h, len) in &estimates {
            assert_eq!(h.n, elements, "a value per fibxel");
            assert_eq!(h.has_covariance, 1);
            assert_eq!(*len, 5 * h.n as usize, "values and covariances");
        }
    } else {
        assert!(plans.is_empty(), "pairwise publishes no plan");
        assert!(
            estimates
                .iter()
                .all(|(h, len)| h.has_covariance == 0 && *len == 2 * h.n as usize)
        );
    }
}

/// `efcctl demo` with the shipped HCST-T config (its noisy, mismatched
/// [plant] with the lab's limits): every daemon runs as its own process, the
/// SMF NI after 10 iterations is ≥ 100× below the start (the paper's lab
/// factor), the
/// run directory holds every product, and after `down` nothing is left.
#[test]
fn the_demo_reduces_the_smf_ni_100_times_and_leaves_nothing_behind() {
    let tb = TestBus::new("demo");
    let out = std::env::temp_dir().join(format!("{}-demo", tb.params.prefix));
    let cfg = concat!(env!("CARGO_MANIFEST_DIR"), "/config/hcst-t.toml");
    let run = Command::new(env!("CARGO_BIN_EXE_efcctl"))
        .args([
            "demo",
            "--config",
            cfg,
            "--iterations",
            "10",
            "--out",
            out.to_str().unwrap(),
        ])
        .args([
            "--instance",
            &tb.params.instance,
            "--prefix",
            &tb.params.prefix,
        ])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(
        run.status.success(),
        "demo failed: {stdout}\n{}",
        String::from_utf8_lossy(&run.stderr)
    );
    // Seven daemons came up as separate processes.
    let pids: std::collections::BTreeSet<&str> = stdout
        .lines()
        .filter(|l| l.contains(" alive (pid "))
        .filter_map(|l| l.split("(pid ").nth(1))
        .collect();
    assert_eq!(pids.len(), 7, "{stdout}");
    let (ni, _) = ni_columns(&out);
    assert_eq!(ni.len(), 11);
    // The final NI, not the best one: the loop must hold its gain
    // (RESULTS.md: 1.42e-4 → 1.02e-6 at iteration 10, 140×).
    assert!(
        ni[0] / ni[10] >= 100.0,
        "SMF NI {:e} → {:e} after 10 iterations",
        ni[0],
        ni[10]
    );
    for f in efc_runs::rundir::PRODUCTS {
        assert!(out.join(f).exists(), "run product {f} missing");
    }
    let status = Command::new(env!("CARGO_BIN_EXE_efcctl"))
        .args([
            "status",
            "--config",
            cfg,
            "--instance",
            &tb.params.instance,
            "--prefix",
            &tb.params.prefix,
        ])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&status.stdout);
    assert!(
        text.contains("nothing left") || text.contains(" 0 files"),
        "status after down: {text}"
    );
    let _ = std::fs::remove_dir_all(&out);
}

/// Pixel-mode EFC over the bus (every daemon a process, `efcctl run --mode
/// pixel`, truth = model, noiseless, 4 iterations) against efc-wfsc's
/// `Simulation` in pixel mode with the same config: per iteration the
/// camera dark-hole NI (mean over the pixels within
/// `dark_hole_radius_lam0_d` of the fiber) and the SMF NI.
///
/// The arithmetic is the same except one rounding: the camera frame is f32
/// (efc-bus `FrameHeader` + `[f32]`), so each pixel intensity the bus loop
/// measures carries a relative error ≤ u = 2⁻²⁴ ≈ 6e-8 that the in-process
/// loop does not have. Iteration 0 (no control yet) is then equal to u for
/// the camera NI (a mean of values each within u) and to 1e-9 for the SMF
/// NI (the photodiode path is f64, as in fiber mode). From iteration k ≥ 1
/// the DM commands differ: the pairwise estimate of iteration k−1 errs by
/// ≈ κ u |x_{k−1}| (κ: the probe-matrix condition number and the (I₊+I₋)/
/// (I₊−I₋) ≈ (1+r)/2√r factor of a difference of intensities at probe ratio
/// r), and EFC turns that into a field error of the same size, so the NI
/// after the step differs by a relative ≈ 2 κ u √(NI_{k−1}/NI_k). The test
/// allows 100 u √(NI_{k−1}/NI_k) (κ ≲ 50) and prints the measured ratio to
/// that bound.
#[test]
fn pixel_mode_over_the_bus_equals_the_in_process_loop_to_f32_rounding() {
    let tb = TestBus::new("pxloop");
    let iterations = 4usize;
    let (cfg, bus, down) = up_noiseless(&tb);
    let out = std::env::temp_dir().join(format!("{}-pxrun", tb.params.prefix));
    let efcctl = env!("CARGO_BIN_EXE_efcctl");
    let run = Command::new(efcctl)
        .arg("run")
        .args(&bus)
        .args(["--mode", "pixel", "--iterations", &iterations.to_string()])
        .args(["--out", out.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "efcctl run --mode pixel: {}",
        String::from_utf8_lossy(&run.stderr)
    );
    drop(down);
    let (bus_smf, bus_cam) = ni_columns(&out);
    for f in [
        "config.toml",
        "ni.png",
        "ni_states.png",
        "ni_time.png",
        "dm.fits",
        "dm.png",
        "psf_before.fits",
        "psf_after.fits",
        "bus.efcrec",
    ] {
        assert!(out.join(f).exists(), "run product {f} missing");
    }

    // The in-process loop: after k iterations (a run of k iterations ends
    // in the same state as the first k of a longer one), the truth's
    // dark-hole pixels read out as the simulation measures them.
    let band = cfg.band(efc_config::BandKind::Mono).unwrap();
    let mut sim_smf = Vec::new();
    let mut sim_cam = Vec::new();
    for k in 0..=iterations {
        let per_channel = efc_wfsc::sim::Readout::PerChannel;
        let settings = noiseless(&cfg, (Mode::Pixel, EstimatorKind::Pairwise), k, per_channel);
        let mut sim = Simulation::new(&cfg.optics, &band, &band, settings).unwrap();
        let recs = sim.run(|_| {}).unwrap();
        sim_smf.push(recs[k].band.smf_ni[0]);
        let peak = sim.truth().channels()[0].peak;
        let u = sim.command.clone();
        let dh = sim.truth_values(0, &u);
        sim_cam.push(dh.iter().map(|y| y.norm_sqr() / peak).sum::<f64>() / dh.len() as f64);
    }
    eprintln!("bus camera {bus_cam:?}\nsim camera {sim_cam:?}");
    eprintln!("bus SMF    {bus_smf:?}\nsim SMF    {sim_smf:?}");
    assert_eq!(bus_cam.len(), iterations + 1);
    assert!(
        sim_cam[0] / sim_cam[iterations] > 100.0,
        "the loop converges"
    );
    let u = 2f64.powi(-24);
    for k in 0..=iterations {
        let (tol_cam, tol_smf) = if k == 0 {
            (u, 1e-9)
        } else {
            let t = |v: &[f64]| 100.0 * u * (v[k - 1] / v[k]).sqrt();
            (t(&sim_cam), t(&sim_smf))
        };
        let e_cam = (bus_cam[k] - sim_cam[k]).abs() / sim_cam[k];
        let e_smf = (bus_smf[k] - sim_smf[k]).abs() / sim_smf[k];
        eprintln!(
            "it {k}: camera rel. diff {e_cam:.2e} (bound {tol_cam:.2e}), SMF {e_smf:.2e} (bound {tol_smf:.2e})"
        );
        assert!(
            e_cam <= tol_cam,
            "iteration {k}: camera NI bus {:e}, in-process {:e}",
            bus_cam[k],
            sim_cam[k]
        );
        assert!(
            e_smf <= tol_smf,
            "iteration {k}: SMF NI bus {:e}, in-process {:e}",
            bus_smf[k],
            sim_smf[k]
        );
    }
    let _ = std::fs::remove_dir_all(&out);
}

/// `efcctl demo --mode pixel` with the shipped HCST-T config (noisy camera
/// with a full well of 1e-4 of the peak at the configured exposure, the
/// model errors and the lab's limits): the camera dark-hole NI falls ≥ 10×
/// within 10 iterations and stays there (measured: 2.0e-4 → 1.2e-6, see
/// RESULTS.md), and after `down` nothing is left.
#[test]
fn the_pixel_demo_reduces_the_dark_hole_ni_10_times() {
    let tb = TestBus::new("pxdemo");
    let out = std::env::temp_dir().join(format!("{}-pxdemo", tb.params.prefix));
    let cfg = concat!(env!("CARGO_MANIFEST_DIR"), "/config/hcst-t.toml");
    let run = Command::new(env!("CARGO_BIN_EXE_efcctl"))
        .args(["demo", "--config", cfg, "--mode", "pixel"])
        .args(["--iterations", "10", "--out", out.to_str().unwrap()])
        .args(tb.args())
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(
        run.status.success(),
        "pixel demo failed: {stdout}\n{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let (smf, cam) = ni_columns(&out);
    eprintln!("camera NI {cam:?}\nSMF NI {smf:?}");
    assert_eq!(cam.len(), 11);
    assert!(cam.iter().all(|v| v.is_finite() && *v > 0.0), "{cam:?}");
    assert!(smf.iter().all(|v| v.is_finite()), "{smf:?}");
    assert!(
        cam[0] / cam[10] >= 10.0,
        "camera dark-hole NI {:e} → {:e}",
        cam[0],
        cam[10]
    );
    for f in [
        "ni.png",
        "dm.fits",
        "psf_before.fits",
        "psf_after.fits",
        "bus.efcrec",
    ] {
        assert!(out.join(f).exists(), "run product {f} missing");
    }
    let status = Command::new(env!("CARGO_BIN_EXE_efcctl"))
        .args(["status", "--config", cfg])
        .args(tb.args())
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&status.stdout);
    assert!(
        text.contains("nothing left") || text.contains(" 0 files"),
        "status after down: {text}"
    );
    let _ = std::fs::remove_dir_all(&out);
}

/// `efcctl set` over the bus, noiseless HCST-T at N = 64: a pause set
/// between runs (from the next run's start) spaces the iterations 0.7 s
/// apart; `set --gain 0.5` in the run applies from the next iteration f
/// (the supervisor's answer says which), so the control command of every
/// iteration before f is the in-process loop's (gain 1) bit for bit and
/// iteration f's step is half the in-process one's from the same state
/// (the same estimate, half the gain: to 1e-9 of the step and the rounding
/// of the commands it is read back from). Each accepted set is
/// a `control/params` in the recording, and every later `loop/status`
/// states it. An invalid set (gain 2) is refused naming `control.gain`,
/// exits 1 and changes nothing.
#[test]
fn set_changes_the_gain_from_the_next_iteration_and_a_bad_set_nothing() {
    use efc_bus::schema::{LoopParams, LoopStatus};
    use efc_bus::topics::{Params, Status};
    let tb = TestBus::new("set");
    let (cfg, bus, _down) = up_noiseless(&tb);
    let efcctl = env!("CARGO_BIN_EXE_efcctl");
    let set = |args: &[&str]| {
        Command::new(efcctl)
            .arg("set")
            .args(&bus)
            .args(args)
            .output()
            .unwrap()
    };
    let pause = set(&["--pause-s", "0.7"]);
    assert!(pause.status.success(), "{pause:?}");
    let out = std::env::temp_dir().join(format!("{}-run", tb.params.prefix));
    let mut run = Proc(
        Command::new(efcctl)
            .arg("run")
            .args(&bus)
            .args(["--iterations", "4", "--out", out.to_str().unwrap()])
            .spawn()
            .unwrap(),
    );
    let node = tb.open("test-set");
    let status = node.msg_subscriber::<Status>().unwrap();
    let end = std::time::Instant::now() + std::time::Duration::from_secs(60);
    while !std::iter::from_fn(|| status.receive().unwrap())
        .any(|s| s.iteration >= 1 && s.ni_smf.is_finite())
    {
        assert!(std::time::Instant::now() < end, "no iteration 1");
        status.wait(std::time::Duration::from_millis(20)).unwrap();
    }
    let bad = set(&["--gain", "2"]);
    let why = String::from_utf8_lossy(&bad.stderr);
    assert_eq!(bad.status.code(), Some(1), "{why}");
    assert!(why.contains("control.gain"), "{why}");
    let good = set(&["--gain", "0.5"]);
    let said = String::from_utf8_lossy(&good.stdout).to_string();
    assert!(good.status.success(), "{good:?}");
    let from: u64 = said
        .split("from iteration ")
        .nth(1)
        .and_then(|t| t.split(|c: char| !c.is_ascii_digit()).next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no iteration in {said:?}"));
    assert!((2..4).contains(&from), "{said}");
    assert!(run.0.wait().unwrap().success(), "efcctl run failed");

    let records: Vec<_> = recording::open_file(&out.join("bus.efcrec"))
        .unwrap()
        .map(|r| r.expect("a valid recording"))
        .collect();
    let params: Vec<LoopParams> = (records.iter())
        .filter(|r| r.topic == Params::ID)
        .map(|r| bytemuck::pod_read_unaligned(&r.header))
        .collect();
    let last = params.last().expect("control/params recorded");
    assert_eq!((last.gain, last.from_iteration), (0.5, from), "{params:?}");
    assert_eq!(last.pause_s, 0.7, "the pause is kept");
    assert!(
        params.iter().all(|p| p.gain != 2.0),
        "the bad set is not announced"
    );
    let statuses: Vec<LoopStatus> = (records.iter())
        .filter(|r| r.topic == Status::ID)
        .map(|r| bytemuck::pod_read_unaligned(&r.header))
        .filter(|s: &LoopStatus| s.ni_smf.is_finite())
        .collect();
    // Every status states the parameters in force for the next iteration:
    // the set's from iteration f on, the pause's before f − 1 (whose
    // status may come before or after the set).
    for s in &statuses {
        if s.iteration >= from {
            assert_eq!(s.gain, 0.5, "loop/status of iteration {}", s.iteration);
        } else if s.iteration + 1 < from {
            assert_eq!(s.gain, 1.0, "loop/status of iteration {}", s.iteration);
        }
    }
    // The control commands, by iteration, against the in-process loop's.
    let controls: Vec<(u64, Vec<f64>)> = (records.iter())
        .filter(|r| r.topic == DmControl::ID)
        .filter_map(|r| {
            let h: DmChannelHeader = bytemuck::pod_read_unaligned(&r.header);
            (h.seq != NO_SEQ).then(|| {
                let u = (r.payload.chunks_exact(8))
                    .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
                    .collect();
                (h.iteration, u)
            })
        })
        .collect();
    assert_eq!(controls.len(), 4, "one command per iteration");
    let band = cfg.band(efc_config::BandKind::Mono).unwrap();
    let sim_cmd = |k: usize| {
        let per_channel = efc_wfsc::sim::Readout::PerChannel;
        let settings = noiseless(&cfg, (Mode::Fiber, EstimatorKind::Pairwise), k, per_channel);
        let mut sim = Simulation::new(&cfg.optics, &band, &band, settings).unwrap();
        sim.run(|_| {}).unwrap();
        sim.command.as_slice().to_vec()
    };
    let f = from as usize;
    for (it, u) in controls.iter().take(f) {
        let want = sim_cmd(*it as usize + 1);
        assert!(
            u.iter().zip(&want).all(|(a, b)| a.to_bits() == b.to_bits()),
            "iteration {it}: not the in-process command"
        );
    }
    let (before, sim_after) = (sim_cmd(f), sim_cmd(f + 1));
    let bus_after = &controls[f].1;
    let full: Vec<f64> = sim_after.iter().zip(&before).map(|(a, b)| a - b).collect();
    let scale = full.iter().fold(0.0f64, |m, d| m.max(d.abs()));
    assert!(scale > 0.0);
    // Half the gain is the same solution × 0.5; the steps are read back as
    // differences of commands, so to the commands' rounding (1e-15 of the
    // largest height) besides 1e-9 of the step.
    let heights = before.iter().fold(0.0f64, |m, u| m.max(u.abs()));
    for (k, d) in full.iter().enumerate() {
        let half = bus_after[k] - before[k];
        assert!(
            (half - 0.5 * d).abs() <= 1e-9 * scale + 1e-15 * heights,
            "actuator {k}: step {half:e}, half the gain-1 step {:e}",
            0.5 * d
        );
    }
    let _ = std::fs::remove_dir_all(&out);
}
