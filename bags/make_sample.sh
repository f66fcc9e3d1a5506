#!/usr/bin/env bash
# Re-make bags/semicircle_3s: the default demo (3 s semicircle, 500 Hz) recorded by the
# project's own tools: `./flexobs record --compress` (zstd mcap chunks) running beside
# `./flexobs demo` in a private ROS domain; the plant's `duration: 3.0` (simulated time) makes
# it exactly 1501 samples whatever the machine's load. Refuses to keep a recording in which
# the recorder saw a gap or a sample is incomplete, and one in which more than MAX_MISSED
# (default 0) of the live estimator's 1501 outputs are missing from the bag; tries ATTEMPTS
# (default 3) times. (The recorder subscribes to the estimator's outputs when it discovers
# them; on a busy machine DDS matching can lag the plant's start by a second: those first
# outputs are then not in the bag.)
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
out=bags/semicircle_3s
tmp="$(mktemp -d)"
trap 'kill -INT "${rec:-}" 2>/dev/null || true; rm -rf "$tmp"' EXIT
domain=$((150 + RANDOM % 50))
./flexobs setup
# kernels compiled from the current sources, as on a fresh clone (numba's caches do not notice a
# change in another module's kernels; a stale cache would give last-bit different estimates),
# by the nodes' own warm-ups, not in the nodes while the plant's clock runs
./flexobs exec -- python -m flexobs_estimator.precompile --fresh
record_once() {
  rm -rf "$tmp/semicircle_3s"
  # own session (setsid): the recorder then raises its scheduler group's priority, as the demo
  # does for its nodes
  ROS_DOMAIN_ID=$domain FLEXOBS_RECORD_RTPRIO=40 setsid ./flexobs record --compress -o "$tmp/semicircle_3s" 2>"$tmp/record.log" &
  rec=$!
  sleep 3   # the recorder is up before the plant's topics appear
  sed 's/^\( *duration:\).*/\1 3.0/' src/flexobs_plant/config/plant.yaml >"$tmp/plant.yaml"
  ./flexobs demo --duration 15 --plant-params "$tmp/plant.yaml" --domain-id "$domain" --json \
    --extra-subscribers 1 \
    >"$tmp/demo.json" || true   # judged below
  kill -INT "$rec"; wait "$rec"; rec=
  cat "$tmp/record.log" >&2
  ./flexobs exec -- python - "$tmp/semicircle_3s" "$tmp/demo.json" <<'PY'
import json, os, sys, yaml
bag, demo = sys.argv[1], json.load(open(sys.argv[2]))
meta = yaml.safe_load(open(f"{bag}/metadata.yaml"))["rosbag2_bagfile_information"]
rec = json.loads(meta["custom_data"]["flexobs.recorder"])
counts = {t["topic_metadata"]["name"]: t["message_count"] for t in meta["topics_with_message_count"]}
print(json.dumps(counts, indent=1), file=sys.stderr)
bad = []
if rec["lost"]:
    bad.append(f"recorder lost {rec['lost']} messages")
meas = ("/flexobs/joint_angles", "/flexobs/curvatures", "/flexobs/measured_torques",
        "/flexobs/applied_torques", "/flexobs/truth", "/flexobs/truth/tip_pose")
if any(counts.get(t) != 1501 for t in meas):
    bad.append("not 1501 samples on every plant topic")
missed = 1501 - counts.get("/flexobs/state", 0)
print(f"live estimator: {counts.get('/flexobs/state', 0)} of 1501 samples", file=sys.stderr)
if missed > int(os.environ.get("MAX_MISSED", "0")):
    bad.append(f"live estimator missed {missed} samples")
if bad:
    sys.exit("not kept: " + "; ".join(bad) + " (busy machine?)")
PY
}
for attempt in $(seq "${ATTEMPTS:-3}"); do
  if record_once; then break; fi
  if [ "$attempt" -ge "${ATTEMPTS:-3}" ]; then echo "make_sample: no complete recording" >&2; exit 1; fi
  echo "make_sample: attempt $attempt not kept, again" >&2
done
rm -rf "$out"
mv "$tmp/semicircle_3s" "$out"
du -sh "$out"
