//! The schema as data: every message type's layout (size, alignment, the
//! name, offset and type of every field) and every topic's service, header
//! type, payload element and maximum length, for other languages.
//!
//! `efcctl bus schema --json` prints [`describe`] as JSON; the Python
//! package (`python/`) builds its numpy dtypes and ctypes structures from
//! that JSON, so no layout is written twice. Offsets come from
//! [`std::mem::offset_of!`] and field types from the fields themselves
//! (through [`WireField`]), so a description cannot disagree with the
//! `#[repr(C)]` structs of [`crate::schema`]; each struct's fields tile it
//! without gaps (the unit tests check it, and `tests/layout.rs` checks the
//! descriptions against its fixed offsets).
//!
//! ```
//! let s = efc_bus::describe::describe(&efc_bus::BusParams::default(), &Default::default());
//! let frame = s.topics.iter().find(|t| t.topic == "camera/frame").unwrap();
//! assert_eq!(frame.service, "efc/hcst/camera/frame");
//! assert_eq!(frame.element.as_deref(), Some("f32"));
//! let header = s.types.iter().find(|t| t.name == frame.header).unwrap();
//! assert_eq!((header.size, header.fields[6].name, header.fields[6].offset), (64, "width", 48));
//! ```

use crate::endpoint::SCHEMA_ATTRIBUTE;
use crate::schema::*;
use crate::topics::for_each_topic;
use crate::topics::*;
use crate::{BusParams, SCHEMA_VERSION};
use serde::Serialize;
use std::mem::{align_of, offset_of, size_of};

/// A field's primitive type as the schema names it, with the element count
/// of an array field.
pub trait WireField {
    /// Element type: `u8`, `u32`, `i32`, `u64`, `f32` or `f64`.
    const ELEMENT: &'static str;
    /// Elements: 1 for a scalar, N for `[T; N]`.
    const COUNT: usize;
}

macro_rules! wire_scalar {
    ($($t:ty),*) => {$(
        impl WireField for $t {
            const ELEMENT: &'static str = stringify!($t);
            const COUNT: usize = 1;
        }
    )*};
}
wire_scalar!(u8, u32, i32, u64, f32, f64);

impl<T: WireField, const N: usize> WireField for [T; N] {
    const ELEMENT: &'static str = T::ELEMENT;
    const COUNT: usize = N * T::COUNT;
}

/// One field of a message type.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct FieldLayout {
    /// Field name (as in the Rust struct).
    pub name: &'static str,
    /// Offset from the start of the struct [bytes].
    pub offset: usize,
    /// Element type (see [`WireField::ELEMENT`]); little-endian on the wire.
    #[serde(rename = "type")]
    pub element: &'static str,
    /// Elements: 1 for a scalar, N for an array `[T; N]`.
    pub count: usize,
    /// Size of the whole field [bytes].
    pub size: usize,
}

/// The layout of one `#[repr(C)]` message type.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct TypeLayout {
    /// The iceoryx2 type name (`efc_v<version>_<Type>`).
    pub name: &'static str,
    /// Size [bytes].
    pub size: usize,
    /// Alignment [bytes].
    pub align: usize,
    /// The fields, in declaration (= offset) order.
    pub fields: Vec<FieldLayout>,
}

/// The sizing of a topic's service (iceoryx2's limits).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct QosDesc {
    /// Maximum publishers.
    pub publishers: usize,
    /// Maximum subscribers.
    pub subscribers: usize,
    /// Samples buffered per subscriber.
    pub buffer: usize,
    /// Samples delivered to a new subscriber from the past.
    pub history: usize,
}

/// One topic: what a client needs to open its service.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct TopicSchema {
    /// Topic name below `efc/<instance>/`.
    pub topic: &'static str,
    /// The service name in the described instance.
    pub service: String,
    /// Recording id.
    pub id: u16,
    /// `"slice"` (user header + `[element]` payload) or `"message"` (one
    /// fixed struct as payload, no user header).
    pub kind: &'static str,
    /// Type name of the user header (slice) or of the message; a key of
    /// [`SchemaDescription::types`].
    pub header: &'static str,
    /// Payload element type (`f64`, `f32`) of a slice topic; `None` for a message.
    pub element: Option<&'static str>,
    /// Payload element size [bytes], 0 for a message.
    pub element_size: usize,
    /// Longest payload [elements] with the described sizing, 0 for a message.
    pub max_len: usize,
    /// The service's sizing.
    pub qos: QosDesc,
}

