//! The sequencer's only contact with the world: an inbox of events, an
//! outbox of actions, the time, and the next time it wants to be woken.
//! The run logic is written as `async` code over it; nothing in it does I/O
//! or reads a clock, so it runs the same under the bus adapter and under a
//! test's scripted events.

use std::cell::{Cell, RefCell};
use std::collections::VecDeque;
use std::future::Future;
use std::pin::Pin;
use std::task::{Context, Poll};
use std::time::Duration;

use crate::io::{Action, Event};

/// Events in, actions out, time.
pub(crate) struct Port {
    inbox: RefCell<VecDeque<Event>>,
    outbox: RefCell<Vec<Action>>,
    now: Cell<Duration>,
    wake: Cell<Option<Duration>>,
    /// The logic waits at a flush point: the actions so far are to be
    /// carried out before it goes on.
    flushing: Cell<bool>,
}

impl Port {
    pub(crate) fn new() -> Self {
        Port {
            inbox: RefCell::new(VecDeque::new()),
            outbox: RefCell::new(Vec::new()),
            now: Cell::new(Duration::ZERO),
            wake: Cell::new(None),
            flushing: Cell::new(false),
        }
    }

    /// The time of the event being handled (since the adapter's epoch).
    pub(crate) fn now(&self) -> Duration {
        self.now.get()
    }

    pub(crate) fn set_now(&self, now: Duration) {
        self.now.set(now);
    }

    pub(crate) fn push(&self, ev: Event) {
        self.inbox.borrow_mut().push_back(ev);
    }

    pub(crate) fn has_events(&self) -> bool {
        !self.inbox.borrow().is_empty()
    }

    pub(crate) fn act(&self, a: Action) {
        self.outbox.borrow_mut().push(a);
    }

    pub(crate) fn take_actions(&self) -> Vec<Action> {
        std::mem::take(&mut *self.outbox.borrow_mut())
    }

    /// When the logic wants a [`Event::Tick`] at the latest.
    pub(crate) fn wake(&self) -> Option<Duration> {
        self.wake.get()
    }

    /// Whether the logic waits at a flush point.
    pub(crate) fn flushing(&self) -> bool {
        self.flushing.get()
    }

    /// A flush point: the logic stops once, so that the actions it has
    /// emitted (a probe, a request) are carried out before the work that
    /// follows (a status).
    pub(crate) fn flush(&self) -> Flush<'_> {
        Flush(self, false)
    }

    /// The next event; a [`Event::Tick`] is due at `until` if none comes.
    pub(crate) fn next(&self, until: Duration) -> NextEvent<'_> {
        self.wake.set(Some(until));
        NextEvent(self)
    }
}

/// Resolves to the next event of the inbox.
pub(crate) struct NextEvent<'a>(&'a Port);

impl Future for NextEvent<'_> {
    type Output = Event;

    fn poll(self: Pin<&mut Self>, _: &mut Context<'_>) -> Poll<Event> {
        match self.0.inbox.borrow_mut().pop_front() {
            Some(e) => {
                self.0.wake.set(None);
                Poll::Ready(e)
            }
            None => Poll::Pending,
        }
    }
}

/// Resolves on its second poll (see [`Port::flush`]).
pub(crate) struct Flush<'a>(&'a Port, bool);

impl Future for Flush<'_> {
    type Output = ();

    fn poll(mut self: Pin<&mut Self>, _: &mut Context<'_>) -> Poll<()> {
        if self.1 {
            self.0.flushing.set(false);
            Poll::Ready(())
        } else {
            self.1 = true;
            self.0.flushing.set(true);
            Poll::Pending
        }
    }
}
