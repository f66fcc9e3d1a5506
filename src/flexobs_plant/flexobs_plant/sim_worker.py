"""The plant's simulation process (no ROS): ``Plant.advance()`` + ``measure()`` in a loop.

The full-order truth takes most of a core at 500 Hz (20 Newmark steps of 0.1 ms per sample),
so the node runs it in a child process (spawned, not forked: the parent has DDS threads) and
keeps its own process for pacing and publishing, where the GIL never waits on the integrator.

Flow control.  ``input_mode="reference"``: the motion does not depend on anything outside, so
the worker may compute up to ``lead`` samples ahead of publication (a semaphore of credits,
one released per published sample): this absorbs the integrator's jitter without changing any
number.  ``"external"``: strictly causal, the worker advances sample k -> k+1 only when the
node sends the torque command latched at the publication of sample k.

Wire format: each sample is one float64 vector ``[t, angles, curvatures, torques, x, v, tip,
tip_elastic, tip_elastic_velocity]`` (sizes in the ``ready`` header).
"""
from __future__ import annotations

import os
import signal

import numpy as np

FIELDS = ("t", "angles", "curvatures", "torques", "x", "v", "tip", "tip_elastic",
          "tip_elastic_velocity")


def build_plant(cfg: dict):
    from flexobs_core.full_model import FullModel
    from flexobs_core.plant import Plant
    from flexobs_core.trajectory import ReferenceMotion
    truth = FullModel(cfg["mechanism"] or None, payload_factor=cfg["payload_factor"])
    nominal = FullModel(cfg["mechanism"] or None)
    ref = ReferenceMotion(nominal, radius=cfg["motion_radius"], duration=cfg["motion_duration"])
    return Plant(truth, ref, sample_dt=1.0 / cfg["publish_rate"], h=cfg["integration_step"],
                 noise=cfg["noise"], seed=cfg["seed"], adc_bits=cfg["adc_bits"],
                 adc_range=cfg["adc_range"], input_mode=cfg["input_mode"], end_mode=cfg["end_mode"])


def pack(s) -> bytes:
    return np.concatenate([[s.t], s.angles, s.curvatures, s.torques, s.x, s.v, s.tip, s.tip_elastic,
                           s.tip_elastic_velocity]).astype(float).tobytes()


def unpacker(sizes: dict):
    """A function bytes -> dict of the FIELDS (views into one array)."""
    bounds, i = [], 0
    for f in FIELDS:
        bounds.append((f, i, i + sizes[f]))
        i += sizes[f]

    def unpack(b: bytes) -> dict:
        a = np.frombuffer(b, dtype=float)
        return {f: (a[lo] if f == "t" else a[lo:hi]) for f, lo, hi in bounds}
    return unpack


def run(conn, credits, cfg: dict) -> None:
    """Entry point of the child process."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)   # the node handles Ctrl-C and stops us
    parent = os.getppid()
    try:
        plant = build_plant(cfg)
    except Exception as e:  # noqa: BLE001 - reported to the node, which exits with it
        conn.send(("error", f"{type(e).__name__}: {e}"))
        return
    s = plant.measure()
    sizes = {"t": 1, "angles": s.angles.size, "curvatures": s.curvatures.size,
             "torques": s.torques.size, "x": s.x.size, "v": s.v.size, "tip": 2, "tip_elastic": 2,
             "tip_elastic_velocity": 2}
    conn.send(("ready", sizes))
    external = cfg["input_mode"] == "external"
    try:
        conn.send_bytes(pack(s))
        while True:
            if external:
                cmd = conn.recv()
                if cmd is None:
                    return
                plant.command(cmd)
            else:
                while not credits.acquire(timeout=0.5):
                    if os.getppid() != parent:
                        return
            plant.advance()
            conn.send_bytes(pack(plant.measure()))
    except (EOFError, BrokenPipeError, ConnectionResetError, OSError):
        return   # the node went away
