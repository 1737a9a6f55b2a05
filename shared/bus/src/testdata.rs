//! Deterministic test traffic: for every topic, message `k` as header and
//! payload bytes, so two processes (or a recording and its replay) can
//! check that what arrived is byte-identical to what was sent.

use crate::topics::{Sizing, TopicDesc};

fn splitmix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

fn bytes(seed: u64, n: usize) -> Vec<u8> {
    (0..n.div_ceil(8))
        .flat_map(|i| splitmix(seed ^ (i as u64).wrapping_mul(0xA24B_AED4_963E_E407)).to_le_bytes())
        .take(n)
        .collect()
}

/// Slice length of test message `k` of a topic whose longest slice is
/// `max_len`: varied, with the maximum every fifth message.
pub fn pattern_len(k: u64, max_len: usize) -> usize {
    if max_len == 0 {
        0
    } else if k % 5 == 4 {
        max_len
    } else {
        (k as usize * 37 + 1) % (max_len + 1)
    }
}

/// Test message `k` of topic `t` for a bench of `sizing`: (header bytes, payload bytes).
pub fn pattern(t: &TopicDesc, k: u64, max_len: usize) -> (Vec<u8>, Vec<u8>) {
    let seed = ((t.id as u64) << 48) ^ k;
    let header = bytes(splitmix(seed), t.header_size);
    let payload = if t.element_size == 0 {
        Vec::new()
    } else {
        bytes(splitmix(!seed), pattern_len(k, max_len) * t.element_size)
    };
    (header, payload)
}

/// The longest slice of topic `id` for a bench of `sizing` (0 for fixed messages).
pub fn max_len(id: u16, sizing: &Sizing) -> usize {
    use crate::topics::*;
    macro_rules! pick {
        ($($t:ty),*) => {$(
            if id == <$t as Topic>::ID { return <$t as SliceTopic>::max_len(sizing); }
        )*};
    }
    pick!(
        DmFlat,
        DmControl,
        DmProbe,
        DmUser,
        DmApplied,
        PdSamples,
        Frame,
        Estimate,
        EstimatePlan,
        PdSpectrum,
        LoopSpectrum
    );
    0
}
