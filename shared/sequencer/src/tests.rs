//! Unit tests: whole runs against a scripted bench (a DM writer that holds
//! probes for a reading, a photodiode and a camera that answer armed
//! requests, a controller that answers each iteration, a health monitor),
//! in simulated time.

use std::cell::RefCell;
use std::rc::Rc;
use std::time::Duration;

use efc_bus::schema::{
    APPLIED_SAFE, APPLIED_SETTLED, APPLIED_TRIPPED, ChannelRole, ControlCommand, ControlRequest,
    DEVICE_CAMERA, DmAppliedHeader, DmChannelHeader, EstimatePlanHeader, FrameHeader, Heartbeat,
    MeasureRole, NO_SEQ, PLAN_MORE, PLAN_RETRY, PhotodiodeReading,
};
use efc_bus::{DaemonHealth, Liveness};
use efc_wfsc::sim::Mode;

use crate::health::Needs;
use crate::model::{Chosen, DarkHoleStats, Model, Plan, Step};
use crate::{Action, Ask, Event, Params, ProbeId, RunState, Sequencer, Target, observer};

const N: usize = 4;
const PAIRS: usize = 2;
const MS: Duration = Duration::from_millis(1);

#[derive(Debug, Clone)]
struct Frame {
    saturated: usize,
    exposure_s: f64,
}

impl DarkHoleStats for Frame {
    fn saturated(&self) -> usize {
        self.saturated
    }
    fn pixels(&self) -> usize {
        10
    }
    fn mean_ni(&self) -> f64 {
        1e-8
    }
    fn max_ni(&self) -> f64 {
        1e-7
    }
    fn exposure_s(&self) -> f64 {
        self.exposure_s
    }
}

/// A model whose plan has `PAIRS` pairs (or `steps` steps), or with
/// `chosen` runs the estimator's plans, and which records what it was asked.
#[derive(Default)]
struct Scripted {
    log: Rc<RefCell<Log>>,
    steps: Option<usize>,
    chosen: bool,
}

/// An estimator's plan, in parts: each part's (pair, sign, amplitude [m])
/// steps and whether more follows.
type Script = Vec<(Vec<(usize, i32, f64)>, bool)>;

/// What the model was asked: the iterations planned and looked ahead for.
#[derive(Default)]
struct Log {
    planned: Vec<u64>,
    looked_ahead: Vec<u64>,
    /// The settings given to the model: (iterations planned by then, gain).
    applied: Vec<(usize, f64)>,
}

impl Model for Scripted {
    type Frame = Frame;
    fn ready(&mut self, _: Mode) -> Result<bool, String> {
        Ok(true)
    }
    fn n_actuators(&self) -> usize {
        N
    }
    fn smf_ni(&self, mean: f64) -> f64 {
        mean * 1e-9
    }
    fn reduce(&self, h: &FrameHeader, px: &[f32]) -> Result<Frame, String> {
        Ok(Frame {
            saturated: px.iter().filter(|&&v| v >= 1.0).count(),
            exposure_s: h.exposure_s,
        })
    }
    fn dm_stats(&self, u: &[f64]) -> (f64, f64) {
        (u.iter().map(|v| v * v).sum::<f64>().sqrt(), 0.0)
    }
    fn exposure_s(&self) -> f64 {
        1.0
    }
    fn min_exposure_s(&self) -> f64 {
        1e-3
    }
    fn begin_run(&mut self, _: Mode) {}
    fn plan(
        &mut self,
        it: u64,
        _: &[f64],
        _: &PhotodiodeReading,
        _: Option<&Frame>,
    ) -> Result<Plan, String> {
        self.log.borrow_mut().planned.push(it);
        let n = self.steps.unwrap_or(2 * PAIRS);
        let steps = (0..n)
            .map(|i| Step {
                probe: ProbeId {
                    k: i / 2,
                    sign: if i % 2 == 0 { 1 } else { -1 },
                    band: None,
                },
                heights: vec![1e-9 * (i + 1) as f64; N],
                exposure_s: 0.5,
            })
            .collect();
        Ok(Plan {
            steps,
            next_exposure_s: None,
        })
    }
    fn estimator_plans(&self) -> bool {
        self.chosen
    }
    fn plan_of(&mut self, it: u64, _: &[f64], chosen: &[Chosen]) -> Result<Plan, String> {
        self.log.borrow_mut().planned.push(it);
        let steps = chosen
            .iter()
            .map(|c| Step {
                probe: c.probe,
                heights: vec![c.amplitude_m * f64::from(c.probe.sign); N],
                exposure_s: 0.0,
            })
            .collect();
        Ok(Plan {
            steps,
            next_exposure_s: None,
        })
    }
    fn look_ahead(&mut self, next: u64, _: &[f64]) -> Result<(), String> {
        self.log.borrow_mut().looked_ahead.push(next);
        Ok(())
    }
    fn check_settings(&self, s: &efc_wfsc::settings::LoopSettings) -> Result<(), String> {
        if s.gain > 0.0 && s.gain <= 1.5 {
            Ok(())
        } else {
            Err(format!("control.gain: must be in (0, 1.5], got {}", s.gain))
        }
    }
    fn apply_settings(&mut self, s: &efc_wfsc::settings::LoopSettings) {
        let mut log = self.log.borrow_mut();
        let n = log.planned.len();
        log.applied.push((n, s.gain));
    }
}

fn needs() -> Needs {
    let s = |v: &[&str]| v.iter().map(|s| s.to_string()).collect();
    Needs {
        always: s(&[
            "efc-dm",
            "efc-photodiode",
            "efc-estimator",
            "efc-controller",
        ]),
        pixel: s(&["efc-camera"]),
        stateful: s(&["efc-estimator", "efc-controller"]),
    }
}

