//! Tests of the DM writer's safety logic (`efc_hw::dm_guard`), public API only.

use efc_bus::schema::ChannelRole;
use efc_hw::dm_guard::{
    Command, DmGuard, DmLimits, LimitsError, Rejection, ResetRefused, SafeState, check_command,
};
use proptest::prelude::*;

/// Slack on the step limit [m] (one rounding of `last ± max_step`).
const STEP_SLACK_M: f64 = 1e-18;

// ---------------------------------------------------------------- helpers

fn bits(v: &[f64]) -> Vec<u64> {
    v.iter().map(|x| x.to_bits()).collect()
}

fn guard(limits: DmLimits) -> DmGuard {
    DmGuard::new(limits).expect("valid limits")
}

/// Checks that `h` is finite and within the stroke limits.
fn assert_in_limits(h: &[f64], lim: &DmLimits) -> Result<(), TestCaseError> {
    prop_assert_eq!(h.len(), lim.n_actuators);
    for (k, &x) in h.iter().enumerate() {
        prop_assert!(x.is_finite(), "actuator {} = {} not finite", k, x);
        prop_assert!(
            lim.min_m[k] <= x && x <= lim.max_m[k],
            "actuator {} = {} outside [{}, {}]",
            k,
            x,
            lim.min_m[k],
            lim.max_m[k]
        );
    }
    Ok(())
}

// ---------------------------------------------------------------- strategies

/// Heights [m] mixing normal µm ranges, huge values, NaN, ±Inf, subnormals,
/// signed zeros and overflow-prone values near ±f64::MAX.
fn height() -> impl Strategy<Value = f64> {
    prop_oneof![
        6 => -1e-6..1e-6_f64,
        2 => -1e-5..1e-5_f64,
        1 => -1e300..1e300_f64,
        1 => prop_oneof![Just(1e300), Just(-1e300), Just(1e308), Just(-1e308), Just(f64::MAX), Just(f64::MIN)],
        1 => Just(f64::NAN),
        1 => Just(f64::INFINITY),
        1 => Just(f64::NEG_INFINITY),
        1 => prop_oneof![
            Just(f64::MIN_POSITIVE / 4.0),
            Just(-f64::MIN_POSITIVE / 3.0),
            Just(f64::from_bits(1)),
            Just(0.0),
            Just(-0.0)
        ],
    ]
}

/// Mostly finite µm-range heights (so commands are often accepted).
fn mostly_finite_height() -> impl Strategy<Value = f64> {
    prop_oneof![12 => -3e-6..3e-6_f64, 2 => height()]
}

fn role() -> impl Strategy<Value = ChannelRole> {
    (0..4usize).prop_map(|i| ChannelRole::ALL[i])
}

fn safe_state() -> impl Strategy<Value = SafeState> {
    prop_oneof![
        Just(SafeState::Hold),
        Just(SafeState::Flat),
        Just(SafeState::Zero)
    ]
}

#[derive(Debug, Clone)]
enum Op {
    Set(ChannelRole, Vec<f64>, u64),
    Command,
    Safe(SafeState),
    ResetTrip,
}

/// Up to 50 operations on a DM of `n` actuators; vectors sometimes have the
/// wrong length.
fn ops(n: usize) -> impl Strategy<Value = Vec<Op>> {
    let len = prop_oneof![8 => Just(n), 1 => 0..(2 * n + 2)];
    let vals = prop_oneof![1 => height(), 2 => mostly_finite_height()];
    let set = (role(), len, any::<u64>()).prop_flat_map(move |(r, l, seq)| {
        proptest::collection::vec(vals.clone(), l).prop_map(move |v| Op::Set(r, v, seq))
    });
    let op = prop_oneof![
        6 => set,
        4 => Just(Op::Command),
        1 => safe_state().prop_map(Op::Safe),
        1 => Just(Op::ResetTrip),
    ];
    proptest::collection::vec(op, 0..=50)
}

fn uniform_limits() -> impl Strategy<Value = DmLimits> {
    (
        1..12usize,
        1e-7..5e-6_f64,
        1e-7..5e-6_f64,
        1e-9..2e-6_f64,
        0.01..=1.0_f64,
        1..5u32,
    )
        .prop_map(|(n, lo, hi, step, frac, upd)| DmLimits::uniform(n, -lo, hi, step, frac, upd))
}

/// Per-actuator limits, including ranges that exclude 0 on either side.
fn per_actuator_limits() -> impl Strategy<Value = DmLimits> {
    (1..12usize)
        .prop_flat_map(|n| {
            (
                proptest::collection::vec((-5e-6..5e-6_f64, 1e-8..5e-6_f64), n),
                1e-9..2e-6_f64,
                0.01..=1.0_f64,
                1..5u32,
            )
        })
        .prop_map(|(ranges, step, frac, upd)| DmLimits {
            n_actuators: ranges.len(),
            min_m: ranges.iter().map(|&(lo, _)| lo).collect(),
            max_m: ranges.iter().map(|&(lo, w)| lo + w).collect(),
            max_step_m: step,
            trip_fraction: frac,
            trip_updates: upd,
        })
}

