//! The DM writer's safety logic: the last line of defence between the bus and
//! a real deformable mirror.
//!
//! The DM writer sums four channels of actuator heights [m] — flat, control,
//! probe and user ([`ChannelRole::ALL`] order) — into the command it writes
//! to the DM. A NaN or a runaway command can damage a real DM, so
//! [`DmGuard`] checks every channel command when it arrives and every summed
//! command before it is written:
//!
//! 1. a channel command of the wrong length or with a non-finite height is
//!    refused whole ([`Rejection`]) and counted;
//! 2. a summed height that is not finite (finite channels can overflow,
//!    `1e308 + 1e308`) is replaced by the height last written;
//! 3. every height is clipped into the actuator's stroke `[min, max]`;
//! 4. every actuator's change from the height last written is limited to
//!    `±max_step`, so a big request ramps over several writes;
//! 5. too many stroke-clipped actuators in too many consecutive commands
//!    *trip* the loop open: the control channel is zeroed and refused until
//!    the operator resets the trip ([`DmGuard::try_reset_trip`], refused
//!    while the other channels alone would still clip too many); the DM
//!    writer puts the DM in its safe state meanwhile.
//!
//! Safe states ([`SafeState`]) bypass the step limit: they must be reachable
//! at once. Everything here is pure (no I/O, no clocks), so the DM writer
//! daemon owns the timing and the device, and this logic is unit- and
//! property-tested on its own.

use efc_bus::schema::{ChannelRole, NO_SEQ};

/// What the DM is put in when the writer stops, loses the supervisor or
/// fails: a set of actuator heights [m] written without step limiting.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SafeState {
    /// Keep the heights last written [m] (the DM does not move).
    Hold,
    /// The flat channel's heights [m], clipped into the stroke limits.
    Flat,
    /// Zero height on every actuator [m], clamped into the stroke limits
    /// (an actuator whose range excludes 0 goes to its nearest limit).
    Zero,
}

/// Limits of the DM writer: per-actuator stroke [m], the largest change per
/// write [m], and the rule that trips the loop open.
///
/// The stroke range `[min_m[k], max_m[k]]` need not contain 0: zero heights
/// are then clamped into it (see [`SafeState::Zero`]), as is any command.
#[derive(Debug, Clone, PartialEq)]
pub struct DmLimits {
    /// Number of actuators of the DM (length of every height vector).
    pub n_actuators: usize,
    /// Per-actuator lower stroke limit [m], `n_actuators` long.
    pub min_m: Vec<f64>,
    /// Per-actuator upper stroke limit [m], `n_actuators` long; strictly
    /// above `min_m`.
    pub max_m: Vec<f64>,
    /// Largest change of one actuator between two consecutive writes [m],
    /// finite and > 0.
    pub max_step_m: f64,
    /// Fraction of actuators (dimensionless, in (0, 1]) clipped by stroke
    /// above which a command counts as having "too many" clipped.
    pub trip_fraction: f64,
    /// Number of consecutive commands with too many clipped actuators that
    /// trip the loop open (≥ 1).
    pub trip_updates: u32,
}

impl DmLimits {
    /// Limits with the same stroke `[min_m, max_m]` [m] on all `n`
    /// actuators, a step limit `max_step_m` [m] per write, and the trip rule
    /// (`trip_fraction` of the actuators clipped for `trip_updates`
    /// consecutive commands). Not validated: see [`DmLimits::validate`].
    pub fn uniform(
        n: usize,
        min_m: f64,
        max_m: f64,
        max_step_m: f64,
        trip_fraction: f64,
        trip_updates: u32,
    ) -> Self {
        Self {
            n_actuators: n,
            min_m: vec![min_m; n],
            max_m: vec![max_m; n],
            max_step_m,
            trip_fraction,
            trip_updates,
        }
    }

