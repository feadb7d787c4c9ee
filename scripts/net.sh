# Source me: downloads that survive a flaky network. A fresh CI machine fetches several GB
# (torch and its CUDA wheels from PyPI, crates, Debian packages); one dropped connection must
# not fail the run.

# Cargo's own retries for crates.io (its default is 3).
export CARGO_NET_RETRY="${CARGO_NET_RETRY:-10}"
export CARGO_HTTP_TIMEOUT="${CARGO_HTTP_TIMEOUT:-120}"

# retry ATTEMPTS CMD...: runs CMD until it succeeds, at most ATTEMPTS times, 5, 10, 20 … s apart
# (at most 60 s). pip keeps finished wheels in its cache, so a retry fetches only what is left.
retry() {
  local attempts=$1 n=1 pause=5
  shift
  until "$@"; do
    if [ "$n" -ge "$attempts" ]; then
      echo "net: gave up after $n attempts: $*" >&2
      return 1
    fi
    echo "net: attempt $n of $attempts failed, again in ${pause}s: $*" >&2
    sleep "$pause"
    n=$((n + 1))
    pause=$((pause * 2 > 60 ? 60 : pause * 2))
  done
}

# pip_install PIP ARGS...: `PIP install` with pip's per-request retries, resumed downloads
# (pip >= 25.1) and a whole-command retry on top.
pip_install() {
  local pip=$1
  shift
  local resume=()
  if "$pip" install --help 2>/dev/null | grep -q -- --resume-retries; then
    resume=(--resume-retries 50)
  fi
  retry 5 "$pip" install --disable-pip-version-check --retries 10 --timeout 60 "${resume[@]}" "$@"
}