/// The scripted bench around a sequencer.
struct Bench {
    seq: Sequencer,
    log: Rc<RefCell<Log>>,
    now: Duration,
    /// Events due, by time.
    due: Vec<(Duration, Event)>,
    /// Every action, with its time.
    actions: Vec<(Duration, Action)>,
    applied: DmAppliedHeader,
    /// Probes held for a reading: (after_req, probe seq).
    held: Vec<(u64, u64)>,
    /// Clears held for the control update: (after_req, probe seq, read).
    held_for_control: Vec<(u64, u64, bool)>,
    /// The iterations whose control update the DM applied.
    controls_applied: Vec<u64>,
    /// Armed requests waiting for their DM state.
    armed: Vec<(u64, Ask)>,
    read: Vec<u64>,
    /// Probe readings per iteration.
    probe_reads: Vec<usize>,
    ctrl_seq: u64,
    /// Liveness and restarts of each needed daemon.
    daemons: Vec<(String, Liveness, u32)>,
    /// The observer's liveness and heartbeat state.
    observer: Option<(String, Liveness, u32)>,
    next_health: Duration,
    /// Frames of the camera saturate at exposures above this [s].
    saturate_above_s: f64,
    /// The photodiode answers (false: it drops every request).
    photodiode_on: bool,
    steps: usize,
    /// The estimator's plan of every iteration (with `Scripted::chosen`),
    /// whether it sends it, the part in flight and its readings so far.
    script: Option<Script>,
    plans_on: bool,
    part: (usize, usize),
    /// The estimator finds its filter diverged after the first attempt's
    /// last probe reading (it asks for the iteration again).
    diverge_once: bool,
    /// The flags of every photodiode reading.
    reading_flags: u32,
}

impl Bench {
    fn new(model: Scripted) -> Self {
        let steps = model.steps.unwrap_or(2 * PAIRS);
        let log = Rc::clone(&model.log);
        let mut b = Bench {
            log,
            seq: Sequencer::new(model, Params::new(needs(), 100, 1e-3)),
            now: Duration::ZERO,
            due: Vec::new(),
            actions: Vec::new(),
            applied: DmAppliedHeader {
                applied_seq: 0,
                channel_seq: [0, NO_SEQ, NO_SEQ, NO_SEQ],
                flags: APPLIED_SETTLED,
                n: N as u32,
                ..Default::default()
            },
            held: Vec::new(),
            held_for_control: Vec::new(),
            controls_applied: Vec::new(),
            armed: Vec::new(),
            read: Vec::new(),
            probe_reads: Vec::new(),
            ctrl_seq: 0,
            daemons: needs()
                .of_run(true)
                .map(|n| (n.to_string(), Liveness::Alive, 0))
                .collect(),
            observer: None,
            next_health: Duration::ZERO,
            saturate_above_s: f64::INFINITY,
            photodiode_on: true,
            steps,
            script: None,
            plans_on: true,
            part: (0, 0),
            diverge_once: false,
            reading_flags: 0,
        };
        b.feed(Event::Applied(b.applied, vec![0.0; N]));
        b
    }

    fn feed(&mut self, ev: Event) {
        let mut out = self.seq.on(ev, self.now);
        loop {
            for a in out {
                self.act(&a);
                self.actions.push((self.now, a));
            }
            if !self.seq.must_resume() {
                break;
            }
            out = self.seq.resume(self.now);
        }
    }

    fn at(&mut self, dt: Duration, ev: Event) {
        self.due.push((self.now + dt, ev));
    }

    fn report(&self) -> Vec<DaemonHealth> {
        let mut r: Vec<DaemonHealth> = self
            .daemons
            .iter()
            .map(|(n, l, restarts)| health(n, *l, *restarts, 0))
            .collect();
        if let Some((n, l, state)) = &self.observer {
            r.push(health(n, *l, 0, *state));
        }
        r
    }

    /// The scripted devices' answer to an action.
    fn act(&mut self, a: &Action) {
        match a {
            Action::Probe {
                seq,
                iteration,
                after_req,
                with_control: true,
                ..
            } => {
                // The DM writer writes it with the control update; if that
                // came first, with its reading.
                if self.controls_applied.contains(iteration) {
                    if *after_req == NO_SEQ || self.read.contains(after_req) {
                        self.apply(ChannelRole::Probe, *seq);
                    } else {
                        self.held.push((*after_req, *seq));
                    }
                } else {
                    let read = *after_req == NO_SEQ || self.read.contains(after_req);
                    self.held_for_control.push((*after_req, *seq, read));
                }
            }
            Action::Probe { seq, after_req, .. } => {
                if *after_req == NO_SEQ {
                    // It supersedes the older clears held (a retry's).
                    self.held_for_control.retain(|c| c.1 > *seq);
                }
                if *after_req == NO_SEQ || self.read.contains(after_req) {
                    self.apply(ChannelRole::Probe, *seq);
                } else {
                    self.held.push((*after_req, *seq));
                }
            }
            Action::Measure { req_seq, ask, .. } => match ask.target {
                Target::State(s) => self.answer(*req_seq, ask, s),
                Target::After(_) => {
                    self.armed.push((*req_seq, *ask));
                    self.fire_armed();
                }
            },
            Action::Watch(name) => {
                self.observer = Some((name.clone(), Liveness::Alive, 0));
            }
            _ => {}
        }
    }

    fn apply(&mut self, role: ChannelRole, seq: u64) {
        self.applied.applied_seq += 1;
        self.applied.channel_seq[role as usize] = seq;
        self.at(MS, Event::Applied(self.applied, vec![0.0; N]));
        self.fire_armed();
    }

    fn fire_armed(&mut self) {
        let have = self.applied.channel_seq;
        let (ready, wait): (Vec<_>, Vec<_>) = self.armed.drain(..).partition(|(_, ask)| {
            let Target::After(a) = ask.target else {
                return true;
            };
            (0..4).all(|i| a[i] == NO_SEQ || (have[i] != NO_SEQ && have[i] >= a[i]))
        });
        self.armed = wait;
        let s = self.applied.applied_seq;
        for (req, ask) in ready {
            self.answer(req, &ask, s);
        }
    }

