//! Multi-HDU FITS files: a primary HDU (empty, or an image or cube), then
//! `IMAGE` and `BINTABLE` extensions (FITS 4.0 §7.1, §7.3).
//!
//! What efc's run products need and no more: images of 1 to 3 axes in
//! `BITPIX` −32 or −64, binary tables of `K` (64-bit integer) and `D`
//! (64-bit real) columns, each with a repeat count (a vector per row).
//! Every HDU carries `DATASUM` and `CHECKSUM`, like [`crate::fits::encode`].
//! [`decode_hdus`] reads back what [`encode_hdus`] writes (and the
//! single-image files of [`crate::fits`]).

use crate::fits::{
    BLOCK, Bitpix, CARD, Card, CardValue, FitsError, be, format_err, hdu, io_err, parse_card,
    truncated,
};
use std::path::Path;

/// An image of up to 3 axes, `f64` values with axis 1 fastest: the value
/// at (x, y, plane) is `data[(plane * height + y) * width + x]` (row 0 is
/// the first row stored, which viewers show at the bottom).
#[derive(Debug, Clone, PartialEq)]
pub struct Cube {
    /// The axis lengths, axis 1 first (`NAXIS1`, `NAXIS2`, …), 1 to 3 of them.
    pub axes: Vec<usize>,
    /// The values, their product many.
    pub data: Vec<f64>,
}

impl Cube {
    /// A cube of `planes` planes of `width` × `height`, checking the length.
    pub fn new(
        width: usize,
        height: usize,
        planes: usize,
        data: Vec<f64>,
    ) -> Result<Cube, FitsError> {
        let cube = Cube {
            axes: vec![width, height, planes],
            data,
        };
        cube.check().map(|()| cube)
    }

    fn check(&self) -> Result<(), FitsError> {
        let n = self.axes.iter().try_fold(1usize, |a, &n| a.checked_mul(n));
        match n {
            _ if self.axes.is_empty() || self.axes.len() > 3 => Err(FitsError::Invalid(format!(
                "{} axes: 1 to 3 supported",
                self.axes.len()
            ))),
            Some(n) if n == self.data.len() => Ok(()),
            _ => Err(FitsError::Invalid(format!(
                "axes {:?} but {} values",
                self.axes,
                self.data.len()
            ))),
        }
    }
}

/// The values of a binary-table column, `rows × repeat` of them, row-major.
#[derive(Debug, Clone, PartialEq)]
pub enum ColumnData {
    /// 64-bit signed integers (`TFORM = 'rK'`).
    I64(Vec<i64>),
    /// 64-bit IEEE reals (`TFORM = 'rD'`).
    F64(Vec<f64>),
}

impl ColumnData {
    fn len(&self) -> usize {
        match self {
            ColumnData::I64(v) => v.len(),
            ColumnData::F64(v) => v.len(),
        }
    }
}

/// A column of a binary table.
#[derive(Debug, Clone, PartialEq)]
pub struct Column {
    /// Its name (`TTYPEn`), printable ASCII.
    pub name: String,
    /// Its unit (`TUNITn`, a FITS unit string; empty: none written).
    pub unit: String,
    /// Values per row (≥ 1).
    pub repeat: usize,
    /// The values.
    pub data: ColumnData,
}

impl Column {
    /// A column of one integer per row.
    pub fn int(name: &str, unit: &str, values: Vec<i64>) -> Column {
        let (name, unit) = (name.into(), unit.into());
        let data = ColumnData::I64(values);
        Column {
            name,
            unit,
            repeat: 1,
            data,
        }
    }

    /// A column of `repeat` reals per row.
    pub fn real(name: &str, unit: &str, repeat: usize, values: Vec<f64>) -> Column {
        let (name, unit) = (name.into(), unit.into());
        let data = ColumnData::F64(values);
        Column {
            name,
            unit,
            repeat,
            data,
        }
    }
}

/// What an HDU holds.
#[derive(Debug, Clone, PartialEq)]
pub enum HduData {
    /// No data (`NAXIS = 0`): a primary HDU that only has a header.
    Empty,
    /// An image or cube, stored as `bitpix`.
    Image(Cube, Bitpix),
    /// A binary table of `rows` rows (an extension only).
    Table {
        /// Rows.
        rows: usize,
        /// The columns, each `rows × repeat` values.
        columns: Vec<Column>,
    },
}

