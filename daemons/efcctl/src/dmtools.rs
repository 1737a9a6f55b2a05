//! `efcctl poke` and `efcctl flat`: the operator's DM channels (user and
//! flat). The DM writer validates what they send like any command; these
//! tools wait until it is applied and report what the DM did with it
//! (`efcctl dm` is [`crate::dm_trip`]).

use crate::InputError;
use crate::bus::BusOpts;
use anyhow::bail;
use efc_bus::SlicePublisher;
use efc_bus::clock::now_ns;
use efc_bus::schema::{APPLIED_SAFE, APPLIED_TRIPPED, ChannelRole, DmChannelHeader};
use efc_bus::topics::{DmApplied, DmFlat, DmUser, SliceTopic};
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// Arguments of `efcctl poke`.
#[derive(clap::Args, Debug)]
pub struct PokeArgs {
    #[command(flatten)]
    opts: BusOpts,
    /// Actuator index (row·n + col) to poke.
    #[arg(long, conflicts_with_all = ["sine", "zero"])]
    actuator: Option<usize>,
    /// A sinusoid of (fx, fy) cycles per pupil diameter, e.g. `--sine 3,2`.
    #[arg(long, value_delimiter = ',', conflicts_with = "zero",
          allow_negative_numbers = true, value_parser = crate::flags::finite("cycles/D"))]
    sine: Option<Vec<f64>>,
    /// Clear the user channel.
    #[arg(long)]
    zero: bool,
    /// Height of the poke or amplitude of the sinusoid [nm].
    #[arg(long, default_value_t = 5.0, allow_negative_numbers = true, value_parser = crate::flags::finite("nm"))]
    nm: f64,
}

/// Arguments of `efcctl flat`.
#[derive(clap::Args, Debug)]
pub struct FlatArgs {
    #[command(flatten)]
    opts: BusOpts,
    /// FITS image of n×n heights [m] (none: zero).
    #[arg(long)]
    file: Option<PathBuf>,
}

/// `opts` with `--config` defaulting to `config/hcst-t.toml`.
pub fn with_default_config(opts: &BusOpts) -> BusOpts {
    BusOpts {
        config: Some(
            opts.config
                .clone()
                .unwrap_or_else(|| PathBuf::from("config/hcst-t.toml")),
        ),
        ..opts.clone()
    }
}

/// The DM's stroke `[dm] stroke_min_nm, stroke_max_nm` [nm] of the config
/// `opts` names.
fn stroke_nm(opts: &BusOpts) -> anyhow::Result<(f64, f64)> {
    let path = opts
        .config
        .clone()
        .unwrap_or_else(|| PathBuf::from("config/hcst-t.toml"));
    let cfg = efc_config::Config::load(&path).map_err(|e| InputError(e.to_string()))?;
    Ok((cfg.dm.stroke_min_nm, cfg.dm.stroke_max_nm))
}

fn geometry(opts: &BusOpts) -> anyhow::Result<(usize, f64)> {
    let path = opts
        .config
        .clone()
        .unwrap_or_else(|| PathBuf::from("config/hcst-t.toml"));
    let cfg = efc_config::Config::load(&path).map_err(|e| InputError(e.to_string()))?;
    Ok((cfg.optics.dm.n_act, cfg.optics.dm.act_across_pupil))
}

