//! # Recording: bus traffic in a file, replayable byte-identically
//!
//! One file per recorded instance holds every message of several topics
//! (a fixed-size *user header* byte blob plus a *payload* byte blob), each
//! with its receive time, so it can be replayed byte-identically. The format
//! is plain bytes over [`std::io::Read`] / [`std::io::Write`]; it knows nothing
//! about the bus transport and treats headers and payloads as opaque bytes.
//!
//! ## Layout
//!
//! All integers are little-endian.
//!
//! File header:
//!
//! | field | size |
//! |---|---|
//! | magic `b"EFCREC01"` ([`MAGIC`]) | 8 bytes |
//! | format_version = 1 ([`FORMAT_VERSION`]) | u32 |
//! | schema_version (the bus message schema version; opaque here) | u32 |
//! | start_unix_ns | u64 |
//! | instance name length, then that many UTF-8 bytes (max 255 bytes) | u16 + bytes |
//! | topic count, then for each topic: | u16 |
//! | &nbsp;&nbsp;id | u16 |
//! | &nbsp;&nbsp;name length + UTF-8 name (max 255 bytes) | u16 + bytes |
//! | &nbsp;&nbsp;type-name length + UTF-8 type name (max 255 bytes) | u16 + bytes |
//! | &nbsp;&nbsp;header_size (bytes of the user header of every message) | u32 |
//! | &nbsp;&nbsp;element_size (bytes of one payload slice element; 0 for fixed-size messages without a slice) | u32 |
//! | CRC32 (crc32fast, IEEE) of all header bytes before it, from the magic on | u32 |
//!
//! Records, repeated until EOF:
//!
//! | field | size |
//! |---|---|
//! | record magic `0x5245_4345` ([`RECORD_MAGIC`], bytes `"ECER"`) | u32 |
//! | topic id | u16 |
//! | flags (0; reserved, ignored by readers) | u16 |
//! | record seq: per-topic counter assigned by the writer, starting at 0 (lets a reader detect gaps) | u64 |
//! | t_ns: receive time in ns relative to start_unix_ns | u64 |
//! | header_len | u32 |
//! | payload_len | u32 |
//! | header bytes | header_len bytes |
//! | payload bytes | payload_len bytes |
//! | CRC32 of the record bytes from the topic id through the last payload byte (everything except the record magic and the CRC itself) | u32 |
//!
//! A clean EOF exactly at a record boundary ends the file. EOF anywhere else
//! is [`RecordingError::Truncated`].
//!
//! ## Validity rules
//!
//! * Topic ids are unique; names are at most 255 bytes of UTF-8;
//!   `header_size` and `element_size` are at most [`MAX_RECORD_BYTES`].
//! * A record's topic must be in the topic table ([`RecordingError::UnknownTopic`]);
//!   its `header_len` must equal the topic's `header_size`, and its
//!   `payload_len` must be a multiple of the topic's `element_size` (zero when
//!   `element_size` is 0); neither may exceed [`MAX_RECORD_BYTES`]
//!   ([`RecordingError::SizeMismatch`]). These checks happen before the
//!   record body is read, so a corrupt length never causes a large allocation.
//!
//! ## Errors and offsets
//!
//! Every error carries a byte offset ([`RecordingError::offset`]). Errors
//! about a record (truncation, bad record magic, checksum, unknown topic, size
//! mismatch) carry the offset of the start of that record (its record magic);
//! a file-header checksum error carries 0 (the start of the checksummed
//! bytes); other file-header errors carry the offset of the offending field;
//! I/O errors carry the number of bytes successfully read or written before
//! the failure. The reader never panics on bad input, and
//! [`RecordingReader::read_all`] returns every good record before the first
//! bad point.
//!
//! ```
//! use efc_bus::recording::{RecordingHeader, RecordingReader, RecordingWriter, TopicInfo};
//!
//! let header = RecordingHeader {
//!     schema_version: 3,
//!     start_unix_ns: 1_700_000_000_000_000_000,
//!     instance: "bench-a".into(),
//!     topics: vec![TopicInfo {
//!         id: 1,
//!         name: "dm/command".into(),
//!         type_name: "DmCommand".into(),
//!         header_size: 8,
//!         element_size: 8,
//!     }],
//! };
//! let mut w = RecordingWriter::new(Vec::new(), &header).unwrap();
//! assert_eq!(w.write(1, 1_000, &[0; 8], &[1; 16]).unwrap(), 0);
//! assert_eq!(w.write(1, 2_000, &[0; 8], &[2; 24]).unwrap(), 1);
//! let bytes = w.into_inner().unwrap();
//!
//! let r = RecordingReader::new(&bytes[..]).unwrap();
//! assert_eq!(r.header(), &header);
//! let (records, error) = r.read_all();
//! assert!(error.is_none());
//! assert_eq!(records[1].payload, vec![2; 24]);
//! ```
#![deny(missing_docs)]

