"""The efc bus schema as numpy dtypes and ctypes structures.

The layouts are not written here: they come from the JSON that
``efcctl bus schema --json`` prints (Rust's ``efc_bus::describe``: sizes,
alignments and field offsets from ``std::mem::offset_of!``). The package
ships that JSON for the default sizing as ``schema.json`` (a system test,
``tests/python_package.rs``, fails when it differs from what efcctl prints,
so a schema change cannot drift); :meth:`Schema.from_efcctl` reads it from
an efcctl instead, for a configuration's own sizing.

Every structure built here is checked against the JSON's size, alignment
and offsets, in ctypes and in numpy alike; a mismatch raises
:class:`SchemaError`.
"""

from __future__ import annotations

import ctypes
import json
import subprocess
from dataclasses import dataclass, field
from importlib import resources
from typing import Dict, List, Optional

import numpy as np

# Element types of the schema: numpy (little-endian) and ctypes.
_NUMPY = {"u8": "<u1", "u32": "<u4", "i32": "<i4", "u64": "<u8", "f32": "<f4", "f64": "<f8"}
_CTYPES = {
    "u8": ctypes.c_uint8,
    "u32": ctypes.c_uint32,
    "i32": ctypes.c_int32,
    "u64": ctypes.c_uint64,
    "f32": ctypes.c_float,
    "f64": ctypes.c_double,
}


class SchemaError(ValueError):
    """The schema JSON is not one this package can mirror exactly."""


@dataclass(frozen=True)
class Field:
    """One field of a message type: ``offset`` and ``size`` in bytes,
    ``type`` an element type (``u64``, ``f64``, ...), ``count`` elements."""

    name: str
    offset: int
    type: str
    count: int
    size: int


@dataclass
class MessageType:
    """A ``#[repr(C)]`` message type: its iceoryx2 type name, ``size`` and
    ``align`` [bytes], fields, and the numpy ``dtype`` and ctypes
    ``ctype`` (a ``Structure`` with iceoryx2's ``type_name()``) of it."""

    name: str
    size: int
    align: int
    fields: List[Field]
    dtype: np.dtype = field(repr=False)
    ctype: type = field(repr=False)

    @staticmethod
    def from_json(t: dict) -> "MessageType":
        """Builds and checks the dtype and ctypes structure of JSON type ``t``."""
        name = t["name"]
        fields = [Field(f["name"], f["offset"], f["type"], f["count"], f["size"]) for f in t["fields"]]
        for f in fields:
            if f.type not in _NUMPY:
                raise SchemaError(f"{name}.{f.name}: unknown element type {f.type!r}")
        dtype = np.dtype(
            {
                "names": [f.name for f in fields],
                "formats": [_NUMPY[f.type] if f.count == 1 else (_NUMPY[f.type], (f.count,)) for f in fields],
                "offsets": [f.offset for f in fields],
                "itemsize": t["size"],
            }
        )
        ctype_fields = [(f.name, _CTYPES[f.type] if f.count == 1 else _CTYPES[f.type] * f.count) for f in fields]
        ctype = type(
            name,
            (ctypes.Structure,),
            {
                "_fields_": ctype_fields,
                "type_name": staticmethod(lambda n=name: n),
                "__doc__": f"ctypes mirror of efc's {name} (from the schema JSON).",
            },
        )
        mt = MessageType(name, t["size"], t["align"], fields, dtype, ctype)
        mt._check()
        return mt

    def _check(self) -> None:
        if ctypes.sizeof(self.ctype) != self.size or ctypes.alignment(self.ctype) != self.align:
            raise SchemaError(
                f"{self.name}: ctypes gives {ctypes.sizeof(self.ctype)} bytes aligned to "
                f"{ctypes.alignment(self.ctype)}, the schema {self.size} aligned to {self.align}"
            )
        if self.dtype.itemsize != self.size:
            raise SchemaError(f"{self.name}: numpy itemsize {self.dtype.itemsize} != {self.size}")
        for f in self.fields:
            c = getattr(self.ctype, f.name)
            n_off = self.dtype.fields[f.name][1]
            if c.offset != f.offset or c.size != f.size or n_off != f.offset:
                raise SchemaError(
                    f"{self.name}.{f.name}: offset {f.offset} size {f.size} in the schema, "
                    f"ctypes {c.offset}/{c.size}, numpy {n_off}"
                )

    def decode(self, buf, offset: int = 0) -> np.record:
        """The message at ``offset`` of ``buf`` (bytes-like) as a record with
        attribute access (``h.frame_seq``); a copy."""
        a = np.frombuffer(buf, dtype=self.dtype, count=1, offset=offset).copy()
        return a.view(np.recarray)[0]


