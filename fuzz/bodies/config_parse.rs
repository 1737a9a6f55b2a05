//! The body of the `config_parse` fuzz target, shared with the bounded run
//! in `tests/fuzz_targets.rs`: arbitrary UTF-8 as a configuration file,
//! `Config::from_toml` (what `Config::load` runs on the file's text) must
//! never panic, and every error must name the origin and a key.

/// Parses `text` as a configuration; panics on a broken rule.
pub fn check(text: &str) {
    match efc_config::Config::from_toml(text, "fuzz.toml") {
        Ok(cfg) => {
            // Accepted means valid: the same rules pass again.
            assert!(cfg.validate().is_ok());
            let _ = cfg.bus_sizing();
        }
        Err(e) => {
            let msg = e.to_string();
            assert!(msg.starts_with("fuzz.toml: "), "{msg}");
            assert!(!e.key().is_empty(), "{msg}");
        }
    }
}
