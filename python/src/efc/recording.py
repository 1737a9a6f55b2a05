"""Reading efc bus recordings (``.efcrec``) into numpy.

The format is ``efc_bus::recording``'s (its module documentation is the
reference): a file header (magic ``EFCREC01``, format version 1, the bus
schema version, the start time [ns since the Unix epoch], the instance and
the topic table), with a CRC-32 over it, then records, each with its topic
id, a per-topic sequence number, its receive time [ns after the start], the
user header and payload bytes, and a CRC-32. This reader makes the same
checks as the Rust one, in the same order, and its errors carry the same
byte offsets (the start of the bad record; for the file header, the field).
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass
from typing import Dict, List, Optional

import numpy as np

from .schema import Schema, default_schema

MAGIC = b"EFCREC01"
RECORD_MAGIC = 0x5245_4345
FORMAT_VERSION = 1
MAX_RECORD_BYTES = 64 * 1024 * 1024
MAX_NAME_BYTES = 255
_PREFIX = struct.Struct("<IHHQQII")  # magic, topic, flags, seq, t_ns, header_len, payload_len


class RecordingError(ValueError):
    """A recording that cannot be read past byte ``offset``; ``records``
    (on the exception) is how many good records came before."""

    def __init__(self, message: str, offset: int):
        super().__init__(message)
        self.offset = offset
        self.records = 0


@dataclass(frozen=True)
class TopicInfo:
    """One entry of a recording's topic table (sizes in bytes)."""

    id: int
    name: str
    type_name: str
    header_size: int
    element_size: int


class TopicRecords:
    """Every record of one topic, in file order.

    * ``seq``: the writer's per-topic record numbers (u64; a gap means a
      record was not written);
    * ``t_ns``: receive times [ns after the recording's start] (u64);
      ``t_s`` the same in seconds;
    * ``offset``: byte offset of each record in the file;
    * ``header``: the user headers (or fixed messages) as a numpy record
      array with the schema's field names (``header.frame_seq``), or raw
      bytes (``V<size>``) for a type this package's schema does not know;
    * ``payload``: one numpy array per record (``f64`` DM heights [m],
      ``f32`` frame pixels [ADU], ...), views into the file's bytes; empty
      arrays for fixed messages. :meth:`stack` gives them as one 2-D array.
    """

    def __init__(self, info: TopicInfo, header_dtype: np.dtype, element_dtype: Optional[np.dtype]):
        self.info = info
        self.name = info.name
        self.header_dtype = header_dtype
        self.element_dtype = element_dtype
        self.seq = np.zeros(0, dtype=np.uint64)
        self.t_ns = np.zeros(0, dtype=np.uint64)
        self.offset = np.zeros(0, dtype=np.uint64)
        self.header = np.zeros(0, dtype=header_dtype).view(np.recarray)
        self.payload: List[np.ndarray] = []

    def __len__(self) -> int:
        return len(self.seq)

    @property
    def t_s(self) -> np.ndarray:
        """Receive times [s after the recording's start]."""
        return self.t_ns.astype(np.float64) * 1e-9

    def stack(self) -> np.ndarray:
        """The payloads as one array (records × elements); ``ValueError``
        when their lengths differ."""
        lengths = {len(p) for p in self.payload}
        if len(lengths) > 1:
            raise ValueError(f"{self.name}: payload lengths differ ({sorted(lengths)[:5]}...)")
        if not self.payload:
            return np.zeros((0, 0), dtype=self.element_dtype or np.uint8)
        return np.stack(self.payload)

    def __repr__(self) -> str:
        return f"<TopicRecords {self.name}: {len(self)} records of {self.info.type_name}>"


class Recording:
    """A whole recording: ``schema_version``, ``start_unix_ns``, ``instance``,
    the topic table ``table`` (every :class:`TopicInfo`), ``topics`` (name →
    :class:`TopicRecords`, every topic of the table, recorded or not),
    ``order`` (topic name of every record in file order) and ``error`` (the
    :class:`RecordingError` that ended a non-strict read early, or None)."""

    def __init__(self, path: str, schema_version: int, start_unix_ns: int, instance: str, table: List[TopicInfo]):
        self.path = path
        self.schema_version = schema_version
        self.start_unix_ns = start_unix_ns
        self.instance = instance
        self.table = table
        self.topics: Dict[str, TopicRecords] = {}
        self.order: List[str] = []
        self.error: Optional[RecordingError] = None

    def __getitem__(self, topic: str) -> TopicRecords:
        return self.topics[topic]

    def __repr__(self) -> str:
        n = sum(len(t) for t in self.topics.values())
        return f"<Recording {self.path}: instance {self.instance}, {n} records, {len(self.topics)} topics>"


