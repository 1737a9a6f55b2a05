#!/usr/bin/env python3
"""Test helper of tests/python_package.rs: reads a recording with
efc.read_recording (strict=False) and prints every record in file order,
`topic seq t_ns offset header_crc payload_crc elements`, then `end N` or
`error N OFFSET`: the good records and the offset of the first bad one."""
import sys
import zlib

import efc

rec = efc.read_recording(sys.argv[1], strict=False)
index = {t: 0 for t in rec.topics}
for name in rec.order:
    t = rec.topics[name]
    i = index[name]
    index[name] += 1
    p = t.payload[i]
    print(name, int(t.seq[i]), int(t.t_ns[i]), int(t.offset[i]), zlib.crc32(t.header[i].tobytes()),
          zlib.crc32(p.tobytes()), len(p))
n = len(rec.order)
print(f"end {n}" if rec.error is None else f"error {n} {rec.error.offset}")