    /// The photodiode's (and camera's) answer to request `req` of state `s`.
    fn answer(&mut self, req: u64, ask: &Ask, s: u64) {
        if !self.photodiode_on {
            return;
        }
        let r = PhotodiodeReading {
            req_seq: req,
            dm_applied_seq: s,
            mean: 1000.0,
            n: 100,
            flags: self.reading_flags,
            ..Default::default()
        };
        let it = self.seq.iteration() as usize;
        self.at(5 * MS, Event::Reading(r));
        if ask.devices & DEVICE_CAMERA != 0 {
            let saturated = usize::from(ask.exposure_s > self.saturate_above_s) * 3;
            let mut px = vec![0.0f32; 10];
            px[..saturated].fill(1.0);
            let h = FrameHeader {
                req_seq: req,
                dm_applied_seq: s,
                exposure_s: ask.exposure_s,
                ..Default::default()
            };
            self.at(6 * MS, Event::Frame(h, px));
        }
        self.estimator_answers(req, ask, it as u64);
        if ask.role == MeasureRole::Probe {
            if self.probe_reads.len() <= it {
                self.probe_reads.resize(it + 1, 0);
            }
            self.probe_reads[it] += 1;
            if self.probe_reads[it] == self.steps && self.diverge_once {
                self.diverge_once = false;
                self.probe_reads[it] = 0;
                let h = EstimatePlanHeader {
                    iteration: it as u64,
                    req_seq: req,
                    flags: PLAN_RETRY,
                    ..Default::default()
                };
                self.at(20 * MS, Event::Plan(h, Vec::new()));
            } else if self.probe_reads[it] == self.steps {
                // The estimator and the controller answer the iteration.
                let h = DmChannelHeader {
                    seq: self.ctrl_seq,
                    iteration: it as u64,
                    role: ChannelRole::Control as u32,
                    n: N as u32,
                    ..Default::default()
                };
                self.ctrl_seq += 1;
                self.at(20 * MS, Event::Control(h, vec![1e-10; N]));
            }
        }
    }

    /// With a script, the estimator's plan after the reading of request
    /// `req` of iteration `it`: its first part after the unprobed reading
    /// (and, for a plan of no probe, the controller's answer), the next one
    /// after the last reading of a part that asks for more.
    fn estimator_answers(&mut self, req: u64, ask: &Ask, it: u64) {
        let Some(script) = self.script.clone() else {
            return;
        };
        let part = match ask.role {
            MeasureRole::Unprobed => {
                self.part = (0, 0);
                if script.iter().all(|p| p.0.is_empty()) {
                    let h = DmChannelHeader {
                        seq: self.ctrl_seq,
                        iteration: it,
                        role: ChannelRole::Control as u32,
                        n: N as u32,
                        ..Default::default()
                    };
                    self.ctrl_seq += 1;
                    self.at(20 * MS, Event::Control(h, vec![1e-10; N]));
                }
                0
            }
            _ => {
                self.part.1 += 1;
                let (steps, more) = &script[self.part.0];
                if self.part.1 < steps.len() || !more {
                    return;
                }
                self.part = (self.part.0 + 1, 0);
                self.part.0
            }
        };
        if !self.plans_on {
            return;
        }
        let (steps, more) = &script[part];
        let h = EstimatePlanHeader {
            iteration: it,
            req_seq: req,
            n: steps.len() as u32,
            flags: if *more { PLAN_MORE } else { 0 },
            ..Default::default()
        };
        let p = steps
            .iter()
            .flat_map(|&(k, sign, a)| [k as f64, f64::from(sign), a])
            .collect();
        self.at(8 * MS, Event::Plan(h, p));
    }

    /// Delivers events (and ticks, and health every 50 ms) until `until`.
    fn run_for(&mut self, dt: Duration) {
        let end = self.now + dt;
        for n in 0.. {
            assert!(
                n < 1_000_000,
                "stuck at {:?}: due {:?}, tick {:?}, state {:?}",
                self.now,
                self.due.first().map(|e| e.0),
                self.seq.poll_timeout(),
                self.seq.state()
            );
            self.due.sort_by_key(|e| e.0);
            let next_due = self.due.first().map(|e| e.0);
            let tick = self.seq.poll_timeout();
            let t = [next_due, tick, Some(self.next_health)]
                .into_iter()
                .flatten()
                .min()
                .unwrap();
            if t > end || self.seq.finished() {
                self.now = end;
                return;
            }
            self.now = self.now.max(t);
            if next_due == Some(t) {
                let (_, ev) = self.due.remove(0);
                if let Event::Reading(r) = &ev {
                    let req = r.req_seq;
                    self.read.push(req);
                    let (go, stay): (Vec<_>, Vec<_>) =
                        self.held.drain(..).partition(|(a, _)| *a == req);
                    self.held = stay;
                    for h in &mut self.held_for_control {
                        h.2 |= h.0 == req;
                    }
                    self.feed(ev);
                    for (_, p) in go {
                        self.apply(ChannelRole::Probe, p);
                    }
                    continue;
                }
                if let Event::Control(h, _) = &ev {
                    // A clear held for it goes with it, as one state.
                    let (go, stay) = self.held_for_control.drain(..).partition(|c| c.2);
                    self.held_for_control = stay;
                    let go: Vec<(u64, u64, bool)> = go;
                    if let Some(&(_, p, _)) = go.last() {
                        self.applied.channel_seq[ChannelRole::Probe as usize] = p;
                    }
                    self.controls_applied.push(h.iteration);
                    self.apply(ChannelRole::Control, h.seq);
                }
                self.feed(ev);
            } else if t == self.next_health {
                self.next_health = t + 50 * MS;
                let r = self.report();
                self.feed(Event::Health(r));
            } else {
                self.feed(Event::Tick);
            }
        }
    }

