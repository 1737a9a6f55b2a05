"""Device drivers for efc's DM writer, as separate processes on the bus.

A driver owns one physical device and speaks efc's DM driver protocol
(``docs/DRIVERS.md``) on the instance's bus: efc-dm, with ``[dm] backend =
"driver"``, still validates, sums, limits and trips every command, then
sends it on ``driver/dm/command`` and waits ``[dm] driver_timeout_ms`` for
this process's ``driver/dm/ack`` of it. A lab fills a :class:`DmDriver`
subclass with its vendor SDK's calls and runs it with :func:`serve_dm`::

    class MyDm(efc.drivers.DmDriver):
        def open(self):  self.dm = vendor.open("serial")
        def write(self, heights_m, applied_seq):  self.dm.set(heights_m * 1e9)
        def safe(self):  self.dm.relax()
        def close(self):  self.dm.close()

    efc.drivers.serve_dm(MyDm(), efc.Bus(instance="hcst", prefix="efc_"))

Heights are metres, one per actuator (row-major, as ``dm/applied``), already
finite and within ``[dm]``'s stroke and step limits; ``write`` returns when
the device has taken the command (efc-dm waits its own ``settle_ms``).
Raising :class:`DriverError` (or any exception) answers the command failed,
with its reason: efc-dm treats it as a device fault and asks for
:meth:`DmDriver.safe`.

:class:`FakeDm` is a driver of no hardware: it forwards each write to efc's
simulated bench (``sim/dm``, as efc's own simulated DM does, and waits for
the plant's ``sim/state`` of it), with configurable latency, jitter and
faults (:class:`Faults`: stuck acknowledgements, a crash, acknowledgements
of the wrong command, failures), so the whole loop runs through a driver
process and each fault can be tried. ``python3 -m efc.drivers fake-dm
--help`` runs it.
"""

from __future__ import annotations

import argparse
import os
import random
import sys
import time
from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np

#: ``DriverCommand.kind``: set the heights of the payload.
WRITE = 1
#: ``DriverCommand.kind``: put the DM in its safe state (the vendor's call).
SAFE = 2
#: ``DriverCommand.kind``: efc-dm is closing the device.
CLOSE = 3
#: The protocol version every acknowledgement carries.
PROTOCOL = 1
#: ``DriverAck.status``: done.
OK = 0

_KIND = {WRITE: "write", SAFE: "safe", CLOSE: "close"}


class DriverError(RuntimeError):
    """A command the device refused or failed: ``status`` (non-zero) and
    the reason travel back in the acknowledgement."""

    def __init__(self, status: int, reason: str):
        super().__init__(reason)
        self.status = int(status) if status else 1


class DmDriver:
    """A DM driver: subclass it and fill :meth:`open`, :meth:`write`,
    :meth:`safe` and :meth:`close` with the vendor SDK's calls."""

    def open(self) -> None:
        """Opens the device (before the first command, and again after a
        :meth:`close` when efc-dm comes back)."""

    def write(self, heights_m: np.ndarray, applied_seq: int) -> None:
        """Sets every actuator to ``heights_m`` [m] (DM state ``applied_seq``
        of ``dm/applied``); returns once the device took the command."""
        raise NotImplementedError

    def safe(self) -> None:
        """Puts the DM in its safe state by the vendor's own call."""
        raise NotImplementedError

    def close(self) -> None:
        """Releases the device (efc-dm is shutting down, after its safe state)."""


@dataclass
class Faults:
    """Faults a driver can be told to show (for tests), by the number of
    commands answered before: ``latency_s`` (+ uniform ``jitter_s``) before
    each acknowledgement; after ``stuck_after`` commands no more
    acknowledgements (the process goes on reading); after ``crash_after``
    the process exits at the next command (status 3); after
    ``wrong_seq_after`` acknowledgements name the next command; after
    ``fail_after`` every command fails (status 7)."""

    latency_s: float = 0.0
    jitter_s: float = 0.0
    stuck_after: Optional[int] = None
    crash_after: Optional[int] = None
    wrong_seq_after: Optional[int] = None
    fail_after: Optional[int] = None
    seed: int = 0


