"""An exact lazy RMSprop: torch's RMSprop, except that a stacked weight's columns (input features)
with no gradient in a step are not visited.

For a weight ``W [K, out, in]`` (K seeds' first layers, see
:mod:`~sb3_sigma.learning.seed_batch`) a column ``W[k, :, c]`` whose input is zero in every row
of seed k's minibatch has a zero gradient, and dense RMSprop (no momentum, not centered, no weight
decay) then only decays its square average, ``v <- alpha v``, and leaves the weight where it is
(``w - lr * 0 / (sqrt(v) + eps) = w``). :class:`LazyRMSprop` records, per seed and column, the
step at which ``v`` was last brought up to date and applies the ``k`` missed decays at once,
``v <- alpha^k v``: with the step's own decay (``alpha^(k+1)``, one factor) when the column
next has a gradient, or to a copy when the state is read
(:meth:`LazyRMSprop.state_dict`, which is what saving and exporting a seed call; checkpoints
keep the decays pending, :meth:`LazyRMSprop.pending_state_dict`), so what is read is always
torch RMSprop's state to float rounding (``alpha^k`` is one rounding where the dense optimizer
makes k), and reading it never changes a run. A column that has a gradient in every step is
updated bitwise as by torch's RMSprop, and every parameter without a column gradient is stepped
by torch's RMSprop itself.

Each seed's columns are its own (``columns [K, M]``), so a seed's numbers never depend on the
columns its batch companions touch: a padding column (``valid`` false) is left exactly as it was.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch as th
from torch import nn


class LazyRMSprop(th.optim.RMSprop):
    """torch's ``RMSprop`` whose ``lazy`` parameters can take a gradient on some columns only
    (:meth:`set_column_grad`); its ``state_dict`` is exactly torch RMSprop's.

    :param params: the parameters (as torch's ``RMSprop``).
    :param lazy: parameters ``[K, out, in]`` whose columns (last dimension, per seed) may be
        stepped lazily; they must be among ``params``.
    :param kwargs: torch ``RMSprop``'s settings. Lazy parameters need ``momentum = 0``,
        ``centered = False`` and ``weight_decay = 0`` (under either a zero gradient moves the
        weight) and neither ``capturable`` nor ``differentiable``.
    """

    def __init__(self, params: Iterable, lazy: Iterable[nn.Parameter] = (), **kwargs) -> None:
        super().__init__(params, **kwargs)
        self._lazy: dict[th.Tensor, th.Tensor] = {}  # parameter -> last up-to-date step [K, in]
        self._group_of: dict[th.Tensor, dict] = {}
        self._column_grads: dict[th.Tensor, list[tuple]] = {}  # parameter -> its parts
        for parameter in lazy:
            group = next((g for g in self.param_groups if _holds(g, parameter)), None)
            if group is None:
                raise ValueError("a lazy parameter must be one of the optimizer's parameters")
            if group["momentum"] or group["centered"] or group["weight_decay"]:
                raise ValueError(
                    "a lazy RMSprop parameter needs momentum 0, centered False and weight_decay 0"
                )
            if group["capturable"] or group["differentiable"]:
                raise ValueError("a lazy RMSprop parameter cannot be capturable or differentiable")
            if parameter.dim() != 3 or not is_column_major(parameter):
                raise ValueError(
                    "a lazy parameter is [K, out, in] stored column-major (column_major_)"
                )
            self._group_of[parameter] = group
            self._lazy[parameter] = th.zeros(
                parameter.shape[0], parameter.shape[2], dtype=th.int64, device=parameter.device
            )

    def set_column_grad(
        self,
        parameter: nn.Parameter,
        columns: th.Tensor,
        grad: th.Tensor,
        valid: th.Tensor | None = None,
        weight: th.Tensor | None = None,
    ) -> None:
        """Give the next :meth:`step` the gradient of ``parameter`` on some columns only; every
        other column's gradient is zero. ``parameter.grad`` must then be ``None``. Called again
        before the step, it adds another part: its columns must differ from the other parts'
        (per seed), and all parts make one step.

        :param parameter: a lazy parameter ``[K, out, in]``.
        :param columns: per seed, distinct column indices, ``int64 [K, M]``.
        :param grad: the gradient on those columns, ``[K, out, M]``; fastest as the transposed
            view of rows ``[K, M, out]``, the parameter's own layout.
        :param valid: ``bool [K, M]``: false marks a padding column, whose gradient must be zero
            and which is left untouched (``None``: all are valid).
        :param weight: the parameter's current values on those columns, ``[K, out, M]`` (laid
            out as ``grad``), which the step then need not gather; it is overwritten.
        """
        if parameter not in self._lazy:
            raise ValueError("not a lazy parameter of this optimizer")
        self._column_grads.setdefault(parameter, []).append((columns, grad, valid, weight))

    @th.no_grad()
    def step(self, closure=None):
        """One RMSprop step: column gradients lazily, every other gradient by torch's RMSprop."""
        loss = None
        if closure is not None:
            with th.enable_grad():
                loss = closure()
        dense_lazy = [p for p in self._lazy if p.grad is not None]
        for parameter in dense_lazy:
            if parameter in self._column_grads:
                raise ValueError("a lazy parameter has both a dense and a column gradient")
            self._flush(parameter)
        column_grads, self._column_grads = self._column_grads, {}
        for parameter, parts in column_grads.items():
            self._column_step(parameter, parts)
        super().step()
        for parameter in dense_lazy:
            self._lazy[parameter].fill_(self._clock(parameter))
        return loss

    def _state(self, parameter: th.Tensor) -> dict:
        state = self.state[parameter]
        if len(state) == 0:  # as torch's RMSprop initialises it
            state["step"] = th.zeros((), dtype=th.get_default_dtype())
            state["square_avg"] = th.zeros_like(parameter, memory_format=th.preserve_format)
        elif not is_column_major(state["square_avg"]):  # loaded from a row-major state
            state["square_avg"] = th.empty_like(parameter).copy_(state["square_avg"])
        return state

    def _clock(self, parameter: th.Tensor) -> int:
        state = self.state.get(parameter)  # not self.state[...]: that would add an empty state
        return int(state["step"]) if state else 0

    def _column_step(self, parameter: th.Tensor, parts: list[tuple]) -> None:
        group = self._group_of[parameter]
        state = self._state(parameter)
        clock, last = int(state["step"]), self._lazy[parameter]
        K, n_out, n_in = parameter.shape
        square_avg, weights, flat_last = _rows(state["square_avg"]), _rows(parameter), last.view(-1)
        for columns, grad, valid, weight in parts:
            span = column_span(columns, valid)
            if span is not None:  # one range of columns for every seed: stepped in place
                v = state["square_avg"].transpose(1, 2)[:, span]  # views [K, M, out]
                w = parameter.detach().transpose(1, 2)[:, span]
                _update(v, w, grad.transpose(1, 2), clock - last[:, span], group)
                last[:, span] = clock + 1
                continue
            # Seed k's column c is row k * in + c of the [K * in, out] view (column-major).
            rows = (th.arange(K).unsqueeze(1) * n_in + columns).reshape(-1)
            grad = grad.transpose(1, 2).reshape(-1, n_out)
            w = None if weight is None else weight.transpose(1, 2).reshape(-1, n_out)
            if valid is not None and not bool(valid.all()):  # padding columns: not visited
                keep = valid.reshape(-1).nonzero().squeeze(1)
                rows, grad = rows.index_select(0, keep), grad.index_select(0, keep)
                w = None if w is None else w.index_select(0, keep)
            w = weights.index_select(0, rows) if w is None else w
            v = square_avg.index_select(0, rows)
            _update(v, w, grad, clock - flat_last.index_select(0, rows), group)
            square_avg.index_copy_(0, rows, v)
            weights.index_copy_(0, rows, w)
            flat_last.index_fill_(0, rows, clock + 1)
        state["step"] += 1

    def _flush(self, parameter: th.Tensor) -> None:
        """Apply every missed decay of ``parameter`` (its state is then torch RMSprop's)."""
        state = self.state.get(parameter)
        if not state:
            return
        last, clock = self._lazy[parameter], int(state["step"])
        lag = clock - last
        if bool((lag > 0).any()):
            square_avg = self._state(parameter)["square_avg"]
            square_avg.mul_(
                _decay(self._group_of[parameter]["alpha"], lag, square_avg.dtype)[:, None]
            )
        last.fill_(clock)

    def flush(self) -> None:
        """Apply every missed decay: the state is then exactly what it is read as."""
        for parameter in self._lazy:
            self._flush(parameter)

    def state_dict(self) -> dict:
        """torch RMSprop's state dict, every missed decay applied to a copy: reading the state
        (saving, exporting a seed) never changes the live state, so it never changes a run's
        numbers. (Call :meth:`flush` first for a live state equal to what is read.)"""
        packed = super().state_dict()
        order = [parameter for group in self.param_groups for parameter in group["params"]]
        for index, parameter in enumerate(order):
            if parameter in self._lazy and packed["state"].get(index):  # stepped at least once
                entry = dict(packed["state"][index])
                entry["square_avg"] = self._flushed(parameter)
                packed["state"][index] = entry
        return packed

    def _flushed(self, parameter: th.Tensor) -> th.Tensor:
        state = self.state[parameter]
        lag = int(state["step"]) - self._lazy[parameter]
        decay = _decay(self._group_of[parameter]["alpha"], lag, state["square_avg"].dtype)
        return state["square_avg"] * decay[:, None]

    def _regroup(self) -> None:
        """Point every lazy parameter at its group again: torch's ``load_state_dict`` replaces
        the group dicts, and a lazy step must read the live group (a step size schedule
        writes its ``lr`` there)."""
        for parameter in self._group_of:
            self._group_of[parameter] = next(g for g in self.param_groups if _holds(g, parameter))

    def load_state_dict(self, state_dict: dict) -> None:
        """torch RMSprop's ``load_state_dict``; the loaded state has nothing pending."""
        super().load_state_dict(state_dict)
        self._regroup()
        for parameter, last in self._lazy.items():
            last.fill_(self._clock(parameter))

    def hold_seeds(self, seeds: th.Tensor) -> tuple[list[int], list[th.Tensor]]:
        """Before steps that seeds ``seeds`` (indices) sit out: the clocks and, per lazy
        parameter, when each of their columns was last brought up to date."""
        clocks = [self._clock(parameter) for parameter in self._lazy]
        return clocks, [last[seeds] for last in self._lazy.values()]

    def put_back_seeds(self, seeds: th.Tensor, held: tuple[list[int], list[th.Tensor]]) -> None:
        """After those steps (their parameters and square averages already put back): shift
        their columns' last update by the steps they sat out, so that each column's pending
        decays (``clock - last``) are what they were, as if the steps had never happened."""
        for (parameter, last), clock, saved in zip(self._lazy.items(), *held, strict=True):
            last[seeds] = saved + (self._clock(parameter) - clock)

    def pending_state_dict(self) -> dict:
        """The live state with its decays still pending, and when each column was last brought
        up to date: what a checkpoint holds, so that a resumed run rounds exactly as the
        uninterrupted one (:meth:`load_pending_state_dict`)."""
        return {
            "optimizer": super().state_dict(),
            "last": [last.clone() for last in self._lazy.values()],
        }

    def load_pending_state_dict(self, state: dict) -> None:
        """Restore :meth:`pending_state_dict`."""
        super().load_state_dict(state["optimizer"])
        self._regroup()
        for last, saved in zip(self._lazy.values(), state["last"], strict=True):
            last.copy_(saved)


