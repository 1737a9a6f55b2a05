//! Recording an instance's traffic to a file and replaying it.
//!
//! A [`Recorder`] subscribes to every topic of the schema and writes each
//! message, as its header bytes and payload bytes, to a
//! [`crate::recording`] file. [`replay`] publishes a recording's messages
//! again, in order, with their original spacing or as fast as possible, so
//! a subscriber receives byte-identical messages. Message bytes are the
//! `#[repr(C)]` structs' own bytes (`bytemuck`): no serialization.
//!
//! The recorder drains its subscribers when asked ([`Recorder::poll`]);
//! the recorder daemon polls every few milliseconds, well within the
//! buffers of [`crate::topics`] (the deepest consumer need is the
//! photodiode's 256 blocks, 2.5 s at 100 Hz).

use crate::clock::{now_ns, unix_ns};
use crate::endpoint::{
    Bus, BusError, MsgPublisher, MsgSubscriber, SlicePublisher, SliceSubscriber,
};
use crate::recording::{Record, RecordingError, RecordingHeader, RecordingWriter, TopicInfo};
use crate::schema::SCHEMA_VERSION;
use crate::topics::for_each_topic;
use crate::topics::*;
use std::collections::BTreeMap;
use std::io::{Read, Write};
use std::time::{Duration, Instant};