use std::collections::HashMap;
use std::io::{self, Read, Write};
use std::path::Path;

/// File magic: the first 8 bytes of every recording.
pub const MAGIC: [u8; 8] = *b"EFCREC01";

/// Magic that starts every record (written little-endian: bytes `"ECER"`).
pub const RECORD_MAGIC: u32 = 0x5245_4345;

/// Version of the file format described in the module documentation.
pub const FORMAT_VERSION: u32 = 1;

/// Largest allowed user header or payload of one record, and largest allowed
/// `header_size` / `element_size` of a topic: 64 MiB.
pub const MAX_RECORD_BYTES: u32 = 64 * 1024 * 1024;

/// Largest allowed instance, topic or type name, in bytes of UTF-8.
const MAX_NAME_BYTES: usize = 255;

/// Bytes of a record before its user header: magic, topic, flags, seq, t_ns,
/// header_len, payload_len.
const RECORD_PREFIX_BYTES: usize = 4 + 2 + 2 + 8 + 8 + 4 + 4;

/// Upper bound of what is allocated for a record body before its bytes have
/// actually been read (larger bodies grow as data arrives).
const INITIAL_BODY_CAPACITY: usize = 1024 * 1024;

/// One recorded topic.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TopicInfo {
    /// Topic id used by the records of this topic; unique within a recording.
    pub id: u16,
    /// Topic (service) name, at most 255 bytes of UTF-8.
    pub name: String,
    /// Message type name, at most 255 bytes of UTF-8.
    pub type_name: String,
    /// Size in bytes of the user header of every message of this topic.
    pub header_size: u32,
    /// Size in bytes of one payload slice element; 0 for fixed-size messages
    /// without a slice (their payload is empty).
    pub element_size: u32,
}

/// The file header of a recording.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RecordingHeader {
    /// Version of the bus message schema the payloads follow (opaque here).
    pub schema_version: u32,
    /// Start of the recording, in ns since the Unix epoch; record times are
    /// relative to it.
    pub start_unix_ns: u64,
    /// Name of the recorded instance, at most 255 bytes of UTF-8.
    pub instance: String,
    /// The recorded topics (ids unique).
    pub topics: Vec<TopicInfo>,
}

/// One recorded message.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Record {
    /// Topic id (see [`TopicInfo::id`]).
    pub topic: u16,
    /// Per-topic sequence number assigned by the writer, starting at 0.
    pub seq: u64,
    /// Receive time in ns relative to [`RecordingHeader::start_unix_ns`].
    pub t_ns: u64,
    /// The user header bytes.
    pub header: Vec<u8>,
    /// The payload bytes.
    pub payload: Vec<u8>,
    /// byte offset of the record in the file
    pub offset: u64,
}

