"""Statistics and report plumbing shared by the benchmark scripts (scripts/benchmarks_report.py,
bench-execution.sh, bench-contention.sh).

    python3 scripts/bench_stats.py write-section NAME FILE   # FILE's text replaces the NAME section
"""
import platform
import random
import re
import statistics
import sys
from pathlib import Path


def interval(ratios, resamples=4000):
    """95 % percentile-bootstrap interval (lo, hi) of the median of `ratios` (resampled with
    replacement; seeded, so a report is reproducible from its raw data)."""
    rng = random.Random(0)
    meds = sorted(statistics.median(rng.choices(ratios, k=len(ratios))) for _ in range(resamples))
    return meds[int(0.025 * resamples)], meds[int(0.975 * resamples) - 1]


def cpu_model():
    """The CPU's model name (`/proc/cpuinfo`), as the reports name the machine."""
    try:
        with open("/proc/cpuinfo") as f:
            return next(l.split(":", 1)[1].strip() for l in f if l.startswith("model name"))
    except (OSError, StopIteration):
        return platform.processor()


def cpu_times():
    """The machine's aggregate CPU times (`/proc/stat`'s `cpu` line: user, nice, system, idle,
    iowait, irq, softirq, steal, ...), as `head -1 /proc/stat` prints them, for `steal_percent`."""
    with open("/proc/stat") as f:
        return f.readline()


def steal_percent(since):
    """The share of CPU time the hypervisor took from this guest (`steal`) since `cpu_times()`
    returned `since`, in per cent (None where /proc/stat has no steal field)."""
    a, b = since.split()[1:], cpu_times().split()[1:]
    if len(a) < 8 or len(b) < 8:
        return None
    d = [int(y) - int(x) for x, y in zip(a, b)]
    return 100.0 * d[7] / max(sum(d[:8]), 1)


def write_section(name, section, doc=Path("docs/benchmarks.md")):
    """Replaces the text between `<!-- NAME:begin -->` and `<!-- NAME:end -->` in `doc` with
    `section` (which carries the markers), or appends it; scripts/benchmarks.sh keeps them."""
    section = section.strip()
    text = doc.read_text() if doc.exists() else "# Serving benchmarks\n"
    pat = re.compile(rf"<!-- {name}:begin -->.*?<!-- {name}:end -->", re.S)
    text = pat.sub(lambda _: section, text) if pat.search(text) else text.rstrip() + "\n\n" + section + "\n"
    doc.write_text(text)


if __name__ == "__main__":
    if len(sys.argv) == 4 and sys.argv[1] == "write-section":
        write_section(sys.argv[2], Path(sys.argv[3]).read_text())
    else:
        sys.exit(__doc__)