/// One HDU: its name (`EXTNAME`, extensions), data and user header cards.
#[derive(Debug, Clone, PartialEq)]
pub struct Hdu {
    /// `EXTNAME` (written for extensions only; empty: none).
    pub name: String,
    /// The data.
    pub data: HduData,
    /// Header cards after the structural ones (not structural themselves).
    pub cards: Vec<Card>,
}

/// Keywords the codec manages in an HDU of this module.
fn reserved(key: &str) -> bool {
    let indexed = |p: &str| {
        key.strip_prefix(p)
            .is_some_and(|n| !n.is_empty() && n.bytes().all(|b| b.is_ascii_digit()))
    };
    matches!(
        key,
        "SIMPLE"
            | "BITPIX"
            | "NAXIS"
            | "EXTEND"
            | "XTENSION"
            | "PCOUNT"
            | "GCOUNT"
            | "TFIELDS"
            | "EXTNAME"
            | "BSCALE"
            | "BZERO"
            | "BLANK"
            | "END"
            | "CHECKSUM"
            | "DATASUM"
    ) || ["NAXIS", "TTYPE", "TFORM", "TUNIT"]
        .iter()
        .any(|p| indexed(p))
}

fn int(n: usize) -> Result<CardValue, FitsError> {
    i64::try_from(n)
        .map(CardValue::Int)
        .map_err(|_| FitsError::Invalid(format!("{n} too large")))
}

fn c(key: &str, value: CardValue, comment: &str) -> Card {
    Card::new(key, value, comment)
}

fn s(v: &str) -> CardValue {
    CardValue::Str(v.into())
}

/// Encodes `hdus` as one FITS file: the first is the primary HDU (empty or
/// an image; it gets `EXTEND = T`), the others extensions. Fails on a
/// table as the primary, inconsistent lengths, a repeat of 0, a reserved
/// or invalid keyword, or a name or unit that is not printable ASCII.
pub fn encode_hdus(hdus: &[Hdu]) -> Result<Vec<u8>, FitsError> {
    let mut out = Vec::new();
    for (i, h) in hdus.iter().enumerate() {
        if let Some(k) = h.cards.iter().find(|k| reserved(&k.key)) {
            return Err(FitsError::Invalid(format!("keyword {} is reserved", k.key)));
        }
        let primary = i == 0;
        let mut st = Vec::new();
        if primary {
            st.push(c("SIMPLE", CardValue::Bool(true), "conforms to FITS 4.0"));
        }
        let (data, pad) = match &h.data {
            HduData::Table { .. } if primary => {
                return Err(FitsError::Invalid(
                    "a table cannot be the primary HDU".into(),
                ));
            }
            HduData::Empty if !primary => {
                return Err(FitsError::Invalid("an empty extension".into()));
            }
            HduData::Empty => {
                st.push(c("BITPIX", CardValue::Int(8), ""));
                st.push(c("NAXIS", CardValue::Int(0), "no data"));
                (Vec::new(), 0)
            }
            HduData::Image(cube, bitpix) => {
                cube.check()?;
                if !primary {
                    st.push(c("XTENSION", s("IMAGE"), "image extension"));
                }
                let bits = match bitpix {
                    Bitpix::F32 => -32,
                    Bitpix::F64 => -64,
                };
                st.push(c("BITPIX", CardValue::Int(bits), "IEEE floats"));
                st.push(c("NAXIS", int(cube.axes.len())?, ""));
                for (k, &n) in cube.axes.iter().enumerate() {
                    st.push(c(&format!("NAXIS{}", k + 1), int(n)?, ""));
                }
                let mut data = Vec::with_capacity(cube.data.len() * 8);
                for &v in &cube.data {
                    match bitpix {
                        Bitpix::F32 => data.extend_from_slice(&(v as f32).to_be_bytes()),
                        Bitpix::F64 => data.extend_from_slice(&v.to_be_bytes()),
                    }
                }
                (data, 0)
            }
            HduData::Table { rows, columns } => {
                let (table, row_bytes) = table_bytes(*rows, columns)?;
                st.push(c("XTENSION", s("BINTABLE"), "binary table extension"));
                st.push(c("BITPIX", CardValue::Int(8), ""));
                st.push(c("NAXIS", CardValue::Int(2), ""));
                st.push(c("NAXIS1", int(row_bytes)?, "bytes per row"));
                st.push(c("NAXIS2", int(*rows)?, "rows"));
                (table, 0)
            }
        };
        if primary {
            st.push(c("EXTEND", CardValue::Bool(true), "extensions may follow"));
        } else {
            st.push(c("PCOUNT", CardValue::Int(0), ""));
            st.push(c("GCOUNT", CardValue::Int(1), ""));
        }
        if let HduData::Table { columns, .. } = &h.data {
            st.push(c("TFIELDS", int(columns.len())?, "columns"));
            for (k, col) in columns.iter().enumerate() {
                let form = match col.data {
                    ColumnData::I64(_) => "K",
                    ColumnData::F64(_) => "D",
                };
                st.push(c(&format!("TTYPE{}", k + 1), s(&col.name), ""));
                let what = if form == "K" {
                    "64-bit integer"
                } else {
                    "64-bit real"
                };
                st.push(c(
                    &format!("TFORM{}", k + 1),
                    s(&format!("{}{form}", col.repeat)),
                    what,
                ));
                if !col.unit.is_empty() {
                    st.push(c(&format!("TUNIT{}", k + 1), s(&col.unit), ""));
                }
            }
        }
        if !primary && !h.name.is_empty() {
            st.push(c("EXTNAME", s(&h.name), "extension name"));
        }
        out.extend(hdu(&st, &h.cards, data, pad)?);
    }
    Ok(out)
}

