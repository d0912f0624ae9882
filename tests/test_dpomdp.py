"""Tests of the ``.dpomdp`` reader: every construct on hand-written fixtures, every error kind,
the strict/lenient modes, and the shared MADP / SDM'Studio problem files when present."""

from __future__ import annotations

import pickle
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from sb3_sigma.core.dpomdp import DpomdpError, parse_dpomdp, read_dpomdp
from sb3_sigma.core.problems import dectiger, load_problem

FIXTURES = Path(__file__).resolve().parent / "fixtures"
SHARED = Path(__file__).resolve().parents[2] / "shared" / "problems"


def fixture(name: str) -> Path:
    return FIXTURES / name


def shared_dir() -> Path:
    if not SHARED.is_dir():
        pytest.skip(f"shared problem files not found at {SHARED}")
    return SHARED


def read_quietly(path: Path, strict: bool = True):
    """Read a file that must produce no warning."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        return read_dpomdp(path, strict=strict)


# --------------------------------------------------------------------- valid constructs


def test_minimal_fixture_names_and_arrays():
    problem = read_quietly(fixture("minimal.dpomdp"))
    assert problem.name == "minimal"
    assert problem.source == str(fixture("minimal.dpomdp"))
    assert problem.discount == 0.95
    assert problem.state_names == ["left", "right"]
    assert problem.action_names == [["stay", "go"], ["stay", "go"]]
    assert problem.observation_names == [["see-left", "see-right"]] * 2
    np.testing.assert_array_equal(problem.b0, [0.5, 0.5])
    T = np.zeros((2, 4, 2))
    T[:, 0:2, :] = np.eye(2)[:, None, :]  # agent 0 stays: identity
    T[:, 2:4, :] = 0.5
    np.testing.assert_array_equal(problem.T, T)
    O = np.zeros((4, 2, 4))
    O[:, 0, 0] = 1.0  # left -> (see-left, see-left)
    O[:, 1, 3] = 1.0  # right -> (see-right, see-right)
    np.testing.assert_array_equal(problem.O, O)
    R = np.full((2, 4), -1.0)
    R[1, 3] = 10.0
    np.testing.assert_array_equal(problem.R, R)


def test_transition_forms_and_overriding_order():
    problem = read_quietly(fixture("transitions.dpomdp"))
    assert problem.state_names == ["s0", "s1", "s2"]
    assert problem.action_names == [["x", "y"], ["a0", "a1"]]
    assert problem.observation_names == [["o0"], ["u", "v"]]
    T = np.full((3, 4, 3), 1 / 3)  # T: * : uniform
    T[:, 0, :] = np.eye(3)  # T: x 0 : identity
    T[:, 1, :] = [[0.2, 0.3, 0.5], [0, 1, 0], [1, 0, 0]]  # T: 1 : matrix (joint index)
    T[2, 2:4, :] = [0.25, 0.25, 0.5]  # T: y * : 2 : row (component wildcard)
    T[0, 3, :] = [0, 0, 1]  # T: y 1 : 0 : * : 0, then one entry
    T[1, :, :] = [0, 0, 1]  # T: * * : 1 : row overrides every joint action
    T[1, 1, :] = [0, 1, 0]  # ... and is overridden again
    T[0, 2, :] = [0.5, 0.5, 0]  # single entries by joint index
    np.testing.assert_allclose(problem.T, T, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(problem.O, np.full((4, 3, 2), 0.5))
    np.testing.assert_array_equal(problem.b0, [1, 0, 0])


def test_observation_forms():
    problem = read_quietly(fixture("observations.dpomdp"))
    assert problem.observation_names == [["hi", "lo"], ["o0", "o1"]]
    O = np.full((4, 2, 4), 0.25)  # O: * : uniform
    O[3] = [[0.1, 0.2, 0.3, 0.4], [0.4, 0.3, 0.2, 0.1]]  # O: act act : matrix
    O[1, 1] = [0, 0, 0, 1]  # O: 1 : far : row
    O[2:4, 0] = [0, 0.6, 0, 0.4]  # O: act * : near : ... entries (index, components, '*')
    np.testing.assert_array_equal(problem.O, O)
    np.testing.assert_array_equal(problem.T, np.broadcast_to(np.eye(2)[:, None], (2, 4, 2)))
    np.testing.assert_array_equal(problem.b0, [0, 1])  # start: far


def test_rewards_depending_on_end_state_and_observation():
    problem = read_quietly(fixture("rewards.dpomdp"))
    T = np.empty((2, 2, 2))
    T[:, :, :] = np.array([[0.7, 0.3], [0.2, 0.8]])[:, None, :]
    O = np.empty((2, 2, 2))
    O[:, :, :] = [[0.9, 0.1], [0.25, 0.75]]
    np.testing.assert_array_equal(problem.T, T)
    np.testing.assert_array_equal(problem.O, O)
    R4 = np.ones((2, 2, 2, 2))  # [s, ja, s', jo]; ja = (p | q, 0), jo = (0, m | n)
    R4[0, 0, 1, :] = 5  # R: p * : a : b : * : 5
    R4[1, 0, :, 1] = -2  # R: p * : b : * : 0 n : -2 ...
    R4[1, 0] = 8  # ... overridden by R: p 0 : b : * : * : 8
    R4[0, 1, 0, :] = [3, 4]  # R: q 0 : a : a : row over jo
    R4[1, 1] = [[10, 20], [30, 40]]  # R: 1 : b : matrix [s', jo]
    R4[1, 1, 1, 1] = 6  # R: q * : b : b : 1 : +6e0
    expected = np.einsum("sat,ato,sato->sa", T, O, R4)
    np.testing.assert_allclose(problem.R, expected, rtol=0, atol=1e-12)
    np.testing.assert_allclose(problem.R, [[2.2, 2.47], [8.0, 11.8]], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(problem.b0, [0.5, 0.5])  # start include: 0 b


def test_three_agents_cost_and_joint_index_forms():
    problem = read_quietly(fixture("cost_three_agents.dpomdp"))
    assert problem.n_agents == 3
    assert problem.n_actions == (2, 2, 1)
    assert problem.n_observations == (1, 1, 2)
    assert problem.joint_action((1, 1, 0)) == 3
    T = np.broadcast_to(np.eye(2)[:, None, :], (2, 4, 2)).copy()
    T[:, 3, :] = [[0, 1], [1, 0]]  # T: 3 : matrix
    T[0, 0:2, :] = [0.75, 0.25]  # T: 0 * 0 : 0 : ...
    np.testing.assert_array_equal(problem.T, T)
    np.testing.assert_array_equal(problem.O, np.full((4, 2, 2), 0.5))
    reward = np.array([[1, 1, 3, 4], [1, 2, 4, 4]], dtype=float)
    np.testing.assert_array_equal(problem.R, -reward)  # values: cost
    np.testing.assert_array_equal(problem.b0, [0, 1])  # start: 1


def test_sdms_dialect_and_tolerated_extras():
    problem = read_quietly(fixture("sdms_dialect.dpomdp"))
    assert problem.state_names == ["cold", "hot"]
    assert problem.action_names == [["heat", "idle"], ["heat", "idle"]]
    T = np.full((2, 4, 2), 0.5)
    T[:, 3, :] = np.eye(2)
    T[0, 0, :] = [0, 1]  # header without its final colon, row on the next line
    np.testing.assert_array_equal(problem.T, T)
    O = np.full((4, 2, 4), 0.25)
    O[0, 1] = [0.1, 0.2, 0.3, 0.4]  # 1e-1 +0.2 .3 4E-1
    np.testing.assert_array_equal(problem.O, O)
    R = np.full((2, 4), -1.0)
    R[1, 0] = 20
    R[0, 1] = 15
    np.testing.assert_array_equal(problem.R, R)


@pytest.mark.parametrize(
    ("start", "b0"),
    [
        ("start:\n0.2 0.3 0.5", [0.2, 0.3, 0.5]),
        ("start:\n0.2 0.3\n0.5", [0.2, 0.3, 0.5]),
        ("start: 0.2 0.3 0.5", [0.2, 0.3, 0.5]),
        ("start:\nuniform", [1 / 3] * 3),
        ("start: uniform", [1 / 3] * 3),
        ("start: s-b", [0, 1, 0]),
        ("start: 2", [0, 0, 1]),
        ("start include: 0 s-c", [0.5, 0, 0.5]),
        ("start include: s-a 1 s-a", [0.5, 0.5, 0]),
        ("start exclude: s-b", [0.5, 0, 0.5]),
        ("start  exclude: 0 s-c", [0, 1, 0]),
    ],
)
def test_start_forms(start, b0):
    text = fixture("three_states.dpomdp").read_text()
    assert "start:\nuniform\n" in text
    problem = parse_dpomdp(text.replace("start:\nuniform\n", start + "\n"), "three.dpomdp")
    np.testing.assert_allclose(problem.b0, b0, rtol=0, atol=1e-15)


def test_parse_dpomdp_defaults_and_discount_override():
    text = fixture("minimal.dpomdp").read_text()
    problem = parse_dpomdp(text)
    assert problem.source == "<string>"
    np.testing.assert_array_equal(problem.T, read_dpomdp(fixture("minimal.dpomdp")).T)
    assert load_problem(fixture("minimal.dpomdp")).discount == 0.95
    assert load_problem(fixture("minimal.dpomdp"), discount=1.0).discount == 1.0
    assert load_problem(str(fixture("minimal.dpomdp")), discount=0.5).discount == 0.5


def test_large_file_loads(tmp_path):
    """About 1 MB of single-entry T and O lines for a 64-state problem (not a timed test)."""
    S, rng = 64, np.random.default_rng(0)
    T = rng.dirichlet(np.ones(S), size=(S, 4))
    O = rng.dirichlet(np.ones(36), size=(4, S))
    lines = ["agents: 2", "discount: 0.9", "values: reward", f"states: {S}", "start:", "uniform"]
    lines += ["actions:", "2", "2", "observations:", "6", "6"]
    for (s, ja, s_next), p in np.ndenumerate(T):
        lines.append(f"T: {ja // 2} {ja % 2} : {s} : {s_next} : {p:.17g}")
    for (ja, s_next, jo), p in np.ndenumerate(O):
        lines.append(f"O: {ja} : {s_next} : {jo // 6} {jo % 6} : {p:.17g}")
    lines += [f"R: * : {s} : * : * : {s}" for s in range(S)]
    path = tmp_path / "large.dpomdp"
    path.write_text("\n".join(lines) + "\n")
    assert path.stat().st_size > 1_000_000
    start = time.perf_counter()
    problem = read_quietly(path)
    print(f"\n{path.stat().st_size / 1e6:.2f} MB read in {time.perf_counter() - start:.2f} s")
    np.testing.assert_array_equal(problem.T, T)
    np.testing.assert_array_equal(problem.O, O)
    np.testing.assert_array_equal(problem.R, np.repeat(np.arange(S)[:, None], 4, axis=1))


# --------------------------------------------------------------------- errors

BAD = [
    # (fixture, line, expected (a substring), found)
    ("unknown_state", 18, "a state name or index", "lft"),
    ("unknown_action", 21, "an action name or index of agent 1", "gone"),
    ("out_of_range", 20, "an action index of agent 1 in 0..1", "2"),
    ("start_index", 6, "a state index in 0..1", "2"),
    ("row_length", 17, "a row of 2 numbers (one per end state)", "0.5 0.25 0.25"),
    ("matrix_rows", 15, "2 rows of 2 numbers", "1 row"),
    ("missing_section", 4, "'values:'", "states:"),
    ("section_order", 3, "'discount:'", "values:"),
    ("bad_number", 20, "a reward (a number)", "-1.0.0"),
    ("probability_range", 18, "a probability in [0, 1]", "1.5"),
    ("discount_range", 3, "a discount in [0, 1]", "1.5"),
    ("joint_arity", 21, "a joint action: one action per agent (2)", "go go go"),
    ("entry_form", 19, "one of 'O: ja : s' : jo : p'", "O: * : right : see-right see-right"),
    ("actions_lines", 10, "the actions of agent 1", "observations:"),
    ("unknown_entry", 22, "a 'T:', 'O:' or 'R:' entry", "Q:"),
    ("quoted_space", 5, "a quoted name without spaces", '"left right"'),
]


@pytest.mark.parametrize(("name", "line", "expected", "found"), BAD)
def test_malformed_files_name_file_line_expected_and_found(name, line, expected, found):
    path = fixture(f"bad/{name}.dpomdp")
    with pytest.raises(DpomdpError) as info:
        read_dpomdp(path)
    error = info.value
    assert isinstance(error, ValueError)
    assert (error.filename, error.line, error.found) == (str(path), line, found)
    assert expected in error.expected
    message = str(error)
    assert "\n" not in message
    assert message.startswith(f"{path}:{line}: expected ")
    assert f"{name}.dpomdp:{line}:" in message
    assert expected in message and f"found '{found}'" in message


def test_end_of_file_is_reported_as_such():
    path = fixture("bad/eof.dpomdp")
    with pytest.raises(DpomdpError) as info:
        read_dpomdp(path)
    assert info.value.found is None
    assert str(info.value) == (
        f"{path}:6: expected a row of 2 numbers or 'uniform' (start distribution) on the next"
        " line, found end of file"
    )


def test_row_sum_error_names_joint_action_state_and_line():
    path = fixture("bad/row_sum.dpomdp")
    with pytest.raises(DpomdpError) as info:
        read_dpomdp(path)
    assert str(info.value) == (
        f"{path}:17: T probabilities for joint action (go, stay) and state left sum to 0.9,"
        " expected 1"
    )
    assert (info.value.line, info.value.found, info.value.expected) == (17, "0.9", "1")


def test_rows_never_set_have_no_line():
    path = fixture("bad/unset_rows.dpomdp")
    with pytest.raises(DpomdpError) as info:
        read_dpomdp(path)
    assert info.value.line is None
    assert str(info.value).startswith(
        f"{path}: O probabilities for joint action (stay, stay) and end state right sum to 0,"
    )


def test_start_sum_error():
    with pytest.raises(DpomdpError, match=r"start_sum.dpomdp:7: start probabilities sum to 0.6"):
        read_dpomdp(fixture("bad/start_sum.dpomdp"))


def test_error_pickles_and_parse_uses_given_filename():
    with pytest.raises(DpomdpError) as info:
        parse_dpomdp("agents: 2\nvalues: reward\n", filename="mine.dpomdp")
    assert str(info.value) == "mine.dpomdp:2: expected 'discount:', found 'values:'"
    copy = pickle.loads(pickle.dumps(info.value))
    assert str(copy) == str(info.value) and copy.line == 2


# --------------------------------------------------------------------- lenient mode


def test_lenient_skips_out_of_range_entries():
    with pytest.warns(UserWarning, match=r"out_of_range.dpomdp:20: .*entry skipped"):
        problem = read_dpomdp(fixture("bad/out_of_range.dpomdp"), strict=False)
    np.testing.assert_array_equal(problem.O, read_dpomdp(fixture("minimal.dpomdp")).O)


def test_lenient_renormalises_and_makes_empty_rows_uniform():
    with pytest.warns(UserWarning, match=r"row_sum.dpomdp:17: .*renormalised") as record:
        problem = read_dpomdp(fixture("bad/row_sum.dpomdp"), strict=False)
    assert len(record) == 4  # one per (state, joint action) row
    np.testing.assert_allclose(problem.T[:, 2:, :], 5 / 9 * np.array([1, 0.8]) * np.ones((2, 2, 1)))
    with pytest.warns(UserWarning, match="made uniform"):
        problem = read_dpomdp(fixture("bad/unset_rows.dpomdp"), strict=False)
    np.testing.assert_array_equal(problem.O[:, 1, :], 0.25)
    with pytest.warns(UserWarning, match="start_sum.dpomdp:7"):
        problem = read_dpomdp(fixture("bad/start_sum.dpomdp"), strict=False)
    np.testing.assert_allclose(problem.b0, [0.5, 0.5])
    with pytest.warns(UserWarning, match="start_index.dpomdp:6"):
        problem = read_dpomdp(fixture("bad/start_index.dpomdp"), strict=False)
    np.testing.assert_array_equal(problem.b0, [0.5, 0.5])


def test_lenient_still_rejects_other_errors():
    with pytest.raises(DpomdpError, match="found 'lft'"):
        read_dpomdp(fixture("bad/unknown_state.dpomdp"), strict=False)


# --------------------------------------------------------------------- shared problem files


def test_shared_dectiger_equals_built_in():
    problem = read_quietly(shared_dir() / "dectiger.dpomdp")
    built_in = dectiger()
    assert problem.state_names == built_in.state_names
    assert problem.action_names == built_in.action_names
    assert problem.observation_names == built_in.observation_names
    assert problem.discount == built_in.discount
    for name in ("b0", "T", "O", "R"):
        expected = getattr(built_in, name)
        assert getattr(problem, name).shape == expected.shape
        np.testing.assert_allclose(getattr(problem, name), expected, rtol=0, atol=1e-12)


def test_every_top_level_shared_file_loads():
    files = sorted(shared_dir().glob("*.dpomdp"))
    assert any(f.name == "example.dpomdp" for f in files)
    for path in files:
        if path.name == "example.dpomdp":
            with pytest.warns(UserWarning, match=r"example.dpomdp:\d+: "):
                problem = read_dpomdp(path, strict=False)
        else:
            problem = read_quietly(path)
        assert problem.name == path.stem


def test_shared_example_is_rejected_when_strict():
    path = shared_dir() / "example.dpomdp"
    first_bad = 1 + path.read_text().splitlines().index("T: 1 2 :")
    with pytest.raises(DpomdpError) as info:
        read_dpomdp(path)
    assert info.value.line == first_bad
    assert str(info.value).startswith(f"{path}:{first_bad}: expected an action index of agent 1")


def test_shared_sdms_files():
    sdms = shared_dir() / "sdms"
    if not sdms.is_dir():
        pytest.skip(f"{sdms} not found")
    for name in ("alignment_2x4", "tiger", "wirelessDelay", "wirelessWithOverhead"):
        read_quietly(sdms / f"{name}.dpomdp")
    # this file puts a joint action where the O entry's end state belongs
    with pytest.raises(DpomdpError, match=r"aspirateur.dpomdp:29: expected a state name"):
        read_dpomdp(sdms / "aspirateur.dpomdp", strict=False)


def test_shared_sdms_tiger_is_dectiger_with_reordered_actions():
    sdms_tiger = shared_dir() / "sdms" / "tiger.dpomdp"
    if not sdms_tiger.is_file():
        pytest.skip(f"{sdms_tiger} not found")
    problem, built_in = read_quietly(sdms_tiger), dectiger()
    order = [built_in.action_names[0].index(a) for a in problem.action_names[0]]
    joint = [order[a] * 3 + order[b] for a in range(3) for b in range(3)]
    np.testing.assert_allclose(problem.T, built_in.T[:, joint, :], atol=1e-12)
    np.testing.assert_allclose(problem.O, built_in.O[joint], atol=1e-12)
    np.testing.assert_allclose(problem.R, built_in.R[:, joint], atol=1e-12)