fn limits_and_ops(
    limits: impl Strategy<Value = DmLimits>,
) -> impl Strategy<Value = (DmLimits, Vec<Op>)> {
    limits.prop_flat_map(|l| {
        let n = l.n_actuators;
        (Just(l), ops(n))
    })
}

// ---------------------------------------------------------------- the invariant checker

/// Runs `ops` on a fresh guard and checks every invariant after each step.
fn run_ops(limits: DmLimits, ops: Vec<Op>) -> Result<(), TestCaseError> {
    let mut g = guard(limits.clone());
    let n = limits.n_actuators;
    prop_assert_eq!(g.limits(), &limits);
    assert_in_limits(g.last_written(), &limits)?;
    let mut errors = 0u64;
    for op in ops {
        let before_last = g.last_written().to_vec();
        let before_channels: Vec<Vec<u64>> = ChannelRole::ALL
            .iter()
            .map(|&r| bits(g.channel(r)))
            .collect();
        let before_seq = g.channel_seq();
        let before_tripped = g.tripped();
        match op {
            Op::Set(role, v, seq) => {
                let res = g.set_channel(role, &v, seq);
                let after: Vec<Vec<u64>> = ChannelRole::ALL
                    .iter()
                    .map(|&r| bits(g.channel(r)))
                    .collect();
                match res {
                    Err(e) => {
                        errors += 1;
                        // Nothing changed.
                        prop_assert_eq!(&after, &before_channels);
                        prop_assert_eq!(g.channel_seq(), before_seq);
                        // The reason is the right one.
                        match e {
                            Rejection::Tripped { role: r } => {
                                prop_assert_eq!(r, ChannelRole::Control);
                                prop_assert_eq!(role, ChannelRole::Control);
                                prop_assert!(before_tripped);
                            }
                            Rejection::WrongLength {
                                role: r,
                                got,
                                expected,
                            } => {
                                prop_assert_eq!(r, role);
                                prop_assert_eq!(got, v.len());
                                prop_assert_eq!(expected, n);
                                prop_assert_ne!(got, expected);
                            }
                            Rejection::NonFinite {
                                role: r,
                                index,
                                value,
                            } => {
                                prop_assert_eq!(r, role);
                                prop_assert_eq!(v.len(), n);
                                prop_assert!(!value.is_finite());
                                prop_assert_eq!(value.to_bits(), v[index].to_bits());
                                prop_assert!(v[..index].iter().all(|x| x.is_finite()));
                            }
                        }
                    }
                    Ok(()) => {
                        prop_assert_eq!(v.len(), n);
                        prop_assert!(v.iter().all(|x| x.is_finite()));
                        prop_assert!(!(before_tripped && role == ChannelRole::Control));
                        prop_assert_eq!(bits(g.channel(role)), bits(&v));
                        let i = ChannelRole::ALL.iter().position(|&r| r == role).unwrap();
                        for (j, (a, b)) in after.iter().zip(&before_channels).enumerate() {
                            if j != i {
                                prop_assert_eq!(a, b);
                            }
                        }
                        let mut expect_seq = before_seq;
                        expect_seq[i] = seq;
                        prop_assert_eq!(g.channel_seq(), expect_seq);
                    }
                }
                prop_assert_eq!(g.last_written(), &before_last[..]);
            }
            Op::Command => {
                let sum: Vec<f64> = (0..n)
                    .map(|k| {
                        g.channel(ChannelRole::Flat)[k]
                            + g.channel(ChannelRole::Control)[k]
                            + g.channel(ChannelRole::Probe)[k]
                            + g.channel(ChannelRole::User)[k]
                    })
                    .collect();
                let c: Command = g.command();
                assert_in_limits(&c.heights_m, &limits)?;
                for (k, (h, l)) in c.heights_m.iter().zip(&before_last).enumerate() {
                    let d = (h - l).abs();
                    prop_assert!(
                        d <= limits.max_step_m + STEP_SLACK_M,
                        "actuator {} moved {} > max_step {}",
                        k,
                        d,
                        limits.max_step_m
                    );
                }
                prop_assert_eq!(bits(g.last_written()), bits(&c.heights_m));
                prop_assert!(c.clipped_stroke as usize <= n);
                prop_assert!(c.clipped_step as usize <= n);
                prop_assert!(c.non_finite_sum as usize <= n);
                prop_assert_eq!(c.tripped, g.tripped());
                if c.tripped {
                    prop_assert!(g.channel(ChannelRole::Control).iter().all(|&x| x == 0.0));
                    prop_assert_eq!(g.channel_seq()[1], u64::MAX);
                }
                // A command that did not trip and needed no correction is the
                // exact sum.
                if !c.tripped
                    && c.clipped_stroke == 0
                    && c.clipped_step == 0
                    && c.non_finite_sum == 0
                {
                    prop_assert_eq!(bits(&c.heights_m), bits(&sum));
                }
                let non_finite = sum.iter().filter(|x| !x.is_finite()).count();
                if !c.tripped || before_tripped {
                    prop_assert_eq!(c.non_finite_sum as usize, non_finite);
                }
            }
            Op::Safe(state) => {
                let flat = g.channel(ChannelRole::Flat).to_vec();
                let h = g.safe_command(state);
                assert_in_limits(&h, &limits)?;
                prop_assert_eq!(bits(g.last_written()), bits(&h));
                let expect: Vec<f64> = match state {
                    SafeState::Hold => before_last.clone(),
                    SafeState::Flat => (0..n)
                        .map(|k| flat[k].clamp(limits.min_m[k], limits.max_m[k]))
                        .collect(),
                    SafeState::Zero => (0..n)
                        .map(|k| 0.0_f64.clamp(limits.min_m[k], limits.max_m[k]))
                        .collect(),
                };
                prop_assert_eq!(bits(&h), bits(&expect));
                prop_assert_eq!(g.tripped(), before_tripped);
            }
            Op::ResetTrip => {
                g.reset_trip();
                prop_assert!(!g.tripped());
                prop_assert_eq!(
                    bits(g.channel(ChannelRole::Control)),
                    before_channels[1].clone()
                );
            }
        }
        prop_assert_eq!(g.rejected(), errors);
    }
    Ok(())
}