    /// Checks that the limits describe a usable DM: at least one actuator;
    /// stroke vectors of length `n_actuators`, finite, with `min < max` per
    /// actuator; a finite step limit > 0 [m]; `trip_fraction` in (0, 1];
    /// `trip_updates` ≥ 1. The first problem found is returned.
    pub fn validate(&self) -> Result<(), LimitsError> {
        let n = self.n_actuators;
        if n == 0 {
            return Err(LimitsError::NoActuators);
        }
        for (field, v) in [("min_m", &self.min_m), ("max_m", &self.max_m)] {
            if v.len() != n {
                return Err(LimitsError::WrongLength {
                    field,
                    got: v.len(),
                    expected: n,
                });
            }
            if let Some((index, &value)) = v.iter().enumerate().find(|(_, x)| !x.is_finite()) {
                return Err(LimitsError::NonFinite {
                    field,
                    index,
                    value,
                });
            }
        }
        if let Some((index, (&min_m, &max_m))) = self
            .min_m
            .iter()
            .zip(&self.max_m)
            .enumerate()
            .find(|(_, (lo, hi))| lo >= hi)
        {
            return Err(LimitsError::EmptyStroke {
                index,
                min_m,
                max_m,
            });
        }
        if !(self.max_step_m.is_finite() && self.max_step_m > 0.0) {
            return Err(LimitsError::BadMaxStep {
                max_step_m: self.max_step_m,
            });
        }
        if !(self.trip_fraction > 0.0 && self.trip_fraction <= 1.0) {
            return Err(LimitsError::BadTripFraction {
                trip_fraction: self.trip_fraction,
            });
        }
        if self.trip_updates == 0 {
            return Err(LimitsError::ZeroTripUpdates);
        }
        Ok(())
    }
}

/// Why a set of [`DmLimits`] is unusable; names the field and the reason.
#[derive(Debug, Clone, thiserror::Error, PartialEq)]
pub enum LimitsError {
    /// `n_actuators` is 0: a DM has at least one actuator.
    #[error("DM limits: n_actuators is 0")]
    NoActuators,
    /// A per-actuator stroke vector (`min_m` or `max_m`) does not have
    /// `n_actuators` entries.
    #[error("DM limits: {field} has {got} entries, expected n_actuators = {expected}")]
    WrongLength {
        /// Name of the field (`"min_m"` or `"max_m"`).
        field: &'static str,
        /// Its length.
        got: usize,
        /// `n_actuators`.
        expected: usize,
    },
    /// A stroke limit [m] is NaN or infinite.
    #[error("DM limits: {field}[{index}] = {value} m is not finite")]
    NonFinite {
        /// Name of the field (`"min_m"` or `"max_m"`).
        field: &'static str,
        /// First offending actuator.
        index: usize,
        /// Its value [m].
        value: f64,
    },
    /// An actuator's stroke range is empty or a single point
    /// (`min_m ≥ max_m`).
    #[error("DM limits: actuator {index} has min_m = {min_m} m ≥ max_m = {max_m} m")]
    EmptyStroke {
        /// First offending actuator.
        index: usize,
        /// Its lower limit [m].
        min_m: f64,
        /// Its upper limit [m].
        max_m: f64,
    },
    /// `max_step_m` is not a finite positive height [m].
    #[error("DM limits: max_step_m = {max_step_m} m is not finite and > 0")]
    BadMaxStep {
        /// The value given [m].
        max_step_m: f64,
    },
    /// `trip_fraction` is not in (0, 1].
    #[error("DM limits: trip_fraction = {trip_fraction} is not in (0, 1]")]
    BadTripFraction {
        /// The value given (dimensionless).
        trip_fraction: f64,
    },
    /// `trip_updates` is 0: at least one command must be clipped to trip.
    #[error("DM limits: trip_updates is 0, must be ≥ 1")]
    ZeroTripUpdates,
}

/// Why a channel command (a vector of actuator heights [m]) was refused. The
/// whole command is refused: nothing of it is used, and the channel keeps its
/// previous heights.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Rejection {
    /// The command does not have one height per actuator.
    #[error("{} channel command has {got} heights, expected {expected}", role.name())]
    WrongLength {
        /// Channel of the command.
        role: ChannelRole,
        /// Number of heights received.
        got: usize,
        /// Number of actuators of the DM.
        expected: usize,
    },
    /// A height is NaN or infinite.
    #[error("{} channel command height [{index}] = {value} m is not finite", role.name())]
    NonFinite {
        /// Channel of the command.
        role: ChannelRole,
        /// First offending actuator.
        index: usize,
        /// Its value [m].
        value: f64,
    },
    /// A control command arrived while the loop is tripped open
    /// (see [`DmGuard::reset_trip`]).
    #[error("{} channel command refused: the loop is tripped open", role.name())]
    Tripped {
        /// Channel of the command (always [`ChannelRole::Control`]).
        role: ChannelRole,
    },
}