    fn request(&mut self, command: ControlCommand, iterations: u64, mode: Mode) -> u64 {
        let seq = self.actions.len() as u64 + 1000;
        self.feed(Event::Request(ControlRequest {
            seq,
            iterations,
            mode: crate::mode_to_wire(mode),
            ..ControlRequest::of(command)
        }));
        seq
    }

    fn start(&mut self, iterations: u64, mode: Mode) {
        self.request(ControlCommand::Start, iterations, mode);
    }

    /// The texts of the responses to requests, in order.
    fn responses(&self) -> Vec<String> {
        self.actions
            .iter()
            .filter_map(|(_, a)| match a {
                Action::Respond { text, .. } => Some(text.clone()),
                _ => None,
            })
            .collect()
    }

    /// How the last run ended, as a status request tells.
    fn outcome(&mut self) -> String {
        self.request(ControlCommand::Status, 0, Mode::Fiber);
        self.responses().pop().unwrap()
    }

    fn measures(&self) -> Vec<(u64, Ask)> {
        self.actions
            .iter()
            .filter_map(|(_, a)| match a {
                Action::Measure { req_seq, ask, .. } => Some((*req_seq, *ask)),
                _ => None,
            })
            .collect()
    }

    fn states(&self) -> Vec<RunState> {
        let mut v: Vec<RunState> = self
            .actions
            .iter()
            .filter_map(|(_, a)| match a {
                Action::Status(s) => RunState::from_u32(s.state),
                _ => None,
            })
            .collect();
        v.dedup();
        v
    }

    fn set(&mut self, name: &str, liveness: Liveness) {
        let d = self.daemons.iter_mut().find(|d| d.0 == name).unwrap();
        d.1 = liveness;
    }
}

fn health(name: &str, liveness: Liveness, restarts: u32, state: u32) -> DaemonHealth {
    let mut hb = Heartbeat {
        state,
        pid: 42,
        ..Default::default()
    };
    hb.name[..name.len()].copy_from_slice(name.as_bytes());
    DaemonHealth {
        name: name.to_string(),
        liveness,
        age: Some(Duration::ZERO),
        deadline: Duration::from_secs(1),
        last: Some(hb),
        restarts,
    }
}

const ITS: u64 = 3;
/// Iterations that take longer than the faults' times.
const LONG: u64 = 20;

#[test]
fn a_fiber_run_sends_each_probe_ahead() {
    let mut b = Bench::new(Scripted::default());
    b.start(ITS, Mode::Fiber);
    b.run_for(Duration::from_secs(5));
    assert_eq!(b.seq.state(), RunState::Idle);
    assert_eq!(b.outcome(), "idle; last run completed");
    assert_eq!(b.log.borrow().planned, vec![0, 1, 2]);
    assert_eq!(b.log.borrow().looked_ahead, vec![1, 2]);
    let m = b.measures();
    // ITS + 1 unprobed, 2·PAIRS probes per iteration.
    assert_eq!(m.len() as u64, ITS + 1 + ITS * 2 * PAIRS as u64);
    let unprobed: Vec<_> = m.iter().filter(|(_, a)| a.probe.is_none()).collect();
    // The PSF frame first and last only.
    let cams: Vec<bool> = unprobed
        .iter()
        .map(|(_, a)| a.devices & DEVICE_CAMERA != 0)
        .collect();
    assert_eq!(cams, [true, false, false, true]);
    // Each probe after the first is held for the reading of the one
    // before it, and sent before that reading came.
    let probes: Vec<(Duration, u64, Option<ProbeId>)> = b
        .actions
        .iter()
        .filter_map(|(t, a)| match a {
            Action::Probe {
                after_req, probe, ..
            } => Some((*t, *after_req, *probe)),
            _ => None,
        })
        .collect();
    let it0: Vec<_> = probes.iter().skip(1).take(2 * PAIRS + 1).collect();
    assert_eq!(it0[0].1, NO_SEQ);
    for w in it0.windows(2) {
        assert_ne!(w[1].1, NO_SEQ, "{w:?}");
    }
    assert!(
        it0.last().unwrap().2.is_none(),
        "the clear ends the iteration"
    );
    // Every iteration's clear goes on the DM with its control update (one
    // DM state), the run's first and last clears at once.
    let clears: Vec<bool> = b
        .actions
        .iter()
        .filter_map(|(_, a)| match a {
            Action::Probe {
                probe: None,
                with_control,
                ..
            } => Some(*with_control),
            _ => None,
        })
        .collect();
    let mut want = vec![false];
    want.extend(vec![true; ITS as usize]);
    want.push(false);
    assert_eq!(clears, want);
    // Iteration results, then the final idle status.
    let ni: Vec<f64> = b
        .actions
        .iter()
        .filter_map(|(_, a)| match a {
            Action::Status(s) if s.ni_smf.is_finite() => Some(s.ni_smf),
            _ => None,
        })
        .collect();
    assert_eq!(ni.len() as u64, ITS + 1);
    assert!((ni[0] - 1e-6).abs() < 1e-18);
}

/// The DM states measured, as the statuses of iteration results report them.
/// A reading of several channels one of which saturated is used (the
/// estimator leaves that channel out); one that timed out is not: the
/// iteration starts again, until the retries are spent.
#[test]
fn a_partly_saturated_spectrum_is_used_and_a_timed_out_reading_retried() {
    let mut b = Bench::new(Scripted::default());
    b.reading_flags = efc_bus::schema::READING_CHANNEL_SATURATED;
    b.start(ITS, Mode::Fiber);
    b.run_for(Duration::from_secs(5));
    assert_eq!(b.outcome(), "idle; last run completed");
    let mut t = Bench::new(Scripted::default());
    t.reading_flags = efc_bus::schema::READING_TIMEOUT;
    t.start(ITS, Mode::Fiber);
    t.run_for(Duration::from_secs(60));
    let out = t.outcome();
    assert!(out.contains("flagged 0x2"), "{out}");
}

