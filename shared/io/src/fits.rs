//! Minimal FITS codec: primary HDU holding one 2-D image, plus header cards.
//!
//! Written from the FITS 4.0 standard; only what efc needs is supported.
//! [`encode`] writes `BITPIX` -32 or -64; [`decode`] reads `BITPIX` 8, 16, 32,
//! 64, -32 and -64, applying `BSCALE`/`BZERO` (and `BLANK` → NaN for integer
//! data). Extensions after the primary HDU are ignored. Every HDU written
//! carries `DATASUM` and `CHECKSUM` (see [`crate::fits_checksum`]); they
//! are managed by the codec, like the structural keywords.

use crate::fits_checksum;
use std::path::{Path, PathBuf};

pub(crate) const BLOCK: usize = 2880;
pub(crate) const CARD: usize = 80;

/// Errors of FITS encoding and decoding. Decoding errors carry the byte
/// offset in the input at which the problem was found.
#[derive(Debug, thiserror::Error)]
pub enum FitsError {
    /// The input is not a valid FITS file of the supported kind.
    #[error("invalid FITS at byte {offset}: {reason}")]
    Format {
        /// Byte offset of the offending card (or character) in the input.
        offset: usize,
        /// What is wrong.
        reason: String,
    },
    /// The input ends before a section it announces.
    #[error("truncated FITS: {needed} bytes needed from byte {offset}, but input has {len} bytes")]
    Truncated {
        /// Byte offset at which the incomplete section starts.
        offset: usize,
        /// Length of that section in bytes.
        needed: usize,
        /// Total length of the input.
        len: usize,
    },
    /// An image or card given to [`encode`] (or [`Image::new`]) is invalid.
    #[error("cannot encode FITS: {0}")]
    Invalid(String),
    /// Reading or writing a file failed.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file concerned.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
}

/// A 2-D image of `f64` values, stored row-major.
///
/// Orientation: `data[row * width + col]` is the pixel at `x = col`,
/// `y = row`. FITS axis 1 (`NAXIS1`, the fastest-varying axis in the file) is
/// `x`/`width`, axis 2 is `y`/`height`. Row 0 is the **first row stored in the
/// file**, which FITS viewers such as ds9 display at the *bottom* (y up);
/// [`crate::render`] follows the same convention.
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    /// Number of columns (FITS `NAXIS1`).
    pub width: usize,
    /// Number of rows (FITS `NAXIS2`).
    pub height: usize,
    /// Pixel values, `width * height` of them, row-major.
    pub data: Vec<f64>,
}

impl Image {
    /// Creates an image, checking that `data.len() == width * height`.
    pub fn new(width: usize, height: usize, data: Vec<f64>) -> Result<Image, FitsError> {
        let image = Image {
            width,
            height,
            data,
        };
        image.check().map(|()| image)
    }

    /// The pixel at column `x`, row `y`, or `None` outside the image.
    pub fn get(&self, x: usize, y: usize) -> Option<f64> {
        if x >= self.width || y >= self.height {
            return None;
        }
        self.data.get(y * self.width + x).copied()
    }

    pub(crate) fn check(&self) -> Result<(), FitsError> {
        match self.width.checked_mul(self.height) {
            Some(n) if n == self.data.len() => Ok(()),
            _ => invalid(format!(
                "{}x{} image but {} values",
                self.width,
                self.height,
                self.data.len()
            )),
        }
    }
}

/// One header card (keyword record) with a value.
#[derive(Debug, Clone, PartialEq)]
pub struct Card {
    /// Keyword: 1 to 8 characters among `A-Z 0-9 - _`.
    pub key: String,
    /// The value.
    pub value: CardValue,
    /// Comment (printable ASCII; truncated on output if the card overflows 80
    /// characters; surrounding spaces are not preserved).
    pub comment: String,
}

impl Card {
    /// Convenience constructor; the key is checked by [`encode`].
    pub fn new(key: &str, value: CardValue, comment: &str) -> Card {
        let (key, comment) = (key.into(), comment.into());
        Card {
            key,
            value,
            comment,
        }
    }
}