/// The command to write to the DM, with what was done to it.
#[derive(Debug, Clone, PartialEq)]
pub struct Command {
    /// Actuator heights to write [m], one per actuator, finite, within the
    /// stroke limits and within `±max_step_m` of the heights last written.
    pub heights_m: Vec<f64>,
    /// Number of actuators whose summed height was clipped into the stroke
    /// limits.
    pub clipped_stroke: u32,
    /// Number of actuators whose change was limited to `±max_step_m`.
    pub clipped_step: u32,
    /// Number of actuators whose summed height was not finite (overflow) and
    /// was replaced by the height last written.
    pub non_finite_sum: u32,
    /// Whether the loop is tripped open (true in the command that trips it
    /// and in every command after, until [`DmGuard::reset_trip`]).
    pub tripped: bool,
}

/// The DM writer's validation and summing logic: four channels of actuator
/// heights [m], the heights last written [m], the rejection count and the
/// trip state. Pure: no I/O, no clocks.
///
/// Invariants: every channel holds `n_actuators` finite heights; the heights
/// last written are finite and within the stroke limits.
#[derive(Debug, Clone)]
pub struct DmGuard {
    limits: DmLimits,
    /// Channel heights [m], in [`ChannelRole::ALL`] order.
    channels: [Vec<f64>; 4],
    /// `seq` of the last accepted command per channel, or [`NO_SEQ`].
    seqs: [u64; 4],
    /// Heights last written [m].
    last: Vec<f64>,
    rejected: u64,
    tripped: bool,
    /// Consecutive commands with too many stroke-clipped actuators.
    over_count: u32,
}

/// Index of a channel in [`ChannelRole::ALL`] order.
fn slot(role: ChannelRole) -> usize {
    match role {
        ChannelRole::Flat => 0,
        ChannelRole::Control => 1,
        ChannelRole::Probe => 2,
        ChannelRole::User => 3,
    }
}

impl DmGuard {
    /// A guard for a DM with these limits, after validating them. All
    /// channels start at zero height [m]; the heights last written start at
    /// zero clamped into the stroke limits (what [`SafeState::Zero`] gives).
    pub fn new(limits: DmLimits) -> Result<Self, LimitsError> {
        limits.validate()?;
        let n = limits.n_actuators;
        let last = zeros_clamped(&limits);
        Ok(Self {
            channels: std::array::from_fn(|_| vec![0.0; n]),
            seqs: [NO_SEQ; 4],
            last,
            rejected: 0,
            tripped: false,
            over_count: 0,
            limits,
        })
    }

    /// The limits (stroke [m], step [m], trip rule) this guard enforces.
    pub fn limits(&self) -> &DmLimits {
        &self.limits
    }

    /// Stores a channel's new actuator heights [m] (`seq` is the command's
    /// sequence number, reported by [`DmGuard::channel_seq`]) after checking
    /// them: one height per actuator, all finite, and for the control
    /// channel the loop not tripped. On `Err` nothing changes except the
    /// rejection count, which is incremented.
    pub fn set_channel(
        &mut self,
        role: ChannelRole,
        heights_m: &[f64],
        seq: u64,
    ) -> Result<(), Rejection> {
        let checked = self.check(role, heights_m);
        match checked {
            Ok(()) => {
                let i = slot(role);
                self.channels[i].copy_from_slice(heights_m);
                self.seqs[i] = seq;
            }
            Err(_) => self.rejected = self.rejected.saturating_add(1),
        }
        checked
    }

    /// Whether `heights_m` [m] would be accepted on channel `role` now
    /// (length, finiteness, a trip), without taking it: a command held for
    /// later is refused on arrival for what it already is.
    pub fn check(&self, role: ChannelRole, heights_m: &[f64]) -> Result<(), Rejection> {
        if self.tripped && role == ChannelRole::Control {
            return Err(Rejection::Tripped { role });
        }
        check_command(role, heights_m, self.limits.n_actuators)
    }