/// Why a recording could not be written or read. Every variant carries the
/// byte offset of the problem (see the module documentation).
#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    /// The underlying reader or writer failed.
    #[error("I/O error at byte {offset}: {source}")]
    Io {
        /// Bytes successfully read or written before the failure.
        offset: u64,
        /// The underlying error.
        source: io::Error,
    },
    /// The input ended inside the file header or inside a record.
    #[error("recording truncated at byte {offset} while reading {what}")]
    Truncated {
        /// Start of the incomplete record, or of the incomplete file-header field.
        offset: u64,
        /// What was being read.
        what: &'static str,
    },
    /// The file magic or a record magic is wrong.
    #[error("bad magic at byte {offset}: not a recording or not at a record boundary")]
    BadMagic {
        /// Start of the file (0) or of the record.
        offset: u64,
    },
    /// The file has a format version this code cannot read.
    #[error(
        "unsupported recording format version {found} at byte {offset} (supported: {FORMAT_VERSION})"
    )]
    UnsupportedVersion {
        /// Offset of the version field.
        offset: u64,
        /// The version found.
        found: u32,
    },
    /// The file header does not match its CRC.
    #[error("recording file header checksum mismatch (header starting at byte {offset})")]
    HeaderChecksum {
        /// Start of the checksummed header bytes (0).
        offset: u64,
    },
    /// A record does not match its CRC.
    #[error("record checksum mismatch at byte {offset} (topic {topic})")]
    RecordChecksum {
        /// Start of the record.
        offset: u64,
        /// Topic id stated by the record.
        topic: u16,
    },
    /// A record names a topic that is not in the topic table.
    #[error("record at byte {offset} names unknown topic {topic}")]
    UnknownTopic {
        /// Start of the record.
        offset: u64,
        /// The unknown topic id.
        topic: u16,
    },
    /// A record's header or payload length does not fit its topic.
    #[error("record at byte {offset} of topic {topic} has a bad size: {reason}")]
    SizeMismatch {
        /// Start of the record.
        offset: u64,
        /// Topic id of the record.
        topic: u16,
        /// What is wrong.
        reason: String,
    },
    /// The file header is malformed (bad UTF-8, duplicate topic id, name too
    /// long, ...).
    #[error("invalid recording header at byte {offset}: {reason}")]
    InvalidHeader {
        /// Offset of the offending field.
        offset: u64,
        /// What is wrong.
        reason: String,
    },
}

impl RecordingError {
    /// Byte offset in the file where the problem is.
    pub fn offset(&self) -> u64 {
        match self {
            RecordingError::Io { offset, .. }
            | RecordingError::Truncated { offset, .. }
            | RecordingError::BadMagic { offset }
            | RecordingError::UnsupportedVersion { offset, .. }
            | RecordingError::HeaderChecksum { offset }
            | RecordingError::RecordChecksum { offset, .. }
            | RecordingError::UnknownTopic { offset, .. }
            | RecordingError::SizeMismatch { offset, .. }
            | RecordingError::InvalidHeader { offset, .. } => *offset,
        }
    }
}

/// Checks a record's user header and payload lengths against its topic;
/// `Err` holds the reason for [`RecordingError::SizeMismatch`].
fn check_sizes(topic: &TopicInfo, header_len: u64, payload_len: u64) -> Result<(), String> {
    let max = u64::from(MAX_RECORD_BYTES);
    if header_len > max {
        return Err(format!(
            "user header of {header_len} bytes exceeds the maximum of {max} bytes"
        ));
    }
    if payload_len > max {
        return Err(format!(
            "payload of {payload_len} bytes exceeds the maximum of {max} bytes"
        ));
    }
    if header_len != u64::from(topic.header_size) {
        return Err(format!(
            "user header is {header_len} bytes, topic `{}` declares {}",
            topic.name, topic.header_size
        ));
    }
    let element = u64::from(topic.element_size);
    if element == 0 {
        if payload_len != 0 {
            return Err(format!(
                "payload is {payload_len} bytes, but topic `{}` has no slice (element_size 0)",
                topic.name
            ));
        }
    } else if !payload_len.is_multiple_of(element) {
        return Err(format!(
            "payload of {payload_len} bytes is not a multiple of the element size {element} of topic `{}`",
            topic.name
        ));
    }
    Ok(())
}

/// Maps topic ids to their index in the topic table (ids are unique once the
/// header has been validated).
fn topic_index(header: &RecordingHeader) -> HashMap<u16, usize> {
    header
        .topics
        .iter()
        .enumerate()
        .map(|(i, t)| (t.id, i))
        .collect()
}

// ---------------------------------------------------------------------------
// Reading
// ---------------------------------------------------------------------------

