#!/usr/bin/env python3
"""Receive efc camera frames in Python through the iceoryx2 bindings.

This example shows how a Python process joins an efc instance's bus:

* the iceoryx2 configuration efc uses: the built-in default with
  ``global.prefix`` set to the instance's prefix (no config file is read);
* opening the publish-subscribe service ``efc/<instance>/camera/frame`` with
  efc's message type (a ``[f32]`` slice of pixels behind the user header
  ``efc_v7_FrameHeader``, mirrored here as a ctypes ``Structure``), its
  sizing, and the required service attribute ``efc.schema`` = ``"7"`` (``SCHEMA_VERSION`` below);
* waiting on the companion event service of the same name, which efc's
  publishers notify after every send (so the script sleeps until a frame
  arrives instead of polling);
* reading the header and the pixels of each sample in place (zero copy).

It prints one line per frame and exits after ``--count`` frames (status 0),
or after ``--timeout`` seconds without them (status 1). Bus errors, such as
a service created by an efc build with another schema, exit with status 2.

Try it against efc's deterministic test traffic::

    python3 examples/python/camera_frames.py --instance demo --count 5 &
    cargo run --release --bin efcctl -- bus --instance demo \\
        send --topic camera/frame --count 20 --interval-ms 50

Needs the bindings: ``pip install 'iceoryx2==0.10.*'``.
"""

import argparse
import ctypes
import signal
import sys
import time
import zlib

import iceoryx2 as iox2

# Must match efc_bus::schema::SCHEMA_VERSION and SCHEMA_ATTRIBUTE.
SCHEMA_VERSION = "7"
SCHEMA_ATTRIBUTE = "efc.schema"

TOPIC = "camera/frame"

# Sizing of the camera/frame service (efc_bus::topics, `Frame`'s QoS). When
# this script is the first to open the service it creates it with exactly
# these values, so efc's daemons can open it afterwards; when a daemon created
# it, opening only requires the service to offer at least as much.
MAX_PUBLISHERS = 2
MAX_SUBSCRIBERS = 6
SUBSCRIBER_BUFFER = 8
HISTORY = 0

# Longest single wait, so the timeout is checked regularly.
MAX_WAIT_S = 0.5

# What the bindings raise when the bus cannot be joined.
OPEN_ERRORS = (
    iox2.SemanticStringError,  # a name iceoryx2 refuses (prefix, service)
    iox2.NodeCreationFailure,
    iox2.PublishSubscribeOpenOrCreateError,  # e.g. IncompatibleTypes/-Attributes
    iox2.EventOpenOrCreateError,
    iox2.SubscriberCreateError,  # e.g. all subscriber slots taken
    iox2.ListenerCreateError,
)


class FrameHeader(ctypes.Structure):
    """Mirror of the Rust `#[repr(C)]` efc_bus::schema::FrameHeader (64 bytes)."""

    _fields_ = [
        ("frame_seq", ctypes.c_uint64),  # frame sequence number
        ("req_seq", ctypes.c_uint64),  # request answered (u64::MAX: free-running)
        ("dm_applied_seq", ctypes.c_uint64),  # DM state during the exposure
        ("t_acq_ns", ctypes.c_uint64),  # exposure start [ns]
        ("t_write_ns", ctypes.c_uint64),  # written to the bus [ns]
        ("exposure_s", ctypes.c_double),  # exposure time [s]
        ("width", ctypes.c_uint32),  # [px]
        ("height", ctypes.c_uint32),  # [px]
        ("saturated", ctypes.c_uint32),  # pixels at full well
        ("reserved", ctypes.c_uint32),  # 0
    ]

    @staticmethod
    def type_name() -> str:
        """The iceoryx2 type name: the Rust struct's `#[type_name]`."""
        return "efc_v7_FrameHeader"


# iceoryx2 compares the header's name, size and alignment with the Rust side.
assert ctypes.sizeof(FrameHeader) == 64 and ctypes.alignment(FrameHeader) == 8


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description="Print the camera frames of an efc instance.")
    p.add_argument("--instance", default="hcst", help="efc instance (default: hcst)")
    p.add_argument("--prefix", default="efc_", help="iceoryx2 file prefix (default: efc_)")
    p.add_argument("--count", type=int, default=10, help="frames to receive (default: 10)")
    p.add_argument(
        "--timeout",
        type=float,
        default=10.0,
        help="give up after this many seconds (default: 10)",
    )
    return p.parse_args()