/// The rows of a table, big-endian, and the bytes of a row.
fn table_bytes(rows: usize, columns: &[Column]) -> Result<(Vec<u8>, usize), FitsError> {
    let mut row_bytes = 0usize;
    for col in columns {
        let n = rows.checked_mul(col.repeat);
        if col.repeat == 0 || n != Some(col.data.len()) {
            return Err(FitsError::Invalid(format!(
                "column {}: {} values for {rows} rows of {}",
                col.name,
                col.data.len(),
                col.repeat
            )));
        }
        row_bytes += 8 * col.repeat;
    }
    let mut out = Vec::with_capacity(rows * row_bytes);
    for r in 0..rows {
        for col in columns {
            let span = r * col.repeat..(r + 1) * col.repeat; // checked above
            match &col.data {
                ColumnData::I64(v) => v[span].iter().for_each(|x| out.extend(x.to_be_bytes())),
                ColumnData::F64(v) => v[span].iter().for_each(|x| out.extend(x.to_be_bytes())),
            }
        }
    }
    Ok((out, row_bytes))
}

/// Encodes (see [`encode_hdus`]) and writes a FITS file atomically.
pub fn write_hdus(path: &Path, hdus: &[Hdu]) -> Result<(), FitsError> {
    let bytes = encode_hdus(hdus)?;
    crate::write_atomic(path, &bytes).map_err(|e| io_err(path, e))
}

/// One HDU read back: all its header cards (structural ones included, in
/// file order, commentary cards skipped) and its data.
#[derive(Debug, Clone, PartialEq)]
pub struct ReadHdu {
    /// The header cards.
    pub cards: Vec<Card>,
    /// The data: [`HduData::Empty`], an image (its `BITPIX` as read) or a
    /// table (`TUNITn` as the columns' units).
    pub data: HduData,
}

impl ReadHdu {
    /// The value of card `key`, if present.
    pub fn card(&self, key: &str) -> Option<&CardValue> {
        self.cards.iter().find(|c| c.key == key).map(|c| &c.value)
    }

    /// The column called `name` of a table HDU.
    pub fn column(&self, name: &str) -> Option<&Column> {
        match &self.data {
            HduData::Table { columns, .. } => columns.iter().find(|c| c.name == name),
            _ => None,
        }
    }
}

