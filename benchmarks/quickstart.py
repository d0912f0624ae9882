"""The README's quick start against its target: a printed result in under a minute on one core,
the great majority of seeds exactly optimal (not a test).

    python benchmarks/quickstart.py                  # the quick start and its baseline (~2 min)
    python benchmarks/quickstart.py --no-baseline    # the quick start alone (~half a minute)
    python benchmarks/quickstart.py --iterations 500 # a shorter smoke run of both
    python benchmarks/quickstart.py --against HEAD~3 # this code against an older commit's (~4 min)

It runs the quick start's training command, ``train.py --preset quick --seeds 0-7``, in a child
process with one torch thread, and in the same run the command it replaced
(``--preset experiments/presets/fast-oh-expected-5k.toml``, a retired preset: 5,000 iterations of
other settings) as the baseline, each into a temporary folder. It prints for each the wall and
CPU seconds (the import and every evaluation included, as a user sees it), the seeds optimal at
the end and by their best models,
the peak resident memory, then the ratios: the quick start's time over the 60-second target and
over the baseline's. The machines are noisy (their speed drifts by a quarter within a day), so
only figures of the same run compare.

With ``--against REV`` the baseline is the quick start itself as the code of git revision REV
(``git archive`` into the temporary folder) trains it, and the two run at the same time, one per
core: the drift of the machine then slows both alike, so their ratio measures a change of speed
(their seconds are not the quick start's alone: the two share the machine). The two cores differ
too (by 5 % in one run of the same code on both), so ``--rounds`` (default 2) runs the pair again
with the cores swapped and prints the geometric mean of the rounds' ratios.

The machine's speed is measured too, before and after the runs (:func:`reference_seconds`): a
fixed pure-Python loop and small torch products. On 2 cores of an AMD EPYC each takes about
0.25 s at full speed; a virtual machine whose host slows it (up to about 0.6 s each, with no CPU
time reported stolen) takes about twice as long for every workload, the quick start included.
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
from statistics import geometric_mean

ROOT = Path(__file__).resolve().parents[1]
TARGET_SECONDS = 60.0
QUICK_START = "quick"
BASELINE = "experiments/presets/fast-oh-expected-5k.toml"  # from ROOT, where the children run
SEEDS = "0-7"
SUMMARY = re.compile(r"(\d+) seeds, (\d+) optimal \((\d+) by their best models\)")


class Child:
    """One ``train.py`` child process of ``preset``, started at once.

    :param label: its row's name in the table.
    :param root: the source tree whose ``train.py`` it runs.
    :param core: pin it to this CPU core (``None``: anywhere).
    """

    def __init__(
        self, label: str, preset: str, iterations: int | None, folder: Path, root: Path = ROOT,
        core: int | None = None,
    ) -> None:  # fmt: skip
        command = [sys.executable, str(root / "train.py"), "--preset", preset, "--seeds", SEEDS,
                   "--name", "quickstart", "--log-dir", str(folder), "--no-progress",
                   "--torch-threads", "1"]  # fmt: skip
        if iterations is not None:
            command += ["--iterations", str(iterations)]
        folder.mkdir(parents=True)
        self.label, self.folder = label, folder
        pin = None if core is None else lambda: os.sched_setaffinity(0, {core})
        with open(folder / "stdout.txt", "w") as out, open(folder / "stderr.txt", "w") as err:
            self.start = time.perf_counter()
            self.process = subprocess.Popen(
                command, stdout=out, stderr=err, cwd=root, preexec_fn=pin
            )

    def wait(self) -> dict:
        """Its wall and CPU seconds, peak memory and summary line, once it has ended (or
        ``error``, why it gave none)."""
        _, status, usage = os.wait4(self.process.pid, 0)  # its own CPU time and peak memory
        return self.ended(status, usage)

    def ended(self, status: int, usage) -> dict:
        """:meth:`wait`'s row, from the status and resource usage ``os.wait4`` gave just now."""
        wall = time.perf_counter() - self.start
        code = os.waitstatus_to_exitcode(status)
        self.process.returncode = code
        stdout = (self.folder / "stdout.txt").read_text()
        stderr = (self.folder / "stderr.txt").read_text()
        if code != 0:
            return {"error": f"{self.label}: train.py failed ({code}): {stderr.strip()[-500:]}"}
        found = SUMMARY.search(stdout)
        if found is None:
            return {"error": f"{self.label}: no summary line in the output of train.py"}
        seeds, optimal, best = map(int, found.groups())
        return {
            "error": None,
            "preset": self.label,
            "wall": wall,
            "cpu": usage.ru_utime + usage.ru_stime,
            "seeds": seeds,
            "optimal": optimal,
            "best": best,
            "peak_mb": usage.ru_maxrss / 1024,  # Linux: KiB
        }