proptest! {
    #[test]
    fn random_operations_uniform_limits((limits, ops) in limits_and_ops(uniform_limits())) {
        run_ops(limits, ops)?;
    }

    #[test]
    fn random_operations_per_actuator_limits((limits, ops) in limits_and_ops(per_actuator_limits())) {
        run_ops(limits, ops)?;
    }

    /// Finite channels whose sum is within the stroke and step limits pass
    /// bit-identically to ((flat + control) + probe) + user.
    #[test]
    fn exact_pass_through(
        chans in (1..16usize).prop_flat_map(|n| proptest::collection::vec(
            proptest::collection::vec(-1e-6..1e-6_f64, n), 4)),
        rounds in 1..4usize,
    ) {
        let n = chans[0].len();
        let mut g = guard(DmLimits::uniform(n, -1e-5, 1e-5, 1e-4, 0.5, 3));
        for _ in 0..rounds {
            for (r, v) in ChannelRole::ALL.iter().zip(&chans) {
                g.set_channel(*r, v, 7).map_err(|e| TestCaseError::fail(e.to_string()))?;
            }
            let c = g.command();
            let expect: Vec<f64> = (0..n).map(|k| chans[0][k] + chans[1][k] + chans[2][k] + chans[3][k]).collect();
            prop_assert_eq!(bits(&c.heights_m), bits(&expect));
            prop_assert_eq!((c.clipped_stroke, c.clipped_step, c.non_finite_sum, c.tripped), (0, 0, 0, false));
        }
        prop_assert_eq!(g.channel_seq(), [7; 4]);
    }
}

// ---------------------------------------------------------------- exact sums

/// A case where the order of summation changes the result: only the
/// ((flat + control) + probe) + user order passes.
#[test]
fn sum_order_is_role_order() {
    let (f, c, p, u): (f64, f64, f64, f64) = (1e-6, -1e-6, 1e-22, 3e-23);
    let in_order = f + c + p + u;
    assert_ne!(in_order.to_bits(), (u + p + c + f).to_bits());
    assert_ne!(in_order.to_bits(), (f + u + c + p).to_bits());
    assert_ne!(in_order.to_bits(), (f + p + c + u).to_bits());
    let mut g = guard(DmLimits::uniform(1, -1e-5, 1e-5, 1e-4, 0.5, 3));
    for (r, v) in ChannelRole::ALL.iter().zip([f, c, p, u]) {
        g.set_channel(*r, &[v], 0).unwrap();
    }
    let cmd = g.command();
    assert_eq!(cmd.heights_m[0].to_bits(), in_order.to_bits());
}

#[test]
fn negative_zero_passes_through() {
    let mut g = guard(DmLimits::uniform(1, -1e-5, 1e-5, 1e-4, 0.5, 3));
    for r in ChannelRole::ALL {
        g.set_channel(r, &[-0.0], 0).unwrap();
    }
    assert_eq!(g.command().heights_m[0].to_bits(), (-0.0_f64).to_bits());
}

