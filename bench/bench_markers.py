"""Benchmark: what the marker node costs (issue 18).

1. Per tick, in process: the marker node's build (sample bag states and truths -> MarkerArray:
   H(q, q*) p, shapes, the tip covariance, message refresh) and its publish (rclpy serialisation),
   median and p99 [ms] over the bag's 1501 samples; their sum x marker_rate is the node's Python
   CPU at that rate.
2. Live: ``./flexobs demo`` runs (bringup, ``--duration`` s each) alternately without and with
   ``--markers``, ``--runs`` of each: the marker node's CPU (process group, % of one core, as the
   demo reports every node's), the estimator's CPU and the latency stamp -> /flexobs/state
   (median, p99) with markers off vs on. The 2 cores are shared: the load average is recorded.
Usage: python bench/bench_markers.py [--duration 20] [--runs 2] [--skip-live]
Writes bench/results/markers.json.
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
BAG = ROOT / "bags" / "semicircle_3s"


def per_tick() -> dict:
    import rclpy
    from rclpy.parameter import Parameter
    from visualization_msgs.msg import MarkerArray

    from flexobs_estimator.bag_common import BagReader
    from flexobs_estimator.bag_types import decode_cdr
    from flexobs_estimator.marker_node import MarkerNode
    from flexobs_msgs.msg import FlexState

    def to_rclpy(m):
        o = FlexState()
        o.header.stamp.sec, o.header.stamp.nanosec = m.header.stamp.sec, m.header.stamp.nanosec
        o.p_names = list(m.p_names)
        o.p = [float(v) for v in m.p]
        o.covariance = [float(v) for v in m.covariance]
        return o

    msgs: dict = {}
    with BagReader(BAG) as r:
        for conn, _ts, raw in r.messages(["/flexobs/state", "/flexobs/truth"]):
            msgs.setdefault(conn.topic, []).append(to_rclpy(decode_cdr(raw, conn.msgtype)))
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=200 + os.getpid() % 30)
    node = MarkerNode(context=ctx, parameter_overrides=[Parameter("marker_rate", value=30.0)])
    build, pub = [], []
    n_markers = n_points = 0
    try:
        for s, t in zip(msgs["/flexobs/state"], msgs["/flexobs/truth"], strict=True):
            t0 = time.perf_counter()
            ms = node.build(s, t)
            t1 = time.perf_counter()
            node.pub.publish(MarkerArray(markers=ms))
            t2 = time.perf_counter()
            build.append(t1 - t0)
            pub.append(t2 - t1)
            n_markers, n_points = len(ms), sum(len(m.points) for m in ms)
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
    b, p = 1e3 * np.array(build[1:]), 1e3 * np.array(pub[1:])   # the first builds the Markers
    tot = b + p
    return {"ticks": len(tot), "markers_per_array": n_markers, "points_per_array": n_points,
            "build_ms": {"median": float(np.median(b)), "p99": float(np.percentile(b, 99))},
            "publish_ms": {"median": float(np.median(p)), "p99": float(np.percentile(p, 99))},
            "python_cpu_percent_at_30hz": float(np.median(tot) * 30 / 10)}


def demo(markers: bool, duration: float) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "flexobs_bringup.demo", "--json", "--duration", str(duration),
               "--domain-id", str(201 + os.getpid() % 30), "--log-dir", tmp]
        if markers:
            cmd.append("--markers")
        load0 = os.getloadavg()[0]
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=duration + 600)
        if not r.stdout.strip():
            sys.exit(f"bringup failed (exit {r.returncode}):\n{r.stderr[-3000:]}")
        res = json.loads(r.stdout)
        n_pub = None
        if markers:
            log = Path(tmp) / "markers.log"
            text = log.read_text() if log.exists() else ""
            for line in text.splitlines():
                if "published" in line and "marker arrays" in line:
                    n_pub = int(line.split("published")[1].split()[0])
    return {"markers": markers, "latency_ms": res["latency_ms"], "cpu_percent": res.get("cpu_percent", {}),
            "samples_estimated": res["samples_estimated"], "dropped": res["dropped"],
            "errors": res["errors"], "exit_code": r.returncode, "marker_arrays_published": n_pub,
            "loadavg_1min_before": load0, "loadavg_1min_after": os.getloadavg()[0]}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--runs", type=int, default=2)
    ap.add_argument("--skip-live", action="store_true")
    ap.add_argument("--out", type=Path, default=Path(__file__).with_name("results") / "markers.json")
    a = ap.parse_args()
    out = {"per_tick": per_tick()}
    print(json.dumps(out["per_tick"], indent=2), flush=True)
    if not a.skip_live:
        runs = []
        for k in range(a.runs):
            for on in (False, True):
                runs.append(demo(on, a.duration))
                rr = runs[-1]
                print(f"run {k} markers {'on ' if on else 'off'}: latency p99 {rr['latency_ms']['p99']:.2f} ms, "
                      f"median {rr['latency_ms']['median']:.2f} ms, cpu {rr['cpu_percent']}, "
                      f"load {rr['loadavg_1min_before']:.1f}", flush=True)
        out["live"] = {"duration_s": a.duration, "runs": runs}
        for on in (False, True):
            sel = [r for r in runs if r["markers"] == on]
            out["live"]["markers_on" if on else "markers_off"] = {
                "latency_p99_ms": [r["latency_ms"]["p99"] for r in sel],
                "latency_median_ms": [r["latency_ms"]["median"] for r in sel],
                "estimator_cpu_percent": [r["cpu_percent"].get("estimator") for r in sel],
                "marker_cpu_percent": [r["cpu_percent"].get("markers") for r in sel] if on else None}
    out["nproc"] = os.cpu_count()
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
