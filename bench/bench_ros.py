"""Benchmark: plant + estimator live over DDS at 500 Hz (issue 6).

Runs the bringup (``python -m flexobs_bringup.demo``: both nodes as processes + the
monitor) for ``--duration`` seconds (default 60) and reports the samples dropped between plant
and estimator, the end-to-end latency (measurement stamp -> /flexobs/state published, from
EstimatorStatus.latency_ms) median/p99, the estimator's step time, the rates, the RMS errors
against truth, and the CPU of each node (process group, from /proc, % of one core) with the
machine's load average before and after (the 2 cores are shared: read the numbers with it).
Usage: python bench/bench_ros.py [--duration S] [--payload-factor F]
Writes bench/results/ros.json.
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--payload-factor", type=float, default=1.0)
    ap.add_argument("--out", type=Path, default=Path(__file__).with_name("results") / "ros.json")
    a = ap.parse_args()
    load0 = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "flexobs_bringup.demo", "--json", "--duration", str(a.duration),
               "--payload-factor", str(a.payload_factor), "--domain-id", str(201 + os.getpid() % 30),
               "--log-dir", tmp]
        t0 = time.time()
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=a.duration + 600)
        wall = time.time() - t0
    load1 = os.getloadavg()
    if not r.stdout.strip():
        sys.exit(f"bringup failed (exit {r.returncode}):\n{r.stderr}")
    res = json.loads(r.stdout)
    plant_topics = ["/flexobs/joint_angles", "/flexobs/curvatures", "/flexobs/measured_torques"]
    out = {
        "duration_s": res["duration_s"],
        "rate_hz": 500.0,
        "samples_published": res["samples_published"],
        "samples_estimated": res["samples_estimated"],
        "dropped": res["dropped"],
        "dropped_percent": 100.0 * res["dropped"] / max(res["samples_published"], 1),
        "latency_ms": res["latency_ms"],
        "receive_latency_ms": res.get("receive_latency_ms"),
        "estimator_step_ms": res.get("step_ms"),
        "plant_rate_hz_min": min(res["rates_hz"].get(t, 0.0) for t in plant_topics),
        "rates_hz": res["rates_hz"],
        "cpu_percent_of_one_core": res.get("cpu_percent", {}),
        "rms_error": res["rms_error"],
        "converged": res["converged"],
        "errors": res["errors"],
        "bringup_exit_code": r.returncode,
        "bringup_wall_s": wall,
        "loadavg_before": load0,
        "loadavg_after": load1,
        "nproc": os.cpu_count(),
        "targets": {"dropped": 0, "latency_ms_median": 1.0, "latency_ms_p99": 2.0},
    }
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(out, indent=2) + "\n")
    lat = out["latency_ms"]
    print(f"{out['duration_s']:.1f} s at 500 Hz: published {out['samples_published']}, estimated "
          f"{out['samples_estimated']}, dropped {out['dropped']} ({out['dropped_percent']:.2f} %)")
    print(f"latency stamp->state published: median {lat['median']:.3f} ms, p99 {lat['p99']:.3f} ms "
          f"(targets 1 / 2 ms); plant rate >= {out['plant_rate_hz_min']:.1f} Hz")
    print("CPU [% of a core]: " + ", ".join(f"{k} {v:.0f}" for k, v in out["cpu_percent_of_one_core"].items()))
    print(f"load average before {load0[0]:.2f}, after {load1[0]:.2f} ({out['nproc']} cores); wrote {a.out}")


if __name__ == "__main__":
    main()
