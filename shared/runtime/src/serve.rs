//! The daemon skeleton: [`serve`] runs a [`Daemon`] from its command line
//! to its clean shutdown.

use crate::setup::{DaemonArgs, Node, Setup};
use efc_bus::HeartbeatSender;
use std::future::Future;
use std::process::ExitCode;
use std::time::Duration;

/// A daemon's hooks; the runtime owns everything around them.
///
/// The loop: [`Daemon::start`] once, then, until SIGTERM or SIGINT, one of
/// [`Daemon::ready`] (handled by [`Daemon::on_ready`]) or the heartbeat tick
/// (every [`Daemon::tick_period`]: a heartbeat with [`Daemon::state`], then
/// [`Daemon::on_tick`]); then [`Daemon::on_shutdown`], whatever ended the
/// loop. Every heartbeat is sent from this loop, so a hung handler stops the
/// heartbeat and systemd's watchdog alike. An error of any hook ends the loop.
pub trait Daemon: Sized {
    /// What [`Daemon::ready`] saw (which input woke it), for [`Daemon::on_ready`].
    type Wake;

    /// The tick period, given the heartbeat's promised period `heartbeat`
    /// (default: the heartbeat's).
    fn tick_period(&self, heartbeat: Duration) -> Duration {
        heartbeat
    }

    /// The state each tick's heartbeat states (0 running, 1 degraded, 2
    /// faulted; default 0).
    fn state(&self) -> u32 {
        0
    }

    /// Runs once before the loop (the first tick's heartbeat comes after
    /// it: a daemon that must reach a state before it is "up" reaches it
    /// here, and may beat itself once it has).
    fn start(
        &mut self,
        heartbeat: &mut HeartbeatSender,
    ) -> impl Future<Output = anyhow::Result<()>> {
        let _ = heartbeat;
        async { Ok(()) }
    }

    /// Resolves when an input of the daemon is ready (its subscribers'
    /// `ready()`, a timer of its own); it must be cancel-safe (a tick or a
    /// signal may win the race).
    fn ready(&mut self) -> impl Future<Output = anyhow::Result<Self::Wake>>;

    /// Handles what [`Daemon::ready`] saw; a long piece of work beats on
    /// `heartbeat` meanwhile.
    fn on_ready(
        &mut self,
        wake: Self::Wake,
        heartbeat: &mut HeartbeatSender,
    ) -> impl Future<Output = anyhow::Result<()>>;

    /// Runs after each tick's heartbeat (default: nothing).
    fn on_tick(
        &mut self,
        heartbeat: &mut HeartbeatSender,
    ) -> impl Future<Output = anyhow::Result<()>> {
        let _ = heartbeat;
        async { Ok(()) }
    }

    /// Runs once when the loop ended, with how it ended (`Ok` on a signal);
    /// returns the daemon's result (default: `outcome`). Safety actions that
    /// must happen however the loop ended belong here.
    fn on_shutdown(self, outcome: anyhow::Result<()>) -> impl Future<Output = anyhow::Result<()>> {
        async { outcome }
    }
}

/// What a daemon's `build` is given: its command line, its loaded
/// configuration, and the way to open its bus node.
pub struct Startup<'a, A> {
    /// The daemon's command line.
    pub args: &'a A,
    /// The configuration of `args`, loaded and validated.
    pub setup: &'a Setup,
    name: &'a str,
}

impl<A> Startup<'_, A> {
    /// The daemon's name (its bus node's).
    pub fn name(&self) -> &str {
        self.name
    }

    /// Opens the daemon's bus node with a heartbeat promised every
    /// `period`, after the process's CPU placement (`[cpus]`): device
    /// threads started after it inherit it.
    pub fn node(&self, period: Duration) -> anyhow::Result<Node> {
        self.setup.node(self.name, period)
    }
}

