"""The memory estimate of runs, evaluations and solves (sb3_sigma.learning.footprint)."""

from __future__ import annotations

import subprocess
import sys
import time

import numpy as np
import pytest

from sb3_sigma.core import machine
from sb3_sigma.core.inputs import input_layout, rules_size, sigma_size
from sb3_sigma.core.problem import DecPOMDP
from sb3_sigma.core.problems import dectiger
from sb3_sigma.errors import TooLargeError
from sb3_sigma.learning import footprint as fp
from sb3_sigma.learning.config import RunConfig as Config
from sb3_sigma.learning.footprint import (
    Footprint,
    available_memory,
    check_memory,
    evaluation_footprint,
    human,
    run_footprint,
    solve_footprint,
)

GB = 10**9
MB = 10**6
MIB = 2**20  # the benchmarks report peak RSS in MiB (ru_maxrss / 1024)


def idqn(**kwargs) -> Config:
    return Config(learner="idqn", exploration="individual-actions", net="small", **kwargs)


def sigma_dqn(horizon: int, exploration: str = "individual-actions") -> Config:
    return Config(horizon=horizon, learner="sigma", exploration=exploration, net="small")


@pytest.fixture(scope="module")
def tiger() -> DecPOMDP:
    return dectiger()


def three_agents() -> DecPOMDP:
    """2 states, agents with 2, 3, 2 actions and 2, 2, 3 observations (uniform dynamics)."""
    actions, observations = (2, 3, 2), (2, 2, 3)
    JA, JO = int(np.prod(actions)), int(np.prod(observations))
    return DecPOMDP(
        name="three",
        state_names=["s0", "s1"],
        action_names=[[f"a{k}" for k in range(A)] for A in actions],
        observation_names=[[f"o{k}" for k in range(O)] for O in observations],
        b0=np.array([0.5, 0.5]),
        T=np.full((2, JA, 2), 0.5),
        O=np.full((JA, 2, JO), 1.0 / JO),
        R=np.zeros((2, JA)),
    )


# ------------------------------------------------------------------------- exact small numbers
def test_idqn_h2_networks_are_the_parameter_count_times_bytes(tiger):
    # t = 0: empty input -> one constant 1: 1*3 + 3 = 6 parameters; t = 1: one-hot of
    # (3 actions + 2 observations) = 5 inputs: 5*3 + 3 = 18. Two agents: 2 * (6 + 18) = 48.
    # Four float32 copies (online, target, gradient, RMSprop) plus the largest weight (5*3) once.
    parts = run_footprint(tiger, idqn(horizon=2)).parts
    assert parts["networks"] == 4 * (4 * 48) + 4 * 15
    # Large net: t = 1 has 10 hidden units: 5*10 + 10 + 10*3 + 3 = 93; largest weight 5*10.
    large = Config(horizon=2, learner="idqn", exploration="individual-actions", net="large")
    assert run_footprint(tiger, large).parts["networks"] == 4 * (4 * 2 * (6 + 93)) + 4 * 50


def test_idqn_h2_replay_memory_and_minibatch(tiger):
    config = idqn(horizon=2, buffer_size=500, batch_size=50, engine="torch")
    parts = run_footprint(tiger, config).parts
    # int64 histories and actions, float32 rewards, each [500, 2 agents, 2 steps]; no context.
    assert parts["replay memory"] == 2 * 8 * 500 * 2 * 2 + 4 * 500 * 2 * 2 + 8 * 500  # + stamps
    # the numba engine keeps a float32 value and an int64 stamp per slot of each t = 0 learner
    numba = run_footprint(tiger, idqn(horizon=2, buffer_size=500, batch_size=50, engine="numba"))
    assert numba.parts["replay memory"] == parts["replay memory"] + (4 + 8) * 500 * 2
    # Largest learner step: t = 0 input 1, next input 5 (and its gather temporary): 1 + 2 * 5.
    assert parts["minibatches"] == 4 * 50 * (1 + 2 * 5)
    assert parts["sigma"] == 0  # i-DQN tracks no sigma while planning


