"""Fixed-shape CDR message templates, the numbers patched per sample (shared by the nodes).

A node whose per-sample messages have a fixed shape (names, frame ids, array sizes) writes
them straight as CDR bytes and publishes those (rclpy ``Publisher.publish(bytes)``: no
message objects, no rmw serialisation): the bytes are laid out once as a template
(:class:`Layout` -> :class:`Template`) and only the stamp and the numbers are patched per
sample, through a float64 view of the buffer (numpy) and ``struct.pack_into``.  Users:
flexobs_estimator.cdr_out (the estimator's outputs), flexobs_plant.cdr_plant (the plant's).

The layout of a message is derived from its definition (:func:`build`: the field names and
types in order, from rosidl's generated class, ``get_fields_and_field_types()``): a user names
the values of the fields it sets and gets back where the numbers go, so no field order is
spelled twice.

Plain little-endian CDR as rosbags' typestore writes it (``serialize_cdr``): a 4-byte
encapsulation header ``00 01 00 00``, then the fields, each primitive aligned to its size
relative to the end of that header (so every float64 sits at an offset = 4 mod 8 of the
buffer), strings as uint32 length (with the NUL) + bytes + NUL, sequences as uint32 count
+ elements (the alignment of the first element only when there is one), padding bytes 0,
nothing after the last field.  Values are copied bit for bit (NaN payloads and signs, -0.0).
"""
from __future__ import annotations

import importlib
import re
import struct

import numpy as np

#: builtin_interfaces/Time (int32 sec, uint32 nanosec), at :meth:`Layout.header`'s offset
STAMP = struct.Struct("<iI")


def split_stamp(stamp_ns: int) -> tuple[int, int]:
    """(sec, nanosec) of a stamp in ns, as builtin_interfaces/Time (nanosec in [0, 1e9))."""
    return divmod(int(stamp_ns), 1_000_000_000)


class Layout:
    """Builder of one fixed-shape CDR message: constant fields are written as they are,
    the variable ones as zeros whose place is returned (byte offset, or float64 index into
    :attr:`Template.f`)."""

    def __init__(self):
        self.buf = bytearray(b"\x00\x01\x00\x00")

    def _align(self, size: int) -> None:
        self.buf += bytes(-(len(self.buf) - 4) % size)

    def _put(self, fmt: str, value) -> int:
        s = struct.Struct(fmt)
        self._align(s.size)
        off = len(self.buf)
        self.buf += s.pack(value)
        return off

    def uint32(self, value: int = 0) -> int:
        return self._put("<I", value)

    def header(self, frame_id: str) -> int:
        """std_msgs/Header; returns the byte offset of the stamp (int32 sec, uint32 nanosec)."""
        off = self._put("<i", 0)
        self._put("<I", 0)
        self.string(frame_id)
        return off

    def string(self, text: str) -> None:
        data = text.encode("utf-8") + b"\0"
        self._put("<I", len(data))
        self.buf += data

    def strings(self, items) -> None:
        self._put("<I", len(items))
        for s in items:
            self.string(s)

    def float64s(self, n: int, sequence: bool = True) -> slice:
        """float64[] (sequence) or float64[n] (fixed array): its slice of the float64 view."""
        if sequence:
            self._put("<I", n)
        if n:
            self._align(8)
        i = (len(self.buf) - 4) // 8
        self.buf += bytes(8 * n)
        return slice(i, i + n)

    def here(self, size: int) -> int:
        """Aligned offset of the next field of ``size`` bytes (written by the caller's pack)."""
        self._align(size)
        return len(self.buf)


class Template:
    """A finished layout: the buffer, a float64 view of it (index i = bytes 4 + 8 i)."""

    def __init__(self, layout: Layout, key):
        self.key = key
        self.buf = buf = layout.buf   # a view is exported below: the buffer cannot grow now
        n = (len(buf) - 4) // 8
        self.f = np.frombuffer(memoryview(buf)[4:4 + 8 * n], dtype="<f8")