/// Decodes every HDU of a file of images (`BITPIX` −32, −64, up to 3 axes)
/// and binary tables of `B`, `L`, `I`, `J`, `K` (read as integers, raw:
/// `TZEROn` is not applied) and `E`, `D` (reals) columns, without heaps. Errors carry
/// the byte offset of the problem.
pub fn decode_hdus(bytes: &[u8]) -> Result<Vec<ReadHdu>, FitsError> {
    let mut out = Vec::new();
    let mut at = 0;
    while at < bytes.len() {
        let (cards, start) = header(bytes, at)?;
        let hdu_at = at;
        let get = |key: &str| cards.iter().find(|c| c.key == key).map(|c| &c.value);
        let num = |key: &str| match get(key) {
            Some(CardValue::Int(i)) => usize::try_from(*i)
                .map_err(|_| format_err(hdu_at, format!("{key} = {i} is invalid"))),
            _ => Err(format_err(hdu_at, format!("missing integer {key}"))),
        };
        let naxis = num("NAXIS")?;
        let bitpix = match get("BITPIX") {
            Some(CardValue::Int(b)) => *b,
            _ => return Err(format_err(hdu_at, "missing integer BITPIX")),
        };
        let axes = (1..=naxis)
            .map(|k| num(&format!("NAXIS{k}")))
            .collect::<Result<Vec<_>, _>>()?;
        let count = axes.iter().try_fold(1usize, |a, &n| a.checked_mul(n));
        let count = if naxis == 0 { Some(0) } else { count };
        let size = usize::try_from(bitpix.unsigned_abs() / 8).unwrap_or(0);
        let needed = count
            .and_then(|n| n.checked_mul(size))
            .ok_or_else(|| format_err(hdu_at, "data size overflows"))?;
        let data = start
            .checked_add(needed)
            .and_then(|end| bytes.get(start..end))
            .ok_or_else(|| truncated(start, needed, bytes.len()))?;
        let table = matches!(get("XTENSION"), Some(CardValue::Str(x)) if x == "BINTABLE");
        let data = if naxis == 0 {
            HduData::Empty
        } else if table {
            read_table(&cards, &axes, data, hdu_at)?
        } else {
            let values: Vec<f64> = match bitpix {
                -32 => be(data).map(|a| f64::from(f32::from_be_bytes(a))).collect(),
                -64 => be(data).map(f64::from_be_bytes).collect(),
                b => return Err(format_err(hdu_at, format!("BITPIX {b} unsupported"))),
            };
            let bits = if bitpix == -32 {
                Bitpix::F32
            } else {
                Bitpix::F64
            };
            let cube = Cube { axes, data: values };
            cube.check()?;
            HduData::Image(cube, bits)
        };
        out.push(ReadHdu { cards, data });
        at = start + needed.div_ceil(BLOCK) * BLOCK;
    }
    Ok(out)
}

/// Reads a FITS file; see [`decode_hdus`].
pub fn read_hdus(path: &Path) -> Result<Vec<ReadHdu>, FitsError> {
    decode_hdus(&std::fs::read(path).map_err(|e| io_err(path, e))?)
}

/// The cards of the header at `at` and where its data start.
fn header(bytes: &[u8], at: usize) -> Result<(Vec<Card>, usize), FitsError> {
    let mut cards = Vec::new();
    let mut p = at;
    loop {
        let Some(raw) = bytes.get(p..p + CARD) else {
            return Err(truncated(p, CARD, bytes.len()));
        };
        if raw.starts_with(b"END     ") {
            return Ok((cards, (p + CARD).div_ceil(BLOCK) * BLOCK));
        }
        if let Some(card) = parse_card(raw, p)? {
            cards.push(card);
        }
        p += CARD;
    }
}

