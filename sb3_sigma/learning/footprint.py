"""How much memory a run, an evaluation or an exact solve will need, from the sizes alone.

Everything here is arithmetic on Python ints (no numpy, no torch, no allocation), so the estimate
of an impossible run (Dec-Tiger at horizon 9 or 20, sigma with 10^12 and more entries) is as
cheap as that of a small one, and :func:`check_memory` can refuse it before anything is built.

The estimate follows what the code allocates (the sizes are those of the trainer and planner,
``wrappers/views.py``, ``core/statistic.py``, ``learning/replay.py``, ``core/policy.py`` and
``core/solve.py``), part by part, with ``S`` states, ``n`` agents, ``A_i``/``O_i``
actions/observations of agent i, ``JA``/``JO`` joint actions/observations,
``n_aoh_i(t) = (A_i O_i)^t``, ``n_oh_i(t) = O_i^t``:

* **networks**: learner (i, t) has input ``in(i, t)`` = the AOH one-hot ``t (A_i + O_i)``
  (1 when the whole input would be empty) + ``|sigma_t|`` (sigma learners) + the rules of agents
  0..i-1, ``sum_{j<i} n_aoh_j(t) A_j`` (sigma-delta); with hidden size ``H = hidden_size(t)`` it
  has ``p = in H + H + H A_i + A_i`` parameters (``in A_i + A_i`` when ``H = 0``). Training holds
  four float32 copies (SB3's online and target nets, the gradient, RMSprop's ``square_avg``; five
  with Adam's two moments, counted, not measured) and
  RMSprop's step makes one temporary of the largest weight (measured: 4 copies steady, 5 at the
  step); loading saved models holds three (online, target, the saved optimizer state) and two
  more of the learner being loaded (measured: 3 steady, 5 while loading).
* **sigma**: ``|sigma_t| = S prod_j n_aoh_j(t)`` (statistic ``aoh``) or ``S prod_j n_oh_j(t)``
  (``oh``). The plan keeps every sigma_t as a float32 row; the update to t+1 holds, in float64,
  sigma_t, the rule-weighted ``[JA, |sigma_t|]`` array and two ``|sigma_{t+1}|`` arrays (the
  matmul result and its transposed copy); the OH update two ``|sigma_t|`` and three
  ``|sigma_{t+1}|``.
* **plan**: the rules of one episode, float64 ``sum_t sum_i n_aoh_i(t) A_i``, the rows of
  earlier agents' rules (sigma-delta), and the largest batched Q-value pass over all histories
  of one learner (two ``[n_aoh, max(H, A)]`` float32 activations plus the rule arrays).
* **history tables**: each view's one-hot table ``[n_aoh_i(t), t (A_i + O_i)]`` float32 (plus
  the int64 digits of the largest while it is built), each view's own fixed simulation policy
  (float64 rules of every agent and step) and its observation space (about 14 bytes per input).
* **replay memory**: int64 histories and actions and float32 rewards ``[capacity, n, h]``, an
  int64 write stamp per slot, with ``--engine numba`` each learner's kept successor values
  (float32 and an int64 stamp per slot), and per step and context (sigma_t, and the rules of
  agents 0..n-2 for sigma-delta) a ``ContextColumn``: three int64 slot arrays and every distinct
  row once, sparsely (8 bytes per non-zero in an arena that may be half free, plus Python
  objects) when at most a quarter of it can be non-zero, else in
  a dense float32 pool of 16 * 2^k rows that grows by doubling (1.5 times its final size while it
  grows). How many rows are distinct cannot be known from the sizes; the bound used is
  documented at :data:`DISTINCT_FRACTION`.
* **minibatches**: one learner step builds float32 ``obs [batch, in(i, t)]`` and
  ``next_obs [batch, in(i, t+1)]`` and a gather temporary of the next input's size.
* **evaluation**: the exact value, best responses and the equilibrium check always use the AOH
  sigma in float64 (also with statistic ``oh``): the best response keeps ``W_0..W_{h-1}`` (each
  ``|sigma_t|``) plus the last update's temporaries; plus the cached transition arrays
  ``[JA, S, S JO]``.
* **base**: the interpreter with numpy, torch, SB3 and TensorBoard loaded, measured at 327 to
  339 MB peak RSS for the smallest runs; rounded up to :data:`BASE_BYTES`.

The parts are added, as if every part peaked at once, which makes the total somewhat
conservative. Against the peak RSS of real Dec-Tiger, relay4 and 2generals runs at h = 1 to 5
(i-DQN, sigma-DQN and sigma-delta-DQN, small and large nets, both statistics, memories of 500
and 20,000) the estimate is 1.0 to 1.3 times the measured peak; against the thesis-size
benchmark runs (``benchmarks/results``) 1.0 to 1.6 times (the most, 1.6, for sigma-DQN with
individual actions at h = 4, whose number of distinct sigma rows is a guess, see
:data:`DISTINCT_FRACTION`); ``evaluate.py`` 1.0 to 1.1 times; ``sb3-sigma solve`` 1.3 to 1.7
times.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

from ..core.evaluation import OPTIMUM_MAX_POLICIES, published_optimum
from ..core.histories import n_aoh
from ..core.inputs import history_width, input_size, rules_size, sigma_size
from ..core.machine import available_memory
from ..core.solve import CHUNK_ENTRIES
from ..core.statistic import BLOCK_TRANSITION_LIMIT
from ..errors import TooLargeError

F32 = 4
F64 = 8
I64 = 8

#: Peak RSS of the interpreter with numpy, torch, SB3 and TensorBoard loaded (a training run or an
#: evaluation of the smallest problem measures 327 to 339 MB).
BASE_BYTES = 350_000_000

#: Peak RSS of ``sb3-sigma solve`` itself (python and numpy, no torch), rounded up.
SOLVE_BASE_BYTES = 60_000_000

#: Python objects per distinct row of a ``ContextColumn`` (dict entries, digest, tuple, arrays).
ROW_OVERHEAD_BYTES = 800

#: How many distinct rows one step's context column may hold, as a fraction of the capacity,
#: with a floor (never more than the capacity, nor than the values the context can take):
#:
#: - ``individual-actions``: the epsilon-soft rules change only when a greedy action changes, so
#:   sigma changes with the networks' argmax. A thesis-size sigma-DQN run (h = 4, capacity
#:   20,000) held about 1,000 distinct dense sigma_3 rows (5 %); the bound takes twice that,
#:   1/10 of the capacity. Early in training almost every episode has a new sigma, so small
#:   memories are full of distinct rows: the floor of 1,024 rows covers them.
#: - deterministic rules (``individual-rules``, ``joint-rules``, ``sequenced``): on top of the
#:   greedy changes every exploring (agent, step), one in ten at epsilon 0.1, draws a new random
#:   rule; the replay memory of a thesis-size sigma-delta-DQN run (h = 5, statistic oh, 85 MB)
#:   implies 2,049 to 4,096 distinct rows in its largest rule column (10 to 20 %): the bound is
#:   1/4 of the capacity, floor 1,024.
DISTINCT_FRACTION = {"individual-actions": 10, "deterministic": 4}
DISTINCT_FLOOR = 1_024

#: How many float64 arrays of a chunk's largest size (the solver's chunks hold at most
#: ``solve.CHUNK_ENTRIES``) the solver holds at once, in halves (its rewards, Q-values and
#: maxima, or the transition-weighted einsum; measured with tracemalloc: 1.3 to 2.3 of them).
CHUNK_HALF_ARRAYS = 5

#: Episodes simulated by the final evaluation (``--final-eval-episodes``, the thesis's 10,000).
SIMULATED_EPISODES = 10_000


_DETERMINISTIC = ("individual-rules", "joint-rules", "sequenced")


# ------------------------------------------------------------------------------------- the result
@dataclass(frozen=True)
class Footprint:
    """An estimate of the peak memory of one process, in bytes per part."""

    parts: dict[str, int]

    @property
    def total(self) -> int:
        return sum(self.parts.values())

    def describe(self) -> str:
        """One line: the total, then the non-empty parts largest first, in human units."""
        parts = sorted(
            ((name, size) for name, size in self.parts.items() if size > 0),
            key=lambda item: -item[1],
        )
        inner = ", ".join(f"{name} {human(size)}" for name, size in parts)
        return f"{human(self.total)} ({inner})" if inner else human(self.total)


def human(n: int) -> str:
    """Bytes in decimal units, one decimal: ``"48.4 GB"``; beyond exabytes ``"5.6e+34 B"``."""
    n = int(n)
    if n < 1_000:
        return f"{n} B"
    for unit, exponent in (("kB", 3), ("MB", 6), ("GB", 9), ("TB", 12), ("PB", 15), ("EB", 18)):
        if n < 10 ** (exponent + 3) - 5 * 10 ** (exponent - 2):  # below what rounds to 1000.0
            return f"{n / 10**exponent:.1f} {unit}"
    exponent = (n.bit_length() - 1) * 30103 // 100000  # floor(log10(n)), or one less
    while 10 ** (exponent + 1) <= n:
        exponent += 1
    mantissa = n // 10 ** (exponent - 1) / 10  # integer division first: no float overflow
    return f"{mantissa:.1f}e+{exponent} B"


# ------------------------------------------------------------------------------------ the sizes
def _input(problem, config, agent: int, t: int) -> int:
    """Input length of learner (agent, t) under ``config``."""
    return input_size(problem, agent, t, config.uses_sigma, config.uses_rules, config.statistic)


def parameters(n_inputs: int, hidden: int, n_actions: int) -> tuple[int, int]:
    """(parameters, entries of the largest weight) of one learner's MLP."""
    if hidden > 0:
        weights = n_inputs * hidden
        return weights + hidden + hidden * n_actions + n_actions, max(weights, hidden * n_actions)
    return n_inputs * n_actions + n_actions, n_inputs * n_actions


