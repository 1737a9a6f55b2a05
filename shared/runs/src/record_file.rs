//! The file of `efcctl run`'s bus recording: only ever whole records
//! ([`RecordFile`]), so the recording of a run that ends badly — a full
//! disk, a signal — is still valid (a reader ends cleanly at its end).

use std::io::{self, Write};
use std::path::Path;

/// A recording's file that only ever holds whole records, whatever happens
/// to the writer: bytes are kept in memory until [`Write::flush`], which
/// the owner calls between records ([`efc_bus::recording::RecordingWriter::flush`],
/// [`efc_bus::tap::Recorder::flush`]) and which writes them with one
/// `write_all`. When that write fails (a full disk, a file-size limit),
/// the file is cut back to the end of the last flush, a record boundary,
/// so it stays a valid recording (a reader ends cleanly there); the error
/// says that length, and every later write or flush fails.
/// A process killed between two flushes leaves a valid file too.
#[derive(Debug)]
pub struct RecordFile {
    file: std::fs::File,
    pending: Vec<u8>,
    /// Bytes on disk, every one of a whole record [bytes].
    durable: u64,
    failed: bool,
}

impl RecordFile {
    /// Creates (or truncates) the file at `path`.
    pub fn create(path: &Path) -> io::Result<RecordFile> {
        Ok(RecordFile {
            file: std::fs::File::create(path)?,
            pending: Vec::new(),
            durable: 0,
            failed: false,
        })
    }

    fn dead(&self) -> io::Error {
        io::Error::other(format!(
            "an earlier write failed; the recording ends at byte {}",
            self.durable
        ))
    }
}

impl Write for RecordFile {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        if self.failed {
            return Err(self.dead());
        }
        self.pending.extend_from_slice(buf);
        Ok(buf.len())
    }

    fn flush(&mut self) -> io::Result<()> {
        if self.failed {
            return Err(self.dead());
        }
        if self.pending.is_empty() {
            return Ok(());
        }
        match self.file.write_all(&self.pending) {
            Ok(()) => {
                self.durable += self.pending.len() as u64;
                self.pending.clear();
                Ok(())
            }
            Err(e) => {
                self.failed = true;
                self.pending = Vec::new();
                use std::io::Seek;
                let cut = self
                    .file
                    .set_len(self.durable)
                    .and_then(|()| self.file.seek(io::SeekFrom::Start(self.durable)));
                let how = match cut {
                    Ok(_) => format!(
                        "the file was cut back to its last whole record, {} bytes",
                        self.durable
                    ),
                    Err(c) => format!("cutting it back to {} bytes failed too: {c}", self.durable),
                };
                Err(io::Error::new(e.kind(), format!("{e}; {how}")))
            }
        }
    }
}

impl Drop for RecordFile {
    /// Writes what is pending (whole records: see [`RecordFile`]).
    fn drop(&mut self) {
        let _ = self.flush();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use efc_bus::recording::{RecordingHeader, RecordingWriter, TopicInfo, open_file};

    fn header() -> RecordingHeader {
        RecordingHeader {
            schema_version: 2,
            start_unix_ns: 1,
            instance: "t".into(),
            topics: vec![TopicInfo {
                id: 1,
                name: "a".into(),
                type_name: "A".into(),
                header_size: 8,
                element_size: 8,
            }],
        }
    }

    /// A failed flush leaves the file at its last flushed record boundary:
    /// `/dev/full` fails every write, so a file that fails on its second
    /// flush is made by flushing to a real file, then swapping in
    /// `/dev/full`'s handle.
    #[test]
    fn a_failed_flush_cuts_the_file_back_to_a_record_boundary() {
        let dir = std::env::temp_dir().join(format!("efc-recfile-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("r.efcrec");
        let mut w = RecordingWriter::new(RecordFile::create(&path).unwrap(), &header()).unwrap();
        w.write(1, 1, &[0; 8], &[1; 800]).unwrap();
        w.flush().unwrap();
        let good = std::fs::metadata(&path).unwrap().len();
        assert_eq!(good, w.bytes_written());
        // A record in memory only: not on disk until flushed.
        w.write(1, 2, &[0; 8], &[2; 800]).unwrap();
        assert_eq!(std::fs::metadata(&path).unwrap().len(), good);
        let Ok(full) = std::fs::OpenOptions::new().write(true).open("/dev/full") else {
            return;
        };
        // Writes to /dev/full fail with ENOSPC (set_len on it fails too):
        // the failed flush names the length kept, and the file stays
        // failed. The cut of a real file is checked by
        // tests/run_products.rs on a full tmpfs.
        let mut f = RecordFile {
            file: full,
            pending: b"partial".to_vec(),
            durable: good,
            failed: false,
        };
        let e = f.flush().unwrap_err();
        let text = e.to_string();
        assert!(text.contains("No space left on device"), "{text}");
        assert!(text.contains(&good.to_string()), "{text}");
        assert!(f.write(b"x").is_err() && f.flush().is_err());
        // Dropped, the real file gets its pending record, whole, and reads
        // cleanly.
        drop(w);
        let (records, err) = open_file(&path).unwrap().read_all();
        assert!(err.is_none(), "{err:?}");
        assert_eq!(records.len(), 2);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
