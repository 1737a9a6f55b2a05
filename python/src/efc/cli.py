"""``efc-rec``: a recording's summary, and the true against the measured
SMF NI of a recorded simulated run.

    efc-rec summary FILE   # instance, schema, per topic: type, records, time span
    efc-rec truth FILE     # per iteration: the plant's true SMF NI, the measured one
    efc-rec fits FILE TOPIC OUT.fits  # a topic as FITS (efc.to_fits; needs astropy)

Exit status 0; 1 when the file cannot be read (the message names the byte
offset of a corrupt or truncated record); 2 for bad usage.
"""

from __future__ import annotations

import argparse
import datetime
import sys
from typing import List, Optional

from .recording import Recording, RecordingError, read_recording
from .truth import truth_by_iteration


def summary(rec: Recording) -> str:
    """The summary ``efc-rec summary`` prints: one line per topic of the
    table (records, payload elements, first and last receive time [s])."""
    start = datetime.datetime.fromtimestamp(rec.start_unix_ns / 1e9, tz=datetime.timezone.utc)
    lines = [
        f"{rec.path}: instance {rec.instance}, schema v{rec.schema_version}, "
        f"started {start.isoformat(timespec='milliseconds')}",
        f"{'topic':<22} {'type':<30} {'records':>8} {'elements':>10} {'first [s]':>10} {'last [s]':>10}",
    ]
    total, t0, t1 = 0, None, None
    for info in rec.table:
        t = rec.topics[info.name]
        n = len(t)
        total += n
        elems = sum(len(p) for p in t.payload) if t.element_dtype is not None else 0
        if n:
            first, last = float(t.t_s.min()), float(t.t_s.max())
            t0 = first if t0 is None else min(t0, first)
            t1 = last if t1 is None else max(t1, last)
            span = f"{first:>10.3f} {last:>10.3f}"
        else:
            span = f"{'-':>10} {'-':>10}"
        lines.append(f"{info.name:<22} {info.type_name:<30} {n:>8} {elems:>10} {span}")
    span = 0.0 if t0 is None else t1 - t0
    lines.append(f"{total} records in {len(rec.table)} topics over {span:.3f} s")
    if rec.error is not None:
        lines.append(f"stopped early: {rec.error}")
    return "\n".join(lines)


def truth(rec: Recording) -> str:
    """The table ``efc-rec truth`` prints: per iteration the simulated
    plant's true SMF NI (``sim/state``) beside the measured one
    (``loop/status``), their ratio, and the unprobed reading's request and
    DM state."""
    t = truth_by_iteration(rec)
    lines = [f"{'iteration':>9} {'true_ni':>11} {'measured_ni':>11} {'measured/true':>13} {'req_seq':>8} {'dm_state':>20}"]
    for it in sorted(t):
        x = t[it]
        ratio = x.measured_ni / x.true_ni if x.true_ni != 0 else float("nan")
        lines.append(
            f"{it:>9} {x.true_ni:>11.4e} {x.measured_ni:>11.4e} {ratio:>13.3f} {x.req_seq:>8} {x.dm_applied_seq:>20}"
        )
    if not t:
        lines.append("(no iteration: the recording needs measure/request, photodiode/reading and sim/state)")
    return "\n".join(lines)


def main(argv: Optional[List[str]] = None) -> int:
    """Entry point of ``efc-rec``."""
    p = argparse.ArgumentParser(prog="efc-rec", description="Read an efc bus recording (.efcrec).")
    sub = p.add_subparsers(dest="command", required=True)
    for name, help_text in (
        ("summary", "instance, schema, and per topic its type, records and time span"),
        ("truth", "per iteration the simulated plant's true SMF NI beside the measured one"),
    ):
        s = sub.add_parser(name, help=help_text)
        s.add_argument("file", help="the recording (.efcrec)")
    s = sub.add_parser("fits", help="a topic's payloads as a FITS image, its headers as a table")
    s.add_argument("file", help="the recording (.efcrec)")
    s.add_argument("topic", help="the topic (e.g. camera/frame)")
    s.add_argument("out", help="the FITS file to write (not overwritten)")
    a = p.parse_args(argv)
    try:
        rec = read_recording(a.file, strict=a.command == "truth")
    except (RecordingError, OSError) as e:
        print(f"efc-rec: {a.file}: {e}", file=sys.stderr)
        return 1
    if a.command == "fits":
        from .fits import to_fits

        if a.topic not in rec.topics:
            print(f"efc-rec: {a.file}: no topic {a.topic!r}", file=sys.stderr)
            return 2
        try:
            to_fits(rec.topics[a.topic], a.out, recording=rec)
        except (ImportError, ValueError, OSError) as e:
            print(f"efc-rec: {a.out}: {e}", file=sys.stderr)
            return 1
        print(f"{a.out}: {len(rec.topics[a.topic])} records of {a.topic}")
        return 0
    try:
        print(summary(rec) if a.command == "summary" else truth(rec))
    except BrokenPipeError:
        return 141
    if a.command == "summary" and rec.error is not None:
        print(f"efc-rec: {a.file}: {rec.error}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
