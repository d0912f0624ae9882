"""``sb3-sigma sweep`` end to end on tiny budgets: interrupt and resume, a failing run, Dask."""

import fcntl
import io
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sb3_sigma.cli import main as cli_main
from sb3_sigma.errors import ConfigError, SweepError
from sb3_sigma.experiments.experiment import load_experiment, parse_assignments
from sb3_sigma.experiments.sweep import (
    Progress,
    Running,
    check_consistent,
    execute_batch,
    lock_path,
    plan_batches,
    plan_sweep,
)
from sb3_sigma.experiments.sweep.export import import_finished
from sb3_sigma.experiments.sweep.plan import changed_settings
from sb3_sigma.experiments.sweep.progress import _progress_counts
from sb3_sigma.learning.config import to_arguments
from sb3_sigma.learning.runs import RunFolder

ROOT = Path(__file__).resolve().parents[1]
EXPERIMENTS = ROOT / "experiments"
#: MADP's problem files beside the checkout (../shared/problems), which the repository's
#: ``problems/`` stands for in these tests.
SHARED_PROBLEMS = ROOT.parent / "shared" / "problems"
TINY = """
problem = "dectiger"
horizon = 2
learner = "sigma-delta"
exploration = "sequenced"
net = "small"
iterations = 200
learning-starts = 50
buffer-size = 200
target-update-interval = 50
eval-interval = 50
eval-episodes = 20
final-eval-episodes = 100
"""


def write_experiment(folder: Path, configurations: str, seeds: int = 2, extra: str = "") -> Path:
    path = folder / "tiny.toml"
    path.write_text(
        f'experiment = "tiny"\ntitle = "Tiny test sweep"\nseeds = {seeds}\n\n'
        f"[settings]\n{TINY}\n[budget.quick]\nlearning-rate = 0.01\nreward-scale = 0.1\n"
        f"{extra}\n{configurations}"
    )
    return path


def sweep_command(*args) -> list[str]:
    return [sys.executable, "-m", "sb3_sigma.cli", "sweep", *map(str, args)]


def run_sweep(*args, cwd: Path, timeout: int = 240) -> subprocess.CompletedProcess:
    return subprocess.run(
        sweep_command(*args), cwd=cwd, capture_output=True, text=True, timeout=timeout
    )


def manifest(out: Path) -> dict:
    return json.loads((out / "sweep.json").read_text())


def results_mtimes(out: Path) -> dict[str, int]:
    return {p.parent.name: p.stat().st_mtime_ns for p in out.glob("*/results.json")}


# --- the experiment files ---------------------------------------------------------------------


@pytest.mark.parametrize(
    "name, configurations, seeds",
    [("table6.1", 4, 50), ("table7.1", 2, 50), ("table8.1", 4, 50), ("table9.1", 2, 50),
     ("table9.3", 10, 10)],
)  # fmt: skip
def test_every_thesis_experiment_plans_under_both_budgets(tmp_path, name, configurations, seeds):
    experiment = load_experiment(EXPERIMENTS / f"{name}.toml")
    assert len(experiment.configurations) == configurations
    thesis = plan_sweep(experiment, tmp_path / "t", "thesis")
    assert len(thesis.runs) == configurations * seeds and thesis.thesis_budget
    for config in thesis.configs.values():
        assert config.iterations == 1_000_000 and config.learning_rate == 1e-3
        assert config.torch_threads == 1 and config.progress is False
        assert config.log_dir == str(tmp_path / "t")
    quick = plan_sweep(experiment, tmp_path / "q", "quick", seeds=2)
    assert not quick.thesis_budget and len(quick.runs) == configurations * 2
    for spec in quick.runs:
        config = quick.configs[spec.name]
        assert config.iterations == 8000 and config.learning_starts == 500
        assert config.target_update_interval == 500 and config.learning_rate == 0.01
        assert config.reward_scale == 0.1 and config.name == spec.name
        assert spec.name == f"{spec.configuration}-s{config.seed}"
        assert "not the thesis budget" in spec.record["note"].lower()


def test_the_presets_experiment_plans_each_preset_unchanged(tmp_path, monkeypatch):
    """experiments/presets.toml: every configuration ``<preset>-<problem>`` is its preset's
    settings on its problem, valid at its horizon (the h = 4 rows set four hidden sizes and their
    own budget); it is named as its preset was when it ran, and names a retired preset by its
    file (from the repository's root, as the file is run)."""
    from sb3_sigma.learning.presets import RETIRED_DIR, load_preset

    monkeypatch.chdir(ROOT)
    experiment = load_experiment(EXPERIMENTS / "presets.toml")
    plan = plan_sweep(experiment, tmp_path, seeds=1)
    h4_budget = {"hidden_sizes", "iterations", "eval_interval"}
    own = {"fast-dectiger-h4-oh": {*h4_budget, "statistic"},
           "fast-oh-3problems-dectiger-h4": h4_budget,
           "fast-oh-expected-dectiger-h4": h4_budget,
           "quick-dectiger-h4": h4_budget}  # fmt: skip
    for c in experiment.configurations:
        preset = load_preset(c.preset)
        assert c.name.startswith(f"{preset.found.get('formerly', preset.name)}-"), c.name
        retired = RETIRED_DIR / f"{preset.name}.toml"
        assert c.preset == (f"experiments/presets/{preset.name}.toml" if retired.is_file()
                            else preset.name), c.name  # fmt: skip
        config = plan.configs[f"{c.name}-s0"].validate()
        kept = {k: v for k, v in preset.settings.items() if k not in own.get(c.name, ())}
        assert {k: getattr(config, k) for k in kept} == kept, c.name
    h4 = plan.configs["fast-dectiger-h4-oh-s0"]
    assert (h4.horizon, h4.statistic, h4.hidden_sizes) == (4, "oh", [16, 16, 16, 16])
    h4 = plan.configs["fast-oh-3problems-dectiger-h4-s0"]
    assert (h4.horizon, h4.hidden_sizes, h4.iterations) == (4, [64, 64, 64, 64], 100_000)


