//! The machine-readable outputs: `efcctl status --json` (one object: the
//! launcher, its fixed configuration, each daemon heard, the loop) and
//! `efcctl run --json` (one object per iteration on stdout, the narrative
//! on stderr), read back as JSON and against the run's `iterations.csv`.

use crate::common::*;

use crate::common::efcctl_output as efcctl;

#[test]
fn status_and_run_print_json_that_matches_the_run() {
    let tb = TestBus::new("json");
    let cfg = n64_config(&tb, |_| {});
    let out = std::env::temp_dir().join(format!("{}-run", tb.params.prefix));
    let mut args = vec!["--config".to_string(), cfg.display().to_string()];
    args.extend(tb.args());
    let _clean = Cleanup {
        args: args.clone(),
        files: vec![out.clone(), cfg.clone()],
        stopped: vec![],
    };
    let up = efcctl("up", &args, &[]);
    assert!(
        up.status.success(),
        "{}",
        String::from_utf8_lossy(&up.stderr)
    );

    let st = efcctl("status", &args, &["--json", "--listen-ms", "700"]);
    assert!(
        st.status.success(),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );
    let j: serde_json::Value = serde_json::from_slice(&st.stdout)
        .unwrap_or_else(|e| panic!("not JSON ({e}): {}", String::from_utf8_lossy(&st.stdout)));
    assert_eq!(j["instance"], tb.params.instance.as_str());
    assert_eq!(j["launcher"]["state"], "running", "{j}");
    assert!(j["launcher"]["pid"].as_u64().is_some_and(|p| p > 0), "{j}");
    let sha = j["config"]["sha256"]
        .as_str()
        .expect("the fixed config's digest");
    assert!(
        sha.len() == 64 && sha.bytes().all(|b| b.is_ascii_hexdigit()),
        "{sha}"
    );
    let daemons = j["bus"]["daemons"].as_array().expect("the daemons heard");
    for name in [
        "efc-plant",
        "efc-dm",
        "efc-camera",
        "efc-photodiode",
        "efc-estimator",
        "efc-controller",
        "efc-supervisor",
    ] {
        let d = daemons
            .iter()
            .find(|d| d["name"] == name)
            .unwrap_or_else(|| panic!("{name} not in {j}"));
        assert_eq!(d["state"], "alive", "{d}");
        assert_eq!(d["config_sha256"], sha, "{name} runs the fixed config");
    }

    let run = efcctl(
        "run",
        &args,
        &[
            "--iterations",
            "3",
            "--json",
            "--out",
            out.to_str().unwrap(),
        ],
    );
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(
        run.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let rows: Vec<serde_json::Value> = stdout
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("not JSON ({e}): {l}")))
        .collect();
    let csv = std::fs::read_to_string(out.join("iterations.csv")).unwrap();
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let csv_rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    assert_eq!(rows.len(), 4, "iterations 0..=3 on stdout: {stdout}");
    assert_eq!(rows.len(), csv_rows.len());
    for (row, fields) in rows.iter().zip(&csv_rows) {
        for (name, text) in header.iter().zip(fields) {
            let want: f64 = text.parse().unwrap();
            let got = row[*name].as_f64();
            match got {
                Some(g) => assert_eq!(g.to_bits(), want.to_bits(), "{name}: {row} vs {text}"),
                None => assert!(want.is_nan() && row[*name].is_null(), "{name}: {row}"),
            }
        }
    }

    // After the run the loop's status is in the JSON too.
    let st = efcctl("status", &args, &["--json"]);
    let j: serde_json::Value = serde_json::from_slice(&st.stdout).unwrap();
    assert_eq!(j["bus"]["loop"]["iteration"], 3, "{j}");
}