/// The slice lengths the description was made with (see [`Sizing`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct SizingDesc {
    /// DM actuators (n²).
    pub actuators: usize,
    /// Camera pixels (width × height).
    pub frame_pixels: usize,
    /// Photodiode samples per block.
    pub photodiode_block: usize,
    /// Largest estimate [complex values].
    pub estimate_values: usize,
    /// Fibers.
    pub fibers: usize,
    /// Spectral channels (wavelengths) at most.
    pub wavelengths: usize,
}

/// A named value of the schema (a flag bit, an enum's wire number).
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct NamedValue {
    /// Name (a Rust constant's or enum variant's).
    pub name: String,
    /// Its value on the wire.
    pub value: u64,
}

/// The whole schema of the bus, for one instance and sizing.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct SchemaDescription {
    /// [`SCHEMA_VERSION`].
    pub schema_version: u32,
    /// The service attribute that must carry the version ([`SCHEMA_ATTRIBUTE`]).
    pub schema_attribute: &'static str,
    /// Service name pattern: `{instance}` and `{topic}` to be replaced.
    pub service_pattern: String,
    /// The instance the topics' `service` names are of.
    pub instance: String,
    /// Sequence number meaning "none" ([`NO_SEQ`]).
    pub no_seq: u64,
    /// The sizing the `max_len` of the topics follow.
    pub sizing: SizingDesc,
    /// Every message type, in topic order, each once.
    pub types: Vec<TypeLayout>,
    /// Every topic, in id order.
    pub topics: Vec<TopicSchema>,
    /// Flag bits and other constants of the header fields.
    pub constants: Vec<NamedValue>,
    /// The wire enums: name → variants with their numbers.
    pub enums: Vec<(&'static str, Vec<NamedValue>)>,
}

/// A field's layout from its offset and (through `_get`) its Rust type.
fn field<S, T: WireField>(name: &'static str, offset: usize, _get: fn(&S) -> &T) -> FieldLayout {
    FieldLayout {
        name,
        offset,
        element: T::ELEMENT,
        count: T::COUNT,
        size: size_of::<T>(),
    }
}

/// Describes a schema type that has the fields listed (every field, in
/// declaration order).
macro_rules! layout {
    ($t:ty; $($f:ident),* $(,)?) => {
        TypeLayout {
            name: type_name::<$t>(),
            size: size_of::<$t>(),
            align: align_of::<$t>(),
            fields: vec![$(field::<$t, _>(stringify!($f), offset_of!($t, $f), |s: &$t| &s.$f)),*],
        }
    };
}

