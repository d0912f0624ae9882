import itertools
import time
from pathlib import Path

import numpy as np
import pytest
from random_models import random_problem

from sb3_sigma.core import solve as solve_module
from sb3_sigma.core.histories import n_oh
from sb3_sigma.core.policy import evaluate, is_equilibrium, oh_policy_to_joint_policy
from sb3_sigma.core.problems import dectiger
from sb3_sigma.core.solve import EnumerationTooLarge, count_policies, format_policy, solve

PROBLEMS = Path(__file__).resolve().parents[2] / "shared" / "problems"
LI, OL, OR = 0, 1, 2


def all_oh_policies(A, O, horizon):
    sizes = [n_oh(O, t) for t in range(horizon)]
    for flat in itertools.product(range(A), repeat=sum(sizes)):
        yield np.split(np.array(flat), np.cumsum(sizes)[:-1])


def brute_force_optimum(problem, horizon):
    per_agent = [
        list(all_oh_policies(A, O, horizon))
        for A, O in zip(problem.n_actions, problem.n_observations, strict=True)
    ]
    return max(
        evaluate(problem, oh_policy_to_joint_policy(problem, list(joint)))
        for joint in itertools.product(*per_agent)
    )


@pytest.mark.parametrize(("horizon", "value"), [(1, -2.0), (2, -4.0), (3, 5.190812)])
def test_dectiger_optimal_values(horizon, value):
    solution = solve(dectiger(), horizon)
    assert solution.value == pytest.approx(value, abs=1e-6)
    assert evaluate(dectiger(), solution.joint_policy) == pytest.approx(solution.value, abs=1e-9)
    assert solution.n_policies == count_policies(dectiger(), horizon)


def test_dectiger_h3_policy_is_the_spec_policy():
    problem = dectiger()
    solution = solve(problem, 3)
    expected = [[LI], [LI, LI], [OR, LI, LI, OL]]  # OHs in index order (hl=0, hr=1)
    for agent in (0, 1):
        assert [actions.tolist() for actions in solution.oh_policies[agent]] == expected
    assert is_equilibrium(problem, solution.joint_policy)


def test_dectiger_h3_is_fast():
    start = time.perf_counter()
    solve(dectiger(), 3)
    assert time.perf_counter() - start < 10.0


def test_solution_is_deterministic():
    first, second = solve(dectiger(), 2), solve(dectiger(), 2)
    for a, b in zip(first.oh_policies, second.oh_policies, strict=True):
        for x, y in zip(a, b, strict=True):
            np.testing.assert_array_equal(x, y)


def test_too_large_enumeration_is_refused_at_once():
    start = time.perf_counter()
    with pytest.raises(EnumerationTooLarge, match="617,673,396,283,947") as error:
        solve(dectiger(), 5)
    assert time.perf_counter() - start < 0.5
    assert "200,000" in str(error.value)
    assert isinstance(error.value, ValueError)
    with pytest.raises(EnumerationTooLarge, match="14,348,907"):
        solve(dectiger(), 4)
    with pytest.raises(EnumerationTooLarge, match="limit of 100"):
        solve(dectiger(), 3, max_policies=100)


def test_count_policies():
    problem = dectiger()
    assert [count_policies(problem, h) for h in (1, 2, 3, 4)] == [3, 27, 2187, 3**15]
    assert count_policies(problem, 3, agents=[0, 1]) == 2187**2
    assert count_policies(problem, 5, agents=[1]) == 3**31


def test_horizon_must_be_positive():
    with pytest.raises(ValueError, match="at least 1"):
        solve(dectiger(), 0)


def test_discounted_dectiger_matches_brute_force():
    problem = dectiger(discount=0.9)
    assert solve(problem, 2).value == pytest.approx(brute_force_optimum(problem, 2), abs=1e-10)


@pytest.mark.parametrize(
    ("seed", "n_actions", "n_observations"),
    [(1, (2, 3), (3, 2)), (2, (2, 2, 2), (2, 2, 2))],
    ids=["two-agents", "three-agents"],
)
def test_random_problems_match_brute_force(seed, n_actions, n_observations):
    problem = random_problem(seed, 3, n_actions, n_observations)
    solution = solve(problem, 2)
    assert solution.value == pytest.approx(brute_force_optimum(problem, 2), abs=1e-10)
    assert len(solution.oh_policies) == problem.n_agents
    assert evaluate(problem, solution.joint_policy) == pytest.approx(solution.value, abs=1e-10)


def test_chunked_enumeration_gives_the_same_answer(monkeypatch):
    whole = solve(dectiger(), 3)
    monkeypatch.setattr(solve_module, "CHUNK_ENTRIES", 2000)
    assert len(solve_module._GroupEnumeration(dectiger(), 3).chunks(2000)) > 10
    chunked = solve(dectiger(), 3)
    assert chunked.value == pytest.approx(whole.value, abs=1e-12)
    for a, b in zip(whole.oh_policies, chunked.oh_policies, strict=True):
        for x, y in zip(a, b, strict=True):
            np.testing.assert_array_equal(x, y)


def test_format_policy_reads_like_the_thesis_figure():
    problem = dectiger()
    text = format_policy(problem, solve(problem, 3).oh_policies, 0)
    lines = text.splitlines()
    assert len(lines) == 1 + 2 + 4
    assert lines[0] == "t=0: listen"
    assert lines[1].strip() == "t=1 after hear-left: listen"
    assert lines[2].strip() == "t=2 after hear-left,hear-left: open-right"
    assert "t=2 after hear-right,hear-right: open-left" in text


def test_dectiger_file_if_present():
    path = PROBLEMS / "dectiger.dpomdp"
    if not path.is_file():
        pytest.skip(f"problem files not found at {PROBLEMS}")
    dpomdp = pytest.importorskip("sb3_sigma.core.dpomdp")
    problem = dpomdp.read_dpomdp(path).with_discount(1.0)
    assert solve(problem, 3).value == pytest.approx(5.190812, abs=1e-6)
