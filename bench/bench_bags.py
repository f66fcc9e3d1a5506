"""Benchmark of the bag tools (issue 7): re-estimation speed vs real time, recording CPU.

1. Re-estimation of the sample bag (bags/semicircle_3s; else --bag): wall time of the
   estimation loop against the bag's time span (targets >= 10x real time), split into the
   estimator core (EstimatorCore.add + predict_ahead) and everything else (bag reading, CDR
   parsing of the inputs, the node's output encoding, writing), in wall time and in CPU time
   of the loop's thread (less sensitive to other jobs on the machine); the estimator's
   construction is reported apart (it is paid once).
2. Recording at 500 Hz on all nine /flexobs topics (plant + estimator, tests/bag_publisher.py
   publishing them): CPU of the recorder process over the publishing window, in % of one
   core (target < 15 %), from /proc/<pid>/stat; also per thread, and with --reserialize.

Usage: ./flexobs exec -- python bench/bench_bags.py [--bag DIR] [--seconds S] [--skip-record]
Writes bench/results/bags.json.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "bags" / "semicircle_3s"
PUBLISHER = ROOT / "tests" / "bag_publisher.py"
CLK = os.sysconf("SC_CLK_TCK")


def bench_reestimate(bag: Path, repeats: int) -> dict:
    """``repeats`` plain runs give the speed (best and median: this VM's speed drifts by
    ~10-30 % between runs at the same load); as many runs with the estimator core's two entry
    points timed give the split (the timers cost ~2 us a sample). One warm-up run first."""
    from flexobs_core.estimation import estimator as estimation
    from flexobs_estimator.bag_reestimate import reestimate

    core_s = [0.0, 0.0]   # wall, CPU time of this thread
    originals = {name: getattr(estimation.EstimatorCore, name) for name in ("add", "predict_ahead")}

    def timed_version(orig):
        # the estimator's filter work: the update (add) and, with the node's predict_ahead,
        # the prediction it runs right after publishing (both are what the live node runs too)
        def timed(self, *a, **k):
            t, c = time.perf_counter(), time.thread_time()
            try:
                return orig(self, *a, **k)
            finally:
                core_s[0] += time.perf_counter() - t
                core_s[1] += time.thread_time() - c
        return timed

    runs, timed_runs = [], []
    try:
        with tempfile.TemporaryDirectory() as d:
            reestimate(bag, Path(d) / "warm-up")
            for i in range(2 * repeats):
                timing = i % 2 == 1
                for name, orig in originals.items():
                    setattr(estimation.EstimatorCore, name, timed_version(orig) if timing else orig)
                core_s[:] = [0.0, 0.0]
                load = os.getloadavg()[0]
                s = reestimate(bag, Path(d) / f"out{i}")
                run = {"loop_s": s["loop_s"], "setup_s": s["setup_s"],
                       "loop_cpu_s": s.get("loop_cpu_s", math.nan), "load_avg_1min": load,
                       "span_s": s["bag_span_s"], "samples": s["samples_estimated"],
                       "input_messages": s["input_messages"],
                       "output_messages": sum(s["outputs"].values())}
                if timing:
                    run.update(core_s=core_s[0], core_cpu_s=core_s[1])
                (timed_runs if timing else runs).append(run)
    finally:
        for name, orig in originals.items():
            setattr(estimation.EstimatorCore, name, orig)
    best = min(runs, key=lambda r: r["loop_s"])
    split = min(timed_runs, key=lambda r: r["loop_s"])
    n = best["samples"]
    speeds = [r["span_s"] / r["loop_s"] for r in runs]
    res = {
        "bag": str(bag), "bag_span_s": best["span_s"], "samples": n,
        "input_messages": best["input_messages"], "output_messages": best["output_messages"],
        "loop_s": best["loop_s"], "setup_s": best["setup_s"],
        "speed_x_realtime": max(speeds),
        "speed_x_realtime_median": float(statistics.median(speeds)),
        "speed_x_realtime_worst": min(speeds),
        "ms_per_sample": 1e3 * best["loop_s"] / n,
        "cpu_ms_per_sample": 1e3 * best["loop_cpu_s"] / n,
        # the split, from the best of the timed runs
        "core_ms_per_sample": 1e3 * split["core_s"] / n,
        "other_ms_per_sample": 1e3 * (split["loop_s"] - split["core_s"]) / n,
        "core_bound_speed_x_realtime": split["span_s"] / split["core_s"],
        # the same split in CPU time of the loop's thread: on this shared 2-core machine the
        # wall times above grow with the load of other jobs, the CPU times much less
        "core_cpu_ms_per_sample": 1e3 * split["core_cpu_s"] / n,
        "other_cpu_ms_per_sample": 1e3 * (split["loop_cpu_s"] - split["core_cpu_s"]) / n,
        "target_x_realtime": 10.0, "runs": runs, "timed_runs": timed_runs,
    }
    print(f"re-estimation of {bag.name}: {n} samples ({best['span_s']:.2f} s of bag) in "
          f"{best['loop_s']:.3f} s = {res['speed_x_realtime']:.2f}x real time (best of "
          f"{len(runs)}; median {res['speed_x_realtime_median']:.2f}x, worst "
          f"{res['speed_x_realtime_worst']:.2f}x; {res['ms_per_sample']:.3f} ms/sample; "
          f"estimator setup {best['setup_s']:.1f} s)")
    print(f"  split: core {res['core_ms_per_sample']:.3f} ms/sample, rest "
          f"{res['other_ms_per_sample']:.3f} ms/sample; CPU time: core "
          f"{res['core_cpu_ms_per_sample']:.3f}, rest {res['other_cpu_ms_per_sample']:.3f} "
          f"(load {best['load_avg_1min']:.2f})")
    print(f"  the core alone allows at most {res['core_bound_speed_x_realtime']:.1f}x real time")
    return res


def _cpu_ticks(pid: int) -> dict[str, int]:
    out = {}
    for t in Path(f"/proc/{pid}/task").iterdir():
        try:
            f = (t / "stat").read_text().rsplit(")", 1)[1].split()
            name = (t / "comm").read_text().strip()
        except OSError:
            continue
        key = name if not name.startswith("dds.shm") else "dds.shm"
        out[key] = out.get(key, 0) + int(f[11]) + int(f[12])
    return out


def bench_record(seconds: float, extra: list[str]) -> dict:
    domain = str(150 + os.getpid() % 50)
    env = dict(os.environ, ROS_DOMAIN_ID=domain, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    n = int(seconds * 500)
    d = Path(tempfile.mkdtemp())
    try:
        rec = subprocess.Popen([sys.executable, "-m", "flexobs_estimator.bagtools", "record",
                                "-o", str(d / "bag"), "--json", *extra], env=env,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        pub = subprocess.Popen([sys.executable, str(PUBLISHER), "/flexobs", str(n), "500",
                                "--outputs"], env=env, stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)
        # the publisher waits for the recorder's subscriptions, then says "publishing":
        # sample the recorder's CPU over the publishing window, less its first and last 0.5 s
        for line in pub.stderr:
            if line.startswith("publishing"):
                break
        time.sleep(0.5)
        a, ta = _cpu_ticks(rec.pid), time.monotonic()
        time.sleep(max(1.0, seconds - 1.0))
        b, tb = _cpu_ticks(rec.pid), time.monotonic()
        pub_out, pub_err = pub.communicate(timeout=120)
        rec.send_signal(2)
        rec_out, rec_err = rec.communicate(timeout=60)
        published = json.loads(pub_out.strip().splitlines()[-1])["published"]
        summary = json.loads(rec_out)
    finally:
        shutil.rmtree(d, ignore_errors=True)
    span = tb - ta
    threads = {k: 100.0 * (b.get(k, 0) - a.get(k, 0)) / CLK / span for k in b}
    total = sum(threads.values())
    res = {"topics": len(published), "rate_hz": 500, "messages_per_s": 500 * len(published),
           "window_s": span, "cpu_percent_of_one_core": total,
           "cpu_percent_by_thread": {k: round(v, 2) for k, v in threads.items() if v > 0.05},
           "published": sum(published.values()), "recorded": summary["messages"],
           "lost": summary["lost"],
           "lost_by_topic": {t: v["lost"] for t, v in summary["topics"].items() if v["lost"]},
           "options": extra, "target_percent": 15.0}
    print(f"recording {len(published)} topics at 500 Hz ({res['messages_per_s']} msg/s)"
          f"{' ' + ' '.join(extra) if extra else ''}: {total:.1f} % of one core; published "
          f"{res['published']}, recorded {res['recorded']}, lost {res['lost']}")
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bag", type=Path, default=SAMPLE, help="bag to re-estimate")
    ap.add_argument("--seconds", type=float, default=8.0, help="publishing time of the record bench")
    ap.add_argument("--repeats", type=int, default=5,
                    help="plain (speed) and as many timed (split) re-estimation runs")
    ap.add_argument("--skip-record", action="store_true")
    ap.add_argument("--skip-reestimate", action="store_true")
    a = ap.parse_args()
    out: dict = {"machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                             "load_avg_at_start": os.getloadavg()},
                 "time": time.strftime("%Y-%m-%dT%H:%M:%S")}
    if not a.skip_reestimate:
        if not a.bag.is_dir():
            print(f"no bag at {a.bag}: make it with bags/make_sample.sh, or pass --bag", file=sys.stderr)
            return 1
        out["reestimate"] = bench_reestimate(a.bag, a.repeats)
    if not a.skip_record:
        out["record"] = bench_record(a.seconds, [])
        out["record_reserialize"] = bench_record(a.seconds, ["--reserialize"])
    out["machine"]["load_avg_at_end"] = os.getloadavg()
    dst = ROOT / "bench" / "results" / "bags.json"
    dst.parent.mkdir(parents=True, exist_ok=True)
    if (a.skip_record or a.skip_reestimate) and dst.is_file():   # keep the other part's result
        old = json.loads(dst.read_text())
        for key in ("reestimate", "record", "record_reserialize"):
            if key not in out and key in old:
                out[key] = old[key]
    dst.write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {dst.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