def serve_dm(
    driver: DmDriver,
    bus,
    faults: Optional[Faults] = None,
    log: Callable[[str], None] = lambda s: print(s, flush=True),
    until: Optional[Callable[[], bool]] = None,
) -> None:
    """Serves ``driver`` on ``bus`` (an :class:`efc.Bus`): every command on
    ``driver/dm/command`` is carried out and acknowledged on
    ``driver/dm/ack``, one line logged each (``command SEQ KIND applied=N
    status=S``), and a heartbeat as ``efc-driver-dm`` on ``health`` every
    0.1 s between commands; until ``until()`` is true (or for ever)."""

    def write(data, applied):
        driver.write(np.asarray(data, dtype=np.float64), applied)

    _serve(driver, write, bus, "dm", faults, log, until)


def serve_ttm(
    driver: "TtmDriver",
    bus,
    faults: Optional[Faults] = None,
    log: Callable[[str], None] = lambda s: print(s, flush=True),
    until: Optional[Callable[[], bool]] = None,
) -> None:
    """As :func:`serve_dm`, for a tip-tilt mirror's driver on
    ``driver/ttm/command`` and ``driver/ttm/ack`` (a write's payload is
    (tip, tilt) [λ0/D])."""

    def write(data, applied):
        if len(data) != 2:
            raise DriverError(2, f"{len(data)} values, a tip-tilt write has 2 (tip, tilt)")
        driver.write(float(data[0]), float(data[1]), applied)

    _serve(driver, write, bus, "ttm", faults, log, until)


def _serve(driver, write, bus, device: str, faults, log, until) -> None:
    """The protocol loop of ``device``'s driver: ``write(payload,
    applied_seq)`` carries out a write."""
    faults = faults or Faults()
    rng = random.Random(faults.seed)
    commands = bus.subscribe(f"driver/{device}/command")
    acks = bus.publish(f"driver/{device}/ack")
    beat = _Heartbeat(bus, f"efc-driver-{device}")
    opened = False
    answered = 0
    log(f"serving {type(driver).__name__} on {commands.service}")
    while until is None or not until():
        beat.if_due()
        m = commands.receive(timeout=_HEARTBEAT_S / 2, copy=True)
        if m is None:
            continue
        h = m.header
        seq, kind, applied = int(h.seq), int(h.kind), int(h.applied_seq)
        if faults.crash_after is not None and answered >= faults.crash_after:
            log(f"command {seq} {_KIND.get(kind, kind)} applied={applied}: crashing (fault)")
            os._exit(3)
        status, reason = OK, ""
        failing = faults.fail_after is not None and answered >= faults.fail_after
        try:
            if failing:
                raise DriverError(7, "fake failure")
            if not opened and kind != CLOSE:
                driver.open()
                opened = True
            if kind == WRITE:
                if m.data is None or len(m.data) != int(h.n):
                    raise DriverError(2, f"{0 if m.data is None else len(m.data)} heights, the header says {int(h.n)}")
                write(m.data, applied)
            elif kind == SAFE:
                driver.safe()
            elif kind == CLOSE:
                if opened:
                    driver.close()
                opened = False
            else:
                raise DriverError(1, f"unknown command kind {kind}")
        except DriverError as e:
            status, reason = e.status, str(e)
        except Exception as e:  # the device's own failure: answered, not fatal
            status, reason = 1, f"{type(e).__name__}: {e}"
        if faults.stuck_after is not None and answered >= faults.stuck_after:
            log(f"command {seq} {_KIND.get(kind, kind)} applied={applied} status={status}: not acknowledged (fault)")
            answered += 1
            continue
        log(f"command {seq} {_KIND.get(kind, kind)} applied={applied} status={status}")
        delay = faults.latency_s + faults.jitter_s * rng.random()
        if delay > 0:
            time.sleep(delay)
        ack_seq = seq + 1 if faults.wrong_seq_after is not None and answered >= faults.wrong_seq_after else seq
        acks.send(
            acks.header(
                seq=ack_seq,
                t_write_ns=time.monotonic_ns(),
                status=status,
                protocol=PROTOCOL,
                message=reason.encode("utf-8")[:63],
            )
        )
        answered += 1


