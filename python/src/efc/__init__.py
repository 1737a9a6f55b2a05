"""efc from Python: the live bus and the recordings of an efc bench as numpy.

* :class:`Bus` joins an instance's bus (``Bus("hcst", "efc_")``);
  ``bus.subscribe("camera/frame")`` and ``bus.latest("loop/status")`` give
  each message as a header with the schema's named fields and the payload
  as a numpy array (zero copy from iceoryx2's shared memory);
* :func:`read_recording` reads a ``.efcrec`` (``efcctl record``, a run's
  ``bus.efcrec``) into numpy per topic, every record's CRC checked;
* :func:`to_fits` writes a recording topic's arrays as a FITS cube with its
  headers as a binary table (needs astropy, the ``fits`` extra);
* :class:`Schema` is the message schema, built from the JSON that
  ``efcctl bus schema --json`` prints (shipped as ``schema.json``);
* :mod:`efc.drivers` is the DM driver kit: a lab's DM as a driver process
  of efc-dm (``DmDriver``, ``serve_dm``), and ``FakeDm``, a driver of no
  hardware with faults to try (``python3 -m efc.drivers fake-dm``;
  ``docs/DRIVERS.md``); ``bus.publish(topic)`` gives its publishers.

The command line ``efc-rec summary FILE`` and ``efc-rec truth FILE`` are
in :mod:`efc.cli`. The bus needs the ``iceoryx2`` bindings (0.10), which are
imported only when a :class:`Bus` is made: reading recordings needs numpy
alone.
"""

from .recording import Recording, RecordingError, TopicRecords, read_recording
from .fits import to_fits
from .schema import Schema, SchemaError, default_schema

__version__ = "0.1.0"

__all__ = [
    "Bus",
    "Message",
    "Recording",
    "RecordingError",
    "Schema",
    "SchemaError",
    "SchemaMismatch",
    "Subscription",
    "TopicRecords",
    "default_schema",
    "read_recording",
    "to_fits",
]


def __getattr__(name):
    # The bus (and so the iceoryx2 bindings) only when asked for.
    if name in ("Bus", "Message", "SchemaMismatch", "Subscription"):
        from . import bus

        return getattr(bus, name)
    raise AttributeError(f"module 'efc' has no attribute {name!r}")
