"""Soak benchmark (issue #14): the live demo for a long time, memory of every process sampled.

Runs ``python -m flexobs_bringup.demo --duration D --json`` (plant node + its simulation
worker + estimator node + the demo's monitor) and samples the resident memory (RSS, /proc) of
each process every ``--every`` seconds.  Reports per process: RSS at the start of the run, at
the end, the maximum, and the growth rate over the run (least-squares slope, MB/min); and the
demo's own summary: samples published / estimated / dropped, latency median / p99 / max, the
monitor's overflow.  The monitor must stay bounded (< 300 MB for any duration, #14.3).
Usage: python bench/bench_soak.py [--duration 600] [--every 5]; writes bench/results/soak.json.
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROLES = {  # cmdline fragment -> role
    "flexobs_bringup.demo": "monitor",
    "flexobs_estimator.estimator_node": "estimator",
    "flexobs_plant.plant_node": "plant",
    "flexobs_plant.sim_worker": "plant_worker",
}


def rss_by_role(root: int) -> dict[str, float]:
    """RSS [MB] of the demo's processes (``root`` = the bringup, and its descendants), by role."""
    out: dict[str, float] = {}
    page = os.sysconf("SC_PAGE_SIZE")
    for d in descendants(root):
        try:
            cmd = Path(f"/proc/{d}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            rss = int(Path(f"/proc/{d}/statm").read_text().split()[1]) * page / 1e6
        except OSError:
            continue
        for frag, role in ROLES.items():
            if frag in cmd and "bench_soak" not in cmd:
                out[role] = out.get(role, 0.0) + rss
    return out


def descendants(root: int) -> list[int]:
    """``root`` and every process below it (/proc parent links)."""
    parent = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                parent[int(d)] = int(Path(f"/proc/{d}/stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
    out, todo = [], [root]
    while todo:
        p = todo.pop()
        out.append(p)
        todo += [c for c, pp in parent.items() if pp == p]
    return out


def slope(ts, ys) -> float:
    n = len(ts)
    if n < 2:
        return float("nan")
    mt, my = sum(ts) / n, sum(ys) / n
    den = sum((t - mt) ** 2 for t in ts)
    return sum((t - mt) * (y - my) for t, y in zip(ts, ys, strict=True)) / den if den else float("nan")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=600.0)
    ap.add_argument("--every", type=float, default=5.0)
    ap.add_argument("--domain-id", type=int, default=232,
                    help="ROS domain (default 232: outside the test suites' 0..230)")
    ap.add_argument("--out", type=Path, default=Path(__file__).with_name("results") / "soak.json")
    a = ap.parse_args()
    load0 = os.getloadavg()
    samples: list[tuple[float, dict]] = []
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "flexobs_bringup.demo", "--json", "--duration",
               str(a.duration), "--log-dir", tmp, "--domain-id", str(a.domain_id)]
        t0 = time.monotonic()
        p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        while p.poll() is None:
            samples.append((time.monotonic() - t0, rss_by_role(p.pid)))
            time.sleep(a.every)
        out, err = p.communicate()
    try:
        demo = json.loads(out)
    except ValueError:
        print(err[-3000:], file=sys.stderr)
        return 1
    run = [(t, s) for t, s in samples if len(s) >= 3]       # all nodes up
    mem = {}
    for role in ROLES.values():
        pts = [(t, s[role]) for t, s in run if role in s]
        if not pts:
            continue
        ts, ys = [t for t, _ in pts], [y for _, y in pts]
        mem[role] = {"start_mb": ys[0], "end_mb": ys[-1], "max_mb": max(ys),
                     "growth_mb_per_min": 60.0 * slope(ts, ys), "samples": len(ys)}
    res = {
        "duration_s": a.duration,
        "memory": mem,
        "samples_published": demo.get("samples_published"),
        "samples_estimated": demo.get("samples_estimated"),
        "dropped": demo.get("dropped"),
        "latency_ms": demo.get("latency_ms"),
        "monitor_overflow": demo.get("monitor_overflow"),
        "rms_error": demo.get("rms_error"),
        "errors": demo.get("errors"),
        "loadavg_before": load0,
        "loadavg_after": os.getloadavg(),
        "cpus": os.cpu_count(),
    }
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(res, indent=2, default=float) + "\n")
    for role, m in mem.items():
        print(f"{role:13s} RSS start {m['start_mb']:7.1f} MB  end {m['end_mb']:7.1f}  max "
              f"{m['max_mb']:7.1f}  growth {m['growth_mb_per_min']:+.2f} MB/min")
    lat = res["latency_ms"] or {}
    print(f"samples published {res['samples_published']}, estimated {res['samples_estimated']}, "
          f"dropped {res['dropped']}; latency median {lat.get('median', float('nan')):.3f} ms, "
          f"p99 {lat.get('p99', float('nan')):.3f}, max {lat.get('max', float('nan')):.3f}; "
          f"monitor overflow {res['monitor_overflow']}; errors {res['errors']}")
    print(f"wrote {a.out}")
    return 0 if not res["errors"] else 1


if __name__ == "__main__":
    sys.exit(main())