def column_span(columns: th.Tensor, valid: th.Tensor | None = None) -> slice | None:
    """``slice(start, stop)`` when every seed's ``columns`` (``int64 [K, M]``) are exactly
    ``start, ..., stop - 1`` and all valid, else ``None``: then their rows of a column-major
    weight are a view, with nothing to gather."""
    if columns.shape[1] == 0 or (valid is not None and not bool(valid.all())):
        return None
    start = int(columns[0, 0])
    expected = th.arange(start, start + columns.shape[1], dtype=columns.dtype)
    return slice(start, start + columns.shape[1]) if bool((columns == expected).all()) else None


def column_major_(parameter: nn.Parameter) -> nn.Parameter:
    """Store a ``[K, out, in]`` parameter column-major (as ``[K, in, out]`` transposed), in
    place, keeping its values: then seed k's column c is one contiguous row, which is what a
    lazy step gathers and writes back. Its gradient and optimizer state take the same layout."""
    if not is_column_major(parameter):
        parameter.data = parameter.data.transpose(1, 2).contiguous().transpose(1, 2)
    return parameter


def is_column_major(tensor: th.Tensor) -> bool:
    """``tensor [K, out, in]`` is stored as ``[K, in, out]`` transposed."""
    return tensor.transpose(1, 2).is_contiguous()