// ---------------------------------------------------------------- step limit

#[test]
fn step_limit_ramps_over_ceil_step_over_max_step_commands() {
    // Powers of two so every partial ramp is exact.
    let s = 2.0_f64.powi(-24); // ≈ 6e-8 m
    let targets = [10.5 * s, -3.0 * s, 0.25 * s, 0.0, 7.0 * s];
    let n = targets.len();
    let mut g = guard(DmLimits::uniform(n, -1e-3, 1e-3, s, 1.0, 1));
    g.set_channel(ChannelRole::User, &targets, 1).unwrap();
    let steps: Vec<u32> = targets
        .iter()
        .map(|t| (t.abs() / s).ceil() as u32)
        .collect();
    assert_eq!(steps, [11, 3, 1, 0, 7]);
    for t in 1..=12u32 {
        let c = g.command();
        for k in 0..n {
            let expect = if t >= steps[k] {
                targets[k]
            } else {
                targets[k].signum() * f64::from(t) * s
            };
            assert_eq!(c.heights_m[k], expect, "actuator {k} at command {t}");
        }
        let still_ramping = steps.iter().filter(|&&m| t < m).count() as u32;
        assert_eq!(c.clipped_step, still_ramping, "command {t}");
        assert_eq!(c.clipped_stroke, 0);
        assert!(!c.tripped);
    }
    assert_eq!(g.last_written(), &targets[..]);
}

#[test]
fn step_limit_ramps_down_from_a_safe_state() {
    let s = 2.0_f64.powi(-22); // ≈ 2.4e-7 m
    let mut g = guard(DmLimits::uniform(2, -1e-6, 1e-6, s, 1.0, 10));
    g.set_channel(ChannelRole::Flat, &[4.0 * s, -4.0 * s], 0)
        .unwrap();
    // A safe state is reached at once.
    assert_eq!(g.safe_command(SafeState::Flat), vec![4.0 * s, -4.0 * s]);
    g.set_channel(ChannelRole::Flat, &[0.0, 0.0], 1).unwrap();
    let mut n_cmds = 0;
    while g.last_written() != [0.0, 0.0] {
        let c = g.command();
        n_cmds += 1;
        assert_eq!(
            c.heights_m,
            vec![(4 - n_cmds) as f64 * s, -((4 - n_cmds) as f64) * s]
        );
        assert!(n_cmds <= 10, "did not converge");
    }
    assert_eq!(n_cmds, 4);
}

// ---------------------------------------------------------------- overflow

#[test]
fn overflowing_sum_is_replaced_by_last_written() {
    let n = 3;
    let mut g = guard(DmLimits::uniform(n, -1e-6, 1e-6, 1e-5, 1.0, 5));
    // First write something non-zero so "last written" is distinguishable.
    g.set_channel(ChannelRole::Probe, &[0.5e-6, -0.25e-6, 0.0], 0)
        .unwrap();
    let first = g.command();
    assert_eq!(first.heights_m, vec![0.5e-6, -0.25e-6, 0.0]);
    g.set_channel(ChannelRole::Flat, &[1e308; 3], 1).unwrap();
    g.set_channel(ChannelRole::User, &[1e308, 1e308, -1e308], 2)
        .unwrap();
    let c = g.command();
    // Actuators 0 and 1 overflow to +inf; actuator 2 sums to 0 + probe 0.
    assert_eq!(c.non_finite_sum, 2);
    assert!(c.heights_m.iter().all(|x| x.is_finite()));
    assert_eq!(c.heights_m, vec![0.5e-6, -0.25e-6, 0.0]);
    assert_eq!(c.clipped_stroke, 0);

    // Each channel alone is finite and is clipped, not replaced.
    g.set_channel(ChannelRole::User, &[0.0; 3], 3).unwrap();
    let c = g.command();
    assert_eq!(c.non_finite_sum, 0);
    assert_eq!(c.clipped_stroke, 3);
    assert_eq!(c.heights_m, vec![1e-6; 3]);
}

#[test]
fn overflow_to_negative_infinity_is_replaced() {
    let mut g = guard(DmLimits::uniform(1, -1e-6, 1e-6, 1e-6, 1.0, 5));
    g.set_channel(ChannelRole::Control, &[-f64::MAX], 0)
        .unwrap();
    g.set_channel(ChannelRole::Probe, &[-f64::MAX], 0).unwrap();
    let c = g.command();
    assert_eq!((c.non_finite_sum, c.heights_m[0]), (1, 0.0));
}

// ---------------------------------------------------------------- trip

fn trip_limits(n: usize) -> DmLimits {
    DmLimits::uniform(n, -1e-6, 1e-6, 1e-5, 0.5, 3)
}