class TemplateEncoder:
    """Base of a node's per-sample encoders: one template per message kind, rebuilt only when
    the message's shape key changes, and the stamp patched in at the end."""

    def __init__(self):
        self._t: dict[str, Template] = {}

    def _get(self, kind: str, key, build) -> Template:
        t = self._t.get(kind)
        if t is None or t.key != key:
            t = self._t[kind] = build(key)
        return t

    @staticmethod
    def _finish(t: Template, stamp_ns: int) -> bytes:
        """The template's bytes with the header stamp ``stamp_ns`` [ns]."""
        STAMP.pack_into(t.buf, 4, *split_stamp(stamp_ns))
        return bytes(t.buf)


# ---------------------------------------------------------------- layouts from the definitions
#: rosidl's primitive type names -> struct format
_PRIM = {"boolean": "?", "octet": "B", "char": "B", "byte": "B", "uint8": "B", "int8": "b",
         "int16": "h", "uint16": "H", "int32": "i", "uint32": "I", "int64": "q", "uint64": "Q",
         "float": "f", "double": "d"}
_SEQ = re.compile(r"^sequence<([^,>]+)(?:, *\d+)?>$")
_ARR = re.compile(r"^(.+)\[(\d+)\]$")


def _msg_class(typ: str):
    """'std_msgs/Header' -> std_msgs.msg.Header."""
    pkg, name = typ.split("/")[0], typ.split("/")[-1]
    return getattr(importlib.import_module(f"{pkg}.msg"), name)


def fields(msg_class) -> dict[str, str]:
    """The message's fields in definition order, {name: rosidl type} (e.g. 'sequence<double>',
    'double[36]', 'string', 'std_msgs/Header')."""
    return dict(msg_class.get_fields_and_field_types())


def build(msg_class, values: dict, key=None) -> Template:
    """The template of one ``msg_class`` message, every field in the order of its definition.

    ``values`` by field name, nested fields by dotted path (``"pose.covariance"``); a field not
    named is its default (0, "", empty sequence):

    - a std_msgs/Header: its ``frame_id`` (the stamp is patched per sample, at byte 4);
    - ``string``: the text; ``sequence<string>``: the texts;
    - ``sequence<double>``: the element count n, ``double[N]``: anything (N from the type):
      their place is ``t.slices[name]``, a slice of the float64 view :attr:`Template.f`;
    - other primitives (and sequences of them): the value(s), written as they are.

    ``t.offsets[name]``: the byte offset of every field (aligned to its first primitive), for
    a caller that packs several scalars at once with its own ``struct``."""
    lay = Layout()
    slices: dict[str, slice] = {}
    offsets: dict[str, int] = {}
    _write(lay, msg_class, values, "", slices, offsets)
    t = Template(lay, key)
    t.slices, t.offsets = slices, offsets
    return t


def _first_size(typ: str) -> int:
    """Alignment of a field: that of its first primitive (4 for strings and sequence counts)."""
    m = _ARR.match(typ)
    if m:
        return _first_size(m.group(1))
    if typ in _PRIM:
        return struct.calcsize(_PRIM[typ])
    if typ.startswith(("string", "sequence<")):
        return 4
    return _first_size(next(iter(fields(_msg_class(typ)).values())))


def _write(lay: Layout, cls, values: dict, prefix: str, slices: dict, offsets: dict) -> None:
    for name, typ in fields(cls).items():
        path = prefix + name
        v = values.get(path)
        offsets[path] = lay.here(_first_size(typ))
        seq, arr = _SEQ.match(typ), _ARR.match(typ)
        if typ == "std_msgs/Header":
            lay.header("" if v is None else v)
        elif typ.startswith("string"):
            lay.string("" if v is None else v)
        elif typ in _PRIM:
            lay._put("<" + _PRIM[typ], 0 if v is None else v)
        elif seq and seq.group(1) == "double":
            slices[path] = lay.float64s(int(v or 0))
        elif arr and arr.group(1) == "double":
            slices[path] = lay.float64s(int(arr.group(2)), sequence=False)
        elif seq and seq.group(1).startswith("string"):
            lay.strings(list(v or ()))
        elif seq and seq.group(1) in _PRIM:
            items = list(v or ())
            lay.uint32(len(items))
            for x in items:
                lay._put("<" + _PRIM[seq.group(1)], x)
        elif seq or arr:
            if seq and not v:
                lay.uint32(0)          # an empty sequence of messages
                continue
            raise ValueError(f"{path}: {typ} is not supported by cdr_layout.build")
        else:
            _write(lay, _msg_class(typ), values, path + ".", slices, offsets)