/// Every message type of the schema.
pub fn types() -> Vec<TypeLayout> {
    vec![
        layout!(DmChannelHeader; seq, iteration, cause_seq, t_acq_ns, t_write_ns, role,
            probe_index, probe_sign, n),
        layout!(DmAppliedHeader; applied_seq, channel_seq, iteration, t_acq_ns, t_write_ns,
            t_settled_ns, clipped, rejected, flags, n),
        layout!(TtmCommand; seq, t_write_ns, tip, tilt),
        layout!(TtmApplied; applied_seq, command_seq, t_write_ns, t_settled_ns, tip, tilt,
            clipped, settled),
        layout!(MeasureRequest; req_seq, dm_applied_seq, iteration, t_write_ns, exposure_s, role,
            probe_index, probe_sign, samples, devices, mode, after_channel_seq, band, reserved),
        layout!(PhotodiodeBlockHeader; first_seq, t0_ns, dt_ns, dm_applied_seq, t_write_ns, n,
            fiber, channel, n_channels),
        layout!(PhotodiodeReading; seq, req_seq, dm_applied_seq, t0_ns, t1_ns, t_write_ns, mean,
            variance, n, fiber, saturated, flags),
        layout!(FrameHeader; frame_seq, req_seq, dm_applied_seq, t_acq_ns, t_write_ns,
            exposure_s, width, height, saturated, reserved),
        layout!(EstimateHeader; seq, iteration, t_write_ns, first_req_seq, last_req_seq,
            dm_applied_seq, condition, residual, kind, n, n_wavelengths, has_covariance),
        layout!(LoopStatus; seq, iteration, t_write_ns, ni_smf, ni_camera, dm_rms_m, dm_pv_m,
            t_iteration_s, t_estimate_s, t_control_s, state, mode, faults, dm_states, params_seq,
            gain, log10reg),
        layout!(Heartbeat; seq, t_write_ns, period_ns, name, state, pid, config_sha256),
        layout!(SimDmHeader; applied_seq, t_write_ns, n, reserved),
        layout!(SimTtm; applied_seq, t_write_ns, tip, tilt),
        layout!(SimStateHeader; dm_applied_seq, ttm_applied_seq, t_write_ns, compute_s,
            n_fibers, width, height, drift_steps, n_wavelengths, reserved),
        layout!(ControlRequest; seq, iterations, command, mode, gain, log10reg, probe_min_nm,
            probe_max_nm, pause_s),
        layout!(ControlResponse; request_seq, iteration, state, code, message),
        layout!(SimExpose; dm_applied_seq, t_write_ns),
        layout!(EstimatePlanHeader; seq, iteration, req_seq, dm_applied_seq, t_write_ns, n,
            flags),
        layout!(SpectrumHeader; seq, req_seq, dm_applied_seq, t0_ns, t1_ns, t_write_ns,
            n_channels, n_fibers, n, flags),
        layout!(LoopSpectrumHeader; seq, iteration, t_write_ns, n_channels, n_fibers),
        layout!(LoopParams; seq, request_seq, from_iteration, t_write_ns, gain, log10reg,
            probe_min_nm, probe_max_nm, pause_s),
        layout!(DriverCommand; seq, applied_seq, t_write_ns, kind, n),
        layout!(DriverAck; seq, t_write_ns, status, protocol, message),
    ]
}

fn qos_desc(q: Qos) -> QosDesc {
    QosDesc {
        publishers: q.publishers,
        subscribers: q.subscribers,
        buffer: q.buffer,
        history: q.history,
    }
}

fn slice<T: SliceTopic>(p: &BusParams, s: &Sizing) -> TopicSchema
where
    T::Elem: WireField,
{
    TopicSchema {
        topic: T::NAME,
        service: p.service_name(T::NAME),
        id: T::ID,
        kind: "slice",
        header: type_name::<T::Header>(),
        element: Some(<T::Elem as WireField>::ELEMENT),
        element_size: size_of::<T::Elem>(),
        max_len: T::max_len(s),
        qos: qos_desc(T::QOS),
    }
}

fn message<T: MsgTopic>(p: &BusParams) -> TopicSchema {
    TopicSchema {
        topic: T::NAME,
        service: p.service_name(T::NAME),
        id: T::ID,
        kind: "message",
        header: type_name::<T::Msg>(),
        element: None,
        element_size: 0,
        max_len: 0,
        qos: qos_desc(T::QOS),
    }
}

/// Every topic of the schema in id order, for instance `p` and sizing `s`
/// (the same topics as [`all_topics`]; a unit test checks it).
pub fn topics(p: &BusParams, s: &Sizing) -> Vec<TopicSchema> {
    macro_rules! of_slice {
        ($t:ty) => {
            slice::<$t>(p, s)
        };
    }
    macro_rules! of_msg {
        ($t:ty) => {
            message::<$t>(p)
        };
    }
    for_each_topic!(of_slice, of_msg)
}

fn named(name: &str, value: impl Into<u64>) -> NamedValue {
    NamedValue {
        name: name.to_string(),
        value: value.into(),
    }
}

macro_rules! constants {
    ($($c:ident),* $(,)?) => { vec![$(named(stringify!($c), $c)),*] };
}

