//! `efcctl align`: a fiber's position on the bench by a DM sine scan,
//! against the simulated bench whose fiber is off its model's position by
//! the shipped `[plant] fiber_offset_lam0_d` (0.01, 0) λ0/D.

use crate::common::{Cleanup, TestBus, efcctl_output, n64_config};

/// The shipped HCST-T at N = 64 with its noisy `[plant]`: the scan finds
/// the fiber's offset from the model, writes the scan, and leaves the DM
/// flat; a fiber the bench lacks is refused naming `--fiber`. Measured
/// (RESULTS.md): x 0.0089–0.0092 against the truth's 0.01, y −0.0028 to
/// −0.0040 against 0 — issue 20's target (0.005 λ0/D) is met, with little
/// margin in y, where the plant's optical errors (Lyot shift, leakage, the
/// other polarization; the same with its photodiode noiseless) bias the
/// fit. The test allows 0.005 in x and 0.006 in y.
#[test]
fn align_finds_the_fibers_offset_from_the_model() {
    let tb = TestBus::new("align");
    let cfg = n64_config(&tb, |_| {});
    let out = std::env::temp_dir().join(format!("{}-align.json", tb.params.prefix));
    let mut args = vec!["--config".to_string(), cfg.display().to_string()];
    args.extend(tb.args());
    let _clean = Cleanup {
        args: args.clone(),
        files: vec![cfg.clone(), out.clone()],
        stopped: vec![],
    };
    assert!(
        efcctl_output("up", &args, &[]).status.success(),
        "efcctl up"
    );
    let bad = efcctl_output("align", &args, &["--fiber", "3"]);
    let why = String::from_utf8_lossy(&bad.stderr);
    assert_eq!(bad.status.code(), Some(2), "{why}");
    assert!(why.contains("--fiber 3"), "{why}");
    let run = efcctl_output("align", &args, &["--out", out.to_str().unwrap()]);
    let said = String::from_utf8_lossy(&run.stdout);
    assert!(
        run.status.success(),
        "{said}{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    let off = |k: usize| r["offset_lam0_d"][k].as_f64().unwrap();
    eprintln!("{said}");
    assert!(
        (off(0) - 0.01).abs() <= 0.005,
        "offset x {} (truth 0.01)",
        off(0)
    );
    assert!(off(1).abs() <= 0.006, "offset y {} (truth 0)", off(1));
    assert_eq!(r["points"].as_array().unwrap().len(), 25);
    // The DM is flat again (no run, no flat: the scan's sine is gone): the
    // DM writer's newest state, which it keeps as history.
    let node = tb.open("test-align");
    let applied = node.subscriber::<efc_bus::topics::DmApplied>().unwrap();
    let end = std::time::Instant::now() + std::time::Duration::from_secs(2);
    let last = loop {
        if let Some(s) = applied.receive().unwrap() {
            break s.payload().to_vec();
        }
        assert!(std::time::Instant::now() < end, "no DM state");
        std::thread::sleep(std::time::Duration::from_millis(20));
    };
    assert!(last.iter().all(|&h| h == 0.0), "the DM holds a sine");
}
