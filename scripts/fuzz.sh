#!/usr/bin/env bash
# Coverage-guided fuzzing of the server's edge (libFuzzer, on the stable toolchain; fuzz/ and
# docs/operations.md "Fuzzing"): PlanRequest bytes -> validation, image bytes -> decode and resize,
# bundle.toml -> manifest and safety profile.
#   scripts/fuzz.sh [SECONDS_PER_TARGET] [TARGET ...]    default: 20 s each, all three targets
# Every run reads fuzz/corpus/<target> and fuzz/seeds/<target> and writes what it finds to a
# scratch corpus; CVP_FUZZ_MERGE=1 then rewrites fuzz/corpus as the smallest set of its inputs
# and the new ones that keeps all the coverage.
# CVP_FUZZ_DEEP=1 also instruments the decoders the targets drive (prost, image, png, JPEG,
# inflate, toml), in a build of every dependency of its own (target/fuzz-deep); the default
# (CI's short run) instruments the workspace's crates and reuses the test build's dependencies.
# Limits per input: CVP_FUZZ_TIMEOUT_S (10) and CVP_FUZZ_RSS_MB (1024: a decode may never hold
# more). A crash, timeout or out-of-memory input is written to fuzz/artifacts/<target>/ and fails
# the run; once fixed, move it to fuzz/regressions/<target>/, which cargo test replays.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
source scripts/env.sh
seconds="${1:-20}"
shift || true
targets=("$@")
[ ${#targets[@]} -gt 0 ] || targets=(plan_request image manifest)

if [ "${CVP_FUZZ_DEEP:-0}" = 1 ]; then
  # cargo does not rebuild dependencies for a new RUSTC_WRAPPER: a target dir of their own
  export CARGO_TARGET_DIR="$root/target/fuzz-deep" RUSTC_WRAPPER="$root/scripts/sancov-rustc.sh"
  export CVP_SANCOV_CRATES='^(cvp_[a-z_]+|prost|image|png|zune_jpeg|zune_core|fdeflate|miniz_oxide|crc32fast|toml|toml_parser|toml_datetime|winnow|serde_spanned)$'
  cargo build -p cvp-fuzz --features libfuzzer --bins --target x86_64-unknown-linux-gnu
  bin="$CARGO_TARGET_DIR/x86_64-unknown-linux-gnu/debug"
else
  export RUSTC_WORKSPACE_WRAPPER="$root/scripts/sancov-rustc.sh"
  cargo build -p cvp-fuzz --features libfuzzer --bins
  bin="${CARGO_TARGET_DIR:-$root/target}/debug"
fi
scratch="$root/target/fuzz-scratch"
status=0
for t in "${targets[@]}"; do
  mkdir -p "$scratch/$t" "fuzz/corpus/$t" "fuzz/artifacts/$t"
  echo "== fuzz $t for ${seconds} s" >&2
  log="$scratch/$t.log"
  if ! "$bin/$t" "$scratch/$t" "fuzz/corpus/$t" "fuzz/seeds/$t" \
    -max_total_time="$seconds" -timeout="${CVP_FUZZ_TIMEOUT_S:-10}" \
    -rss_limit_mb="${CVP_FUZZ_RSS_MB:-1024}" -max_len=65536 -report_slow_units=1 \
    -print_final_stats=1 -artifact_prefix="fuzz/artifacts/$t/" 2> "$log"; then
    status=1
    tail -n 40 "$log" >&2
    echo "fuzz $t: FAILED (input in fuzz/artifacts/$t/, log $log)" >&2
    continue
  fi
  runs=$(awk '/stat::number_of_executed_units/ {print $2}' "$log")
  peak=$(awk '/stat::peak_rss_mb/ {print $2}' "$log")
  slow=$(grep -c 'Slowest unit' "$log" || true)
  cov=$(grep -oE 'cov: [0-9]+' "$log" | tail -n 1)
  echo "fuzz $t: ${runs} inputs in ${seconds} s, ${cov}, peak RSS ${peak} MB, ${slow} inputs over 1 s, 0 crashes" >&2
  if [ "${CVP_FUZZ_MERGE:-0}" = 1 ]; then
    # the smallest set of old and new inputs that keeps every feature (libFuzzer's set cover)
    rm -rf "$scratch/$t.merged" && mkdir -p "$scratch/$t.merged"
    "$bin/$t" -set_cover_merge=1 "$scratch/$t.merged" "fuzz/corpus/$t" "$scratch/$t" \
      -rss_limit_mb="${CVP_FUZZ_RSS_MB:-1024}" -max_len=65536 2>> "$log"
    rm -rf "fuzz/corpus/$t" && mv "$scratch/$t.merged" "fuzz/corpus/$t"
    echo "fuzz $t: corpus now $(ls "fuzz/corpus/$t" | wc -l) inputs" >&2
  fi
done
exit $status