/// The value of a header card.
#[derive(Debug, Clone, PartialEq)]
pub enum CardValue {
    /// Integer.
    Int(i64),
    /// Real number; must be finite to be encoded. Round-trips exactly.
    Float(f64),
    /// Character string (printable ASCII; trailing spaces are insignificant in
    /// FITS and are dropped on decoding).
    Str(String),
    /// Logical (`T` / `F`).
    Bool(bool),
}

/// Data type of the image written by [`encode`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Bitpix {
    /// IEEE single precision (`BITPIX = -32`); values are rounded to `f32`.
    F32,
    /// IEEE double precision (`BITPIX = -64`); exact.
    F64,
}

/// Keywords the codec manages itself; they are neither accepted from nor
/// returned to the caller.
fn is_structural(key: &str) -> bool {
    let naxis = key.strip_prefix("NAXIS"); // NAXIS, NAXIS1, NAXIS2, ...
    matches!(
        key,
        "SIMPLE" | "BITPIX" | "BSCALE" | "BZERO" | "BLANK" | "END" | "CHECKSUM" | "DATASUM"
    ) || naxis.is_some_and(|n| n.bytes().all(|b| b.is_ascii_digit()))
}

pub(crate) fn format_err(offset: usize, reason: impl Into<String>) -> FitsError {
    let reason = reason.into();
    FitsError::Format { offset, reason }
}

pub(crate) fn truncated(offset: usize, needed: usize, len: usize) -> FitsError {
    FitsError::Truncated {
        offset,
        needed,
        len,
    }
}

pub(crate) fn io_err(path: &Path, source: std::io::Error) -> FitsError {
    let path = path.into();
    FitsError::Io { path, source }
}

fn invalid(reason: String) -> Result<(), FitsError> {
    Err(FitsError::Invalid(reason))
}

fn check_key(key: &str) -> Result<(), String> {
    let ok = |b: u8| b.is_ascii_uppercase() || b.is_ascii_digit() || b == b'-' || b == b'_';
    match key.len() {
        1..=8 if key.bytes().all(ok) => Ok(()),
        _ => Err(format!("invalid keyword {key:?}: need 1-8 of A-Z 0-9 - _")),
    }
}

fn check_text(what: &str, key: &str, s: &str) -> Result<(), FitsError> {
    let printable = s.bytes().all(|b| (0x20..=0x7e).contains(&b));
    printable
        .then_some(())
        .ok_or_else(|| FitsError::Invalid(format!("{what} of {key} is not printable ASCII")))
}

/// Shortest round-tripping representation of `f`, as a valid FITS real.
fn fits_real(f: f64) -> Option<String> {
    if !f.is_finite() {
        return None;
    }
    let s = format!("{f:?}"); // e.g. "0.1", "-0.0", "1e-5", "1.5e16"
    Some(match s.split_once('e') {
        Some((m, e)) if m.contains('.') => format!("{m}E{e}"),
        Some((m, e)) => format!("{m}.0E{e}"),
        None => s,
    })
}

fn format_card(card: &Card) -> Result<String, FitsError> {
    check_key(&card.key).map_err(FitsError::Invalid)?;
    let value = match &card.value {
        CardValue::Int(i) => format!("{i:>20}"),
        CardValue::Bool(b) => format!("{:>20}", if *b { "T" } else { "F" }),
        CardValue::Float(f) => match fits_real(*f) {
            Some(s) => format!("{s:>20}"),
            None => return Err(FitsError::Invalid(format!("{} is not finite", card.key))),
        },
        CardValue::Str(s) => {
            check_text("string", &card.key, s)?;
            // Fixed format, as astropy writes it: the closing quote at
            // column 20 at least, the comment after column 30.
            format!("{:<20}", format!("'{:<8}'", s.replace('\'', "''")))
        }
    };
    let mut line = format!("{:<8}= {value}", card.key);
    if line.len() > CARD {
        invalid(format!("value of {} does not fit in a card", card.key))?;
    }
    if !card.comment.is_empty() {
        check_text("comment", &card.key, &card.comment)?;
        line.push_str(" / ");
        line.push_str(&card.comment);
        line.truncate(CARD); // all ASCII, so any byte index is a char boundary
    }
    Ok(format!("{line:<80}"))
}

