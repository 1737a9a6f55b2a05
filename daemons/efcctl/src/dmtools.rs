//! `efcctl poke` and `efcctl flat`: the operator's DM channels (user, flat),
//! built by [`efc_hw::dm_patterns`] and sent by [`efc_hw::dm_client`], which
//! waits until the DM writer applied them (`efcctl dm` is [`crate::dm_trip`]).

use crate::InputError;
use crate::bus::BusOpts;
use anyhow::bail;
use efc_bus::schema::ChannelRole;
use efc_hw::dm_client;
use efc_hw::dm_patterns::{self, Pattern};
use std::path::PathBuf;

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
    /// With `--file` a cube (a run's `dm_commands.fits`, a plane per
    /// iteration): the plane to apply, 0 the first.
    #[arg(long, requires = "file")]
    plane: Option<usize>,
}

/// `opts` with `--config` defaulting to `config/hcst-t.toml`.
pub fn with_default_config(opts: &BusOpts) -> BusOpts {
    let mut opts = opts.clone();
    (opts.config).get_or_insert_with(|| PathBuf::from("config/hcst-t.toml"));
    opts
}

/// The config `opts` names (default `config/hcst-t.toml`).
fn dm_config(opts: &BusOpts) -> anyhow::Result<efc_config::Config> {
    let path = with_default_config(opts).config.unwrap_or_default();
    Ok(efc_config::Config::load(&path).map_err(|e| InputError(e.to_string()))?)
}

fn input(e: efc_hw::devices::HwError) -> anyhow::Error {
    InputError(e.to_string()).into()
}

fn send_and_wait(opts: &BusOpts, role: ChannelRole, heights: &[f64]) -> anyhow::Result<()> {
    dm_patterns::check_finite(heights).map_err(input)?;
    let node = format!("efcctl-{}-{}", role.name(), std::process::id());
    let outcome = dm_client::send(&with_default_config(opts).open(&node)?, role, heights)?;
    if outcome.failed() {
        bail!("{outcome}");
    }
    println!("{outcome}");
    Ok(())
}

/// Run `efcctl poke`.
pub fn poke(a: &PokeArgs) -> anyhow::Result<()> {
    let cfg = dm_config(&a.opts)?;
    let note = dm_patterns::stroke_note(a.nm, cfg.dm.stroke_min_nm, cfg.dm.stroke_max_nm);
    if let Some(note) = note.filter(|_| !a.zero) {
        eprintln!("efcctl poke: {note}");
    }
    let pattern = Pattern::from_flags(a.zero, a.actuator, a.sine.as_deref()).map_err(input)?;
    let (n, across) = (cfg.optics.dm.n_act, cfg.optics.dm.act_across_pupil);
    let heights = dm_patterns::heights(pattern, n, across, a.nm * 1e-9).map_err(input)?;
    send_and_wait(&a.opts, ChannelRole::User, &heights)
}

/// Run `efcctl flat`.
pub fn flat(a: &FlatArgs) -> anyhow::Result<()> {
    let n = dm_config(&a.opts)?.optics.dm.n_act;
    let file = a.file.as_deref().map(|f| match a.plane {
        Some(p) => dm_patterns::read_flat_plane(f, n, p),
        None => dm_patterns::read_flat(f, n),
    });
    let heights = file.unwrap_or(Ok(vec![0.0; n * n])).map_err(input)?;
    send_and_wait(&a.opts, ChannelRole::Flat, &heights)
}
