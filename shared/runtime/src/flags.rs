//! Value parsers of numeric command-line flags, for clap's
//! `#[arg(value_parser = …)]`: every number is checked when the command
//! line is parsed, before anything starts, so a bad value is a usage error
//! (clap's exit 2) that names the flag and says why — never a panic later
//! (`Duration::from_secs_f64(NaN)`, an `Instant` overflow).
//!
//! clap reports a parser's error as
//! `error: invalid value 'nan' for '--stall-s <STALL_S>': must be a finite number in …`.

use std::ops::RangeInclusive;

/// A parser of a finite `f64` in `range` (inclusive), `unit` naming what
/// the number is (`"s"`, `"nm"`), for `#[arg(value_parser = …)]`.
pub fn f64_in(
    range: RangeInclusive<f64>,
    unit: &'static str,
) -> impl Fn(&str) -> Result<f64, String> + Clone + Send + Sync + 'static {
    move |text: &str| parse_f64_in(text, &range, unit)
}

/// A parser of any finite `f64` [`unit`] (its range is checked where its
/// meaning is known, e.g. against the bench).
pub fn finite(
    unit: &'static str,
) -> impl Fn(&str) -> Result<f64, String> + Clone + Send + Sync + 'static {
    move |text: &str| {
        let v: f64 = text
            .trim()
            .parse()
            .map_err(|_| format!("not a number (a finite number [{unit}])"))?;
        if v.is_finite() {
            Ok(v)
        } else {
            Err(format!(
                "must be a finite number [{unit}], got {}",
                text.trim()
            ))
        }
    }
}

/// A parser of an integer milliseconds value in `range` (inclusive) [ms].
pub fn ms_in(
    range: RangeInclusive<u64>,
) -> impl Fn(&str) -> Result<u64, String> + Clone + Send + Sync + 'static {
    move |text: &str| parse_u64_in(text, &range, "ms")
}

/// A parser of an integer count in `range` (inclusive).
pub fn count_in(
    range: RangeInclusive<u64>,
) -> impl Fn(&str) -> Result<u64, String> + Clone + Send + Sync + 'static {
    move |text: &str| parse_u64_in(text, &range, "")
}

/// `text` as a finite `f64` within `range` [`unit`].
fn parse_f64_in(text: &str, range: &RangeInclusive<f64>, unit: &str) -> Result<f64, String> {
    let unit = if unit.is_empty() {
        String::new()
    } else {
        format!(" {unit}")
    };
    let v: f64 = text
        .trim()
        .parse()
        .map_err(|_| format!("not a number (a finite number in {}{unit})", show(range)))?;
    let text = text.trim();
    if !v.is_finite() {
        return Err(format!(
            "must be a finite number in {}{unit}, got {text}",
            show(range)
        ));
    }
    if !range.contains(&v) {
        return Err(format!("must be in {}{unit}, got {text}", show(range)));
    }
    Ok(v)
}

/// `text` as an integer within `range` [`unit`].
fn parse_u64_in(text: &str, range: &RangeInclusive<u64>, unit: &str) -> Result<u64, String> {
    let unit = if unit.is_empty() {
        String::new()
    } else {
        format!(" {unit}")
    };
    let span = format!("{}..={}{unit}", range.start(), range.end());
    let v: u64 = text
        .trim()
        .parse()
        .map_err(|_| format!("not a whole number in {span}"))?;
    if !range.contains(&v) {
        return Err(format!("must be in {span}, got {v}"));
    }
    Ok(v)
}

/// `[a, b]` of a range, with plain numbers.
fn show(range: &RangeInclusive<f64>) -> String {
    format!("[{}, {}]", range.start(), range.end())
}

/// Longest wait any flag may ask for: a day [s].
pub const MAX_WAIT_S: f64 = 86_400.0;
/// Longest wait any flag may ask for: a day [ms].
pub const MAX_WAIT_MS: u64 = 86_400_000;
/// Longest `efcctl record --duration-s`: a year [s].
pub const MAX_RECORD_S: f64 = 3.2e7;
/// Most control iterations a run may ask for.
pub const MAX_ITERATIONS: u64 = 1_000_000;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn f64_flags_take_finite_values_in_range_only() {
        let p = f64_in(0.001..=MAX_WAIT_S, "s");
        assert_eq!(p("120"), Ok(120.0));
        assert_eq!(p(" 0.5 "), Ok(0.5));
        for bad in [
            "nan", "NaN", "inf", "-inf", "-1", "0", "1e300", "", "abc", "1s",
        ] {
            let e = p(bad).expect_err(bad);
            assert!(e.contains("[0.001, 86400] s"), "{bad}: {e}");
        }
        assert!(p("nan").unwrap_err().contains("got nan"));
        assert!(p("1e300").unwrap_err().contains("got 1e300"));
    }

    #[test]
    fn integer_flags_take_values_in_range_only() {
        let p = ms_in(1..=MAX_WAIT_MS);
        assert_eq!(p("500"), Ok(500));
        for bad in ["0", "-1", "18446744073709551615", "1e3", "nan", ""] {
            let e = p(bad).expect_err(bad);
            assert!(e.contains("1..=86400000 ms"), "{bad}: {e}");
        }
        let f = finite("nm");
        assert_eq!(f("-3.5"), Ok(-3.5));
        for bad in ["nan", "inf", "-inf", "1e309", "x"] {
            assert!(
                f(bad).expect_err(bad).contains("finite number [nm]"),
                "{bad}"
            );
        }
        let c = count_in(0..=10);
        assert_eq!(c("0"), Ok(0));
        assert!(c("11").unwrap_err().contains("0..=10, got 11"));
    }
}