#[test]
fn trip_after_consecutive_clipped_commands() {
    let n = 4;
    let mut g = guard(trip_limits(n));
    g.set_channel(ChannelRole::Control, &[2e-6; 4], 10).unwrap();
    g.set_channel(ChannelRole::User, &[0.1e-6; 4], 20).unwrap();
    for i in 1..=2 {
        let c = g.command();
        assert!(!c.tripped, "command {i}");
        assert_eq!(c.clipped_stroke, 4);
        assert_eq!(c.heights_m, vec![1e-6; 4]);
        assert!(!g.tripped());
    }
    let c = g.command();
    assert!(c.tripped);
    assert!(g.tripped());
    // The loop is open in the very command that trips: control is gone.
    assert_eq!(c.heights_m, vec![0.1e-6; 4]);
    assert_eq!(c.clipped_stroke, 0);
    assert_eq!(g.channel(ChannelRole::Control), &[0.0; 4]);
    assert_eq!(g.channel_seq(), [u64::MAX, u64::MAX, u64::MAX, 20]);

    // Control commands are refused (and counted), others are accepted.
    assert_eq!(
        g.set_channel(ChannelRole::Control, &[0.0; 4], 11),
        Err(Rejection::Tripped {
            role: ChannelRole::Control
        })
    );
    assert_eq!(g.rejected(), 1);
    // Even a malformed control command is refused as Tripped.
    assert_eq!(
        g.set_channel(ChannelRole::Control, &[f64::NAN], 12),
        Err(Rejection::Tripped {
            role: ChannelRole::Control
        })
    );
    assert_eq!(g.rejected(), 2);
    g.set_channel(ChannelRole::Probe, &[0.2e-6; 4], 30).unwrap();
    let c = g.command();
    assert!(c.tripped);
    assert_eq!(c.heights_m, vec![0.1e-6 + 0.2e-6; 4]);

    // Reset: control stays zero until a new command, which is accepted.
    g.reset_trip();
    assert!(!g.tripped());
    let c = g.command();
    assert!(!c.tripped);
    assert_eq!(c.heights_m, vec![0.1e-6 + 0.2e-6; 4]);
    g.set_channel(ChannelRole::Control, &[0.3e-6; 4], 13)
        .unwrap();
    assert_eq!(g.channel_seq()[1], 13);
    let c = g.command();
    assert_eq!(c.heights_m, vec![0.3e-6 + 0.2e-6 + 0.1e-6; 4]);
    assert_eq!(g.rejected(), 2);
}

#[test]
fn trip_counter_restarts_after_reset() {
    let mut g = guard(trip_limits(2));
    g.set_channel(ChannelRole::Control, &[2e-6; 2], 0).unwrap();
    for _ in 0..3 {
        g.command();
    }
    assert!(g.tripped());
    g.reset_trip();
    g.set_channel(ChannelRole::Control, &[2e-6; 2], 1).unwrap();
    assert!(!g.command().tripped);
    assert!(!g.command().tripped);
    assert!(g.command().tripped);
}

#[test]
fn an_operators_reset_is_refused_while_the_cause_persists_and_changes_nothing() {
    let n = 4;
    let mut g = guard(trip_limits(n));
    assert_eq!(g.try_reset_trip(), Err(ResetRefused::NotTripped));
    g.set_channel(ChannelRole::Control, &[2e-6; 4], 1).unwrap();
    for _ in 0..3 {
        g.command();
    }
    assert!(g.tripped());
    // The user channel alone clips 3 of 4 actuators (> 0.5 · 4): refused.
    g.set_channel(ChannelRole::User, &[5e-6, -5e-6, 5e-6, 0.0], 2)
        .unwrap();
    assert_eq!(
        g.try_reset_trip(),
        Err(ResetRefused::CausePersists { clipped: 3, n: 4 })
    );
    assert!(g.tripped(), "a refused reset changes nothing");
    // Two of four is not more than half: accepted, the counter from 0.
    g.set_channel(ChannelRole::User, &[5e-6, -5e-6, 0.0, 0.0], 3)
        .unwrap();
    assert_eq!(g.try_reset_trip(), Ok(()));
    assert!(!g.tripped());
    assert_eq!(g.try_reset_trip(), Err(ResetRefused::NotTripped));
    let msg = ResetRefused::CausePersists { clipped: 3, n: 4 }.to_string();
    assert!(
        msg.contains("cause persists") && msg.contains("3 of 4"),
        "{msg}"
    );
}