fn reported_states(b: &Bench) -> Vec<u64> {
    b.actions
        .iter()
        .filter_map(|(_, a)| match a {
            Action::Status(s) if s.ni_smf.is_finite() => Some(s.dm_states),
            _ => None,
        })
        .collect()
}

#[test]
fn each_iterations_status_counts_the_dm_states_measured_in_its_run() {
    let mut b = Bench::new(Scripted::default());
    b.start(ITS, Mode::Fiber);
    b.run_for(Duration::from_secs(5));
    assert_eq!(b.outcome(), "idle; last run completed");
    // Iteration i reports after its unprobed reading: 1 + i (2·PAIRS + 1);
    // the last one counts every measurement of the run.
    let per = 2 * PAIRS as u64 + 1;
    let want: Vec<u64> = (0..=ITS).map(|i| 1 + i * per).collect();
    assert_eq!(reported_states(&b), want);
    assert_eq!(*want.last().unwrap(), b.measures().len() as u64);
    // Each report is timed from the one before (the first from the run's
    // start): the times between the reports as the bench saw them.
    let reports: Vec<(Duration, f64)> = b
        .actions
        .iter()
        .filter_map(|(t, a)| match a {
            Action::Status(s) if s.ni_smf.is_finite() => Some((*t, s.t_iteration_s)),
            _ => None,
        })
        .collect();
    assert!(reports[0].1 > 0.0 && reports[0].1 <= reports[0].0.as_secs_f64());
    for w in reports.windows(2) {
        let dt = (w[1].0 - w[0].0).as_secs_f64();
        assert!((w[1].1 - dt).abs() < 1e-9, "{w:?}");
    }
    // The next run counts from zero again: its iteration 0 reports its own
    // first measurement (this bench scripts one run's replies only, so the
    // second run is followed no further).
    b.start(ITS, Mode::Fiber);
    b.run_for(Duration::from_secs(1));
    assert_eq!(reported_states(&b).get(want.len()), Some(&1));
}

#[test]
fn plans_of_any_length() {
    for steps in [0, 1, 3] {
        let mut b = Bench::new(Scripted {
            steps: Some(steps),
            ..Default::default()
        });
        if steps == 0 {
            // No probe reading comes to answer: the controller answers at once.
            b.steps = usize::MAX;
        }
        b.start(2, Mode::Fiber);
        if steps == 0 {
            for it in 0..2 {
                let h = DmChannelHeader {
                    seq: it,
                    iteration: it,
                    n: N as u32,
                    ..Default::default()
                };
                b.at(
                    Duration::from_millis(100 + 200 * it),
                    Event::Control(h, vec![0.0; N]),
                );
            }
        }
        b.run_for(Duration::from_secs(5));
        assert_eq!(b.outcome(), "idle; last run completed", "{steps} steps");
        let probes = b
            .measures()
            .iter()
            .filter(|(_, a)| a.probe.is_some())
            .count();
        assert_eq!(probes, 2 * steps);
    }
}

#[test]
fn a_pixel_run_retakes_saturated_frames_shorter() {
    let mut b = Bench::new(Scripted::default());
    b.saturate_above_s = 0.2;
    b.start(1, Mode::Pixel);
    b.run_for(Duration::from_secs(5));
    assert_eq!(b.outcome(), "idle; last run completed");
    let m = b.measures();
    // Unprobed at 1 s saturates: retaken at 0.1 s, of the same DM state.
    assert_eq!(m[0].1.exposure_s, 1.0);
    assert_eq!(m[1].1.exposure_s, 0.1);
    assert!(matches!(m[1].1.target, Target::State(_)));
    assert!(m.iter().all(|(_, a)| a.devices & DEVICE_CAMERA != 0));
    // Each probe at 0.5 s saturates too, retaken at 0.05 s.
    let probes: Vec<f64> = m
        .iter()
        .filter(|(_, a)| a.probe.is_some())
        .map(|(_, a)| a.exposure_s)
        .collect();
    assert_eq!(probes.len(), 2 * 2 * PAIRS);
    assert!(probes.chunks(2).all(|c| c == [0.5, 0.05]), "{probes:?}");
}

#[test]
fn a_pixel_run_fails_saturated_at_the_shortest_exposure() {
    let mut b = Bench::new(Scripted::default());
    b.saturate_above_s = 0.0;
    b.start(2, Mode::Pixel);
    b.run_for(Duration::from_secs(5));
    let o = b.outcome();
    assert!(
        o.contains("dark hole saturated: 3/10 px at the shortest exposure"),
        "{o}"
    );
    assert_eq!(b.measures().len(), 4, "1, 0.1, 0.01 and 0.001 s");
}

#[test]
fn a_lost_daemon_pauses_the_loop_and_the_iteration_starts_again() {
    let mut b = Bench::new(Scripted::default());
    b.start(LONG, Mode::Fiber);
    b.run_for(Duration::from_millis(120));
    assert_eq!(b.seq.state(), RunState::Running);
    b.set("efc-photodiode", Liveness::Silent);
    b.run_for(Duration::from_millis(200));
    assert_eq!(b.seq.state(), RunState::Faulted);
    let before = b.measures().len();
    b.run_for(Duration::from_secs(1));
    assert_eq!(
        b.measures().len(),
        before,
        "nothing is measured while faulted"
    );
    b.set("efc-photodiode", Liveness::Alive);
    b.run_for(Duration::from_secs(5));
    assert_eq!(b.outcome(), "idle; last run completed");
    assert_eq!(
        b.states(),
        [
            RunState::Running,
            RunState::Faulted,
            RunState::Running,
            RunState::Idle
        ]
    );
    // The iteration started again from a DM settled without probe: one
    // clear more than the run's start, its iterations and its end.
    let clears = b
        .actions
        .iter()
        .filter(|(_, a)| matches!(a, Action::Probe { probe: None, .. }))
        .count() as u64;
    assert_eq!(clears, 1 + LONG + 1 + 1);
}