/// A reader that counts the bytes it has consumed.
#[derive(Debug)]
struct Source<R> {
    inner: R,
    pos: u64,
}

impl<R: Read> Source<R> {
    /// Reads until `buf` is full or EOF; returns the number of bytes read.
    fn fill(&mut self, buf: &mut [u8]) -> Result<usize, RecordingError> {
        let mut n = 0;
        while n < buf.len() {
            match self.inner.read(&mut buf[n..]) {
                Ok(0) => break,
                Ok(k) => {
                    // A misbehaving reader may claim more than it was given.
                    let k = k.min(buf.len() - n);
                    n += k;
                    self.pos += k as u64;
                }
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                Err(source) => {
                    return Err(RecordingError::Io {
                        offset: self.pos,
                        source,
                    });
                }
            }
        }
        Ok(n)
    }

    /// Fills `buf` completely; EOF before that is `Truncated { offset: unit, what }`.
    fn exact(
        &mut self,
        buf: &mut [u8],
        unit: u64,
        what: &'static str,
    ) -> Result<(), RecordingError> {
        if self.fill(buf)? < buf.len() {
            return Err(RecordingError::Truncated { offset: unit, what });
        }
        Ok(())
    }

    /// Reads exactly `len` bytes into a new vector that grows as data
    /// arrives, so a truncated input never causes a large allocation.
    fn vec(
        &mut self,
        len: usize,
        unit: u64,
        what: &'static str,
    ) -> Result<Vec<u8>, RecordingError> {
        let mut v = Vec::with_capacity(len.min(INITIAL_BODY_CAPACITY));
        let res = (&mut self.inner).take(len as u64).read_to_end(&mut v);
        self.pos += v.len() as u64;
        match res {
            Err(source) => Err(RecordingError::Io {
                offset: self.pos,
                source,
            }),
            Ok(_) if v.len() < len => Err(RecordingError::Truncated { offset: unit, what }),
            Ok(_) => Ok(v),
        }
    }
}

/// Reads file-header fields, feeding every byte into the header CRC.
struct HeaderParser<'a, R> {
    src: &'a mut Source<R>,
    crc: crc32fast::Hasher,
}

impl<R: Read> HeaderParser<'_, R> {
    /// Reads `N` bytes; returns their offset and the bytes.
    fn array<const N: usize>(
        &mut self,
        what: &'static str,
    ) -> Result<(u64, [u8; N]), RecordingError> {
        let at = self.src.pos;
        let mut b = [0u8; N];
        self.src.exact(&mut b, at, what)?;
        self.crc.update(&b);
        Ok((at, b))
    }

    fn u16(&mut self, what: &'static str) -> Result<(u64, u16), RecordingError> {
        let (at, b) = self.array(what)?;
        Ok((at, u16::from_le_bytes(b)))
    }

    fn u32(&mut self, what: &'static str) -> Result<(u64, u32), RecordingError> {
        let (at, b) = self.array(what)?;
        Ok((at, u32::from_le_bytes(b)))
    }

    fn u64(&mut self, what: &'static str) -> Result<(u64, u64), RecordingError> {
        let (at, b) = self.array(what)?;
        Ok((at, u64::from_le_bytes(b)))
    }

    /// Reads a u16 length and that many bytes (not yet checked as UTF-8);
    /// returns the offset of the bytes and the bytes.
    fn name(
        &mut self,
        len_what: &'static str,
        what: &'static str,
    ) -> Result<(u64, Vec<u8>), RecordingError> {
        let (len_at, len) = self.u16(len_what)?;
        let len = usize::from(len);
        if len > MAX_NAME_BYTES {
            return Err(RecordingError::InvalidHeader {
                offset: len_at,
                reason: format!("{what} is {len} bytes long, at most {MAX_NAME_BYTES} allowed"),
            });
        }
        let at = self.src.pos;
        let b = self.src.vec(len, at, what)?;
        self.crc.update(&b);
        Ok((at, b))
    }
}

/// A name as read, checked for UTF-8 only after the header CRC matched.
struct RawName {
    offset: u64,
    bytes: Vec<u8>,
    what: &'static str,
}