def _rows(tensor: th.Tensor) -> th.Tensor:
    """A column-major ``[K, out, in]`` tensor as its ``[K * in, out]`` rows (a view)."""
    return tensor.transpose(1, 2).view(-1, tensor.shape[1])


def _holds(group: dict, parameter: th.Tensor) -> bool:
    return any(p is parameter for p in group["params"])


def _update(v: th.Tensor, w: th.Tensor, grad: th.Tensor, lag: th.Tensor, group: dict) -> None:
    """One RMSprop step, in place, of square averages ``v`` and weights ``w`` (rows, ``[..., out]``)
    whose last ``lag`` decays (``[...]``) were missed: those and this step's decay in one
    factor, ``alpha ** (lag + 1)`` (with no lag it is alpha), then torch's update."""
    alpha = group["alpha"]
    if group["maximize"]:
        grad = -grad
    v.mul_(_decay(alpha, lag + 1, v.dtype).unsqueeze(-1))
    v.addcmul_(grad, grad, value=1 - alpha)
    w.addcdiv_(grad, v.sqrt().add_(group["eps"]), value=-group["lr"])


def _decay(alpha: float, lag: th.Tensor, dtype: th.dtype) -> th.Tensor:
    """``alpha ** lag``, computed in float64 and rounded once."""
    return th.pow(th.tensor(alpha, dtype=th.float64), lag.to(th.float64)).to(dtype)
