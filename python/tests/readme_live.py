"""Runs the README's live-camera example headless (tests/python_package.rs).

Usage: readme_live.py EXAMPLE_FILE INSTANCE PREFIX FRAMES

The example's code runs unchanged, with three hooks set first: efc.Bus joins
INSTANCE/PREFIX (the test's bus) whatever the example names; a subscription
says "subscribed to camera/frame" on stderr; plt.pause (the example's redraw)
notes the frame shown (its frame_seq and the sum of the image displayed) and,
after FRAMES different frames, closes the figure, which ends the example's
loop. Prints one line per frame shown: "shown SEQ SUM". Exits 1 if the frames
do not come within 60 s.
"""

import sys
import time

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

import efc  # noqa: E402
import efc.bus  # noqa: E402

example, instance, prefix, wanted = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])


class TestBus(efc.bus.Bus):
    def __init__(self, _instance="hcst", _prefix="efc_", *args, **kw):
        super().__init__(instance, prefix, *args, **kw)

    def subscribe(self, topic, *args, **kw):
        s = super().subscribe(topic, *args, **kw)
        print(f"subscribed to {topic}", file=sys.stderr, flush=True)
        return s


efc.Bus = TestBus
code = open(example).read()
scope = {"__name__": "__main__"}
shown = []
deadline = time.monotonic() + 60
real_pause = plt.pause


def pause(interval):
    m, im = scope.get("m"), scope.get("im")
    if m is not None and im is not None:
        seq = int(m.header.frame_seq)
        if not shown or shown[-1] != seq:
            shown.append(seq)
            print(f"shown {seq} {float(im.get_array().sum())}", flush=True)
    if len(shown) >= wanted:
        plt.close("all")
    elif time.monotonic() > deadline:
        print(f"timeout: {len(shown)} frames shown", file=sys.stderr)
        sys.exit(1)
    real_pause(interval)


plt.pause = pause
exec(compile(code, "README.md", "exec"), scope)