class TtmDriver:
    """A tip-tilt mirror driver: subclass it and fill :meth:`open`,
    :meth:`write`, :meth:`safe` and :meth:`close`."""

    def open(self) -> None:
        """Opens the device."""

    def write(self, tip: float, tilt: float, applied_seq: int) -> None:
        """Moves to (``tip``, ``tilt``) [λ0/D] (state ``applied_seq`` of
        ``ttm/applied``), already within ``[dm] ttm_range_lam0_d``."""
        raise NotImplementedError

    def safe(self) -> None:
        """Puts the mirror in its safe state (centred, or the vendor's own)."""
        raise NotImplementedError

    def close(self) -> None:
        """Releases the device."""


class _Simulated:
    """What the fake drivers share: the simulated bench's topic they write
    (``topic``), its ``sim/state`` they wait on, and the safe calls counted."""

    def __init__(self, bus, topic: str, plant_timeout_s: float):
        self.bus = bus
        self.topic = topic
        self.plant_timeout_s = plant_timeout_s
        self.safe_calls = 0
        self._sim = None
        self._state = None

    def open(self) -> None:
        if self._sim is None:
            self._sim = self.bus.publish(self.topic)
            self._state = self.bus.subscribe("sim/state")

    def safe(self) -> None:
        self.safe_calls += 1


class FakeTtm(_Simulated, TtmDriver):
    """A tip-tilt mirror of no hardware in front of efc's simulated bench:
    each move checked (finite, within ±``range_lam0_d``), sent to efc-plant
    on ``sim/ttm`` and acknowledged once its ``sim/state`` shows it;
    :meth:`safe` counted in ``safe_calls``."""

    def __init__(self, bus, range_lam0_d: float = 2.0, plant_timeout_s: float = 30.0):
        _Simulated.__init__(self, bus, "sim/ttm", plant_timeout_s)
        self.range_lam0_d = range_lam0_d

    def write(self, tip: float, tilt: float, applied_seq: int) -> None:
        for v in (tip, tilt):
            if not np.isfinite(v) or abs(v) > self.range_lam0_d:
                raise DriverError(2, f"({tip}, {tilt}) outside ±{self.range_lam0_d} λ0/D")
        msg = self._sim.header(applied_seq=applied_seq, t_write_ns=time.monotonic_ns(), tip=tip, tilt=tilt)
        _until_shown(self._sim, msg, None, self._state, "ttm_applied_seq", applied_seq, self.plant_timeout_s)


def _until_shown(pub, header, data, state, field: str, seq: int, timeout_s: float) -> None:
    """Sends ``header`` (and ``data``) on ``pub`` until the plant's
    ``sim/state`` (``state``) shows ``field`` = ``seq``, re-sent every
    0.25 s; a :class:`DriverError` after ``timeout_s``."""
    end = time.monotonic() + timeout_s
    while True:
        pub.send(header, data)
        resend = min(time.monotonic() + 0.25, end)
        while time.monotonic() < resend:
            s = state.receive(timeout=resend - time.monotonic(), copy=True)
            if s is not None and int(getattr(s.header, field)) == seq:
                return
        if time.monotonic() >= end:
            raise DriverError(4, f"the simulated bench did not show state {seq} within {timeout_s} s")


#: The driver's heartbeat period [s] on ``health``.
_HEARTBEAT_S = 0.1


class _Heartbeat:
    """The driver's heartbeat on ``health`` (as efc's daemons beat, no
    configuration digest): ``efcctl status`` lists the driver, and a
    monitor sees it go silent or its process die."""

    def __init__(self, bus, name: str):
        self.pub = bus.publish("health")
        self.name = name.encode("utf-8")
        self.seq = 0
        self.next = 0.0

    def if_due(self) -> None:
        now = time.monotonic()
        if now < self.next:
            return
        self.next = now + _HEARTBEAT_S
        self.pub.send(
            self.pub.header(
                seq=self.seq,
                t_write_ns=time.monotonic_ns(),
                period_ns=int(_HEARTBEAT_S * 1e9),
                name=self.name,
                state=0,
                pid=os.getpid(),
            )
        )
        self.seq += 1


