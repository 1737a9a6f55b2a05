//! Format tests for `efc_bus::recording`: round trip, exact layout,
//! truncation at every byte, corruption of every byte, validation and errors.

use efc_bus::recording::{
    FORMAT_VERSION, MAGIC, MAX_RECORD_BYTES, RECORD_MAGIC, Record, RecordingError, RecordingHeader,
    RecordingReader, RecordingWriter, TopicInfo, create_file, open_file,
};
use std::io::{self, Read, Write};

/// Three topics: no slice (element 0), element 8, element 4.
fn header3() -> RecordingHeader {
    RecordingHeader {
        schema_version: 0x0102_0304,
        start_unix_ns: 1_712_345_678_901_234_567,
        instance: "hcst-t/wfs-0".into(),
        topics: vec![
            TopicInfo {
                id: 10,
                name: "wfs/status".into(),
                type_name: "WfsStatus".into(),
                header_size: 24,
                element_size: 0,
            },
            TopicInfo {
                id: 20,
                name: "dm/command".into(),
                type_name: "DmCommand".into(),
                header_size: 16,
                element_size: 8,
            },
            TopicInfo {
                id: 7,
                name: "camera/frame".into(),
                type_name: "Frame".into(),
                header_size: 40,
                element_size: 4,
            },
        ],
    }
}

/// Deterministic xorshift64 generator.
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }
    fn bytes(&mut self, n: usize) -> Vec<u8> {
        (0..n).map(|_| self.next() as u8).collect()
    }
}

/// Length of the encoded file header, computed from the documented layout.
fn expected_header_len(h: &RecordingHeader) -> usize {
    let mut n = 8 + 4 + 4 + 8 + 2 + h.instance.len() + 2;
    for t in &h.topics {
        n += 2 + 2 + t.name.len() + 2 + t.type_name.len() + 4 + 4;
    }
    n + 4
}

/// Writes `n` records of varied sizes; returns the bytes, the header length
/// and the expected records (with the offsets the writer reported).
fn build(n: usize, seed: u64) -> (Vec<u8>, u64, Vec<Record>) {
    let h = header3();
    let mut w = RecordingWriter::new(Vec::new(), &h).unwrap();
    let header_len = w.bytes_written();
    let mut rng = Rng(seed);
    let mut seqs = [0u64; 3];
    let mut t_ns = 0u64;
    let mut expected = Vec::new();
    for _ in 0..n {
        let k = (rng.next() % 3) as usize;
        let topic = &h.topics[k];
        let elements = (rng.next() % 40) as usize;
        let payload_len = elements * topic.element_size as usize;
        let header = rng.bytes(topic.header_size as usize);
        let payload = rng.bytes(payload_len);
        t_ns += rng.next() % 1_000_000;
        let offset = w.bytes_written();
        let seq = w.write(topic.id, t_ns, &header, &payload).unwrap();
        assert_eq!(seq, seqs[k], "writer assigns per-topic seqs from 0");
        seqs[k] += 1;
        expected.push(Record {
            topic: topic.id,
            seq,
            t_ns,
            header,
            payload,
            offset,
        });
    }
    let total = w.bytes_written();
    let bytes = w.into_inner().unwrap();
    assert_eq!(bytes.len() as u64, total);
    (bytes, header_len, expected)
}

/// Encoded size of a record.
fn record_len(r: &Record) -> u64 {
    (32 + r.header.len() + r.payload.len() + 4) as u64
}