macro_rules! enum_values {
    ($e:ty) => {
        (
            stringify!($e),
            <$e>::ALL
                .iter()
                .map(|v| named(&format!("{v:?}"), *v as u32))
                .collect::<Vec<_>>(),
        )
    };
}

/// The schema of instance `p` (its service names) with the slice lengths
/// of `sizing`.
pub fn describe(p: &BusParams, sizing: &Sizing) -> SchemaDescription {
    let pattern = BusParams {
        instance: "{instance}".into(),
        ..p.clone()
    };
    let mut constants = constants!(
        APPLIED_SETTLED,
        APPLIED_SAFE,
        APPLIED_TRIPPED,
        APPLIED_RAMPING,
        DEVICE_PHOTODIODE,
        DEVICE_CAMERA,
        READING_INCOMPLETE,
        READING_TIMEOUT,
        READING_CHANNEL_SATURATED,
        PLAN_MORE,
        PLAN_RETRY,
    );
    // Signed: a probe sign, here as its u32 bit pattern.
    constants.push(named(
        "CLEAR_WITH_CONTROL",
        CLEAR_WITH_CONTROL.unsigned_abs(),
    ));
    constants.push(named("MAX_PLAN_STEPS", MAX_PLAN_STEPS as u64));
    constants.push(named("NAME_LEN", NAME_LEN as u64));
    constants.push(named("SPECTRUM_FIELDS", SPECTRUM_FIELDS as u64));
    constants.push(named("LOOP_SPECTRUM_FIELDS", LOOP_SPECTRUM_FIELDS as u64));
    SchemaDescription {
        schema_version: SCHEMA_VERSION,
        schema_attribute: SCHEMA_ATTRIBUTE,
        service_pattern: pattern.service_name("{topic}"),
        instance: p.instance.clone(),
        no_seq: NO_SEQ,
        sizing: SizingDesc {
            actuators: sizing.actuators,
            frame_pixels: sizing.frame_pixels,
            photodiode_block: sizing.photodiode_block,
            estimate_values: sizing.estimate_values,
            fibers: sizing.fibers,
            wavelengths: sizing.wavelengths,
        },
        types: types(),
        topics: topics(p, sizing),
        constants,
        enums: vec![
            enum_values!(ChannelRole),
            enum_values!(MeasureRole),
            enum_values!(EstimateKind),
            enum_values!(ControlCommand),
            enum_values!(DmCommand),
        ],
    }
}

/// [`describe`] as pretty-printed JSON, ending in a newline.
pub fn describe_json(p: &BusParams, sizing: &Sizing) -> String {
    // Serializing plain structs of strings and integers cannot fail.
    let mut s = serde_json::to_string_pretty(&describe(p, sizing)).unwrap_or_default();
    s.push('\n');
    s
}