fn send_and_wait<T: SliceTopic<Header = DmChannelHeader, Elem = f64>>(
    opts: &BusOpts,
    role: ChannelRole,
    heights: &[f64],
) -> anyhow::Result<()> {
    if let Some((i, v)) = heights.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        return Err(InputError(format!("height {i} is {v}: not sent")).into());
    }
    let opts = with_default_config(opts);
    let bus = opts.open(&format!("efcctl-{}-{}", role.name(), std::process::id()))?;
    let applied = bus.subscriber::<DmApplied>()?;
    // The newest state's flags (a tripped writer applies nothing new).
    let mut flags = 0;
    while let Some(s) = applied.receive()? {
        flags = s.header().flags;
    }
    let publisher: SlicePublisher<T> = bus.publisher::<T>()?;
    let seq = now_ns();
    publisher.send(
        &DmChannelHeader {
            seq,
            iteration: 0,
            cause_seq: u64::MAX,
            t_acq_ns: now_ns(),
            t_write_ns: now_ns(),
            role: role as u32,
            probe_index: -1,
            probe_sign: 0,
            n: heights.len() as u32,
        },
        heights,
    )?;
    let t0 = Instant::now();
    let idx = ChannelRole::ALL
        .iter()
        .position(|r| *r == role)
        .unwrap_or(0);
    loop {
        while let Some(s) = applied.receive()? {
            let h = s.header();
            if h.channel_seq[idx] == seq {
                let peak = s.payload().iter().fold(0.0f64, |m, v| m.max(v.abs()));
                println!(
                    "applied as state {} ({} clipped, {} rejected so far), largest height {:.2} nm",
                    h.applied_seq,
                    h.clipped,
                    h.rejected,
                    peak * 1e9
                );
                return Ok(());
            }
            flags = h.flags;
            if h.flags & APPLIED_SAFE != 0
                && h.flags & APPLIED_TRIPPED == 0
                && t0.elapsed() > Duration::from_millis(500)
            {
                bail!(
                    "the DM writer is in its safe state and holds commands (is efc-supervisor up?)"
                );
            }
        }
        if flags & APPLIED_TRIPPED != 0 && t0.elapsed() > Duration::from_millis(500) {
            println!(
                "the loop is tripped open: the DM holds its safe state; the {} channel is \
                 taken and applied after `efcctl dm reset`",
                role.name()
            );
            return Ok(());
        }
        if t0.elapsed() > Duration::from_secs(5) {
            bail!(
                "the DM writer did not apply the {} channel within 5 s (is the instance up? `efcctl status`)",
                role.name()
            );
        }
        applied.wait(Duration::from_millis(50))?;
    }
}

/// Run `efcctl poke`.
pub fn poke(a: &PokeArgs) -> anyhow::Result<()> {
    let (n, across) = geometry(&a.opts)?;
    let (lo, hi) = stroke_nm(&a.opts)?;
    if !a.zero && a.nm.is_finite() && !(lo..=hi).contains(&a.nm) && !(lo..=hi).contains(&-a.nm) {
        eprintln!(
            "efcctl poke: --nm {} is beyond the DM's stroke ({lo} … {hi} nm, [dm] stroke_min_nm, \
             stroke_max_nm): the DM writer clips it",
            a.nm
        );
    }
    let h = a.nm * 1e-9;
    let heights: Vec<f64> = if a.zero {
        vec![0.0; n * n]
    } else if let Some(k) = a.actuator {
        if k >= n * n {
            return Err(InputError(format!("actuator {k} outside the {n}×{n} DM")).into());
        }
        (0..n * n).map(|i| if i == k { h } else { 0.0 }).collect()
    } else if let Some(f) = &a.sine {
        if f.len() != 2 {
            return Err(InputError(format!("--sine takes FX,FY, got {} values", f.len())).into());
        }
        let c = (n as f64 - 1.0) / 2.0;
        (0..n * n)
            .map(|k| {
                let (x, y) = (((k % n) as f64 - c) / across, ((k / n) as f64 - c) / across);
                h * (2.0 * std::f64::consts::PI * (f[0] * x + f[1] * y)).cos()
            })
            .collect()
    } else {
        return Err(InputError("poke needs --actuator K, --sine FX,FY or --zero".into()).into());
    };
    send_and_wait::<DmUser>(&a.opts, ChannelRole::User, &heights)
}

/// Run `efcctl flat`.
pub fn flat(a: &FlatArgs) -> anyhow::Result<()> {
    let (n, _) = geometry(&a.opts)?;
    let heights = match &a.file {
        None => vec![0.0; n * n],
        Some(f) => {
            let (img, _) =
                efc_io::fits::read(f).map_err(|e| InputError(format!("{}: {e}", f.display())))?;
            if img.width != n || img.height != n {
                return Err(InputError(format!(
                    "{}: {}×{} image for a {n}×{n} DM",
                    f.display(),
                    img.width,
                    img.height
                ))
                .into());
            }
            (0..n * n)
                .map(|k| img.get(k % n, k / n).unwrap_or(f64::NAN))
                .collect()
        }
    };
    send_and_wait::<DmFlat>(&a.opts, ChannelRole::Flat, &heights)
}