#[test]
fn round_trip_100_records() {
    let (bytes, header_len, expected) = build(100, 0x9E37_79B9_7F4A_7C15);
    let h = header3();
    assert_eq!(header_len as usize, expected_header_len(&h));
    assert_eq!(expected[0].offset, header_len);
    // All three topics, with and without payloads, actually occur.
    for t in &h.topics {
        assert!(expected.iter().filter(|r| r.topic == t.id).count() > 10);
    }
    assert!(
        expected
            .iter()
            .any(|r| r.payload.is_empty() && r.topic != 10)
    );
    assert!(expected.iter().any(|r| r.payload.len() > 100));

    let reader = RecordingReader::new(&bytes[..]).unwrap();
    assert_eq!(reader.header(), &h);
    let (records, error) = reader.read_all();
    assert!(error.is_none(), "{error:?}");
    assert_eq!(records, expected);

    // Offsets: first = header length, then strictly increasing and contiguous.
    assert_eq!(records[0].offset, header_len);
    for pair in records.windows(2) {
        assert!(pair[1].offset > pair[0].offset);
        assert_eq!(pair[1].offset, pair[0].offset + record_len(&pair[0]));
    }
    let last = records.last().unwrap();
    assert_eq!(last.offset + record_len(last), bytes.len() as u64);

    // Per-topic seqs are 0, 1, 2, ... in file order.
    for t in &h.topics {
        let seqs: Vec<u64> = records
            .iter()
            .filter(|r| r.topic == t.id)
            .map(|r| r.seq)
            .collect();
        assert_eq!(seqs, (0..seqs.len() as u64).collect::<Vec<_>>());
    }

    // Re-writing the records read gives the identical file.
    let mut w = RecordingWriter::new(Vec::new(), &h).unwrap();
    for r in &records {
        assert_eq!(
            w.write(r.topic, r.t_ns, &r.header, &r.payload).unwrap(),
            r.seq
        );
    }
    assert_eq!(w.into_inner().unwrap(), bytes);

    // The iterator yields the same.
    let via_iter: Vec<Record> = RecordingReader::new(&bytes[..])
        .unwrap()
        .map(|r| r.unwrap())
        .collect();
    assert_eq!(via_iter, expected);
}

#[test]
fn layout_matches_documentation() {
    let (bytes, header_len, expected) = build(3, 42);
    let h = header3();
    let hl = header_len as usize;
    assert_eq!(&bytes[..8], &MAGIC);
    assert_eq!(&bytes[..8], b"EFCREC01");
    assert_eq!(bytes[8..12], FORMAT_VERSION.to_le_bytes());
    assert_eq!(FORMAT_VERSION, 1);
    assert_eq!(bytes[12..16], h.schema_version.to_le_bytes());
    assert_eq!(bytes[16..24], h.start_unix_ns.to_le_bytes());
    assert_eq!(bytes[24..26], (h.instance.len() as u16).to_le_bytes());
    let mut p = 26 + h.instance.len();
    assert_eq!(&bytes[26..p], h.instance.as_bytes());
    assert_eq!(bytes[p..p + 2], 3u16.to_le_bytes());
    p += 2;
    for t in &h.topics {
        assert_eq!(bytes[p..p + 2], t.id.to_le_bytes());
        assert_eq!(bytes[p + 2..p + 4], (t.name.len() as u16).to_le_bytes());
        p += 4;
        assert_eq!(&bytes[p..p + t.name.len()], t.name.as_bytes());
        p += t.name.len();
        assert_eq!(bytes[p..p + 2], (t.type_name.len() as u16).to_le_bytes());
        p += 2;
        assert_eq!(&bytes[p..p + t.type_name.len()], t.type_name.as_bytes());
        p += t.type_name.len();
        assert_eq!(bytes[p..p + 4], t.header_size.to_le_bytes());
        assert_eq!(bytes[p + 4..p + 8], t.element_size.to_le_bytes());
        p += 8;
    }
    assert_eq!(p + 4, hl);
    assert_eq!(bytes[p..hl], crc32fast::hash(&bytes[..p]).to_le_bytes());

    let r = &expected[0];
    let o = r.offset as usize;
    assert_eq!(o, hl);
    assert_eq!(bytes[o..o + 4], RECORD_MAGIC.to_le_bytes());
    assert_eq!(&bytes[o..o + 4], b"ECER");
    assert_eq!(bytes[o + 4..o + 6], r.topic.to_le_bytes());
    assert_eq!(bytes[o + 6..o + 8], [0, 0]);
    assert_eq!(bytes[o + 8..o + 16], r.seq.to_le_bytes());
    assert_eq!(bytes[o + 16..o + 24], r.t_ns.to_le_bytes());
    assert_eq!(bytes[o + 24..o + 28], (r.header.len() as u32).to_le_bytes());
    assert_eq!(
        bytes[o + 28..o + 32],
        (r.payload.len() as u32).to_le_bytes()
    );
    let hb = o + 32;
    let pb = hb + r.header.len();
    let end = pb + r.payload.len();
    assert_eq!(&bytes[hb..pb], &r.header[..]);
    assert_eq!(&bytes[pb..end], &r.payload[..]);
    assert_eq!(
        bytes[end..end + 4],
        crc32fast::hash(&bytes[o + 4..end]).to_le_bytes()
    );
    assert_eq!((end + 4) as u64, expected[1].offset);
}

