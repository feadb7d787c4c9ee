#!/usr/bin/env bash
# Every test: Rust unit + integration tests, Python tests, deploy checks, Prometheus scrape test,
# a short fuzz run.
# This is the README's test command; .ci/run calls it.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
# A fresh clone needs about 9 GB (torch with its CUDA wheels in .venv, target/, fuzz builds);
# a full disk otherwise surfaces as a pip "connection interrupted" or a linker error.
need_gb=${CVP_TEST_NEED_FREE_GB:-12}
free_gb=$(df -Pk "$root" | awk 'NR == 2 {print int($4 / 1048576)}')
if [ "$free_gb" -lt "$need_gb" ]; then
  echo "test.sh: only ${free_gb} GB free on $(df -P "$root" | awk 'NR == 2 {print $6}'), need ${need_gb} GB" \
    "(CVP_TEST_NEED_FREE_GB); free some space first" >&2
  exit 1
fi
bash scripts/setup-venv.sh
source scripts/env.sh
export CARGO_TERM_COLOR=never

echo "== build"
cargo build --workspace --bins --tests
echo "== cargo fmt --check"
cargo fmt --all -- --check
echo "== cargo clippy (every warning is an error)"
cargo clippy --workspace --all-targets -- -D warnings
echo "== module cycles"
python3 scripts/module_graph.py --check
echo "== Rust tests"
log=$(mktemp)
cargo test --workspace --lib --bins --tests -- --test-threads=2 2>&1 | tee "$log"
rust_passed=$(awk '/^test result:/ {s += $4} END {print s + 0}' "$log")
rust_failed=$(awk '/^test result:/ {s += $6} END {print s + 0}' "$log")

if [ -d training/tests ]; then
  echo "== Python tests (training toolkit, reference sampler, parity)"
  "$CVP_VENV/bin/python" -m pytest -q training/tests
fi

echo "== training smoke (train a few steps, export, load in cvp-server, plan)"
bash scripts/training-smoke-test.sh
echo "== LeRobot round trip (fixture -> train, interrupted and resumed -> export -> cvp-server -> plan)"
bash scripts/lerobot-roundtrip-test.sh

if [ -x scripts/check-deploy.sh ]; then
  echo "== deploy checks"
  bash scripts/install-deploy-tools.sh
  bash scripts/check-deploy.sh
fi

if [ -x scripts/prometheus-it.sh ]; then
  echo "== Prometheus scrape of a running cvp-server"
  bash scripts/metrics-scrape-test.sh
fi
echo "== fuzz (libFuzzer, coverage-guided, 30 s per target from the committed corpus)"
bash scripts/fuzz.sh 30
echo "== all tests passed"
echo "rust: $rust_passed passed, $rust_failed failed"
