//! A blocking device on a thread of its own, so that no event loop ever
//! blocks on a device.
//!
//! A vendor driver's calls block (a DM's SDK until the device took the
//! command, a camera's until the exposure is read out; the simulated DM
//! until efc-plant computed the light). A [`DeviceThread`] opens the device
//! on a new `std::thread` and runs it there: commands go in through a
//! bounded crossbeam channel, the device's answers come back through
//! another, in the order of the commands. The daemon's event loop awaits an
//! answer with [`DeviceThread::reply`], a future that the device thread
//! wakes through the task's [`Waker`] once the answer is queued: the
//! runtime's own wake-up (on tokio, the event-driver unpark), with no
//! polling period to wait out and no CPU spent spinning, so an answer is
//! handled one thread wake-up after the device gave it.
//!
//! - **Back-pressure**: at most `capacity` commands wait; one more is
//!   refused at once ([`HwError::Busy`]), never blocking the caller.
//! - **Faults**: a device error is the handler's answer, passed on as it
//!   is; a thread that ends (its device panicked) wakes the waiting task,
//!   and every later call fails with [`HwError::ThreadGone`].
//! - **Shutdown**: dropping the handle closes the command queue; the
//!   thread handles what was queued, drops the device on its own thread and
//!   ends; the handle joins it (waiting at most [`JOIN_TIMEOUT`] for a
//!   driver that hangs). What a device must do before it goes (the DM's
//!   safe state) is a command like any other, sent and awaited before.
//!
//! ```
//! use efc_hw::device_thread::DeviceThread;
//! // A "device" that doubles numbers, on its own thread.
//! let dev = DeviceThread::spawn("doubler", 2, || Ok((0u64, ())), |count: &mut u64, x: u32| {
//!     *count += 1;
//!     x * 2
//! })
//! .unwrap()
//! .0;
//! dev.submit(21).unwrap();
//! assert_eq!(dev.recv_timeout(std::time::Duration::from_secs(5)).unwrap(), 42);
//! ```

use crate::devices::HwError;
use crossbeam_channel::{Receiver, RecvTimeoutError, Sender, TryRecvError, TrySendError};
use std::future::Future;
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll, Waker};
use std::thread::JoinHandle;
use std::time::Duration;

/// The longest a dropped handle waits for its device thread to end [s]
/// (then the thread is left to end with the process, and this is logged).
pub const JOIN_TIMEOUT: Duration = Duration::from_secs(5);

/// The waker of the task that waits for an answer.
#[derive(Default)]
struct WakeSlot(Mutex<Option<Waker>>);

impl WakeSlot {
    fn register(&self, w: &Waker) {
        let mut slot = self.0.lock().unwrap_or_else(|e| e.into_inner());
        if !slot.as_ref().is_some_and(|old| old.will_wake(w)) {
            *slot = Some(w.clone());
        }
    }

    fn wake(&self) {
        let w = self.0.lock().unwrap_or_else(|e| e.into_inner()).take();
        if let Some(w) = w {
            w.wake();
        }
    }
}

/// Wakes the waiting task when the device thread ends, however it ends
/// (a panic included): its answer queue is closed by then.
struct WakeOnExit(Arc<WakeSlot>);

impl Drop for WakeOnExit {
    fn drop(&mut self) {
        self.0.wake();
    }
}

/// A device running on a thread of its own, taking commands `C` and giving
/// one answer `R` per command, in order (see the module doc).
pub struct DeviceThread<C, R> {
    name: &'static str,
    capacity: usize,
    commands: Option<Sender<C>>,
    answers: Receiver<R>,
    slot: Arc<WakeSlot>,
    /// Disconnects when the thread has ended.
    ended: Receiver<()>,
    thread: Option<JoinHandle<()>>,
}

