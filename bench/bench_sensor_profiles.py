"""Benchmark of the plant under sensor profiles (issue #17): can the simulation keep real time?

For each shipped profile, the plant's simulation process loop (``ProfiledPlant.step``: the
Newmark steps of one input period, split at the off-grid instants, the dense output and the
sensor chains of every instant; as the plant node's worker runs it, true curvatures at the
strain instants only) over ``--seconds`` of run time after a warm-up, in wall time and in CPU
time of this thread (less sensitive to other jobs), as a fraction of real time (< 1: keeps up),
and the frames per second of run time (the node publishes one per instant of any stream).
The aligned profile is the plant before #17 (``Plant.measure`` + ``advance``).

Usage: ./flexobs exec -- python bench/bench_sensor_profiles.py [--seconds S] [--profiles a,b]
Writes bench/results/sensor_profiles.json.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=1.0, help="run time simulated per profile [s]")
    ap.add_argument("--profiles", default="aligned,drivers,jitter,dropouts,slow_strain")
    a = ap.parse_args()
    from flexobs_core.model.full_model import FullModel
    from flexobs_core.simulation.plant import Plant, ProfiledPlant
    from flexobs_core.simulation.trajectory import ReferenceMotion
    ref = ReferenceMotion(FullModel())
    out = {"machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
           "load_avg": os.getloadavg(), "seconds": a.seconds, "profiles": {}}
    for name in a.profiles.split(","):
        pp = ProfiledPlant(Plant(FullModel(), ref, seed=0), name, true_curvatures=False)
        for _ in range(25):            # warm-up: compilation, caches
            pp.step()
        n = int(round(a.seconds / pp.plant.sample_dt))
        frames = 0
        w0, c0 = time.perf_counter(), time.thread_time()
        for _ in range(n):
            frames += len(pp.step())
        wall, cpu = time.perf_counter() - w0, time.thread_time() - c0
        run = n * pp.plant.sample_dt
        r = {"wall_x_real_time": wall / run, "cpu_x_real_time": cpu / run, "frames_per_s": frames / run,
             "us_per_frame_cpu": 1e6 * cpu / max(frames, 1)}
        out["profiles"][name] = r
        print(f"{name:12s} wall {r['wall_x_real_time']:.2f} x real time, cpu {r['cpu_x_real_time']:.2f} x, "
              f"{r['frames_per_s']:.0f} frames/s, {r['us_per_frame_cpu']:.0f} us cpu/frame")
    res = Path(__file__).resolve().parent / "results"
    res.mkdir(exist_ok=True)
    (res / "sensor_profiles.json").write_text(json.dumps(out, indent=2))
    print(f"load average {out['load_avg'][0]:.1f} on {out['cpus']} cpus; wrote {res / 'sensor_profiles.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