def _dtypes(info: TopicInfo, schema: Schema):
    """The header and element dtypes of a recorded topic: the schema's when
    its type name and sizes agree, raw bytes otherwise."""
    spec = schema.topics.get(info.name)
    if spec is not None and spec.header.name == info.type_name and spec.header.size == info.header_size:
        elem = spec.element_dtype
        if (elem is None and info.element_size == 0) or (elem is not None and elem.itemsize == info.element_size):
            return spec.header.dtype, elem
    elem = None if info.element_size == 0 else np.dtype(f"V{info.element_size}")
    return np.dtype(f"V{info.header_size}"), elem


def _header(b: bytes):
    """Parses and checks the file header; returns the fields and the offset
    of the first record."""
    pos = 0
    crc_end = None

    def take(n: int, what: str, unit: Optional[int] = None) -> bytes:
        nonlocal pos
        at = pos
        if pos + n > len(b):
            raise RecordingError(f"recording truncated at byte {at if unit is None else unit} while reading {what}", at if unit is None else unit)
        pos += n
        return b[at:pos]

    def name(len_what: str, what: str):
        len_at = pos
        (n,) = struct.unpack("<H", take(2, len_what))
        if n > MAX_NAME_BYTES:
            raise RecordingError(
                f"invalid recording header at byte {len_at}: {what} is {n} bytes long, at most {MAX_NAME_BYTES} allowed",
                len_at,
            )
        at = pos
        return at, take(n, what, at), what

    magic = take(8, "file magic")
    if magic != MAGIC:
        raise RecordingError("bad magic at byte 0: not a recording or not at a record boundary", 0)
    (version,) = struct.unpack("<I", take(4, "format version"))
    if version != FORMAT_VERSION:
        raise RecordingError(
            f"unsupported recording format version {version} at byte 8 (supported: {FORMAT_VERSION})", 8
        )
    (schema_version,) = struct.unpack("<I", take(4, "schema version"))
    (start_unix_ns,) = struct.unpack("<Q", take(8, "start time"))
    instance = name("instance name length", "instance name")
    (count,) = struct.unpack("<H", take(2, "topic count"))
    raw = []
    for _ in range(count):
        id_at = pos
        (tid,) = struct.unpack("<H", take(2, "topic id"))
        tname = name("topic name length", "topic name")
        ttype = name("topic type name length", "topic type name")
        hs_at = pos
        (hs,) = struct.unpack("<I", take(4, "topic header size"))
        es_at = pos
        (es,) = struct.unpack("<I", take(4, "topic element size"))
        raw.append((id_at, tid, tname, ttype, hs_at, hs, es_at, es))
    crc_end = pos
    (crc,) = struct.unpack("<I", take(4, "header checksum"))
    if zlib.crc32(b[:crc_end]) != crc:
        raise RecordingError("recording file header checksum mismatch (header starting at byte 0)", 0)

    def text(n):
        at, raw_bytes, what = n
        try:
            return raw_bytes.decode("utf-8")
        except UnicodeDecodeError as e:
            off = at + e.start
            raise RecordingError(f"invalid recording header at byte {off}: {what} is not valid UTF-8", off) from None

    inst = text(instance)
    table: List[TopicInfo] = []
    for id_at, tid, tname, ttype, hs_at, hs, es_at, es in raw:
        if any(t.id == tid for t in table):
            raise RecordingError(f"invalid recording header at byte {id_at}: duplicate topic id {tid}", id_at)
        n, ty = text(tname), text(ttype)
        for at, v, what in ((hs_at, hs, "header size"), (es_at, es, "element size")):
            if v > MAX_RECORD_BYTES:
                raise RecordingError(
                    f"invalid recording header at byte {at}: topic {tid} (`{n}`) {what} {v} exceeds "
                    f"the maximum of {MAX_RECORD_BYTES} bytes",
                    at,
                )
        table.append(TopicInfo(tid, n, ty, hs, es))
    return schema_version, start_unix_ns, inst, table, pos