impl<C: Send + 'static, R: Send + 'static> DeviceThread<C, R> {
    /// Starts thread `name`: it opens the device with `open` (on the new
    /// thread, so the device need not be `Send`), then answers each command
    /// with `handle`. Returns once the device is open, with what `open`
    /// told of it (`I`: its capabilities, limits). At most `capacity`
    /// (≥ 1) commands wait and as many answers are held.
    pub fn spawn<D, I, O, H>(
        name: &'static str,
        capacity: usize,
        open: O,
        mut handle: H,
    ) -> Result<(Self, I), HwError>
    where
        I: Send + 'static,
        O: FnOnce() -> Result<(D, I), HwError> + Send + 'static,
        H: FnMut(&mut D, C) -> R + Send + 'static,
    {
        let capacity = capacity.max(1);
        let (cmd_tx, cmd_rx) = crossbeam_channel::bounded::<C>(capacity);
        let (ans_tx, ans_rx) = crossbeam_channel::bounded::<R>(capacity);
        let (opened_tx, opened_rx) = crossbeam_channel::bounded::<Result<I, HwError>>(1);
        let (ended_tx, ended_rx) = crossbeam_channel::bounded::<()>(0);
        let slot = Arc::new(WakeSlot::default());
        let wake = Arc::clone(&slot);
        let thread = std::thread::Builder::new()
            .name(name.to_string())
            .spawn(move || {
                // Dropped last, in this order: the answers' queue closes,
                // then the waiting task is woken, then `ended` disconnects.
                let _ended = ended_tx;
                let _wake_on_exit = WakeOnExit(Arc::clone(&wake));
                let (commands, answers) = (cmd_rx, ans_tx);
                let (mut device, info) = match open() {
                    Ok(d) => d,
                    Err(e) => {
                        let _ = opened_tx.send(Err(e));
                        return;
                    }
                };
                if opened_tx.send(Ok(info)).is_err() {
                    return;
                }
                for cmd in commands.iter() {
                    let answer = handle(&mut device, cmd);
                    if answers.send(answer).is_err() {
                        break;
                    }
                    wake.wake();
                }
                // The device is dropped here, on its own thread.
            })
            .map_err(|e| HwError::Invalid {
                device: name,
                reason: format!("cannot start its thread: {e}"),
            })?;
        let mut dev = DeviceThread {
            name,
            capacity,
            commands: Some(cmd_tx),
            answers: ans_rx,
            slot,
            ended: ended_rx,
            thread: Some(thread),
        };
        match opened_rx.recv() {
            Ok(Ok(info)) => Ok((dev, info)),
            Ok(Err(e)) => {
                dev.close_and_join();
                Err(e)
            }
            // The thread ended before it said: `open` panicked.
            Err(_) => {
                dev.close_and_join();
                Err(HwError::ThreadGone { device: name })
            }
        }
    }

    /// Queues `cmd` without blocking: [`HwError::Busy`] if `capacity`
    /// commands already wait, [`HwError::ThreadGone`] if the thread ended.
    pub fn submit(&self, cmd: C) -> Result<(), HwError> {
        let gone = HwError::ThreadGone { device: self.name };
        let Some(tx) = &self.commands else {
            return Err(gone);
        };
        tx.try_send(cmd).map_err(|e| match e {
            TrySendError::Full(_) => HwError::Busy {
                device: self.name,
                capacity: self.capacity,
            },
            TrySendError::Disconnected(_) => gone,
        })
    }

    /// The next answer, when the device gives it (see the module doc: the
    /// device thread wakes the awaiting task); [`HwError::ThreadGone`] if
    /// the thread ended without one.
    pub fn reply(&self) -> Reply<'_, C, R> {
        Reply(self)
    }

    /// Submits `cmd` and awaits its answer (no other command may be
    /// waiting for its answer: answers come in the order of the commands).
    /// Not cancel-safe: a call dropped before its answer came leaves that
    /// answer to the next [`DeviceThread::reply`], so the daemons await
    /// every call to its end (never as a `select!` branch).
    pub async fn call(&self, cmd: C) -> Result<R, HwError> {
        self.submit(cmd)?;
        self.reply().await
    }

    /// The next answer, blocking the calling thread for at most `timeout`
    /// (for threads without an event loop, and tests).
    pub fn recv_timeout(&self, timeout: Duration) -> Result<R, HwError> {
        self.answers.recv_timeout(timeout).map_err(|e| match e {
            RecvTimeoutError::Timeout => HwError::Timeout {
                device: self.name,
                timeout,
            },
            RecvTimeoutError::Disconnected => HwError::ThreadGone { device: self.name },
        })
    }

    /// The next answer if there is one now.
    fn try_answer(&self) -> Option<Result<R, HwError>> {
        match self.answers.try_recv() {
            Ok(r) => Some(Ok(r)),
            Err(TryRecvError::Empty) => None,
            Err(TryRecvError::Disconnected) => Some(Err(HwError::ThreadGone { device: self.name })),
        }
    }
}

