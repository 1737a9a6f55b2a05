//! A run's time against its physics: how long the loop took on the wall
//! and how long the bench's configured physics needed (the DM's settle
//! after each state, the photodiode's integrations, the camera's
//! exposures), both from the run's bus recording. On a real bench the
//! second is the floor; the simulated bench should come close to it.

use crate::RunsError;
use crate::analysis::integration_s;
use efc_bus::recording::{RecordingReader, open_file};
use efc_bus::schema::{DmAppliedHeader, FrameHeader, MeasureRequest, PhotodiodeReading};
use efc_bus::topics::{DmApplied, Frame, Measure, PdReading, Topic};
use std::io::Read;
use std::path::Path;

/// The loop's wall time and its physical time, from a recording.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Budget {
    /// From the run's first measurement request to its last reading or
    /// frame [s].
    pub wall_s: f64,
    /// DM states applied after the first request.
    pub states: usize,
    /// Their settle time, `states` × the DM's settle [s].
    pub settle_s: f64,
    /// Photodiode readings.
    pub readings: usize,
    /// Their integration, the samples' span [s].
    pub integration_s: f64,
    /// Camera frames.
    pub frames: usize,
    /// Their exposures [s].
    pub exposure_s: f64,
}

impl Budget {
    /// The physical time: settle + integration + exposures [s].
    pub fn physical_s(&self) -> f64 {
        self.settle_s + self.integration_s + self.exposure_s
    }

    /// One line for an operator: wall against physical time, and the parts.
    pub fn line(&self) -> String {
        format!(
            "loop {:.2} s for {:.2} s of physics ({:.2}×): {} DM states settling {:.2} s, \
             {} readings integrating {:.2} s, {} frames exposing {:.2} s",
            self.wall_s,
            self.physical_s(),
            self.wall_s / self.physical_s(),
            self.states,
            self.settle_s,
            self.readings,
            self.integration_s,
            self.frames,
            self.exposure_s
        )
    }
}

/// Reads the recording `reader` to its end: the [`Budget`] of its run with
/// the DM's settle time `settle_s` [s] per state (`[dm] settle_ms`).
pub fn budget<R: Read>(reader: RecordingReader<R>, settle_s: f64) -> Result<Budget, RunsError> {
    let mut first_request: Option<u64> = None;
    let mut last = 0u64;
    let mut states = Vec::new();
    let mut b = Budget::default();
    for rec in reader {
        let rec = rec?;
        match rec.topic {
            id if id == Measure::ID => {
                let m: MeasureRequest = bytemuck::pod_read_unaligned(&rec.header);
                first_request.get_or_insert(m.t_write_ns);
            }
            id if id == DmApplied::ID => {
                let h: DmAppliedHeader = bytemuck::pod_read_unaligned(&rec.header);
                states.push(h.t_write_ns);
            }
            id if id == PdReading::ID => {
                let r: PhotodiodeReading = bytemuck::pod_read_unaligned(&rec.header);
                b.readings += 1;
                b.integration_s += integration_s(&r);
                last = last.max(r.t_write_ns);
            }
            id if id == Frame::ID => {
                let f: FrameHeader = bytemuck::pod_read_unaligned(&rec.header);
                b.frames += 1;
                b.exposure_s += f.exposure_s;
                last = last.max(f.t_write_ns);
            }
            _ => {}
        }
    }
    let start = first_request.unwrap_or(last);
    // The DM state the run started from came before its first request.
    b.states = states.iter().filter(|&&t| t > start).count();
    b.settle_s = b.states as f64 * settle_s;
    b.wall_s = last.saturating_sub(start) as f64 * 1e-9;
    Ok(b)
}

/// The [`Budget`] of the run in directory `dir` (its `bus.efcrec`), with
/// the DM's settle time `settle_s` [s] per state.
pub fn of_run(dir: &Path, settle_s: f64) -> Result<Budget, RunsError> {
    budget(open_file(&dir.join("bus.efcrec"))?, settle_s)
}

#[cfg(test)]
mod tests {
    use super::*;
    use efc_bus::recording::{RecordingHeader, RecordingWriter};
    use efc_bus::tap::topic_table;

    /// A recording of: the DM state before the run, a request, two
    /// states, two 10 ms readings and a 5 ms frame; times in ms.
    #[test]
    fn counts_what_came_after_the_first_request() {
        let header = RecordingHeader {
            schema_version: efc_bus::SCHEMA_VERSION,
            start_unix_ns: 0,
            instance: "t".into(),
            topics: topic_table(),
        };
        let mut w = RecordingWriter::new(Vec::new(), &header).unwrap();
        let ms = 1_000_000u64;
        let mut put = |id: u16, bytes: &[u8]| w.write(id, 0, bytes, &[]).unwrap();
        let dm = |t: u64| DmAppliedHeader {
            t_write_ns: t * ms,
            ..Default::default()
        };
        put(DmApplied::ID, bytemuck::bytes_of(&dm(1)));
        let req = MeasureRequest {
            t_write_ns: 10 * ms,
            ..Default::default()
        };
        put(Measure::ID, bytemuck::bytes_of(&req));
        put(DmApplied::ID, bytemuck::bytes_of(&dm(12)));
        put(DmApplied::ID, bytemuck::bytes_of(&dm(30)));
        // 100 samples over 9.9 ms: an integration of 10 ms.
        let reading = |t: u64| PhotodiodeReading {
            t_write_ns: t * ms,
            t0_ns: (t - 11) * ms,
            t1_ns: (t - 11) * ms + 9_900_000,
            n: 100,
            ..Default::default()
        };
        put(PdReading::ID, bytemuck::bytes_of(&reading(25)));
        put(PdReading::ID, bytemuck::bytes_of(&reading(45)));
        let frame = FrameHeader {
            t_write_ns: 60 * ms,
            exposure_s: 0.005,
            ..Default::default()
        };
        put(Frame::ID, bytemuck::bytes_of(&frame));
        let bytes = w.into_inner().unwrap();
        let b = budget(RecordingReader::new(bytes.as_slice()).unwrap(), 0.002).unwrap();
        assert_eq!((b.states, b.readings, b.frames), (2, 2, 1));
        let close = |a: f64, b: f64| (a - b).abs() < 1e-12;
        assert!(close(b.settle_s, 0.004), "{b:?}");
        assert!(close(b.integration_s, 0.020), "{b:?}");
        assert!(close(b.exposure_s, 0.005), "{b:?}");
        assert!(close(b.physical_s(), 0.029), "{b:?}");
        assert!(close(b.wall_s, 0.050), "{b:?}");
        assert!(
            b.line()
                .starts_with("loop 0.05 s for 0.03 s of physics (1.72×)"),
            "{}",
            b.line()
        );
    }
}