impl RawName {
    fn into_string(self) -> Result<String, RecordingError> {
        String::from_utf8(self.bytes).map_err(|e| RecordingError::InvalidHeader {
            offset: self.offset + e.utf8_error().valid_up_to() as u64,
            reason: format!("{} is not valid UTF-8", self.what),
        })
    }
}

/// A topic-table entry as read, with the offsets of its fields.
struct RawTopic {
    id_at: u64,
    id: u16,
    name: RawName,
    type_name: RawName,
    header_size_at: u64,
    header_size: u32,
    element_size_at: u64,
    element_size: u32,
}

/// Reads and checks a file header. Structure and CRC are checked first, the
/// contents (UTF-8, unique ids, sizes) only once the CRC matched, so a
/// corrupted byte is reported as a checksum error.
fn read_header<R: Read>(src: &mut Source<R>) -> Result<RecordingHeader, RecordingError> {
    let start = src.pos;
    let mut p = HeaderParser {
        src,
        crc: crc32fast::Hasher::new(),
    };
    let (magic_at, magic) = p.array::<8>("file magic")?;
    if magic != MAGIC {
        return Err(RecordingError::BadMagic { offset: magic_at });
    }
    let (version_at, version) = p.u32("format version")?;
    if version != FORMAT_VERSION {
        return Err(RecordingError::UnsupportedVersion {
            offset: version_at,
            found: version,
        });
    }
    let (_, schema_version) = p.u32("schema version")?;
    let (_, start_unix_ns) = p.u64("start time")?;
    let (at, bytes) = p.name("instance name length", "instance name")?;
    let instance = RawName {
        offset: at,
        bytes,
        what: "instance name",
    };
    let (_, count) = p.u16("topic count")?;
    // The count is read from the file: reserve for a plausible table only
    // (a corrupt count of 65535 must not cost a 9 MB allocation).
    let mut raw = Vec::with_capacity(usize::from(count).min(64));
    for _ in 0..count {
        let (id_at, id) = p.u16("topic id")?;
        let (at, bytes) = p.name("topic name length", "topic name")?;
        let name = RawName {
            offset: at,
            bytes,
            what: "topic name",
        };
        let (at, bytes) = p.name("topic type name length", "topic type name")?;
        let type_name = RawName {
            offset: at,
            bytes,
            what: "topic type name",
        };
        let (header_size_at, header_size) = p.u32("topic header size")?;
        let (element_size_at, element_size) = p.u32("topic element size")?;
        raw.push(RawTopic {
            id_at,
            id,
            name,
            type_name,
            header_size_at,
            header_size,
            element_size_at,
            element_size,
        });
    }
    let computed = p.crc.finalize();
    let crc_at = src.pos;
    let mut b = [0u8; 4];
    src.exact(&mut b, crc_at, "header checksum")?;
    if u32::from_le_bytes(b) != computed {
        return Err(RecordingError::HeaderChecksum { offset: start });
    }

    let instance = instance.into_string()?;
    let mut topics: Vec<TopicInfo> = Vec::with_capacity(raw.len());
    for t in raw {
        if topics.iter().any(|o| o.id == t.id) {
            return Err(RecordingError::InvalidHeader {
                offset: t.id_at,
                reason: format!("duplicate topic id {}", t.id),
            });
        }
        let name = t.name.into_string()?;
        let type_name = t.type_name.into_string()?;
        if t.header_size > MAX_RECORD_BYTES {
            return Err(RecordingError::InvalidHeader {
                offset: t.header_size_at,
                reason: format!(
                    "topic {} (`{name}`) header size {} exceeds the maximum of {MAX_RECORD_BYTES} bytes",
                    t.id, t.header_size
                ),
            });
        }
        if t.element_size > MAX_RECORD_BYTES {
            return Err(RecordingError::InvalidHeader {
                offset: t.element_size_at,
                reason: format!(
                    "topic {} (`{name}`) element size {} exceeds the maximum of {MAX_RECORD_BYTES} bytes",
                    t.id, t.element_size
                ),
            });
        }
        topics.push(TopicInfo {
            id: t.id,
            name,
            type_name,
            header_size: t.header_size,
            element_size: t.element_size,
        });
    }
    Ok(RecordingHeader {
        schema_version,
        start_unix_ns,
        instance,
        topics,
    })
}