#[test]
fn truncation_at_every_byte() {
    let (bytes, header_len, expected) = build(5, 7);
    assert!(expected.iter().any(|r| !r.payload.is_empty()));
    let mut boundaries: Vec<u64> = expected.iter().map(|r| r.offset).collect();
    boundaries.push(bytes.len() as u64);

    for cut in 0..=bytes.len() {
        let data = &bytes[..cut];
        let cut = cut as u64;
        if cut < header_len {
            match RecordingReader::new(data) {
                Err(e @ RecordingError::Truncated { .. }) => {
                    assert!(e.offset() <= cut, "cut {cut}: {e}");
                }
                other => panic!("cut {cut} inside the file header: {other:?}"),
            }
            continue;
        }
        let reader = RecordingReader::new(data).unwrap();
        let (records, error) = reader.read_all();
        // Number of records that end at or before the cut.
        let complete = boundaries[1..].iter().filter(|&&b| b <= cut).count();
        assert_eq!(records.len(), complete, "cut {cut}");
        assert_eq!(&records[..], &expected[..complete], "cut {cut}");
        if boundaries.contains(&cut) {
            assert!(error.is_none(), "cut {cut} at a boundary: {error:?}");
        } else {
            match error {
                Some(e @ RecordingError::Truncated { .. }) => {
                    assert_eq!(e.offset(), expected[complete].offset, "cut {cut}: {e}");
                }
                other => panic!("cut {cut} inside record {complete}: {other:?}"),
            }
        }
    }
}

#[test]
fn short_magic_is_truncated_not_clean_eof() {
    let (bytes, _, expected) = build(2, 3);
    let end = bytes.len();
    for extra in 1..4 {
        let mut data = bytes.clone();
        data.extend_from_slice(&RECORD_MAGIC.to_le_bytes()[..extra]);
        let (records, error) = RecordingReader::new(&data[..]).unwrap().read_all();
        assert_eq!(records, expected);
        match error {
            Some(RecordingError::Truncated { offset, what }) => {
                assert_eq!(offset, end as u64);
                assert!(what.contains("magic"), "{what}");
            }
            other => panic!("{other:?}"),
        }
    }
}