/// The description as text: per type its size, alignment and fields, then
/// per topic its service, header type and payload.
pub fn describe_text(p: &BusParams, sizing: &Sizing) -> String {
    use std::fmt::Write;
    let d = describe(p, sizing);
    let mut s = format!(
        "efc bus schema v{} (service attribute {} = \"{}\")\n",
        d.schema_version, d.schema_attribute, d.schema_version
    );
    for t in &d.types {
        let _ = writeln!(s, "\n{} ({} bytes, align {})", t.name, t.size, t.align);
        for f in &t.fields {
            let ty = if f.count == 1 {
                f.element.to_string()
            } else {
                format!("[{}; {}]", f.element, f.count)
            };
            let _ = writeln!(s, "  {:>4}  {:<20} {}", f.offset, f.name, ty);
        }
    }
    let _ = writeln!(s);
    for t in &d.topics {
        let payload = match t.element {
            Some(e) => format!("[{e}] ≤ {}", t.max_len),
            None => "-".into(),
        };
        let _ = writeln!(
            s,
            "{:<28} {:<7} {:<30} {}",
            t.service, t.kind, t.header, payload
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fields_tile_every_type_without_gaps() {
        for t in types() {
            let mut end = 0;
            for f in &t.fields {
                assert_eq!(
                    f.offset, end,
                    "{}::{} starts where the last ended",
                    t.name, f.name
                );
                let elem = match f.element {
                    "u8" => 1,
                    "u32" | "i32" | "f32" => 4,
                    "u64" | "f64" => 8,
                    other => panic!("unknown element type {other}"),
                };
                assert_eq!(f.size, elem * f.count, "{}::{}", t.name, f.name);
                end += f.size;
            }
            assert_eq!(end, t.size, "{}: the fields cover it", t.name);
        }
    }

    #[test]
    fn every_topic_is_described_once_with_its_type() {
        let p = BusParams::default();
        let d = describe(&p, &Sizing::default());
        let all = all_topics();
        assert_eq!(d.topics.len(), all.len());
        for (t, a) in d.topics.iter().zip(&all) {
            assert_eq!((t.topic, t.id, t.header), (a.name, a.id, a.type_name));
            assert_eq!(t.element_size, a.element_size, "{}", t.topic);
            assert_eq!(t.service, p.service_name(a.name));
            let ty = d.types.iter().filter(|x| x.name == t.header).count();
            assert_eq!(ty, 1, "{}: its type is described once", t.topic);
            let size = d.types.iter().find(|x| x.name == t.header).map(|x| x.size);
            assert_eq!(size, Some(a.header_size), "{}", t.topic);
        }
        let mut names: Vec<_> = d.types.iter().map(|t| t.name).collect();
        names.sort();
        names.dedup();
        assert_eq!(names.len(), d.types.len(), "each type once");
        assert!(
            d.types
                .iter()
                .all(|t| d.topics.iter().any(|x| x.header == t.name)),
            "every type is a topic's"
        );
    }

    #[test]
    fn the_service_pattern_gives_the_service_names() {
        let p = BusParams {
            instance: "lab-2".into(),
            ..BusParams::default()
        };
        let d = describe(&p, &Sizing::default());
        assert_eq!(d.service_pattern, "efc/{instance}/{topic}");
        for t in &d.topics {
            let s = d
                .service_pattern
                .replace("{instance}", &d.instance)
                .replace("{topic}", t.topic);
            assert_eq!(s, t.service);
        }
    }

    #[test]
    fn sizing_sets_the_maximum_lengths() {
        let s = Sizing {
            actuators: 1024,
            frame_pixels: 100,
            photodiode_block: 7,
            estimate_values: 3,
            fibers: 2,
            wavelengths: 3,
        };
        let d = describe(&BusParams::default(), &s);
        let len = |name| d.topics.iter().find(|t| t.topic == name).map(|t| t.max_len);
        assert_eq!(len("dm/applied"), Some(1024));
        assert_eq!(len("camera/frame"), Some(100));
        assert_eq!(len("photodiode/samples"), Some(7));
        assert_eq!(len("estimate/field"), Some(15));
        // 2 fibers × (band + 3 wavelengths) + the image.
        assert_eq!(len("sim/state"), Some(108));
        assert_eq!(len("photodiode/spectrum"), Some(2 * 3 * 5));
        assert_eq!(len("loop/status"), Some(0));
    }

    #[test]
    fn json_names_the_field_types_and_enums() {
        let j = describe_json(&BusParams::default(), &Sizing::default());
        let v: serde_json::Value = serde_json::from_str(&j).unwrap();
        assert_eq!(v["schema_version"], SCHEMA_VERSION);
        let hb = v["types"]
            .as_array()
            .unwrap()
            .iter()
            .find(|t| t["name"] == "efc_v7_Heartbeat")
            .unwrap();
        assert_eq!(hb["fields"][3]["name"], "name");
        assert_eq!(hb["fields"][3]["type"], "u8");
        assert_eq!(hb["fields"][3]["count"], 32);
        assert_eq!(v["enums"][0][0], "ChannelRole");
        assert_eq!(v["enums"][0][1][3]["name"], "User");
        assert_eq!(v["enums"][0][1][3]["value"], 3);
        assert!(
            describe_text(&BusParams::default(), &Sizing::default())
                .contains("efc_v7_FrameHeader (64 bytes, align 8)")
        );
    }
}