#[test]
fn the_shared_command_rule_is_the_guards() {
    // What `check_command` refuses, the guard refuses with the same error,
    // and what it accepts the guard takes (not tripped).
    let cases: [&[f64]; 4] = [
        &[0.0; 4],
        &[1.0, 2.0, 3.0, 4.0],
        &[0.0; 3],
        &[0.0, f64::NAN, 0.0, 0.0],
    ];
    for u in cases {
        for role in ChannelRole::ALL {
            let mut g = guard(trip_limits(4));
            // (Debug: a NaN in the error is not equal to itself.)
            assert_eq!(
                format!("{:?}", check_command(role, u, 4)),
                format!("{:?}", g.set_channel(role, u, 0)),
                "{role:?} {u:?}"
            );
        }
    }
    assert!(matches!(
        check_command(ChannelRole::Control, &[f64::INFINITY; 4], 4),
        Err(Rejection::NonFinite { index: 0, .. })
    ));
}

#[test]
fn trip_needs_more_than_the_fraction() {
    // n = 4, fraction 0.5: 2 clipped is not "too many", 3 is.
    let mut g = guard(trip_limits(4));
    g.set_channel(ChannelRole::Control, &[2e-6, -2e-6, 0.0, 0.0], 0)
        .unwrap();
    for _ in 0..10 {
        let c = g.command();
        assert_eq!(c.clipped_stroke, 2);
        assert!(!c.tripped);
    }
    g.set_channel(ChannelRole::Control, &[2e-6, -2e-6, 2e-6, 0.0], 1)
        .unwrap();
    assert!(!g.command().tripped);
    assert!(!g.command().tripped);
    assert!(g.command().tripped);
}

#[test]
fn trip_needs_consecutive_commands() {
    let mut g = guard(trip_limits(2));
    let bad = [2e-6; 2];
    let good = [0.5e-6; 2];
    for _ in 0..5 {
        g.set_channel(ChannelRole::Control, &bad, 0).unwrap();
        assert!(!g.command().tripped);
        assert!(!g.command().tripped);
        g.set_channel(ChannelRole::Control, &good, 0).unwrap();
        assert!(!g.command().tripped);
    }
    g.set_channel(ChannelRole::Control, &bad, 0).unwrap();
    assert!(!g.command().tripped);
    assert!(!g.command().tripped);
    assert!(g.command().tripped);
}

#[test]
fn trip_fraction_one_trips_only_when_impossible_to_exceed() {
    // clipped > 1.0 · n never holds: a fraction of 1 never trips.
    let mut g = guard(DmLimits::uniform(3, -1e-6, 1e-6, 1e-5, 1.0, 1));
    g.set_channel(ChannelRole::Control, &[5e-6; 3], 0).unwrap();
    for _ in 0..5 {
        assert!(!g.command().tripped);
    }
    // With trip_updates = 1 and a lower fraction, one command trips.
    let mut g = guard(DmLimits::uniform(3, -1e-6, 1e-6, 1e-5, 0.9, 1));
    g.set_channel(ChannelRole::Control, &[5e-6; 3], 0).unwrap();
    assert!(g.command().tripped);
}

// ---------------------------------------------------------------- safe states

#[test]
fn safe_states() {
    let s = 1e-8;
    let mut g = guard(DmLimits::uniform(3, -1e-6, 1e-6, s, 0.5, 3));
    assert_eq!(g.last_written(), &[0.0; 3]);
    g.set_channel(ChannelRole::Flat, &[2e-6, -0.5e-6, -3e-6], 0)
        .unwrap();
    g.set_channel(ChannelRole::Control, &[0.3e-6; 3], 0)
        .unwrap();
    let c = g.command();
    assert_eq!(c.heights_m, vec![s, -s, -s]);

    // Hold: the last written.
    assert_eq!(g.safe_command(SafeState::Hold), vec![s, -s, -s]);
    assert_eq!(g.last_written(), &[s, -s, -s]);
    // Flat: the flat channel clipped into the limits, at once (no step limit).
    assert_eq!(g.safe_command(SafeState::Flat), vec![1e-6, -0.5e-6, -1e-6]);
    assert_eq!(g.last_written(), &[1e-6, -0.5e-6, -1e-6]);
    // The next command is step-limited from the safe state.
    let c = g.command();
    assert_eq!(c.heights_m, vec![1e-6, -0.5e-6 + s, -1e-6]);
    assert_eq!((c.clipped_step, c.clipped_stroke), (1, 2));
    // Zero: zeros, at once.
    assert_eq!(g.safe_command(SafeState::Zero), vec![0.0; 3]);
    assert_eq!(g.last_written(), &[0.0; 3]);
    assert_eq!(g.safe_command(SafeState::Hold), vec![0.0; 3]);
    // Channels are untouched.
    assert_eq!(g.channel(ChannelRole::Control), &[0.3e-6; 3]);
}