#[test]
fn flipped_payload_byte_is_record_checksum() {
    let (bytes, _, expected) = build(5, 11);
    let (i, r) = expected
        .iter()
        .enumerate()
        .skip(1)
        .find(|(_, r)| !r.payload.is_empty())
        .expect("a record with a payload after the first");
    let mut data = bytes.clone();
    let at = r.offset as usize + 32 + r.header.len() + r.payload.len() / 2;
    data[at] ^= 0x40;
    let (records, error) = RecordingReader::new(&data[..]).unwrap().read_all();
    assert_eq!(&records[..], &expected[..i]);
    match error {
        Some(RecordingError::RecordChecksum { offset, topic }) => {
            assert_eq!(offset, r.offset);
            assert_eq!(topic, r.topic);
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn flipping_any_record_byte_is_detected_at_that_record() {
    let (bytes, header_len, expected) = build(5, 13);
    for at in header_len as usize..bytes.len() {
        let i = expected
            .iter()
            .rposition(|r| r.offset as usize <= at)
            .unwrap();
        for mask in [0x01u8, 0xFF] {
            let mut data = bytes.clone();
            data[at] ^= mask;
            let mut reader = RecordingReader::new(&data[..]).unwrap();
            let mut records = Vec::new();
            let error = loop {
                match reader.next_record() {
                    Some(Ok(r)) => records.push(r),
                    Some(Err(e)) => break e,
                    None => panic!("byte {at} ^ {mask:#x} not detected"),
                }
            };
            assert!(reader.next_record().is_none(), "None after an error");
            assert_eq!(&records[..], &expected[..i], "byte {at}");
            assert_eq!(error.offset(), expected[i].offset, "byte {at}: {error}");
            let rel = at - expected[i].offset as usize;
            if (6..24).contains(&rel) || rel >= 32 {
                // Flags, seq, t_ns, user header, payload or CRC: magic, topic
                // and lengths intact, so it is the checksum.
                assert!(
                    matches!(error, RecordingError::RecordChecksum { .. }),
                    "byte {at}: {error}"
                );
            }
        }
    }
}

#[test]
fn flipping_any_file_header_byte_is_detected() {
    let (bytes, header_len, _) = build(5, 17);
    let h = header3();
    // Offsets of the u16 length/count fields, from the documented layout.
    let mut length_fields = vec![24usize];
    let mut p = 26 + h.instance.len();
    length_fields.push(p);
    p += 2;
    for t in &h.topics {
        length_fields.push(p + 2);
        p += 4 + t.name.len();
        length_fields.push(p);
        p += 2 + t.type_name.len() + 8;
    }
    for at in 0..header_len as usize {
        for mask in [0x01u8, 0x80, 0xFF] {
            let mut data = bytes.clone();
            data[at] ^= mask;
            let err = RecordingReader::new(&data[..]).unwrap_err();
            let in_length = length_fields.iter().any(|&f| at == f || at == f + 1);
            match err {
                RecordingError::BadMagic { offset: 0 } if at < 8 => {}
                RecordingError::UnsupportedVersion { offset: 8, found }
                    if (8..12).contains(&at) =>
                {
                    assert_ne!(found, FORMAT_VERSION);
                }
                RecordingError::HeaderChecksum { offset: 0 } if at >= 12 => {}
                RecordingError::Truncated { .. } | RecordingError::InvalidHeader { .. }
                    if in_length => {}
                other => panic!("byte {at} ^ {mask:#x}: {other:?}"),
            }
        }
    }
}

#[test]
fn writer_rejects_bad_records_without_writing() {
    let h = header3();
    let mut w = RecordingWriter::new(Vec::new(), &h).unwrap();
    let at = w.bytes_written();

    match w.write(99, 0, &[0; 24], &[]) {
        Err(RecordingError::UnknownTopic { offset, topic }) => {
            assert_eq!((offset, topic), (at, 99));
        }
        other => panic!("{other:?}"),
    }
    match w.write(20, 0, &[0; 15], &[0; 8]) {
        Err(RecordingError::SizeMismatch { offset, topic, .. }) => {
            assert_eq!((offset, topic), (at, 20));
        }
        other => panic!("{other:?}"),
    }
    match w.write(20, 0, &[0; 16], &[0; 12]) {
        Err(RecordingError::SizeMismatch {
            offset,
            topic,
            reason,
        }) => {
            assert_eq!((offset, topic), (at, 20));
            assert!(reason.contains("multiple"), "{reason}");
        }
        other => panic!("{other:?}"),
    }
    match w.write(10, 0, &[0; 24], &[0; 4]) {
        Err(RecordingError::SizeMismatch { offset, topic, .. }) => {
            assert_eq!((offset, topic), (at, 10));
        }
        other => panic!("{other:?}"),
    }
    assert_eq!(w.bytes_written(), at, "nothing written by rejected records");

    // The rejected writes consumed no seq and left the stream clean.
    assert_eq!(w.write(20, 5, &[1; 16], &[2; 24]).unwrap(), 0);
    assert_eq!(w.write(10, 6, &[3; 24], &[]).unwrap(), 0);
    assert_eq!(w.write(7, 7, &[4; 40], &[5; 12]).unwrap(), 0);
    assert_eq!(w.write(20, 8, &[1; 16], &[]).unwrap(), 1);
    let bytes = w.into_inner().unwrap();
    let (records, error) = RecordingReader::new(&bytes[..]).unwrap().read_all();
    assert!(error.is_none());
    assert_eq!(records.len(), 4);
    assert_eq!(records[0].offset, at);
}

#[test]
fn writer_rejects_bad_headers() {
    let mut h = header3();
    h.topics[2].id = h.topics[0].id;
    assert!(matches!(
        RecordingWriter::new(Vec::new(), &h),
        Err(RecordingError::InvalidHeader { .. })
    ));

    let mut h = header3();
    h.instance = "x".repeat(256);
    match RecordingWriter::new(Vec::new(), &h) {
        Err(RecordingError::InvalidHeader { offset, .. }) => assert_eq!(offset, 24),
        other => panic!("{other:?}"),
    }
    h.instance = "x".repeat(255);
    assert!(RecordingWriter::new(Vec::new(), &h).is_ok());

    let mut h = header3();
    h.topics[1].type_name = "é".repeat(128); // 256 bytes
    assert!(matches!(
        RecordingWriter::new(Vec::new(), &h),
        Err(RecordingError::InvalidHeader { .. })
    ));

    let mut h = header3();
    h.topics[0].header_size = MAX_RECORD_BYTES + 1;
    assert!(matches!(
        RecordingWriter::new(Vec::new(), &h),
        Err(RecordingError::InvalidHeader { .. })
    ));
}

#[test]
fn reader_rejects_unknown_topic() {
    // Records written against the full table, read against a table that
    // lacks topic 7: everything is well-formed except the topic id.
    let full = header3();
    let mut w = RecordingWriter::new(Vec::new(), &full).unwrap();
    let full_header_len = w.bytes_written() as usize;
    w.write(20, 1, &[1; 16], &[2; 16]).unwrap();
    w.write(7, 2, &[3; 40], &[4; 8]).unwrap();
    let full_bytes = w.into_inner().unwrap();

    let mut partial = full.clone();
    partial.topics.retain(|t| t.id != 7);
    let short = RecordingWriter::new(Vec::new(), &partial)
        .unwrap()
        .into_inner()
        .unwrap();
    let mut data = short.clone();
    data.extend_from_slice(&full_bytes[full_header_len..]);

    let (records, error) = RecordingReader::new(&data[..]).unwrap().read_all();
    assert_eq!(records.len(), 1);
    assert_eq!(records[0].topic, 20);
    assert_eq!(records[0].offset, short.len() as u64);
    let second = short.len() as u64 + record_len(&records[0]);
    match error {
        Some(RecordingError::UnknownTopic { offset, topic }) => {
            assert_eq!((offset, topic), (second, 7));
        }
        other => panic!("{other:?}"),
    }
}

/// Counts the bytes it hands out.
struct Counting<R> {
    inner: R,
    count: u64,
}
impl<R: Read> Read for Counting<R> {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        let n = self.inner.read(buf)?;
        self.count += n as u64;
        Ok(n)
    }
}

#[test]
fn reader_rejects_huge_lengths_without_reading_them() {
    let (bytes, header_len, expected) = build(1, 19);
    let o = header_len as usize;
    // Patch the first record's header_len (at +24) or payload_len (at +28)
    // to huge values; behind the prefix come 1 MiB of filler, so reading the
    // body instead of rejecting it would show up as bytes consumed.
    let huge_payload = (MAX_RECORD_BYTES / 8 + 1) * 8; // multiple of 8 and 4
    for (field, value) in [(24usize, u32::MAX), (28, huge_payload), (28, u32::MAX)] {
        let mut prefix = bytes[..o + 32].to_vec();
        prefix[o + field..o + field + 4].copy_from_slice(&value.to_le_bytes());
        let mut src = Counting {
            inner: io::Cursor::new(prefix.clone()).chain(io::repeat(0xA5).take(1 << 20)),
            count: 0,
        };
        let (records, error) = RecordingReader::new(&mut src).unwrap().read_all();
        assert!(records.is_empty());
        match error {
            Some(RecordingError::SizeMismatch { offset, topic, .. }) => {
                assert_eq!(offset, header_len);
                assert_eq!(topic, expected[0].topic);
            }
            other => panic!("field {field} = {value}: {other:?}"),
        }
        assert_eq!(src.count, prefix.len() as u64, "no body bytes read");
    }
}

#[test]
fn bad_record_magic() {
    let (bytes, _, expected) = build(3, 23);
    let mut data = bytes.clone();
    data[expected[2].offset as usize] = b'X';
    let (records, error) = RecordingReader::new(&data[..]).unwrap().read_all();
    assert_eq!(&records[..], &expected[..2]);
    match error {
        Some(RecordingError::BadMagic { offset }) => assert_eq!(offset, expected[2].offset),
        other => panic!("{other:?}"),
    }
}

#[test]
fn unsupported_version() {
    let (mut bytes, _, _) = build(0, 1);
    bytes[8..12].copy_from_slice(&2u32.to_le_bytes());
    match RecordingReader::new(&bytes[..]) {
        Err(RecordingError::UnsupportedVersion { offset, found }) => {
            assert_eq!((offset, found), (8, 2));
        }
        other => panic!("{other:?}"),
    }
}

/// Hands out one byte per call and interrupts every other call.
struct Trickle<'a> {
    data: &'a [u8],
    interrupt: bool,
}
impl Read for Trickle<'_> {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        self.interrupt = !self.interrupt;
        if self.interrupt {
            return Err(io::ErrorKind::Interrupted.into());
        }
        if self.data.is_empty() || buf.is_empty() {
            return Ok(0);
        }
        buf[0] = self.data[0];
        self.data = &self.data[1..];
        Ok(1)
    }
}