#[test]
fn a_restarted_stateless_daemon_restarts_the_iteration() {
    let mut b = Bench::new(Scripted::default());
    b.start(LONG, Mode::Fiber);
    b.run_for(Duration::from_millis(120));
    b.daemons.iter_mut().find(|d| d.0 == "efc-dm").unwrap().2 += 1;
    b.run_for(Duration::from_secs(5));
    assert_eq!(b.outcome(), "idle; last run completed");
    assert!(b.states().contains(&RunState::Faulted));
}

#[test]
fn a_restarted_stateful_daemon_ends_the_run() {
    let mut b = Bench::new(Scripted::default());
    b.start(LONG, Mode::Fiber);
    b.run_for(Duration::from_millis(120));
    b.daemons
        .iter_mut()
        .find(|d| d.0 == "efc-estimator")
        .unwrap()
        .2 += 1;
    b.run_for(Duration::from_secs(1));
    let o = b.outcome();
    assert!(o.contains("efc-estimator restarted during the run"), "{o}");
    // The last probe action clears the probe.
    let last_probe = b.actions.iter().rev().find_map(|(_, a)| match a {
        Action::Probe { probe, heights, .. } => Some((*probe, heights.clone())),
        _ => None,
    });
    assert_eq!(last_probe, Some((None, vec![0.0; N])));
}

/// An estimator held up mid-iteration (SIGSTOP) answers the abandoned
/// attempt once it resumes: the DM applies that answer, and the supervisor
/// sees the DM's state before the answer itself. The answer is the loop's
/// command and its iteration is done; before, the run ended saying that
/// the DM "lost the control channel" (a flake of tests/faults.rs
/// `stop_estimator`).
#[test]
fn a_late_answer_of_a_held_up_estimator_is_the_loops_command() {
    let mut b = Bench::new(Scripted::default());
    b.start(LONG, Mode::Fiber);
    // Until the first iteration's answer is due: hold it back.
    let mut held = None;
    for _ in 0..2000 {
        b.run_for(MS);
        if let Some(i) = b.due.iter().position(|e| matches!(e.1, Event::Control(..))) {
            held = Some(b.due.remove(i).1);
            break;
        }
    }
    let Some(Event::Control(h, u)) = held else {
        panic!("no control answer in 2 s")
    };
    assert_eq!(h.iteration, 0);
    b.set("efc-estimator", Liveness::Silent);
    b.run_for(Duration::from_millis(200));
    assert_eq!(b.seq.state(), RunState::Faulted);
    // It resumes: the DM applies the late answer at once, the supervisor
    // gets the answer 60 ms later (after it has cleared the probe).
    b.set("efc-estimator", Liveness::Alive);
    b.apply(ChannelRole::Control, h.seq);
    b.at(60 * MS, Event::Control(h, u));
    b.run_for(Duration::from_secs(5));
    assert_eq!(b.outcome(), "idle; last run completed");
    // Iteration 0 is not probed (nor corrected) twice.
    assert_eq!(b.probe_reads, vec![2 * PAIRS; LONG as usize]);
}

#[test]
fn too_many_faults_end_the_run() {
    let mut b = Bench::new(Scripted::default());
    b.start(100, Mode::Fiber);
    for _ in 0..=crate::MAX_RETRIES {
        b.run_for(Duration::from_millis(120));
        b.daemons.iter_mut().find(|d| d.0 == "efc-dm").unwrap().2 += 1;
    }
    b.run_for(Duration::from_secs(1));
    let o = b.outcome();
    assert!(
        o.contains("gave up after restarting iterations 10 times"),
        "{o}"
    );
}

/// A Set request: `gain` and `pause_s` (NaN: unchanged).
fn set(b: &mut Bench, gain: f64, pause_s: f64) {
    b.feed(Event::Request(ControlRequest {
        seq: 77,
        gain,
        pause_s,
        ..ControlRequest::of(ControlCommand::Set)
    }));
}

/// The `control/params` announced: (seq, from iteration, gain).
fn announced(b: &Bench) -> Vec<(u64, u64, f64)> {
    b.actions
        .iter()
        .filter_map(|(_, a)| match a {
            Action::Params(p) => Some((p.seq, p.from_iteration, p.gain)),
            _ => None,
        })
        .collect()
}

/// `set` during a run: validated by the model, announced with the
/// iteration it applies from (the next), given to the model at that
/// iteration's start, and on every later status; an invalid one is refused
/// with the model's reason and changes nothing.
#[test]
fn set_applies_from_the_next_iteration_and_a_bad_one_changes_nothing() {
    let mut b = Bench::new(Scripted::default());
    b.start(ITS, Mode::Fiber);
    b.run_for(Duration::from_millis(60));
    let it = b.seq.iteration();
    set(&mut b, 2.0, f64::NAN);
    let refused = b.responses().pop().unwrap();
    assert!(
        refused.starts_with("refused, nothing changed: control.gain"),
        "{refused}"
    );
    assert!(announced(&b).is_empty(), "a refused set announces nothing");
    set(&mut b, 0.5, f64::NAN);
    let ok = b.responses().pop().unwrap();
    assert!(ok.contains(&format!("from iteration {}", it + 1)), "{ok}");
    assert_eq!(announced(&b), [(1, it + 1, 0.5)]);
    b.run_for(Duration::from_secs(5));
    assert_eq!(b.outcome(), "idle; last run completed");
    // The configuration's settings at the run's start, the set's at the
    // start of iteration it + 1 (after it + 1 iterations were planned).
    let applied = b.log.borrow().applied.clone();
    assert_eq!(applied, [(0, 1.0), (it as usize + 1, 0.5)]);
    let statuses: Vec<(u64, f64)> = b
        .actions
        .iter()
        .filter_map(|(_, a)| match a {
            Action::Status(s) => Some((s.params_seq, s.gain)),
            _ => None,
        })
        .collect();
    assert_eq!(statuses.first(), Some(&(0, 1.0)));
    assert_eq!(statuses.last(), Some(&(1, 0.5)));
}

