#!/usr/bin/env bash
# Evaluations on the demo cell that write a section of docs/results.md:
#   scripts/demo-eval.sh safety_eval [ARGS]   the safety gate ("Safety gate")
#   scripts/demo-eval.sh replan_eval [ARGS]   warm vs cold replans ("Replanning")
#   scripts/demo-eval.sh closed_loop_eval [ARGS]   open loop vs closed loop under disturbances ("Closed loop")
# A release cvp-server on the demo bundle (CVP_EVAL_BUNDLE=DIR: another bundle of the demo cell),
# offering an annotate copy of the bundle's safety profile too, and python -m cvp_train.MODULE
# against it; ARGS go to the module.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
source scripts/env.sh
source scripts/lib.sh
[ -x target/release/cvp-server ] || bash scripts/build.sh --release
bundle="${CVP_EVAL_BUNDLE:-bundles/demo}"
tmp=$(mktemp -d)
# The demo profile with policy annotate (the plans as made, with their violations).
"$CVP_VENV/bin/python" - "$bundle/bundle.toml" "$tmp/annotate.toml" <<'PY'
import json, sys, tomllib
p = tomllib.load(open(sys.argv[1], "rb"))["safety"]
p.update(name=p["name"] + "-annotate", policy="annotate")
def value(v):
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {value(x)}" for k, x in v.items()) + " }"
    if isinstance(v, list):
        return "[" + ", ".join(value(x) for x in v) + "]"
    return json.dumps(v)
open(sys.argv[2], "w").write("".join(f"{k} = {value(v)}\n" for k, v in p.items()))
PY
port=$(free_port)
./target/release/cvp-server --bundle "$bundle" --listen "127.0.0.1:$port" --metrics-listen off \
  --safety-profile "$tmp/annotate.toml" 2>"$tmp/server.log" &
server=$!
trap 'kill -TERM $server 2>/dev/null; wait $server 2>/dev/null || true; rm -rf "$tmp"' EXIT
wait_serving ./target/release/cvp-client "http://127.0.0.1:$port" $server
module=${1:?usage: scripts/demo-eval.sh safety_eval|replan_eval [ARGS]}
shift
cd training
"$CVP_VENV/bin/python" -m "cvp_train.$module" --server "127.0.0.1:$port" --out ../docs/results.md "$@"
