//! The daemons' EKF hold (`[estimator] kind = "ekf"` with `[control.hold]`):
//! from `from_iteration` on, the estimator's plans take `pairs` pair
//! differences an iteration at the hold's smallest amplitude, besides the
//! unprobed state; a hold the daemons cannot run is refused naming its key.

use crate::common::{TestBus, demo_of, iterations_csv, n64_config, refused_at_up};
use efc_bus::schema::{EstimatePlanHeader, PLAN_RETRY};
use efc_bus::topics::{EstimatePlan, Topic};

/// `[control.hold]` of `t` set to the table `hold` (its keys and values).
fn set_hold(t: &mut toml::Table, hold: &[(&str, toml::Value)]) {
    t["estimator"]["kind"] = "ekf".into();
    let control = t["control"].as_table_mut().unwrap();
    let table: toml::Table = hold
        .iter()
        .map(|(k, v)| (k.to_string(), v.clone()))
        .collect();
    control.insert("hold".into(), toml::Value::Table(table));
}

/// With the shipped noisy plant at N = 64 and the hold from iteration 5
/// with 2 pairs: iteration 4 takes the dig's one raw pair (its DM states:
/// 2, and iteration 5's unprobed one), iterations 5 and 6 two pair
/// differences each (4 + 1); every step of their plans is at least the
/// hold's 1.5 nm, and the dig's are below it (the covariance's amplitude).
/// Of a retried iteration (probe readings that reset every element) the
/// last attempt counts.
#[test]
fn the_hold_takes_its_pair_differences_from_its_iteration_over_the_bus() {
    let tb = TestBus::new("hold");
    let cfg = n64_config(&tb, |t| {
        set_hold(
            t,
            &[
                ("pair_differences", true.into()),
                ("pairs", 2.into()),
                ("from_iteration", 5.into()),
                ("min_amplitude_nm", 1.5.into()),
                ("actuator_sigma_m", 0.0.into()),
                ("drift_ni_per_s", 1e-10.into()),
            ],
        )
    });
    let (out, _clean) = demo_of(&tb, cfg, "hold", 7, &[]);
    let (head, rows) = iterations_csv(&out);
    let col = |name: &str| head.iter().position(|h| h == name).unwrap();
    // Each iteration's last row: the DM states up to its unprobed one.
    let mut states = std::collections::BTreeMap::new();
    for r in &rows {
        states.insert(r[col("iteration")] as u64, r[col("dm_states")] as u64);
    }
    let took = |it: u64| states[&(it + 1)] - states[&it];
    assert_eq!(
        [took(4), took(5), took(6)],
        [3, 5, 5],
        "DM states by iteration: {states:?}"
    );
    let plans: Vec<(EstimatePlanHeader, Vec<f64>)> =
        efc_bus::recording::open_file(&out.join("bus.efcrec"))
            .unwrap()
            .map(|r| r.unwrap())
            .filter(|r| r.topic == EstimatePlan::ID)
            .map(|r| {
                let h: EstimatePlanHeader = bytemuck::pod_read_unaligned(&r.header);
                let p = (r.payload.chunks_exact(8))
                    .map(|b| f64::from_le_bytes(b.try_into().unwrap()))
                    .collect();
                (h, p)
            })
            .collect();
    // The amplitudes of iteration `it`'s last attempt (a filter that reset
    // every element asks for the iteration again: `PLAN_RETRY`).
    let amplitudes = |it: u64| -> Vec<f64> {
        let mut a = Vec::new();
        for (h, p) in plans.iter().filter(|(h, _)| h.iteration == it) {
            if h.flags & PLAN_RETRY != 0 {
                a.clear();
            }
            a.extend(p.chunks_exact(3).map(|s| s[2]));
        }
        a
    };
    for it in [5, 6] {
        let a = amplitudes(it);
        assert_eq!(a.len(), 4, "iteration {it}: {a:?}");
        assert!(a.iter().all(|&a| a >= 1.5e-9), "iteration {it}: {a:?}");
    }
    let dig = amplitudes(4);
    assert_eq!(dig.len(), 2, "{dig:?}");
    assert!(dig.iter().all(|&a| a < 1.5e-9), "{dig:?}");
}

/// `unprobed = false` is for `efcctl simulate --maintain`: the daemons
/// read the unprobed state every iteration, so `efcctl up` fails (exit 2
/// of the model daemons, not restarted) naming `control.hold.unprobed`.
#[test]
fn a_hold_without_the_unprobed_state_is_refused_by_the_daemons() {
    refused_at_up(
        "holdnou",
        |t| {
            set_hold(
                t,
                &[
                    ("pair_differences", true.into()),
                    ("unprobed", false.into()),
                ],
            )
        },
        &[
            "control.hold.unprobed",
            "the daemons read the unprobed state",
        ],
    );
}