impl<C, R> DeviceThread<C, R> {
    /// The device's name (its thread's).
    pub fn name(&self) -> &'static str {
        self.name
    }

    /// Whether the device thread still runs (it ends a moment after its
    /// answers' queue closed).
    pub fn is_running(&self) -> bool {
        matches!(self.ended.try_recv(), Err(TryRecvError::Empty))
    }

    /// Closes the command queue and joins the thread (waiting at most
    /// [`JOIN_TIMEOUT`]); false if it panicked or did not end in time.
    fn close_and_join(&mut self) -> bool {
        self.commands = None;
        let Some(thread) = self.thread.take() else {
            return true;
        };
        match self.ended.recv_timeout(JOIN_TIMEOUT) {
            Err(RecvTimeoutError::Timeout) => {
                tracing::error!(
                    device = self.name,
                    "the device thread did not end within {JOIN_TIMEOUT:?}: left to the process's exit"
                );
                false
            }
            _ => match thread.join() {
                Ok(()) => true,
                Err(_) => {
                    tracing::error!(device = self.name, "the device thread panicked");
                    false
                }
            },
        }
    }

    /// Closes the command queue, lets the thread handle what was queued and
    /// end, and joins it: [`HwError::ThreadGone`] if it had panicked (or
    /// did not end within [`JOIN_TIMEOUT`]).
    pub fn shutdown(mut self) -> Result<(), HwError> {
        if self.close_and_join() {
            Ok(())
        } else {
            Err(HwError::ThreadGone { device: self.name })
        }
    }
}

impl<C, R> Drop for DeviceThread<C, R> {
    fn drop(&mut self) {
        self.close_and_join();
    }
}

/// The future of [`DeviceThread::reply`].
pub struct Reply<'a, C, R>(&'a DeviceThread<C, R>);

