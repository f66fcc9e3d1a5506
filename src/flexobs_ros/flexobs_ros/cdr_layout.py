"""Fixed-shape CDR message templates, the numbers patched per sample (shared by the nodes).

A node whose per-sample messages have a fixed shape (names, frame ids, array sizes) writes
them straight as CDR bytes and publishes those (rclpy ``Publisher.publish(bytes)``: no
message objects, no rmw serialisation): the bytes are laid out once as a template
(:class:`Layout` -> :class:`Template`) and only the stamp and the numbers are patched per
sample, through a float64 view of the buffer (numpy) and ``struct.pack_into``.  Users:
flexobs_estimator.cdr_out (the estimator's outputs), flexobs_plant.cdr_plant (the plant's).

Plain little-endian CDR as rosbags' typestore writes it (``serialize_cdr``): a 4-byte
encapsulation header ``00 01 00 00``, then the fields, each primitive aligned to its size
relative to the end of that header (so every float64 sits at an offset = 4 mod 8 of the
buffer), strings as uint32 length (with the NUL) + bytes + NUL, sequences as uint32 count
+ elements (the alignment of the first element only when there is one), padding bytes 0,
nothing after the last field.  Values are copied bit for bit (NaN payloads and signs, -0.0).
"""
from __future__ import annotations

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