def test_input_sizes(tiger):
    config = Config()
    # sigma-delta-DQN, agent 1 at t = 2: one-hot 2 * (3 + 2), sigma_2 = 2 * 36^2, agent 0's rule
    # 36 AOHs * 3 actions.
    assert fp._input(tiger, config, 1, 2) == 10 + 2 * 36**2 + 36 * 3
    assert fp._input(tiger, config, 0, 2) == 10 + 2 * 36**2
    # sigma-DQN at t = 2 sees 2,602 inputs; i-DQN at t = 0 one constant.
    assert fp._input(tiger, Config(learner="sigma"), 1, 2) == 2_602
    assert fp._input(tiger, idqn(), 0, 0) == 1
    assert fp._input(tiger, Config(statistic="oh"), 0, 3) == 15 + 2 * 8 * 8
    problem = three_agents()
    # Agent 2 sees the rules of agents 0 and 1: (2*2)^t * 2 + (3*2)^t * 3.
    assert rules_size(problem, 2, 2) == 16 * 2 + 36 * 3
    assert sigma_size(problem, 2, "aoh") == 2 * 16 * 36 * 36
    assert sigma_size(problem, 2, "oh") == 2 * 4 * 4 * 9
    for config in (Config(), Config(learner="sigma"), idqn(), Config(statistic="oh", horizon=4)):
        for i in range(2):
            for t in range(config.horizon):
                layout = input_layout(
                    tiger, i, t, config.uses_sigma, config.uses_rules, config.statistic
                )
                assert fp._input(tiger, config, i, t) == layout.input_size


def test_exact_evaluation_of_h2(tiger):
    # sigma_0 = 2, sigma_1 = 2 * 36 entries; the last update holds JA * sigma_0 and two sigma_1.
    forward = 8 * (2 + 9 * 2 + 2 * 72)
    backward = 8 * (2 + 72 + 72)
    episodes = 8 * fp.SIMULATED_EPISODES * (4 + 2 * 2 + 3)
    assert fp._exact_evaluation(tiger, 2) == max(forward, backward) + fp._transitions(tiger) + (
        episodes
    )


# ------------------------------------------------------------------------------- monotonicity
@pytest.mark.parametrize(
    "config",
    [
        idqn(),
        sigma_dqn(3),
        Config(learner="sigma", exploration="joint-rules"),
        Config(),
        Config(statistic="oh"),
    ],
    ids=["idqn", "sigma-ia", "sigma-jr", "sigma-delta", "sigma-delta-oh"],
)
def test_more_horizon_buffer_or_hidden_is_never_smaller(tiger, config):
    def total(**changes) -> int:
        return run_footprint(tiger, Config(**{**config.__dict__, **changes})).total

    by_horizon = [total(horizon=h) for h in range(1, 8)]
    assert by_horizon == sorted(by_horizon)
    assert by_horizon[-1] > by_horizon[0]
    by_buffer = [total(horizon=4, buffer_size=b) for b in (100, 500, 2_000, 20_000, 200_000)]
    assert by_buffer == sorted(by_buffer)
    by_hidden = [total(horizon=4, hidden_sizes=(k,) * 4) for k in (0, 10, 100, 1_000)]
    assert by_hidden == sorted(by_hidden)
    by_batch = [total(horizon=4, batch_size=b) for b in (10, 50, 500)]
    assert by_batch == sorted(by_batch)


def test_parts_are_never_negative_and_evaluation_needs_less_than_training(tiger):
    for h in range(1, 7):
        for config in (idqn(horizon=h), Config(horizon=h), Config(horizon=h, statistic="oh")):
            run, evaluation = run_footprint(tiger, config), evaluation_footprint(tiger, config)
            assert min(run.parts.values()) >= 0 and min(evaluation.parts.values()) >= 0
            assert "replay memory" not in evaluation.parts
            assert evaluation.total <= run.total


def test_oh_statistic_is_smaller_than_aoh_from_h3(tiger):
    for h in range(3, 8):
        aoh, oh = (
            run_footprint(tiger, Config(horizon=h)),
            run_footprint(tiger, Config(horizon=h, statistic="oh")),
        )
        assert oh.total < aoh.total
        assert oh.parts["networks"] < aoh.parts["networks"]


