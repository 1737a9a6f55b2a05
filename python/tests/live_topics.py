#!/usr/bin/env python3
"""Test helper of tests/python_package.rs: subscribes with efc.Bus to every
topic of the schema, says "subscribed" on stderr, then prints each message
received as one JSON line: the topic, every header field by name (floats as
their bit patterns, so NaNs compare), the payload's length and the CRC-32
of its bytes. Exits 0 once every topic gave --count messages, 1 on timeout.
"""
import argparse
import json
import sys
import time
import zlib

import numpy as np

import efc


def bits(v):
    a = np.atleast_1d(np.asarray(v))
    if a.dtype.kind == "f":
        a = a.view(f"<u{a.dtype.itemsize}")
    return [int(x) for x in a]


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--instance", required=True)
    p.add_argument("--prefix", required=True)
    p.add_argument("--count", type=int, default=3)
    p.add_argument("--timeout", type=float, default=30.0)
    a = p.parse_args()
    bus = efc.Bus(a.instance, a.prefix, name="py-live-topics")
    subs = {t: bus.subscribe(t) for t in bus.schema.topics}
    print(f"subscribed to {len(subs)} topics", file=sys.stderr, flush=True)
    got = {t: 0 for t in subs}
    deadline = time.monotonic() + a.timeout
    while any(n < a.count for n in got.values()):
        if time.monotonic() > deadline:
            print(f"timeout: {got}", file=sys.stderr)
            return 1
        idle = True
        for t, s in subs.items():
            m = s.receive()
            if m is None:
                continue
            idle = False
            spec = bus.schema.topics[t]
            fields = {f.name: bits(m.header[f.name]) for f in spec.header.fields}
            data = b"" if m.data is None else m.data.tobytes()
            n = 0 if m.data is None else len(m.data)
            print(json.dumps({"topic": t, "fields": fields, "n": n, "crc": zlib.crc32(data)}), flush=True)
            m.release()
            got[t] += 1
        if idle:
            time.sleep(0.005)
    return 0


if __name__ == "__main__":
    sys.exit(main())