/// Errors of recording and replay.
#[derive(Debug, thiserror::Error)]
pub enum TapError {
    /// The bus failed.
    #[error(transparent)]
    Bus(#[from] BusError),
    /// The file failed or is malformed (with its offset).
    #[error(transparent)]
    Recording(#[from] RecordingError),
    /// The recording was made with another schema.
    #[error("recording incompatible with this build: {reason}")]
    Incompatible {
        /// Why.
        reason: String,
    },
}

/// Receives one message as (header bytes, payload bytes).
pub type ByteSink<'a> = dyn FnMut(&[u8], &[u8]) -> Result<(), TapError> + 'a;

/// A subscriber whose messages are taken as bytes.
pub trait Tap {
    /// The topic.
    fn desc(&self) -> TopicDesc;
    /// Passes every pending message (header bytes, payload bytes) to `f`;
    /// returns how many there were.
    fn drain(&mut self, f: &mut ByteSink<'_>) -> Result<usize, TapError>;
}

/// A publisher that sends messages given as bytes.
pub trait Sink {
    /// The topic.
    fn desc(&self) -> TopicDesc;
    /// Publishes one message from its header and payload bytes.
    fn publish_bytes(&self, header: &[u8], payload: &[u8]) -> Result<(), BusError>;
}

fn desc_of(id: u16) -> Option<TopicDesc> {
    all_topics().into_iter().find(|d| d.id == id)
}

impl<T: SliceTopic> Tap for SliceSubscriber<T> {
    fn desc(&self) -> TopicDesc {
        desc_of(T::ID).unwrap_or_else(|| unreachable_desc::<T>())
    }
    fn drain(&mut self, f: &mut ByteSink<'_>) -> Result<usize, TapError> {
        let mut n = 0;
        while let Some(s) = self.receive()? {
            f(
                bytemuck::bytes_of(s.header()),
                bytemuck::cast_slice(s.payload()),
            )?;
            n += 1;
        }
        Ok(n)
    }
}

impl<T: MsgTopic> Tap for MsgSubscriber<T> {
    fn desc(&self) -> TopicDesc {
        desc_of(T::ID).unwrap_or_else(|| unreachable_desc::<T>())
    }
    fn drain(&mut self, f: &mut ByteSink<'_>) -> Result<usize, TapError> {
        let mut n = 0;
        while let Some(m) = self.receive()? {
            f(bytemuck::bytes_of(&m), &[])?;
            n += 1;
        }
        Ok(n)
    }
}

/// Every topic is in [`all_topics`]; this only names one that is not.
fn unreachable_desc<T: Topic>() -> TopicDesc {
    TopicDesc {
        name: T::NAME,
        id: T::ID,
        type_name: "",
        header_size: 0,
        element_size: 0,
        qos: T::QOS,
    }
}

impl<T: SliceTopic> Sink for SlicePublisher<T> {
    fn desc(&self) -> TopicDesc {
        desc_of(T::ID).unwrap_or_else(|| unreachable_desc::<T>())
    }
    fn publish_bytes(&self, header: &[u8], payload: &[u8]) -> Result<(), BusError> {
        let bad = |reason: String| BusError::Malformed {
            service: self.service().to_string(),
            reason,
        };
        let h: T::Header = bytemuck::try_pod_read_unaligned(header)
            .map_err(|e| bad(format!("header of {} bytes: {e:?}", header.len())))?;
        let es = size_of::<T::Elem>();
        if !payload.len().is_multiple_of(es) {
            return Err(bad(format!(
                "payload of {} bytes is not a multiple of the {es}-byte element",
                payload.len()
            )));
        }
        let n = payload.len() / es;
        self.send_with(&h, n, |_, out| {
            bytemuck::cast_slice_mut::<T::Elem, u8>(out).copy_from_slice(payload)
        })?;
        Ok(())
    }
}

impl<T: MsgTopic> Sink for MsgPublisher<T> {
    fn desc(&self) -> TopicDesc {
        desc_of(T::ID).unwrap_or_else(|| unreachable_desc::<T>())
    }
    fn publish_bytes(&self, header: &[u8], payload: &[u8]) -> Result<(), BusError> {
        let bad = |reason: String| BusError::Malformed {
            service: self.service().to_string(),
            reason,
        };
        if !payload.is_empty() {
            return Err(bad(format!(
                "{} payload bytes on a fixed-size topic",
                payload.len()
            )));
        }
        let m: T::Msg = bytemuck::try_pod_read_unaligned(header)
            .map_err(|e| bad(format!("message of {} bytes: {e:?}", header.len())))?;
        self.send(&m)?;
        Ok(())
    }
}

/// Subscribers to every topic of the instance, as byte taps.
pub fn all_taps(bus: &Bus) -> Result<Vec<Box<dyn Tap>>, BusError> {
    taps(bus, |_| true)
}

/// A topic selection from names given by an operator (`--topics a,b`):
/// every topic when `names` is empty; an unknown name is an error that lists
/// the known ones.
pub fn topic_filter(names: &[String]) -> Result<impl Fn(&str) -> bool + '_, String> {
    let known: Vec<&str> = all_topics().iter().map(|d| d.name).collect();
    if let Some(bad) = names.iter().find(|t| !known.contains(&t.as_str())) {
        return Err(format!(
            "unknown topic {bad:?} (known: {})",
            known.join(", ")
        ));
    }
    Ok(move |name: &str| names.is_empty() || names.iter().any(|t| t == name))
}

/// Subscribers to the topics of the instance whose name `select` takes
/// (e.g. `"photodiode/reading"`), as byte taps, in topic-id order.
pub fn taps(bus: &Bus, select: impl Fn(&str) -> bool) -> Result<Vec<Box<dyn Tap>>, BusError> {
    macro_rules! s {
        ($t:ty) => {
            if select(<$t as Topic>::NAME) {
                Some(bus.subscriber::<$t>().map(|x| Box::new(x) as Box<dyn Tap>))
            } else {
                None
            }
        };
    }
    macro_rules! m {
        ($t:ty) => {
            if select(<$t as Topic>::NAME) {
                Some(
                    bus.msg_subscriber::<$t>()
                        .map(|x| Box::new(x) as Box<dyn Tap>),
                )
            } else {
                None
            }
        };
    }
    for_each_topic!(s, m).into_iter().flatten().collect()
}

/// A byte sink (publisher) for topic `id`, or `None` for an unknown id.
pub fn sink(bus: &Bus, id: u16) -> Result<Option<Box<dyn Sink>>, BusError> {
    macro_rules! s {
        ($t:ty) => {
            if id == <$t as Topic>::ID {
                return Ok(Some(Box::new(bus.publisher::<$t>()?)));
            }
        };
    }
    macro_rules! m {
        ($t:ty) => {
            if id == <$t as Topic>::ID {
                return Ok(Some(Box::new(bus.msg_publisher::<$t>()?)));
            }
        };
    }
    let _: Vec<()> = for_each_topic!(s, m);
    Ok(None)
}

/// The topic table of a recording of this schema.
pub fn topic_table() -> Vec<TopicInfo> {
    all_topics()
        .into_iter()
        .map(|d| TopicInfo {
            id: d.id,
            name: d.name.to_string(),
            type_name: d.type_name.to_string(),
            header_size: d.header_size as u32,
            element_size: d.element_size as u32,
        })
        .collect()
}

/// Records every topic of an instance.
pub struct Recorder<W: Write> {
    taps: Vec<Box<dyn Tap>>,
    writer: RecordingWriter<W>,
    t0_ns: u64,
    counts: BTreeMap<u16, u64>,
    bytes: u64,
    rotation: Option<(u64, Box<dyn Rotation<W>>)>,
}

/// Where a [`Recorder`] with a size limit goes on ([`Recorder::rotate_at`]).
pub trait Rotation<W> {
    /// Opens the next output.
    fn next(&mut self) -> Result<W, TapError>;
    /// Closes a full output (flushed already): sync it, say what it holds.
    fn close(&mut self, full: W) -> Result<(), TapError>;
}

impl<W: Write> Recorder<W> {
    /// Subscribes to every topic of `bus`'s instance and writes the file header to `out`.
    pub fn new(bus: &Bus, out: W) -> Result<Self, TapError> {
        Self::with_topics(bus, out, |_| true)
    }

    /// Like [`Recorder::new`], recording only the topics whose name `select`
    /// takes (the file's topic table still lists the whole schema).
    pub fn with_topics(bus: &Bus, out: W, select: impl Fn(&str) -> bool) -> Result<Self, TapError> {
        let taps = taps(bus, select)?;
        let header = RecordingHeader {
            schema_version: SCHEMA_VERSION,
            start_unix_ns: unix_ns(),
            instance: bus.params().instance.clone(),
            topics: topic_table(),
        };
        Ok(Recorder {
            taps,
            writer: RecordingWriter::new(out, &header)?,
            t0_ns: now_ns(),
            counts: BTreeMap::new(),
            bytes: 0,
            rotation: None,
        })
    }

    /// Splits the recording into files of about `max_bytes` each: after the
    /// record that brings the current file to `max_bytes` or more, the file
    /// is flushed and handed to `next`, which closes it and returns the next
    /// output. Each file starts with its own header (record sequence numbers
    /// start again at 0), so each is a complete recording; the subscribers
    /// are kept, so no message is lost or written twice at a rotation.
    pub fn rotate_at(mut self, max_bytes: u64, files: Box<dyn Rotation<W>>) -> Self {
        self.rotation = Some((max_bytes, files));
        self
    }

    /// Bytes in the current file (its header plus complete records).
    pub fn file_bytes(&self) -> u64 {
        self.writer.bytes_written()
    }

    /// Writes every pending message of every topic; returns how many.
    pub fn poll(&mut self) -> Result<usize, TapError> {
        let mut total = 0;
        for tap in &mut self.taps {
            let id = tap.desc().id;
            let writer = &mut self.writer;
            let rotation = &mut self.rotation;
            let t0 = self.t0_ns;
            let bytes = &mut self.bytes;
            let n = tap.drain(&mut |h, p| {
                writer.write(id, now_ns().saturating_sub(t0), h, p)?;
                *bytes += (h.len() + p.len()) as u64;
                if let Some((max_bytes, files)) = rotation.as_mut()
                    && writer.bytes_written() >= *max_bytes
                {
                    let mut header = writer.header().clone();
                    header.start_unix_ns = unix_ns();
                    let full = writer.restart(files.next()?, &header)?;
                    files.close(full)?;
                }
                Ok(())
            })?;
            *self.counts.entry(id).or_default() += n as u64;
            total += n;
        }
        Ok(total)
    }

    /// Message bytes (headers and payloads) recorded so far.
    pub fn bytes_written(&self) -> u64 {
        self.bytes
    }

    /// Messages recorded so far, per topic id.
    pub fn counts(&self) -> &BTreeMap<u16, u64> {
        &self.counts
    }

    /// Flushes the file.
    pub fn flush(&mut self) -> Result<(), TapError> {
        Ok(self.writer.flush()?)
    }

    /// Drains once more, flushes and returns the output.
    pub fn finish(mut self) -> Result<W, TapError> {
        self.poll()?;
        Ok(self.writer.into_inner()?)
    }
}

/// How replay spaces the messages.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Timing {
    /// With the recorded spacing.
    Original,
    /// As fast as possible.
    AsFastAsPossible,
}

/// What a replay did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ReplayStats {
    /// Messages published per topic id.
    pub published: BTreeMap<u16, u64>,
    /// The first error in the file, if the file is truncated or corrupt:
    /// everything before it was published.
    pub file_error: Option<String>,
    /// Offset of that error [bytes].
    pub error_offset: Option<u64>,
}