#[test]
fn zero_clamps_when_zero_is_outside_the_limits() {
    let limits = DmLimits {
        n_actuators: 3,
        min_m: vec![1e-7, -1e-6, -2e-6],
        max_m: vec![1e-6, -1e-7, 2e-6],
        max_step_m: 1e-9,
        trip_fraction: 0.5,
        trip_updates: 3,
    };
    let mut g = guard(limits);
    // At start, last written = zeros clamped.
    assert_eq!(g.last_written(), &[1e-7, -1e-7, 0.0]);
    g.set_channel(ChannelRole::User, &[5e-7, -5e-7, 1e-6], 0)
        .unwrap();
    g.command();
    assert_ne!(g.last_written(), &[1e-7, -1e-7, 0.0]);
    assert_eq!(g.safe_command(SafeState::Zero), vec![1e-7, -1e-7, 0.0]);
    // Flat (all zero) is clamped the same way.
    assert_eq!(g.safe_command(SafeState::Flat), vec![1e-7, -1e-7, 0.0]);
}

#[test]
fn safe_state_serde_names_are_lowercase() {
    use serde::Deserialize;
    use serde::de::IntoDeserializer;
    use serde::de::value::{Error, StrDeserializer};
    let parse =
        |s: &str| SafeState::deserialize::<StrDeserializer<'_, Error>>(s.into_deserializer());
    assert_eq!(parse("hold").ok(), Some(SafeState::Hold));
    assert_eq!(parse("flat").ok(), Some(SafeState::Flat));
    assert_eq!(parse("zero").ok(), Some(SafeState::Zero));
    assert!(parse("Hold").is_err());
    assert!(parse("open").is_err());
}

// ---------------------------------------------------------------- rejections

#[test]
fn rejections_name_the_problem_and_change_nothing() {
    let mut g = guard(DmLimits::uniform(3, -1e-6, 1e-6, 1e-7, 0.5, 3));
    g.set_channel(ChannelRole::Probe, &[1e-7, 2e-7, 3e-7], 5)
        .unwrap();
    assert_eq!(
        g.set_channel(ChannelRole::Probe, &[1e-7, 2e-7], 6),
        Err(Rejection::WrongLength {
            role: ChannelRole::Probe,
            got: 2,
            expected: 3
        })
    );
    assert_eq!(
        g.set_channel(ChannelRole::Probe, &[1e-7, f64::INFINITY, f64::NAN], 7),
        Err(Rejection::NonFinite {
            role: ChannelRole::Probe,
            index: 1,
            value: f64::INFINITY
        })
    );
    match g.set_channel(ChannelRole::User, &[0.0, 0.0, f64::NAN], 8) {
        Err(Rejection::NonFinite {
            role: ChannelRole::User,
            index: 2,
            value,
        }) => assert!(value.is_nan()),
        other => panic!("unexpected {other:?}"),
    }
    assert_eq!(
        g.set_channel(ChannelRole::Flat, &[], 9),
        Err(Rejection::WrongLength {
            role: ChannelRole::Flat,
            got: 0,
            expected: 3
        })
    );
    assert_eq!(g.rejected(), 4);
    assert_eq!(g.channel(ChannelRole::Probe), &[1e-7, 2e-7, 3e-7]);
    assert_eq!(g.channel(ChannelRole::User), &[0.0; 3]);
    assert_eq!(g.channel_seq(), [u64::MAX, u64::MAX, 5, u64::MAX]);
    // Subnormals are finite and accepted.
    g.set_channel(
        ChannelRole::User,
        &[f64::from_bits(1), -f64::MIN_POSITIVE / 2.0, 0.0],
        10,
    )
    .unwrap();
    assert_eq!(g.rejected(), 4);
    // Error messages name the channel.
    let msg = Rejection::Tripped {
        role: ChannelRole::Control,
    }
    .to_string();
    assert!(msg.contains("control"), "{msg}");
}

#[test]
fn new_guard_starts_at_zero() {
    let g = guard(DmLimits::uniform(5, -1e-6, 1e-6, 1e-7, 0.5, 3));
    for r in ChannelRole::ALL {
        assert_eq!(g.channel(r), &[0.0; 5]);
    }
    assert_eq!(g.channel_seq(), [u64::MAX; 4]);
    assert_eq!(g.last_written(), &[0.0; 5]);
    assert_eq!(g.rejected(), 0);
    assert!(!g.tripped());
}

// ---------------------------------------------------------------- limits