def _learners(problem, config):
    """(agent, t, input size, hidden size) of every learner."""
    for i in range(problem.n_agents):
        for t in range(config.horizon):
            yield i, t, _input(problem, config, i, t), int(config.hidden_size(t))


# ------------------------------------------------------------------------------------- the parts
def _networks(problem, config, loaded: bool) -> int:
    total, largest, largest_net = 0, 0, 0
    for i, _t, n_inputs, hidden in _learners(problem, config):
        p, biggest = parameters(n_inputs, hidden, problem.n_actions[i])
        total += p
        largest = max(largest, biggest)
        largest_net = max(largest_net, p)
    state = 2 if config.optimizer == "adam" else 1  # exp_avg and exp_avg_sq, or square_avg
    if loaded:  # online + target + saved optimizer state; the zip's tensors while loading one
        return F32 * ((2 + state) * total + 2 * largest_net)
    return F32 * ((3 + state) * total + largest)  # online + target + gradient + state; temporary


def _sigma_update(problem, t: int, statistic: str) -> int:
    """Peak bytes of one sigma update from t to t+1, the input sigma included."""
    now, nxt = sigma_size(problem, t, statistic), sigma_size(problem, t + 1, statistic)
    if statistic == "oh":
        return F64 * (2 * now + 3 * nxt)
    return F64 * ((1 + problem.n_joint_actions) * now + 2 * nxt)