/// `set --pause-s` holds each later iteration back by the pause (in
/// simulated time: the unprobed measurements come 0.5 s further apart),
/// and a bad pause is refused.
#[test]
fn set_pauses_between_iterations() {
    let gaps = |pause: f64| {
        let mut b = Bench::new(Scripted::default());
        if pause > 0.0 {
            set(&mut b, f64::NAN, -1.0);
            assert!(b.responses().pop().unwrap().contains("pause_s"));
            set(&mut b, f64::NAN, pause);
            assert_eq!(
                announced(&b),
                [(1, 0, 1.0)],
                "idle: from the next run's start"
            );
        }
        b.start(ITS, Mode::Fiber);
        b.run_for(Duration::from_secs(10));
        assert_eq!(b.outcome(), "idle; last run completed");
        let t: Vec<Duration> = b
            .actions
            .iter()
            .filter_map(|(t, a)| match a {
                Action::Measure { ask, .. } if ask.probe.is_none() => Some(*t),
                _ => None,
            })
            .collect();
        t.windows(2)
            .map(|w| (w[1] - w[0]).as_secs_f64())
            .collect::<Vec<f64>>()
    };
    let (none, paused) = (gaps(0.0), gaps(0.5));
    assert_eq!(none.len(), paused.len());
    for (a, b) in none.iter().zip(&paused) {
        assert!(
            (b - a - 0.5).abs() < 0.03,
            "gaps {none:?} against {paused:?}"
        );
    }
}

#[test]
fn pause_and_resume() {
    let mut b = Bench::new(Scripted::default());
    b.start(ITS, Mode::Fiber);
    b.run_for(Duration::from_millis(60));
    b.request(ControlCommand::Pause, 0, Mode::Fiber);
    assert_eq!(b.seq.state(), RunState::Paused);
    b.run_for(Duration::from_millis(200));
    let before = b.measures().len();
    b.run_for(Duration::from_secs(2));
    assert_eq!(b.measures().len(), before, "nothing new while paused");
    b.request(ControlCommand::Resume, 0, Mode::Fiber);
    b.run_for(Duration::from_secs(5));
    assert_eq!(b.outcome(), "idle; last run completed");
    assert_eq!(
        b.states(),
        [
            RunState::Running,
            RunState::Paused,
            RunState::Running,
            RunState::Idle
        ]
    );
    assert_eq!(b.log.borrow().planned, vec![0, 1, 2], "no retry");
}

#[test]
fn stop_ends_the_run_and_clears_the_probe() {
    let mut b = Bench::new(Scripted::default());
    b.start(100, Mode::Fiber);
    b.run_for(Duration::from_millis(100));
    b.request(ControlCommand::Stop, 0, Mode::Fiber);
    b.run_for(Duration::from_millis(100));
    assert_eq!(b.seq.state(), RunState::Idle);
    assert_eq!(b.outcome(), "idle; last run ended: stopped by the operator");
}

#[test]
fn a_trip_ends_the_run_and_refuses_the_next() {
    let mut b = Bench::new(Scripted::default());
    b.start(100, Mode::Fiber);
    b.run_for(Duration::from_millis(100));
    b.applied.flags |= APPLIED_TRIPPED | APPLIED_SAFE;
    b.applied.applied_seq += 1;
    b.at(MS, Event::Applied(b.applied, vec![0.0; N]));
    b.run_for(Duration::from_millis(200));
    assert!(b.outcome().contains("tripped the loop open"));
    b.start(1, Mode::Fiber);
    assert!(
        b.responses()
            .last()
            .unwrap()
            .contains("tripped the loop open")
    );
    assert_eq!(b.seq.state(), RunState::Idle);
}

#[test]
fn a_lost_observer_ends_the_run_and_a_detached_one_is_forgotten() {
    let mut b = Bench::new(Scripted::default());
    b.start(1000, Mode::Fiber);
    b.run_for(Duration::from_millis(100));
    let name = b.observer.as_ref().unwrap().0.clone();
    assert!(name.starts_with("efcctl-run-"), "{name}");
    b.observer.as_mut().unwrap().1 = Liveness::Dead;
    b.run_for(Duration::from_millis(100));
    assert!(b.outcome().contains("its efcctl run (pid 42) is gone"));

    let mut b = Bench::new(Scripted::default());
    b.start(ITS, Mode::Fiber);
    b.run_for(Duration::from_millis(100));
    b.observer.as_mut().unwrap().2 = observer::DETACHED;
    b.run_for(Duration::from_millis(100));
    b.observer.as_mut().unwrap().1 = Liveness::Dead;
    b.run_for(Duration::from_secs(5));
    assert_eq!(b.outcome(), "idle; last run completed");
}

#[test]
fn a_silent_photodiode_times_the_run_out() {
    let mut b = Bench::new(Scripted::default());
    b.photodiode_on = false;
    b.start(ITS, Mode::Fiber);
    b.run_for(Duration::from_secs(59));
    assert_eq!(b.seq.state(), RunState::Running);
    b.run_for(Duration::from_secs(2));
    assert_eq!(
        b.outcome(),
        "idle; last run ended: no reading for request 1"
    );
}

