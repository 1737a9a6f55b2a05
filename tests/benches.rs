//! A second bench (`config/bench-34.toml`: a 34×34-actuator DM with 32
//! across the pupil, a charge-6 vortex, two fibers, 775 nm), to show that
//! nothing in efc is sized for HCST-T: its demos run over the bus, every
//! daemon a process, in fiber and in pixel mode.

use crate::common::{TestBus, demo_of, iterations_csv as rows};

/// `config/bench-34.toml` copied to a temp file named after `tb`'s prefix
/// (`demo_of` removes it with the run).
fn bench_34(tb: &TestBus) -> std::path::PathBuf {
    let src = concat!(env!("CARGO_MANIFEST_DIR"), "/config/bench-34.toml");
    let path = std::env::temp_dir().join(format!("{}-bench34.toml", tb.params.prefix));
    std::fs::copy(src, &path).unwrap();
    path
}

/// Fiber mode, 5 iterations with the bench's noisy `[plant]`: both fibers
/// are read (a column each) and both nulls deepen ≥ 100× (measured in 10
/// iterations: 9.6e-5 → 1.7e-8 and 5.7e-5 → 2.9e-8).
#[test]
fn the_34_actuator_bench_runs_the_fiber_demo() {
    let tb = TestBus::new("b34");
    let (out, _clean) = demo_of(&tb, bench_34(&tb), "b34", 5, &[]);
    let (header, rows) = rows(&out);
    let f0 = header
        .iter()
        .position(|h| h == "smf_ni_f0")
        .expect("smf_ni_f0");
    let f1 = header
        .iter()
        .position(|h| h == "smf_ni_f1")
        .expect("smf_ni_f1");
    let (first, last) = (&rows[0], rows.last().unwrap());
    assert_eq!(last[0], 5.0, "the last row");
    for k in [f0, f1] {
        assert!(
            last[k] * 100.0 <= first[k],
            "{}: {} → {}",
            header[k],
            first[k],
            last[k]
        );
    }
}

/// Pixel mode: the dark hole of both fibers is dug (≥ 10× in 5
/// iterations; measured 731× in 10), and no daemon falls silent while it
/// computes the 34×34 DM's Jacobian and its SVD. Before the controller and
/// the estimator computed them beating (`efc_runtime::beating`), and before
/// the supervisor and the estimator stopped making the SVD they never use,
/// the DM writer found a daemon's heartbeat overdue and went to its safe
/// state 13 times in 10 iterations (the run went on by its retries, at
/// 7.6 s for 1 s of physics).
#[test]
fn a_pixel_run_on_the_34_actuator_bench_never_trips_the_dm() {
    let tb = TestBus::new("b34pix");
    let (out, _clean) = demo_of(&tb, bench_34(&tb), "b34pix", 5, &["--mode", "pixel"]);
    let (header, rows) = rows(&out);
    let cam = header.iter().position(|h| h == "camera_ni").unwrap();
    let (first, last) = (&rows[0], rows.last().unwrap());
    assert_eq!(last[0], 5.0, "the last row");
    assert!(
        last[cam] * 10.0 <= first[cam],
        "dark-hole NI {} → {}",
        first[cam],
        last[cam]
    );
    let dm_log = efc_daemon::instance::state_dir(&tb.params).join("efc-dm.log");
    let log = std::fs::read_to_string(&dm_log).unwrap();
    let trips: Vec<&str> = log
        .lines()
        .filter(|l| l.contains("heartbeat overdue"))
        .collect();
    assert!(trips.is_empty(), "the DM tripped:\n{}", trips.join("\n"));
}