# ----------------------------------------------------------------- measured and impossible runs
def test_the_measured_runs_are_estimated_within_their_peaks(tiger):
    """Peak RSS measured for thesis-size Dec-Tiger runs (``benchmarks/results``, memory 20,000,
    batch 50)."""
    measured = [  # (config, peak RSS)
        (idqn(horizon=3), 331 * MIB),
        (sigma_dqn(3), 334 * MIB),
        (Config(horizon=3, net="small"), 338 * MIB),
        (Config(horizon=3), 350 * MIB),
        (sigma_dqn(4), 945 * MIB),
        (sigma_dqn(4, "individual-rules"), 380 * MIB),
        (sigma_dqn(4, "joint-rules"), 385 * MIB),
        (Config(horizon=4, net="small"), 394 * MIB),
        (Config(horizon=4, net="small", statistic="oh"), 354 * MIB),
        (Config(horizon=5, net="small", statistic="oh"), 458 * MIB),
    ]  # fmt: skip
    for config, peak in measured:
        estimate = run_footprint(tiger, config).total
        assert 0.9 * peak <= estimate <= 2 * peak, (config, estimate, peak)
        check_memory(run_footprint(tiger, config), 24 * GB, "train.py", "fix")
    # The memory targets: h = 3 within 1.5 GB, h = 4 within 4 GB, h = 5 with oh within 8 GB.
    assert run_footprint(tiger, Config(horizon=3)).total < 1.5 * GB
    for exploration in ("individual-actions", "individual-rules", "joint-rules"):
        assert run_footprint(tiger, sigma_dqn(4, exploration)).total < 4 * GB
    assert run_footprint(tiger, Config(horizon=5, statistic="oh")).total < 8 * GB


def test_h6_default_needs_tens_of_gigabytes_and_h9_is_refused_at_once(tiger):
    six = run_footprint(tiger, Config(horizon=6))
    # The first layer of one t = 5 learner alone is the 48 GB the run tried to allocate.
    weights = 100 * fp._input(tiger, Config(horizon=6), 0, 5) * 4
    assert 48 * GB < weights < 49 * GB
    assert six.total > 20 * GB and six.parts["networks"] > weights
    with pytest.raises(TooLargeError):
        check_memory(six, 24 * GB, "train.py --horizon 6", "use --statistic oh")

    start = time.perf_counter()
    with pytest.raises(TooLargeError) as refused:
        check_memory(
            run_footprint(tiger, Config(horizon=9)), None, "train.py --horizon 9", "lower it"
        )
    assert time.perf_counter() - start < 1.0
    assert "PB" in str(refused.value)
    start = time.perf_counter()
    assert run_footprint(tiger, Config(horizon=20)).total > 10**30
    assert time.perf_counter() - start < 1.0


# ------------------------------------------------------------------------------- the refusal
def test_the_message_is_one_line_with_the_size_and_the_fixes(tiger):
    footprint = run_footprint(tiger, Config(horizon=6))
    fixes = "use --statistic oh, a smaller --horizon or --net small"
    with pytest.raises(TooLargeError) as refused:
        check_memory(footprint, 2 * GB, "train.py --horizon 6", fixes)
    message = str(refused.value)
    assert "\n" not in message
    assert message.startswith(f"train.py --horizon 6 would need about {footprint.describe()}")
    assert "more than the 2.0 GB allowed by --max-memory" in message
    assert message.endswith(fixes)
    assert isinstance(refused.value, MemoryError)


def test_check_memory_with_an_explicit_limit():
    footprint = Footprint({"networks": 600, "base": 400})
    check_memory(footprint, 1_000, "x", "y")  # exactly at the limit passes
    with pytest.raises(TooLargeError, match=r"x would need about 1\.0 kB \(networks 600 B, "):
        check_memory(footprint, 999, "x", "y")
    with pytest.raises(TooLargeError, match="available; y$"):
        check_memory(Footprint({"base": 10**30}), None, "x", "y")