@dataclass
class TopicSpec:
    """One topic: its name, recording ``id``, ``kind`` (``"slice"``: a header
    plus ``[element]`` payload; ``"message"``: one struct), its header (or
    message) type, payload element type and dtype, the longest payload
    ``max_len`` [elements] for the sizing, and ``qos`` (publishers,
    subscribers, buffer, history)."""

    topic: str
    id: int
    kind: str
    header: MessageType
    element: Optional[str]
    max_len: int
    qos: Dict[str, int]

    @property
    def element_dtype(self) -> Optional[np.dtype]:
        """numpy dtype of a payload element (``None`` for a message)."""
        return None if self.element is None else np.dtype(_NUMPY[self.element])

    @property
    def element_ctype(self):
        """ctypes type of a payload element (``None`` for a message)."""
        return None if self.element is None else _CTYPES[self.element]


class Schema:
    """The whole schema: ``version``, ``attribute`` (the service attribute
    that must carry it), ``types`` by name, ``topics`` by topic name (in id
    order), ``constants`` and ``enums`` by name, ``sizing``, ``no_seq``."""

    def __init__(self, j: dict):
        self.json = j
        self.version: int = j["schema_version"]
        self.attribute: str = j["schema_attribute"]
        self.service_pattern: str = j["service_pattern"]
        self.no_seq: int = j["no_seq"]
        self.sizing: Dict[str, int] = dict(j["sizing"])
        self.types: Dict[str, MessageType] = {t["name"]: MessageType.from_json(t) for t in j["types"]}
        self.topics: Dict[str, TopicSpec] = {}
        for t in j["topics"]:
            if t["header"] not in self.types:
                raise SchemaError(f"topic {t['topic']}: type {t['header']} is not described")
            if t["element"] is not None and t["element"] not in _NUMPY:
                raise SchemaError(f"topic {t['topic']}: unknown element type {t['element']!r}")
            self.topics[t["topic"]] = TopicSpec(
                t["topic"], t["id"], t["kind"], self.types[t["header"]], t["element"], t["max_len"], dict(t["qos"])
            )
        self.by_id: Dict[int, TopicSpec] = {t.id: t for t in self.topics.values()}
        self.constants: Dict[str, int] = {c["name"]: c["value"] for c in j["constants"]}
        self.enums: Dict[str, Dict[str, int]] = {
            name: {v["name"]: v["value"] for v in values} for name, values in j["enums"]
        }

    @staticmethod
    def load(path: Optional[str] = None) -> "Schema":
        """The schema JSON at ``path``, or the one shipped with the package."""
        if path is None:
            text = resources.files("efc").joinpath("schema.json").read_text(encoding="utf-8")
        else:
            with open(path, encoding="utf-8") as f:
                text = f.read()
        return Schema(json.loads(text))

    @staticmethod
    def from_efcctl(efcctl: str = "efcctl", config: Optional[str] = None) -> "Schema":
        """The schema an efcctl prints (``efcctl bus schema --json``), with
        the sizing of ``config`` if given."""
        cmd = [efcctl, "bus"] + (["--config", config] if config else []) + ["schema", "--json"]
        out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
        return Schema(json.loads(out))

    def service_name(self, instance: str, topic: str) -> str:
        """The iceoryx2 service name of ``topic`` in ``instance``."""
        return self.service_pattern.replace("{instance}", instance).replace("{topic}", topic)

    def topic(self, name: str) -> TopicSpec:
        """The topic called ``name``; ``KeyError`` naming the known ones."""
        try:
            return self.topics[name]
        except KeyError:
            raise KeyError(f"unknown topic {name!r}; the topics are {', '.join(self.topics)}") from None


_DEFAULT: Optional[Schema] = None


def default_schema() -> Schema:
    """The schema shipped with the package (loaded once)."""
    global _DEFAULT
    if _DEFAULT is None:
        _DEFAULT = Schema.load()
    return _DEFAULT
