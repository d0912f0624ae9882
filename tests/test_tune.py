"""``sb3-sigma tune``: the objective's numbers, and tiny real studies through real subprocesses
(interrupt and resume, the preset it writes, pruning, one-line errors)."""

import json
import queue
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import optuna
import pytest
from optuna.trial import TrialState

from sb3_sigma.cli import build_parser
from sb3_sigma.errors import ConfigError
from sb3_sigma.experiments.tune import (
    NOT_IN_PRESET,
    PRESET_IDENTITY,
    SEARCH_SPACE,
    STUDY_RECORD,
    effective_settings,
    open_study,
    pool_scores,
    prepare,
    preset_params,
    preset_settings,
    score_trial,
    search_space,
)
from sb3_sigma.learning.config import DEFAULTS, RunConfig
from sb3_sigma.learning.presets import load_preset

ROOT = Path(__file__).resolve().parents[1]
#: A tiny study: 2 seeds x 300 iterations per trial, 3 evaluations (some trials start learning
#: after their 300 iterations: their networks are saved untrained).
TINY = [
    "--learner", "sigma-delta", "--seeds-per-trial", "2", "--iterations", "300",
    "--evaluations", "3", "--set", "eval_episodes=10", "--set", "final_eval_episodes=50",
]  # fmt: skip


def tune_command(*args) -> list[str]:
    return [sys.executable, "-m", "sb3_sigma.cli", "tune", *map(str, args)]


def run_tune(*args, cwd: Path, timeout: int = 240) -> subprocess.CompletedProcess:
    return subprocess.run(
        tune_command(*args), cwd=cwd, capture_output=True, text=True, timeout=timeout
    )


def load(out: Path) -> optuna.Study:
    return optuna.load_study(study_name=out.name, storage=f"sqlite:///{out / 'study.db'}")


def assert_one_line_error(result: subprocess.CompletedProcess, *fragments: str) -> None:
    assert result.returncode == 2, result.stderr
    assert "Traceback" not in result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    for fragment in fragments:
        assert fragment in lines[0]


# --- the objective --------------------------------------------------------------------------


def ev(optimal: bool, value: float) -> dict:
    return {"optimal": optimal, "exact_value": value, "mean_reward": value}


def test_objective_exact_numbers_with_a_diverged_seed():
    # optimum 5, lowest -5: closeness (V + 5) / 10. Seed 0 optimal from 200 on (stable: at the
    # last 3 evaluations and the end), seed 1 first optimal at 100 but not at 200 (not stable),
    # seed 2 diverged after iteration 100.
    history = [
        (100, [ev(False, 0.0), ev(True, 5.0), ev(False, -10.0)]),
        (200, [ev(True, 5.0), ev(False, 1.0), None]),
        (300, [ev(True, 5.0), ev(True, 5.0), None]),
        (400, [ev(True, 5.0), ev(True, 5.0), None]),
    ]
    end = [ev(True, 5.0), ev(True, 5.0), None]
    score = score_trial(history, end, iterations=400, optimum=5.0, lowest=-5.0)
    assert score.optimal == 2 and score.n_seeds == 3
    assert score.final == pytest.approx(2 / 3)
    assert score.stable == pytest.approx(1 / 3)
    assert score.speed == pytest.approx(((1 - 200 / 400) + (1 - 100 / 400) + 0) / 3)
    assert score.closeness == pytest.approx(2 / 3)
    assert score.first_optimal == (200, 100, None)
    assert score.value == pytest.approx(2 / 3 + 17 / 216)  # 2/3 + (1/3 + 5/12 + 2/3) / 18

    # an intermediate value: the evaluation at 100 stands for the end; -10 clips to closeness 0
    early = score_trial(history[:1], history[0][1], iterations=400, optimum=5.0, lowest=-5.0)
    assert early.final == pytest.approx(1 / 3) and early.stable == pytest.approx(1 / 3)
    assert early.speed == pytest.approx(0.25) and early.closeness == pytest.approx(0.5)
    assert early.value == pytest.approx(1 / 3 + 13 / 216)  # 1/3 + (1/3 + 1/4 + 1/2) / 18


