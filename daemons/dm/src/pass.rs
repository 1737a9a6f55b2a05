//! One pass of the DM writer: take in what arrived, check the watched
//! daemons' health, then write the guard's command (or hold it).

use super::DmWriter;
use super::channels::{drain, drain_probe, drop_hold, release};
use efc_bus::clock::now_ns;
use efc_bus::schema::{ChannelRole, TtmCommand};
use std::time::{Duration, Instant};

impl DmWriter {
    /// Takes in what arrived: readings (releasing held probes), the four
    /// channels, the operator's requests, the TTM's commands; true if the
    /// DM must be written.
    async fn take(&mut self) -> anyhow::Result<bool> {
        let mut iteration = self.w.iteration;
        // Readings before the probes: the probe a reading releases was sent
        // before it; a probe sent after it (the supervisor woke by the same
        // reading first) is held for the next one. A reading queued before
        // its probe arrives is remembered by the hold.
        let mut got = false;
        let guard = &mut self.w.guard;
        while let Some(r) = self.readings.receive()? {
            if let Some(p) = self.hold.reading(r.req_seq, r.t_write_ns, now_ns()) {
                got |= release(p, guard, &mut iteration);
            }
        }
        let subs = &self.subs;
        got |= drain(&subs.0, ChannelRole::Flat, guard, &mut iteration)?;
        // Probes before the control: a clear held with control that came
        // in the same pass as its control command is written with it.
        got |= drain_probe(&subs.2, guard, &mut self.hold, &mut iteration)?;
        let mut control_it = 0;
        if drain(&subs.1, ChannelRole::Control, guard, &mut control_it)? {
            got = true;
            iteration = iteration.max(control_it);
            for p in self.hold.control(control_it) {
                got |= release(p, guard, &mut iteration);
            }
        }
        got |= drain(&subs.3, ChannelRole::User, guard, &mut iteration)?;
        got |= std::mem::take(&mut self.released);
        self.w.iteration = iteration;
        while let Some(req) = self.requests.receive()? {
            got |= self.w.operator(&req, &self.responses)?;
        }
        got |= std::mem::take(&mut self.ramp_now);
        while let Some(cmd) = self.ttm_sub.receive()? {
            if self.watch.is_lost() {
                tracing::warn!("a watched daemon is not alive: tip-tilt command held");
            } else {
                self.ttm.apply(&cmd).await?;
            }
        }
        Ok(got)
    }

    /// The DM (and the TTM, centred) to the safe state: watched daemon lost.
    pub(crate) async fn lost(&mut self, why: &str) -> anyhow::Result<()> {
        drop_hold(&mut self.hold);
        self.w.safe(self.safe_state, why).await?;
        self.ttm.apply(&TtmCommand::default()).await
    }

    /// One pass: takes in what arrived and, if the DM must be written,
    /// checks health and writes; true if it wrote (or held) a command.
    async fn pass(&mut self) -> anyhow::Result<bool> {
        let t_acq = now_ns();
        if !self.take().await? {
            return Ok(false);
        }
        // Health first (at most every 20 ms: listing the nodes costs ≈ 1 ms):
        // a command must not slip through before the loss of its commander
        // is noticed.
        let due = self.last_health.elapsed() > Duration::from_millis(20);
        if due && let Some(why) = self.watch.update(&self.monitor.poll()?, now_ns()) {
            self.lost(&why).await?;
        }
        if due {
            self.last_health = Instant::now();
        }
        if self.watch.is_lost() {
            tracing::warn!("a watched daemon is not alive: command held, DM stays safe");
            self.ramping = false;
        } else if self.w.guard.tripped() {
            tracing::warn!(
                "the loop is tripped open: command held, the DM stays in its safe state until \
                 `efcctl dm reset`"
            );
            self.ramping = false;
        } else {
            self.ramping = self.w.apply(self.safe_state, t_acq).await?;
        }
        Ok(true)
    }

    /// Passes until one finds nothing to write.
    pub(crate) async fn passes(&mut self) -> anyhow::Result<()> {
        while self.pass().await? {}
        Ok(())
    }
}
