"""Restarts (``train.py --restarts M``): M trainings of a seed, the best by exact value kept."""

import dataclasses
import json
import zipfile
from pathlib import Path

import pytest
import torch as th
from test_scripts import assert_one_line_error, run

from sb3_sigma.errors import ConfigError, DivergedError
from sb3_sigma.experiments.report import Row, RunRecord
from sb3_sigma.experiments.tune import parse_fixed
from sb3_sigma.learning.config import RunConfig
from sb3_sigma.learning.restarts import choose_restart, restart_seeds
from sb3_sigma.learning.runs import RunFolder
from sb3_sigma.learning.trainer import Trainer


def small(**overrides) -> RunConfig:
    settings = dict(
        horizon=3, iterations=60, buffer_size=600, learning_starts=20, batch_size=16,
        target_update_interval=10, eval_interval=20, eval_episodes=20, final_eval_episodes=50,
        progress=False, learning_rate=0.01, net="small", epsilon=0.3,
    )  # fmt: skip
    settings.update(overrides)
    return RunConfig(**settings)


def networks(folder: RunFolder) -> dict[str, bytes]:
    """Every network's parameters (the .pth entries of each zip) of models/ and best_models/."""
    entries = {}
    for zipped in sorted([*folder.models.glob("*.zip"), *folder.best_models.glob("*.zip")]):
        with zipfile.ZipFile(zipped) as archive:
            for name in archive.namelist():
                if name.endswith(".pth"):
                    entries[f"{zipped.parent.name}/{zipped.name}/{name}"] = archive.read(name)
    return entries


def test_restart_seeds_and_the_choice():
    assert restart_seeds(7, 3) == [7, 100_007, 200_007]
    assert restart_seeds(7, 1) == [7]
    finished = [{"status": "finished", "exact_value": value} for value in (1.0, 5.0, 5.0 + 1e-12)]
    assert choose_restart(finished) == 1  # the first of values equal to float noise
    assert choose_restart([*finished, {"status": "finished", "exact_value": 5.1}]) == 3
    diverged = {"status": "diverged"}
    assert choose_restart([diverged, None, finished[0]]) == 2
    assert choose_restart([diverged, diverged]) is None


@pytest.mark.slow
def test_the_run_is_its_best_restart_and_each_restart_is_its_seed_alone(tmp_path):
    """Seeds 4 and 5, 3 restarts each: every seed's run folder holds the models and results of
    its restart with the highest final exact value; restart 1 of seed 5 trained the networks
    of seed 100,005 trained alone, bit for bit."""
    trainer = Trainer.create(small(log_dir=str(tmp_path), name="g", restarts=3), ["t"], [4, 5])
    results = trainer.train()
    assert [r["run"] for r in results] == ["g-s4", "g-s5"]
    assert trainer.folder.name == "g-seeds4-5" and trainer.seeds == [
        4,
        100_004,
        200_004,
        5,
        100_005,
        200_005,
    ]
    for j, folder in enumerate(trainer.seed_runs):
        restarts = [RunFolder(folder.path / "restarts" / f"r{r}") for r in range(3)]
        values = [restart.read_results()["exact_value"] for restart in restarts]
        record = folder.read_results()["restarts"]
        assert record["exact_values"] == values and record["seeds"] == trainer.seeds[3 * j :][:3]
        chosen = record["chosen"]
        assert values[chosen] == max(values) and values.index(max(values)) == chosen
        assert networks(folder) == networks(restarts[chosen]) and networks(folder)
        own = restarts[chosen].read_results()
        assert {**own, "run": folder.name, "restarts": record} == folder.read_results()
        assert json.loads(folder.config.read_text())["restarts"] == 3
        assert json.loads(restarts[1].config.read_text())["seed"] == trainer.seeds[3 * j + 1]
    alone = Trainer.create(small(log_dir=str(tmp_path), name="alone", seed=100_005), ["t"])
    (expected,) = alone.train()
    restart = RunFolder(tmp_path / "g-s5" / "restarts" / "r1")
    assert networks(alone.folder) == networks(restart)
    value = restart.read_results()["exact_value"]  # batched evaluations sum in another order
    assert value == pytest.approx(expected["exact_value"], rel=1e-12)