class FakeDm(_Simulated, DmDriver):
    """A DM of no hardware in front of efc's simulated bench: each write is
    checked as a vendor driver would (``actuators`` heights, finite, within
    ±``stroke_m``), then sent to efc-plant on ``sim/dm`` and acknowledged
    once the plant's ``sim/state`` shows it (re-sent every 0.25 s, a
    :class:`DriverError` after ``plant_timeout_s``). :meth:`safe` is
    counted in ``safe_calls`` (the plant keeps the last surface written:
    on a fault efc-dm has written its own safe state just before, when it
    could)."""

    def __init__(self, bus, actuators: int, stroke_m: float = 1.75e-6, plant_timeout_s: float = 30.0):
        _Simulated.__init__(self, bus, "sim/dm", plant_timeout_s)
        self.actuators = actuators
        self.stroke_m = stroke_m

    def write(self, heights_m: np.ndarray, applied_seq: int) -> None:
        if len(heights_m) != self.actuators:
            raise DriverError(2, f"{len(heights_m)} heights for {self.actuators} actuators")
        if not np.all(np.isfinite(heights_m)):
            raise DriverError(2, "a height is not finite")
        worst = float(np.max(np.abs(heights_m))) if len(heights_m) else 0.0
        if worst > self.stroke_m:
            raise DriverError(2, f"a height of {worst:.3e} m beyond the ±{self.stroke_m:.3e} m stroke")
        header = self._sim.header(applied_seq=applied_seq, t_write_ns=time.monotonic_ns(), n=len(heights_m))
        _until_shown(self._sim, header, heights_m, self._state, "dm_applied_seq", applied_seq, self.plant_timeout_s)



def _main(argv=None) -> int:
    from .bus import Bus
    from .schema import Schema

    ap = argparse.ArgumentParser(prog="python3 -m efc.drivers", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="what", required=True)
    f = sub.add_parser("fake-dm", help="a DM driver of no hardware, in front of efc's simulated bench")
    t = sub.add_parser("fake-ttm", help="a tip-tilt mirror driver of no hardware, in front of efc's simulated bench")
    f.add_argument("--stroke-nm", type=float, default=1750.0, help="the fake DM's stroke, ± [nm]")
    t.add_argument("--range-lam0-d", type=float, default=2.0, help="the fake mirror's range, ± [λ0/D] ([dm] ttm_range_lam0_d)")
    for p in (f, t):
        _common_args(p)
    a = ap.parse_args(argv)
    schema = Schema.from_efcctl(a.efcctl, a.config) if a.config else None
    bus = Bus(instance=a.instance, prefix=a.prefix, root=a.root, schema=schema, name=f"efc-driver-{a.what[5:]}")
    faults = Faults(
        latency_s=a.latency_ms * 1e-3,
        jitter_s=a.jitter_ms * 1e-3,
        stuck_after=a.stuck_after,
        crash_after=a.crash_after,
        wrong_seq_after=a.wrong_seq_after,
        fail_after=a.fail_after,
    )
    try:
        if a.what == "fake-dm":
            actuators = bus.schema.sizing["actuators"]
            serve_dm(FakeDm(bus, actuators, stroke_m=a.stroke_nm * 1e-9), bus, faults)
        else:
            serve_ttm(FakeTtm(bus, range_lam0_d=a.range_lam0_d), bus, faults)
    except KeyboardInterrupt:
        return 0
    return 0


def _common_args(f) -> None:
    """The options every fake driver takes."""
    f.add_argument("--instance", default="hcst")
    f.add_argument("--prefix", default="efc_")
    f.add_argument("--root", default=None, help="the bus's root directory ([bus] root)")
    f.add_argument("--config", default=None, help="a bench config: the schema's sizing from `efcctl bus schema`")
    f.add_argument("--efcctl", default="efcctl", help="efcctl, for --config")
    f.add_argument("--latency-ms", type=float, default=0.0)
    f.add_argument("--jitter-ms", type=float, default=0.0)
    f.add_argument("--stuck-after", type=int, default=None, help="stop acknowledging after N commands")
    f.add_argument("--crash-after", type=int, default=None, help="exit (status 3) at the command after N")
    f.add_argument("--wrong-seq-after", type=int, default=None, help="acknowledge the wrong command after N")
    f.add_argument("--fail-after", type=int, default=None, help="fail every command after N (status 7)")


if __name__ == "__main__":
    sys.exit(_main())