/// Encodes `image` as a FITS primary HDU with the user `cards` after the
/// mandatory keywords, then `DATASUM` and `CHECKSUM` (the FITS checksum
/// convention: the whole HDU's ones' complement sum is −0). Fails on an inconsistent image, a bad or reserved
/// keyword, a non-finite real or a string that does not fit in one card.
pub fn encode(image: &Image, bitpix: Bitpix, cards: &[Card]) -> Result<Vec<u8>, FitsError> {
    image.check()?;
    let dim = |n: usize| i64::try_from(n).map_err(|_| FitsError::Invalid("image too large".into()));
    let bits = match bitpix {
        Bitpix::F32 => -32,
        Bitpix::F64 => -64,
    };
    let structural = [
        Card::new("SIMPLE", CardValue::Bool(true), ""),
        Card::new("BITPIX", CardValue::Int(bits), ""),
        Card::new("NAXIS", CardValue::Int(2), ""),
        Card::new("NAXIS1", CardValue::Int(dim(image.width)?), ""),
        Card::new("NAXIS2", CardValue::Int(dim(image.height)?), ""),
    ];
    for c in cards {
        if is_structural(&c.key) {
            invalid(format!("keyword {} is reserved", c.key))?;
        }
    }
    let mut data = Vec::with_capacity(image.data.len() * 8);
    for &v in &image.data {
        match bitpix {
            Bitpix::F32 => data.extend_from_slice(&(v as f32).to_be_bytes()),
            Bitpix::F64 => data.extend_from_slice(&v.to_be_bytes()),
        }
    }
    hdu(&structural, cards, data, 0)
}

/// One HDU: the `structural` cards, then `cards`, `DATASUM`, `CHECKSUM` and
/// `END`, the header padded with spaces to a block, then `data` padded
/// with `pad` bytes to a block; the checksums of the FITS convention.
pub(crate) fn hdu(
    structural: &[Card],
    cards: &[Card],
    mut data: Vec<u8>,
    pad: u8,
) -> Result<Vec<u8>, FitsError> {
    let mut header = String::new();
    for c in structural.iter().chain(cards) {
        header.push_str(&format_card(c)?);
    }
    data.resize(data.len().div_ceil(BLOCK) * BLOCK, pad);
    let datasum = fits_checksum::ones_complement_sum(&data, 0);
    let sum = Card::new(
        "DATASUM",
        CardValue::Str(datasum.to_string()),
        "data unit checksum",
    );
    header.push_str(&format_card(&sum)?);
    let at = header.len() + 11; // the CHECKSUM card's value, after `= '`
    let check = CardValue::Str(fits_checksum::PLACEHOLDER.into());
    header.push_str(&format_card(&Card::new("CHECKSUM", check, "HDU checksum"))?);
    header.push_str(&format!("{:<80}", "END"));
    let mut out = header.into_bytes();
    out.resize(out.len().div_ceil(BLOCK) * BLOCK, b' ');
    let hdu = fits_checksum::ones_complement_sum(&out, datasum);
    let code = fits_checksum::encode_checksum(!hdu);
    out[at..at + 16].copy_from_slice(code.as_bytes()); // 16 ASCII bytes in the header
    out.extend_from_slice(&data);
    Ok(out)
}

/// Parses a string value (after its opening quote); returns it and the rest.
fn parse_string(mut rest: &str) -> Option<(String, &str)> {
    let mut out = String::new();
    loop {
        let (part, after) = rest.split_once('\'')?;
        out.push_str(part);
        match after.strip_prefix('\'') {
            Some(r) => {
                out.push('\'');
                rest = r;
            }
            None => return Some((out.trim_end().to_string(), after)),
        }
    }
}

