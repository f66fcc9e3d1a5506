"""Re-estimate a bag offline: the estimator core run directly on the bag's measurements.

No DDS, no clock: the bag's three measurement topics are read in log-time order, each message
is decoded by rclpy (rosbags' CDR is what rclpy reads) and turned into an EstimatorCore part
by the *live node's own* conversion code, and every output of the core is turned into the live
node's output messages by the node's code too, then written (canonical CDR) into a new bag.
The same samples therefore give the same estimates as the live node; the only fields that
differ are wall-clock ones (EstimatorStatus.step_time_ms and latency_ms), which are written as
0 offline so that re-estimation is deterministic (byte-identical output for the same input).

Each output is logged at the log time of the input message that completed its sample (the
moment the live node could have produced it), so the output bag lines up with the input.
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

from .bag_codec import load_codec
from .bag_common import AtomicBag, BagError, BagReader, qos_from_rclpy, rclpy_class, serialize_rclpy


def load_params(path: str | None) -> dict:
    """Estimator parameters from YAML: a flat mapping, or a ROS 2 params file
    ``{<node or /**>: {ros__parameters: {...}}}`` (the first node entry is used)."""
    if not path:
        return {}
    import yaml

    p = Path(path)
    if not p.is_file():
        raise BagError(f"no parameter file {p}")
    try:
        data = yaml.safe_load(p.read_text()) or {}
    except yaml.YAMLError as exc:
        raise BagError(f"parameter file {p} is not valid YAML: {' '.join(str(exc).split())}") from None
    if not isinstance(data, dict):
        raise BagError(f"parameter file {p} must hold a mapping")
    for value in data.values():
        if isinstance(value, dict) and "ros__parameters" in value:
            data = value["ros__parameters"] or {}
            break
    if not isinstance(data, dict):
        raise BagError(f"parameter file {p}: ros__parameters must be a mapping")
    return data


def reestimate(bag: str | Path, out: str | Path, params: dict | None = None,
               storage: str = "mcap") -> dict:
    """Run the estimator over ``bag``'s measurements, write its outputs to ``out``."""
    import rclpy.serialization as rser

    codec = load_codec()
    t_wall = time.perf_counter()
    with BagReader(bag) as reader:
        reader.require(codec.INPUT_TOPICS)
        decoders = {}
        for topic, (_kind, typename) in codec.INPUT_TOPICS.items():
            have = reader.topics[topic].msgtype
            if have != typename:
                raise BagError(f"bag {bag}: {topic} has type {have}, expected {typename}")
            decoders[topic] = rclpy_class(typename, topic)
        try:
            core = codec.make_core(params or {})
        except ValueError as exc:
            raise BagError(f"estimator parameters: {' '.join(str(exc).split())}") from None
        writer = AtomicBag(out, storage)
        try:
            for topic, (typename, qos) in codec.OUTPUT_TOPICS.items():
                writer.add_topic(topic, typename, [qos_from_rclpy(qos)])
            state = codec.new_state(core)
            n_in = 0
            n_out = dict.fromkeys(codec.OUTPUT_TOPICS, 0)
            t_first = t_last = None
            for conn, ts, raw in reader.messages(codec.INPUT_TOPICS):
                n_in += 1
                t_first = ts if t_first is None else t_first
                t_last = ts
                msg = rser.deserialize_message(bytes(raw), decoders[conn.topic])
                kind, stamp_ns, names, values = codec.to_part(conn.topic, msg)
                for output in core.add(kind, stamp_ns, names, values):
                    for topic, omsg in codec.to_messages(output, core, state, offline=True):
                        writer.write(topic, ts, serialize_rclpy(omsg))
                        n_out[topic] += 1
            status = core.status()
            writer.set_custom_data("flexobs.reestimate", json.dumps(
                {"source": str(bag), "params": params or {}}, sort_keys=True, default=str))
            writer.close()
        except BaseException:
            writer.abort()
            raise
    wall = time.perf_counter() - t_wall
    span = (t_last - t_first) / 1e9 if t_first is not None else 0.0
    return {
        "input": str(bag), "output": str(out), "input_messages": n_in, "outputs": n_out,
        "samples_estimated": int(status.get("samples_estimated", 0)),
        "bag_span_s": span, "wall_s": wall,
        "speed_x_realtime": (span / wall) if wall > 0 and span > 0 else math.nan,
        "status": {k: v for k, v in status.items() if not k.startswith("step_ms")},
    }


def reestimate_cli(bag: str, out: str, params_file: str | None, storage: str,
                   as_json: bool) -> int:
    params = load_params(params_file)
    summary = reestimate(bag, out, params, storage)
    if as_json:
        print(json.dumps(summary, indent=2, sort_keys=True, default=_jsonable))
    print(f"flexobs reestimate: wrote {out}: {summary['samples_estimated']} estimates from "
          f"{summary['input_messages']} measurement messages in {summary['wall_s']:.2f} s "
          f"({summary['speed_x_realtime']:.1f}x real time)", file=sys.stderr)
    return 0


def _jsonable(v):
    try:
        import numpy as np

        if isinstance(v, np.generic):
            return v.item()
        if isinstance(v, np.ndarray):
            return v.tolist()
    except ImportError:  # pragma: no cover
        pass
    return str(v)