    /// The current actuator heights [m] of a channel (zeros until its first
    /// accepted command; the control channel is zeroed by a trip).
    pub fn channel(&self, role: ChannelRole) -> &[f64] {
        &self.channels[slot(role)]
    }

    /// `seq` of the last accepted command per channel, in
    /// [`ChannelRole::ALL`] order; `u64::MAX` ([`NO_SEQ`]) if none yet. A
    /// trip discards the control command, so the control entry goes back to
    /// `u64::MAX` until a new control command is accepted.
    pub fn channel_seq(&self) -> [u64; 4] {
        self.seqs
    }

    /// The next command to write [m]. Per actuator: the sum of the channels
    /// in [`ChannelRole::ALL`] order (f64 addition, so in-limit commands pass
    /// bit-exactly); a non-finite sum (finite channels can overflow, e.g.
    /// `1e308 + 1e308`) is replaced by the height last written and counted;
    /// then it is clipped into `[min_m, max_m]` (counted); then its change
    /// from the height last written is limited to `±max_step_m` (counted;
    /// exact up to one rounding of `last ± max_step_m`).
    ///
    /// Then the trip rule: a command with more than `trip_fraction ·
    /// n_actuators` stroke-clipped actuators increments a counter, any other
    /// resets it; when the counter reaches `trip_updates` the loop trips
    /// open: the control channel is zeroed and the command is recomputed
    /// without it, so the command returned (with `tripped` set, its counts
    /// those of the recomputed command) already has the loop open. While
    /// tripped the control channel stays zero.
    ///
    /// The result becomes the heights last written: the caller writes exactly
    /// this to the DM.
    pub fn command(&mut self) -> Command {
        let mut cmd = self.compose();
        if !self.tripped {
            let too_many = f64::from(cmd.clipped_stroke)
                > self.limits.trip_fraction * self.limits.n_actuators as f64;
            self.over_count = if too_many {
                self.over_count.saturating_add(1)
            } else {
                0
            };
            if self.over_count >= self.limits.trip_updates {
                self.trip();
                cmd = self.compose();
            }
        }
        cmd.tripped = self.tripped;
        self.last.copy_from_slice(&cmd.heights_m);
        cmd
    }

    /// Opens the loop: zeroes and forgets the control command.
    fn trip(&mut self) {
        self.tripped = true;
        self.over_count = 0;
        let i = slot(ChannelRole::Control);
        self.channels[i].fill(0.0);
        self.seqs[i] = NO_SEQ;
    }

    /// The summed, validated, clipped and step-limited command, without
    /// changing any state.
    fn compose(&self) -> Command {
        let lim = &self.limits;
        let step = lim.max_step_m;
        let mut cmd = Command {
            heights_m: Vec::with_capacity(lim.n_actuators),
            clipped_stroke: 0,
            clipped_step: 0,
            non_finite_sum: 0,
            tripped: self.tripped,
        };
        for k in 0..lim.n_actuators {
            let last = self.last[k];
            // Sum in ChannelRole::ALL order: ((flat + control) + probe) + user.
            let [flat, control, probe, user] = &self.channels;
            let mut h = flat[k] + control[k] + probe[k] + user[k];
            if !h.is_finite() {
                h = last;
                cmd.non_finite_sum = cmd.non_finite_sum.saturating_add(1);
            }
            let (lo, hi) = (lim.min_m[k], lim.max_m[k]);
            if h < lo {
                h = lo;
                cmd.clipped_stroke = cmd.clipped_stroke.saturating_add(1);
            } else if h > hi {
                h = hi;
                cmd.clipped_stroke = cmd.clipped_stroke.saturating_add(1);
            }
            // `h` and `last` are both within [lo, hi]; moving from `last`
            // towards `h` by at most `step` stays between them (the `min`/
            // `max` also guard against `h - last` or `last ± step`
            // overflowing for limits near ±f64::MAX).
            let delta = h - last;
            if delta > step {
                h = (last + step).min(h);
                cmd.clipped_step = cmd.clipped_step.saturating_add(1);
            } else if delta < -step {
                h = (last - step).max(h);
                cmd.clipped_step = cmd.clipped_step.saturating_add(1);
            }
            cmd.heights_m.push(h);
        }
        cmd
    }

