//! The fuzz targets' rules (`fuzz/bodies/`, the same code cargo-fuzz runs)
//! in the ordinary test run, bounded: each target's seeds, then a fixed
//! number of deterministic mutations of them (byte flips, truncations,
//! boundary values, dictionary tokens). cargo-fuzz needs a sanitizer
//! build that CI does not do (RELIABILITY.md, "Fuzzing"); this keeps the
//! rules and the seeds checked on every run. A failing input is written to
//! the temp directory and named in the failure.

use std::path::{Path, PathBuf};

#[path = "../fuzz/bodies/recording_reader.rs"]
mod recording_reader;

#[path = "../fuzz/bodies/config_parse.rs"]
mod config_parse;

/// Mutations per seed.
const MUTATIONS: usize = 1500;

/// SplitMix64: the mutations' random numbers (deterministic).
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

fn repo(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(rel)
}

/// Runs `check` on `input`; a panic saves the input and fails naming it.
fn run_case<T: ?Sized + std::panic::RefUnwindSafe>(
    target: &str,
    i: usize,
    input: &T,
    bytes: &[u8],
    check: fn(&T),
) {
    if std::panic::catch_unwind(|| check(input)).is_err() {
        let p = std::env::temp_dir().join(format!("efc-fuzz-{target}-{i}.bin"));
        let _ = std::fs::write(&p, bytes);
        panic!(
            "{target}: input {i} breaks a rule (saved as {})",
            p.display()
        );
    }
}

#[test]
fn recording_reader_rules_hold_on_the_seeds_and_their_mutations() {
    let dir = repo("fuzz/seeds/recording_reader");
    let mut seeds: Vec<Vec<u8>> = std::fs::read_dir(&dir)
        .unwrap()
        .flatten()
        .map(|e| std::fs::read(e.path()).unwrap())
        .collect();
    seeds.sort();
    assert!(seeds.len() >= 2, "seeds in {}", dir.display());
    let mut rng = Rng(1);
    let mut n = 0;
    for seed in &seeds {
        run_case(
            "recording_reader",
            n,
            seed.as_slice(),
            seed,
            recording_reader::check,
        );
        n += 1;
        for _ in 0..MUTATIONS {
            let mut d = seed.clone();
            for _ in 0..1 + rng.below(3) {
                match rng.below(5) {
                    0 if !d.is_empty() => {
                        let k = rng.below(d.len());
                        d[k] ^= 1 << rng.below(8);
                    }
                    1 => d.truncate(rng.below(d.len() + 1)),
                    2 if d.len() >= 4 => {
                        let k = rng.below(d.len() - 3);
                        let v: u32 = [0, 1, u32::MAX, 0x7fff_ffff, d.len() as u32][rng.below(5)];
                        d[k..k + 4].copy_from_slice(&v.to_le_bytes());
                    }
                    3 => {
                        let k = rng.below(d.len() + 1);
                        let extra: Vec<u8> = (0..rng.below(16)).map(|_| rng.next() as u8).collect();
                        d.splice(k..k, extra);
                    }
                    _ if d.len() > 1 => {
                        // A copy of one part over another (records repeated).
                        let (a, b) = (rng.below(d.len()), rng.below(d.len()));
                        let len = rng.below(d.len() - a.max(b)).min(256);
                        let part = d[a..a + len].to_vec();
                        d[b..b + len].copy_from_slice(&part);
                    }
                    _ => {}
                }
            }
            run_case(
                "recording_reader",
                n,
                d.as_slice(),
                &d,
                recording_reader::check,
            );
            n += 1;
        }
    }
    println!("recording_reader: {n} inputs");
}

/// The dictionary's tokens (`"..."` lines, with `\xNN` and `\"` escapes).
fn dictionary() -> Vec<String> {
    let text = std::fs::read_to_string(repo("fuzz/config_parse.dict")).unwrap();
    text.lines()
        .filter_map(|l| {
            l.trim()
                .strip_prefix('"')?
                .strip_suffix('"')
                .map(str::to_string)
        })
        .map(|t| {
            let mut out = String::new();
            let mut chars = t.chars().peekable();
            while let Some(c) = chars.next() {
                if c != '\\' {
                    out.push(c);
                    continue;
                }
                match chars.next() {
                    Some('x') => {
                        let hex: String = chars.by_ref().take(2).collect();
                        out.push(u8::from_str_radix(&hex, 16).map_or('?', char::from));
                    }
                    Some(o) => out.push(o),
                    None => {}
                }
            }
            out
        })
        .collect()
}

#[test]
fn config_parse_rules_hold_on_the_seeds_and_their_mutations() {
    let dict = dictionary();
    assert!(dict.len() > 50, "{} dictionary tokens", dict.len());
    let mut seeds: Vec<String> = std::fs::read_dir(repo("config"))
        .unwrap()
        .flatten()
        .filter(|e| e.path().extension().is_some_and(|x| x == "toml"))
        .map(|e| std::fs::read_to_string(e.path()).unwrap())
        .collect();
    seeds.sort();
    assert!(!seeds.is_empty());
    let mut rng = Rng(2);
    let mut n = 0;
    for seed in &seeds {
        run_case(
            "config_parse",
            n,
            seed.as_str(),
            seed.as_bytes(),
            config_parse::check,
        );
        n += 1;
        for _ in 0..MUTATIONS {
            let mut lines: Vec<String> = seed.lines().map(str::to_string).collect();
            for _ in 0..1 + rng.below(3) {
                let k = rng.below(lines.len());
                match rng.below(4) {
                    0 => {
                        lines.remove(k);
                    }
                    1 => {
                        // A value replaced by a token.
                        if let Some((key, _)) = lines[k].split_once(" = ") {
                            lines[k] = format!("{key} = {}", dict[rng.below(dict.len())]);
                        }
                    }
                    2 => {
                        // A token inserted at a character boundary.
                        let l = &mut lines[k];
                        let b: Vec<usize> =
                            l.char_indices().map(|(i, _)| i).chain([l.len()]).collect();
                        l.insert_str(b[rng.below(b.len())], &dict[rng.below(dict.len())]);
                    }
                    _ => {
                        let l = lines[k].clone();
                        lines.insert(rng.below(lines.len() + 1), l);
                    }
                }
                if lines.is_empty() {
                    break;
                }
            }
            let text = lines.join("\n");
            run_case(
                "config_parse",
                n,
                text.as_str(),
                text.as_bytes(),
                config_parse::check,
            );
            n += 1;
        }
    }
    println!("config_parse: {n} inputs");
}