fn read_table(
    cards: &[Card],
    axes: &[usize],
    data: &[u8],
    at: usize,
) -> Result<HduData, FitsError> {
    let bad = |r: String| format_err(at, r);
    let get = |key: &str| cards.iter().find(|c| c.key == key).map(|c| &c.value);
    let (row_bytes, rows) = match axes {
        [w, r] => (*w, *r),
        _ => return Err(bad("a table has 2 axes".into())),
    };
    let fields = match get("TFIELDS") {
        Some(CardValue::Int(n)) => usize::try_from(*n).map_err(|_| bad("bad TFIELDS".into()))?,
        _ => return Err(bad("missing TFIELDS".into())),
    };
    let text = |key: String| match get(&key) {
        Some(CardValue::Str(v)) => v.clone(),
        _ => String::new(),
    };
    let mut layout = Vec::new();
    let mut offset = 0usize;
    for k in 1..=fields {
        let form = text(format!("TFORM{k}"));
        let (digits, kind) = form.split_at(form.len().saturating_sub(1));
        let repeat: usize = if digits.is_empty() {
            Ok(1)
        } else {
            digits.parse()
        }
        .map_err(|_| bad(format!("TFORM{k} = {form:?} unsupported")))?;
        let size = match kind {
            "B" | "L" => 1,
            "I" => 2,
            "J" | "E" => 4,
            "K" | "D" => 8,
            _ => return Err(bad(format!("TFORM{k} = {form:?} unsupported"))),
        };
        let name = text(format!("TTYPE{k}"));
        layout.push((
            name,
            text(format!("TUNIT{k}")),
            repeat,
            kind.to_string(),
            offset,
        ));
        offset = repeat
            .checked_mul(size)
            .and_then(|b| offset.checked_add(b))
            .ok_or_else(|| bad("row size overflows".into()))?;
    }
    if offset != row_bytes {
        return Err(bad(format!(
            "columns take {offset} bytes, NAXIS1 is {row_bytes}"
        )));
    }
    let mut columns = Vec::new();
    for (name, unit, repeat, kind, off) in layout {
        let size = match kind.as_str() {
            "B" | "L" => 1,
            "I" => 2,
            "J" | "E" => 4,
            _ => 8,
        };
        let cells = (0..rows).flat_map(|r| {
            let start = r * row_bytes + off; // within data: checked by its length
            data.get(start..start + size * repeat).unwrap_or(&[])
        });
        let raw: Vec<u8> = cells.copied().collect();
        let data = match kind.as_str() {
            "B" | "L" => ColumnData::I64(raw.iter().map(|&b| i64::from(b)).collect()),
            "I" => ColumnData::I64(be(&raw).map(|a| i64::from(i16::from_be_bytes(a))).collect()),
            "J" => ColumnData::I64(be(&raw).map(|a| i64::from(i32::from_be_bytes(a))).collect()),
            "K" => ColumnData::I64(be(&raw).map(i64::from_be_bytes).collect()),
            "E" => ColumnData::F64(be(&raw).map(|a| f64::from(f32::from_be_bytes(a))).collect()),
            _ => ColumnData::F64(be(&raw).map(f64::from_be_bytes).collect()),
        };
        columns.push(Column {
            name,
            unit,
            repeat,
            data,
        });
    }
    Ok(HduData::Table { rows, columns })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fits_checksum::ones_complement_sum;

    fn file() -> Vec<Hdu> {
        let cube = Cube::new(3, 2, 4, (0..24).map(|i| f64::from(i) * 0.5 - 3.0).collect());
        let cube = cube.unwrap();
        let unit = vec![c("BUNIT", s("m"), "heights")];
        vec![
            Hdu {
                name: String::new(),
                data: HduData::Image(cube, Bitpix::F64),
                cards: unit,
            },
            Hdu {
                name: "ITERS".into(),
                data: HduData::Table {
                    rows: 4,
                    columns: vec![
                        Column::int("ITERATION", "", vec![0, 1, 2, -7]),
                        Column::real(
                            "RE",
                            "",
                            2,
                            vec![1.0, -2.0, 3.5, 1e-300, 0.0, -0.0, 9.0, 8.0],
                        ),
                    ],
                },
                cards: vec![c("BUNIT", s(""), "")],
            },
            Hdu {
                name: "IM".into(),
                data: HduData::Image(
                    Cube::new(2, 2, 1, vec![1.0, 2.0, 3.0, 4.0]).unwrap(),
                    Bitpix::F32,
                ),
                cards: vec![],
            },
        ]
    }

    #[test]
    fn a_cube_and_a_table_round_trip_exactly() {
        let hdus = file();
        let bytes = encode_hdus(&hdus).unwrap();
        assert_eq!(bytes.len() % BLOCK, 0);
        let back = decode_hdus(&bytes).unwrap();
        assert_eq!(back.len(), 3);
        for (h, b) in hdus.iter().zip(&back) {
            assert_eq!(h.data, b.data);
            for card in &h.cards {
                assert_eq!(b.card(&card.key), Some(&card.value));
            }
        }
        assert_eq!(back[0].card("EXTEND"), Some(&CardValue::Bool(true)));
        assert_eq!(back[1].card("EXTNAME"), Some(&s("ITERS")));
        assert_eq!(back[1].card("TFORM2"), Some(&s("2D")));
        assert_eq!(back[1].card("NAXIS1"), Some(&CardValue::Int(24)));
        let re = back[1].column("RE").unwrap();
        assert_eq!(re.repeat, 2);
        // The value at (x, y, plane) = (2, 1, 3): index (3·2 + 1)·3 + 2 = 23.
        let HduData::Image(cube, _) = &back[0].data else {
            panic!()
        };
        assert_eq!(cube.data[23], 23.0 * 0.5 - 3.0);
        // The single-image reader reads a 2-D primary of this module.
        let flat = vec![Hdu {
            name: String::new(),
            data: HduData::Image(
                Cube {
                    axes: vec![2, 3],
                    data: vec![1.0; 6],
                },
                Bitpix::F64,
            ),
            cards: vec![],
        }];
        let (img, _) = crate::fits::decode(&encode_hdus(&flat).unwrap()).unwrap();
        assert_eq!((img.width, img.height), (2, 3));
    }

    #[test]
    fn every_hdu_sums_to_minus_zero_and_datasum_is_its_data() {
        let bytes = encode_hdus(&file()).unwrap();
        let mut at = 0;
        let mut n = 0;
        while at < bytes.len() {
            let (cards, start) = header(&bytes, at).unwrap();
            let back = decode_hdus(&bytes[at..]).unwrap();
            let size = match &back[0].data {
                HduData::Image(c, Bitpix::F64) => c.data.len() * 8,
                HduData::Image(c, Bitpix::F32) => c.data.len() * 4,
                HduData::Table { .. } => 4 * 24,
                HduData::Empty => 0,
            };
            let end = start + size.div_ceil(BLOCK) * BLOCK;
            assert_eq!(ones_complement_sum(&bytes[at..end], 0), u32::MAX, "HDU {n}");
            let datasum = ones_complement_sum(&bytes[start..end], 0).to_string();
            assert!(
                cards
                    .iter()
                    .any(|c| c.key == "DATASUM" && c.value == s(&datasum))
            );
            at = end;
            n += 1;
        }
        assert_eq!(n, 3);
    }

    #[test]
    fn bad_hdus_are_refused() {
        let mut hdus = file();
        hdus[1].cards.push(c("TTYPE1", s("x"), ""));
        assert!(encode_hdus(&hdus).is_err());
        let mut hdus = file();
        hdus.swap(0, 1);
        assert!(encode_hdus(&hdus).is_err()); // a table as the primary
        let short = Column::real("X", "", 2, vec![1.0; 3]);
        let table = HduData::Table {
            rows: 2,
            columns: vec![short],
        };
        let mut hdus = file();
        hdus[1].data = table;
        assert!(encode_hdus(&hdus).is_err());
        assert!(Cube::new(2, 2, 2, vec![0.0; 7]).is_err());
        let empty = Hdu {
            name: "E".into(),
            data: HduData::Empty,
            cards: vec![],
        };
        let mut hdus = file();
        hdus.push(empty);
        assert!(encode_hdus(&hdus).is_err());
    }

    #[test]
    fn every_prefix_and_garbage_never_panic() {
        let bytes = encode_hdus(&file()).unwrap();
        let whole = decode_hdus(&bytes).unwrap();
        assert!(decode_hdus(&bytes[..100]).is_err());
        for n in (0..bytes.len()).step_by(7) {
            // A prefix reads only as the HDUs it holds whole (their data
            // unpadded at the end is accepted), never panics.
            if let Ok(r) = decode_hdus(&bytes[..n]) {
                assert_eq!(r[..], whole[..r.len()], "prefix {n}");
            }
        }
        let mut bad = bytes.clone();
        for i in (0..bad.len()).step_by(97) {
            bad[i] = bad[i].wrapping_mul(31).wrapping_add(7);
            let _ = decode_hdus(&bad);
        }
    }
}