def _size_problem(info: TopicInfo, hl: int, pl: int) -> Optional[str]:
    """Why a record's lengths do not fit its topic (as the Rust reader says), or None."""
    if hl > MAX_RECORD_BYTES:
        return f"user header of {hl} bytes exceeds the maximum of {MAX_RECORD_BYTES} bytes"
    if pl > MAX_RECORD_BYTES:
        return f"payload of {pl} bytes exceeds the maximum of {MAX_RECORD_BYTES} bytes"
    if hl != info.header_size:
        return f"user header is {hl} bytes, topic `{info.name}` declares {info.header_size}"
    if info.element_size == 0:
        if pl != 0:
            return f"payload is {pl} bytes, but topic `{info.name}` has no slice (element_size 0)"
    elif pl % info.element_size != 0:
        return (
            f"payload of {pl} bytes is not a multiple of the element size {info.element_size} "
            f"of topic `{info.name}`"
        )
    return None


def read_recording(path: str, strict: bool = True, schema: Optional[Schema] = None) -> Recording:
    """Reads the recording at ``path``; every record's CRC is checked.

    A corrupt or truncated file raises :class:`RecordingError` naming the
    byte offset of the bad record (``strict``), or, with ``strict=False``,
    returns every good record before it with the error in
    :attr:`Recording.error`. Headers are decoded with ``schema`` (default:
    the package's).
    """
    schema = schema or default_schema()
    with open(path, "rb") as f:
        b = f.read()
    schema_version, start_unix_ns, instance, table, pos = _header(b)
    rec = Recording(str(path), schema_version, start_unix_ns, instance, table)
    by_id = {t.id: t for t in table}
    cols: Dict[int, list] = {t.id: [] for t in table}  # (seq, t_ns, offset, header start, payload start, n)
    error: Optional[RecordingError] = None
    n_good = 0
    while pos < len(b):
        at = pos
        if len(b) - pos < 4:
            error = RecordingError(f"recording truncated at byte {at} while reading record magic", at)
            break
        if len(b) - pos < _PREFIX.size:
            if struct.unpack_from("<I", b, pos)[0] != RECORD_MAGIC:
                error = RecordingError(f"bad magic at byte {at}: not a recording or not at a record boundary", at)
            else:
                error = RecordingError(f"recording truncated at byte {at} while reading record header", at)
            break
        magic, tid, _flags, seq, t_ns, hl, pl = _PREFIX.unpack_from(b, pos)
        if magic != RECORD_MAGIC:
            error = RecordingError(f"bad magic at byte {at}: not a recording or not at a record boundary", at)
            break
        info = by_id.get(tid)
        if info is None:
            error = RecordingError(f"record at byte {at} names unknown topic {tid}", at)
            break
        problem = _size_problem(info, hl, pl)
        if problem is not None:
            error = RecordingError(f"record at byte {at} of topic {tid} has a bad size: {problem}", at)
            break
        body = pos + _PREFIX.size
        end = body + hl + pl
        if end > len(b):
            what = "record user header" if body + hl > len(b) else "record payload"
            error = RecordingError(f"recording truncated at byte {at} while reading {what}", at)
            break
        if end + 4 > len(b):
            error = RecordingError(f"recording truncated at byte {at} while reading record checksum", at)
            break
        (crc,) = struct.unpack_from("<I", b, end)
        if zlib.crc32(memoryview(b)[pos + 4 : end]) != crc:
            error = RecordingError(f"record checksum mismatch at byte {at} (topic {tid})", at)
            break
        cols[tid].append((seq, t_ns, at, body, body + hl, pl))
        rec.order.append(info.name)
        n_good += 1
        pos = end + 4
    if error is not None:
        error.records = n_good
        if strict:
            raise error
        rec.error = error
    for t in table:
        hdt, edt = _dtypes(t, schema)
        tr = TopicRecords(t, hdt, edt)
        rows = cols[t.id]
        tr.seq = np.array([r[0] for r in rows], dtype=np.uint64)
        tr.t_ns = np.array([r[1] for r in rows], dtype=np.uint64)
        tr.offset = np.array([r[2] for r in rows], dtype=np.uint64)
        hbytes = b"".join(b[r[3] : r[3] + t.header_size] for r in rows)
        tr.header = np.frombuffer(hbytes, dtype=hdt, count=len(rows)).copy().view(np.recarray) if rows else tr.header
        if edt is None:
            tr.payload = [np.zeros(0, dtype=np.uint8) for _ in rows]
        else:
            tr.payload = [np.frombuffer(b, dtype=edt, count=r[5] // edt.itemsize, offset=r[4]) for r in rows]
        rec.topics[t.name] = tr
    return rec