#[test]
fn limits_errors() {
    let ok = DmLimits::uniform(4, -1e-6, 1e-6, 1e-7, 0.5, 3);
    assert_eq!(ok.validate(), Ok(()));
    // 0 outside [min, max] is allowed.
    assert_eq!(
        DmLimits::uniform(4, 1e-7, 1e-6, 1e-7, 0.5, 3).validate(),
        Ok(())
    );
    // trip_fraction = 1 is allowed.
    assert_eq!(
        DmLimits::uniform(4, -1e-6, 1e-6, 1e-7, 1.0, 1).validate(),
        Ok(())
    );

    let with = |f: &dyn Fn(&mut DmLimits)| {
        let mut l = ok.clone();
        f(&mut l);
        l
    };
    let cases: Vec<(DmLimits, LimitsError)> = vec![
        (
            DmLimits::uniform(0, -1e-6, 1e-6, 1e-7, 0.5, 3),
            LimitsError::NoActuators,
        ),
        (
            with(&|l| {
                l.min_m.pop();
            }),
            LimitsError::WrongLength {
                field: "min_m",
                got: 3,
                expected: 4,
            },
        ),
        (
            with(&|l| l.max_m.push(1e-6)),
            LimitsError::WrongLength {
                field: "max_m",
                got: 5,
                expected: 4,
            },
        ),
        (
            with(&|l| l.min_m[2] = f64::NEG_INFINITY),
            LimitsError::NonFinite {
                field: "min_m",
                index: 2,
                value: f64::NEG_INFINITY,
            },
        ),
        (
            with(&|l| l.max_m[1] = f64::INFINITY),
            LimitsError::NonFinite {
                field: "max_m",
                index: 1,
                value: f64::INFINITY,
            },
        ),
        (
            with(&|l| l.min_m[3] = 1e-6),
            LimitsError::EmptyStroke {
                index: 3,
                min_m: 1e-6,
                max_m: 1e-6,
            },
        ),
        (
            with(&|l| l.max_m[0] = -2e-6),
            LimitsError::EmptyStroke {
                index: 0,
                min_m: -1e-6,
                max_m: -2e-6,
            },
        ),
        (
            with(&|l| l.max_step_m = 0.0),
            LimitsError::BadMaxStep { max_step_m: 0.0 },
        ),
        (
            with(&|l| l.max_step_m = -1e-7),
            LimitsError::BadMaxStep { max_step_m: -1e-7 },
        ),
        (
            with(&|l| l.max_step_m = f64::INFINITY),
            LimitsError::BadMaxStep {
                max_step_m: f64::INFINITY,
            },
        ),
        (
            with(&|l| l.trip_fraction = 0.0),
            LimitsError::BadTripFraction { trip_fraction: 0.0 },
        ),
        (
            with(&|l| l.trip_fraction = -0.5),
            LimitsError::BadTripFraction {
                trip_fraction: -0.5,
            },
        ),
        (
            with(&|l| l.trip_fraction = 1.5),
            LimitsError::BadTripFraction { trip_fraction: 1.5 },
        ),
        (
            with(&|l| l.trip_fraction = f64::INFINITY),
            LimitsError::BadTripFraction {
                trip_fraction: f64::INFINITY,
            },
        ),
        (with(&|l| l.trip_updates = 0), LimitsError::ZeroTripUpdates),
    ];
    for (limits, err) in cases {
        assert_eq!(limits.validate(), Err(err.clone()), "{limits:?}");
        assert_eq!(DmGuard::new(limits).err(), Some(err));
    }

    // NaN limits (PartialEq on NaN fails, so match).
    match with(&|l| l.min_m[0] = f64::NAN).validate() {
        Err(LimitsError::NonFinite {
            field: "min_m",
            index: 0,
            value,
        }) => assert!(value.is_nan()),
        other => panic!("unexpected {other:?}"),
    }
    match with(&|l| l.max_step_m = f64::NAN).validate() {
        Err(LimitsError::BadMaxStep { max_step_m }) => assert!(max_step_m.is_nan()),
        other => panic!("unexpected {other:?}"),
    }
    match with(&|l| l.trip_fraction = f64::NAN).validate() {
        Err(LimitsError::BadTripFraction { trip_fraction }) => assert!(trip_fraction.is_nan()),
        other => panic!("unexpected {other:?}"),
    }
    // Messages name the field.
    let msg = LimitsError::BadMaxStep { max_step_m: 0.0 }.to_string();
    assert!(msg.contains("max_step_m"), "{msg}");
}

#[test]
fn extreme_but_valid_limits_stay_finite() {
    // Stroke near ±f64::MAX: differences overflow, the guard must not.
    let mut g = guard(DmLimits::uniform(2, -f64::MAX, f64::MAX, f64::MAX, 0.5, 3));
    g.set_channel(ChannelRole::Flat, &[f64::MAX, -f64::MAX], 0)
        .unwrap();
    let c = g.command();
    assert_eq!(c.heights_m, vec![f64::MAX, -f64::MAX]);
    g.set_channel(ChannelRole::Flat, &[-f64::MAX, f64::MAX], 1)
        .unwrap();
    let c = g.command();
    assert!(
        c.heights_m.iter().all(|x| x.is_finite()),
        "{:?}",
        c.heights_m
    );
    assert_eq!(c.clipped_step, 2);
}
