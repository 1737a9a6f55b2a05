"""The simulated bench's true SMF NI of each iteration of a recorded run.

Over the bus, the loop's SMF NI (``loop/status``' ``ni_smf``) is what the
photodiode measured. The simulated plant publishes the truth of every DM
state on ``sim/state`` (its first message of a state carries the fiber
powers relative to P0, i.e. the SMF NI, with ``width`` 0). An iteration's
truth is the power, in the fiber of the reading, of the DM state its
unprobed reading (``measure/request`` role 0) was taken under; a retried
iteration's last attempt counts.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict

import numpy as np

from .recording import Recording


@dataclass(frozen=True)
class Truth:
    """One iteration: the true SMF NI, the measured one (``nan`` when no
    ``loop/status`` of the iteration was recorded), and the request and DM
    state of its unprobed reading."""

    iteration: int
    true_ni: float
    measured_ni: float
    req_seq: int
    dm_applied_seq: int


def truth_by_iteration(rec: Recording) -> Dict[int, Truth]:
    """{iteration: :class:`Truth`} of the iterations whose unprobed reading
    and its DM state's ``sim/state`` are in the recording ``rec``."""
    unprobed = rec.topics.get("measure/request")
    readings = rec.topics.get("photodiode/reading")
    states = rec.topics.get("sim/state")
    if unprobed is None or readings is None or states is None:
        return {}
    role = unprobed.header.role
    req = {int(r): int(i) for r, i, ro in zip(unprobed.header.req_seq, unprobed.header.iteration, role) if ro == 0}
    reading = {
        int(h.req_seq): (int(h.dm_applied_seq), int(h.fiber)) for h in readings.header
    }
    state = {}
    for h, p in zip(states.header, states.payload):
        if h.width == 0 and len(p) >= 1:
            state[int(h.dm_applied_seq)] = p[: int(h.n_fibers)] if h.n_fibers else p[:1]
    measured: Dict[int, float] = {}
    status = rec.topics.get("loop/status")
    if status is not None:
        for h in status.header:
            if np.isfinite(h.ni_smf):
                measured[int(h.iteration)] = float(h.ni_smf)
    out: Dict[int, Truth] = {}
    for rs in sorted(req):
        it = req[rs]
        if rs not in reading:
            continue
        das, fiber = reading[rs]
        powers = state.get(das)
        if powers is None or fiber >= len(powers):
            continue
        out[it] = Truth(it, float(powers[fiber]), measured.get(it, float("nan")), rs, das)
    return out
