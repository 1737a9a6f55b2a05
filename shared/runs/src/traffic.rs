//! What a bus run's recording (`bus.efcrec`) holds for the per-iteration
//! products ([`crate::cubes`]): the DM state of each iteration's unprobed
//! measurement ([`DmPlane`]), the field estimates ([`EstimateRow`]) and the
//! camera frames ([`FrameRow`]), each with its iteration where the
//! measurement requests say it.

use crate::RunsError;
use efc_bus::recording::RecordingReader;
use efc_bus::schema::{
    DmAppliedHeader, EstimateHeader, FrameHeader, LoopStatus, MeasureRequest, MeasureRole,
    PhotodiodeReading,
};
use efc_bus::topics::{DmApplied, Estimate, Frame, Measure, PdReading, Status, Topic};
use std::collections::BTreeMap;
use std::path::Path;

/// The DM state an iteration's (last) unprobed measurement was taken under:
/// plane 0 is the start, plane k the state after k corrections.
#[derive(Debug, Clone, PartialEq)]
pub struct DmPlane {
    /// The iteration.
    pub iteration: u64,
    /// The state's `dm/applied` sequence number (None: not a bus run's).
    pub applied_seq: Option<u64>,
    /// The actuator heights [m], actuator k = row × n + column.
    pub heights_m: Vec<f64>,
    /// The SMF NI the loop reported for the iteration (NaN: none).
    pub ni_smf: f64,
    /// When the state was recorded [ns since the Unix epoch].
    pub t_unix_ns: u64,
}

/// One `estimate/field` message.
#[derive(Debug, Clone, PartialEq)]
pub struct EstimateRow {
    /// Its header.
    pub header: EstimateHeader,
    /// Its payload: `n` complex values (re, im) in the model's √power
    /// units, then, with covariances, `n` triples [model power units].
    pub values: Vec<f64>,
    /// When it was recorded [ns since the Unix epoch].
    pub t_unix_ns: u64,
}

/// One `camera/frame` message.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameRow {
    /// Its header.
    pub header: FrameHeader,
    /// The iteration of its request (None: no request known).
    pub iteration: Option<u64>,
    /// The role of its request (None: unknown).
    pub role: Option<MeasureRole>,
    /// The pixels [ADU], row-major, `width × height`.
    pub pixels: Vec<f32>,
    /// When it was recorded [ns since the Unix epoch].
    pub t_unix_ns: u64,
}

/// What [`read`] takes from a recording.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Traffic {
    /// One plane per iteration with an unprobed measurement, by iteration.
    pub dm_planes: Vec<DmPlane>,
    /// The estimates, in recorded order.
    pub estimates: Vec<EstimateRow>,
    /// The frames, in recorded order.
    pub frames: Vec<FrameRow>,
    /// Records whose header or payload could not be read as their topic's
    /// (another schema), skipped.
    pub skipped: usize,
}

fn pod<T: bytemuck::Pod>(b: &[u8]) -> Option<T> {
    bytemuck::try_pod_read_unaligned(b).ok()
}

fn elems<T: bytemuck::Pod>(b: &[u8]) -> Option<Vec<T>> {
    let size = std::mem::size_of::<T>();
    b.len()
        .is_multiple_of(size)
        .then(|| b.chunks_exact(size).filter_map(pod).collect())
}

/// Reads the recording at `path` (to its end, or to its first bad record:
/// a run that ended badly keeps what came before).
pub fn read(path: &Path) -> Result<Traffic, RunsError> {
    let file =
        std::fs::File::open(path).map_err(RunsError::io(format!("opening {}", path.display())))?;
    let reader = RecordingReader::new(std::io::BufReader::new(file))
        .map_err(|e| RunsError::Failed(format!("{}: {e}", path.display())))?;
    let start = reader.header().start_unix_ns;
    let mut t = Traffic::default();
    let mut roles: BTreeMap<u64, (u64, Option<MeasureRole>)> = BTreeMap::new();
    let mut states: BTreeMap<u64, (Vec<f64>, u64)> = BTreeMap::new();
    // Per iteration, the state of its last unprobed measurement.
    let mut unprobed: BTreeMap<u64, u64> = BTreeMap::new();
    let mut ni: BTreeMap<u64, f64> = BTreeMap::new();
    let mut seen = |req: u64, state: u64, roles: &BTreeMap<u64, (u64, Option<MeasureRole>)>| {
        if let Some((it, Some(MeasureRole::Unprobed))) = roles.get(&req) {
            unprobed.insert(*it, state);
        }
    };
    for rec in reader {
        let Ok(rec) = rec else { break };
        let at = start.saturating_add(rec.t_ns);
        let ok = match rec.topic {
            Measure::ID => pod::<MeasureRequest>(&rec.header).map(|m| {
                roles.insert(m.req_seq, (m.iteration, MeasureRole::from_u32(m.role)));
            }),
            DmApplied::ID => pod::<DmAppliedHeader>(&rec.header)
                .zip(elems::<f64>(&rec.payload))
                .map(|(h, u)| {
                    states.insert(h.applied_seq, (u, at));
                }),
            PdReading::ID => pod::<PhotodiodeReading>(&rec.header)
                .map(|r| seen(r.req_seq, r.dm_applied_seq, &roles)),
            Status::ID => pod::<LoopStatus>(&rec.header).map(|s| {
                if s.ni_smf.is_finite() {
                    ni.insert(s.iteration, s.ni_smf);
                }
            }),
            Estimate::ID => pod::<EstimateHeader>(&rec.header)
                .zip(elems::<f64>(&rec.payload))
                .map(|(header, values)| {
                    t.estimates.push(EstimateRow {
                        header,
                        values,
                        t_unix_ns: at,
                    });
                }),
            Frame::ID => pod::<FrameHeader>(&rec.header)
                .zip(elems::<f32>(&rec.payload))
                .map(|(header, pixels)| {
                    seen(header.req_seq, header.dm_applied_seq, &roles);
                    let role = roles.get(&header.req_seq);
                    t.frames.push(FrameRow {
                        header,
                        iteration: role.map(|r| r.0),
                        role: role.and_then(|r| r.1),
                        pixels,
                        t_unix_ns: at,
                    });
                }),
            _ => Some(()),
        };
        t.skipped += usize::from(ok.is_none());
    }
    for (iteration, seq) in unprobed {
        if let Some((heights_m, t_unix_ns)) = states.get(&seq) {
            t.dm_planes.push(DmPlane {
                iteration,
                applied_seq: Some(seq),
                heights_m: heights_m.clone(),
                ni_smf: ni.get(&iteration).copied().unwrap_or(f64::NAN),
                t_unix_ns: *t_unix_ns,
            });
        }
    }
    Ok(t)
}