/// Checks that a recording's topic table matches this build's schema.
pub fn check_compatible(h: &RecordingHeader) -> Result<(), TapError> {
    if h.schema_version != SCHEMA_VERSION {
        return Err(TapError::Incompatible {
            reason: format!(
                "recorded with bus schema v{}, this build speaks v{SCHEMA_VERSION}",
                h.schema_version
            ),
        });
    }
    let ours = topic_table();
    for t in &h.topics {
        match ours.iter().find(|o| o.id == t.id) {
            Some(o) if o == t => {}
            Some(o) => {
                return Err(TapError::Incompatible {
                    reason: format!(
                        "topic {} recorded as {} ({} + {} bytes), this build has {} ({} + {} bytes)",
                        t.id,
                        t.type_name,
                        t.header_size,
                        t.element_size,
                        o.type_name,
                        o.header_size,
                        o.element_size
                    ),
                });
            }
            None => {
                return Err(TapError::Incompatible {
                    reason: format!("topic id {} ({}) is unknown to this build", t.id, t.name),
                });
            }
        }
    }
    Ok(())
}

/// Publishes recordings on a bus. Its publishers live as long as it does:
/// iceoryx2 takes a publisher's undelivered samples away when the publisher
/// is dropped, so keep the replayer until the consumers have read.
pub struct Replayer<'b> {
    bus: &'b Bus,
    sinks: BTreeMap<u16, Box<dyn Sink>>,
}