impl<C: Send + 'static, R: Send + 'static> Future for Reply<'_, C, R> {
    type Output = Result<R, HwError>;

    fn poll(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Self::Output> {
        if let Some(r) = self.0.try_answer() {
            return Poll::Ready(r);
        }
        // Registered before looking again: an answer queued in between
        // is seen now, one queued after wakes this task.
        self.0.slot.register(cx.waker());
        match self.0.try_answer() {
            Some(r) => Poll::Ready(r),
            None => Poll::Pending,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::time::Instant;

    const WAIT: Duration = Duration::from_secs(5);

    /// The daemons' runtime: one thread, the event driver enabled.
    fn runtime() -> tokio::runtime::Runtime {
        tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap()
    }

    /// A device that answers each command with (its count, the command),
    /// records the thread it runs and is dropped on.
    struct Counter {
        n: u64,
        dropped_on: Arc<Mutex<Option<std::thread::ThreadId>>>,
    }

    impl Drop for Counter {
        fn drop(&mut self) {
            *self.dropped_on.lock().unwrap() = Some(std::thread::current().id());
        }
    }

    type Dropped = Arc<Mutex<Option<std::thread::ThreadId>>>;

    fn counter(
        capacity: usize,
    ) -> (
        DeviceThread<u64, (u64, u64)>,
        std::thread::ThreadId,
        Dropped,
    ) {
        let dropped: Dropped = Arc::default();
        let d = Arc::clone(&dropped);
        let (dev, thread) = DeviceThread::spawn(
            "counter",
            capacity,
            move || {
                let c = Counter {
                    n: 0,
                    dropped_on: d,
                };
                Ok((c, std::thread::current().id()))
            },
            |c: &mut Counter, x: u64| {
                c.n += 1;
                (c.n, x)
            },
        )
        .unwrap();
        (dev, thread, dropped)
    }

    /// Answers come in the order of the commands, from the device's own
    /// thread, and an awaiting task is woken by each.
    #[test]
    fn answers_come_in_the_order_of_the_commands() {
        let (dev, thread, _) = counter(8);
        assert_ne!(thread, std::thread::current().id());
        for x in [7, 3, 9] {
            dev.submit(x).unwrap();
        }
        let got: Vec<_> = (0..3).map(|_| dev.recv_timeout(WAIT).unwrap()).collect();
        assert_eq!(got, vec![(1, 7), (2, 3), (3, 9)]);
        let rt = runtime();
        rt.block_on(async {
            for k in 0..100u64 {
                assert_eq!(dev.call(k).await.unwrap(), (4 + k, k));
            }
        });
    }

    /// A device that blocks on a gate: at most `capacity` commands wait
    /// behind the one it handles; one more is refused at once (the caller
    /// never blocks), and the queue takes commands again once it moved.
    #[test]
    fn a_full_queue_refuses_a_command_without_blocking() {
        let (gate_tx, gate_rx) = crossbeam_channel::unbounded::<()>();
        let (started_tx, started_rx) = crossbeam_channel::unbounded::<u32>();
        let (dev, ()) = DeviceThread::spawn(
            "gated",
            2,
            || Ok(((), ())),
            move |_: &mut (), x: u32| {
                started_tx.send(x).unwrap();
                gate_rx.recv().unwrap();
                x
            },
        )
        .unwrap();
        dev.submit(0).unwrap();
        assert_eq!(started_rx.recv_timeout(WAIT).unwrap(), 0, "handling 0");
        dev.submit(1).unwrap();
        dev.submit(2).unwrap();
        let t = Instant::now();
        let e = dev.submit(3).unwrap_err();
        assert!(
            t.elapsed() < Duration::from_millis(100),
            "{:?}",
            t.elapsed()
        );
        assert!(
            matches!(
                e,
                HwError::Busy {
                    device: "gated",
                    capacity: 2
                }
            ),
            "{e}"
        );
        gate_tx.send(()).unwrap();
        assert_eq!(dev.recv_timeout(WAIT).unwrap(), 0);
        assert_eq!(started_rx.recv_timeout(WAIT).unwrap(), 1);
        dev.submit(3).unwrap();
        for _ in 0..3 {
            gate_tx.send(()).unwrap();
        }
        let rest: Vec<_> = (0..3).map(|_| dev.recv_timeout(WAIT).unwrap()).collect();
        assert_eq!(rest, vec![1, 2, 3]);
        // Nothing waits for an answer: none comes.
        assert!(matches!(
            dev.recv_timeout(Duration::from_millis(20)),
            Err(HwError::Timeout { .. })
        ));
    }

    /// A device's error is its answer; a device that panics ends its
    /// thread, which wakes the task awaiting its answer with a fault, and
    /// every later call is refused as a fault.
    #[test]
    fn a_driver_fault_reaches_the_daemon() {
        let (dev, ()) = DeviceThread::spawn(
            "faulty",
            2,
            || Ok(((), ())),
            |_: &mut (), x: i32| -> Result<i32, HwError> {
                match x {
                    0 => Err(HwError::Invalid {
                        device: "faulty",
                        reason: "refused".into(),
                    }),
                    1 => {
                        // Answered after the task is parked awaiting it.
                        std::thread::sleep(Duration::from_millis(50));
                        panic!("the driver crashed")
                    }
                    x => Ok(x),
                }
            },
        )
        .unwrap();
        let rt = runtime();
        rt.block_on(async {
            let e = dev.call(0).await.unwrap().unwrap_err();
            assert!(e.to_string().contains("refused"), "{e}");
            assert_eq!(dev.call(5).await.unwrap().unwrap(), 5);
            let t = Instant::now();
            let e = dev.call(1).await.unwrap_err();
            assert!(matches!(e, HwError::ThreadGone { device: "faulty" }), "{e}");
            assert!(t.elapsed() < WAIT);
            assert!(matches!(
                dev.call(5).await.unwrap_err(),
                HwError::ThreadGone { .. }
            ));
        });
        // The thread's last drops follow its answers' queue closing.
        let t = Instant::now();
        while dev.is_running() && t.elapsed() < WAIT {
            std::thread::sleep(Duration::from_millis(1));
        }
        assert!(!dev.is_running());
        assert!(matches!(dev.shutdown(), Err(HwError::ThreadGone { .. })));
    }

    /// A device that cannot open is an error of `spawn`, with the thread
    /// joined; one whose opening panics is a fault.
    #[test]
    fn a_device_that_cannot_open_is_refused() {
        let e = DeviceThread::<u8, u8>::spawn(
            "absent",
            1,
            || -> Result<((), ()), HwError> {
                Err(HwError::Invalid {
                    device: "absent",
                    reason: "no such device".into(),
                })
            },
            |_, x| x,
        )
        .err()
        .unwrap();
        assert!(e.to_string().contains("no such device"), "{e}");
        let e = DeviceThread::<u8, u8>::spawn(
            "broken",
            1,
            || -> Result<((), ()), HwError> { panic!("cannot open") },
            |_, x| x,
        )
        .err()
        .unwrap();
        assert!(matches!(e, HwError::ThreadGone { device: "broken" }), "{e}");
    }

    /// Shutting down handles the commands queued before, drops the device
    /// on its own thread, and joins it; dropping the handle does the same.
    #[test]
    fn shutdown_handles_what_was_queued_and_joins_the_thread() {
        let (dev, thread, dropped) = counter(4);
        dev.submit(1).unwrap();
        dev.submit(2).unwrap();
        assert!(dev.is_running());
        dev.shutdown().unwrap();
        assert_eq!(*dropped.lock().unwrap(), Some(thread));

        let handled = Arc::new(AtomicBool::new(false));
        let h = Arc::clone(&handled);
        let (dev, ()) = DeviceThread::spawn(
            "slow",
            1,
            || Ok(((), ())),
            move |_: &mut (), ()| {
                std::thread::sleep(Duration::from_millis(50));
                h.store(true, Ordering::SeqCst);
            },
        )
        .unwrap();
        dev.submit(()).unwrap();
        drop(dev);
        assert!(handled.load(Ordering::SeqCst), "the queued command ran");
    }
}
