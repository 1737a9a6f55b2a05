"""Live access to an efc instance's bus through the iceoryx2 bindings.

``Bus(instance, prefix, root)`` joins the instance as efc's daemons do:
iceoryx2's built-in default configuration with ``global.prefix`` (and the
root directory) set, no config file read, iceoryx2's signal handling off.
Every topic ``T`` is the publish-subscribe service ``efc/<instance>/T``
(the schema's ``service_pattern``) with the topic's sizing and the schema
version as a required attribute, so a service of another efc build fails
to open with :class:`SchemaMismatch`; its companion event service of the same name
wakes the subscriber after each send.

A :class:`Message` has the ``header`` (a numpy record with the schema's
field names; for a topic of one fixed struct, that struct) and ``data``,
the payload as a numpy array over the shared memory, without a copy
(``None`` for a fixed struct). The sample stays borrowed as long as the
message or any view of ``data`` lives; iceoryx2 lends a subscriber at most
2 samples at once (its default), so keep at most one or two, or pass
``copy=True`` (the sample is released at once).
"""

from __future__ import annotations

import ctypes
import time
from typing import Dict, Optional

import numpy as np

from .schema import Schema, TopicSpec, default_schema

# Longest single wait, so a timeout and Ctrl-C are honoured promptly [s].
_MAX_WAIT_S = 0.5


class SchemaMismatch(RuntimeError):
    """A topic's service exists with another schema version or message type
    (it was made by another efc build): iceoryx2's IncompatibleAttributes or
    IncompatibleTypes."""


class Message:
    """One message: ``topic``, ``header`` (numpy record, named fields),
    ``data`` (numpy array of the payload, or ``None``)."""

    __slots__ = ("topic", "header", "data", "_sample")

    def __init__(self, topic: str, header, data: Optional[np.ndarray], sample):
        self.topic = topic
        self.header = header
        self.data = data
        self._sample = sample

    def release(self) -> None:
        """Drops this message's hold of its sample (views of ``data`` still
        keep it until they are gone)."""
        self._sample = None

    def __repr__(self) -> str:
        n = "-" if self.data is None else len(self.data)
        return f"<Message {self.topic}: {self.header!r}, {n} elements>"


class _Endpoint:
    """The publish-subscribe and event services of one topic, opened (or
    created) as efc's daemons do; a schema mismatch raises
    :class:`SchemaMismatch`."""

    def __init__(self, bus: "Bus", spec: TopicSpec):
        iox2 = bus._iox2
        self.spec = spec
        self.service = bus.schema.service_name(bus.instance, spec.topic)
        name = iox2.ServiceName.new(self.service)
        schema = iox2.AttributeVerifier.new().require(
            iox2.AttributeKey.new(bus.schema.attribute), iox2.AttributeValue.new(str(bus.schema.version))
        )
        try:
            self._open(bus, name, schema)
        except (iox2.PublishSubscribeOpenOrCreateError, iox2.EventOpenOrCreateError) as e:
            if "IncompatibleTypes" in str(e) or "IncompatibleAttributes" in str(e):
                raise SchemaMismatch(
                    f"schema mismatch on {self.service}: this package speaks efc bus schema "
                    f"v{bus.schema.version} with message type {spec.header.name}, but the service was "
                    f"created by a build with another schema or type ({e}); stop the other build's "
                    f"daemons (or use another instance) and retry"
                ) from e
            raise
        self._iox2 = iox2

    def _open(self, bus: "Bus", name, schema) -> None:
        """Opens (or creates) the topic's publish-subscribe and event services."""
        iox2 = bus._iox2
        spec = self.spec
        q = spec.qos
        if spec.kind == "slice":
            builder = (
                bus._node.service_builder(name)
                .publish_subscribe(iox2.Slice[spec.element_ctype])
                .user_header(spec.header.ctype)
            )
        else:
            builder = bus._node.service_builder(name).publish_subscribe(spec.header.ctype)
        self._ps = (
            builder.max_publishers(q["publishers"])
            .max_subscribers(q["subscribers"])
            .subscriber_max_buffer_size(q["buffer"])
            .history_size(q["history"])
            .enable_safe_overflow(True)
            .open_or_create_with_attributes(schema)
        )
        self._ev = (
            bus._node.service_builder(name)
            .event()
            .max_notifiers(q["publishers"])
            .max_listeners(q["subscribers"])
            .open_or_create_with_attributes(schema)
        )


