//! The roster: the one list of efc's daemons, with what each process is to
//! the system.
//!
//! Every place that names the daemons — the launcher of `efcctl up`, the
//! systemd units `efcctl install` writes, the supervisor's health policy,
//! the benchmarks — takes them from [`Daemon`], so a new daemon is added
//! once (an exhaustive `match` elsewhere then asks what it is there).
//!
//! ```
//! use efc_bus::roster::Daemon;
//!
//! assert_eq!(Daemon::Dm.name(), "efc-dm");
//! assert_eq!(Daemon::from_name("efc-camera"), Some(Daemon::Camera));
//! // The launcher starts every daemon but the recorder, in start order.
//! let launched: Vec<&str> = Daemon::launched().map(Daemon::name).collect();
//! assert_eq!(launched.first(), Some(&"efc-plant"));
//! assert_eq!(launched.last(), Some(&"efc-supervisor"));
//! assert!(!launched.contains(&"efc-recorder"));
//! ```

/// One of efc's daemons (a process with a binary and a bus node of its name).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Daemon {
    /// `efc-plant`: the simulated bench (the optical truth).
    Plant,
    /// `efc-dm`: the DM and tip-tilt writer, the only writer of the device.
    Dm,
    /// `efc-photodiode`: the photodiode behind the fiber.
    Photodiode,
    /// `efc-camera`: the science camera.
    Camera,
    /// `efc-estimator`: pairwise-probe field estimation.
    Estimator,
    /// `efc-controller`: EFC, estimate to correction.
    Controller,
    /// `efc-recorder`: an instance's traffic on disk.
    Recorder,
    /// `efc-supervisor`: the run, its sequence and its health policy.
    Supervisor,
}

impl Daemon {
    /// Every daemon in start order; they stop in the reverse order (the
    /// loop's daemons first, then the DM writer, whose safe state needs the
    /// plant, then the plant).
    pub const ALL: [Daemon; 8] = [
        Daemon::Plant,
        Daemon::Dm,
        Daemon::Photodiode,
        Daemon::Camera,
        Daemon::Estimator,
        Daemon::Controller,
        Daemon::Recorder,
        Daemon::Supervisor,
    ];

    /// The names of [`ALL`](Self::ALL), in start order.
    pub const ALL_NAMES: [&'static str; 8] = {
        let mut names = [""; 8];
        let mut i = 0;
        while i < 8 {
            names[i] = Daemon::ALL[i].name();
            i += 1;
        }
        names
    };