#[test]
fn short_and_interrupted_reads_are_handled() {
    let (bytes, _, expected) = build(10, 29);
    let src = Trickle {
        data: &bytes,
        interrupt: false,
    };
    let (records, error) = RecordingReader::new(src).unwrap().read_all();
    assert!(error.is_none(), "{error:?}");
    assert_eq!(records, expected);
}

/// Fails after `ok` bytes.
struct FailAfter<'a> {
    data: &'a [u8],
    ok: usize,
}
impl Read for FailAfter<'_> {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        if self.ok == 0 {
            return Err(io::Error::other("disk on fire"));
        }
        let n = buf.len().min(self.ok).min(self.data.len());
        buf[..n].copy_from_slice(&self.data[..n]);
        self.data = &self.data[n..];
        self.ok -= n;
        Ok(n)
    }
}

#[test]
fn io_errors_carry_the_offset() {
    let (bytes, header_len, expected) = build(3, 31);
    let fail_at = expected[1].offset as usize + 10;
    let src = FailAfter {
        data: &bytes,
        ok: fail_at,
    };
    let (records, error) = RecordingReader::new(src).unwrap().read_all();
    assert_eq!(&records[..], &expected[..1]);
    match error {
        Some(e @ RecordingError::Io { .. }) => {
            assert_eq!(e.offset(), fail_at as u64);
            assert!(e.to_string().contains("disk on fire"));
        }
        other => panic!("{other:?}"),
    }

    let src = FailAfter {
        data: &bytes,
        ok: 5,
    };
    assert!(matches!(
        RecordingReader::new(src),
        Err(RecordingError::Io { offset: 5, .. })
    ));
    assert!(header_len > 5);
}

