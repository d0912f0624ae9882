import numpy as np
import pytest

from sb3_sigma.core.histories import (
    aoh_actions,
    aoh_digits,
    aoh_encoding,
    aoh_observations,
    aoh_to_oh,
    decode_aoh,
    decode_oh,
    extend_aoh,
    extend_oh,
    format_aoh,
    format_oh,
    n_aoh,
    n_joint_aoh,
    n_joint_oh,
    n_oh,
    oh_policy_aohs,
)
from sb3_sigma.core.problems import dectiger

A, O = 3, 2  # Dec-Tiger: listen, open-left, open-right; hear-left, hear-right
LI, OL, OR = 0, 1, 2
HL, HR = 0, 1


def test_counts_for_dectiger():
    assert [n_aoh(A, O, t) for t in range(5)] == [1, 6, 36, 216, 1296]
    assert [n_oh(O, t) for t in range(5)] == [1, 2, 4, 8, 16]
    assert n_joint_aoh((3, 3), (2, 2), 3) == 6**6
    assert n_joint_oh((2, 2), 3) == 64
    assert n_joint_aoh((2, 3, 2), (2, 2, 3), 1) == 4 * 6 * 6


def test_index_of_listen_hearleft_openleft_hearright():
    index = extend_aoh(extend_aoh(0, LI, HL, A, O), OL, HR, A, O)
    assert index == (LI * O + HL) * (A * O) + OL * O + HR == 3
    assert decode_aoh(index, A, O, 2) == [(LI, HL), (OL, HR)]
    assert extend_oh(extend_oh(0, HR, O), HL, O) == 2
    assert decode_oh(2, O, 2) == [HR, HL]


def test_decode_round_trips_every_history():
    for t in range(4):
        for index in range(n_aoh(A, O, t)):
            rebuilt = 0
            for a, o in decode_aoh(index, A, O, t):
                rebuilt = extend_aoh(rebuilt, a, o, A, O)
            assert rebuilt == index
    assert decode_aoh(0, A, O, 0) == []


def test_decode_rejects_out_of_range():
    with pytest.raises(ValueError, match="out of range"):
        decode_aoh(36, A, O, 2)
    with pytest.raises(ValueError, match="out of range"):
        decode_oh(-1, O, 1)


def test_digit_arrays_match_decode():
    t = 3
    actions, observations = aoh_actions(A, O, t), aoh_observations(A, O, t)
    assert actions.shape == observations.shape == (216, 3)
    assert aoh_digits(A, O, t).dtype == np.int64
    for index in (0, 1, 77, 215):
        pairs = decode_aoh(index, A, O, t)
        assert actions[index].tolist() == [a for a, _ in pairs]
        assert observations[index].tolist() == [o for _, o in pairs]


def test_encoding_shapes_and_exact_row():
    assert aoh_encoding(A, O, 0).shape == (1, 0)
    assert aoh_encoding(A, O, 1).shape == (6, 5)
    encoding = aoh_encoding(A, O, 2)
    assert encoding.shape == (36, 10)
    assert encoding.dtype == np.float32
    # (listen, hear-left, open-left, hear-right) is AOH 3.
    expected = [1, 0, 0, 1, 0, 0, 1, 0, 0, 1]
    np.testing.assert_array_equal(encoding[3], np.array(expected, dtype=np.float32))
    np.testing.assert_array_equal(encoding[0], [1, 0, 0, 1, 0, 1, 0, 0, 1, 0])
    np.testing.assert_array_equal(encoding.sum(axis=1), 4)
    assert len({row.tobytes() for row in encoding}) == 36


def test_encoding_of_every_row_follows_decode():
    t = 3
    encoding = aoh_encoding(A, O, t)
    for index in range(n_aoh(A, O, t)):
        row = np.zeros((t, A + O), dtype=np.float32)
        for k, (a, o) in enumerate(decode_aoh(index, A, O, t)):
            row[k, a] = row[k, A + o] = 1
        np.testing.assert_array_equal(encoding[index], row.reshape(-1))


def test_aoh_to_oh():
    mapping = aoh_to_oh(A, O, 2)
    assert mapping.shape == (36,) and mapping.dtype == np.int64
    for index in range(36):
        observations = [o for _, o in decode_aoh(index, A, O, 2)]
        assert mapping[index] == observations[0] * O + observations[1]
    np.testing.assert_array_equal(aoh_to_oh(A, O, 0), [0])


def test_oh_policy_aohs_follow_own_actions():
    policy = [np.array([OL]), np.array([LI, OR])]
    reached = oh_policy_aohs(policy, A, O, 2)
    assert reached.shape == (4,)
    for oh in range(4):
        o1, o2 = decode_oh(oh, O, 2)
        assert decode_aoh(int(reached[oh]), A, O, 2) == [(OL, o1), (policy[1][o1], o2)]
    np.testing.assert_array_equal(oh_policy_aohs(policy, A, O, 0), [0])


def test_formatting_with_names():
    problem = dectiger()
    names_a, names_o = problem.action_names[0], problem.observation_names[0]
    assert format_aoh(3, names_a, names_o, 2) == "listen,hear-left,open-left,hear-right"
    assert format_aoh(0, names_a, names_o, 0) == "-"
    assert format_oh(2, names_o, 2) == "hear-right,hear-left"
    assert format_oh(0, names_o, 0) == "-"
