"""K independent seeds' Q-networks as stacked parameters: one SB3 policy for K runs at once.

:class:`SeedBatchedQNetwork` has exactly the architecture of SB3's ``MlpPolicy`` Q-network
(``create_mlp``: Linear, activation, ..., Linear; ``net_arch=[hidden]`` or ``[]``), but every
parameter carries a leading seed dimension: weights ``[K, out, in]``, biases ``[K, out]``. Its
forward pass maps ``[K, B, in]`` to ``[K, B, A]`` with one ``torch.baddbmm`` per layer, so one
forward/backward/RMSprop step trains all K seeds. Nothing couples the seeds: every operation is
per slice, and RMSprop is elementwise, so a loss summed over seeds gives each seed exactly its own
gradient and optimizer state.

**Initialisation.** Seed k's slice is drawn from its own ``torch.Generator`` seeded with
``seeds[k]``, layer by layer in ``create_mlp``'s order, each layer exactly as
``nn.Linear.reset_parameters`` draws it (weight: ``kaiming_uniform_(a=sqrt(5))``, then bias:
``uniform_(-1/sqrt(fan_in), 1/sqrt(fan_in))``). So a seed's initial parameters depend on its
own seed only, never on its companions or on the global RNG, and they are exactly those of SB3's
standard ``MlpPolicy`` built right after ``torch.manual_seed(seeds[k])``, which is what SB3's
``DQN(..., seed=seeds[k])`` does (tested). ``weight_init="glorot"`` draws Keras's default instead
(``Dense``: Glorot-uniform weights, zero biases), from the same generator.

Why ``baddbmm`` on feature-major columns (``W x + b`` per seed, see :class:`BatchedLinear`): it
was the fastest form measured on one CPU thread (torch 2.13; one RMSprop TD step, batch 50): as
fast as ``baddbmm`` on rows, and 10-30 % faster than ``einsum`` or ``matmul`` plus bias, at
10 inputs; 2.2 times faster than any of them at 2,602 inputs and K = 50 (3.4 against 7.6-7.8 ms).
And every seed's slice of its forward pass, backward pass and RMSprop step is bitwise what the
same seed computes alone, at any K (tested). The time of one TD step at K = 1, 10, 50:
``python benchmarks/td_step.py``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.dqn.policies import DQNPolicy
from torch import nn

from .config import WEIGHT_INITS
from .lazy_rmsprop import column_span

if TYPE_CHECKING:
    from .replay import SparseInputs


class BatchedLinear(nn.Module):
    """K independent ``nn.Linear(in_features, out_features)`` layers, one per seed.

    It works on feature-major columns, ``[K, in, B] -> [K, out, B]`` (``W_k x_k + b_k`` for every
    seed k at once), so that autograd forms each weight's gradient as ``grad @ x^T``, directly in
    the weight's ``[K, out, in]`` layout; the row form ``x W^T`` was up to 2.2 times slower (see
    the module docstring).

    :param n_seeds: K.
    :param in_features: inputs per seed.
    :param out_features: outputs per seed.
    """

    def __init__(self, n_seeds: int, in_features: int, out_features: int) -> None:
        super().__init__()
        self.in_features, self.out_features = in_features, out_features
        # weight before bias: the order of nn.Linear, so optimizer states line up with SB3's.
        self.weight = nn.Parameter(th.empty(n_seeds, out_features, in_features))
        self.bias = nn.Parameter(th.empty(n_seeds, out_features))

    def reset_seed(self, k: int, generator: th.Generator, weight_init: str = "torch") -> None:
        """Draw seed ``k``'s slice from ``generator``: exactly as ``nn.Linear`` draws its own
        (``torch``), or as Keras's ``Dense`` does by default (``glorot``: Glorot-uniform weights,
        zero biases)."""
        with th.no_grad():
            if weight_init == "glorot":
                if self.in_features > 0:
                    nn.init.xavier_uniform_(self.weight[k], generator=generator)
                self.bias[k].zero_()
                return
            nn.init.kaiming_uniform_(self.weight[k], a=math.sqrt(5), generator=generator)
            bound = 1 / math.sqrt(self.in_features) if self.in_features > 0 else 0.0
            nn.init.uniform_(self.bias[k], -bound, bound, generator=generator)

    def forward(self, columns: th.Tensor) -> th.Tensor:
        """``[K, in, B] -> [K, out, B]``."""
        return th.baddbmm(self.bias.unsqueeze(2), self.weight, columns)

    def extra_repr(self) -> str:
        n_seeds = self.weight.shape[0]
        return f"n_seeds={n_seeds}, in_features={self.in_features}, out={self.out_features}"


_PARTS = ("weight", "bias")


class SeedBatchedQNetwork(BasePolicy):
    """K seeds' Q-networks with the architecture of SB3's ``QNetwork`` for a flat ``Box`` input.

    Shapes: ``forward`` maps ``[K, B, in]`` to ``[K, B, A]``. A 2-D input ``[B, in]`` means the
    same observations for every seed and gives ``[K, B, A]``, or ``[B, A]`` when K = 1, which is
    the contract of SB3's ``QNetwork`` (so ``predict`` and code written for a lone learner work
    unchanged at K = 1).

    :param observation_space: a flat ``Box`` (the learner's input).
    :param action_space: ``Discrete(A)``.
    :param seeds: one seed per network slice (K = ``len(seeds)``); see the module docstring.
    :param net_arch: hidden layer sizes, as SB3's (``[hidden]`` or ``[]``).
    :param activation_fn: the activation between layers.
    :param normalize_images: unused (flat inputs), kept for SB3's constructor contract.
    :param weight_init: ``torch`` (``nn.Linear``'s) or ``glorot`` (Keras's ``Dense``'s).
    """

    action_space: spaces.Discrete

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Discrete,
        seeds: Sequence[int],
        net_arch: list[int] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        normalize_images: bool = True,
        weight_init: str = "torch",
    ) -> None:
        super().__init__(observation_space, action_space, normalize_images=normalize_images)
        if weight_init not in WEIGHT_INITS:
            raise ValueError(
                f"weight_init must be one of {', '.join(WEIGHT_INITS)}, got {weight_init!r}"
            )
        if len(observation_space.shape) != 1:
            raise ValueError(
                f"a seed-batched Q-network takes a flat Box input, got shape "
                f"{observation_space.shape}"
            )
        if not seeds:
            raise ValueError("a seed-batched Q-network needs at least one seed")
        self.seeds = [int(seed) for seed in seeds]
        self.net_arch = [64, 64] if net_arch is None else list(net_arch)
        self.activation_fn, self.weight_init = activation_fn, weight_init
        self.activation = activation_fn()
        sizes = [int(observation_space.shape[0]), *self.net_arch, int(action_space.n)]
        self.layers = nn.ModuleList(
            BatchedLinear(len(self.seeds), n_in, n_out)
            for n_in, n_out in zip(sizes[:-1], sizes[1:], strict=False)
        )
        for k, seed in enumerate(self.seeds):
            generator = th.Generator().manual_seed(seed)
            for layer in self.layers:
                layer.reset_seed(k, generator, weight_init)
        #: every layer's weight and bias, in order (held here: a module walk costs more than the
        #: numba engine's step of a few seeds; the parameters are never replaced, only written)
        self.layer_parameters = tuple(
            p for layer in self.layers for p in (layer.weight, layer.bias)
        )

    @property
    def n_seeds(self) -> int:
        return len(self.seeds)

    def forward(self, obs: th.Tensor) -> th.Tensor:
        """Q-values, ``[K, B, in] -> [K, B, A]`` (see the class docstring for 2-D inputs)."""
        x = obs.float()
        lone = x.dim() == 2
        if lone:
            x = x.unsqueeze(0).expand(self.n_seeds, -1, -1)
        q = self.column_forward(x.transpose(1, 2), 0).transpose(1, 2)
        return q[0] if lone and self.n_seeds == 1 else q

    def column_forward(self, columns: th.Tensor, start: int) -> th.Tensor:
        """Layers ``start..`` on feature-major columns ``[K, width, B]`` (the activation before
        each layer but the first), giving ``[K, A, B]``."""
        # forward() directly: the modules have no hooks, and their calls cost more than the
        # products of a small network (profiled: ~20 % of a learner's forward pass)
        layers, activation = self.layers, self.activation
        for j in range(start, len(layers)):
            if j > 0:
                columns = activation.forward(columns)
            columns = layers[j].forward(columns)
        return columns

    def first_rows(self, columns: th.Tensor) -> th.Tensor:
        """The first layer's weight on each seed's ``columns`` (``int64 [K, M]``), detached, as
        rows ``[K, M, out]`` (row m: the weight of input ``columns[k, m]``): a copy, or a view
        of the weight when the columns are one range for every seed (a whole context part);
        read-only either way."""
        weight = self.layers[0].weight.detach()
        K, n_out, n_in = weight.shape
        transposed = weight.transpose(1, 2)
        if not transposed.is_contiguous():
            return weight.gather(2, columns.unsqueeze(1).expand(-1, n_out, -1)).transpose(1, 2)
        span = column_span(columns)
        if span is not None:
            return transposed[:, span]
        rows = (th.arange(K).unsqueeze(1) * n_in + columns).reshape(-1)
        return transposed.view(-1, n_out).index_select(0, rows).view(K, -1, n_out)

    def first_columns(self, columns: th.Tensor) -> th.Tensor:
        """:meth:`first_rows` as columns, ``[K, out, M]`` (a transposed view)."""
        return self.first_rows(columns).transpose(1, 2)

    def first_layer_rows(self, inputs: SparseInputs) -> tuple[th.Tensor, th.Tensor | None]:
        """The first layer's weight rows (:meth:`first_rows`) on the rows' own columns of
        ``inputs`` and on their shared contexts' columns (``None`` without a shared part): what
        :meth:`sparse_forward` multiplies."""
        shared = inputs.shared
        return self.first_rows(inputs.columns), (
            None if shared is None else self.first_rows(shared.columns)
        )

    def sparse_forward(
        self,
        inputs: SparseInputs,
        weights: tuple[th.Tensor, th.Tensor | None] | None = None,
    ) -> th.Tensor:
        """Q-values ``[K, B, A]`` of :class:`~sb3_sigma.learning.replay.SparseInputs`: the dense
        network's, with the first layer multiplying only each seed's touched columns, and each
        distinct shared context once.

        The first layer works on weight rows, ``x^T W^T`` (``[K, B, M] @ [K, M, out]``), so
        that autograd forms each part's weight gradient directly as rows ``[K, M, out]``, the
        layout the lazy RMSprop steps (one contiguous row per column of the weight).

        :param inputs: the minibatch.
        :param weights: the first layer's weight rows on the own and the shared columns
            (:meth:`first_layer_rows`); pass leaves that require grad to get the weight's
            gradient on those columns only.
        """
        own, shared = self.first_layer_rows(inputs) if weights is None else weights
        bias = self.layers[0].bias.unsqueeze(1)
        hidden = th.baddbmm(bias, inputs.values.transpose(1, 2), own)  # [K, B, out]
        if inputs.shared is not None:
            contexts = th.bmm(inputs.shared.values.transpose(1, 2), shared)  # [K, D, out]
            picks = inputs.pick.unsqueeze(2).expand(-1, -1, hidden.shape[2])
            hidden = hidden + contexts.gather(1, picks)
        return self.column_forward(hidden.transpose(1, 2), 1).transpose(1, 2)

    def history_q_values(
        self, history_features: th.Tensor, context: th.Tensor, sparse_context: bool = False
    ) -> th.Tensor:
        """Q-values of every history for every seed, the first layer split into its history
        columns and its context columns, so each seed's context is multiplied once, not once per
        history (thesis Alg. 2).

        :param history_features: ``[n_histories, d_history]``, shared by all seeds.
        :param context: ``[K, d_context]``, one context per seed.
        :param sparse_context: multiply only each seed's non-zero context columns (sigma under
            deterministic rules: 32 of 2,592 on Dec-Tiger at t=2), gathered by
            :meth:`first_columns`; the same Q-values to float rounding.
        :return: ``[K, n_histories, A]``.
        """
        first = self.layers[0]
        d = history_features.shape[1]
        weight, shared = first.weight, first.bias.unsqueeze(2)
        if weight.shape[2] > d and sparse_context:
            columns, values = _nonzero_columns(context)
            shared = th.baddbmm(shared, self.first_columns(columns + d), values.unsqueeze(2))
        elif weight.shape[2] > d:  # a context to add (i-DQN has none)
            shared = th.baddbmm(shared, weight[:, :, d:], context.unsqueeze(2))
        histories = history_features.T.expand(weight.shape[0], -1, -1)
        hidden = th.baddbmm(shared, weight[:, :, :d], histories)  # [K, out, n_histories]
        return self.column_forward(hidden, 1).transpose(1, 2)

    def _predict(self, observation: th.Tensor, deterministic: bool = True) -> th.Tensor:
        return self(observation).argmax(dim=-1)

    def seed_state_dict(self, k: int) -> dict[str, th.Tensor]:
        """Seed ``k``'s parameters, copied, under the keys of SB3's ``QNetwork``
        (``q_net.0.weight``, ``q_net.0.bias``, ``q_net.2.weight``, ...)."""
        state = {}
        for j, layer in enumerate(self.layers):
            weight = layer.weight[k].detach()
            state[f"q_net.{2 * j}.weight"] = weight.clone(memory_format=th.contiguous_format)
            state[f"q_net.{2 * j}.bias"] = layer.bias[k].detach().clone()
        return state

    def load_seed_state_dict(self, k: int, state: dict[str, th.Tensor]) -> None:
        """Set seed ``k``'s parameters from a state dict of SB3's ``QNetwork`` with this
        architecture (the inverse of :meth:`seed_state_dict`)."""
        expected = {f"q_net.{2 * j}.{name}" for j in range(len(self.layers)) for name in _PARTS}
        if set(state) != expected:
            raise KeyError(
                f"not the state of an SB3 QNetwork with net_arch {self.net_arch}: expected keys "
                f"{sorted(expected)}, got {sorted(state)}"
            )
        with th.no_grad():
            for j, layer in enumerate(self.layers):
                for name in _PARTS:
                    getattr(layer, name)[k].copy_(state[f"q_net.{2 * j}.{name}"])

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            seeds=self.seeds,
            net_arch=self.net_arch,
            activation_fn=self.activation_fn,
            weight_init=self.weight_init,
        )
        return data


class SeedBatchedDQNPolicy(DQNPolicy):
    """SB3's ``DQNPolicy`` whose ``q_net`` and ``q_net_target`` are :class:`SeedBatchedQNetwork`.

    The optimizer (RMSprop in this project) sees the stacked parameters; since it is
    elementwise, every seed's slice follows exactly the trajectory of an independent optimizer.

    :param seeds: one seed per network slice (K = ``len(seeds)``).
    :param weight_init: the networks' initialisation, see :class:`SeedBatchedQNetwork`.
    :param kwargs: SB3's ``DQNPolicy`` arguments (``net_arch``, ``activation_fn``,
        ``optimizer_class``, ...).
    """

    q_net: SeedBatchedQNetwork
    q_net_target: SeedBatchedQNetwork

    def __init__(
        self, *args, seeds: Sequence[int] = (0,), weight_init: str = "torch", **kwargs
    ) -> None:
        self.seeds = [int(seed) for seed in seeds]  # before DQNPolicy builds the networks
        self.weight_init = weight_init
        super().__init__(*args, **kwargs)

    @property
    def n_seeds(self) -> int:
        return len(self.seeds)

    def make_q_net(self) -> SeedBatchedQNetwork:
        return SeedBatchedQNetwork(
            seeds=self.seeds, weight_init=self.weight_init, **self.net_args
        ).to(self.device)

    def seed_state_dict(self, k: int) -> dict[str, th.Tensor]:
        """Seed ``k``'s online and target networks as the state dict of SB3's ``DQNPolicy``
        (``q_net.q_net.0.weight``, ..., ``q_net_target.q_net.0.weight``, ...)."""
        return {
            f"{name}.{key}": value
            for name in _NETWORKS
            for key, value in getattr(self, name).seed_state_dict(k).items()
        }

    def load_seed_state_dict(self, k: int, state: dict[str, th.Tensor]) -> None:
        """Set seed ``k``'s online and target networks from the state dict of SB3's
        ``DQNPolicy`` with this architecture (the inverse of :meth:`seed_state_dict`)."""
        for name in _NETWORKS:
            prefix = f"{name}."
            part = {key[len(prefix) :]: v for key, v in state.items() if key.startswith(prefix)}
            getattr(self, name).load_seed_state_dict(k, part)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(seeds=self.seeds, weight_init=self.weight_init)
        return data


_NETWORKS = ("q_net", "q_net_target")


def _nonzero_columns(rows: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
    """Each row's non-zero columns, ascending, padded to the longest with zero columns:
    ``(columns int64 [K, M], values [K, M])`` of ``rows [K, n]``."""
    zero = rows == 0
    width = max(int((~zero).sum(dim=1).max()), 1)
    columns = th.argsort(zero.to(th.int8), dim=1, stable=True)[:, :width]
    return columns, rows.gather(1, columns)


def seed_optimizer_state(state: dict[str, Any], k: int) -> dict[str, Any]:
    """Seed ``k``'s part of the state dict of an optimizer over stacked ``[K, ...]`` parameters
    (as that optimizer over seed k's parameters alone would hold it): every per-parameter tensor
    is sliced, scalars such as RMSprop's ``step`` are copied."""
    return _map_optimizer_state(
        state, lambda value: value[k].clone(memory_format=th.contiguous_format)
    )


def stacked_optimizer_state(state: dict[str, Any]) -> dict[str, Any]:
    """The state dict of an optimizer over one network's parameters as that of the same
    optimizer over the K = 1 stacked parameters (the inverse of :func:`seed_optimizer_state`
    for K = 1)."""
    return _map_optimizer_state(state, lambda value: value.unsqueeze(0).clone())


def _map_optimizer_state(state: dict[str, Any], per_parameter) -> dict[str, Any]:
    def convert(value):
        if not isinstance(value, th.Tensor):
            return value
        return per_parameter(value) if value.dim() > 0 else value.clone()

    return {
        "state": {
            index: {name: convert(value) for name, value in entry.items()}
            for index, entry in state["state"].items()
        },
        "param_groups": [dict(group) for group in state["param_groups"]],
    }