def _sigma(problem, config) -> int:
    """The planner's sigma: every sigma_t as a float32 row (for learners that see it), plus the
    largest update, plus (``expected_rewards``) the reward tables' largest temporary, a float64
    sigma with one agent's actions as an extra axis."""
    if not (config.uses_sigma or config.expected_rewards):
        return 0
    h, statistic = config.horizon, config.statistic
    sizes = [sigma_size(problem, t, statistic) for t in range(h)]
    row = F32 if config.uses_sigma else 0
    tables = F64 * max(problem.n_actions) * sizes[-1] if config.expected_rewards else 0
    # At the last step: every row, the tracker's sigma and one agent's context copy.
    peak = row * sum(sizes) + (F64 + row) * sizes[-1] + tables
    for t in range(h - 1):  # while updating t -> t+1 the rows of 0..t are kept
        peak = max(peak, row * sum(sizes[: t + 1]) + _sigma_update(problem, t, statistic))
    return peak


def _plan(problem, config) -> int:
    """One episode's rules and earlier agents' rule rows, and the largest Q-value pass."""
    h, n = config.horizon, problem.n_agents
    rules = F64 * sum(
        n_aoh(A, O, t) * A
        for t in range(h)
        for A, O in zip(problem.n_actions, problem.n_observations, strict=True)
    )
    rule_rows = 2 * F32 * sum(rules_size(problem, t, n - 1) for t in range(h))
    rule_rows = rule_rows if config.uses_rules else 0
    passes = 0
    for i, t, _n_inputs, hidden in _learners(problem, config):
        A, O = problem.n_actions[i], problem.n_observations[i]
        histories = n_aoh(A, O, t)
        width = max(hidden, A)
        passes = max(passes, F32 * histories * (2 * width + A) + F64 * histories * (1 + 2 * A))
    return rules + rule_rows + passes