fn parse_number(s: &str) -> Option<CardValue> {
    let digits = s.strip_prefix(['+', '-']).unwrap_or(s);
    let int = !digits.is_empty() && digits.bytes().all(|b| b.is_ascii_digit());
    if let Some(i) = int.then(|| s.parse().ok()).flatten() {
        return Some(CardValue::Int(i)); // an integer too large for i64 is read as a real
    }
    let real = s
        .bytes()
        .all(|b| b.is_ascii_digit() || b"+-.EeDd".contains(&b));
    let real = real.then(|| s.replace(['D', 'd'], "E").parse().ok()); // rejects "nan", "inf"
    real.flatten().map(CardValue::Float)
}

/// Parses the 80-byte card at byte `at`. `Ok(None)` for commentary cards and
/// values `CardValue` cannot hold (undefined, complex).
pub(crate) fn parse_card(raw: &[u8], at: usize) -> Result<Option<Card>, FitsError> {
    let bad = |col: usize, reason: String| format_err(at + col, reason);
    if let Some(i) = raw.iter().position(|b| !(0x20..=0x7e).contains(b)) {
        return Err(bad(
            i,
            format!("byte {:#04x} is not printable ASCII", raw[i]),
        ));
    }
    let text = std::str::from_utf8(raw).map_err(|e| bad(0, e.to_string()))?;
    let (key, rest) = text.split_at(8); // 80 ASCII bytes: cannot panic
    let key = key.trim_end();
    if !key.is_empty() {
        check_key(key).map_err(|r| bad(0, r))?;
    }
    let Some(value) = rest.strip_prefix("= ").filter(|_| !key.is_empty()) else {
        return Ok(None); // COMMENT, HISTORY, blank keyword, ...
    };
    let v = value.trim_start();
    let col = CARD - v.len();
    let (value, comment) = if let Some(s) = v.strip_prefix('\'') {
        let (s, after) = parse_string(s).ok_or_else(|| bad(col, "unterminated string".into()))?;
        let after = after.trim_start();
        let comment = match after.strip_prefix('/') {
            Some(c) => c,
            None if after.is_empty() => "",
            None => return Err(bad(col, format!("unexpected text after string: {after:?}"))),
        };
        (CardValue::Str(s), comment)
    } else {
        let (v, comment) = v.split_once('/').unwrap_or((v, ""));
        let v = v.trim_end();
        let value = match v {
            "" => return Ok(None),
            _ if v.starts_with('(') => return Ok(None),
            "T" => CardValue::Bool(true),
            "F" => CardValue::Bool(false),
            _ => parse_number(v).ok_or_else(|| bad(col, format!("cannot parse value {v:?}")))?,
        };
        (value, comment)
    };
    Ok(Some(Card::new(key, value, comment.trim())))
}

/// Copies a chunk of exactly `N` bytes (as produced by `chunks_exact(N)`).
pub(crate) fn be<const N: usize>(data: &[u8]) -> impl Iterator<Item = [u8; N]> + '_ {
    data.chunks_exact(N).map(|c| {
        let mut a = [0; N];
        a.copy_from_slice(c); // lengths equal by chunks_exact: cannot panic
        a
    })
}

