//! The wire layout of every message type: size, alignment and the offset of
//! every field are fixed (other languages and recordings depend on them),
//! and each type name carries the schema version; [`describe`]'s layouts
//! (the JSON other languages read) are these.

use efc_bus::describe;
use efc_bus::schema::*;
use efc_bus::topics::{all_topics, type_name};
use std::mem::{align_of, offset_of, size_of};

macro_rules! layout {
    ($t:ty, $size:expr, $align:expr; $($f:ident = $o:expr),* $(,)?) => {{
        assert_eq!(size_of::<$t>(), $size, "size of {}", stringify!($t));
        assert_eq!(align_of::<$t>(), $align, "alignment of {}", stringify!($t));
        $( assert_eq!(offset_of!($t, $f), $o, "offset of {}::{}", stringify!($t), stringify!($f)); )*
        assert_eq!(type_name::<$t>(), format!("efc_v{}_{}", SCHEMA_VERSION, stringify!($t)));
        // The description other languages build their layouts from
        // (efc_bus::describe, `efcctl bus schema --json`) says the same.
        let d = describe::types()
            .into_iter()
            .find(|d| d.name == type_name::<$t>())
            .unwrap_or_else(|| panic!("{} is described", stringify!($t)));
        assert_eq!((d.size, d.align), ($size, $align), "described size of {}", stringify!($t));
        let fields: Vec<(&str, usize)> = d.fields.iter().map(|f| (f.name, f.offset)).collect();
        assert_eq!(fields, vec![$((stringify!($f), $o)),*], "described fields of {}", stringify!($t));
    }};
}

