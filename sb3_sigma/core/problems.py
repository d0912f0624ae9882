"""The built-in problems (Dec-Tiger), their published optima, and :func:`load_problem`, which
also reads MADP ``.dpomdp`` files (:mod:`sb3_sigma.core.dpomdp`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import ProblemError
from .dpomdp import read_dpomdp
from .problem import DecPOMDP

#: Published optimal values of the built-in Dec-Tiger, undiscounted.
DECTIGER_OPTIMUM = {1: -2.0, 2: -4.0, 3: 5.190812, 4: 4.8028, 5: 7.0265}


def dectiger(discount: float = 1.0) -> DecPOMDP:
    """The Dec-Tiger problem (Nair et al. 2003), as in thesis section 5.2."""
    listen, n_actions = 0, 3
    states = ["tiger-left", "tiger-right"]
    actions = [["listen", "open-left", "open-right"] for _ in range(2)]
    observations = [["hear-left", "hear-right"] for _ in range(2)]
    JA = n_actions * n_actions
    listen_listen = listen * n_actions + listen

    T = np.full((2, JA, 2), 0.5)
    T[:, listen_listen, :] = np.eye(2)

    O = np.full((JA, 2, 4), 0.25)
    hear_correct = np.array([[0.85, 0.15], [0.15, 0.85]])  # [s', o]
    O[listen_listen] = np.einsum("sa,sb->sab", hear_correct, hear_correct).reshape(2, 4)

    # Li, OL, OR for (agent 1, agent 2); columns (tiger-left, tiger-right).
    table = {
        (0, 0): (-2, -2), (0, 1): (-101, 9), (0, 2): (9, -101),
        (1, 0): (-101, 9), (1, 1): (-50, 20), (1, 2): (-100, -100),
        (2, 0): (9, -101), (2, 1): (-100, -100), (2, 2): (20, -50),
    }  # fmt: skip
    R = np.zeros((2, JA))
    for (a1, a2), (r_left, r_right) in table.items():
        R[:, a1 * n_actions + a2] = (r_left, r_right)
    return DecPOMDP(
        name="dectiger",
        state_names=states,
        action_names=actions,
        observation_names=observations,
        b0=np.array([0.5, 0.5]),
        T=T,
        O=O,
        R=R,
        discount=discount,
    ).validate()


BUILT_IN = {"dectiger": dectiger}
#: The folder at the repository's root that holds MADP's ``.dpomdp`` files (not part of the
#: repository; a folder or a link to one): experiment files name them ``problems/NAME.dpomdp``.
PROBLEMS_DIR = "problems"


def load_problem(
    name_or_path: str | Path, discount: float | None = None, strict: bool = True
) -> DecPOMDP:
    """Load a built-in problem by name or a MADP ``.dpomdp`` file by path.

    :param name_or_path: ``"dectiger"`` or the path of a ``.dpomdp`` file.
    :param discount: overrides the file's discount when given (published finite-horizon values
        are undiscounted, whatever the file states).
    :param strict: reject out-of-range entries and distributions that do not sum to 1; with
        ``False`` they are skipped or renormalised with a warning (:mod:`sb3_sigma.core.dpomdp`).
    :raises DpomdpError: a malformed file, naming file, line, what was found and what was expected.
    :raises ProblemError: neither a built-in name nor an existing file; a missing file of
        :data:`PROBLEMS_DIR` says where MADP's files go.
    """
    key = str(name_or_path)
    if key in BUILT_IN:
        return BUILT_IN[key]().with_discount(discount)
    path = Path(key)
    if not path.is_file() and path.parent.name == PROBLEMS_DIR:
        raise ProblemError(
            f"no problem file {key}: MADP's problem files are not part of the repository; put "
            f"{path.name} in {path.parent}/ (or make {PROBLEMS_DIR} a link to the folder of "
            "your copy), see docs/problems.md"
        )
    if not path.is_file():
        raise ProblemError(
            f"no problem {key!r}: not a built-in ({', '.join(BUILT_IN)}) and no such file; "
            "give a built-in name or the path of a .dpomdp file"
        )
    return read_dpomdp(path, strict=strict).with_discount(discount)