/// Decodes the primary HDU of a FITS file: a 2-D image (`NAXIS = 2`, or 3
/// with `NAXIS3 = 1`) and its non-structural header cards, in file order.
/// Commentary cards (`COMMENT`, `HISTORY`) and cards with undefined or
/// complex values are skipped.
pub fn decode(bytes: &[u8]) -> Result<(Image, Vec<Card>), FitsError> {
    let len = bytes.len();
    if !bytes.starts_with(b"SIMPLE  =") {
        return Err(format_err(0, "does not start with SIMPLE ="));
    }
    let mut cards: Vec<(usize, Card)> = Vec::new();
    let mut at = 0;
    let header_end = loop {
        let Some(raw) = bytes.get(at..at + CARD) else {
            return Err(match len - at {
                0 => format_err(at, "header has no END card"),
                _ => truncated(at, CARD, len),
            });
        };
        if raw.starts_with(b"END     ") {
            break at + CARD;
        }
        if let Some(card) = parse_card(raw, at)? {
            cards.push((at, card));
        }
        at += CARD;
    };
    let find = |key: &str| cards.iter().find(|(_, c)| c.key == key);
    let at_of = |key: &str| find(key).map_or(header_end - CARD, |(o, _)| *o);
    let int = |key: &str| match find(key).map(|(_, c)| &c.value) {
        Some(CardValue::Int(i)) => Ok(*i),
        Some(_) => Err(format_err(at_of(key), format!("{key} must be an integer"))),
        None => Err(format_err(at_of(key), format!("missing {key}"))),
    };
    let real = |key: &str, default: f64| match find(key).map(|(_, c)| &c.value) {
        Some(CardValue::Int(i)) => Ok(*i as f64),
        Some(CardValue::Float(f)) => Ok(*f),
        Some(_) => Err(format_err(at_of(key), format!("{key} must be a number"))),
        None => Ok(default),
    };
    if !matches!(cards.first(), Some((0, c)) if c.value == CardValue::Bool(true)) {
        return Err(format_err(0, "SIMPLE must be T"));
    }
    let bitpix = int("BITPIX")?;
    let size = match bitpix {
        8 => 1,
        16 => 2,
        32 | -32 => 4,
        64 | -64 => 8,
        _ => {
            return Err(format_err(
                at_of("BITPIX"),
                format!("BITPIX {bitpix} unsupported"),
            ));
        }
    };
    match int("NAXIS")? {
        2 => {}
        3 if int("NAXIS3")? == 1 => {}
        n => return Err(format_err(at_of("NAXIS"), format!("NAXIS {n}: not 2-D"))),
    }
    let axis = |key: &str| {
        let n = int(key)?;
        usize::try_from(n).map_err(|_| format_err(at_of(key), format!("{key} = {n} is invalid")))
    };
    let (width, height) = (axis("NAXIS1")?, axis("NAXIS2")?);
    let needed = width
        .checked_mul(height)
        .and_then(|n| n.checked_mul(size))
        .ok_or_else(|| format_err(at_of("NAXIS2"), "image size overflows"))?;
    let start = header_end.div_ceil(BLOCK) * BLOCK;
    let Some(data) = start
        .checked_add(needed)
        .and_then(|end| bytes.get(start..end))
    else {
        return Err(truncated(start, needed, len));
    };
    let mut values: Vec<f64> = match bitpix {
        8 => data.iter().map(|&b| f64::from(b)).collect(),
        16 => be(data).map(|a| f64::from(i16::from_be_bytes(a))).collect(),
        32 => be(data).map(|a| f64::from(i32::from_be_bytes(a))).collect(),
        64 => be(data).map(|a| i64::from_be_bytes(a) as f64).collect(),
        -32 => be(data).map(|a| f64::from(f32::from_be_bytes(a))).collect(),
        _ => be(data).map(f64::from_be_bytes).collect(),
    };
    let (bscale, bzero) = (real("BSCALE", 1.0)?, real("BZERO", 0.0)?);
    let blank = match (bitpix > 0, find("BLANK")) {
        (true, Some(_)) => Some(int("BLANK")? as f64),
        _ => None,
    };
    if bscale != 1.0 || bzero != 0.0 || blank.is_some() {
        let physical = |v| {
            if Some(v) == blank {
                f64::NAN
            } else {
                bzero + bscale * v
            }
        };
        values.iter_mut().for_each(|v| *v = physical(*v));
    }
    let cards = cards.into_iter().map(|(_, c)| c);
    let cards = cards.filter(|c| !is_structural(&c.key)).collect();
    Ok((Image::new(width, height, values)?, cards))
}