    /// The binary's, the bus node's and the systemd unit's name (`efc-dm`).
    pub const fn name(self) -> &'static str {
        match self {
            Daemon::Plant => "efc-plant",
            Daemon::Dm => "efc-dm",
            Daemon::Photodiode => "efc-photodiode",
            Daemon::Camera => "efc-camera",
            Daemon::Estimator => "efc-estimator",
            Daemon::Controller => "efc-controller",
            Daemon::Recorder => "efc-recorder",
            Daemon::Supervisor => "efc-supervisor",
        }
    }

    /// The daemon's key in the configuration's `[cpus]` section: its name
    /// without `efc-` (`dm`).
    pub const fn key(self) -> &'static str {
        match self {
            Daemon::Plant => "plant",
            Daemon::Dm => "dm",
            Daemon::Photodiode => "photodiode",
            Daemon::Camera => "camera",
            Daemon::Estimator => "estimator",
            Daemon::Controller => "controller",
            Daemon::Recorder => "recorder",
            Daemon::Supervisor => "supervisor",
        }
    }

    /// The daemon called `name` (`efc-dm`), if any.
    pub fn from_name(name: &str) -> Option<Daemon> {
        Daemon::ALL.into_iter().find(|d| d.name() == name)
    }

    /// The systemd unit of the daemon (`efc-dm.service`).
    pub fn unit(self) -> String {
        format!("{}.service", self.name())
    }

    /// Its place in the start order (0 first).
    pub fn start_rank(self) -> usize {
        Daemon::ALL.iter().position(|&d| d == self).unwrap_or(0)
    }

    /// Whether the closed loop needs it alive in every mode (the supervisor
    /// pauses the loop while one is lost).
    pub const fn needed_by_loop(self) -> bool {
        matches!(
            self,
            Daemon::Plant
                | Daemon::Dm
                | Daemon::Photodiode
                | Daemon::Estimator
                | Daemon::Controller
        )
    }

    /// Whether the closed loop needs it in pixel mode only (the camera).
    pub const fn needed_in_pixel_mode_only(self) -> bool {
        matches!(self, Daemon::Camera)
    }

    /// Whether the loop of `pixel` mode (else fiber mode) needs it.
    pub const fn needed(self, pixel: bool) -> bool {
        self.needed_by_loop() || (pixel && self.needed_in_pixel_mode_only())
    }

    /// Whether it holds state of a run (the estimator: the command it
    /// linearises at; the controller: the command it corrects): its restart
    /// ends the run instead of restarting the iteration.
    pub const fn stateful(self) -> bool {
        matches!(self, Daemon::Estimator | Daemon::Controller)
    }

    /// Whether `efcctl up`'s launcher runs it (every daemon but the
    /// recorder: `efcctl run` records its own run).
    pub const fn is_launched(self) -> bool {
        !matches!(self, Daemon::Recorder)
    }

    /// The daemons the launcher runs, in start order.
    pub fn launched() -> impl Iterator<Item = Daemon> {
        Daemon::ALL.into_iter().filter(|d| d.is_launched())
    }

    /// Whether it is on the device side of the simulated DM (the DM writer
    /// and the plant): a two-CPU placement gives them a CPU of their own.
    pub const fn device_side(self) -> bool {
        matches!(self, Daemon::Dm | Daemon::Plant)
    }
}

impl std::fmt::Display for Daemon {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_and_keys_round_trip_in_start_order() {
        for (i, d) in Daemon::ALL.into_iter().enumerate() {
            assert_eq!(Daemon::from_name(d.name()), Some(d));
            assert_eq!(d.name().strip_prefix("efc-"), Some(d.key()));
            assert_eq!(d.start_rank(), i);
            assert_eq!(d.unit(), format!("{}.service", d.name()));
        }
        assert_eq!(Daemon::from_name("efc-nope"), None);
        assert_eq!(Daemon::ALL_NAMES, Daemon::ALL.map(Daemon::name));
        assert_eq!(Daemon::ALL[0], Daemon::Plant);
        assert_eq!(Daemon::ALL[7], Daemon::Supervisor);
    }

    #[test]
    fn the_loop_needs_the_sensing_chain_and_the_camera_in_pixel_mode() {
        let fiber: Vec<_> = Daemon::ALL
            .into_iter()
            .filter(|d| d.needed(false))
            .collect();
        assert_eq!(
            fiber,
            [
                Daemon::Plant,
                Daemon::Dm,
                Daemon::Photodiode,
                Daemon::Estimator,
                Daemon::Controller
            ]
        );
        let pixel: Vec<_> = Daemon::ALL.into_iter().filter(|d| d.needed(true)).collect();
        assert_eq!(pixel.len(), 6);
        assert!(pixel.contains(&Daemon::Camera));
        let stateful: Vec<_> = Daemon::ALL.into_iter().filter(|d| d.stateful()).collect();
        assert_eq!(stateful, [Daemon::Estimator, Daemon::Controller]);
        assert!(stateful.iter().all(|d| d.needed_by_loop()));
    }

    #[test]
    fn the_launcher_runs_all_but_the_recorder() {
        let l: Vec<_> = Daemon::launched().collect();
        assert_eq!(l.len(), 7);
        assert!(!l.contains(&Daemon::Recorder));
        assert!(l.windows(2).all(|w| w[0].start_rank() < w[1].start_rank()));
    }
}
