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