/// Reads a recording: the file header on construction, then one record at a
/// time (also as an [`Iterator`]).
#[derive(Debug)]
pub struct RecordingReader<R: Read> {
    src: Source<R>,
    header: RecordingHeader,
    topics: HashMap<u16, usize>,
    done: bool,
}

impl<R: Read> RecordingReader<R> {
    /// Reads and checks the file header.
    pub fn new(inner: R) -> Result<Self, RecordingError> {
        let mut src = Source { inner, pos: 0 };
        let header = read_header(&mut src)?;
        let topics = topic_index(&header);
        Ok(RecordingReader {
            src,
            header,
            topics,
            done: false,
        })
    }

    /// The file header.
    pub fn header(&self) -> &RecordingHeader {
        &self.header
    }

    /// Next record, None at a clean EOF. After an error, further calls return None.
    pub fn next_record(&mut self) -> Option<Result<Record, RecordingError>> {
        if self.done {
            return None;
        }
        match self.read_record() {
            Ok(Some(r)) => Some(Ok(r)),
            Ok(None) => {
                self.done = true;
                None
            }
            Err(e) => {
                self.done = true;
                Some(Err(e))
            }
        }
    }

    /// Reads everything: all good records and the first error, if any (so nothing before a bad point is lost).
    pub fn read_all(mut self) -> (Vec<Record>, Option<RecordingError>) {
        let mut records = Vec::new();
        while let Some(r) = self.next_record() {
            match r {
                Ok(r) => records.push(r),
                Err(e) => return (records, Some(e)),
            }
        }
        (records, None)
    }

    /// Reads one record; `Ok(None)` at a clean EOF.
    fn read_record(&mut self) -> Result<Option<Record>, RecordingError> {
        let offset = self.src.pos;
        let mut prefix = [0u8; RECORD_PREFIX_BYTES];
        match self.src.fill(&mut prefix[..4])? {
            0 => return Ok(None),
            4 => {}
            _ => {
                return Err(RecordingError::Truncated {
                    offset,
                    what: "record magic",
                });
            }
        }
        if prefix[..4] != RECORD_MAGIC.to_le_bytes() {
            return Err(RecordingError::BadMagic { offset });
        }
        self.src.exact(&mut prefix[4..], offset, "record header")?;
        let topic = u16::from_le_bytes([prefix[4], prefix[5]]);
        // prefix[6..8]: flags, reserved.
        let seq = le_u64(&prefix[8..16]);
        let t_ns = le_u64(&prefix[16..24]);
        let header_len = le_u32(&prefix[24..28]);
        let payload_len = le_u32(&prefix[28..32]);

        let info = match self.topics.get(&topic) {
            Some(&i) => &self.header.topics[i],
            None => return Err(RecordingError::UnknownTopic { offset, topic }),
        };
        check_sizes(info, u64::from(header_len), u64::from(payload_len)).map_err(|reason| {
            RecordingError::SizeMismatch {
                offset,
                topic,
                reason,
            }
        })?;

        let header = self
            .src
            .vec(header_len as usize, offset, "record user header")?;
        let payload = self
            .src
            .vec(payload_len as usize, offset, "record payload")?;
        let mut crc = [0u8; 4];
        self.src.exact(&mut crc, offset, "record checksum")?;
        let mut h = crc32fast::Hasher::new();
        h.update(&prefix[4..]);
        h.update(&header);
        h.update(&payload);
        if h.finalize() != u32::from_le_bytes(crc) {
            return Err(RecordingError::RecordChecksum { offset, topic });
        }
        Ok(Some(Record {
            topic,
            seq,
            t_ns,
            header,
            payload,
            offset,
        }))
    }
}

impl<R: Read> Iterator for RecordingReader<R> {
    type Item = Result<Record, RecordingError>;

    /// Same as [`RecordingReader::next_record`].
    fn next(&mut self) -> Option<Self::Item> {
        self.next_record()
    }
}

