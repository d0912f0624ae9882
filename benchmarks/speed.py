"""Speed and memory of the learners, beside the thesis's Table 5.5 (not a test).

    python benchmarks/speed.py            # thesis size: memory 20,000 per learner (about 40 min)
    python benchmarks/speed.py --quick    # memory 500, a few hundred iterations (under 3 min)
    python benchmarks/speed.py --seeds 1,10,50   # K seeds per process, torch and numba engines
    python benchmarks/speed.py --seeds 1,10,50 --engines numba --write-costs   # the sweep's costs

Every configuration runs in its own process (so its peak resident memory is its own): it trains
Dec-Tiger with the thesis's settings (small net unless stated, batch 50, learning starts 5,000,
target copies every 10,000) until the replay memory is full, then times ``--measure`` more
iterations. It reports seconds per 1000 iterations, the share of an iteration spent in gradient
steps (forward, backward and RMSprop of every learner) against everything else (rule
reconstruction, sigma, the simulator, building minibatches from the replay memory, bookkeeping),
the peak resident memory and the bytes held by the replay memory, then the target ratios. All
figures come from the same run on the same machine, so compare them with each other; the thesis
column is their machine.

With ``--seeds``, every configuration of the seed-batching targets runs once per K (each in its
own process): it trains K seeds at once until learning starts (5,000 episodes), then times
``--measure`` more iterations with each engine (``--engines``, torch and numba by default) from
that same state in the same process. It reports ms per iteration and per seed-iteration, the
ratio of the torch engine's time to each engine's, the speed-up over K = 1 measured in the same
run, the peak resident memory, and the shares of an iteration (planning, simulation, memory,
minibatch building, gradient steps, and the evaluation every 1,000 iterations, timed once and
spread over them), then the targets.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: Thesis Table 5.5, seconds per 1000 iterations, h = 1..4.
THESIS = {"idqn": [5.97, 11.87, 19.95, 28.67], "sigma": [5.86, 21.83, 105.81, 4686.02]}


def configurations(quick: bool) -> list[dict]:
    """(name, RunConfig settings) of every measured configuration."""
    runs = []
    for learner in ("idqn", "sigma"):
        for h in (1, 2, 3, 4):
            runs.append({"learner": learner, "horizon": h, "exploration": "individual-actions"})
    runs.append({"learner": "sigma-delta", "horizon": 3, "exploration": "sequenced"})
    runs.append(
        {"learner": "sigma-delta", "horizon": 3, "exploration": "sequenced", "net": "large"}
    )
    for exploration in ("individual-rules", "joint-rules"):
        runs.append({"learner": "sigma", "horizon": 4, "exploration": exploration})
    runs.append({"learner": "sigma-delta", "horizon": 4, "exploration": "sequenced"})
    for h in (3, 4, 5):
        runs.append(
            {"learner": "sigma-delta", "horizon": h, "exploration": "sequenced", "statistic": "oh"}
        )
    return runs


def label(settings: dict) -> str:
    parts = [settings["learner"], f"h={settings['horizon']}", settings["exploration"]]
    parts.append(settings.get("net", "small"))
    if settings.get("statistic", "aoh") != "aoh":
        parts.append(f"{settings['statistic']} statistic")
    return " ".join(parts)


def timed(function, clock: dict, key: str):
    """``function``, adding the seconds of every call to ``clock[key]``."""

    def wrapper(*args, **kwargs):
        start = time.perf_counter()
        try:
            return function(*args, **kwargs)
        finally:
            clock[key] += time.perf_counter() - start

    return wrapper


def measure(settings: dict, buffer_size: int, learning_starts: int, iterations: int) -> dict:
    """Run in the child process: fill the memory while training, then time ``iterations``."""
    from sb3_sigma.learning.config import RunConfig
    from sb3_sigma.learning.dqn import NextStepDQN
    from sb3_sigma.learning.replay import LearnerReplayBuffer
    from sb3_sigma.learning.trainer import Trainer

    clock = {"train": 0.0, "sample": 0.0}

    NextStepDQN.train = timed(NextStepDQN.train, clock, "train")
    LearnerReplayBuffer.sample = timed(LearnerReplayBuffer.sample, clock, "sample")
    LearnerReplayBuffer.sample_sparse = timed(LearnerReplayBuffer.sample_sparse, clock, "sample")
    config = RunConfig(
        **{"net": "small", **settings},
        buffer_size=buffer_size,
        learning_starts=learning_starts,
        progress=False,
    )
    with tempfile.TemporaryDirectory() as folder:
        trainer = Trainer(config, Path(folder))
        while trainer.memory.size < buffer_size:
            trainer.run_iteration()
        clock.update(train=0.0, sample=0.0)
        start = time.perf_counter()
        for _ in range(iterations):
            trainer.run_iteration()
        total = time.perf_counter() - start
    gradient = clock["train"] - clock["sample"]
    return {
        "label": label(settings),
        **settings,
        "seconds_per_1000": 1000 * total / iterations,
        "gradient_share": gradient / total,
        "replay_share": clock["sample"] / total,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "memory_mb": trainer.memory.nbytes / 2**20,
        "buffer_size": buffer_size,
    }


#: The configurations of the seed-batching targets (Dec-Tiger h=3) and their ms per seed-iteration
#: target at K = 50; then the memory targets at h=4, K = 10.
SEEDED = [
    ({"learner": "idqn", "horizon": 3, "exploration": "individual-actions"}, 0.1),
    ({"learner": "sigma", "horizon": 3, "exploration": "individual-rules"}, 0.1),
    ({"learner": "sigma-delta", "horizon": 3, "exploration": "sequenced"}, 0.1),
    ({"learner": "sigma-delta", "horizon": 3, "exploration": "sequenced", "net": "large"}, 0.5),
    ({"learner": "sigma", "horizon": 3, "exploration": "individual-actions"}, 0.5),
]
SEEDED_MEMORY = [
    {"learner": "sigma-delta", "horizon": 4, "exploration": "sequenced"},
    {"learner": "sigma-delta", "horizon": 4, "exploration": "sequenced", "statistic": "oh"},
]
#: The configurations of the thesis tables (chapters 6 to 9), whose costs ``--write-costs``
#: measures for ``sb3-sigma sweep --hours-per-process``.
TABLES = [
    {"learner": learner, "horizon": 3, "exploration": exploration, "net": net}
    for learner, exploration in (
        ("idqn", "individual-actions"),
        ("sigma", "individual-actions"),
        ("sigma", "individual-rules"),
        ("idqn", "joint-rules"),
        ("sigma", "joint-rules"),
        ("sigma-delta", "sequenced"),
    )  # fmt: skip
    for net in ("small", "large")
]
SHARES = ("planning", "simulation", "memory", "minibatches", "gradient steps", "evaluation")


def measure_seeds(
    settings: dict, n_seeds: int, learning_starts: int, iterations: int, engines: list[str]
) -> list[dict]:
    """Run in the child process: K seeds at once until learning starts, then, for each of
    ``engines`` from that same state (a checkpoint of it loaded into a trainer of that engine),
    time ``iterations`` and one evaluation. The engines' timed blocks alternate in
    ``ENGINE_ROUNDS`` rounds, so that a change of the machine's load meets both alike."""
    from sb3_sigma.learning import trainer as trainer_module
    from sb3_sigma.learning.config import RunConfig
    from sb3_sigma.learning.dqn import NextStepDQN
    from sb3_sigma.learning.replay import EpisodeMemory, LearnerReplayBuffer
    from sb3_sigma.learning.trainer import Trainer

    names = ("planning", "simulation", "memory", "minibatches", "inputs", "train")
    clock = dict.fromkeys(names, 0.0)

    trainer_module.plan_episode = timed(trainer_module.plan_episode, clock, "planning")
    Trainer._simulate = timed(Trainer._simulate, clock, "simulation")
    EpisodeMemory.add = timed(EpisodeMemory.add, clock, "memory")
    # the numba engine builds its minibatches with EpisodeMemory's row_inputs itself
    EpisodeMemory.sparse_inputs = timed(EpisodeMemory.sparse_inputs, clock, "inputs")
    EpisodeMemory.inputs = timed(EpisodeMemory.inputs, clock, "inputs")
    EpisodeMemory.row_inputs = timed(EpisodeMemory.row_inputs, clock, "inputs")
    buffer = LearnerReplayBuffer
    buffer.sample = timed(buffer.sample, clock, "minibatches")
    buffer.sample_sparse = timed(buffer.sample_sparse, clock, "minibatches")
    NextStepDQN.train = timed(NextStepDQN.train, clock, "train")
    base = RunConfig(
        **{"net": "small", **settings}, buffer_size=20_000, learning_starts=learning_starts,
        progress=False,
    )  # fmt: skip
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        filled = Trainer(base, Path(folder) / "fill", seeds=range(n_seeds))
        while filled.memory.size < learning_starts:
            filled.run_iteration()
        state = filled.state_dict()
        del filled
        trainers, sums, first = {}, {}, {}
        for engine in engines:
            config = dataclasses.replace(base, engine=engine)
            trainer = Trainer(config, Path(folder) / engine, seeds=range(n_seeds))
            trainer.load_state_dict(copy.deepcopy(state))  # as a checkpoint: its own copy
            start = time.perf_counter()
            trainer.run_iteration()  # the first learning iteration: numba loads its kernels
            first[engine] = time.perf_counter() - start
            trainers[engine], sums[engine] = trainer, dict.fromkeys((*names, "total"), 0.0)
        rounds = min(ENGINE_ROUNDS, iterations)
        for r in range(rounds):
            for engine, trainer in trainers.items():
                clock.update(dict.fromkeys(clock, 0.0))
                block = iterations // rounds + (r < iterations % rounds)
                start = time.perf_counter()
                for _ in range(block):
                    trainer.run_iteration()
                sums[engine]["total"] += time.perf_counter() - start
                for name in names:
                    sums[engine][name] += clock[name]
        for engine, trainer in trainers.items():
            start = time.perf_counter()
            trainer.evaluate(base.eval_episodes)
            evaluation = (time.perf_counter() - start) * iterations / base.eval_interval
            spent = sums[engine]
            total = spent["total"] + evaluation
            minibatches = spent["minibatches"] if engine == "torch" else spent["inputs"]
            parts = {
                "planning": spent["planning"],
                "simulation": spent["simulation"],
                "memory": spent["memory"],
                "minibatches": minibatches,
                "gradient steps": spent["train"] - minibatches,
                "evaluation": evaluation,
            }
            rows.append({
                "label": label(settings),
                **settings,
                "seeds": n_seeds,
                "engine": engine,
                "first_iteration_s": first[engine],
                "ms_per_seed_iteration": 1000 * total / (iterations * n_seeds),
                "ms_per_iteration": 1000 * total / iterations,
                "shares": {name: value / total for name, value in parts.items()},
                "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            })  # fmt: skip
    return rows


#: Alternating timed blocks per engine in :func:`measure_seeds`.
ENGINE_ROUNDS = 4


def print_seed_report(rows: list[dict], args: argparse.Namespace) -> None:
    print(f"\nDec-Tiger, K seeds per process, learning starts {args.learning_starts}, memory "
          f"20,000, {args.measure} timed iterations, torch threads 1\n")  # fmt: skip
    print("| configuration | K | engine | ms / iteration | ms / seed-iteration | torch / this "
          "engine | speed-up over K = 1 | peak RSS MB | " + " | ".join(SHARES) + " |")  # fmt: skip
    print("|" + "---|" * (8 + len(SHARES)))
    ok = [row for row in rows if "error" not in row]
    alone = {(row["label"], row["engine"]): row for row in ok if row.get("seeds") == 1}
    torch = {(row["label"], row["seeds"]): row for row in ok if row["engine"] == "torch"}
    for row in rows:
        if "error" in row:
            print(f"| {row['label']} | {row['seeds']} | | failed: "
                  f"{row['error'].splitlines()[-1]} |")  # fmt: skip
            continue
        base = alone.get((row["label"], row["engine"]))
        speedup = (
            f"{base['ms_per_seed_iteration'] / row['ms_per_seed_iteration']:.1f}" if base else ""
        )
        baseline = torch.get((row["label"], row["seeds"]))
        ratio = f"{baseline['ms_per_iteration'] / row['ms_per_iteration']:.2f}" if baseline else ""
        shares = " | ".join(f"{row['shares'][name]:.0%}" for name in SHARES)
        print(
            f"| {row['label']} | {row['seeds']} | {row['engine']} | "
            f"{row['ms_per_iteration']:.2f} | {row['ms_per_seed_iteration']:.3f} | {ratio} | "
            f"{speedup} | {row['peak_rss_mb']:.0f} | {shares} |"
        )
    print("\nTargets (seeds per process):")
    largest = max(args.seeds)
    for settings, target in SEEDED:
        row = next((r for r in rows if r["label"] == label(settings) and r["seeds"] == largest
                    and "error" not in r and r["engine"] == args.engines[-1]), None)  # fmt: skip
        if row is not None:
            hours = row["ms_per_seed_iteration"] * 50 * 1_000_000 / 3.6e6
            print(
                f"- {row['label']}, K = {largest}, {row['engine']}: "
                f"{row['ms_per_seed_iteration']:.3f} ms per "
                f"seed-iteration (target <= {target}); one table row (50 seeds x 1,000,000 "
                f"iterations) {hours:.1f} h on one core; peak {row['peak_rss_mb'] / 1024:.2f} GB "
                "(target <= 8)"
            )
    ones = {
        r["label"]: r
        for r in rows
        if r["seeds"] == 1 and "error" not in r and r["engine"] == args.engines[-1]
    }
    idqn, sigma = (ones.get(label(settings)) for settings, _ in (SEEDED[0], SEEDED[4]))
    if idqn and sigma:
        ratio = sigma["ms_per_iteration"] / idqn["ms_per_iteration"]
        print(f"- K = 1: sigma-DQN / i-DQN per iteration at h=3 (individual actions): {ratio:.2f} "
              "(target <= 1.3)")  # fmt: skip
    for row in rows:
        if row.get("horizon") == 4 and "error" not in row and row["engine"] == args.engines[-1]:
            print(f"- {row['label']}, K = {row['seeds']}: peak {row['peak_rss_mb'] / 1024:.2f} GB "
                  "(target <= 8)")  # fmt: skip


def run_seeded(args: argparse.Namespace) -> list[dict]:
    if args.write_costs:
        jobs = [(settings, k) for settings in TABLES for k in args.seeds]
    else:
        jobs = [(settings, k) for settings, _ in SEEDED for k in args.seeds]
        jobs += [(settings, 10) for settings in SEEDED_MEMORY]
    if args.only_seeded:
        jobs = [(settings, k) for settings, k in jobs if settings.get("horizon") == 3]
    rows = []
    for settings, k in jobs:
        if args.only and args.only not in label(settings):
            continue
        start = time.time()
        command = [sys.executable, __file__, "--child", json.dumps(settings), "--child-seeds",
                   str(k), "--learning-starts", str(args.learning_starts), "--measure",
                   str(args.measure), "--engines", ",".join(args.engines)]  # fmt: skip
        result = subprocess.run(command, capture_output=True, text=True, cwd=ROOT)
        if result.returncode != 0:
            rows.append({"label": label(settings), **settings, "seeds": k, "engine": "",
                         "error": result.stderr.strip()[-500:]})  # fmt: skip
        else:
            rows += json.loads(result.stdout.strip().splitlines()[-1])
        print(f"{label(settings)}, K = {k}: done in {time.time() - start:.0f} s", file=sys.stderr,
              flush=True)  # fmt: skip
    return rows


def run_child(settings: dict, args: argparse.Namespace) -> dict:
    command = [sys.executable, __file__, "--child", json.dumps(settings)]
    command += [
        "--buffer-size",
        str(args.buffer_size),
        "--learning-starts",
        str(args.learning_starts),
    ]
    command += ["--measure", str(args.measure)]
    result = subprocess.run(command, capture_output=True, text=True, cwd=ROOT)
    if result.returncode != 0:
        return {"label": label(settings), **settings, "error": result.stderr.strip()[-500:]}
    return json.loads(result.stdout.strip().splitlines()[-1])


def print_report(rows: list[dict], args: argparse.Namespace) -> None:
    size = "thesis size" if args.buffer_size == 20_000 else "QUICK, not thesis size"
    print(f"\nDec-Tiger, memory {args.buffer_size} per learner ({size}), {args.measure} timed "
          f"iterations after the memory filled, torch threads 1\n")  # fmt: skip
    columns = ["configuration", "s / 1000 it", "thesis", "gradient steps", "replay", "other"]
    print("| " + " | ".join([*columns, "peak RSS MB", "memory MB"]) + " |")
    print("|" + "---|" * 8)
    for row in rows:
        if "error" in row:
            print(f"| {row['label']} | failed: {row['error'].splitlines()[-1]} |")
            continue
        thesis = ""
        if row["exploration"] == "individual-actions" and row["learner"] in THESIS:
            thesis = f"{THESIS[row['learner']][row['horizon'] - 1]:.2f}"
        other = 1 - row["gradient_share"] - row["replay_share"]
        print(
            f"| {row['label']} | {row['seconds_per_1000']:.2f} | {thesis} | "
            f"{row['gradient_share']:.0%} | {row['replay_share']:.0%} | {other:.0%} | "
            f"{row['peak_rss_mb']:.0f} | {row['memory_mb']:.1f} |"
        )

    def find(**match):
        for row in rows:
            if "error" not in row and all(row.get(k, d) == v for k, v, d in _with_defaults(match)):
                return row
        return None

    print("\nTargets (thesis size):")
    idqn3 = find(learner="idqn", horizon=3, exploration="individual-actions")
    sigma3 = find(learner="sigma", horizon=3, exploration="individual-actions")
    if idqn3 and sigma3:
        ratio = sigma3["seconds_per_1000"] / idqn3["seconds_per_1000"]
        print(f"- sigma-DQN / i-DQN per iteration at h=3: {ratio:.2f} (target <= 1.3; thesis 5.30)")
    for row in (r for r in rows if r.get("horizon") == 3 and "error" not in r):
        outside = 1 - row["gradient_share"]
        print(f"- outside gradient steps, {row['label']}: {outside:.0%} (target <= 33%)")
    for row in (r for r in rows if r.get("horizon") == 4 and r.get("learner") != "idqn"):
        if "error" in row:
            continue
        print(
            f"- {row['label']}: {row['seconds_per_1000']:.1f} s / 1000 it (target <= 60), "
            f"peak {row['peak_rss_mb'] / 1024:.2f} GB (target <= 4)"
        )
    for row in (r for r in rows if r.get("horizon") == 3 and "error" not in r):
        print(f"- peak memory, {row['label']}: {row['peak_rss_mb'] / 1024:.2f} GB (target <= 1.5)")
    h5 = [r for r in rows if r.get("horizon") == 5 and "error" not in r]
    for row in h5:
        print(f"- {row['label']}: {row['seconds_per_1000']:.1f} s / 1000 it, "
              f"peak {row['peak_rss_mb'] / 1024:.2f} GB (target <= 8)")  # fmt: skip


def machine_words() -> str:
    """The CPU's model name and the number of cores, from ``/proc/cpuinfo`` where it exists."""
    model = platform.processor() or platform.machine()
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        names = [line.split(":", 1)[1].strip() for line in cpuinfo.read_text().splitlines()
                 if line.startswith("model name")]  # fmt: skip
        model = names[0] if names else model
    return f"{model}, {os.cpu_count()} cores, one torch thread per process"


def write_costs(rows: list[dict], machine: str) -> None:
    """The measured costs of ``rows`` into the package's costs file."""
    from sb3_sigma.experiments.sweep.costs import COSTS_FILE, costs_text

    COSTS_FILE.write_text(costs_text(rows, time.strftime("%Y-%m-%d"), machine))
    print(f"\nwrote {COSTS_FILE.relative_to(ROOT)}")


def _with_defaults(match: dict):
    defaults = {"net": "small", "statistic": "aoh"}
    for key, value in match.items():
        yield key, value, defaults.get(key)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="memory 500, 100 timed iterations")
    parser.add_argument("--buffer-size", type=int, default=None)
    parser.add_argument("--learning-starts", type=int, default=None)
    parser.add_argument("--measure", type=int, default=None, help="timed iterations")
    parser.add_argument("--only", default=None, help="run configurations whose label has this")
    parser.add_argument("--json", dest="json_out", default=None, help="also write rows here")
    parser.add_argument("--seeds", default=None, help="K seeds per process to time, e.g. 1,10,50")
    parser.add_argument(
        "--engines", default="torch,numba", help="with --seeds: the engines to time, each from "
        "the same state in the same process (the first is the baseline of the ratio column)",
    )  # fmt: skip
    parser.add_argument(
        "--only-seeded", action="store_true", help="with --seeds: skip the h=4 memory rows"
    )
    parser.add_argument(
        "--write-costs", action="store_true", help="with --seeds: time the configurations of "
        "the thesis tables and write their costs for sb3-sigma sweep --hours-per-process "
        "(sb3_sigma/experiments/sweep/costs.toml)",
    )  # fmt: skip
    parser.add_argument(
        "--machine", default=None, help="with --write-costs: the machine in words (default: "
        "the CPU's model name and core count)",
    )  # fmt: skip
    parser.add_argument("--child", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--child-seeds", type=int, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    args.buffer_size = args.buffer_size or (500 if args.quick else 20_000)
    args.learning_starts = args.learning_starts or (100 if args.quick else 5_000)
    args.measure = args.measure or (100 if args.quick else 1_000)
    if args.child is not None and args.child_seeds is not None:
        settings = json.loads(args.child)
        engines = args.engines.split(",")
        row = measure_seeds(settings, args.child_seeds, args.learning_starts, args.measure, engines)
        print(json.dumps(row))
        return 0
    if args.seeds is not None:
        args.seeds = [int(k) for k in args.seeds.split(",")]
        args.engines = args.engines.split(",")
        rows = run_seeded(args)
        print_seed_report(rows, args)
        if args.json_out:
            Path(args.json_out).write_text(json.dumps(rows, indent=2) + "\n")
        if args.write_costs:
            write_costs(rows, args.machine or machine_words())
        return 0
    if args.child is not None:
        settings = json.loads(args.child)
        print(json.dumps(measure(settings, args.buffer_size, args.learning_starts, args.measure)))
        return 0
    rows = []
    for settings in configurations(args.quick):
        if args.only and args.only not in label(settings):
            continue
        start = time.time()
        rows.append(run_child(settings, args))
        print(
            f"{label(settings)}: done in {time.time() - start:.0f} s", file=sys.stderr, flush=True
        )
    print_report(rows, args)
    if args.json_out:
        Path(args.json_out).write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    raise SystemExit(main())
