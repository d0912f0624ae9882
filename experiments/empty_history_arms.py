"""Where Table 6.1's small i-DQN runs are after 50,000 iterations, per reading of the thesis's
settings: how many sit at the -19 equilibrium, at always-listen (-6), at the optimum and
elsewhere, and the Fisher exact p of the -19 count against the committed row's.

    python experiments/empty_history_arms.py > experiments/results/empty-history/arms.md

It reads the committed exports: ``experiments/results/table6.1`` (the row at 1,000,000
iterations, whose evaluation at iteration 50,000 is the baseline), ``empty-history`` (one
configuration per reading, seeds 0-49) and ``empty-history-baseline`` (the row's settings on
seeds 50-99), and prints two Markdown tables: the arms, and the committed row's runs split by
the actions its two t = 0 learners start greedy on (rebuilt from the seeds, no training).
"""

from __future__ import annotations

import csv
import gzip
import json
from collections import Counter
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import torch as th

from sb3_sigma.core.problems import load_problem
from sb3_sigma.experiments.report import fisher_p_value
from sb3_sigma.learning.config import RunConfig
from sb3_sigma.learning.learners import build_learners, build_views, layouts_of, new_memory

RESULTS = Path(__file__).resolve().parent / "results"
#: The iteration the arms are compared at.
ITERATION = 50_000
#: Dec-Tiger h = 3's exact values that the runs end at, by name.
ENDS = {"optimal": 5.190812, "-19": -19.0, "-6": -6.0}


def value_at(run_dir: Path, iteration: int = ITERATION) -> float:
    """The exact value of a run's greedy policy at the evaluation of ``iteration``."""
    with gzip.open(run_dir / "eval.csv.gz", "rt") as rows:
        for row in csv.DictReader(rows):
            if int(row["iteration"]) == iteration:
                return float(row["exact_value"])
    raise ValueError(f"{run_dir} has no evaluation at iteration {iteration}")


def end_of(value: float) -> str:
    """The name of the end a value is (``ENDS``), or ``elsewhere``."""
    for name, end in ENDS.items():
        if abs(value - end) < 1e-4:
            return name
    return "elsewhere"


def runs_of(export: Path, configuration: str) -> list[Path]:
    """The run folders of one configuration of an export, by seed."""
    runs = [path for path in export.glob(f"{configuration}-s*") if path.is_dir()]
    return sorted(runs, key=lambda path: int(path.name.rsplit("-s", 1)[1]))


def count_ends(runs: Iterable[Path]) -> Counter:
    return Counter(end_of(value_at(run)) for run in runs)


def arms(results: Path = RESULTS) -> list[tuple[str, str, Counter]]:
    """(arm, seeds, ends) of the baseline and of every configuration of ``empty-history``."""
    committed = "committed row (one, torch)"
    rows = [(committed, "0-49", count_ends(runs_of(results / "table6.1", "small-idqn")))]
    baseline = results / "empty-history-baseline"
    if baseline.is_dir():
        rows.append((committed, "50-99", count_ends(runs_of(baseline, "baseline"))))
    export = results / "empty-history"
    if export.is_dir():
        manifest = json.loads((export / "sweep.json").read_text())
        names = [configuration["name"] for configuration in manifest["configurations"]]
        rows += [(name, "0-49", count_ends(runs_of(export, name))) for name in names]
    return rows


def markdown(rows: list[tuple[str, str, Counter]]) -> str:
    """The table: runs per end, and p of the -19 count against the first row's (Fisher)."""
    base = rows[0][2]
    n_base = sum(base.values())
    lines = [
        "| arm | seeds | at -19 | at -6 | optimal | elsewhere | p (-19, against seeds 0-49) |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    for i, (name, seeds, ends) in enumerate(rows):
        n = sum(ends.values())
        p = "" if i == 0 else f"{fisher_p_value(ends['-19'], n, base['-19'], n_base):.2g}"
        cells = [ends[key] for key in ("-19", "-6", "optimal", "elsewhere")]
        lines.append(f"| {name} | {seeds} | " + " | ".join(map(str, cells)) + f" | {p} |")
    return "\n".join(lines)


def first_greedy_actions(seeds: list[int]) -> np.ndarray:
    """The action each agent's t = 0 i-DQN learner starts greedy on, ``[len(seeds), 2]``, as
    Table 6.1's small i-DQN row builds its networks (a constant input 1, torch's initialisation;
    ``sb3_sigma.learning.learners.build_learners``)."""
    config = RunConfig(learner="idqn", net="small", exploration="individual-actions").validate()
    problem = load_problem(config.problem)
    views = build_views(problem, config)
    memory = new_memory(problem, config, layouts_of(views), n_seeds=len(seeds))
    learners = build_learners(views, config, memory, seeds=seeds)
    actions = []
    for agent in range(problem.n_agents):
        inputs = th.from_numpy(views[agent][0].layout.history_table).expand(len(seeds), 1, 1)
        with th.no_grad():
            actions.append(learners[agent][0].policy.q_net(inputs).numpy()[:, 0].argmax(axis=1))
    return np.stack(actions, axis=1)


def start_table(results: Path = RESULTS) -> str:
    """The committed row's runs at -19 after 50,000 iterations, by whether its two t = 0 learners
    start greedy on one listen and one open (listen is action 0), with Fisher's p."""
    runs = runs_of(results / "table6.1", "small-idqn")
    baseline = results / "empty-history-baseline"
    if baseline.is_dir():
        runs += runs_of(baseline, "baseline")
    seeds = [int(run.name.rsplit("-s", 1)[1]) for run in runs]
    listens = first_greedy_actions(seeds) == 0
    split = listens[:, 0] != listens[:, 1]
    trapped = np.array([end_of(value_at(run)) == "-19" for run in runs])
    counts = [(int((trapped & group).sum()), int(group.sum())) for group in (split, ~split)]
    p = fisher_p_value(*counts[0], *counts[1])
    return "\n".join([
        f"| t = 0 learners start greedy on | seeds {min(seeds)}-{max(seeds)} | at -19 |",
        "|---|---:|---:|",
        f"| one listen, one open | {counts[0][1]} | {counts[0][0]} |",
        f"| both listen or both open | {counts[1][1]} | {counts[1][0]} |",
        f"| Fisher p | | {p:.2g} |",
    ])  # fmt: skip


def main() -> None:
    print(markdown(arms()))
    print()
    print(start_table())


if __name__ == "__main__":
    main()
