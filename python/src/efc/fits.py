"""A recording topic's arrays as a FITS file (needs astropy: ``pip install './python[fits]'``).

:func:`to_fits` writes one topic of a :class:`efc.Recording`
(``rec["camera/frame"]``, ``rec["dm/applied"]``, ...):

* the primary HDU holds the payloads as an image: a cube records × height ×
  width for camera frames, records × n × n for a square DM's heights (n² per
  record), otherwise records × elements; ``BUNIT`` 'adu' for frames, 'm' for
  DM heights, none otherwise; ``TOPIC``, ``TYPENAME``, ``INSTANCE``,
  ``DATE-OBS`` (the recording's start) and ``NRECORDS`` cards;
* the ``HEADERS`` binary table holds every record's header fields (the
  schema's names; array fields as vector columns), with ``REC_SEQ`` (the
  writer's record number) and ``T_S`` (receive time [s after DATE-OBS]).

Every HDU has CHECKSUM and DATASUM.
"""

import datetime
import math
import numpy as np

_MISSING = (
    "efc.to_fits needs astropy (>= 6): pip install './python[fits]' or pip install 'astropy>=6'"
)


def _astropy():
    try:
        from astropy.io import fits
    except ImportError as e:  # the optional extra is not installed
        raise ImportError(_MISSING) from e
    return fits


def _image(records) -> np.ndarray:
    """The payloads as an image: frames as cubes, square DMs as n × n."""
    data = records.stack()
    name = records.name
    head = records.header
    if name == "camera/frame" and len(records) and "width" in (head.dtype.names or ()):
        w, h = int(head.width[0]), int(head.height[0])
        if np.all(head.width == w) and np.all(head.height == h) and data.shape[1] == w * h:
            return data.reshape(len(records), h, w)
    n = math.isqrt(data.shape[1]) if data.ndim == 2 else 0
    if name.startswith(("dm/", "sim/dm")) and n > 0 and n * n == data.shape[1]:
        return data.reshape(len(records), n, n)
    return data


def to_fits(records, path: str, recording=None, overwrite: bool = False) -> None:
    """Writes the topic ``records`` (a :class:`efc.TopicRecords`) to the FITS
    file ``path`` (see the module doc); ``recording`` (the
    :class:`efc.Recording` it came from) adds ``INSTANCE`` and ``DATE-OBS``.
    Raises ImportError without astropy, ValueError when the payloads' lengths
    differ (``TopicRecords.stack``)."""
    fits = _astropy()
    image = _image(records)
    primary = fits.PrimaryHDU(image if image.size else None)
    h = primary.header
    h["TOPIC"] = (records.name, "efc bus topic")
    h["TYPENAME"] = (records.info.type_name, "message type")
    h["NRECORDS"] = (len(records), "records (the first axis of the data)")
    unit = {"camera/frame": "adu"}.get(records.name)
    if unit is None and records.name.startswith(("dm/", "sim/dm")):
        unit = "m"
    if unit is not None:
        h["BUNIT"] = (unit, "payload unit")
    if recording is not None:
        h["INSTANCE"] = (recording.instance, "efc instance recorded")
        start = datetime.datetime.fromtimestamp(
            recording.start_unix_ns / 1e9, tz=datetime.timezone.utc
        )
        h["DATE-OBS"] = (start.strftime("%Y-%m-%dT%H:%M:%S.%f")[:-3], "the recording's start (UTC)")
    hdus = [primary]
    head = records.header
    if head.dtype.names:
        cols = {n: np.asarray(head[n]) for n in head.dtype.names}
        cols["REC_SEQ"] = records.seq.astype(np.int64)
        cols["T_S"] = records.t_s
        table = np.zeros(len(records), dtype=[(n, c.dtype, c.shape[1:]) for n, c in cols.items()])
        for n, c in cols.items():
            table[n] = c
        t = fits.BinTableHDU(table, name="HEADERS")
        for k, n in enumerate(cols, start=1):
            if n == "T_S":
                t.header[f"TUNIT{k}"] = "s"
        hdus.append(t)
    fits.HDUList(hdus).writeto(path, overwrite=overwrite, checksum=True)

