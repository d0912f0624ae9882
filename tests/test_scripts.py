"""train.py and evaluate.py end to end, as subprocesses, on tiny budgets."""

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TINY = [
    "--horizon", "3", "--iterations", "300", "--learning-starts", "100", "--buffer-size", "500",
    "--target-update-interval", "100", "--eval-interval", "100", "--eval-episodes", "20",
    "--final-eval-episodes", "200", "--no-progress",
]  # fmt: skip


def run(script: str, *args, cwd: Path, check: bool = True) -> subprocess.CompletedProcess:
    result = subprocess.run(
        [sys.executable, str(ROOT / script), *map(str, args)],
        cwd=cwd, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    if check:
        assert result.returncode == 0, result.stderr
    return result


def assert_one_line_error(result: subprocess.CompletedProcess, *fragments: str) -> None:
    assert result.returncode == 2
    assert "Traceback" not in result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    for fragment in fragments:
        assert fragment in lines[0]


def tree_digest(folder: Path) -> str:
    digest = hashlib.sha256()
    for path in sorted(folder.rglob("*")):
        if path.is_file():
            digest.update(path.name.encode() + path.read_bytes())
    return digest.hexdigest()


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    cwd = tmp_path_factory.mktemp("work")
    result = run("train.py", *TINY, "--name", "tiny", "--seed", "4", cwd=cwd)
    return cwd, cwd / "runs" / "tiny", result


@pytest.mark.slow
def test_train_writes_a_complete_run_folder(finished_run):
    cwd, run_dir, result = finished_run
    assert "final mean reward" in result.stdout.strip().splitlines()[-1]
    config = json.loads((run_dir / "config.json").read_text())
    assert config["learner"] == "sigma-delta" and config["exploration"] == "sequenced"
    assert config["net"] == "large" and config["iterations"] == 300 and config["seed"] == 4
    assert "--name tiny" in (run_dir / "command.txt").read_text()
    assert list((run_dir / "tb").glob("events.out.tfevents.*"))
    assert sorted(p.name for p in (run_dir / "models").iterdir()) == [
        f"agent{i}_t{t}.zip" for i in range(2) for t in range(3)
    ]
    results = json.loads((run_dir / "results.json").read_text())
    for key in ("mean_reward", "exact_value", "optimal", "equilibrium", "wall_seconds"):
        assert key in results
    assert results["iterations"] == 300 and results["final_episodes"] == 200
    assert results["thesis_budget"] is False


@pytest.mark.slow
def test_tensorboard_has_the_monitoring_scalars(finished_run):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    _, run_dir, _ = finished_run
    events = EventAccumulator(str(run_dir / "tb"))
    events.Reload()
    tags = set(events.Tags()["scalars"])
    expected = {"eval/mean_reward", "eval/exact_value", "eval/optimal", "eval/equilibrium"}
    assert expected | {"time/iterations_per_second", "loss/agent0_t0", "loss/agent1_t2"} <= tags
    assert [e.step for e in events.Scalars("eval/exact_value")] == [100, 200, 300]


@pytest.mark.slow
def test_evaluate_reports_the_saved_policy(finished_run):
    cwd, run_dir, _ = finished_run
    results = json.loads((run_dir / "results.json").read_text())
    payload = json.loads(run("evaluate.py", run_dir, "--episodes", "500", "--json", cwd=cwd).stdout)
    assert payload["exact_value"] == pytest.approx(results["exact_value"], abs=1e-9)
    assert payload["optimal"] == results["optimal"]
    assert payload["equilibrium"] == results["equilibrium"]
    assert payload["episodes"] == 500 and "mean_reward" in payload
    assert payload["policy"]["agent_0"][0].startswith("t=0: ")
    again = json.loads(run("evaluate.py", run_dir, "--episodes", "500", "--json", cwd=cwd).stdout)
    assert again["mean_reward"] == payload["mean_reward"]  # seeded
    text = run("evaluate.py", run_dir, "--episodes", "100", cwd=cwd).stdout
    assert "exact value:" in text and "equilibrium:" in text and "agent 1:" in text


@pytest.mark.slow
def test_best_models_are_those_of_the_evaluation_of_highest_exact_value(finished_run):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    cwd, run_dir, result = finished_run
    results = json.loads((run_dir / "results.json").read_text())
    best = results["best"]
    assert sorted(p.name for p in (run_dir / "best_models").iterdir()) == sorted(
        p.name for p in (run_dir / "models").iterdir()
    )
    events = EventAccumulator(str(run_dir / "tb"))
    events.Reload()
    curve = {e.step: e.value for e in events.Scalars("eval/exact_value")}  # float32
    first_best = min(step for step, value in curve.items() if value == max(curve.values()))
    assert best["iteration"] == first_best
    assert best["exact_value"] == pytest.approx(curve[first_best], rel=1e-6)
    assert best["exact_value"] > results["exact_value"]  # seed 4 ends below its best
    assert f"best models (best_models/): exact value {best['exact_value']:.4f}" in result.stdout
    payload = json.loads(run("evaluate.py", run_dir, "--best", "--json", cwd=cwd).stdout)
    assert payload["models"] == "best"
    assert payload["exact_value"] == pytest.approx(best["exact_value"], abs=1e-9)
    assert (payload["optimal"], payload["equilibrium"]) == (best["optimal"], best["equilibrium"])


@pytest.mark.slow
def test_an_optimum_given_where_none_is_computable_judges_the_runs(tmp_path):
    # discounted Dec-Tiger has no published optimum, and at h = 4 it is too large to enumerate
    flags = [*TINY, "--horizon", "4", "--discount", "0.9", "--learner", "idqn",
             "--exploration", "individual-actions", "--seed", "2"]  # fmt: skip
    printed = run("train.py", *flags, "--name", "unknown", cwd=tmp_path).stdout
    assert "optimal unknown, equilibrium" in printed
    run("train.py", *flags, "--name", "given", "--optimum", "-30.5", cwd=tmp_path)
    unknown, given = (
        json.loads((tmp_path / "runs" / name / "results.json").read_text())
        for name in ("unknown", "given")
    )
    assert (unknown["optimum"], unknown["optimal"]) == (None, None)
    assert given["exact_value"] == unknown["exact_value"]  # judged, not trained, differently
    assert given["optimum"] == -30.5
    assert given["optimal"] == (given["exact_value"] >= -30.5 - 1e-4)
    payload = json.loads(run("evaluate.py", tmp_path / "runs" / "given", "--episodes", "100",
                             "--json", cwd=tmp_path).stdout)  # fmt: skip
    assert (payload["optimum"], payload["optimal"]) == (-30.5, given["optimal"])
    text = run("evaluate.py", tmp_path / "runs" / "unknown", "--episodes", "100", cwd=tmp_path)
    assert "optimal:      unknown" in text.stdout


@pytest.mark.slow
def test_existing_run_folder_is_never_overwritten(finished_run):
    cwd, run_dir, _ = finished_run
    before = tree_digest(run_dir)
    result = run("train.py", *TINY, "--name", "tiny", cwd=cwd, check=False)
    assert_one_line_error(result, "already exists", "--resume")
    assert tree_digest(run_dir) == before


@pytest.mark.slow
def test_evaluate_refuses_an_evaluation_too_large_for_memory(finished_run):
    cwd, run_dir, _ = finished_run
    before = tree_digest(run_dir)
    result = run("evaluate.py", run_dir, "--max-memory", "0.001", cwd=cwd, check=False)
    assert_one_line_error(result, "this evaluation would need about", "--max-memory")
    assert tree_digest(run_dir) == before


@pytest.mark.slow
def test_evaluate_rejects_missing_incomplete_and_mismatched_runs(finished_run, tmp_path):
    cwd, run_dir, _ = finished_run
    assert_one_line_error(
        run("evaluate.py", tmp_path / "nope", cwd=cwd, check=False), "no run folder"
    )
    broken = tmp_path / "broken"
    broken.mkdir()
    for name in ("config.json", "results.json"):
        (broken / name).write_bytes((run_dir / name).read_bytes())
    (broken / "models").mkdir()
    assert_one_line_error(
        run("evaluate.py", broken, "--best", cwd=cwd, check=False),
        "has no best_models/", "without --best",
    )  # fmt: skip
    assert_one_line_error(
        run("evaluate.py", broken, cwd=cwd, check=False), "agent0_t0.zip is missing"
    )
    for model in (run_dir / "models").iterdir():
        (broken / "models" / model.name).write_bytes(model.read_bytes())
    config = json.loads((run_dir / "config.json").read_text())
    (broken / "config.json").write_text(
        json.dumps({**config, "learner": "sigma", "exploration": "individual-rules"})
    )
    mismatched = run("evaluate.py", broken, cwd=cwd, check=False)
    assert_one_line_error(mismatched, "cannot be loaded with the settings")
    (broken / "config.json").write_bytes((run_dir / "config.json").read_bytes())
    model = broken / "models" / "agent1_t2.zip"
    model.write_bytes(model.read_bytes()[:2000])  # a truncated file
    truncated = run("evaluate.py", broken, cwd=cwd, check=False)
    assert_one_line_error(truncated, "agent1_t2.zip cannot be loaded")


@pytest.mark.parametrize(
    "flags, fragment",
    [
        (["--learner", "idqn", "--exploration", "sequenced"], "valid combinations are"),
        (["--problem", "no-such-problem"], "no problem 'no-such-problem'"),
        (["--horizon", "3", "--force-policy", "OL,Li"], "one action per timestep"),
        (["--learning-starts", "600", "--buffer-size", "500"], "--learning-starts cannot exceed"),
        (["--iterations", "0"], "--iterations"),
        (["--reward-scale", "nan"], "--reward-scale must be a finite number"),
        (["--learning-rate", "inf"], "--learning-rate must be a finite number"),
        (["--learning-rate", "0"], "--learning-rate must be greater than 0"),
        (["--epsilon", "1.5"], "--epsilon must be at least 0 and at most 1"),
        (["--gamma", "-0.1"], "--gamma must be at least 0 and at most 1"),
        (["--discount", "0"], "--discount must be greater than 0 and at most 1"),
        (["--max-grad-norm", "-1"], "--max-grad-norm must be greater than 0"),
        (["--hidden-sizes", "0,-10,100"], "--hidden-sizes must be at least 0"),
        (["--batch-size", "ten"], "--batch-size: expects an integer"),
        (["--learner", "dqn"], "--learner 'dqn' is not one of idqn, sigma, sigma-delta"),
        pytest.param(  # it solves Dec-Tiger h = 3 first
            ["--optimum", "5"],
            "--optimum 5 disagrees with the optimum 5.190812 of dectiger",
            marks=pytest.mark.slow,
        ),
        (
            ["--expected-rewards", "--force-policy", "OL,Li,Li"],
            "--expected-rewards cannot be used with --force-policy",
        ),
    ],
)
def test_train_rejects_impossible_flags(tmp_path, flags, fragment):
    result = run("train.py", "--no-progress", *flags, cwd=tmp_path, check=False)
    assert_one_line_error(result, fragment)
    assert not (tmp_path / "runs").exists()


def test_train_rejects_a_malformed_problem_file(tmp_path):
    bad = tmp_path / "bad.dpomdp"
    bad.write_text("agents: 2\ndiscount: 1\nvalues: banana\n")
    result = run("train.py", "--problem", bad, "--no-progress", cwd=tmp_path, check=False)
    assert_one_line_error(result, "bad.dpomdp:3")


@pytest.mark.slow
def test_killed_run_resumes_to_exactly_the_same_numbers(tmp_path):
    flags = [*TINY, "--iterations", "1200", "--checkpoint-interval", "200", "--seed", "9",
             "--learner", "sigma", "--exploration", "individual-actions"]  # fmt: skip
    run("train.py", *flags, "--name", "whole", cwd=tmp_path)
    process = subprocess.Popen(
        [sys.executable, str(ROOT / "train.py"), *flags, "--name", "killed"],
        cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    checkpoint = tmp_path / "runs" / "killed" / "checkpoint.pt"
    deadline = time.time() + 240
    while not checkpoint.exists() and time.time() < deadline and process.poll() is None:
        time.sleep(0.05)
    time.sleep(0.5)
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    assert process.returncode == -signal.SIGKILL
    assert not (tmp_path / "runs" / "killed" / "results.json").exists()
    refused = run(
        "train.py",
        "--resume",
        tmp_path / "runs" / "killed",
        "--seed",
        "1",
        cwd=tmp_path,
        check=False,
    )
    assert_one_line_error(refused, "--resume takes no other settings")
    run("train.py", "--resume", tmp_path / "runs" / "killed", "--no-progress", cwd=tmp_path)
    whole = json.loads((tmp_path / "runs" / "whole" / "results.json").read_text())
    resumed = json.loads((tmp_path / "runs" / "killed" / "results.json").read_text())
    for key in ("mean_reward", "std_reward", "exact_value", "optimal", "equilibrium", "iterations"):
        assert resumed[key] == whole[key], key
    assert resumed["best"] == whole["best"]
    finished = run("train.py", "--resume", tmp_path / "runs" / "killed", cwd=tmp_path, check=False)
    assert_one_line_error(finished, "already finished")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    curves = []
    for name in ("whole", "killed"):
        events = EventAccumulator(str(tmp_path / "runs" / name / "tb"))
        events.Reload()
        curves.append([(e.step, e.value) for e in events.Scalars("eval/exact_value")])
    assert [step for step, _ in curves[1]] == list(range(100, 1201, 100))  # no duplicates
    assert curves[1] == curves[0]


def test_train_refuses_a_run_too_large_for_memory_at_once(tmp_path):
    start = time.perf_counter()
    result = run("train.py", "--horizon", "9", "--no-progress", cwd=tmp_path, check=False)
    assert_one_line_error(result, "would need about", "--statistic oh", "--max-memory")
    assert time.perf_counter() - start < 30  # the process starts, checks and exits; no training
    assert not (tmp_path / "runs").exists()
    capped = run("train.py", *TINY, "--max-memory", "0.01", cwd=tmp_path, check=False)
    assert_one_line_error(capped, "would need about", "--max-memory")
    assert not (tmp_path / "runs").exists()


@pytest.mark.slow
@pytest.mark.parametrize("engine", ["torch", "numba"])
def test_divergence_stops_the_run_and_keeps_what_was_written(tmp_path, engine):
    """Both engines report a loss past float32's range as diverged (the numba engine sums in
    float64, where the same loss is finite)."""
    flags = [*TINY, "--iterations", "600", "--checkpoint-interval", "100", "--learning-rate",
             "1e30", "--net", "small", "--name", "boom", "--engine", engine]  # fmt: skip
    result = run("train.py", *flags, cwd=tmp_path, check=False)
    assert_one_line_error(
        result, "training diverged at iteration", "agent", "t=", "--learning-rate"
    )
    folder = tmp_path / "runs" / "boom"
    results = json.loads((folder / "results.json").read_text())
    assert results["status"] == "diverged" and "mean_reward" not in results
    at = results["iteration"]
    assert 100 < at <= 600 and f"iteration {at}:" in result.stderr
    import torch

    checkpoint = torch.load(folder / "checkpoint.pt", weights_only=False)
    assert checkpoint["iteration"] == (at - 1) // 100 * 100  # the last one before it diverged
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(folder / "tb"))
    events.Reload()
    assert [e.step for e in events.Scalars("eval/exact_value")][-1] < at
    resumed = run("train.py", "--resume", folder, cwd=tmp_path, check=False)
    assert_one_line_error(resumed, "already", "diverged")


def test_results_written_before_best_models_are_still_summarised():
    from sb3_sigma.train import batch_summary, best_words

    old = {"exact_value": 5.190812, "optimal": True, "optimum": 5.190812}  # no "best"
    new = {**old, "exact_value": 2.455, "optimal": False, "best": {**old, "iteration": 500}}
    new["best"].update(equilibrium=True)
    assert best_words(None) == "no best models (finished before runs kept them)"
    assert best_words(new["best"]).endswith("exact value 5.1908 at iteration 500, optimal True")
    assert batch_summary("b", [old, new]).startswith("b: 2 seeds, 1 optimal (1 by their best")