/// Little-endian u32 from exactly 4 bytes (callers pass fixed sub-slices).
fn le_u32(b: &[u8]) -> u32 {
    let mut a = [0u8; 4];
    a.copy_from_slice(b);
    u32::from_le_bytes(a)
}

/// Little-endian u64 from exactly 8 bytes (callers pass fixed sub-slices).
fn le_u64(b: &[u8]) -> u64 {
    let mut a = [0u8; 8];
    a.copy_from_slice(b);
    u64::from_le_bytes(a)
}

// ---------------------------------------------------------------------------
// Writing
// ---------------------------------------------------------------------------

/// Appends a u16 length and the bytes of `s` (at most 255 bytes).
fn put_name(out: &mut Vec<u8>, s: &str, what: &str) -> Result<(), RecordingError> {
    let len = u16::try_from(s.len())
        .ok()
        .filter(|&l| usize::from(l) <= MAX_NAME_BYTES)
        .ok_or_else(|| RecordingError::InvalidHeader {
            offset: out.len() as u64,
            reason: format!(
                "{what} `{s}` is {} bytes long, at most {MAX_NAME_BYTES} allowed",
                s.len()
            ),
        })?;
    out.extend_from_slice(&len.to_le_bytes());
    out.extend_from_slice(s.as_bytes());
    Ok(())
}

/// Encodes a file header, then checks it with the reader's own checks, so
/// the writer accepts exactly what the reader accepts (errors carry the
/// offset of the offending field as it would be in the file).
fn encode_header(header: &RecordingHeader) -> Result<Vec<u8>, RecordingError> {
    let mut out = Vec::new();
    out.extend_from_slice(&MAGIC);
    out.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
    out.extend_from_slice(&header.schema_version.to_le_bytes());
    out.extend_from_slice(&header.start_unix_ns.to_le_bytes());
    put_name(&mut out, &header.instance, "instance name")?;
    let count = u16::try_from(header.topics.len()).map_err(|_| RecordingError::InvalidHeader {
        offset: out.len() as u64,
        reason: format!(
            "{} topics, at most {} allowed",
            header.topics.len(),
            u16::MAX
        ),
    })?;
    out.extend_from_slice(&count.to_le_bytes());
    for t in &header.topics {
        out.extend_from_slice(&t.id.to_le_bytes());
        put_name(&mut out, &t.name, "topic name")?;
        put_name(&mut out, &t.type_name, "topic type name")?;
        out.extend_from_slice(&t.header_size.to_le_bytes());
        out.extend_from_slice(&t.element_size.to_le_bytes());
    }
    let crc = crc32fast::hash(&out);
    out.extend_from_slice(&crc.to_le_bytes());
    read_header(&mut Source {
        inner: &out[..],
        pos: 0,
    })?;
    Ok(out)
}

/// Writes a recording: the file header on construction, then one record per
/// [`RecordingWriter::write`].
///
/// After an I/O error the output may end in a partial record, so every
/// further `write` fails too (the reader still recovers everything before).
#[derive(Debug)]
pub struct RecordingWriter<W: Write> {
    inner: W,
    header: RecordingHeader,
    topics: HashMap<u16, usize>,
    next_seq: Vec<u64>,
    written: u64,
    failed: bool,
}

impl<W: Write> RecordingWriter<W> {
    /// Writes the file header.
    pub fn new(mut inner: W, header: &RecordingHeader) -> Result<Self, RecordingError> {
        let bytes = encode_header(header)?;
        inner
            .write_all(&bytes)
            .map_err(|source| RecordingError::Io { offset: 0, source })?;
        Ok(RecordingWriter {
            inner,
            header: header.clone(),
            topics: topic_index(header),
            next_seq: vec![0; header.topics.len()],
            written: bytes.len() as u64,
            failed: false,
        })
    }