def test_experiment_files_name_madp_problems_inside_the_repository():
    """Every problem an experiment file (or the copy kept with its results) names is a built-in or
    ``problems/NAME.dpomdp``: MADP's files, in the repository's ``problems/``, never committed."""
    files = [*EXPERIMENTS.glob("*.toml"), *EXPERIMENTS.glob("results/*/experiment.toml")]
    named = set()
    for path in files:
        experiment = load_experiment(path)
        tables = [experiment.settings, *experiment.budgets.values()]
        tables += [configuration.settings for configuration in experiment.configurations]
        named |= {table["problem"] for table in tables if "problem" in table}
    assert {"problems/2generals.dpomdp", "problems/dectiger_skewed.dpomdp"} <= named
    for problem in named:
        assert problem == "dectiger" or re.fullmatch(r"problems/[\w.-]+\.dpomdp", problem), problem
    try:
        ignored = subprocess.run(
            ["git", "check-ignore", "problems"], cwd=ROOT, capture_output=True, text=True,
            timeout=60,
        )  # fmt: skip
    except OSError:
        pytest.skip("no git here")
    if "not a git repository" in ignored.stderr:
        pytest.skip("not a git checkout")
    assert ignored.stdout.split() == ["problems"], ignored.stderr  # a folder or a link


def test_the_presets_export_continues_where_problems_links_to_madps_files(tmp_path, monkeypatch):
    """A checkout whose ``problems`` is a link to MADP's files plans experiments/presets.toml on
    those files, and every committed run of experiments/results/presets was made with the
    settings it plans: --from-export copies them in (here the MADP problems' 100 runs)."""
    if not (SHARED_PROBLEMS / "2generals.dpomdp").is_file():
        pytest.skip(f"MADP's problem files are not beside the checkout ({SHARED_PROBLEMS})")
    checkout = tmp_path / "checkout"
    checkout.mkdir()
    (checkout / "experiments").symlink_to(EXPERIMENTS)
    (checkout / "problems").symlink_to(SHARED_PROBLEMS)
    monkeypatch.chdir(checkout)
    experiment = load_experiment("experiments/presets.toml")
    export = EXPERIMENTS / "results" / "presets"
    plan = plan_sweep(experiment, tmp_path / "out")
    assert not [spec.name for spec in plan.runs if changed_settings(plan, spec, export / spec.name)]
    madp = ["2generals", "dectiger_skewed"]
    plan = plan_sweep(experiment, tmp_path / "out", only=[f"fast-{name}" for name in madp])
    files = {plan.configs[spec.name].problem for spec in plan.runs}
    assert files == {str((SHARED_PROBLEMS / f"{name}.dpomdp").resolve()) for name in madp}
    imported = import_finished(plan, export)
    assert len(imported) == 100 and all(Path(spec.run_dir, "results.json").is_file()
                                        for spec in plan.runs)  # fmt: skip


def test_a_run_is_made_on_its_problem_file_wherever_the_file_was_read(tmp_path, monkeypatch):
    """A run records the absolute path it read its problem file from: the same file elsewhere
    (another checkout's problems/, a machine whose path is not here) is the same problem; another
    name, other bytes or a built-in is not."""
    monkeypatch.chdir(tmp_path)
    here = tmp_path / "problems" / "minimal.dpomdp"
    here.parent.mkdir()
    shutil.copyfile(ROOT / "tests" / "fixtures" / "minimal.dpomdp", here)
    configuration = '[[configuration]]\nname = "a"\nproblem = "problems/minimal.dpomdp"\n'
    plan = plan_sweep(load_experiment(write_experiment(tmp_path, configuration)), "out", seeds=1)
    assert plan.configs["a-s0"].problem == str(here.resolve())
    run_dir = Path(plan.runs[0].run_dir)
    run_dir.mkdir(parents=True)
    copy = tmp_path / "elsewhere" / "minimal.dpomdp"
    copy.parent.mkdir()
    copy.write_bytes(here.read_bytes())
    other = tmp_path / "other" / "minimal.dpomdp"
    other.parent.mkdir()
    other.write_text(here.read_text().replace("discount: 0.95", "discount: 0.9"))
    assert other.read_text() != here.read_text()

    def recorded(problem: str) -> None:
        (run_dir / "config.json").write_text(json.dumps({**plan.configs["a-s0"].to_dict(),
                                                         "problem": problem}))  # fmt: skip

    for same in (str(here), str(copy), "/on/another/machine/problems/minimal.dpomdp"):
        recorded(same)
        check_consistent(plan)
    for different in (str(other), "/on/another/machine/problems/relay4.dpomdp", "dectiger"):
        recorded(different)
        with pytest.raises(SweepError, match=f"problem '{re.escape(different)}' -> "):
            check_consistent(plan)


def test_forced_starts_cover_the_five_policies_of_section_9_4(tmp_path):
    plan = plan_sweep(load_experiment(EXPERIMENTS / "table9.3.toml"), tmp_path, "quick")
    forced = {(c.net, tuple(c.force_policy)) for c in plan.configs.values()}
    policies = {("OL", "Li", "Li"), ("Li", "OR", "Li"), ("OL", "Li", "OR"), ("OR", "OL", "Li"),
                ("Li", "OL", "OR")}  # fmt: skip
    assert forced == {(net, p) for net in ("small", "large") for p in policies}
    assert len(plan.runs) == 100  # 10 seeds x 5 policies x 2 nets