def _history_tables(problem, config) -> int:
    """One-hot AOH tables, each view's own simulation policy, observation spaces."""
    h = config.horizon
    pairs = _pairs(problem)
    policy = F64 * sum(n_aoh(A, O, t) * A for t in range(h) for A, O in pairs)
    total, building = 0, 0
    for i, t, n_inputs, _hidden in _learners(problem, config):
        A, O = pairs[i]
        histories = n_aoh(A, O, t)
        table = F32 * histories * history_width(problem, i, t) if t else F32
        building = max(building, I64 * histories * (1 + 4 * t))  # digits and their temporaries
        total += table + policy + 14 * n_inputs
    return total + building


def _capped_power_product(powers: Iterable[tuple[int, int]], cap: int) -> int:
    """``min(prod base^exponent, cap)`` without computing astronomically large powers."""
    powers = [(base, exponent) for base, exponent in powers if base > 1 and exponent > 0]
    try:
        bits = sum(exponent * math.log2(base) for base, exponent in powers)
    except OverflowError:  # an exponent beyond floats: far above any cap
        return cap
    if bits > math.log2(cap) + 1:
        return cap
    return min(math.prod(base**exponent for base, exponent in powers), cap)


def _distinct_rows(config, possible: int) -> int:
    """How many distinct rows one context column holds (see :data:`DISTINCT_FRACTION`)."""
    capacity = config.buffer_size
    key = "individual-actions" if config.exploration == "individual-actions" else "deterministic"
    realistic = max(DISTINCT_FLOOR, -(-capacity // DISTINCT_FRACTION[key]))
    return max(1, min(capacity, possible, realistic))


def _pool_rows(rows: int) -> int:
    """Rows of a dense pool holding ``rows`` rows: it starts at 16 and doubles."""
    pool = 16
    while pool < rows:
        pool *= 2
    return pool


def _column(config, size: int, rows: int, nonzero: int) -> tuple[int, int]:
    """(steady bytes, extra bytes while growing) of one ``ContextColumn``."""
    slots = 3 * I64 * config.buffer_size
    if 4 * nonzero <= size:  # sparse: values float32 + indices int32, in an arena up to half free
        return slots + rows * (16 * nonzero + ROW_OVERHEAD_BYTES), 0
    pool = _pool_rows(rows)
    steady = slots + F32 * size * pool + rows * ROW_OVERHEAD_BYTES + 40 * pool
    return steady, F32 * size * pool // 2  # the old pool while the doubled one is written


def _replay(problem, config) -> int:
    h, n, capacity = config.horizon, problem.n_agents, config.buffer_size
    total = (2 * I64 + F32) * capacity * n * h + I64 * capacity  # and each slot's write stamp
    if config.resolved_engine == "numba":  # each learner's kept successor values and their stamps
        total += (F32 + I64) * capacity * n * (h - 1)
    deterministic = config.exploration in _DETERMINISTIC
    columns = []
    if config.uses_sigma:
        for t in range(h):
            size = sigma_size(problem, t, config.statistic)
            if deterministic:  # the joint deterministic OH policies up to t-1
                powers = [(A, O**k) for k in range(t) for A, O in _pairs(problem)]
            else:  # the greedy rules over all AOHs up to t-1
                powers = [(A, n_aoh(A, O, k)) for k in range(t) for A, O in _pairs(problem)]
            possible = _capped_power_product(powers, capacity)
            nonzero = size
            if deterministic:  # one AOH per OH has mass (for statistic oh that is every entry)
                nonzero = min(size, sigma_size(problem, t, "oh"))
            columns.append(_column(config, size, _distinct_rows(config, possible), nonzero))
    if config.uses_rules:
        for t in range(h):
            size = rules_size(problem, t, n - 1)
            group = _pairs(problem)[: n - 1]
            possible = _capped_power_product([(A, n_aoh(A, O, t)) for A, O in group], capacity)
            nonzero = sum(n_aoh(A, O, t) for A, O in group)  # one-hot rows
            columns.append(_column(config, size, _distinct_rows(config, possible), nonzero))
    total += sum(steady for steady, _ in columns)
    return total + max((growing for _, growing in columns), default=0)


def _minibatches(problem, config) -> int:
    h, peak = config.horizon, 0
    for i, t, n_inputs, _hidden in _learners(problem, config):
        following = _input(problem, config, i, t + 1) if t + 1 < h else 1
        peak = max(peak, n_inputs + 2 * following)
    return F32 * config.batch_size * peak


def _transitions(problem) -> int:
    """The cached ``P[ja, s, s' jo]`` and, when small enough, the block transition."""
    S, JA, JO = problem.n_states, problem.n_joint_actions, problem.n_joint_observations
    block = S * S * JA * JO * problem.n_actions[-1]
    return F64 * (JA * S * S * JO + (2 * block if block <= BLOCK_TRANSITION_LIMIT else 0))


def _exact_evaluation(problem, horizon: int) -> int:
    """Exact value, every agent's best response and the equilibrium check (AOH sigma, float64)."""
    sizes = [sigma_size(problem, t, "aoh") for t in range(horizon)]
    backward = F64 * (sum(sizes) + sizes[-1])  # W_0..W_{h-1} and one einsum copy
    forward = F64 * sizes[0]
    if horizon > 1:
        last_update = F64 * (problem.n_joint_actions * sizes[-2] + 2 * sizes[-1])
        forward = F64 * sum(sizes[:-1]) + last_update
    episodes = F64 * SIMULATED_EPISODES * (4 + 2 * problem.n_agents + max(problem.n_actions))
    return max(forward, backward) + _transitions(problem) + episodes


def _trainer_solves(problem, horizon: int) -> bool:
    """Whether the trainer computes the optimum (``evaluation.known_optimum``)."""
    published = published_optimum(problem, horizon) is not None
    return not published and _count_policies(problem, horizon, OPTIMUM_MAX_POLICIES) is not None


def _evaluation(problem, config) -> int:
    h = config.horizon
    total = _exact_evaluation(problem, h)
    if getattr(config, "force_policy", None):  # reachable_follows rolls sigma on to sigma_h
        total = max(total, F64 * (sum(sigma_size(problem, t, "aoh") for t in range(h + 1))))
    if _trainer_solves(problem, h):
        total = max(total, _enumeration(problem, h, OPTIMUM_MAX_POLICIES))
    return total


def _pairs(problem) -> list[tuple[int, int]]:
    return list(zip(problem.n_actions, problem.n_observations, strict=True))


# ------------------------------------------------------------------------------------ the solver
def _count_policies(problem, horizon: int, limit: int) -> int | None:
    """Deterministic OH policies of agents 0..n-2 (``solve.count_policies``), ``None`` above
    ``limit`` (decided from logarithms first, so a huge count is never computed)."""
    group = _pairs(problem)[: problem.n_agents - 1]
    powers = [(A, sum(O**t for t in range(horizon))) for A, O in group]
    counted = _capped_power_product(powers, limit + 1)
    return None if counted > limit else counted


def _chunk_entries(problem, horizon: int, size: int, suffix: list[int], oh_counts) -> int:
    """``_GroupEnumeration._chunk_entries``: the largest array of a chunk of ``size`` policies."""
    S, A_last, O_last = problem.n_states, problem.n_actions[-1], problem.n_observations[-1]
    biggest = size * n_aoh(A_last, O_last, horizon - 1) * A_last
    for t in range(horizon - 1):
        prefixes = size // suffix[t + 1] + 2
        update = S * S * math.prod(oh_counts[t]) * problem.n_joint_observations * A_last
        biggest = max(biggest, prefixes * update * n_aoh(A_last, O_last, t))
    return biggest


def _enumeration(problem, horizon: int, max_policies: int) -> int:
    """Bytes of the solver's enumeration (values of all policies plus one chunk's arrays, then
    the exact evaluation of the optimum); 0 when it refuses (more than ``max_policies``)."""
    n_policies = _count_policies(problem, horizon, max_policies)
    if n_policies is None:
        return 0
    group = _pairs(problem)[: problem.n_agents - 1]
    oh_counts = [[O**t for _A, O in group] for t in range(horizon)]
    choices = [
        math.prod(A**k for (A, _O), k in zip(group, counts, strict=True)) for counts in oh_counts
    ]
    suffix = [math.prod(choices[t:]) for t in range(horizon + 1)]
    # solve.chunks halves the size (rounding up) until a chunk fits or holds one policy: after k
    # halvings it is ceil(n / 2^k), and the entries shrink with k, so k is found by bisection.
    low, high = 0, n_policies.bit_length()
    while low < high:
        k = (low + high) // 2
        size = -(-n_policies // 2**k)
        if size <= 1 or _chunk_entries(problem, horizon, size, suffix, oh_counts) <= CHUNK_ENTRIES:
            high = k
        else:
            low = k + 1
    size = -(-n_policies // 2**low)
    if size >= choices[-1]:  # whole last-step subtrees per chunk
        size -= size % choices[-1]
    chunk = F64 * CHUNK_HALF_ARRAYS * _chunk_entries(problem, horizon, size, suffix, oh_counts) // 2
    S, JA, JO = problem.n_states, problem.n_joint_actions, problem.n_joint_observations
    values = 2 * F64 * n_policies  # the chunks' values and their concatenation
    return max(values + chunk + F64 * JA * S * S * JO, _exact_evaluation(problem, horizon))


# ------------------------------------------------------------------------------ the three uses
def run_footprint(problem, config, n_seeds: int = 1) -> Footprint:
    """Peak memory of a training run (``train.py``) with ``config`` on ``problem``, for
    ``n_seeds`` seeds trained in one process (``--seeds``): every per-seed part times K (the
    memory's contexts that seeds share, such as sigma_0, are counted once per seed, so a batch's
    estimate is an upper bound)."""
    K = n_seeds
    return Footprint(
        {
            "networks": K * _networks(problem, config, loaded=False),
            "sigma": K * _sigma(problem, config),
            "plan": K * _plan(problem, config),
            "history tables": _history_tables(problem, config),
            "replay memory": K * _replay(problem, config),
            "minibatches": K * _minibatches(problem, config),
            "evaluation": K * _evaluation(problem, config),
            "base": BASE_BYTES,
        }
    )


def evaluation_footprint(problem, config) -> Footprint:
    """Peak memory of ``evaluate.py`` on a run made with ``config``: the saved networks (no
    replay memory, no training), the greedy plan, the exact evaluation and equilibrium check."""
    return Footprint(
        {
            "networks": _networks(problem, config, loaded=True),
            "sigma": _sigma(problem, config),
            "plan": _plan(problem, config),
            "history tables": _history_tables(problem, config),
            "evaluation": _evaluation(problem, config),
            "base": BASE_BYTES,
        }
    )


def solve_footprint(problem, horizon: int, max_policies: int) -> Footprint:
    """Peak memory of ``sb3-sigma solve``. When the enumeration exceeds ``max_policies`` the
    solver refuses before allocating anything, so only the base is counted."""
    return Footprint(
        {"enumeration": _enumeration(problem, horizon, max_policies), "base": SOLVE_BASE_BYTES}
    )


# --------------------------------------------------------------------------- what is available
def check_memory(footprint: Footprint, limit: int | None, what: str, fixes: str) -> None:
    """Refuse, in one line, what would need more memory than ``limit`` bytes (``--max-memory``)
    or, without a limit, than :func:`available_memory`.

    :raises TooLargeError: ``footprint.total`` is above the limit.
    """
    allowed = available_memory() if limit is None else int(limit)
    if footprint.total <= allowed:
        return
    where = "available" if limit is None else "allowed by --max-memory"
    message = (
        f"{what} would need about {footprint.describe()}, more than the {human(allowed)} "
        f"{where}; {fixes}"
    )
    raise TooLargeError(" ".join(message.splitlines()))


#: The ways out of a run that does not fit.
RUN_FIXES = (
    "use --statistic oh (with deterministic rules), --learner idqn, a smaller --horizon or "
    "--buffer-size, or raise --max-memory"
)


def check_run_size(problem, config, what: str = "this run", n_seeds: int = 1) -> None:
    """Refuse, before anything is allocated, a training run of ``n_seeds`` seeds at once that
    would not fit in memory (``config.max_memory`` GB, or what is available).

    :raises TooLargeError: one line with the estimate and the ways out.
    """
    limit = None if config.max_memory is None else int(config.max_memory * 1e9)
    fixes = RUN_FIXES if n_seeds == 1 else f"train fewer --seeds at once, {RUN_FIXES}"
    what = what if n_seeds == 1 else f"{what} ({n_seeds} seeds at once)"
    check_memory(run_footprint(problem, config, n_seeds), limit, what, fixes)


def check_evaluation_size(problem, config, max_memory: float | None = None) -> None:
    """Refuse, before any model is loaded, an evaluation of a run made with ``config`` that
    would not fit in memory (``max_memory`` GB, or what is available).

    :raises TooLargeError: one line with the estimate and the ways out.
    """
    limit = None if max_memory is None else int(max_memory * 1e9)
    fixes = "evaluate on a machine with more memory, or raise --max-memory"
    check_memory(evaluation_footprint(problem, config), limit, "this evaluation", fixes)