/// Runs daemon `name`: logging, its command line `A`, its configuration,
/// a current-thread tokio runtime, `build` (in the runtime's context: it
/// validates what the configuration does not, opens the bus node with
/// [`Startup::node`] and creates the endpoints), then the loop of
/// [`Daemon`]. Returns the exit code (2 for a [`crate::ConfigInvalid`], 1
/// for any other error).
pub fn serve<A, D, F>(name: &str, build: F) -> ExitCode
where
    A: clap::Parser + AsRef<DaemonArgs>,
    D: Daemon,
    F: FnOnce(&Startup<'_, A>) -> anyhow::Result<(D, Node)>,
{
    crate::init_logging(name);
    let args = A::parse();
    crate::exit(name, run(name, &args, build))
}

fn run<A, D, F>(name: &str, args: &A, build: F) -> anyhow::Result<()>
where
    A: AsRef<DaemonArgs>,
    D: Daemon,
    F: FnOnce(&Startup<'_, A>) -> anyhow::Result<(D, Node)>,
{
    let setup = args.as_ref().setup()?;
    // Every line from here carries the daemon and its instance (the
    // journal's DAEMON, INSTANCE); on stderr the text stays as it was.
    let span =
        crate::logs_to_journal().then(|| crate::daemon_span(name, &setup.bus_params.instance));
    let _in_span = span.as_ref().map(tracing::Span::enter);
    let rt = crate::runtime()?;
    let (daemon, mut node) = {
        let _enter = rt.enter();
        build(&Startup {
            args,
            setup: &setup,
            name,
        })?
    };
    rt.block_on(drive(daemon, &mut node.heartbeat))
}

/// What ended one wait of the loop.
enum Event<W> {
    Ready(W),
    Tick,
    Stop,
}

/// Runs `daemon`'s hooks (see [`Daemon`]) with heartbeat `heartbeat`.
pub async fn drive<D: Daemon>(
    mut daemon: D,
    heartbeat: &mut HeartbeatSender,
) -> anyhow::Result<()> {
    let outcome = run_loop(&mut daemon, heartbeat).await;
    daemon.on_shutdown(outcome).await
}

async fn run_loop<D: Daemon>(d: &mut D, hb: &mut HeartbeatSender) -> anyhow::Result<()> {
    d.start(hb).await?;
    let mut tick = tokio::time::interval(d.tick_period(hb.period()));
    let stop = crate::shutdown_signal();
    tokio::pin!(stop);
    loop {
        let event = tokio::select! {
            w = d.ready() => Event::Ready(w?),
            _ = tick.tick() => Event::Tick,
            _ = &mut stop => Event::Stop,
        };
        match event {
            Event::Ready(w) => d.on_ready(w, hb).await?,
            Event::Tick => {
                hb.beat(d.state())?;
                d.on_tick(hb).await?;
            }
            Event::Stop => return Ok(()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use efc_bus::{Bus, BusParams, Sizing};

    /// A daemon woken every millisecond that fails on its third wake-up,
    /// recording the order of its hooks.
    struct Script {
        log: Vec<&'static str>,
        wakes: u32,
    }

    impl Daemon for Script {
        type Wake = u32;

        fn tick_period(&self, _: Duration) -> Duration {
            Duration::from_millis(2)
        }

        async fn start(&mut self, _: &mut HeartbeatSender) -> anyhow::Result<()> {
            self.log.push("start");
            Ok(())
        }

        async fn ready(&mut self) -> anyhow::Result<u32> {
            tokio::time::sleep(Duration::from_millis(1)).await;
            self.wakes += 1;
            Ok(self.wakes)
        }

        async fn on_ready(&mut self, wake: u32, _: &mut HeartbeatSender) -> anyhow::Result<()> {
            self.log.push("ready");
            anyhow::ensure!(wake < 3, "third wake-up");
            Ok(())
        }

        async fn on_tick(&mut self, _: &mut HeartbeatSender) -> anyhow::Result<()> {
            self.log.push("tick");
            Ok(())
        }

        async fn on_shutdown(self, outcome: anyhow::Result<()>) -> anyhow::Result<()> {
            let e = outcome.expect_err("the loop ended on the third wake-up");
            assert!(e.to_string().contains("third wake-up"), "{e}");
            assert_eq!(self.log.first(), Some(&"start"), "{:?}", self.log);
            assert_eq!(self.log.iter().filter(|&&h| h == "ready").count(), 3);
            Ok(())
        }
    }

    #[test]
    fn the_loop_starts_beats_handles_and_shuts_down_on_an_error() {
        let pid = std::process::id();
        let params = BusParams {
            instance: format!("rt{pid}"),
            prefix: format!("efcrt{pid}_"),
            root: None,
        };
        let rt = crate::runtime().unwrap();
        let _enter = rt.enter();
        let bus = Bus::open(&params, "runtime-test", Sizing::default()).unwrap();
        let beats = bus.msg_subscriber::<efc_bus::topics::Health>().unwrap();
        let mut hb = HeartbeatSender::new(&bus, Duration::from_millis(2)).unwrap();
        let script = Script {
            log: Vec::new(),
            wakes: 0,
        };
        rt.block_on(drive(script, &mut hb)).unwrap();
        // The first tick is at once: at least one heartbeat on the bus.
        assert!(beats.receive().unwrap().is_some(), "no heartbeat");
        // The test leaves nothing on the bus (iceoryx2 keeps a global_mgmt
        // file per prefix even after its nodes are gone).
        drop((beats, hb, bus));
        params.remove_files();
        assert_eq!(
            params.files(),
            Vec::<std::path::PathBuf>::new(),
            "files left"
        );
    }
}
