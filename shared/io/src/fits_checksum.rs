//! The FITS checksum convention (Seaman, Pence & Rots 2012, FITS 4.0
//! Appendix J): `DATASUM`, the 32-bit ones' complement sum of the data
//! unit's big-endian words, as an unsigned decimal string; `CHECKSUM`, 16
//! characters that make the whole HDU's ones' complement sum −0 (all ones).
//! Also the `DATE`-style time stamps of a header.

use std::time::{SystemTime, UNIX_EPOCH};

/// The value of a `CHECKSUM` card before it is computed (16 ASCII zeros).
pub(crate) const PLACEHOLDER: &str = "0000000000000000";

/// The 32-bit ones' complement sum of `bytes` (a multiple of 4 long, read
/// as big-endian words; a shorter tail is padded with zeros), added to `init`.
pub fn ones_complement_sum(bytes: &[u8], init: u32) -> u32 {
    let mut sum = u64::from(init);
    for chunk in bytes.chunks(4) {
        let mut w = [0u8; 4];
        w[..chunk.len()].copy_from_slice(chunk); // chunk.len() ≤ 4: cannot panic
        sum += u64::from(u32::from_be_bytes(w));
        sum = (sum & 0xffff_ffff) + (sum >> 32); // end-around carry
    }
    while sum > 0xffff_ffff {
        sum = (sum & 0xffff_ffff) + (sum >> 32);
    }
    sum as u32 // ≤ u32::MAX after folding
}

/// The 16-character ASCII encoding of `value` (the convention's
/// `char_encode`, without complementing): alphanumeric characters whose
/// ones' complement sum, as four words, is `value`.
pub fn encode_checksum(value: u32) -> String {
    const EXCLUDE: [u8; 13] = [
        0x3a, 0x3b, 0x3c, 0x3d, 0x3e, 0x3f, 0x40, 0x5b, 0x5c, 0x5d, 0x5e, 0x5f, 0x60,
    ];
    let mut asc = [0u8; 16];
    for (i, byte) in value.to_be_bytes().into_iter().enumerate() {
        let (quotient, remainder) = (byte / 4 + 0x30, byte % 4);
        let mut ch = [quotient; 4];
        ch[0] += remainder;
        let mut again = true;
        while again {
            again = false;
            for j in [0, 2] {
                if EXCLUDE.contains(&ch[j]) || EXCLUDE.contains(&ch[j + 1]) {
                    ch[j] += 1;
                    ch[j + 1] -= 1;
                    again = true;
                }
            }
        }
        for (j, c) in ch.into_iter().enumerate() {
            asc[4 * j + i] = c;
        }
    }
    // Rotated right by one byte, to line up with the card's column 12.
    (0..16).map(|i| char::from(asc[(i + 15) % 16])).collect()
}

/// `t` as a FITS date-time in UTC, `YYYY-MM-DDThh:mm:ss` (times before 1970
/// are given as 1970-01-01T00:00:00).
pub fn iso_utc(t: SystemTime) -> String {
    let secs = t.duration_since(UNIX_EPOCH).map_or(0, |d| d.as_secs());
    let (days, rem) = (secs / 86_400, secs % 86_400);
    let (y, m, d) = civil_from_days(days);
    let (hh, mm, ss) = (rem / 3600, rem / 60 % 60, rem % 60);
    format!("{y:04}-{m:02}-{d:02}T{hh:02}:{mm:02}:{ss:02}")
}

/// (year, month, day) of the proleptic Gregorian calendar, `days` after
/// 1970-01-01 (H. Hinnant's `civil_from_days`).
pub fn civil_from_days(days: u64) -> (u64, u64, u64) {
    let z = days + 719_468;
    let era = z / 146_097;
    let doe = z % 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + u64::from(m <= 2);
    (y, m, d)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[test]
    fn the_encoding_matches_the_convention_and_astropy() {
        // The worked example of the checksum paper (and astropy's
        // `_char_encode`): the complement of 868229149.
        assert_eq!(encode_checksum(!868_229_149), "hcHjjc9ghcEghc9g");
        // Values printed by astropy 8.0.3's `_char_encode`.
        assert_eq!(encode_checksum(0), "0000000000000000");
        assert_eq!(encode_checksum(!0), "orrrrooooooooooo");
        assert_eq!(encode_checksum(!1), "orrrqooooooooooo");
        assert_eq!(encode_checksum(0x1234_5678), "N6AGN49EN4AEN49E");
        // The characters (as words, after undoing the rotation) sum to the
        // value plus the sum of the placeholder's zeros, 4 × 0x30303030.
        let zeros = ones_complement_sum(PLACEHOLDER.as_bytes(), 0);
        assert_eq!(zeros, 0xc0c0_c0c0);
        for v in [0u32, 1, 868_229_149, 0xdead_beef, u32::MAX] {
            let mut b = encode_checksum(v).into_bytes();
            b.rotate_left(1);
            let expect = ones_complement_sum(&zeros.to_be_bytes(), v);
            assert_eq!(ones_complement_sum(&b, 0), expect, "{v:#x}");
        }
    }

    #[test]
    fn the_sum_folds_carries_like_astropy() {
        // astropy's `_compute_checksum` of arange(16.0) as big-endian f64.
        let data: Vec<u8> = (0..16).flat_map(|i| f64::from(i).to_be_bytes()).collect();
        assert_eq!(ones_complement_sum(&data, 0), 3_246_915_587);
        let carry = [0xff, 0xff, 0xff, 0xff, 0, 0, 0, 2];
        assert_eq!(ones_complement_sum(&carry, 0), 2); // end-around carry
        assert_eq!(ones_complement_sum(&[0, 0, 1], 5), 5 + 256); // padded tail
    }

    #[test]
    fn dates_are_utc_civil_dates() {
        let at = |s: u64| iso_utc(UNIX_EPOCH + Duration::from_secs(s));
        assert_eq!(at(0), "1970-01-01T00:00:00");
        assert_eq!(at(951_782_400), "2000-02-29T00:00:00"); // leap day
        assert_eq!(at(1_798_156_799), "2026-12-24T23:59:59");
        assert_eq!(at(4_107_542_400), "2100-03-01T00:00:00"); // 2100 is not leap
        assert_eq!(iso_utc(UNIX_EPOCH - Duration::from_secs(5)), at(0));
    }
}