@pytest.mark.slow
def test_an_interrupted_run_with_restarts_resumes_to_the_same_choice(tmp_path):
    whole = Trainer.create(small(log_dir=str(tmp_path / "a"), restarts=2, seed=1), ["t"])
    whole.train()

    def interrupt(trainer, _):
        if trainer.iteration == 40:
            raise KeyboardInterrupt

    config = small(log_dir=str(tmp_path / "b"), restarts=2, seed=1, checkpoint_interval=10)
    cut = Trainer.create(dataclasses.replace(config, name="one"), ["t"])
    assert (cut.folder.name, cut.seed_runs[0].name) == ("one-restarts", "one")
    with pytest.raises(KeyboardInterrupt):
        cut.train(on_evaluation=interrupt)
    assert not cut.seed_runs[0].results.exists()
    resumed = Trainer.resume(cut.folder.path)
    assert resumed.iteration == 30
    (result,) = resumed.train()
    (expected,) = [whole.seed_runs[0].read_results()]
    for key in ("exact_value", "mean_reward", "optimal", "restarts"):
        assert result[key] == expected[key], key
    assert networks(resumed.seed_runs[0]) == networks(whole.seed_runs[0])


def test_a_seed_whose_restarts_all_diverged_reports_it(tmp_path):
    """Seed 0's two restarts diverge at once, seed 1's go on: seed 0's run records the
    divergence, seed 1's run is its best restart."""
    trainer = Trainer.create(small(log_dir=str(tmp_path), name="d", restarts=2), ["t"], [0, 1])
    with th.no_grad():
        for k in (0, 1):
            trainer.learners[1][2].q_net.layers[0].weight[k] = float("nan")
    with pytest.raises(DivergedError, match="2 of 4 seeds diverged"):
        trainer.train()
    first, second = (run.read_results() for run in trainer.seed_runs)
    assert first["status"] == "diverged" and first["restarts"]["chosen"] is None
    assert first["restarts"]["status"] == ["diverged", "diverged"]
    assert second["status"] == "finished" and second["restarts"]["status"] == ["finished"] * 2


def test_restarts_are_refused_where_they_cannot_work():
    with pytest.raises(ConfigError, match="at most 40"):
        RunConfig(restarts=41).validate()
    with pytest.raises(ConfigError, match="--seed must be at least 0 and at most"):
        RunConfig(seed=4_000_001).validate()  # the learners' seeds (s * 1000 + ...) < 2**32
    with pytest.raises(ConfigError, match="choose seeds below 100,000"):
        Trainer(small(restarts=2), "unused", seeds=[0, 100_000])
    with pytest.raises(ConfigError, match="tune without it"):
        parse_fixed(["restarts=4"])
    assert parse_fixed(["restarts=1"]) == {"restarts": 1}


@pytest.mark.slow
def test_train_py_with_restarts_prints_the_chosen_runs_and_evaluate_reads_them(tmp_path):
    args = ["--net", "small", "--iterations", "30", "--learning-starts", "20",
            "--buffer-size", "100", "--batch-size", "8", "--eval-interval", "15",
            "--final-eval-episodes", "20", "--log-dir", str(tmp_path), "--name", "q",
            "--no-progress"]  # fmt: skip
    done = run("train.py", "--seeds", "0-1", "--restarts", "2", *args, cwd=tmp_path)
    lines = done.stdout.strip().splitlines()
    assert [line.split(":")[0] for line in lines[:2]] == [str(tmp_path / f"q-s{s}") for s in (0, 1)]
    assert "restart" in lines[0] and lines[2].startswith(f"{tmp_path / 'q-seeds0-1'}: 2 seeds")
    run("evaluate.py", tmp_path / "q-s1", "--episodes", "10", cwd=tmp_path)
    refused = run("train.py", "--seed", "3", "--restarts", "0", *args, cwd=tmp_path, check=False)
    assert_one_line_error(refused, "--restarts")


def test_a_report_counts_every_restart_in_a_run_s_cost():
    """A run of 4 restarts in a process of 8 trainings that took 80 s cost 4 x 10 core-seconds;
    a run without restarts in a process of 2 seeds that took 30 s, 15."""
    restarts = {"wall_seconds": 80.0, "seeds_in_process": 8, "restarts": {"seeds": [0, 1, 2, 3]}}
    plain = {"wall_seconds": 30.0, "seeds_in_process": 2}
    runs = [
        RunRecord(f"a-s{seed}", "a", None, seed, Path("."), "finished", results)
        for seed, results in enumerate((restarts, plain))
    ]
    assert Row("a", "configuration", runs[:1], None).core_seconds() == 40.0
    assert Row("a", "configuration", runs, None).core_seconds() == 27.5
