//! `efcctl calibrate` writes the model Jacobian; the controller uses it
//! when the config names it, and refuses a file made for another DM or
//! other optics with a message that says why (exit code 2).

use std::process::Command;

fn config(name: &str, edit: impl Fn(&mut toml::Table)) -> std::path::PathBuf {
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/config/hcst-t.toml"))
        .unwrap();
    let mut t: toml::Table = toml::from_str(&text).unwrap();
    t["optics"]["pupil_samples"] = toml::Value::Integer(64);
    edit(&mut t);
    let dir = std::env::temp_dir().join(format!("efc-cal-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join(name);
    std::fs::write(&p, toml::to_string(&t).unwrap()).unwrap();
    p
}

fn calibrate(cfg: &std::path::Path, out: &std::path::Path) {
    let st = Command::new(env!("CARGO_BIN_EXE_efcctl"))
        .args([
            "calibrate",
            "--config",
            cfg.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ])
        .status()
        .unwrap();
    assert!(st.success());
}

/// The controller's exit code and stderr with `file` as its Jacobian (it is
/// killed after 3 s if it accepted the file and kept running).
fn controller_with(file: &std::path::Path) -> (Option<i32>, String) {
    let cfg = config("with-file.toml", |t| {
        t["control"].as_table_mut().unwrap().insert(
            "jacobian_file".into(),
            toml::Value::String(file.to_str().unwrap().into()),
        );
        t["bus"]["instance"] = toml::Value::String(format!("cal{}", std::process::id()));
        t["bus"]["prefix"] = toml::Value::String(format!("efccal{}_", std::process::id()));
    });
    let mut child = Command::new(env!("CARGO_BIN_EXE_efc-controller"))
        .args(["--config", cfg.to_str().unwrap()])
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let t0 = std::time::Instant::now();
    let code = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s.code();
        }
        if t0.elapsed() > std::time::Duration::from_secs(3) {
            let _ = Command::new("kill")
                .args(["-TERM", &child.id().to_string()])
                .status();
            let _ = child.wait();
            break None;
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    };
    let mut err = String::new();
    use std::io::Read;
    if let Some(mut e) = child.stderr.take() {
        let _ = e.read_to_string(&mut err);
    }
    efc_bus::BusParams {
        instance: format!("cal{}", std::process::id()),
        prefix: format!("efccal{}_", std::process::id()),
        root: None,
    }
    .remove_files();
    (code, err)
}

#[test]
fn a_jacobian_for_another_dm_or_bench_is_refused_with_the_reason() {
    let dir = std::env::temp_dir().join(format!("efc-cal-{}", std::process::id()));
    let good = config("good.toml", |_| {});
    let j_good = dir.join("good.json");
    calibrate(&good, &j_good);
    let (code, err) = controller_with(&j_good);
    assert_eq!(
        code, None,
        "the right file is accepted and the controller runs: {err}"
    );

    let big = config("big-dm.toml", |t| {
        t["optics"]["dm"]["n_act"] = toml::Value::Integer(16);
    });
    let j_big = dir.join("big-dm.json");
    calibrate(&big, &j_big);
    let (code, err) = controller_with(&j_big);
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains("jacobian_file") && err.contains("made for a 16×16 DM, this bench has 12×12"),
        "{err}"
    );

    let moved = config("moved-fiber.toml", |t| {
        t["optics"]["fibers"][0]["position_lam0_d"] =
            toml::Value::Array(vec![5.0.into(), 0.0.into()]);
    });
    let j_moved = dir.join("moved.json");
    calibrate(&moved, &j_moved);
    let (code, err) = controller_with(&j_moved);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("made for other optics"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}
