"""Statistics shared by the benchmark reports (scripts/benchmarks_report.py, bench-execution.sh)."""
import random
import statistics


def interval(ratios, resamples=4000):
    """95 % percentile-bootstrap interval (lo, hi) of the median of `ratios` (resampled with
    replacement; seeded, so a report is reproducible from its raw data)."""
    rng = random.Random(0)
    meds = sorted(statistics.median(rng.choices(ratios, k=len(ratios))) for _ in range(resamples))
    return meds[int(0.025 * resamples)], meds[int(0.975 * resamples) - 1]