class Publication(_Endpoint):
    """A publisher of one topic (from :meth:`Bus.publish`): each
    :meth:`send` also notifies the topic's event service, which wakes
    efc's subscribers."""

    def __init__(self, bus: "Bus", spec: TopicSpec):
        super().__init__(bus, spec)
        builder = self._ps.publisher_builder()
        if spec.kind == "slice":
            builder = builder.initial_max_slice_len(max(spec.max_len, 1))
        self._pub = builder.create()
        self._notifier = self._ev.notifier_builder().create()

    def header(self, **fields) -> np.ndarray:
        """A zeroed header (or message) of this topic as a one-element numpy
        array, with ``fields`` set (a ``bytes`` value fills a byte array)."""
        h = np.zeros(1, dtype=self.spec.header.dtype)
        for k, v in fields.items():
            if isinstance(v, (bytes, bytearray)):
                n = h.dtype.fields[k][0].shape[0]
                h[k][0][: min(len(v), n)] = np.frombuffer(bytes(v[:n]), dtype=np.uint8)
            else:
                h[k] = v
        return h

    def send(self, header: np.ndarray, data: Optional[np.ndarray] = None) -> None:
        """Sends ``header`` (from :meth:`header`) and, for a slice topic, the
        payload ``data`` (converted to the topic's element type)."""
        raw = header.tobytes()
        if len(raw) != self.spec.header.size:
            raise ValueError(f"{self.spec.topic}: a header of {len(raw)} bytes, the schema's has {self.spec.header.size}")
        if self.spec.kind == "slice":
            payload = np.ascontiguousarray(
                np.zeros(0) if data is None else data, dtype=self.spec.element_dtype
            )
            sample = self._pub.loan_slice_uninit(len(payload))
            ctypes.memmove(sample.user_header_ptr, raw, len(raw))
            if len(payload):
                ctypes.memmove(sample.payload_ptr, payload.ctypes.data, payload.nbytes)
        else:
            sample = self._pub.loan_uninit()
            ctypes.memmove(sample.payload_ptr, raw, len(raw))
        sample.assume_init().send()
        self._notifier.notify()

    def close(self) -> None:
        """Releases the ports."""
        self._pub = self._notifier = self._ps = self._ev = None