impl<'b> Replayer<'b> {
    /// A replayer on `bus` (publishers are opened per topic on first use).
    pub fn new(bus: &'b Bus) -> Self {
        Replayer {
            bus,
            sinks: BTreeMap::new(),
        }
    }

    /// Publishes a recording's messages, in order. `on_record` sees each
    /// record after it is published. A truncated or corrupt file stops the
    /// replay at the bad record and is reported in [`ReplayStats`] with its
    /// offset; everything before it has been published. With
    /// [`Timing::AsFastAsPossible`] a consumer slower than the replay loses
    /// the oldest samples beyond its topic's buffer ([`crate::topics`]).
    pub fn play<R: Read>(
        &mut self,
        reader: crate::recording::RecordingReader<R>,
        timing: Timing,
        mut on_record: impl FnMut(&Record),
    ) -> Result<ReplayStats, TapError> {
        check_compatible(reader.header())?;
        for t in &reader.header().topics {
            if !self.sinks.contains_key(&t.id)
                && let Some(s) = sink(self.bus, t.id)?
            {
                self.sinks.insert(t.id, s);
            }
        }
        let start = Instant::now();
        let mut stats = ReplayStats::default();
        for rec in reader {
            let rec = match rec {
                Ok(r) => r,
                Err(e) => {
                    stats.error_offset = Some(e.offset());
                    stats.file_error = Some(e.to_string());
                    break;
                }
            };
            if timing == Timing::Original {
                let due = start + Duration::from_nanos(rec.t_ns);
                let now = Instant::now();
                if due > now {
                    std::thread::sleep(due - now);
                }
            }
            let Some(s) = self.sinks.get(&rec.topic) else {
                continue;
            };
            // A record the bus cannot take (e.g. a slice longer than the
            // topic holds) is bad input at its offset: stop there, like a
            // corrupt record, keeping everything published before it.
            if let Err(e) = s.publish_bytes(&rec.header, &rec.payload) {
                stats.error_offset = Some(rec.offset);
                stats.file_error = Some(format!(
                    "record at byte {} ({}, {} payload bytes) rejected by the bus: {e}",
                    rec.offset,
                    s.desc().name,
                    rec.payload.len()
                ));
                break;
            }
            *stats.published.entry(rec.topic).or_default() += 1;
            on_record(&rec);
        }
        Ok(stats)
    }
}