def open_bus(instance: str, prefix: str):
    """Returns (node, subscriber, listener) of the instance's camera frames."""
    # efc's configuration: the defaults plus the prefix. `config.default()`
    # (not `config.global_config()`) so that no config file is picked up.
    config = iox2.config.default()
    config.global_cfg.prefix = iox2.FileName.new(prefix)

    # Signal handling stays with Python (KeyboardInterrupt, SIGTERM below),
    # as efc's daemons also disable iceoryx2's own.
    node = (
        iox2.NodeBuilder.new()
        .name(iox2.NodeName.new("py-camera-frames"))
        .config(config)
        .signal_handling_mode(iox2.SignalHandlingMode.Disabled)
        .create(iox2.ServiceType.Ipc)
    )

    service_name = iox2.ServiceName.new(f"efc/{instance}/{TOPIC}")
    # The schema version is a required attribute: a service made by an efc
    # build of another schema fails to open instead of delivering garbage.
    schema = iox2.AttributeVerifier.new().require(
        iox2.AttributeKey.new(SCHEMA_ATTRIBUTE), iox2.AttributeValue.new(SCHEMA_VERSION)
    )

    frames = (
        node.service_builder(service_name)
        .publish_subscribe(iox2.Slice[ctypes.c_float])
        .user_header(FrameHeader)
        .max_publishers(MAX_PUBLISHERS)
        .max_subscribers(MAX_SUBSCRIBERS)
        .subscriber_max_buffer_size(SUBSCRIBER_BUFFER)
        .history_size(HISTORY)
        .enable_safe_overflow(True)
        .open_or_create_with_attributes(schema)
    )
    # The companion event service, notified after each frame.
    wakeup = (
        node.service_builder(service_name)
        .event()
        .max_notifiers(MAX_PUBLISHERS)
        .max_listeners(MAX_SUBSCRIBERS)
        .open_or_create_with_attributes(schema)
    )
    # The listener first: a frame sent once the subscriber exists always
    # leaves a notification behind.
    listener = wakeup.listener_builder().create()
    subscriber = frames.subscriber_builder().create()
    return node, subscriber, listener


def pixels(sample) -> memoryview:
    """The frame's pixels as a float memoryview over shared memory (no copy).

    The element count comes from the sample header: the 0.10 bindings'
    `sample.payload().len()` counts bytes, not elements, for slices of types
    wider than a byte. The view is valid only while `sample` is alive.
    """
    n = sample.header.number_of_elements
    array = (ctypes.c_float * n).from_address(sample.payload_ptr)
    return memoryview(array).cast("B").cast("f")


def print_frame(sample) -> None:
    h = sample.user_header().contents
    px = pixels(sample)
    print(
        f"frame_seq={h.frame_seq} req_seq={h.req_seq} dm_applied_seq={h.dm_applied_seq} "
        f"exposure_s={h.exposure_s!r} width={h.width} height={h.height} "
        f"saturated={h.saturated} n_pixels={len(px)} "
        f"pixels_crc32={zlib.crc32(px.cast('B')):08x}",
        flush=True,
    )


def receive(subscriber, listener, count: int, timeout_s: float) -> int:
    """Prints `count` frames; returns how many arrived before the timeout."""
    deadline = time.monotonic() + timeout_s
    received = 0
    while received < count:
        # Everything already buffered...
        sample = subscriber.receive()
        if sample is not None:
            print_frame(sample)
            received += 1
            del sample  # returns the sample to the publisher at once
            continue
        # ...then sleep until a publisher notifies (or the deadline passes).
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            break
        try:
            listener.timed_wait(iox2.Duration.from_secs_f64(min(remaining, MAX_WAIT_S)))
        except iox2.ListenerWaitError as e:
            # A signal interrupts the wait; Python raises KeyboardInterrupt
            # for it right after. Anything else is a real failure.
            if "InterruptSignal" not in str(e):
                raise
    return received


def main() -> int:
    args = parse_args()
    # SIGTERM ends the script like Ctrl-C, so the node is released cleanly.
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        node, subscriber, listener = open_bus(args.instance, args.prefix)
    except OPEN_ERRORS as e:
        service = f"efc/{args.instance}/{TOPIC}"
        print(f"cannot open {service}: {type(e).__name__}: {e}", file=sys.stderr)
        return 2
    # Tells whoever started the script that frames sent from now on arrive.
    print(
        f"subscribed to efc/{args.instance}/{TOPIC} (prefix {args.prefix})",
        file=sys.stderr,
        flush=True,
    )
    try:
        received = receive(subscriber, listener, args.count, args.timeout)
    except KeyboardInterrupt:
        return 130
    finally:
        # Ports before the node that owns them.
        del subscriber, listener, node
    if received < args.count:
        print(f"timeout: {received} of {args.count} frames in {args.timeout} s", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