class Subscription(_Endpoint):
    """A subscriber to one topic (from :meth:`Bus.subscribe`)."""

    def __init__(self, bus: "Bus", spec: TopicSpec):
        super().__init__(bus, spec)
        # The listener first: a message sent once the subscriber exists
        # always leaves a notification behind.
        self._listener = self._ev.listener_builder().create()
        self._sub = self._ps.subscriber_builder().create()

    def _message(self, sample, copy: bool) -> Message:
        spec = self.spec
        if spec.kind == "slice":
            header = spec.header.decode(ctypes.string_at(sample.user_header_ptr, spec.header.size))
            n = sample.header.number_of_elements
            elem = spec.element_dtype
            if n == 0:
                data = np.zeros(0, dtype=elem)
            elif copy:
                data = np.frombuffer(ctypes.string_at(sample.payload_ptr, n * elem.itemsize), dtype=elem)
            else:
                arr = (spec.element_ctype * n).from_address(sample.payload_ptr)
                arr._efc_sample = sample  # the view keeps the sample borrowed
                data = np.frombuffer(arr, dtype=elem)
                data.flags.writeable = False
        else:
            header = spec.header.decode(ctypes.string_at(sample.payload_ptr, spec.header.size))
            data = None
            copy = True
        return Message(spec.topic, header, data, None if copy else sample)

    def _wait(self, deadline: Optional[float]) -> bool:
        """Sleeps until a notification or the deadline; False once it passed."""
        if deadline is None:
            wait = _MAX_WAIT_S
        else:
            wait = min(deadline - time.monotonic(), _MAX_WAIT_S)
            if wait <= 0:
                return False
        try:
            self._listener.timed_wait(self._iox2.Duration.from_secs_f64(wait))
        except self._iox2.ListenerWaitError as e:
            if "InterruptSignal" not in str(e):
                raise
        return True

    def receive(self, timeout: Optional[float] = 0.0, copy: bool = False) -> Optional[Message]:
        """The next message: waits up to ``timeout`` seconds for one
        (``None``: for ever; 0: not at all); ``None`` if none came."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            sample = self._sub.receive()
            if sample is not None:
                return self._message(sample, copy)
            if not self._wait(deadline):
                return None

    def latest(self, timeout: Optional[float] = 0.0, copy: bool = False) -> Optional[Message]:
        """The newest message buffered, dropping the older ones; if none is,
        the next to come within ``timeout`` seconds (as :meth:`receive`)."""
        last = None
        while True:
            sample = self._sub.receive()
            if sample is None:
                break
            last = sample
        if last is not None:
            return self._message(last, copy)
        return self.receive(timeout, copy)

    def __iter__(self):
        """Messages for ever, as they come (zero copy)."""
        while True:
            m = self.receive(timeout=None)
            if m is not None:
                yield m

    def close(self) -> None:
        """Releases the ports (also when the object is collected)."""
        self._sub = self._listener = self._ps = self._ev = None


class Bus:
    """One instance's bus: ``Bus(instance="hcst", prefix="efc_", root=None)``
    as in the configuration's ``[bus]`` section; ``schema`` defaults to the
    package's (``Schema.from_efcctl(config=...)`` for a bench's own sizing).
    """

    def __init__(
        self,
        instance: str = "hcst",
        prefix: str = "efc_",
        root: Optional[str] = None,
        schema: Optional[Schema] = None,
        name: str = "efc-python",
    ):
        import iceoryx2 as iox2

        self._iox2 = iox2
        self.instance = instance
        self.prefix = prefix
        self.schema = schema or default_schema()
        config = iox2.config.default()
        config.global_cfg.prefix = iox2.FileName.new(prefix)
        if root is not None:
            r = str(root)
            config.global_cfg.root_path = iox2.Path.new(r if r.endswith("/") else r + "/")
        self._node = (
            iox2.NodeBuilder.new()
            .name(iox2.NodeName.new(name))
            .config(config)
            .signal_handling_mode(iox2.SignalHandlingMode.Disabled)
            .create(iox2.ServiceType.Ipc)
        )
        self._latest: Dict[str, Subscription] = {}

    def subscribe(self, topic: str) -> Subscription:
        """A new subscriber to ``topic`` (e.g. ``"camera/frame"``)."""
        return Subscription(self, self.schema.topic(topic))

    def publish(self, topic: str) -> Publication:
        """A new publisher of ``topic`` (e.g. ``"driver/dm/ack"``, for a
        driver process: ``efc.drivers``)."""
        return Publication(self, self.schema.topic(topic))

    def latest(self, topic: str, timeout: Optional[float] = 1.0, copy: bool = True) -> Optional[Message]:
        """The newest message of ``topic`` (its current value for a topic
        with history), waiting up to ``timeout`` s when none is buffered;
        a copy by default. The subscriber is kept for the next call."""
        sub = self._latest.get(topic)
        if sub is None:
            sub = self._latest[topic] = self.subscribe(topic)
        return sub.latest(timeout, copy)

    def close(self) -> None:
        """Releases the subscribers and the node."""
        for s in self._latest.values():
            s.close()
        self._latest.clear()
        self._node = None