/// Reads a FITS file; see [`decode`].
pub fn read(path: &Path) -> Result<(Image, Vec<Card>), FitsError> {
    decode(&std::fs::read(path).map_err(|e| io_err(path, e))?)
}

/// Encodes (see [`encode`]) and writes a FITS file atomically (via
/// `<path>.tmp`, renamed onto `path`).
pub fn write(path: &Path, image: &Image, bitpix: Bitpix, cards: &[Card]) -> Result<(), FitsError> {
    let bytes = encode(image, bitpix, cards)?;
    crate::write_atomic(path, &bytes).map_err(|e| io_err(path, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn card(key: &str, value: CardValue, comment: &str) -> Card {
        Card::new(key, value, comment)
    }

    /// A header made of the given card texts, END, padded to a block.
    fn header(cards: &[&str]) -> Vec<u8> {
        let mut h: String = cards.iter().map(|c| format!("{c:<80}")).collect();
        h.push_str(&format!("{:<80}", "END"));
        let mut h = h.into_bytes();
        h.resize(h.len().div_ceil(BLOCK) * BLOCK, b' ');
        h
    }

    fn round_trip(image: &Image, bitpix: Bitpix) -> Image {
        let (back, cards) = decode(&encode(image, bitpix, &[]).unwrap()).unwrap();
        assert!(cards.is_empty());
        assert_eq!((back.width, back.height), (image.width, image.height));
        let bits = |im: &Image| im.data.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&back), bits(image)); // exact, including NaN and -0.0
        back
    }

    #[test]
    fn round_trip_f64_and_f32_exact() {
        let (nan, inf, tiny, big) = (f64::NAN, f64::INFINITY, 5e-324, f64::MAX);
        let data = vec![0.0, -0.0, -1.5, 1e-300, tiny, big, nan, -inf, 0.1];
        round_trip(&Image::new(3, 3, data).unwrap(), Bitpix::F64);
        let wide = Image::new(4, 2, (0..8).map(|i| f64::from(i) * -1.25e7).collect()).unwrap();
        let back = round_trip(&wide, Bitpix::F64);
        assert_eq!(
            (back.get(3, 1), back.get(4, 0)),
            (Some(7.0 * -1.25e7), None)
        );
        let (tiny, big, sub) = (f32::MIN_POSITIVE, f32::MAX, 1e-40);
        let data = [1.0f32, -2.5, tiny, sub, big, -3.3e-7, f32::NAN];
        let tall = Image::new(1, 7, data.iter().map(|&v| f64::from(v)).collect()).unwrap();
        round_trip(&tall, Bitpix::F32);
    }

    #[test]
    fn header_cards_round_trip() {
        use CardValue::*;
        let cards = vec![
            card("EXPTIME", Float(1e-5), "seconds"),
            card("GAIN", Float(-0.1), ""),
            card("LONGREAL", Float(-1.2345678901234567e-300), "free format"),
            card("AVOGADRO", Float(6.02214076e23), ""),
            card("ITER", Int(42), "EFC iteration"),
            card("MINI", Int(i64::MIN), ""),
            card("OBJECT", Str("it's a 'PSF'".into()), "quotes / slash"),
            card("EMPTY", Str(String::new()), ""),
            card("LEAD", Str("  lead".into()), ""),
            card("DM_ON", Bool(true), ""),
            card("SIM-RUN", Bool(false), &"x".repeat(100)),
        ];
        let bytes = encode(&Image::new(1, 1, vec![1.0]).unwrap(), Bitpix::F64, &cards).unwrap();
        let text = String::from_utf8_lossy(&bytes[..BLOCK]);
        assert!(text.contains("EXPTIME =               1.0E-5 / seconds"));
        let (_, back) = decode(&bytes).unwrap();
        assert_eq!(back[..10], cards[..10]);
        assert_eq!(back[10].comment.len(), 80 - 33); // truncated to fit the card
    }

    #[test]
    fn bad_cards_and_images_are_rejected() {
        let image = Image::new(1, 1, vec![0.0]).unwrap();
        let enc = |c: Card| encode(&image, Bitpix::F64, &[c]);
        for key in ["lower", "TOOLONGKY", "", "A B", "BITPIX", "NAXIS3", "BZERO"] {
            assert!(matches!(
                enc(card(key, CardValue::Int(1), "")),
                Err(FitsError::Invalid(_))
            ));
        }
        assert!(enc(card("X", CardValue::Float(f64::NAN), "")).is_err());
        assert!(enc(card("X", CardValue::Str("a".repeat(70)), "")).is_err());
        assert!(enc(card("X", CardValue::Str("é".into()), "")).is_err());
        assert!(Image::new(2, 2, vec![0.0; 3]).is_err());
        assert!(Image::new(usize::MAX, 2, vec![]).is_err());
    }

    #[test]
    fn every_hdu_sums_to_minus_zero() {
        // The checksum convention: the ones' complement sum of the whole HDU,
        // CHECKSUM included, is all ones; DATASUM is the data unit's sum.
        let image = Image::new(5, 3, (0..15).map(|i| f64::from(i) * 0.37 - 2.0).collect());
        let image = image.unwrap();
        for bitpix in [Bitpix::F32, Bitpix::F64] {
            let cards = [card("OBJECT", CardValue::Str("psf".into()), "c")];
            let bytes = encode(&image, bitpix, &cards).unwrap();
            assert_eq!(fits_checksum::ones_complement_sum(&bytes, 0), u32::MAX);
            let text = String::from_utf8_lossy(&bytes[..BLOCK]).to_string();
            let data = fits_checksum::ones_complement_sum(&bytes[BLOCK..], 0);
            assert!(text.contains(&format!("DATASUM = '{data}")), "{text}");
            assert!(!text.contains(fits_checksum::PLACEHOLDER));
            let (back, read) = decode(&bytes).unwrap();
            assert_eq!((back.width, read), (5, cards.to_vec())); // codec-managed
            // Any changed byte breaks the sum.
            let mut bad = bytes.clone();
            bad[BLOCK + 3] ^= 0x10;
            assert_ne!(fits_checksum::ones_complement_sum(&bad, 0), u32::MAX);
        }
        let reserved = card("CHECKSUM", CardValue::Str("x".into()), "");
        assert!(encode(&image, Bitpix::F64, &[reserved]).is_err());
    }

    #[test]
    fn layout_is_fits_standard() {
        let image = Image::new(5, 3, vec![1.0; 15]).unwrap();
        for (bitpix, text) in [(Bitpix::F32, "-32"), (Bitpix::F64, "-64")] {
            let bytes = encode(&image, bitpix, &[card("A", CardValue::Int(1), "")]).unwrap();
            assert_eq!(bytes.len() % BLOCK, 0);
            let simple = format!("{:<80}", "SIMPLE  =                    T");
            assert_eq!(&bytes[..80], simple.as_bytes());
            assert_eq!(&bytes[80..110], format!("BITPIX  = {text:>20}").as_bytes());
        }
    }

    #[test]
    fn int16_with_bscale_bzero_and_blank() {
        let mut bytes = header(&[
            "SIMPLE  =                    T",
            "BITPIX  =                   16 / signed shorts",
            "NAXIS   =                    3",
            "NAXIS1  =                    3",
            "NAXIS2  =                    2",
            "NAXIS3  =                    1",
            "BSCALE  =                  0.5",
            "BZERO   =                1.0D1",
            "BLANK   =               -32768",
            "COMMENT   made by hand",
            "OBJECT  = 'PSF     '           / target",
        ]);
        for v in [-2i16, 0, 4, 32767, -32768, 1] {
            bytes.extend_from_slice(&v.to_be_bytes());
        }
        let (image, cards) = decode(&bytes).unwrap(); // unpadded data is accepted
        assert_eq!((image.width, image.height), (3, 2));
        assert_eq!(image.data[..4], [9.0, 10.0, 12.0, 16393.5]);
        assert!(image.get(1, 1).unwrap().is_nan());
        assert_eq!(image.get(2, 1), Some(10.5));
        assert_eq!(
            cards,
            [card("OBJECT", CardValue::Str("PSF".into()), "target")]
        );
    }

    #[test]
    fn truncated_data_reports_offset() {
        let bytes = encode(&Image::new(4, 4, vec![2.0; 16]).unwrap(), Bitpix::F64, &[]).unwrap();
        let err = decode(&bytes[..BLOCK + 100]).unwrap_err();
        let FitsError::Truncated {
            offset,
            needed,
            len,
        } = err
        else {
            panic!("{err:?}")
        };
        assert_eq!((offset, needed, len), (BLOCK, 128, BLOCK + 100));
        let err = decode(&bytes[..170]).unwrap_err();
        assert!(
            matches!(err, FitsError::Truncated { offset: 160, .. }),
            "{err:?}"
        );
    }

    #[test]
    fn missing_end_and_bad_headers_are_errors() {
        const S: &str = "SIMPLE  = T";
        const B: &str = "BITPIX  = -64";
        let mut no_end = header(&[S, B]);
        no_end[160..163].copy_from_slice(b"   ");
        let cases: [(&[&str], usize); 7] = [
            (&["SIMPLE  = F"], 0),
            (&[S, "BITPIX  = 12"], 80),
            (&[S, B], 160),                               // missing NAXIS: at END
            (&[S, B, "NAXIS = 2"], 160),                  // bad keyword
            (&[S, B, "NAXIS   = 1"], 160),                // not 2-D
            (&[S, B, "NAXIS   = 3", "NAXIS3  = 2"], 160), // not 2-D
            (&[S, "X       = 'open"], 90),                // offset of the value
        ];
        for (cards, offset) in cases {
            match decode(&header(cards)) {
                Err(FitsError::Format { offset: o, .. }) => assert_eq!(o, offset, "{cards:?}"),
                other => panic!("{cards:?}: {other:?}"),
            }
        }
        let err = decode(&no_end).unwrap_err();
        assert!(
            matches!(err, FitsError::Format { offset: BLOCK, .. }),
            "{err}"
        );
        assert!(err.to_string().contains("END"));
        let n = "9223372036854775807";
        let huge = [
            S,
            B,
            "NAXIS   = 2",
            &format!("NAXIS1  = {n}"),
            &format!("NAXIS2  = {n}"),
        ];
        assert!(decode(&header(&huge)).is_err());
    }

    #[test]
    fn garbage_and_every_prefix_never_panic() {
        let mut x: u64 = 1; // LCG
        let mut garbage = b"SIMPLE  =                    T".to_vec();
        garbage.extend((0..6000).map(|_| {
            x = x
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (x >> 56) as u8
        }));
        assert!(decode(&garbage).is_err());
        assert!(decode(&garbage[30..]).is_err());
        assert!(decode(b"").is_err());
        let image = Image::new(3, 5, (0..15).map(f64::from).collect()).unwrap();
        let cards = [card("NAME", CardValue::Str("o'k".into()), "c")];
        let bytes = encode(&image, Bitpix::F32, &cards).unwrap();
        for n in 0..bytes.len() {
            assert_eq!(decode(&bytes[..n]).is_ok(), n >= BLOCK + 60, "prefix {n}");
        }
    }

    #[test]
    fn write_then_read_file() {
        let dir = std::env::temp_dir().join(format!("efc-io-fits-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("psf.fits");
        let image = Image::new(2, 3, vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]).unwrap();
        let cards = [card("WAVELEN", CardValue::Float(6.5e-7), "m")];
        write(&path, &image, Bitpix::F64, &cards).unwrap();
        assert!(!dir.join("psf.fits.tmp").exists());
        assert_eq!(read(&path).unwrap(), (image, cards.to_vec()));
        let err = read(&dir.join("nope.fits")).unwrap_err();
        assert!(matches!(err, FitsError::Io { .. }) && err.to_string().contains("nope.fits"));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