def test_one_more_optimal_seed_beats_every_tie_break():
    K, optimum, lowest = 4, 5.0, -5.0
    # best tie-breaks without an optimal seed at the end: every seed optimal from the first
    # evaluation on, then a hair below the optimum at the end
    near = [ev(True, optimum)] * K
    history = [(1, near), (2, near), (3, near)]
    without = score_trial(history, [ev(False, optimum - 1e-9)] * K, 300, optimum, lowest)
    assert without.optimal == 0 and without.speed == pytest.approx(1 - 1 / 300)
    assert without.value == pytest.approx((0 + (1 - 1 / 300) + 1) / (6 * K))
    # worst tie-breaks with one optimal seed: never optimal before the end, the others at the
    # lowest value (and one diverged)
    worst = [ev(False, lowest)] * (K - 1) + [None]
    with_one = score_trial(
        [(100, worst), (200, worst), (300, worst)],
        [ev(True, optimum), ev(False, lowest), ev(False, lowest), None], 300, optimum, lowest,
    )  # fmt: skip
    assert with_one.optimal == 1 and with_one.stable == 0 and with_one.speed == 0
    assert with_one.value == pytest.approx(1 / K + (1 / K) / (6 * K))
    assert with_one.value > without.value
    assert without.value - without.final <= 1 / (2 * K)


def test_several_problems_pool_their_seeds_into_one_objective():
    # dectiger-like (optimum 5, lowest -5) and a second problem (optimum 1, lowest -1), K = 2
    a = score_trial([(100, [ev(True, 5.0), ev(False, 0.0)])], [ev(True, 5.0), ev(False, 0.0)],
                    200, 5.0, -5.0)  # fmt: skip
    b = score_trial([(100, [ev(False, 0.0), ev(False, -1.0)])], [ev(False, 0.0), None],
                    200, 1.0, -1.0)  # fmt: skip
    one = pool_scores([a], 1)
    assert one == a  # one problem: score_trial itself, to the bit
    pooled = pool_scores([a, b], 2)
    assert pooled.optimal == 1 and pooled.n_seeds == 4
    assert pooled.final == pytest.approx(1 / 4)
    assert pooled.stable == pytest.approx((1 / 2 + 0) / 2)  # seed 0 of a: optimal at 100 and end
    assert pooled.speed == pytest.approx((1 - 100 / 200) / 2 / 2)
    assert pooled.closeness == pytest.approx(((1 + 0.5) / 2 + (0.5 + 0) / 2) / 2)
    assert pooled.value == pytest.approx(1 / 4 + (1 / 4 + 1 / 8 + 1 / 2) / 24)
    assert pooled.first_optimal == (100, None, None, None)
    # while the second problem trains, the first's final score stands and the third's is 0
    partial = pool_scores([a, b], 3)
    assert partial.n_seeds == 6 and partial.final == pytest.approx(1 / 6)
    assert partial.first_optimal == (100, None, None, None, None, None)
    # one more optimal seed on either problem beats the best tie-breaks of the other
    assert pool_scores([b, a], 2).value == pytest.approx(pooled.value)
    perfect_ties = score_trial([(1, [ev(True, 1.0)] * 2)] * 3, [ev(False, 1.0 - 1e-9)] * 2,
                               200, 1.0, -1.0)  # fmt: skip
    assert pool_scores([a, perfect_ties], 2).value < pool_scores([a, a], 2).value
    with pytest.raises(ValueError, match="3 scores for 2 problems"):
        pool_scores([a, a, a], 2)


def test_the_default_study_folder_names_the_problems_and_the_learner(tmp_path, monkeypatch):
    fixture = ROOT / "tests" / "fixtures" / "minimal.dpomdp"
    monkeypatch.chdir(tmp_path)
    args = ["tune", *TINY, "--trials", "1", "--problem", "dectiger", "--problem", str(fixture)]
    setup = prepare(build_parser().parse_args(args))
    folder = tmp_path.resolve() / "tunes" / "dectiger+minimal-h3-sigma-delta-sequenced"
    assert (setup.out, setup.study_name) == (str(folder), folder.name)
    assert [problem.stem for problem in setup.problems] == ["dectiger", "minimal"]
    assert not (tmp_path / "tunes").exists()  # nothing is written before the study starts