def test_overrides_reach_train_py_flags(tmp_path):
    experiment = load_experiment(write_experiment(tmp_path, '[[configuration]]\nname = "a"\n'))
    overrides = parse_assignments(["memory-size=300", "hidden-sizes=0,7", "epsilon=0.2"])
    plan = plan_sweep(experiment, tmp_path / "out", overrides=overrides, seeds=1)
    config = plan.configs["a-s0"]
    assert config.buffer_size == 300 and config.hidden_sizes == [0, 7] and config.epsilon == 0.2
    assert to_arguments({"force_policy": ["OL", "Li"], "progress": False}) == [
        "--force-policy", "OL,Li", "--no-progress",
    ]  # fmt: skip
    assert to_arguments({"progress": True}) == []


def test_the_progress_line_names_the_budget_as_the_report_does(tmp_path):
    path = tmp_path / "row.toml"
    path.write_text('experiment = "row"\nseeds = 1\n[[configuration]]\nname = "a"\n')
    experiment = load_experiment(path)
    thesis = plan_sweep(experiment, tmp_path / "thesis", seeds=1)
    assert thesis.label == "row [thesis settings, 1,000,000 iterations]"
    shortened = plan_sweep(
        experiment, tmp_path / "short", seeds=1, overrides={"iterations": 500_000}
    )
    assert not shortened.thesis_budget
    assert shortened.label == (
        "row [thesis settings, 500,000 of the thesis's 1,000,000 iterations]"
    )
    changed = plan_sweep(experiment, tmp_path / "changed", seeds=1, overrides={"epsilon": 0.2})
    assert changed.label == (
        "row [thesis settings with epsilon=0.2: NOT the thesis budget (1,000,000 iterations)]"
    )
    quick = plan_sweep(experiment, tmp_path / "quick", seeds=1, budget="quick")
    assert quick.label == "row [quick budget: NOT the thesis budget (8,000 iterations)]"
    path.write_text(
        'experiment = "row"\nseeds = 1\n[settings]\npreset = "idqn"\n'
        '[[configuration]]\nname = "a"\n[[configuration]]\nname = "b"\npreset = "sigma"\n'
    )
    presets = plan_sweep(load_experiment(path), tmp_path / "presets", seeds=1)
    assert presets.presets == ["idqn", "sigma"]
    assert presets.label == "row [presets idqn, sigma: NOT the thesis budget (6,000 iterations)]"


def test_a_run_made_before_a_setting_existed_counts_as_that_settings_default(tmp_path):
    experiment = load_experiment(write_experiment(tmp_path, '[[configuration]]\nname = "a"\n'))
    plan = plan_sweep(experiment, tmp_path / "out", seeds=1)
    run_dir = Path(plan.runs[0].run_dir)
    run_dir.mkdir(parents=True)
    older = plan.configs["a-s0"].to_dict()
    del older["optimizer"], older["exploration_fraction"]  # settings added later, at defaults
    (run_dir / "config.json").write_text(json.dumps(older))
    check_consistent(plan)  # no error: the old run used the defaults
    older["learning_rate"] = 0.5
    (run_dir / "config.json").write_text(json.dumps(older))
    with pytest.raises(SweepError, match="learning_rate 0.5 -> "):
        check_consistent(plan)


def test_a_configuration_can_start_from_a_preset(tmp_path):
    from sb3_sigma.learning.presets import Preset, write_preset

    settings = {"learning_rate": 0.02, "batch_size": 16, "double_dqn": True, "buffer_size": 300}
    write_preset(tmp_path / "p.toml", Preset("p", "test", settings, {"date": "2026-12-14"}))
    text = f'[[configuration]]\nname = "a"\npreset = "{tmp_path / "p.toml"}"\nbatch-size = 8\n'
    plan = plan_sweep(load_experiment(write_experiment(tmp_path, text)), tmp_path / "out", seeds=1)
    config = plan.configs["a-s0"]
    assert (config.learning_rate, config.double_dqn) == (0.02, True)  # the preset's
    assert config.buffer_size == 300  # the configuration's preset wins over [settings]
    assert config.batch_size == 8  # and the configuration's own keys over its preset
    assert config.iterations == 200  # [settings], which the preset leaves alone


def test_progress_line_counts_and_eta():
    class Sink:
        text = ""

        def write(self, text):
            self.text += text

        def flush(self):
            pass

        def isatty(self):
            return False

    sink = Sink()
    progress = Progress("x", total=6, parallel=2, stream=sink)
    progress.show(0, [Running(1.0)], 0)
    assert "0/6 done, 1 running, 0 failed, 5 pending" in sink.text and "ETA ?" in sink.text
    assert progress.eta_seconds(pending=5, running=[Running(1.0, left=9.0)]) == pytest.approx(
        (5 * 10 + 9) / 2
    )  # before any run finished: the running process's speed projects 10 s a run
    progress.durations = [10.0, 10.0]
    assert progress.eta_seconds(pending=2, running=[Running(4.0)]) == pytest.approx((20 + 6) / 2)
    assert progress.eta_seconds(pending=2, running=[Running(4.0, 1.0)]) == pytest.approx(21 / 2)


def test_progress_reads_how_far_the_running_processes_are(tmp_path):
    """A running batch's ``progress.json`` gives its runs the time they have left (at its
    speed, shared among its runs) and the line the iterations reached."""
    folder = RunFolder(tmp_path / "a-seeds0-1")
    folder.path.mkdir()
    folder.write_progress(250, 1000, 50.0)  # 750 iterations left at 50 per second: 15 s

    class Manifest:
        def counts(self, names):
            return {"finished": 1}

    stream = io.StringIO()
    progress = Progress("x", total=3, parallel=1, stream=stream)
    started = time.time() - 10.0
    starts = {name: (started, 2, folder.path) for name in ("a-s0", "a-s1")}
    done, running, failed, iterations = _progress_counts(
        Manifest(), ["a-s0", "a-s1", "b-s0"], starts, progress
    )
    assert (done, failed, iterations) == (1, 0, (250, 1000))
    assert [run.left for run in running] == pytest.approx([7.5, 7.5])
    assert [run.age for run in running] == pytest.approx([5.0, 5.0], abs=0.5)
    progress.show(done, running, failed, iterations)
    assert "iterations 250/1,000" in stream.getvalue()
    assert progress.eta_seconds(0, running) == pytest.approx(15.0)