/// Accepts `room` bytes, then fails.
struct FullDisk {
    room: usize,
    data: Vec<u8>,
}
impl Write for FullDisk {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        if self.room == 0 {
            return Err(io::Error::other("no space left"));
        }
        let n = buf.len().min(self.room);
        self.data.extend_from_slice(&buf[..n]);
        self.room -= n;
        Ok(n)
    }
    fn flush(&mut self) -> io::Result<()> {
        Ok(())
    }
}

#[test]
fn writer_io_error_poisons_and_keeps_earlier_records() {
    let h = header3();
    let probe = RecordingWriter::new(Vec::new(), &h).unwrap();
    let header_len = probe.bytes_written() as usize;
    let mut w = RecordingWriter::new(
        FullDisk {
            room: header_len + 100,
            data: Vec::new(),
        },
        &h,
    )
    .unwrap();
    w.write(20, 1, &[1; 16], &[2; 8]).unwrap(); // 32 + 16 + 8 + 4 = 60 bytes
    let second = w.bytes_written();
    match w.write(20, 2, &[1; 16], &[2; 80]) {
        Err(RecordingError::Io { offset, .. }) => assert_eq!(offset, second),
        other => panic!("{other:?}"),
    }
    assert!(matches!(
        w.write(10, 3, &[0; 24], &[]),
        Err(RecordingError::Io { .. })
    ));
    let disk = w.into_inner().unwrap();
    let (records, error) = RecordingReader::new(&disk.data[..]).unwrap().read_all();
    assert_eq!(records.len(), 1);
    match error {
        Some(RecordingError::Truncated { offset, .. }) => assert_eq!(offset, second),
        other => panic!("{other:?}"),
    }
}

