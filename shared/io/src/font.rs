//! A 5×7 bitmap font for the labels of [`crate::plot`].
//!
//! Each glyph is 7 rows of 5 bits, top row first, packed into a `u64` as 7
//! bytes (`0xRRRRRRRRRRRRRR`, first row in the most significant byte); bit 4
//! of a row is its leftmost pixel. The glyphs of `DESCENDERS` are drawn 2
//! rows lower, so that their tails hang below the baseline.

/// Width of a glyph in font pixels.
pub(crate) const GLYPH_W: usize = 5;
/// Height of a glyph in font pixels.
pub(crate) const GLYPH_H: usize = 7;
/// Horizontal distance between successive glyphs, in font pixels.
pub(crate) const ADVANCE: usize = GLYPH_W + 1;
/// Glyph of characters missing from the table: a small box.
pub(crate) const FALLBACK: u64 = 0x00_1F_11_11_11_1F_00;

/// Characters drawn 2 rows lower than the others.
const DESCENDERS: &str = "gpqy";

#[rustfmt::skip]
const GLYPHS: [(char, u64); 85] = [
    ('0', 0x0E11131519110E), ('1', 0x040C040404040E), ('2', 0x0E11010204081F),
    ('3', 0x1F02040201110E), ('4', 0x02060A121F0202), ('5', 0x1F101E0101110E),
    ('6', 0x0608101E11110E), ('7', 0x1F010204080808), ('8', 0x0E11110E11110E),
    ('9', 0x0E11110F01020C), ('A', 0x0E1111111F1111), ('B', 0x1E11111E11111E),
    ('C', 0x0E11101010110E), ('D', 0x1C12111111121C), ('E', 0x1F10101E10101F),
    ('F', 0x1F10101E101010), ('G', 0x0E11101711110F), ('H', 0x1111111F111111),
    ('I', 0x0E04040404040E), ('J', 0x0702020202120C), ('K', 0x11121418141211),
    ('L', 0x1010101010101F), ('M', 0x111B1515111111), ('N', 0x11111915131111),
    ('O', 0x0E11111111110E), ('P', 0x1E11111E101010), ('Q', 0x0E11111115120D),
    ('R', 0x1E11111E141211), ('S', 0x0F10100E01011E), ('T', 0x1F040404040404),
    ('U', 0x1111111111110E), ('V', 0x11111111110A04), ('W', 0x1111111515150A),
    ('X', 0x11110A040A1111), ('Y', 0x1111110A040404), ('Z', 0x1F01020408101F),
    ('a', 0x00000E010F110F), ('b', 0x1010161911111E), ('c', 0x00000E1010110E),
    ('d', 0x01010D1311110F), ('e', 0x00000E111F100E), ('f', 0x0609081C080808),
    ('g', 0x0F1111110F010E), ('h', 0x10101619111111), ('i', 0x04000C0404040E),
    ('j', 0x0200060202120C), ('k', 0x10101214181412), ('l', 0x0C04040404040E),
    ('m', 0x00001A15151111), ('n', 0x00001619111111), ('o', 0x00000E1111110E),
    ('p', 0x1E1111111E1010), ('q', 0x0F1111110F0101), ('r', 0x00001619101010),
    ('s', 0x00000E100E011E), ('t', 0x08081C08080906), ('u', 0x0000111111130D),
    ('v', 0x00001111110A04), ('w', 0x0000111115150A), ('x', 0x0000110A040A11),
    ('y', 0x111111110F010E), ('z', 0x00001F0204081F), (' ', 0x00000000000000),
    ('.', 0x00000000000C0C), (',', 0x000000000C0408), ('-', 0x0000001F000000),
    ('+', 0x0004041F040400), ('(', 0x02040808080402), (')', 0x08040202020408),
    ('[', 0x0E08080808080E), (']', 0x0E02020202020E), ('/', 0x00010204081000),
    ('%', 0x18190204081303), ('=', 0x00001F001F0000), (':', 0x000C0C000C0C00),
    ('_', 0x0000000000001F), ('λ', 0x1804040A0A1111), ('µ', 0x00001111131D10),
    ('*', 0x00150E1F0E1500), ('<', 0x02040810080402), ('>', 0x08040201020408),
    ('^', 0x040A1100000000), ('\'', 0x04040800000000), ('!', 0x04040404040004),
    ('μ', 0x00001111131D10),
];

/// The rows of the glyph of `c`, top row first ([`FALLBACK`] if missing).
pub(crate) fn glyph(c: char) -> [u8; GLYPH_H] {
    let bits = GLYPHS
        .iter()
        .find(|(g, _)| *g == c)
        .map_or(FALLBACK, |(_, bits)| *bits);
    std::array::from_fn(|row| (bits >> (8 * (GLYPH_H - 1 - row))) as u8 & 0x1F)
}

/// Width in pixels of `text` drawn at `scale` (no trailing spacing).
pub(crate) fn text_width(text: &str, scale: usize) -> usize {
    (text.chars().count() * ADVANCE).saturating_sub(1) * scale
}

/// Calls `dot(x, y)` for the top-left corner of every lit `scale` × `scale`
/// block of `text` drawn with its top-left corner at (`x`, `y`), y down;
/// descenders reach `2 * scale` pixels below the 7-row cell.
pub(crate) fn for_each_dot(
    text: &str,
    x: i64,
    y: i64,
    scale: usize,
    mut dot: impl FnMut(i64, i64),
) {
    let s = scale as i64;
    for (i, c) in text.chars().enumerate() {
        let left = x + (i * ADVANCE) as i64 * s;
        let top = y + if DESCENDERS.contains(c) { 2 * s } else { 0 };
        for (row, bits) in glyph(c).into_iter().enumerate() {
            for col in 0..GLYPH_W {
                if bits & (0x10 >> col) != 0 {
                    dot(left + col as i64 * s, top + row as i64 * s);
                }
            }
        }
    }
}