#[cfg(test)]
mod tests {
    use super::*;
    use efc_bus::recording::{RecordingHeader, create_file};

    #[test]
    fn each_iteration_plane_is_its_last_unprobed_state() {
        let dir = crate::scratch("traffic");
        let path = dir.join("r.efcrec");
        let header = RecordingHeader {
            schema_version: efc_bus::SCHEMA_VERSION,
            start_unix_ns: 1_000_000_000,
            instance: "t".into(),
            topics: efc_bus::tap::topic_table(),
        };
        let mut w = create_file(&path, &header).unwrap();
        let mut t = 0;
        let mut put = |w: &mut efc_bus::recording::RecordingWriter<_>, id, h: &[u8], p: &[u8]| {
            t += 10;
            w.write(id, t, h, p).unwrap();
        };
        // States 10..=13, state s's heights all s [m].
        for s in 10..=13u64 {
            let h = DmAppliedHeader {
                applied_seq: s,
                n: 4,
                ..Default::default()
            };
            let u = [s as f64; 4];
            put(
                &mut w,
                DmApplied::ID,
                bytemuck::bytes_of(&h),
                bytemuck::cast_slice(&u),
            );
        }
        // Iteration 0: unprobed (request 1, state 10), a probe (2, 11);
        // iteration 1 unprobed (3, 12), retried (4, 13). A frame of an
        // unknown request (9).
        for (req, it, role, state) in [(1, 0, 0, 10), (2, 0, 1, 11), (3, 1, 0, 12), (4, 1, 0, 13)] {
            let m = MeasureRequest {
                req_seq: req,
                iteration: it,
                role,
                ..Default::default()
            };
            put(&mut w, Measure::ID, bytemuck::bytes_of(&m), &[]);
            let r = PhotodiodeReading {
                req_seq: req,
                dm_applied_seq: state,
                ..Default::default()
            };
            put(&mut w, PdReading::ID, bytemuck::bytes_of(&r), &[]);
        }
        for (req, frame_seq) in [(2, 0u64), (9, 1)] {
            let f = FrameHeader {
                frame_seq,
                req_seq: req,
                width: 1,
                height: 1,
                ..Default::default()
            };
            put(
                &mut w,
                Frame::ID,
                bytemuck::bytes_of(&f),
                bytemuck::cast_slice(&[5.0f32]),
            );
        }
        let s = LoopStatus {
            iteration: 1,
            ni_smf: 3e-9,
            ..Default::default()
        };
        put(&mut w, Status::ID, bytemuck::bytes_of(&s), &[]);
        w.into_inner().unwrap();
        let got = read(&path).unwrap();
        let planes: Vec<(u64, Option<u64>, f64)> = got
            .dm_planes
            .iter()
            .map(|p| (p.iteration, p.applied_seq, p.heights_m[0]))
            .collect();
        assert_eq!(planes, [(0, Some(10), 10.0), (1, Some(13), 13.0)]);
        assert!(got.dm_planes[0].ni_smf.is_nan());
        assert_eq!(got.dm_planes[1].ni_smf, 3e-9);
        assert_eq!(got.dm_planes[0].t_unix_ns, 1_000_000_010); // state 10's record
        let frames: Vec<_> = got.frames.iter().map(|f| (f.iteration, f.role)).collect();
        assert_eq!(frames, [(Some(0), Some(MeasureRole::Probe)), (None, None)]);
        assert_eq!(got.skipped, 0);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