def test_describe_and_human_units():
    footprint = Footprint(
        {"small": 0, "base": 350 * MB, "networks": 47_900 * MB, "sigma": 1_900 * MB}
    )
    assert footprint.total == 50_150 * MB
    assert footprint.describe() == "50.1 GB (networks 47.9 GB, sigma 1.9 GB, base 350.0 MB)"
    assert [human(n) for n in (0, 999, 1_000, 999_949, 999_950, 48_372_950_800)] == [
        "0 B", "999 B", "1.0 kB", "999.9 kB", "1.0 MB", "48.4 GB",
    ]  # fmt: skip
    assert human(23_500 * 10**12) == "23.5 PB"
    assert human(3 * 10**33 + 10**32) == "3.1e+33 B"
    assert human(10**5000).startswith("1.0e+5000")


def test_available_memory_is_positive_and_reads_cgroup_limits(tmp_path):
    assert available_memory() > 0
    # cgroup v2: the tightest level counts, inactive page cache is not counted as used.
    (tmp_path / "jobs" / "run").mkdir(parents=True)
    (tmp_path / "jobs" / "memory.max").write_text("5000000\n")
    (tmp_path / "jobs" / "memory.current").write_text("1000000\n")
    (tmp_path / "jobs" / "run" / "memory.max").write_text("max\n")
    (tmp_path / "memory.max").write_text("max\n")
    (tmp_path / "jobs" / "memory.stat").write_text("anon 600000\ninactive_file 300000\n")
    membership = tmp_path / "cgroup"
    membership.write_text("0::/jobs/run\n")
    assert machine._cgroup_room(tmp_path, membership) == 5_000_000 - 700_000
    # cgroup v1, with a container that mounts only its own group as the root.
    (tmp_path / "memory").mkdir()
    (tmp_path / "memory" / "memory.limit_in_bytes").write_text("2000000\n")
    (tmp_path / "memory" / "memory.usage_in_bytes").write_text("500000\n")
    membership.write_text("4:memory:/docker/abc\n1:cpu:/\n")
    assert machine._cgroup_room(tmp_path, membership) == 1_500_000
    (tmp_path / "memory" / "memory.limit_in_bytes").write_text("9223372036854771712\n")
    assert machine._cgroup_room(tmp_path, membership) is None
    assert machine._cgroup_room(tmp_path, tmp_path / "missing") is None


# ----------------------------------------------------------------------------------- the solver
def test_solve_footprint(tiger):
    small = solve_footprint(tiger, 3, 200_000)
    assert small.parts["base"] == fp.SOLVE_BASE_BYTES
    assert 0 < small.parts["enumeration"] < 100 * MB
    # h = 4 enumerates 3^15 policies: their values (twice) and chunks of ~2^23 entries.
    four = solve_footprint(tiger, 4, 20_000_000)
    assert 2 * 8 * 3**15 < four.parts["enumeration"] < 2 * GB
    # Above max_policies the solver refuses before allocating anything.
    assert solve_footprint(tiger, 4, 200_000).parts["enumeration"] == 0
    start = time.perf_counter()
    assert solve_footprint(tiger, 20, 10**100).parts["enumeration"] == 0
    assert solve_footprint(tiger, 9, 10**400).total > 10**200
    assert time.perf_counter() - start < 1.0


def test_the_module_imports_neither_torch_nor_sb3():
    code = (
        "import sys, sb3_sigma.learning.footprint; "
        "assert not {'torch', 'stable_baselines3'} & set(sys.modules), sorted(sys.modules)"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_three_agents():
    problem = three_agents()
    for config in (Config(horizon=3), Config(horizon=3, statistic="oh"), idqn(horizon=3)):
        run = run_footprint(problem, config)
        assert min(run.parts.values()) >= 0 and run.total > fp.BASE_BYTES
    # Agents 0 and 1 enumerate 2^(1+2) * 3^(1+2) = 216 deterministic OH policies at h = 2.
    assert fp._count_policies(problem, 2, 1_000) == 216
    assert fp._count_policies(problem, 2, 215) is None
    assert solve_footprint(problem, 2, 1_000).parts["enumeration"] > 2 * 8 * 216