# --- bad input: one line, exit 2 ----------------------------------------------------------------


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("seeds = [1, 2\n", "not valid TOML"),
        ('colour = "red"\n[[configuration]]\nname = "a"\n', "unknown key(s) colour"),
        ('[[configuration]]\nname = "a"\nlearning-rat = 0.1\n', "unknown setting 'learning-rat'"),
        ('[[configuration]]\nname = "a"\nseed = 3\n', "set by the sweep itself"),
        ('[[configuration]]\nname = "a"\niterations = "many"\n', "--iterations"),
        ('[[configuration]]\nname = "a"\nlearner = "idqn"\nexploration = "sequenced"\n',
         "valid combinations are"),
        ('[[configuration]]\nname = "a/b"\n', "must be letters"),
        ("seeds = 0\n", "seeds must be"),
        ('[[configuration]]\nname = "a"\npreset = "fastest"\n', "'fastest' is not a preset"),
    ],
)  # fmt: skip
def test_bad_experiment_files_give_one_line(tmp_path, capsys, text, fragment):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(SystemExit) as exit_info:
        cli_main(["sweep", str(path), "--out", str(tmp_path / "out")])
    assert exit_info.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("sb3-sigma: error: ")
    assert fragment in lines[0]
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    "args, fragment",
    [
        (["missing.toml"], "no experiment file"),
        (["EXP", "--budget", "huge"], "no budget 'huge'"),
        (["EXP", "--only", "nope"], "no configuration nope"),
        (["EXP", "--set", "iterations"], "KEY=VALUE"),
        (["EXP", "--scheduler", "tcp://127.0.0.1:1"], "--scheduler needs --engine dask"),
        (["EXP", "--seeds", "0"], "must be at least 1"),
        (["EXP", "--seeds-per-process", "0"], "must be at least 1"),
        (["EXP", "--set", "learning-rate=nan"], "--learning-rate must be a finite number"),
        (
            ["EXP", "--set", "max-memory=0.001", "--jobs", "2"],
            "2 run(s) at once of configuration a would need about",
        ),
    ],
)
def test_bad_sweep_arguments_give_one_line(tmp_path, capsys, args, fragment):
    experiment = write_experiment(tmp_path, '[[configuration]]\nname = "a"\n')
    args = [str(experiment) if a == "EXP" else a for a in args]
    with pytest.raises(SystemExit) as exit_info:
        cli_main(["sweep", *args, "--out", str(tmp_path / "out")])
    assert exit_info.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and fragment in lines[0], lines
    assert not (tmp_path / "out").exists()  # refused before anything is written


# --- end to end ---------------------------------------------------------------------------------