#[test]
fn display_strings_contain_the_offset() {
    let made = [
        RecordingError::Io {
            offset: 123_456_789,
            source: io::Error::other("x"),
        },
        RecordingError::Truncated {
            offset: 123_456_789,
            what: "record payload",
        },
        RecordingError::BadMagic {
            offset: 123_456_789,
        },
        RecordingError::UnsupportedVersion {
            offset: 123_456_789,
            found: 9,
        },
        RecordingError::HeaderChecksum {
            offset: 123_456_789,
        },
        RecordingError::RecordChecksum {
            offset: 123_456_789,
            topic: 3,
        },
        RecordingError::UnknownTopic {
            offset: 123_456_789,
            topic: 3,
        },
        RecordingError::SizeMismatch {
            offset: 123_456_789,
            topic: 3,
            reason: "r".into(),
        },
        RecordingError::InvalidHeader {
            offset: 123_456_789,
            reason: "r".into(),
        },
    ];
    for e in &made {
        assert_eq!(e.offset(), 123_456_789);
        assert!(e.to_string().contains("123456789"), "{e}");
    }
    assert_eq!(
        made[1].to_string(),
        "recording truncated at byte 123456789 while reading record payload"
    );
    assert_eq!(made[0].to_string(), "I/O error at byte 123456789: x");

    // And errors from real files.
    let (bytes, _, expected) = build(4, 37);
    let cut = expected[3].offset as usize + 5;
    let (_, error) = RecordingReader::new(&bytes[..cut]).unwrap().read_all();
    let e = error.unwrap();
    assert_eq!(e.offset(), expected[3].offset);
    assert!(
        e.to_string().contains(&expected[3].offset.to_string()),
        "{e}"
    );
}

#[test]
fn file_round_trip() {
    let path = std::env::temp_dir().join(format!(
        "efc-recording-test-{}-{:?}.efcrec",
        std::process::id(),
        std::thread::current().id()
    ));
    let (bytes, _, expected) = build(20, 41);
    let h = header3();
    let mut w = create_file(&path, &h).unwrap();
    for r in &expected {
        w.write(r.topic, r.t_ns, &r.header, &r.payload).unwrap();
    }
    w.flush().unwrap();
    drop(w.into_inner().unwrap());
    assert_eq!(std::fs::read(&path).unwrap(), bytes);
    let reader = open_file(&path).unwrap();
    assert_eq!(reader.header(), &h);
    let (records, error) = reader.read_all();
    std::fs::remove_file(&path).unwrap();
    assert!(error.is_none());
    assert_eq!(records, expected);

    assert!(matches!(
        open_file(&path),
        Err(RecordingError::Io { offset: 0, .. })
    ));
}
