#!/usr/bin/env python3
"""Test helper of tests/python_package.rs: for each recording named on the
command line, one line: `end N` (N good records, clean end), `error N
OFFSET` (N good records before the bad one at OFFSET) or `header-error
OFFSET` (the file header is refused)."""
import sys

import efc

for path in sys.argv[1:]:
    try:
        rec = efc.read_recording(path, strict=False)
    except efc.RecordingError as e:
        print(f"header-error {e.offset}")
        continue
    n = len(rec.order)
    print(f"end {n}" if rec.error is None else f"error {n} {rec.error.offset}")