#[test]
fn message_layouts_are_fixed() {
    layout!(DmChannelHeader, 56, 8; seq = 0, iteration = 8, cause_seq = 16, t_acq_ns = 24,
        t_write_ns = 32, role = 40, probe_index = 44, probe_sign = 48, n = 52);
    layout!(DmAppliedHeader, 88, 8; applied_seq = 0, channel_seq = 8, iteration = 40,
        t_acq_ns = 48, t_write_ns = 56, t_settled_ns = 64, clipped = 72, rejected = 76,
        flags = 80, n = 84);
    layout!(TtmCommand, 32, 8; seq = 0, t_write_ns = 8, tip = 16, tilt = 24);
    layout!(TtmApplied, 56, 8; applied_seq = 0, command_seq = 8, t_write_ns = 16,
        t_settled_ns = 24, tip = 32, tilt = 40, clipped = 48, settled = 52);
    layout!(MeasureRequest, 104, 8; req_seq = 0, dm_applied_seq = 8, iteration = 16,
        t_write_ns = 24, exposure_s = 32, role = 40, probe_index = 44, probe_sign = 48,
        samples = 52, devices = 56, mode = 60, after_channel_seq = 64, band = 96,
        reserved = 100);
    layout!(PhotodiodeBlockHeader, 56, 8; first_seq = 0, t0_ns = 8, dt_ns = 16,
        dm_applied_seq = 24, t_write_ns = 32, n = 40, fiber = 44, channel = 48, n_channels = 52);
    layout!(PhotodiodeReading, 80, 8; seq = 0, req_seq = 8, dm_applied_seq = 16, t0_ns = 24,
        t1_ns = 32, t_write_ns = 40, mean = 48, variance = 56, n = 64, fiber = 68,
        saturated = 72, flags = 76);
    layout!(FrameHeader, 64, 8; frame_seq = 0, req_seq = 8, dm_applied_seq = 16, t_acq_ns = 24,
        t_write_ns = 32, exposure_s = 40, width = 48, height = 52, saturated = 56, reserved = 60);
    layout!(EstimateHeader, 80, 8; seq = 0, iteration = 8, t_write_ns = 16, first_req_seq = 24,
        last_req_seq = 32, dm_applied_seq = 40, condition = 48, residual = 56, kind = 64, n = 68,
        n_wavelengths = 72, has_covariance = 76);
    layout!(EstimatePlanHeader, 48, 8; seq = 0, iteration = 8, req_seq = 16,
        dm_applied_seq = 24, t_write_ns = 32, n = 40, flags = 44);
    layout!(LoopStatus, 120, 8; seq = 0, iteration = 8, t_write_ns = 16, ni_smf = 24,
        ni_camera = 32, dm_rms_m = 40, dm_pv_m = 48, t_iteration_s = 56, t_estimate_s = 64,
        t_control_s = 72, state = 80, mode = 84, faults = 88, dm_states = 92, params_seq = 96,
        gain = 104, log10reg = 112);
    layout!(Heartbeat, 96, 8; seq = 0, t_write_ns = 8, period_ns = 16, name = 24, state = 56,
        pid = 60, config_sha256 = 64);
    layout!(SimDmHeader, 24, 8; applied_seq = 0, t_write_ns = 8, n = 16, reserved = 20);
    layout!(SimTtm, 32, 8; applied_seq = 0, t_write_ns = 8, tip = 16, tilt = 24);
    layout!(SimExpose, 16, 8; dm_applied_seq = 0, t_write_ns = 8);
    layout!(SimStateHeader, 56, 8; dm_applied_seq = 0, ttm_applied_seq = 8, t_write_ns = 16,
        compute_s = 24, n_fibers = 32, width = 36, height = 40, drift_steps = 44,
        n_wavelengths = 48, reserved = 52);
    layout!(LoopSpectrumHeader, 32, 8; seq = 0, iteration = 8, t_write_ns = 16,
        n_channels = 24, n_fibers = 28);
    layout!(SpectrumHeader, 64, 8; seq = 0, req_seq = 8, dm_applied_seq = 16, t0_ns = 24,
        t1_ns = 32, t_write_ns = 40, n_channels = 48, n_fibers = 52, n = 56, flags = 60);
    layout!(ControlRequest, 64, 8; seq = 0, iterations = 8, command = 16, mode = 20,
        gain = 24, log10reg = 32, probe_min_nm = 40, probe_max_nm = 48, pause_s = 56);
    layout!(LoopParams, 72, 8; seq = 0, request_seq = 8, from_iteration = 16, t_write_ns = 24,
        gain = 32, log10reg = 40, probe_min_nm = 48, probe_max_nm = 56, pause_s = 64);
    layout!(ControlResponse, 136, 8; request_seq = 0, iteration = 8, state = 16, code = 20,
        message = 24);
    layout!(DriverCommand, 32, 8; seq = 0, applied_seq = 8, t_write_ns = 16, kind = 24, n = 28);
    layout!(DriverAck, 88, 8; seq = 0, t_write_ns = 8, status = 16, protocol = 20, message = 24);
}

#[test]
fn topic_table_is_consistent() {
    let t = all_topics();
    assert_eq!(t.len(), 30);
    for (i, d) in t.iter().enumerate() {
        assert_eq!(d.id as usize, i + 1, "ids are 1.. in order");
        assert!(d.type_name.starts_with(&format!("efc_v{SCHEMA_VERSION}_")));
        assert!(d.qos.buffer >= 8 && d.qos.publishers >= 2, "{}", d.name);
    }
    let mut names: Vec<_> = t.iter().map(|d| d.name).collect();
    names.sort();
    names.dedup();
    assert_eq!(names.len(), 30, "unique names");
}

#[test]
fn heartbeat_names_round_trip_and_truncate() {
    let hb = Heartbeat {
        name: encode_name("efc-dm"),
        ..Default::default()
    };
    assert_eq!(hb.name_str(), "efc-dm");
    let long = "x".repeat(40);
    let hb = Heartbeat {
        name: encode_name(&long),
        ..Default::default()
    };
    assert_eq!(hb.name_str(), "x".repeat(NAME_LEN));
}