@pytest.mark.slow
def test_a_study_of_several_problems_trains_each_in_turn_and_writes_one_preset(tmp_path):
    fixture = ROOT / "tests" / "fixtures" / "minimal.dpomdp"
    out = tmp_path / "tune"
    flags = [*TINY, "--trials", "2", "--problem", "dectiger", "--problem", fixture,
             "--out", out]  # fmt: skip
    result = run_tune(*flags, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert "trial 0: minimal iteration 300/300" in result.stdout
    study = load(out)
    assert [t.state for t in study.trials] == [TrialState.COMPLETE] * 2
    for trial in study.trials:
        # the steps of the second problem follow the first's: one scale for the pruner
        assert sorted(trial.intermediate_values) == [100, 200, 300, 400, 500, 600]
        score = trial.user_attrs["score"]
        assert set(score["problems"]) == {"dectiger", "minimal"}
        parts = score["problems"].values()
        assert score["optimal"] == sum(part["optimal"] for part in parts)
        assert score["seeds"] == 4 and all(part["seeds"] == 2 for part in parts)
        assert score["F"] == pytest.approx(sum(part["F"] for part in parts) / 2)
        for stem in ("dectiger", "minimal"):
            runs = sorted(p.name for p in (out / "trials").glob(f"trial-{trial.number}-{stem}-s1*"))
            assert runs == [f"trial-{trial.number}-{stem}-s1000",
                            f"trial-{trial.number}-{stem}-s1001"]  # fmt: skip
            config = json.loads((out / "trials" / runs[0] / "config.json").read_text())
            assert Path(config["problem"]).stem == stem
            assert (out / "trials" / runs[0] / "results.json").is_file()
    best = max(study.trials, key=lambda t: (t.value, -t.number))
    preset = load_preset(str(out / "tuned.toml"))
    assert preset.found["problems"] == ["dectiger", "minimal"]
    by = best.user_attrs["score"]["problems"]
    assert preset.found["optimal"] == (
        f"dectiger {by['dectiger']['optimal']}/2, minimal {by['minimal']['optimal']}/2 "
        f"({best.user_attrs['score']['optimal']}/4)"
    )
    assert "problem" not in preset.settings and "on dectiger, minimal h=3" in preset.description
    report = (out / "report.md").read_text()
    assert "- problems dectiger, minimal, horizon 3" in report
    assert "optima 5.19081, 12.8362" in report

    reordered = run_tune(*TINY, "--trials", "3", "--problem", fixture, "--problem", "dectiger",
                         "--out", out, cwd=tmp_path)  # fmt: skip
    assert_one_line_error(reordered, "other settings", "problem", "use another --out")
    twice = run_tune(*TINY, "--trials", "1", "--problem", "dectiger", "--problem", "dectiger",
                     "--out", tmp_path / "twice", cwd=tmp_path)  # fmt: skip
    assert_one_line_error(twice, "--problem dectiger is given twice")
    optimum = run_tune(*TINY, "--trials", "1", "--problem", "dectiger", "--problem", fixture,
                       "--set", "optimum=5", "--out", tmp_path / "o", cwd=tmp_path)  # fmt: skip
    assert_one_line_error(optimum, "--set optimum", "several problems")
    assert len(load(out).trials) == 2 and not (tmp_path / "twice").exists()


def test_enqueue_turns_a_preset_into_the_params_of_a_trial_that_trains_it():
    flags = ["tune", "--learner", "sigma-delta", "--statistic", "oh", "--trials", "1",
             "--seeds-per-trial", "2", "--iterations", "10000", "--set",
             "final_eval_episodes=1000", "--set", "learning_rate_final=0"]  # fmt: skip
    from sb3_sigma.learning.presets import RETIRED_DIR

    tuned = str(RETIRED_DIR / "fast-oh-10k-tuned.toml")  # a retired preset, given by its file
    setup = prepare(build_parser().parse_args([*flags, "--enqueue", tuned]))
    ((name, params),) = setup.enqueued
    assert name == "fast-oh-10k-tuned"
    assert params == {  # trial 20 of the study that found it
        "learning_rate": 0.0003236092084051183, "reward_scale": 0.01, "batch_size": 32,
        "buffer_size": 500, "learning_starts": 100, "target_update_interval": 10, "tau": 1.0,
        "gradient_steps": 1, "epsilon": 0.05, "exploration_initial_eps": 1.0,
        "exploration_fraction": 0.1, "loss": "mse", "optimizer": "rmsprop", "double_dqn": True,
        "hidden_size": 64,
    }  # fmt: skip
    preset = load_preset(tuned)
    settings = effective_settings(setup.base, params)
    assert {k: settings[k] for k in preset.settings if k != "eval_interval"} == {
        k: v for k, v in preset.settings.items() if k != "eval_interval"
    }  # the trial trains the preset (the study's 20 evaluations are every 500 too)
    errors = {
        tuned: (flags[:-2], "learning_rate_final=0.0 where this study's trials have None; "
                "give the study --set learning_rate_final=0.0"),
        str(RETIRED_DIR / "fast.toml"): (flags, "statistic='aoh' where this study's trials have "
                                         "'oh'; give the study --statistic aoh"),
        "thesis": ([*flags[:-4], "--statistic", "aoh", "--set", "final_eval_episodes=10000",
                    "--set", "weight_init=glorot", "--set", "empty_history_input=zero"],
                   "its batch_size 50 is outside the search space ((16, 32, 64)); give the "
                   "study --set batch_size=50"),
        str(RETIRED_DIR / "fast-oh.toml"): (flags, "learning_rate_final=None where this study's "
                                            "trials have 0.0; drop the study's --set "
                                            "learning_rate_final"),
        "no-such-preset": (flags, "--enqueue 'no-such-preset' is not a preset"),
        "fast-oh-expected": (flags, "--enqueue 'fast-oh-expected' is the former name of preset "
                             "'sigma-delta'; use --enqueue sigma-delta"),
        "fast-oh-10k-tuned": (flags, "--enqueue 'fast-oh-10k-tuned' is a retired preset; give "
                              "its file, --enqueue "),
    }  # fmt: skip
    for preset_name, (given, message) in errors.items():
        with pytest.raises(ConfigError) as error:
            prepare(build_parser().parse_args([*given, "--enqueue", preset_name]))
        assert message in str(error.value)
    sizes = [*flags, "--set", "hidden_sizes=16,16,16", "--enqueue", tuned]
    with pytest.raises(ConfigError, match="hidden_sizes=16,16,16 to the study|64,64,64"):
        prepare(build_parser().parse_args(sizes))
    uneven = preset.settings | {"hidden_sizes": [64, 16, 64], "learning_rate_final": 0.0}
    with pytest.raises(ConfigError, match=r"\[64, 16, 64\]\) is not one hidden width"):
        preset_params(type(preset)("uneven", "", uneven), setup.base, search_space(setup.fixed))


@pytest.mark.slow
def test_an_enqueued_preset_is_the_first_trial_once_per_study(tmp_path):
    preset = tmp_path / "start.toml"
    preset.write_text(
        'name = "start"\n[settings]\nlearner = "sigma-delta"\nhidden_sizes = [16, 16, 16]\n'
        "learning_rate = 0.004\nbatch_size = 16\nlearning_starts = 100\n"
        "target_update_interval = 10\neval_episodes = 10\nfinal_eval_episodes = 50\n"
    )
    out = tmp_path / "tune"
    first = run_tune(*TINY, "--trials", "1", "--enqueue", preset, "--out", out, cwd=tmp_path)
    assert first.returncode == 0, first.stderr
    assert "enqueued preset start: the next trial trains its settings" in first.stdout
    (trial,) = load(out).trials
    assert trial.user_attrs["enqueued"] == "start"
    config = trial.user_attrs["config"]
    assert (config["learning_rate"], config["batch_size"], config["hidden_sizes"]) == (
        0.004, 16, [16, 16, 16])  # fmt: skip
    assert config["epsilon"] == DEFAULTS.epsilon and config["tau"] == DEFAULTS.tau
    assert config["log_dir"] == "trials"  # from the tune folder: the study names no local path
    assert "| 0 | complete |" in (report := (out / "report.md").read_text())
    assert "| preset start (enqueued): learning_rate=0.004, " in report
    again = run_tune(*TINY, "--trials", "2", "--enqueue", preset, "--out", out, cwd=tmp_path)
    assert again.returncode == 0, again.stderr
    assert "enqueued preset" not in again.stdout
    trials = load(out).trials
    assert len(trials) == 2 and "enqueued" not in trials[1].user_attrs


def test_sampled_settings_are_made_valid_and_set_removes_dimensions():
    base = dict(prepare(build_parser().parse_args(["tune", *TINY, "--trials", "1"])).base)
    settings = effective_settings(
        base, {"batch_size": 128, "buffer_size": 500, "learning_starts": 2000, "hidden_size": 16,
               "exploration_initial_eps": "none"},
    )  # fmt: skip
    assert settings["learning_starts"] == 500 and settings["hidden_sizes"] == [16, 16, 16]
    assert settings["exploration_initial_eps"] is None
    small = effective_settings(base, {"batch_size": 128, "learning_starts": 100})
    assert small["learning_starts"] == 128
    names = [d.name for d in SEARCH_SPACE]
    assert "hidden_size" not in [d.name for d in search_space(["hidden_sizes"])]
    assert [d.name for d in search_space(["learning_rate"])] == names[1:]


# --- end to end -----------------------------------------------------------------------------


def _read_lines(stream, lines: queue.Queue) -> None:
    for line in stream:
        lines.put(line)
    lines.put(None)


def interrupt_tune(
    flags: list, cwd: Path, ready: Callable[[list[str]], bool], **popen: Any
) -> tuple[int, str, str]:
    """Start ``sb3-sigma tune FLAGS``, send it SIGINT once ``ready(lines so far)`` (or after 120
    s), and wait for it to stop.

    :return: its exit status, its stdout up to the SIGINT, and its stderr.
    """
    process = subprocess.Popen(
        tune_command(*flags), cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        text=True, **popen,
    )  # fmt: skip
    lines: queue.Queue = queue.Queue()
    reader = threading.Thread(target=_read_lines, args=(process.stdout, lines), daemon=True)
    reader.start()
    seen: list[str] = []
    deadline = time.time() + 120
    try:
        while time.time() < deadline:
            line = lines.get(timeout=max(deadline - time.time(), 0.1))
            assert line is not None, "tune ended before it could be interrupted: " + "".join(seen)
            seen.append(line)
            if ready(seen):
                break
        process.send_signal(signal.SIGINT)
        process.wait(timeout=60)
        reader.join(timeout=10)  # it owns stdout: communicate() would close it under the thread
        stderr = process.stderr.read()
    finally:
        if process.poll() is None:
            process.kill()
    return process.returncode, "".join(seen), stderr


@pytest.mark.slow
def test_interrupted_study_resumes_and_writes_a_preset_train_py_runs(tmp_path):
    out = tmp_path / "tune"
    flags = [*TINY, "--trials", "3", "--out", out]
    returncode, stdout, stderr = interrupt_tune(  # trial 1 has 2 evaluations to go
        flags, tmp_path, lambda seen: seen[-1].startswith("trial 1: iteration 100/300")
    )
    assert "trial 0: complete" in stdout
    assert returncode != 0
    assert "Traceback" not in stderr
    assert stderr.strip().splitlines() == ["interrupted; rerun the same command to resume"]
    interrupted = [t for t in load(out).trials if t.user_attrs.get("interrupted") is True]
    assert [(t.number, t.state) for t in interrupted] == [(1, TrialState.FAIL)]

    resumed = run_tune(*flags, cwd=tmp_path)
    assert resumed.returncode == 0, resumed.stderr
    study = load(out)
    counted = [t for t in study.trials if t.state in (TrialState.COMPLETE, TrialState.PRUNED)]
    assert len(counted) == 3
    (retry,) = [t for t in study.trials if t.user_attrs.get("retry_of") == 1]
    assert retry.number == 2 and retry.params == interrupted[0].params
    assert retry.state in (TrialState.COMPLETE, TrialState.PRUNED)
    assert "trial 2: started (retry of trial 1)" in resumed.stdout
    assert (out / "trials" / "trial-1-s1000").is_dir()  # the half-written folder stays aside

    complete = [t for t in study.trials if t.state == TrialState.COMPLETE]
    assert len(complete) == 3
    best = max(complete, key=lambda t: (t.value, -t.number))
    preset = load_preset(str(out / "tuned.toml"))
    expected = {
        k: v for k, v in best.user_attrs["config"].items()
        if k not in NOT_IN_PRESET and v is not None
        and (k in PRESET_IDENTITY or v != getattr(DEFAULTS, k))
    }  # fmt: skip
    assert preset.settings == expected
    assert preset.found["trials"] == 3 and preset.found["seeds"] == "1000-1001"
    assert preset.found["storage"] == "sqlite:///tune/study.db"  # from the folder it ran in
    assert preset.found["objective"] == pytest.approx(best.value)
    assert preset.found["optimal"] == f"{best.user_attrs['score']['optimal']}/2"
    assert preset.found["command"].startswith("sb3-sigma tune --learner sigma-delta")
    for png in ("optimization_history.png", "param_importances.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    report = (out / "report.md").read_text()
    assert f"Best trial: {best.number} (objective {best.value:.4f})" in report
    assert "3 complete, 0 pruned, 1 failed" in report  # no pruning before 5 complete trials

    train = subprocess.run(
        [sys.executable, str(ROOT / "train.py"), "--preset", str(out / "tuned.toml"),
         "--iterations", "20", "--no-progress",
         "--log-dir", str(tmp_path / "runs"), "--name", "preset"],
        cwd=tmp_path, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert train.returncode == 0, train.stderr
    config = json.loads((tmp_path / "runs" / "preset" / "config.json").read_text())
    for key, value in expected.items():
        assert config[key] == (20 if key == "iterations" else value), key
    assert (
        json.loads((tmp_path / "runs" / "preset" / "results.json").read_text())["iterations"] == 20
    )

    again = run_tune(*flags, cwd=tmp_path)
    assert again.returncode == 0, again.stderr
    assert "already has 3 trials" in again.stdout
    assert len(load(out).trials) == len(study.trials)


ASK_MANY = """
import sys, time
import optuna
from sb3_sigma.experiments.tune import make_storage, quiet_optuna
quiet_optuna()
study = optuna.load_study(study_name="race", storage=make_storage(sys.argv[1]))
time.sleep(max(float(sys.argv[2]) - time.time(), 0.0))
print(" ".join(str(study.ask().number) for _ in range(int(sys.argv[3]))))
"""


@pytest.mark.slow
def test_workers_asking_at_once_never_get_the_same_waiting_trial(tmp_path):
    """Two processes that ask the tune's SQLite storage for trials at the same moment each get
    other enqueued trials (before ``BEGIN IMMEDIATE`` two ``--jobs`` workers could both take
    one: 19 trials taken twice in 5 runs of this test's 2 x 40 asks)."""
    url = f"sqlite:///{tmp_path / 'study.db'}"
    study = optuna.create_study(study_name="race", storage=url)
    for x in range(40):
        study.enqueue_trial({"x": x})
    start = time.time() + 4  # both have imported and opened the study by then
    askers = [
        subprocess.Popen([sys.executable, "-c", ASK_MANY, url, str(start), "40"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for _ in range(2)
    ]  # fmt: skip
    taken = []
    for asker in askers:
        stdout, stderr = asker.communicate(timeout=120)
        assert asker.returncode == 0, stderr
        taken.append([int(number) for number in stdout.split()])
    assert not set(taken[0]) & set(taken[1])
    assert sorted(taken[0] + taken[1]) == list(range(80))  # 40 enqueued, then 40 new ones


@pytest.mark.slow
def test_jobs_workers_share_the_study_and_sigint_stops_a_background_tune(tmp_path):
    """``--jobs 2`` started as a shell script's background job (SIGINT ignored): SIGINT to the
    tune stops both workers' trials as Ctrl-C does, and a rerun finishes the study. The parent
    gives the workers 5 s in all to stop on their own before it passes SIGINT on, time in which tiny
    trials finish and the next ones start: so the study is given trials enough to still run."""
    out = tmp_path / "tune"
    # the torch engine: a first numba compile (a fresh clone) can outlast the test's grace
    flags = [*TINY, "--set", "engine=torch", "--trials", "12", "--jobs", "2", "--out", out]

    def training(seen: list[str]) -> set[str]:
        return {line.split(":")[0] for line in seen if "iteration 100/300" in line}

    returncode, stdout, stderr = interrupt_tune(  # once both workers are inside a trial
        flags, tmp_path, lambda seen: len(training(seen)) == 2,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN),
    )  # fmt: skip
    assert training(stdout.splitlines()) == {"trial 0", "trial 1"}, stdout
    assert returncode == 130, stderr
    assert "Traceback" not in stderr
    assert stderr.strip().splitlines() == ["interrupted; rerun the same command to resume"]
    trials = load(out).trials
    assert not [t.number for t in trials if t.state == TrialState.RUNNING]  # each one recorded
    interrupted = [t for t in trials if t.user_attrs.get("interrupted") is True]
    assert interrupted and all(t.state == TrialState.FAIL for t in interrupted)

    resumed = run_tune(*flags, cwd=tmp_path)
    assert resumed.returncode == 0, resumed.stderr
    study = load(out)
    counted = [t for t in study.trials if t.state in (TrialState.COMPLETE, TrialState.PRUNED)]
    assert len(counted) >= 12  # a few past --trials may finish as the workers stop
    numbers = ", ".join(str(t.number) for t in sorted(interrupted, key=lambda t: t.number))
    assert f"retrying interrupted trial(s) {numbers}\n" in resumed.stdout
    params = {t.number: t.params for t in interrupted}
    retries = [t for t in study.trials if t.user_attrs.get("retry_of") is not None]
    assert retries and all(t.params == params[t.user_attrs["retry_of"]] for t in retries)
    assert (out / "tuned.toml").is_file()


@pytest.mark.slow
def test_a_trial_below_the_median_is_pruned(tmp_path):
    out = tmp_path / "tune"
    flags = [*TINY, "--trials", "2", "--out", out, "--startup-trials", "1", "--pruner",
             "median", "--warmup-fraction", "0"]  # fmt: skip
    study = open_study(prepare(build_parser().parse_args(["tune", *map(str, flags)])))
    study.add_trial(
        optuna.trial.create_trial(value=10.0, intermediate_values={100: 10.0, 200: 10.0, 300: 10.0})
    )
    result = run_tune(*flags, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    trials = load(out).trials
    assert [t.state for t in trials] == [TrialState.COMPLETE, TrialState.PRUNED]
    assert list(trials[1].intermediate_values) == [100]
    assert "trial 1: pruned at iteration 100" in result.stdout
    seeds = sorted(p.name for p in (out / "trials").glob("trial-1-s1*"))
    assert seeds == ["trial-1-s1000", "trial-1-s1001"]  # the runs started, then were pruned
    assert not list((out / "trials").rglob("results.json"))
    assert not (out / "tuned.toml").exists()  # no complete trial of this tune: no preset


@pytest.mark.slow
def test_one_line_errors(tmp_path):
    unknown = run_tune(*TINY, "--trials", "1", "--out", tmp_path / "a", "--set", "lerning_rate=1",
                       cwd=tmp_path)  # fmt: skip
    assert_one_line_error(unknown, "--set lerning_rate", "unknown setting")
    assert not (tmp_path / "a").exists()

    out = tmp_path / "b"
    flags = [*TINY, "--trials", "1", "--out", str(out)]
    open_study(prepare(build_parser().parse_args(["tune", *flags])))
    other = run_tune(*flags, "--set", "learning_rate=0.01", cwd=tmp_path)
    assert_one_line_error(other, "other settings", "learning_rate", "use another --out")
    assert not (out / "trials").exists() and len(load(out).trials) == 0


def test_a_problem_without_a_computable_optimum_is_tuned_with_a_given_one():
    # discounted Dec-Tiger: no published optimum, and at h = 4 too large to enumerate
    flags = ["tune", "--learner", "idqn", "--horizon", "4", "--set", "discount=0.9", "--trials",
             "1", "--seeds-per-trial", "2", "--iterations", "300"]  # fmt: skip
    with pytest.raises(ConfigError, match="unknown .* give it with --set optimum=V"):
        prepare(build_parser().parse_args(flags))
    setup = prepare(build_parser().parse_args([*flags, "--set", "optimum=-30.5"]))
    assert setup.problems[0].optimum == -30.5 and setup.base["optimum"] == -30.5
    assert "optimum" in setup.fixed
    with pytest.raises(ConfigError, match="--optimum 5 disagrees with the optimum 5.190812"):
        prepare(build_parser().parse_args([*flags[:3], *flags[7:], "--set", "optimum=5"]))
    # the optimum belongs to the problem, not to the settings a preset carries elsewhere
    trial = optuna.trial.create_trial(
        value=0.5, user_attrs={"config": RunConfig(**setup.base, seed=1000).to_dict()}
    )
    assert "optimum" not in preset_settings(trial) and "discount" not in preset_settings(trial)


def test_machines_sharing_a_study_may_keep_the_problem_file_in_different_places(tmp_path):
    fixture = ROOT / "tests" / "fixtures" / "minimal.dpomdp"
    storage = f"sqlite:///{tmp_path / 'shared.db'}"

    def setup_on(machine: str, text: str):
        folder = tmp_path / machine
        folder.mkdir()
        (folder / "minimal.dpomdp").write_text(text)
        flags = [
            "tune",
            *TINY,
            "--trials",
            "1",
            "--problem",
            str(folder / "minimal.dpomdp"),
            "--storage",
            storage,
            "--study-name",
            "shared",
            "--out",
            str(folder / "out"),
        ]
        return prepare(build_parser().parse_args(flags))  # fmt: skip

    first = setup_on("a", fixture.read_text())
    open_study(first)
    assert first.base["problem"].endswith("a/minimal.dpomdp")  # the trials read this machine's
    open_study(setup_on("b", fixture.read_text()))  # the same file elsewhere: the same study
    changed = setup_on("c", fixture.read_text().replace("10", "11"))
    with pytest.raises(ConfigError, match="made with other settings .*problem"):
        open_study(changed)
    # a study recorded by absolute path (before this) still resumes from that path
    legacy = optuna.load_study(study_name="shared", storage=storage)
    legacy.set_user_attr(STUDY_RECORD, first.record(by_path=True))
    open_study(first)


def test_a_study_made_before_a_setting_existed_resumes_with_that_settings_default(tmp_path):
    flags = ["tune", *TINY, "--trials", "1", "--out", str(tmp_path / "out")]
    setup = prepare(build_parser().parse_args(flags))
    study = open_study(setup)
    old = setup.record()
    del old["settings"]["optimum"]  # as recorded before --optimum existed
    study.set_user_attr(STUDY_RECORD, old)
    open_study(setup)  # resumes: the missing setting had its default
    changed = prepare(build_parser().parse_args([*flags, "--set", "learning_rate=0.02"]))
    with pytest.raises(ConfigError, match=r"differs in search_space, learning_rate\)"):
        open_study(changed)  # a real difference is still refused; the filled-in one is not named
