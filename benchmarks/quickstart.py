"""The README's quick start against its target: a printed result in under a minute on one core,
the great majority of seeds exactly optimal (issue 11; not a test).

    python benchmarks/quickstart.py                  # the quick start and its baseline (~5 min)
    python benchmarks/quickstart.py --no-baseline    # the quick start alone (~2 min)
    python benchmarks/quickstart.py --iterations 500 # a shorter smoke run of both

It runs the quick start's training command, ``train.py --preset fast-oh-expected-5k --seeds 0-7``,
in a child process with one torch thread, and in the same run the command it replaced
(``--preset fast-oh-expected``, the same settings for twice the iterations) as the baseline, each
into a temporary folder. It prints for each the wall and CPU seconds (the import and every
evaluation included, as a user sees it), the seeds optimal at the end and by their best models,
the peak resident memory, then the ratios: the quick start's time over the 60-second target and
over the baseline's. The machines are noisy (their speed drifts by a quarter within a day), so
only figures of the same run compare.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TARGET_SECONDS = 60.0
QUICK_START = "fast-oh-expected-5k"
BASELINE = "fast-oh-expected"
SEEDS = "0-7"
SUMMARY = re.compile(r"(\d+) seeds, (\d+) optimal \((\d+) by their best models\)")


def run_preset(preset: str, iterations: int | None, folder: Path) -> dict:
    """One ``train.py`` child process: its wall and CPU seconds, peak memory and last line."""
    command = [sys.executable, str(ROOT / "train.py"), "--preset", preset, "--seeds", SEEDS,
               "--name", "quickstart", "--log-dir", str(folder), "--no-progress",
               "--torch-threads", "1"]  # fmt: skip
    if iterations is not None:
        command += ["--iterations", str(iterations)]
    folder.mkdir(parents=True)
    with open(folder / "stdout.txt", "w+") as out, open(folder / "stderr.txt", "w+") as err:
        start = time.perf_counter()
        child = subprocess.Popen(command, stdout=out, stderr=err, cwd=ROOT)
        _, status, usage = os.wait4(child.pid, 0)  # this child's own CPU time and peak memory
        wall = time.perf_counter() - start
        code = os.waitstatus_to_exitcode(status)
        out.seek(0)
        err.seek(0)
        stdout, stderr = out.read(), err.read()
    if code != 0:
        sys.exit(f"{preset}: train.py failed ({code}): {stderr.strip()[-500:]}")
    found = SUMMARY.search(stdout)
    if found is None:
        sys.exit(f"{preset}: no summary line in the output of train.py")
    seeds, optimal, best = map(int, found.groups())
    return {
        "preset": preset,
        "wall": wall,
        "cpu": usage.ru_utime + usage.ru_stime,
        "seeds": seeds,
        "optimal": optimal,
        "best": best,
        "peak_mb": usage.ru_maxrss / 1024,  # Linux: KiB
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=None,
                        help="train this many iterations instead of each preset's own")  # fmt: skip
    parser.add_argument("--no-baseline", action="store_true",
                        help=f"skip the baseline ({BASELINE})")  # fmt: skip
    args = parser.parse_args()
    presets = [QUICK_START] + ([] if args.no_baseline else [BASELINE])
    rows = []
    with tempfile.TemporaryDirectory(prefix="sb3-sigma-quickstart-") as scratch:
        for preset in presets:
            rows.append(run_preset(preset, args.iterations, Path(scratch) / preset))
    print(f"train.py --preset PRESET --seeds {SEEDS} (one torch thread"
          + (f", {args.iterations} iterations" if args.iterations else "") + "):")  # fmt: skip
    print("| preset | wall s | CPU s | optimal at the end | by best models | peak MB |")
    print("|---|---|---|---|---|---|")
    for row in rows:
        print(f"| {row['preset']} | {row['wall']:.1f} | {row['cpu']:.1f} | "
              f"{row['optimal']} / {row['seeds']} | {row['best']} / {row['seeds']} | "
              f"{row['peak_mb']:.0f} |")  # fmt: skip
    quick = rows[0]
    verdict = "met" if quick["wall"] < TARGET_SECONDS else "missed"
    if args.iterations is not None:
        verdict = "no verdict: not the presets' own iterations"
    print(f"quick start / {TARGET_SECONDS:.0f} s target: {quick['wall'] / TARGET_SECONDS:.2f} "
          f"({verdict})")  # fmt: skip
    if len(rows) > 1:
        ratio = quick["wall"] / rows[1]["wall"]
        print(f"quick start / baseline {BASELINE}: {ratio:.2f} of its time")


if __name__ == "__main__":
    main()