    /// The actuator heights [m] of a safe state: [`SafeState::Hold`] = the
    /// heights last written; [`SafeState::Flat`] = the flat channel clipped
    /// into the stroke limits; [`SafeState::Zero`] = zeros clamped into the
    /// stroke limits. Ignores the step limit (a safe state must be reachable
    /// at once) and becomes the heights last written. Does not change the
    /// channels or the trip state.
    pub fn safe_command(&mut self, state: SafeState) -> Vec<f64> {
        let heights = match state {
            SafeState::Hold => self.last.clone(),
            SafeState::Flat => self.channels[slot(ChannelRole::Flat)]
                .iter()
                .zip(self.limits.min_m.iter().zip(&self.limits.max_m))
                .map(|(&h, (&lo, &hi))| h.clamp(lo, hi))
                .collect(),
            SafeState::Zero => zeros_clamped(&self.limits),
        };
        self.last.copy_from_slice(&heights);
        heights
    }

    /// The actuator heights [m] last written (by [`DmGuard::command`] or
    /// [`DmGuard::safe_command`]); at start, zeros clamped into the limits.
    pub fn last_written(&self) -> &[f64] {
        &self.last
    }

    /// Total number of channel commands refused since start.
    pub fn rejected(&self) -> u64 {
        self.rejected
    }

    /// Whether the loop is tripped open (control channel zeroed and refused).
    pub fn tripped(&self) -> bool {
        self.tripped
    }

    /// Closes the loop again after a trip (the operator's decision): control
    /// commands are accepted again. The control channel stays zero until a
    /// new control command arrives; the trip counter restarts from 0.
    pub fn reset_trip(&mut self) {
        self.tripped = false;
        self.over_count = 0;
    }

    /// [`DmGuard::reset_trip`] as an operator asks for it: refused when the
    /// loop is not tripped, or while the cause persists — the channels
    /// without the (zeroed) control correction would still put more than
    /// `trip_fraction` of the actuators at their stroke limits. Nothing
    /// changes on `Err`.
    pub fn try_reset_trip(&mut self) -> Result<(), ResetRefused> {
        if !self.tripped {
            return Err(ResetRefused::NotTripped);
        }
        let clipped = self.compose().clipped_stroke;
        let n = self.limits.n_actuators;
        if f64::from(clipped) > self.limits.trip_fraction * n as f64 {
            return Err(ResetRefused::CausePersists { clipped, n });
        }
        self.reset_trip();
        Ok(())
    }
}

/// Why [`DmGuard::try_reset_trip`] refused to close the loop.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ResetRefused {
    /// The loop is not tripped: there is nothing to reset.
    #[error("the loop is not tripped: nothing to reset")]
    NotTripped,
    /// The flat, probe and user channels alone clip too many actuators.
    #[error(
        "the cause persists: the flat, probe and user channels alone put {clipped} of {n} \
         actuators at their stroke limits; clear them first"
    )]
    CausePersists {
        /// Actuators the channels without control put at a stroke limit.
        clipped: u32,
        /// Actuators of the DM.
        n: usize,
    },
}

/// The validity rule of a channel command, the same for the DM writer and
/// for every other consumer of a command channel (the estimator, the
/// supervisor): exactly `n_actuators` heights [m], all finite. A command
/// that fails it is refused whole and changes nobody's state.
pub fn check_command(
    role: ChannelRole,
    heights_m: &[f64],
    n_actuators: usize,
) -> Result<(), Rejection> {
    if heights_m.len() != n_actuators {
        return Err(Rejection::WrongLength {
            role,
            got: heights_m.len(),
            expected: n_actuators,
        });
    }
    if let Some((index, &value)) = heights_m.iter().enumerate().find(|(_, x)| !x.is_finite()) {
        return Err(Rejection::NonFinite { role, index, value });
    }
    Ok(())
}

/// Zero height [m] on every actuator, clamped into its stroke limits.
fn zeros_clamped(limits: &DmLimits) -> Vec<f64> {
    limits
        .min_m
        .iter()
        .zip(&limits.max_m)
        .map(|(&lo, &hi)| 0.0_f64.clamp(lo, hi))
        .collect()
}
