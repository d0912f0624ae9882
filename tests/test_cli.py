"""Tests of the ``sb3-sigma`` command line, run as real subprocesses."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
PROBLEMS = Path(__file__).resolve().parents[2] / "shared" / "problems"
OPTIMUM_H3 = 5.190812


def sb3_sigma(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    """Run ``python -m sb3_sigma.cli ARGS`` from the repository root."""
    return subprocess.run(
        [sys.executable, "-m", "sb3_sigma.cli", *args],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def assert_one_line_error(result: subprocess.CompletedProcess) -> str:
    """Exit status 2, no traceback, exactly one stderr line starting ``sb3-sigma: error:``."""
    assert result.returncode == 2, result.stderr
    assert "Traceback" not in result.stderr
    lines = result.stderr.splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("sb3-sigma: error: ")
    return lines[0]


def test_console_script_is_installed():
    script = shutil.which("sb3-sigma")
    if script is None:
        pytest.skip("the sb3-sigma console script is not on PATH (package not installed)")
    result = subprocess.run([script, "--help"], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0
    assert "info" in result.stdout and "solve" in result.stdout


def test_info_dectiger_counts():
    result = sb3_sigma("info", "dectiger")
    assert result.returncode == 0, result.stderr
    out = result.stdout
    assert re.search(r"agents\s+2\b", out)
    assert re.search(r"states\s+2: tiger-left, tiger-right", out)
    assert "3: listen, open-left, open-right" in out
    assert "2: hear-left, hear-right" in out
    assert re.search(r"joint actions\s+9\b", out)
    assert re.search(r"joint observations\s+4\b", out)
    rows = {
        line.split()[0]: line.split() for line in out.splitlines() if re.match(r"\s*\d+ ", line)
    }
    assert sorted(rows, key=int) == ["0", "1", "2", "3", "4"]
    # t, AOHs "216 x 216", OHs "8 x 8", sigma over (s, joint AOH), sigma over (s, joint OH)
    assert rows["3"] == ["3", "216", "x", "216", "8", "x", "8", "93312", "128"]
    assert rows["0"] == ["0", "1", "x", "1", "1", "x", "1", "2", "2"]


def test_info_horizon_flag_and_file():
    result = sb3_sigma("info", "dectiger", "--horizon", "1")
    assert result.returncode == 0, result.stderr
    assert re.search(r"^\s*1\s+6 x 6\s+2 x 2\s+72\s+8$", result.stdout, re.M)
    assert not re.search(r"^\s*2\s", result.stdout, re.M)
    if not (PROBLEMS / "dectiger.dpomdp").is_file():
        pytest.skip(f"no problem files at {PROBLEMS}")
    from_file = sb3_sigma("info", str(PROBLEMS / "dectiger.dpomdp"), "--horizon", "1")
    assert from_file.returncode == 0, from_file.stderr
    assert "72" in from_file.stdout


def test_solve_dectiger_h3_json():
    result = sb3_sigma("solve", "dectiger", "--horizon", "3", "--json")
    assert result.returncode == 0, result.stderr
    record = json.loads(result.stdout)
    assert record["problem"] == "dectiger"
    assert record["horizon"] == 3
    assert record["discount"] == 1.0
    assert abs(record["value"] - OPTIMUM_H3) < 1e-6
    assert record["seconds"] >= 0
    assert record["n_policies"] > 0
    expected_last_step = {
        "hear-left,hear-left": "open-right",
        "hear-right,hear-right": "open-left",
        "hear-left,hear-right": "listen",
        "hear-right,hear-left": "listen",
    }
    for agent in ("agent_0", "agent_1"):
        steps = record["policy"][agent]
        assert steps[0] == [{"oh": "", "action": "listen"}]
        assert {e["oh"]: e["action"] for e in steps[1]} == {
            "hear-left": "listen",
            "hear-right": "listen",
        }
        assert {e["oh"]: e["action"] for e in steps[2]} == expected_last_step


def test_solve_dectiger_h2_text():
    result = sb3_sigma("solve", "dectiger", "--horizon", "2")
    assert result.returncode == 0, result.stderr
    assert re.search(r"value\s+-4\.000000", result.stdout)
    assert "agent_0" in result.stdout and "agent_1" in result.stdout
    assert "listen" in result.stdout


def test_solve_discount_flag():
    result = sb3_sigma("solve", "dectiger", "--horizon", "2", "--discount", "0.5", "--json")
    assert result.returncode == 0, result.stderr
    record = json.loads(result.stdout)
    assert record["discount"] == 0.5
    assert abs(record["value"] - (-2.0 - 0.5 * 2.0)) < 1e-9


def test_malformed_file_is_one_line_error(tmp_path):
    path = tmp_path / "broken.dpomdp"
    path.write_text("agents: 2\ndiscount: 1\nvalues: banana\nstates: 2\n")
    line = assert_one_line_error(sb3_sigma("info", str(path)))
    assert f"{path.name}:3:" in line, line  # the line of "values: banana"
    assert "banana" in line


def test_unknown_problem_is_one_line_error():
    line = assert_one_line_error(sb3_sigma("solve", "no-such-problem", "--horizon", "2"))
    assert "no-such-problem" in line


def test_a_missing_madp_file_says_where_to_put_it(tmp_path):
    """MADP's files are not in the repository: a missing ``problems/NAME.dpomdp`` says to put it
    in ``problems/`` (or make that a link), in one line."""
    from sb3_sigma.core.problems import load_problem
    from sb3_sigma.errors import ProblemError

    line = assert_one_line_error(sb3_sigma("info", "problems/no-such-problem.dpomdp"))
    assert "no problem file problems/no-such-problem.dpomdp" in line
    assert "put no-such-problem.dpomdp in problems/ (or make problems a link" in line
    assert "docs/problems.md" in line
    with pytest.raises(ProblemError, match=f"put 2generals.dpomdp in {tmp_path}/problems/ "):
        load_problem(tmp_path / "problems" / "2generals.dpomdp")
    with pytest.raises(ProblemError, match="give a built-in name or the path of a .dpomdp file"):
        load_problem(tmp_path / "elsewhere" / "2generals.dpomdp")


def test_too_large_enumeration_fails_fast():
    start = time.perf_counter()
    line = assert_one_line_error(sb3_sigma("solve", "dectiger", "--horizon", "6", timeout=60))
    assert time.perf_counter() - start < 30
    assert "polic" in line


def test_max_policies_flag_limits_enumeration():
    assert_one_line_error(sb3_sigma("solve", "dectiger", "--horizon", "3", "--max-policies", "2"))


@pytest.mark.parametrize(
    "args",
    [
        ("solve", "dectiger", "--horizon", "0"),
        ("solve", "dectiger", "--horizon", "three"),
        ("solve", "dectiger"),
        ("solve", "dectiger", "--horizon", "2", "--discount", "1.5"),
        ("info", "dectiger", "--horizon", "-1"),
        ("info",),
        ("frobnicate",),
        (),
    ],
    ids=["zero-horizon", "text-horizon", "no-horizon", "bad-discount", "negative", "no-problem",
         "unknown-command", "no-command"],
)  # fmt: skip
def test_bad_flags_are_one_line_errors(args):
    assert_one_line_error(sb3_sigma(*args))


def test_closed_pipe_is_silent():
    result = subprocess.run(
        f"{sys.executable} -m sb3_sigma.cli solve dectiger --horizon 3 | head -1",
        shell=True,
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.stdout.startswith("problem")
    assert result.stderr == ""


def test_help_still_works():
    result = sb3_sigma("solve", "--help")
    assert result.returncode == 0
    assert "--max-policies" in result.stdout


def test_solve_refuses_what_would_not_fit_in_memory():
    line = assert_one_line_error(sb3_sigma("solve", "dectiger", "--horizon", "3", "--max-memory",
                                           "0.0001"))  # fmt: skip
    assert "solving would need about" in line and "--max-memory" in line


def test_user_errors_helper_in_process(capsys):
    from sb3_sigma.console import run_cli
    from sb3_sigma.errors import UserError

    def failing_main(argv):
        raise FileNotFoundError("no problem 'x'\nsecond line")

    with pytest.raises(SystemExit) as exit_info:
        run_cli(failing_main, [])
    assert exit_info.value.code == 2
    assert capsys.readouterr().err == "sb3-sigma: error: no problem 'x' second line\n"

    class OwnError(UserError):
        pass

    def user_main(argv):
        raise OwnError("bad config")

    with pytest.raises(SystemExit):
        run_cli(user_main, [], prog="train.py")
    assert capsys.readouterr().err == "train.py: error: bad config\n"

    def buggy_main(argv):
        raise KeyError("a bug keeps its traceback")

    with pytest.raises(KeyError):
        run_cli(buggy_main, [])
    assert run_cli(lambda argv: None, []) == 0


def test_signal_handlers_are_installed_for_the_block_and_put_back():
    import os
    import signal
    import threading

    from sb3_sigma.console import signal_handlers

    received = []
    before = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    with signal_handlers({signal.SIGTERM: lambda signum, frame: received.append(signum),
                          signal.SIGINT: signal.SIG_IGN}):  # fmt: skip
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
        os.kill(os.getpid(), signal.SIGTERM)  # delivered to the main thread's handler
        os.kill(os.getpid(), signal.SIGINT)  # ignored: no KeyboardInterrupt
    assert received == [signal.SIGTERM]
    assert (signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)) == before

    def elsewhere():  # outside the main thread Python installs nothing: the block still runs
        with signal_handlers({signal.SIGTERM: signal.SIG_IGN}):
            received.append("ran")

    thread = threading.Thread(target=elsewhere)
    thread.start()
    thread.join()
    assert received == [signal.SIGTERM, "ran"]
    assert signal.getsignal(signal.SIGTERM) == before[0]


def test_ctrl_c_inside_a_model_write_lands_after_the_whole_file_is_in_place(tmp_path):
    """torch.save turns a KeyboardInterrupt inside its zip into a RuntimeError (and leaves half a
    file): the run folder holds Ctrl-C during each write and raises it after the rename."""
    import os
    import signal

    import torch as th

    from sb3_sigma.console import signal_handlers, signals_held
    from sb3_sigma.learning.runs import RunFolder

    class Learner:
        def save_seed(self, k, path):
            os.kill(os.getpid(), signal.SIGINT)  # Ctrl-C while the file is being written
            th.save({"k": k, "w": th.arange(1000.0)}, path)

    run = RunFolder(tmp_path / "run")
    # Python's Ctrl-C handler, also where pytest started with SIGINT ignored (`nohup pytest &`)
    interrupting = {signal.SIGINT: signal.default_int_handler}
    with signal_handlers(interrupting), pytest.raises(KeyboardInterrupt):
        run.save_models([[Learner(), Learner()]], k=3)
    saved = sorted(p.name for p in run.models.iterdir())
    assert saved == ["agent0_t0.zip"]  # the first write finished; the second never started
    assert th.load(run.model(0, 0), weights_only=True)["k"] == 3

    held = []
    recording = {signal.SIGTERM: lambda signum, frame: held.append(signum)}
    with signal_handlers(recording), signals_held([signal.SIGTERM]):
        os.kill(os.getpid(), signal.SIGTERM)
        os.kill(os.getpid(), signal.SIGTERM)
        assert held == []  # not delivered inside the block
    assert held == [signal.SIGTERM]  # delivered once after it, to the handler installed before


def test_lenient_flag_loads_madp_example():
    example = PROBLEMS / "example.dpomdp"
    if not example.is_file():
        pytest.skip(f"{example} is absent (the shared MADP problem files are not here)")
    strict = sb3_sigma("info", str(example))
    assert "example.dpomdp:" in assert_one_line_error(strict)
    lenient = sb3_sigma("solve", "--lenient", str(example), "--horizon", "2", "--json")
    assert lenient.returncode == 0, lenient.stderr
    assert "UserWarning" in lenient.stderr or "warning" in lenient.stderr.lower()
    assert json.loads(lenient.stdout)["horizon"] == 2


#: ``sb3-sigma presets``: each shipped preset's row but its purpose (its file's description),
#: the rates those of the presets' committed report (experiments/results/presets/).
PRESET_ROWS = {
    "idqn": "idqn                  idqn, individual-actions   6,000 iterations                 "
    "29/50 [0.44, 0.71]    ",
    "quick": "quick                 sigma-delta, sequenced     2,500 iterations                 "
    "45/50 [0.79, 0.96]    ",
    "sigma": "sigma                 sigma, individual-actions  6,000 iterations                 "
    "20/50 [0.28, 0.54]    ",
    "sigma-delta": "sigma-delta           sigma-delta, sequenced     10,000 iterations          "
    "      50/50 [0.93, 1.00]    ",
    "sigma-delta-restarts": "sigma-delta-restarts  sigma-delta, sequenced     10,000 iterations "
    "x 16 restarts  50/50 [0.93, 1.00]    ",
    "thesis": "thesis                any (--learner)            1,000,000 iterations             "
    "-                     ",
}


def test_presets_prints_each_shipped_preset_with_its_measured_rate():
    from sb3_sigma.learning.presets import load_preset

    result = sb3_sigma("presets")
    assert result.returncode == 0 and result.stderr == "", result.stderr
    lines = result.stdout.splitlines()
    assert lines[0] == (
        "preset                learner                    budget                           "
        "optimal [95% Wilson]  purpose"
    )
    folder = REPO_ROOT / "sb3_sigma" / "presets"
    descriptions = {name: load_preset(name).description for name in PRESET_ROWS}
    assert lines[1:7] == [row + descriptions[name] for name, row in PRESET_ROWS.items()]
    assert sorted(path.stem for path in folder.glob("*.toml")) == list(PRESET_ROWS)
    assert lines[7] == "" and "--preset experiments/presets/NAME.toml" in lines[-1]


def test_presets_stays_light_and_takes_no_arguments():
    code = (
        "import sys; from sb3_sigma.cli import main; main(['presets']); "
        "assert 'torch' not in sys.modules and 'stable_baselines3' not in sys.modules"
    )
    light = subprocess.run([sys.executable, "-c", code], cwd=REPO_ROOT, capture_output=True,
                           text=True, timeout=60)  # fmt: skip
    assert light.returncode == 0, light.stderr
    assert "unrecognized arguments: quick" in assert_one_line_error(sb3_sigma("presets", "quick"))


def test_an_experiment_file_naming_no_preset_is_one_line_pointing_to_presets(tmp_path):
    """(``train.py --preset`` is tested in test_presets.py.)"""
    experiment = tmp_path / "e.toml"
    experiment.write_text('experiment = "e"\nseeds = 1\n[[configuration]]\nname = "a"\n'
                          'preset = "fastest"\n')  # fmt: skip
    line = assert_one_line_error(sb3_sigma("sweep", str(experiment), "--out", str(tmp_path / "o")))
    assert line == (
        f"sb3-sigma: error: {experiment} configuration a: --preset 'fastest' is not a preset; "
        "choose one of idqn, quick, sigma, sigma-delta, sigma-delta-restarts, thesis (see "
        "sb3-sigma presets), or give a .toml file"
    )
    assert not (tmp_path / "o").exists()
