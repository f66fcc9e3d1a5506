"""Reading the estimator's input messages straight from their CDR bytes.

The estimator takes its 1500 messages/s raw (``raw=True`` subscriptions) and reads the few
fields it needs here: an rclpy message object costs ~40 us more per message than this parser
(measured here: ~95 vs ~55 us per message through the pump).  Plain CDR as rmw_fastrtps
writes it: a 4-byte encapsulation header (byte 1: 1 = little endian), then the fields, each
aligned to its size relative to the end of that header.

- ``std_msgs/Header``: int32 sec, uint32 nanosec, string frame_id;
- ``sensor_msgs/JointState``: Header, string[] name, float64[] position, velocity, effort;
- ``flexobs_msgs/CurvatureArray``: Header, string[] names, float64[] curvature.

Anything that does not parse raises :class:`CdrError` (the node counts it and goes on).

Which messages this parser can read, and where a field's array is, comes from the message
definitions (:func:`stamped_arrays`, through ``flexobs_ros.cdr_layout.fields``): a definition
of another shape is refused when the parser is made, not misread at run time.
"""
from __future__ import annotations

import struct

import numpy as np

from flexobs_ros.cdr_layout import fields

_U32 = struct.Struct("<I")
_I32U32 = struct.Struct("<iI")


class CdrError(ValueError):
    pass


def stamped_arrays(msg_class, field: str) -> tuple[StampedArrays, int]:
    """The parser of ``msg_class`` and the index of its float64[] ``field`` among the arrays
    :meth:`StampedArrays.parse` returns, from the message's definition: it must be a
    std_msgs/Header, one string[] and then only float64[] fields (JointState:
    position/velocity/effort; CurvatureArray: curvature).  Raises ValueError otherwise."""
    defn = list(fields(msg_class).items())
    shape_ok = (len(defn) >= 3 and defn[0][1] == "std_msgs/Header" and defn[1][1] == "sequence<string>"
                and all(t == "sequence<double>" for _, t in defn[2:]))
    if not shape_ok:
        raise ValueError(f"{msg_class.__name__} is not Header, string[], float64[]...: {defn}")
    arrays = [n for n, _ in defn[2:]]
    if field not in arrays:
        raise ValueError(f"{msg_class.__name__} has no float64[] field {field!r} (it has {arrays})")
    return StampedArrays(len(arrays)), arrays.index(field)


class StampedArrays:
    """Parser of ``Header, string[], float64[] x n_arrays`` messages.

    A stream repeats one layout (frame id, names, array sizes): after a full parse, the
    layout is kept (its structure bytes: encapsulation, frame id + names, array counts, and
    the message length), and a message with the same structure bytes is read from the kept
    offsets (~1 us instead of ~4 us). Same checks, same results, either way."""

    def __init__(self, n_arrays: int):
        self.n_arrays = n_arrays
        self._names: list[str] = []
        self._layout = None   # (length, names end, names bytes, ((count offset, count bytes), ...), arrays spec)

    def parse(self, buf: bytes) -> tuple[int, list[str], list[np.ndarray]]:
        """(stamp in ns, names, the float64 arrays) of one message."""
        lay = self._layout
        if (lay is not None and len(buf) == lay[0] and buf[:2] == b"\x00\x01"
                and buf[12:lay[1]] == lay[2]
                and all(buf[o:o + 4] == c for o, c in lay[3])):
            sec, nsec = _I32U32.unpack_from(buf, 4)
            return (sec * 1_000_000_000 + nsec, self._names,
                    [np.frombuffer(buf, dtype="<f8", count=m, offset=o) if m else np.zeros(0)
                     for o, m in lay[4]])
        return self._parse_full(buf)

    def _parse_full(self, buf: bytes) -> tuple[int, list[str], list[np.ndarray]]:
        n = len(buf)
        if n < 16 or buf[0] != 0 or buf[1] != 1:
            raise CdrError("not a little-endian plain CDR message")
        sec, nsec = _I32U32.unpack_from(buf, 4)
        off = _skip_string(buf, 8)                     # body offsets; frame_id at 8
        off = _align4(off)
        if 4 + off + 4 > n:
            raise CdrError("truncated names")
        (count,) = _U32.unpack_from(buf, 4 + off)
        if count > n:
            raise CdrError("bad names count")
        start = off
        off += 4
        for _ in range(count):
            off = _skip_string(buf, _align4(off))
        names_end = 4 + off
        names = _decode_strings(buf, start, count)
        arrays, counts, spec = [], [], []
        for _ in range(self.n_arrays):
            off = _align4(off)
            if 4 + off + 4 > n:
                raise CdrError("truncated array")
            (m,) = _U32.unpack_from(buf, 4 + off)
            counts.append((4 + off, bytes(buf[4 + off:8 + off])))
            off += 4
            if m:
                off = (off + 7) & ~7
                end = off + 8 * m
                if 4 + end > n:
                    raise CdrError("truncated array")
                arrays.append(np.frombuffer(buf, dtype="<f8", count=m, offset=4 + off))
                off = end
            else:
                arrays.append(np.zeros(0))
            spec.append((4 + off - 8 * m, m))
        if names != self._names:
            self._names = names
        self._layout = (n, names_end, bytes(buf[12:names_end]), tuple(counts), tuple(spec))
        return sec * 1_000_000_000 + nsec, self._names, arrays


def _skip_string(buf: bytes, off: int) -> int:
    if 4 + off + 4 > len(buf):
        raise CdrError("truncated string")
    (ln,) = _U32.unpack_from(buf, 4 + off)
    end = off + 4 + ln
    if 4 + end > len(buf):
        raise CdrError("truncated string")
    return end


def _align4(off: int) -> int:
    return (off + 3) & ~3


def _decode_strings(buf: bytes, off: int, count: int) -> list[str]:
    out = []
    off += 4
    for _ in range(count):
        off = _align4(off)
        (ln,) = _U32.unpack_from(buf, 4 + off)
        out.append(bytes(buf[4 + off + 4:4 + off + 4 + ln]).rstrip(b"\0").decode("utf-8", "replace"))
        off += 4 + ln
    return out