#[test]
fn requests_between_runs() {
    let mut b = Bench::new(Scripted::default());
    assert_eq!(b.outcome(), "idle");
    b.request(ControlCommand::Pause, 0, Mode::Fiber);
    assert_eq!(b.responses().last().unwrap(), "no run in progress");
    b.feed(Event::Request(ControlRequest {
        seq: 1,
        iterations: 1,
        mode: 7,
        ..ControlRequest::of(ControlCommand::Start)
    }));
    assert_eq!(
        b.responses().last().unwrap(),
        "unknown mode 7 (0 fiber, 1 pixel)"
    );
    b.start(1, Mode::Fiber);
    b.request(ControlCommand::Start, 1, Mode::Fiber);
    assert_eq!(
        b.responses().last().unwrap(),
        "a run is already in progress"
    );
    b.feed(Event::Shutdown);
    assert!(b.seq.finished());
}

/// A bench whose estimator chooses the plans (`script`).
fn chosen(script: Script) -> Bench {
    let total = script.iter().map(|p| p.0.len()).sum();
    let mut b = Bench::new(Scripted {
        chosen: true,
        ..Default::default()
    });
    b.steps = if total == 0 { usize::MAX } else { total };
    b.script = Some(script);
    b
}

/// The heights [m] of the probes sent (clears aside), in order.
fn probes_sent(b: &Bench) -> Vec<f64> {
    b.actions
        .iter()
        .filter_map(|(_, a)| match a {
            Action::Probe {
                probe: Some(_),
                heights,
                ..
            } => Some(heights[0]),
            _ => None,
        })
        .collect()
}

#[test]
fn the_estimators_plan_is_run_in_its_parts() {
    // A fresh filter's plan: pair 0, then (after its readings) pair 1 at
    // another amplitude.
    let mut b = chosen(vec![
        (vec![(0, 1, 2e-9), (0, -1, 2e-9)], true),
        (vec![(1, 1, 3e-9), (1, -1, 3e-9)], false),
    ]);
    b.start(2, Mode::Fiber);
    b.run_for(Duration::from_secs(5));
    assert_eq!(b.outcome(), "idle; last run completed");
    let once = [2e-9, -2e-9, 3e-9, -3e-9];
    assert_eq!(probes_sent(&b), [once, once].concat());
    let probes: Vec<ProbeId> = b.measures().iter().filter_map(|(_, a)| a.probe).collect();
    assert_eq!(probes.len(), 8);
    assert_eq!(
        probes[2],
        ProbeId {
            k: 1,
            sign: 1,
            band: None
        }
    );
    // The model was asked for the DM steps of each part.
    assert_eq!(b.log.borrow().planned, [0, 0, 1, 1]);
    // The second part's first probe goes out after the first part's last
    // reading, so the DM writer holds it for nothing.
    let second: Vec<u64> = b
        .actions
        .iter()
        .filter_map(|(_, a)| match a {
            Action::Probe {
                probe: Some(p),
                after_req,
                ..
            } if p.k == 1 && p.sign == 1 => Some(*after_req),
            _ => None,
        })
        .collect();
    assert_eq!(second, [NO_SEQ, NO_SEQ]);
}

#[test]
fn an_estimators_plan_of_no_probe_goes_straight_to_the_control_update() {
    let mut b = chosen(vec![(Vec::new(), false)]);
    b.start(3, Mode::Fiber);
    b.run_for(Duration::from_secs(5));
    assert_eq!(b.outcome(), "idle; last run completed");
    assert!(probes_sent(&b).is_empty());
    assert!(b.measures().iter().all(|(_, a)| a.probe.is_none()));
    assert_eq!(&b.controls_applied[..3], [0, 1, 2]);
}

#[test]
fn a_plan_that_never_comes_times_the_run_out() {
    let mut b = chosen(vec![(vec![(0, 1, 1e-9), (0, -1, 1e-9)], false)]);
    b.plans_on = false;
    b.start(2, Mode::Fiber);
    b.run_for(Duration::from_secs(59));
    assert_eq!(b.seq.state(), RunState::Running);
    b.run_for(Duration::from_secs(2));
    assert_eq!(
        b.outcome(),
        "idle; last run ended: no probe plan from the estimator for iteration 0 (after request 1)"
    );
    assert!(probes_sent(&b).is_empty());
}

#[test]
fn a_malformed_plan_ends_the_run_saying_why() {
    let mut b = chosen(vec![(vec![(0, 2, 1e-9)], false)]);
    b.start(1, Mode::Fiber);
    b.run_for(Duration::from_secs(2));
    let o = b.outcome();
    assert!(
        o.contains("the estimator's plan for iteration 0: step 0 is (0, 2, 0.000000001)"),
        "{o}"
    );
}

#[test]
fn estimator_plans_are_fiber_mode_only() {
    let mut b = chosen(vec![(Vec::new(), false)]);
    b.start(1, Mode::Pixel);
    b.run_for(Duration::from_secs(2));
    assert!(
        b.outcome()
            .contains("the EKF estimator runs fiber mode only")
    );
}

#[test]
fn a_diverged_filter_starts_the_iteration_again() {
    let mut b = chosen(vec![(vec![(0, 1, 1e-9), (0, -1, 1e-9)], false)]);
    b.diverge_once = true;
    b.start(2, Mode::Fiber);
    b.run_for(Duration::from_secs(5));
    assert_eq!(b.outcome(), "idle; last run completed");
    let unprobed: Vec<u64> = b
        .actions
        .iter()
        .filter_map(|(_, a)| match a {
            Action::Measure { iteration, ask, .. } if ask.probe.is_none() => Some(*iteration),
            _ => None,
        })
        .collect();
    // Iteration 0 twice (the retry), then 1, then the final state.
    assert_eq!(unprobed, [0, 0, 1, 2]);
    assert_eq!(&b.controls_applied[..2], [0, 1]);
}