def reference_seconds() -> tuple[float, float]:
    """The machine's speed at this moment: the best of three timings of a fixed pure-Python loop
    and of 10,000 small batched matrix products on one torch thread (8 x [32, 64] @ [64, 64], a
    learner's hidden layer in the quick start). On 2 cores of an AMD EPYC at full speed they
    take about 0.25 s each; on a slowed virtual machine up to about 0.6 s each."""
    import torch as th

    threads = th.get_num_threads()
    th.set_num_threads(1)
    columns, weights = th.ones(8, 32, 64), th.ones(8, 64, 64)
    loop, products = [], []
    for _ in range(3):
        start = time.perf_counter()
        sum(i * i for i in range(5_000_000))
        loop.append(time.perf_counter() - start)
        start = time.perf_counter()
        for _ in range(10_000):
            th.bmm(columns, weights)
        products.append(time.perf_counter() - start)
    th.set_num_threads(threads)
    return min(loop), min(products)


def wait_all(children: list[Child]) -> list[dict]:
    """The rows of ``children``, in their order, each timed when it ended (whichever first)."""
    by_pid = {child.process.pid: child for child in children}
    rows = {}
    while by_pid:
        pid, status, usage = os.wait4(-1, 0)
        if pid in by_pid:
            rows[pid] = by_pid.pop(pid).ended(status, usage)
    return [rows[child.process.pid] for child in children]


def export_revision(revision: str, folder: Path) -> Path:
    """The source tree of git ``revision`` of this repository, written into ``folder``."""
    folder.mkdir(parents=True)
    archive = subprocess.run(
        ["git", "-C", str(ROOT), "archive", "--format=tar", revision],
        capture_output=True, check=False,
    )  # fmt: skip
    if archive.returncode != 0:
        sys.exit(f"--against {revision}: {archive.stderr.decode().strip()} (give a commit)")
    subprocess.run(["tar", "-x", "-C", str(folder)], input=archive.stdout, check=True)
    return folder


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=None,
                        help="train this many iterations instead of each preset's own")  # fmt: skip
    parser.add_argument("--no-baseline", action="store_true",
                        help=f"skip the baseline ({BASELINE})")  # fmt: skip
    parser.add_argument("--against", metavar="REV", default=None,
                        help="the baseline: the quick start as git revision REV's code trains "
                        "it, run at the same time on the other core")  # fmt: skip
    parser.add_argument("--rounds", type=int, default=2,
                        help="with --against: this many runs of the two, the cores swapped each "
                        "round; the ratio is their geometric mean")  # fmt: skip
    args = parser.parse_args()
    if args.rounds < 1:
        sys.exit(f"--rounds must be at least 1, got {args.rounds}")
    if args.against is not None and args.no_baseline:
        sys.exit("--against gives the baseline and --no-baseline drops it; give one of them")
    rows, reference = [], [reference_seconds()]
    with tempfile.TemporaryDirectory(prefix="sb3-sigma-quickstart-") as scratch:
        scratch = Path(scratch)
        if args.against is not None:
            old = export_revision(args.against, scratch / "revision")
            cores = [0, 1] if (os.cpu_count() or 1) >= 2 else [None, None]
            for round_ in range(args.rounds):  # the cores swap each round: they differ too
                this, that = cores if round_ % 2 == 0 else cores[::-1]
                children = [
                    Child(QUICK_START, QUICK_START, args.iterations,
                          scratch / f"this{round_}", core=this),
                    Child(f"{QUICK_START} at {args.against}", QUICK_START, args.iterations,
                          scratch / f"that{round_}", root=old, core=that),
                ]  # fmt: skip
                rows += wait_all(children)  # both end before anything exits
                if any(row["error"] for row in rows):
                    break
        else:
            for preset in [QUICK_START] + ([] if args.no_baseline else [BASELINE]):
                name = Path(preset).stem
                rows.append(Child(name, preset, args.iterations, scratch / name).wait())
                if rows[-1]["error"]:
                    break
    for row in rows:
        if row["error"]:
            sys.exit(row["error"])
    reference.append(reference_seconds())
    together = ", the two at once, one per core" if args.against else ""
    print(f"train.py --preset PRESET --seeds {SEEDS} (one torch thread"
          + (f", {args.iterations} iterations" if args.iterations else "")
          + together + "):")  # fmt: skip
    print("| preset | wall s | CPU s | optimal at the end | by best models | peak MB |")
    print("|---|---|---|---|---|---|")
    for row in rows:
        print(f"| {row['preset']} | {row['wall']:.1f} | {row['cpu']:.1f} | "
              f"{row['optimal']} / {row['seeds']} | {row['best']} / {row['seeds']} | "
              f"{row['peak_mb']:.0f} |")  # fmt: skip
    (loop, products), (loop_after, products_after) = reference
    print(f"machine speed (reference_seconds): a fixed Python loop {loop:.2f} s before the runs, "
          f"{loop_after:.2f} s after; 10,000 small products {products:.2f} s, then "
          f"{products_after:.2f} s")  # fmt: skip
    quick = rows[0]
    if args.against is not None:
        pairs = list(zip(rows[::2], rows[1::2], strict=True))  # (this code, REV) per round
        walls = [mine["wall"] / theirs["wall"] for mine, theirs in pairs]
        cpus = [mine["cpu"] / theirs["cpu"] for mine, theirs in pairs]
        each = ", ".join(f"{ratio:.3f}" for ratio in walls)
        print(f"this code / {args.against}'s: {geometric_mean(walls):.3f} of its wall time "
              f"(rounds: {each}), {geometric_mean(cpus):.3f} of its CPU")  # fmt: skip
        return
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