    /// Appends one record; validates sizes against the topic table (same errors as the reader, offset = where it would be written); returns the record seq assigned.
    pub fn write(
        &mut self,
        topic: u16,
        t_ns: u64,
        header: &[u8],
        payload: &[u8],
    ) -> Result<u64, RecordingError> {
        let offset = self.written;
        if self.failed {
            return Err(RecordingError::Io {
                offset,
                source: io::Error::other("an earlier write failed; the recording ends there"),
            });
        }
        let index = *self
            .topics
            .get(&topic)
            .ok_or(RecordingError::UnknownTopic { offset, topic })?;
        check_sizes(
            &self.header.topics[index],
            header.len() as u64,
            payload.len() as u64,
        )
        .map_err(|reason| RecordingError::SizeMismatch {
            offset,
            topic,
            reason,
        })?;
        // Both lengths are at most MAX_RECORD_BYTES, checked above.
        let header_len = u32::try_from(header.len()).unwrap_or(u32::MAX);
        let payload_len = u32::try_from(payload.len()).unwrap_or(u32::MAX);
        let seq = self.next_seq[index];

        let mut prefix = [0u8; RECORD_PREFIX_BYTES];
        prefix[..4].copy_from_slice(&RECORD_MAGIC.to_le_bytes());
        prefix[4..6].copy_from_slice(&topic.to_le_bytes());
        prefix[6..8].copy_from_slice(&0u16.to_le_bytes());
        prefix[8..16].copy_from_slice(&seq.to_le_bytes());
        prefix[16..24].copy_from_slice(&t_ns.to_le_bytes());
        prefix[24..28].copy_from_slice(&header_len.to_le_bytes());
        prefix[28..32].copy_from_slice(&payload_len.to_le_bytes());
        let mut h = crc32fast::Hasher::new();
        h.update(&prefix[4..]);
        h.update(header);
        h.update(payload);
        let crc = h.finalize().to_le_bytes();

        let res = self
            .inner
            .write_all(&prefix)
            .and_then(|()| self.inner.write_all(header))
            .and_then(|()| self.inner.write_all(payload))
            .and_then(|()| self.inner.write_all(&crc));
        if let Err(source) = res {
            self.failed = true;
            return Err(RecordingError::Io { offset, source });
        }
        self.written += (RECORD_PREFIX_BYTES + header.len() + payload.len() + crc.len()) as u64;
        self.next_seq[index] += 1;
        Ok(seq)
    }

    /// The file header as written.
    pub fn header(&self) -> &RecordingHeader {
        &self.header
    }

    /// Bytes written so far (file header plus complete records), i.e. the
    /// offset at which the next record will start.
    pub fn bytes_written(&self) -> u64 {
        self.written
    }

    /// Flushes the underlying writer.
    pub fn flush(&mut self) -> Result<(), RecordingError> {
        self.inner.flush().map_err(|source| RecordingError::Io {
            offset: self.written,
            source,
        })
    }

    /// Goes on in a new output `inner`, as a new recording with `header`
    /// (record sequence numbers start again at 0); returns the old output,
    /// flushed. On error the old output is kept.
    pub fn restart(&mut self, inner: W, header: &RecordingHeader) -> Result<W, RecordingError> {
        self.flush()?;
        let next = RecordingWriter::new(inner, header)?;
        Ok(std::mem::replace(self, next).inner)
    }

    /// Flushes and returns the underlying writer.
    pub fn into_inner(mut self) -> Result<W, RecordingError> {
        self.flush()?;
        Ok(self.inner)
    }
}

/// Opens a file with a BufReader and reads its header.
pub fn open_file(
    path: &Path,
) -> Result<RecordingReader<io::BufReader<std::fs::File>>, RecordingError> {
    let f = std::fs::File::open(path).map_err(|source| RecordingError::Io { offset: 0, source })?;
    RecordingReader::new(io::BufReader::new(f))
}

/// Creates (or truncates) a file with a BufWriter and writes the header.
pub fn create_file(
    path: &Path,
    header: &RecordingHeader,
) -> Result<RecordingWriter<io::BufWriter<std::fs::File>>, RecordingError> {
    // Validate before touching the file system.
    encode_header(header)?;
    let f =
        std::fs::File::create(path).map_err(|source| RecordingError::Io { offset: 0, source })?;
    RecordingWriter::new(io::BufWriter::new(f), header)
}
