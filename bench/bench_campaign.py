"""Benchmark: campaign throughput, local processes vs a Dask LocalCluster (issue 19).

The same sensitivity campaign (``flexobs_core.studies.sensitivity.run_campaign``: payload factors x
seeded short runs of the six-bar study) on ``--engine local`` and ``--engine dask`` (a
LocalCluster of worker processes on 127.0.0.1), with 1 and 2 workers.  Per configuration:
wall time from the engine's start to the last run file (cluster start-up, the observer's
construction in every worker and all runs included), runs/s, the busy fraction of the workers
(sum of the runs' own compute time / (wall x workers)), and Dask's overhead against local at
the same worker count.  The machine's load average is recorded too: on a shared machine the
figures move with the load.
The engine's own cost is also timed without the study: its start (LocalCluster up), and the
time per no-op task pushed through the same path (submission, scheduling, result).  The
summary keeps each engine's best round (the other users of the machine only ever slow one down).
Usage: python bench/bench_campaign.py [--runs N] [--duration S] [--repeat R] [--workers 1,2]
Writes bench/results/campaign.json.
"""
import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

from flexobs_core.studies.campaigns.engines import make_engine  # noqa: E402
from flexobs_core.studies.sensitivity import run_campaign  # noqa: E402


def one(engine: str, workers: int, runs: int, duration: float, settle: float, noop: int) -> dict:
    with tempfile.TemporaryDirectory(prefix="bench_campaign_") as d:
        load0 = os.getloadavg()[0]
        t0 = time.perf_counter()
        eng = make_engine(engine, workers)
        with eng:   # engines are re-entrant: run_campaign's own `with` does not start a second one
            t_start = time.perf_counter() - t0
            s = run_campaign(factors=[1.0, 1.5], runs=runs // 2, out=Path(d), duration=duration, settle=settle,
                             progress=False, engine=eng)
            wall = time.perf_counter() - t0
            # the engine's cost per task, without the study: no-op tasks (abs) through the same path
            t1 = time.perf_counter()
            n_ok = sum(o.result is not None for o in eng.run(abs, [(f"n{i}", (-i,)) for i in range(noop)]))
            noop_ms = 1e3 * (time.perf_counter() - t1) / noop
        recs = [json.loads(p.read_text()) for p in (Path(d) / "runs").glob("*.json")]
    busy = sum(r["wall_s"] for r in recs)
    assert n_ok == noop
    return {"engine": engine, "workers": workers, "runs": len(recs), "failed": len(s["failed"]),
            "wall_s": wall, "runs_per_s": len(recs) / wall, "run_compute_s_mean": busy / len(recs),
            "busy_fraction": busy / (wall * workers), "engine_start_s": t_start,
            "idle_worker_s_per_run": (wall * workers - busy) / len(recs), "noop_task_ms": noop_ms,
            "loadavg_1min_start": load0, "loadavg_1min_end": os.getloadavg()[0]}


def summarise(rows: list[dict], counts: list[int]) -> dict:
    """Per worker count, the best round of each engine (the least disturbed by the other
    users of the machine: the load only ever slows a round down) and all rounds' range."""
    summary = {}
    for w in counts:
        best, rng = {}, {}
        for e in ("local", "dask"):
            rs = [r for r in rows if r["engine"] == e and r["workers"] == w]
            best[e] = max(rs, key=lambda r: r["runs_per_s"])
            rng[e] = [min(r["runs_per_s"] for r in rs), max(r["runs_per_s"] for r in rs)]
        summary[f"{w}_workers"] = {
            "local_runs_per_s": best["local"]["runs_per_s"], "dask_runs_per_s": best["dask"]["runs_per_s"],
            "dask_overhead_pct": 100 * (1 - best["dask"]["runs_per_s"] / best["local"]["runs_per_s"]),
            "local_runs_per_s_range": rng["local"], "dask_runs_per_s_range": rng["dask"],
            "local_busy_fraction": best["local"]["busy_fraction"], "dask_busy_fraction": best["dask"]["busy_fraction"],
            "dask_engine_start_s": min(r["engine_start_s"] for r in rows if r["engine"] == "dask" and r["workers"] == w),
            "local_noop_task_ms": min(r["noop_task_ms"] for r in rows if r["engine"] == "local" and r["workers"] == w),
            "dask_noop_task_ms": min(r["noop_task_ms"] for r in rows if r["engine"] == "dask" and r["workers"] == w)}
    if 1 in counts and 2 in counts:
        for e in ("local", "dask"):
            summary[f"{e}_speedup_2_over_1"] = summary["2_workers"][f"{e}_runs_per_s"] / \
                summary["1_workers"][f"{e}_runs_per_s"]
    return summary


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=50, help="runs per configuration (default 50)")
    ap.add_argument("--duration", type=float, default=0.5, help="motion time of a run [s] (default 0.5)")
    ap.add_argument("--settle", type=float, default=0.1)
    ap.add_argument("--repeat", type=int, default=1, help="rounds over all configurations (interleaved)")
    ap.add_argument("--workers", default="1,2", help="worker counts (default 1,2)")
    ap.add_argument("--noop", type=int, default=200, help="no-op tasks timed per configuration (default 200)")
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "results" / "campaign.json")
    a = ap.parse_args()
    counts = [int(w) for w in a.workers.split(",")]
    rows = []
    for rep in range(a.repeat):
        for w in sorted(counts, reverse=True):
            for eng in ("local", "dask"):
                r = one(eng, w, a.runs, a.duration, a.settle, a.noop)
                r["round"] = rep
                rows.append(r)
                print(f"  round {rep} {eng:5s} {w} worker(s): {r['runs']} runs in {r['wall_s']:6.1f} s = "
                      f"{r['runs_per_s']:.3f} runs/s (run {r['run_compute_s_mean']:.2f} s, busy "
                      f"{100 * r['busy_fraction']:.0f} %, start {r['engine_start_s']:.1f} s, no-op task "
                      f"{r['noop_task_ms']:.2f} ms, load {r['loadavg_1min_start']:.1f}"
                      f"->{r['loadavg_1min_end']:.1f})", flush=True)
    summary = summarise(rows, counts)
    out = {"runs_per_configuration": a.runs, "duration_s": a.duration, "settle_s": a.settle, "repeat": a.repeat,
           "cpu_count": os.cpu_count(), "machine": platform.processor() or platform.machine(),
           "python": platform.python_version(), "rows": rows, "summary": summary,
           "note": "wall includes engine start (LocalCluster), observer construction per worker, all runs; "
                   "shared machine: see loadavg"}
    try:
        import dask
        import distributed
        out["dask"], out["distributed"] = dask.__version__, distributed.__version__
    except ImportError:
        pass
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(out, indent=2))
    print(json.dumps(summary, indent=2))
    print(f"wrote {a.out}")


if __name__ == "__main__":   # the LocalCluster's workers are spawned: they import this file
    main()
