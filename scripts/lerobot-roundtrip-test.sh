#!/usr/bin/env bash
# LeRobot round trip: the committed LeRobot v3.0 fixture (training/tests/fixtures/lerobot-demo,
# recorded with the lerobot library) -> a few training steps of every model with
# `python -m cvp_train.lerobot_train train` (checkpointed, interrupted once and resumed) -> export
# -> the real cvp-server loads the bundle -> cvp-client plan returns actions of the 8-D layout.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
source scripts/env.sh
source scripts/lib.sh
tmp=$(mktemp -d)
server=
trap '[ -n "$server" ] && { kill -TERM $server 2>/dev/null; wait $server 2>/dev/null || true; }; rm -rf "$tmp"' EXIT
out="$tmp/lerobot-bundle"
t0=$(date +%s)
train=(python -m cvp_train.lerobot_train train --dataset tests/fixtures/lerobot-demo --camera observation.images.top
  --pose-mapping mappings/demo-cell.toml --out "$out" --name lerobot-roundtrip --progress off --quiet
  --tok-steps 6 --dit-steps 6 --idm-steps 6 --checkpoint-every 3)
# first invocation stops after 8 optimizer steps (in the DiT stage), the second resumes and exports
rc=0
(cd training && "${train[@]}" --max-steps 8 >/dev/null) || rc=$?
[ "$rc" = 3 ] || { echo "expected exit 3 (stopped by --max-steps), got $rc" >&2; exit 1; }
(cd training && "${train[@]}" --resume > "$tmp/summary.json")
echo "lerobot bundle trained (interrupted + resumed) and exported in $(( $(date +%s) - t0 )) s: $out"
port=$(free_port)
./target/debug/cvp-server --bundle "$out" --listen "127.0.0.1:$port" --metrics-listen off --threads 1 2>"$tmp/server.log" &
server=$!
wait_serving ./target/debug/cvp-client "http://127.0.0.1:$port" $server
./target/debug/cvp-client --server "http://127.0.0.1:$port" info > "$tmp/info.txt"
./target/debug/cvp-client --server "http://127.0.0.1:$port" plan --start examples/start.png --goal examples/goal.png \
  --factors 2 --steps 5 --out "$tmp/plan.json"
"$CVP_VENV/bin/python" - "$tmp/plan.json" "$tmp/summary.json" "$tmp/info.txt" "$out/bundle.toml" <<'PY'
import json, math, sys, tomllib
plan = json.load(open(sys.argv[1]))
summary = json.load(open(sys.argv[2]))
info = open(sys.argv[3]).read()
manifest = tomllib.load(open(sys.argv[4], "rb"))
layout = ["x", "y", "z", "qx", "qy", "qz", "qw", "gripper"]
assert "lerobot-roundtrip" in info and summary["bundle_hash"] in info, info
assert plan["bundle_hash"] == summary["bundle_hash"], (plan["bundle_hash"], summary["bundle_hash"])
assert plan["action_layout"] == layout, plan["action_layout"]
acts = plan["actions"]
T = manifest["denoiser"]["clip_frames"]
assert len(acts) == 2 * (T - 1), (len(acts), T)  # factors * (T - 1)
lo, hi = manifest["inverse_dynamics"]["action_min"], manifest["inverse_dynamics"]["action_max"]
for a in acts:
    v = a["values"]
    assert len(v) == 8 and all(math.isfinite(x) for x in v), v
    assert all(l - 1e-5 <= x <= h + 1e-5 for x, l, h in zip(v, lo, hi)), (v, lo, hi)
print(f"lerobot round trip: 1 passed, 0 failed ({len(acts)} actions of {len(layout)} ({','.join(layout)}) from bundle {summary['bundle_hash'][:12]})")
PY