@pytest.mark.slow
def test_interrupted_sweep_resumes_without_repeating_work(tmp_path):
    configurations = (
        '[[configuration]]\nname = "short"\n\n'
        # long enough (seconds after its first checkpoint, with either engine) that the SIGKILL
        # lands before it ends
        '[[configuration]]\nname = "long"\niterations = 4000\ncheckpoint-interval = 100\n'
    )
    experiment = write_experiment(tmp_path, configurations, seeds=2)
    out = tmp_path / "out"
    process = subprocess.Popen(
        sweep_command(experiment, "--jobs", "2", "--out", out, "--budget", "quick"),
        cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        start_new_session=True,
    )  # fmt: skip
    deadline = time.time() + 150
    try:
        while time.time() < deadline and process.poll() is None:
            # both seeds of the batch "short" have their results (train.py writes them one by one)
            finished = {"short-s0", "short-s1"} <= set(results_mtimes(out))
            resumable = [
                p.parent for p in out.glob("long-*/checkpoint.pt")
                if not (p.parent / "results.json").exists()
            ]  # fmt: skip
            if finished and resumable:
                break
            time.sleep(0.05)
        assert process.poll() is None, "the sweep ended before it could be interrupted"
    finally:
        os.killpg(process.pid, signal.SIGKILL)  # the sweep and its train.py processes
        process.wait()
    before = results_mtimes(out)
    assert 1 <= len(before) < 4
    interrupted = [name for name in ("long-s0", "long-s1") if name not in before]

    result = run_sweep(experiment, "--jobs", "2", "--out", out, "--budget", "quick", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert f"{len(before)} already finished" in result.stdout
    after = results_mtimes(out)
    assert set(after) == {"short-s0", "short-s1", "long-s0", "long-s1"}
    for name, mtime in before.items():
        assert after[name] == mtime, f"{name} ran again"
    record = manifest(out)
    assert {entry["status"] for entry in record["runs"].values()} == {"finished"}
    assert any(record["runs"][name].get("resumed") for name in interrupted)
    for name in after:
        results = json.loads((out / name / "results.json").read_text())
        assert results["iterations"] == (4000 if name.startswith("long") else 200)
        assert results["thesis_budget"] is False
        run_record = json.loads((out / name / "sweep_run.json").read_text())
        assert run_record["thesis_budget"] is False and run_record["budget"] == "quick"
        assert "not the thesis budget" in run_record["note"].lower()
    assert record["thesis_budget"] is False and record["budget"] == "quick"

    again = run_sweep(experiment, "--jobs", "2", "--out", out, "--budget", "quick", cwd=tmp_path)
    assert again.returncode == 0 and "0 finished now, 4 already finished" in again.stdout
    assert results_mtimes(out) == after

    other = run_sweep(experiment, "--out", out, "--set", "iterations=300", cwd=tmp_path)
    assert other.returncode == 2 and "made with other settings" in other.stderr

    report = subprocess.run(
        [sys.executable, "-m", "sb3_sigma.cli", "report", str(out)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert report.returncode == 0, report.stderr
    assert "| short | 2 |" in report.stdout and "| long | 2 |" in report.stdout
    assert (out / "report" / "curves-long.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_sigterm_stops_the_sweep_and_its_runs(tmp_path):
    configurations = (
        '[[configuration]]\nname = "long"\niterations = 5000\ncheckpoint-interval = 50\n'
    )
    experiment = write_experiment(tmp_path, configurations, seeds=2)
    out = tmp_path / "out"
    process = subprocess.Popen(
        sweep_command(experiment, "--jobs", "2", "--out", out),
        cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        start_new_session=True,
    )  # fmt: skip
    deadline = time.time() + 120
    while time.time() < deadline and not list(out.glob("long-*/checkpoint.pt")):
        time.sleep(0.05)
    process.send_signal(signal.SIGTERM)  # the sweep alone, not its process group
    stdout, _ = process.communicate(timeout=60)
    assert process.returncode == 130 and "run the same command again" in stdout
    for lock in (out / "locks").glob("*.lock"):  # no train.py is left holding a run
        with open(lock) as handle:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    statuses = {entry["status"] for entry in manifest(out)["runs"].values()}
    assert statuses <= {"pending", "resumable"} and "resumable" in statuses
    assert not list(out.glob("*/results.json"))


@pytest.mark.slow
def test_a_failing_run_is_recorded_while_the_others_finish(tmp_path):
    configurations = (
        '[[configuration]]\nname = "good"\n\n'
        '[[configuration]]\nname = "broken"\nproblem = "no/such/problem.dpomdp"\n'
    )
    experiment = write_experiment(tmp_path, configurations, seeds=1)
    out = tmp_path / "out"
    result = run_sweep(experiment, "--jobs", "2", "--out", out, cwd=tmp_path)
    assert result.returncode == 1, result.stderr
    assert "1 finished now" in result.stdout and "1 failed" in result.stdout
    assert "failed broken-s0" in result.stdout and "no problem" in result.stdout
    runs = manifest(out)["runs"]
    assert runs["good-s0"]["status"] == "finished"
    assert (out / "good-s0" / "results.json").is_file()
    broken = runs["broken-s0"]
    assert broken["status"] == "failed" and broken["returncode"] == 2
    assert "no problem" in broken["error"] and str(tmp_path) in broken["error"]
    assert "Traceback" not in broken["error"]
    assert (out / "logs" / "broken-s0.err").is_file()
    assert manifest(out)["thesis_budget"] is False  # thesis budget name, tiny settings

    again = run_sweep(experiment, "--out", out, cwd=tmp_path)  # failed runs are tried again
    assert again.returncode == 1 and "1 already finished" in again.stdout
    assert manifest(out)["runs"]["broken-s0"]["attempts"] == 2


@pytest.mark.slow
def test_sweep_runs_from_a_non_editable_install(tmp_path):
    """``pip install .`` (no checkout beside the package): every run is ``python -m
    sb3_sigma.train``."""
    source, site, work = tmp_path / "source", tmp_path / "site", tmp_path / "work"
    source.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copyfile(ROOT / name, source / name)
    for name in ("sb3_sigma", "wrappers"):
        shutil.copytree(ROOT / name, source / name, ignore=shutil.ignore_patterns("__pycache__"))
    install = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation",
         "--target", str(site), str(source)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert install.returncode == 0, install.stderr
    work.mkdir()
    env = {**os.environ, "PYTHONPATH": str(site)}
    where = subprocess.run(
        [sys.executable, "-c", "import sb3_sigma, wrappers; print(sb3_sigma.__file__); "
         "print(wrappers.__file__)"],
        cwd=work, env=env, capture_output=True, text=True, check=True,
    )  # fmt: skip
    assert all(line.startswith(str(site)) for line in where.stdout.split())
    shipped = subprocess.run(  # the measured costs of --hours-per-process ship with it
        [sys.executable, "-c", "from sb3_sigma.experiments.sweep import costs; "
         "print(costs.COSTS_FILE); print(len(costs.load_costs().table))"],
        cwd=work, env=env, capture_output=True, text=True, check=True,
    )  # fmt: skip
    path, count = shipped.stdout.split()
    assert path.startswith(str(site)) and int(count) == 12
    experiment = write_experiment(work, '[[configuration]]\nname = "small"\n', seeds=1)
    result = subprocess.run(
        [sys.executable, "-m", "sb3_sigma.cli", "sweep", str(experiment), "--budget", "quick",
         "--out", str(work / "out"), "--jobs", "1"],
        cwd=work, env=env, capture_output=True, text=True, timeout=240,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    run_dir = work / "out" / "small-s0"
    assert json.loads((run_dir / "results.json").read_text())["status"] == "finished"
    command = manifest(work / "out")["runs"]["small-s0"]["command"]
    assert command[1:3] == ["-m", "sb3_sigma.train"]
    assert (run_dir / "command.txt").read_text().startswith("python -m sb3_sigma.train ")


@pytest.mark.slow
def test_dask_sweep_runs_on_a_local_scheduler(tmp_path):
    distributed = pytest.importorskip("distributed")
    experiment = write_experiment(tmp_path, '[[configuration]]\nname = "a"\n', seeds=2)
    out = tmp_path / "out"
    with (
        distributed.LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
            host="127.0.0.1",
        ) as cluster,
        distributed.Client(cluster) as client,
    ):  # fmt: skip
        worker_pids = set(client.run(os.getpid).values())
        result = run_sweep(
            experiment, "--engine", "dask", "--scheduler", cluster.scheduler_address,
            "--out", out, "--budget", "quick", cwd=tmp_path,
        )  # fmt: skip
    assert result.returncode == 0, result.stderr
    record = manifest(out)
    assert record["engine"] == "dask"
    for name in ("a-s0", "a-s1"):
        entry = record["runs"][name]
        assert entry["status"] == "finished"
        assert int(entry["executor"].rsplit(":", 1)[1]) in worker_pids  # ran in a Dask worker
        assert json.loads((out / name / "results.json").read_text())["iterations"] == 200


def test_dask_sweep_reports_an_unreachable_scheduler(tmp_path, capsys, monkeypatch):
    pytest.importorskip("distributed")
    monkeypatch.setattr("sb3_sigma.experiments.sweep.executors.DASK_CONNECT_TIMEOUT", "1s")
    experiment = write_experiment(tmp_path, '[[configuration]]\nname = "a"\n', seeds=1)
    with pytest.raises(SystemExit) as exit_info:
        cli_main(["sweep", str(experiment), "--engine", "dask", "--scheduler",
                  "tcp://127.0.0.1:9", "--out", str(tmp_path / "out")])  # fmt: skip
    assert exit_info.value.code == 2
    assert "cannot reach the Dask scheduler" in capsys.readouterr().err


# --- seeds in batches (--seeds-per-process) -----------------------------------------------------


def test_seeds_are_grouped_into_even_batches_and_forced_runs_with_adam_alone(tmp_path):
    """Planning only: a configuration's seeds in the fewest even batches of at most K, each a
    ``train.py --seeds`` named after the configuration; forced configurations too, but one per
    process under Adam (whose step count a batch's seeds would share)."""
    plan = plan_sweep(load_experiment(EXPERIMENTS / "table9.1.toml"), tmp_path, "quick", seeds=60)
    batches = plan_batches(plan)
    assert [(b.name, len(b.runs)) for b in batches] == [
        ("small-sigma-delta-seeds0-29", 30), ("small-sigma-delta-seeds30-59", 30),
        ("large-sigma-delta-seeds0-29", 30), ("large-sigma-delta-seeds30-59", 30),
    ]  # fmt: skip
    first = batches[0]
    assert first.arguments[first.arguments.index("--name") + 1] == "small-sigma-delta"
    assert "--seed" not in first.arguments
    assert not first.resume and first.folder == tmp_path / first.name
    one_each = plan_sweep(plan.experiment, tmp_path, "quick", seeds=3, seeds_per_process=1)
    alone = plan_batches(one_each)
    assert [b.name for b in alone][:3] == ["small-sigma-delta-s0", "small-sigma-delta-s1",
                                           "small-sigma-delta-s2"]  # fmt: skip
    assert all(b.arguments == b.runs[0].arguments for b in alone)
    table = load_experiment(EXPERIMENTS / "table9.3.toml")
    forced = plan_sweep(table, tmp_path, "quick", seeds=3)
    assert forced.seeds_per_process == 50
    batches = plan_batches(forced)
    assert len(batches) == 10 and all(len(b.runs) == 3 for b in batches)
    assert batches[0].name == "small-OL-Li-Li-seeds0-2"
    adam = plan_sweep(table, tmp_path, "quick", seeds=3, overrides={"optimizer": "adam"})
    batches = plan_batches(adam)
    assert len(batches) == 30 and all(len(b.runs) == 1 for b in batches)
    assert all(b.arguments == b.runs[0].arguments and "--seed" in b.arguments for b in batches)
    with pytest.raises(ConfigError, match="--seeds-per-process must be from 1 to 1000"):
        plan_sweep(forced.experiment, tmp_path, seeds_per_process=0)
    # --restarts 40: a process holds at most 1000 trainings, 25 seeds (60 as 3 even batches)
    restarts = plan_sweep(plan.experiment, tmp_path, "quick", seeds=60, overrides={"restarts": 40})
    assert [len(b.runs) for b in plan_batches(restarts)] == [20] * 6


@pytest.fixture(scope="module")
def two_sweeps(tmp_path_factory):
    """The same 2-seed sweep as one batch (the default) and one seed per process, side by side."""
    folder = tmp_path_factory.mktemp("batches")
    experiment = write_experiment(folder, '[[configuration]]\nname = "a"\niterations = 100\n')
    outs = {"batched": folder / "batched", "alone": folder / "alone"}
    flags = {"batched": ["--jobs", "1"], "alone": ["--jobs", "2", "--seeds-per-process", "1"]}
    processes = {
        key: subprocess.Popen(
            sweep_command(experiment, "--budget", "quick", "--out", out, *flags[key]),
            cwd=folder,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for key, out in outs.items()
    }
    for process in processes.values():
        stdout, stderr = process.communicate(timeout=240)
        assert process.returncode == 0, stderr
        assert "2 finished now" in stdout
    return {**outs, "experiment": experiment}


@pytest.mark.slow
def test_a_batch_of_seeds_writes_each_run_as_alone(two_sweeps):
    batched, alone = two_sweeps["batched"], two_sweeps["alone"]
    batch = batched / "a-seeds0-1"
    assert json.loads((batch / "batch.json").read_text()) == {
        "seeds": [0, 1], "runs": ["a-s0", "a-s1"],
    }  # fmt: skip
    assert (batch / "checkpoint.pt").is_file() and not (batch / "results.json").exists()
    assert not list(alone.glob("*-seeds*"))
    records = {key: manifest(two_sweeps[key]) for key in ("batched", "alone")}
    assert records["batched"]["seeds_per_process"] == 50
    assert records["alone"]["seeds_per_process"] == 1
    for seed in (0, 1):
        name = f"a-s{seed}"
        mine, lone = batched / name, alone / name
        assert json.loads((mine / "batch.json").read_text()) == {"batch": batch.name, "seed": seed}
        files = {p.name for p in lone.iterdir()} - {"checkpoint.pt"} | {"batch.json"}
        assert {p.name for p in mine.iterdir()} == files  # the checkpoint is the batch's
        assert sorted(p.name for p in (mine / "models").iterdir()) == sorted(
            p.name for p in (lone / "models").iterdir()
        )
        configs = [json.loads((f / "config.json").read_text()) for f in (mine, lone)]
        assert configs[0]["seed"] == seed and configs[0]["name"] == name
        assert {**configs[0], "log_dir": None} == {**configs[1], "log_dir": None}
        results = [json.loads((f / "results.json").read_text()) for f in (mine, lone)]
        for key in ("mean_reward", "exact_value", "iterations", "optimal", "equilibrium"):
            assert results[0][key] == results[1][key], key
        assert results[0]["iterations"] == 100
        assert [r["seeds_in_process"] for r in results] == [2, 1]
        entries = [records[key]["runs"][name] for key in ("batched", "alone")]
        assert [e["status"] for e in entries] == ["finished", "finished"]
        assert [e["process"] for e in entries] == [batch.name, name]
        assert entries[0]["command"][-2:] == ["--seeds", "0-1"]
        assert json.loads((mine / "sweep_run.json").read_text())["status"] == "finished"
    assert (batched / "logs" / f"{batch.name}.err").is_file()


def _killed(config_flags: list[str], seeds: list[int], iterations: int) -> Path:
    """What ``train.py FLAGS --seeds SEEDS`` (or ``FLAGS`` alone) leaves when killed after
    ``iterations`` iterations: a checkpoint when that is a positive number, else nothing."""
    from sb3_sigma.learning.config import from_namespace
    from sb3_sigma.learning.trainer import Trainer
    from sb3_sigma.train import build_parser

    flags = list(config_flags)
    if len(seeds) > 1:
        flags += ["--seeds", ",".join(map(str, seeds))]
    config = from_namespace(build_parser().parse_args(flags))
    config.seed = seeds[0]
    command = ["python", "-m", "sb3_sigma.train", *flags]
    trainer = Trainer.create(config, command, seeds if len(seeds) > 1 else None)
    for _ in range(iterations):
        trainer.run_iteration()
    if iterations:
        trainer.folder.save_checkpoint(trainer.state_dict())
    return trainer.folder.path


@pytest.mark.slow
def test_a_restart_skips_finished_seeds_and_resumes_batches_as_they_are(tmp_path, two_sweeps):
    out = tmp_path / "out"
    shutil.copytree(two_sweeps["batched"], out)  # seeds 0 and 1 finished, in one batch
    before = results_mtimes(out)
    experiment = load_experiment(two_sweeps["experiment"])
    plan = plan_sweep(experiment, out, "quick", seeds=7, seeds_per_process=4)
    flags = list(plan.batch_arguments["a"])
    resumed = _killed(flags, [2, 3], 60)  # killed after its checkpoint at 60 of 100 iterations
    lone = _killed(list(plan.runs[4].arguments), [4], 60)  # a run alone, checkpointed
    stale = _killed(flags, [5, 6], 0)  # killed before its first checkpoint
    (stale / "marker").write_text("left by the killed batch")
    batches = {b.name: b for b in plan_batches(plan)}
    assert {name: [s.seed for s in b.runs] for name, b in batches.items()} == {
        "a-seeds2-3": [2, 3], "a-s4": [4], "a-seeds5-6": [5, 6],
    }  # fmt: skip
    assert batches["a-seeds2-3"].resume and batches["a-s4"].resume
    assert not batches["a-seeds5-6"].resume
    with open(lock_path(out, "a-s3"), "a+") as held:  # one run of a batch executes elsewhere
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        outcomes = execute_batch(batches["a-seeds2-3"])
    assert [o.status for o in outcomes] == ["busy", "busy"] and "a-s3.lock" in outcomes[0].error

    result = run_sweep(two_sweeps["experiment"], "--budget", "quick", "--out", out, "--seeds", "7",
                       "--seeds-per-process", "4", "--jobs", "2", cwd=tmp_path)  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "5 finished now, 2 already finished" in result.stdout
    after = results_mtimes(out)
    assert set(after) == {f"a-s{seed}" for seed in range(7)}
    assert all(after[name] == mtime for name, mtime in before.items())
    assert (resumed.name, lone.name, stale.name) == ("a-seeds2-3", "a-s4", "a-seeds5-6")
    assert not (stale / "marker").exists() and (stale / "checkpoint.pt").is_file()
    runs = manifest(out)["runs"]
    expected = {2: ("a-seeds2-3", True), 3: ("a-seeds2-3", True), 4: ("a-s4", True),
                5: ("a-seeds5-6", False), 6: ("a-seeds5-6", False)}  # fmt: skip
    for seed, (process, was_resumed) in expected.items():
        entry = runs[f"a-s{seed}"]
        assert (entry["status"], entry["process"], entry["resumed"]) == (
            "finished", process, was_resumed,
        )  # fmt: skip
        results = json.loads((out / f"a-s{seed}" / "results.json").read_text())
        assert results["iterations"] == 100
        assert results["seeds_in_process"] == (1 if seed == 4 else 2)
    assert runs["a-s2"]["command"][-3:] == ["--resume", str(resumed), "--no-progress"]
    assert runs["a-s0"]["status"] == "finished" and runs["a-s0"]["attempts"] == 1


def _tree(folder: Path) -> dict[str, bytes]:
    return {
        p.relative_to(folder).as_posix(): p.read_bytes() for p in folder.rglob("*") if p.is_file()
    }


@pytest.mark.slow
def test_a_sweep_on_a_fresh_clone_continues_from_the_committed_export(tmp_path, two_sweeps):
    """Machines that share only the repository: one exports seeds 0-1; the next, in an empty
    sweep folder, copies them in with --from-export, runs seed 2 alone and exports all three."""
    export = tmp_path / "results" / "tiny"
    assert cli_main(["report", str(two_sweeps["batched"]), "--export", str(export)]) == 0
    committed = _tree(export)
    flags = ["--budget", "quick", "--seeds", "3", "--jobs", "1"]

    fresh = tmp_path / "fresh"  # not continued from the export, seeds 0 and 1 unfinished
    result = run_sweep(two_sweeps["experiment"], *flags, "--out", fresh, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    for seed in (0, 1):
        (fresh / f"a-s{seed}" / "results.json").unlink()
    lost = subprocess.run(
        [sys.executable, "-m", "sb3_sigma.cli", "report", str(fresh), "--export", str(export)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert lost.returncode == 2 and "Traceback" not in lost.stderr
    assert "holds finished runs" in lost.stderr and "a-s0, a-s1" in lost.stderr
    assert "--from-export" in lost.stderr and len(lost.stderr.strip().splitlines()) == 1
    assert _tree(export) == committed

    other = run_sweep(two_sweeps["experiment"], *flags, "--out", tmp_path / "other",
                      "--from-export", export, "--set", "iterations=300", cwd=tmp_path)  # fmt: skip
    assert other.returncode == 2 and "made with other settings" in other.stderr
    assert not list((tmp_path / "other").glob("a-s*"))

    out = tmp_path / "next"
    result = run_sweep(two_sweeps["experiment"], *flags, "--out", out, "--from-export", export,
                       cwd=tmp_path)  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert f"1 finished now, 2 already finished (2 copied from {export})" in result.stdout
    assert "tiny (quick budget: NOT the thesis budget (100 iterations)): 1 fin" in result.stdout
    for seed in (0, 1):  # the committed runs, as they were: not trained again
        for name in ("results.json", "config.json", "eval.csv.gz"):
            assert (out / f"a-s{seed}" / name).read_bytes() == committed[f"a-s{seed}/{name}"]
        assert not (out / f"a-s{seed}" / "tb").exists()
    assert json.loads((out / "a-s2" / "results.json").read_text())["iterations"] == 100
    again = run_sweep(two_sweeps["experiment"], *flags, "--out", out, "--from-export", export,
                      cwd=tmp_path)  # fmt: skip
    assert again.returncode == 0 and "0 finished now, 3 already finished" in again.stdout

    assert cli_main(["report", str(out), "--export", str(export)]) == 0
    exported = _tree(export)
    for seed in (0, 1):
        assert exported[f"a-s{seed}/results.json"] == committed[f"a-s{seed}/results.json"]
        assert exported[f"a-s{seed}/eval.csv.gz"] == committed[f"a-s{seed}/eval.csv.gz"]
    assert "a-s2/results.json" in exported
    table = (export / "report" / "tiny.md").read_text()
    assert "| a | 3 |" in table
    first, last = (json.loads(committed["sweep.json"]), json.loads(exported["sweep.json"]))
    for seed in (0, 1):  # the copied runs keep the export's record of how they were trained
        record = first["runs"][f"a-s{seed}"]
        assert record["wall_seconds"] > 0 and record["attempts"] == 1
        assert last["runs"][f"a-s{seed}"] == record

    # a configuration added to the file later, swept alone (--only) from the export: the other
    # configurations' runs are copied in too, so that its export loses none of them (and how
    # often runs are checkpointed is no setting that differs: it changes no number)
    both = write_experiment(tmp_path, '[[configuration]]\nname = "a"\niterations = 100\n\n'
                            '[[configuration]]\nname = "b"\niterations = 50\n')  # fmt: skip
    added = tmp_path / "added"
    result = run_sweep(both, *flags, "--only", "b", "--out", added, "--from-export", export,
                       "--set", "checkpoint_interval=25", cwd=tmp_path)  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert f"3 finished now, 0 already finished (3 copied from {export})" in result.stdout
    assert cli_main(["report", str(added), "--export", str(export)]) == 0
    final = _tree(export)
    for seed in range(3):
        assert final[f"a-s{seed}/results.json"] == exported[f"a-s{seed}/results.json"]
        assert json.loads(final[f"b-s{seed}/results.json"])["iterations"] == 50
    table = (export / "report" / "tiny.md").read_text()
    assert "| a | 3 |" in table and "| b | 3 |" in table

    # one more configuration, its first seed only (fewer than the export holds of the others,
    # and than the file's 2): every seed of the others is copied in, so the export keeps them
    three = write_experiment(tmp_path, '[[configuration]]\nname = "a"\niterations = 100\n\n'
                             '[[configuration]]\nname = "b"\niterations = 50\n\n'
                             '[[configuration]]\nname = "c"\niterations = 30\n')  # fmt: skip
    one = tmp_path / "one"
    result = run_sweep(three, "--budget", "quick", "--seeds", "1", "--jobs", "1", "--only", "c",
                       "--out", one, "--from-export", export, cwd=tmp_path)  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert f"1 finished now, 0 already finished (6 copied from {export})" in result.stdout
    assert cli_main(["report", str(one), "--export", str(export)]) == 0
    grown = _tree(export)
    for name in [f"{c}-s{seed}/results.json" for c in "ab" for seed in range(3)]:
        assert grown[name] == final[name]
    assert "c-s0/results.json" in grown and "c-s1/results.json" not in grown
