"""The DQN of one (agent, timestep): an SB3 ``DQN`` whose TD target uses the NEXT timestep's
target network (thesis Eq. 4.2.1, Alg. 4 line 28).

    y = r                                              at the last step (t = h - 1)
    y = r + gamma * max_a' Qhat^i_{t+1}(next input, a')  otherwise

``Qhat^i_{t+1}`` is the target network of :attr:`NextStepDQN.successor`, the same agent's learner
of step t+1. The successor is a link, not a saved parameter: :func:`link_successors` restores it
after SB3's ``load``.

**K seeds at once.** A learner holds the networks of K independent seeds (``seeds=[...]`` or
``n_seeds=K``; one seed, SB3's ``seed``, by default) as stacked parameters in a
:class:`~sb3_sigma.learning.seed_batch.SeedBatchedDQNPolicy`, the ``MlpPolicy`` architecture
with a leading seed dimension. Every minibatch tensor is ``[K, B, ...]`` and one gradient step
trains all K seeds, each exactly as if it were alone: its own initialisation, gradient, RMSprop
state and gradient clipping. A lone run is K = 1 of the same code.

**Engines.** ``engine="torch"`` steps with autograd and torch's optimizers; ``engine="numba"``
with the compiled step of :mod:`~sb3_sigma.learning.engine` (:meth:`NextStepDQN.train` draws the
same minibatches from the same generators, and the kernel writes the step into the same
parameter and optimizer-state tensors, so everything that reads them is unchanged). The two
agree to float rounding, not bit for bit (``tests/test_engine.py``).

**Files.** A lone learner saves as the standard SB3 zip of SB3's own ``MlpPolicy`` (what
``stable_baselines3.DQN.load`` opens), and :meth:`NextStepDQN.load` reads such a zip back into
a K = 1 learner with exactly those parameters and optimizer state. One seed of a batch is
saved the same way with :meth:`NextStepDQN.save_seed` (:meth:`NextStepDQN.export_seed` gives it
as an ordinary learner); ``save`` of a batch writes the whole batch, which only
:meth:`NextStepDQN.load` reads.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np
import torch as th
import torch.nn.functional as F
from stable_baselines3 import DQN
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from stable_baselines3.common.utils import polyak_update
from stable_baselines3.dqn.policies import DQNPolicy

from .config import LOSSES
from .lazy_rmsprop import LazyRMSprop, column_major_
from .next_values import NextValues
from .replay import LearnerReplayBuffer, SparseInputs
from .seed_batch import (
    SeedBatchedDQNPolicy,
    seed_optimizer_state,
    stacked_optimizer_state,
)


class NextStepDQN(DQN):
    """The learner Q^i_t of K seeds (K = 1: a lone run).

    :param policy: ``"MlpPolicy"``: SB3's MLP architecture (``policy_kwargs["net_arch"]``),
        held seed-batched (:class:`~sb3_sigma.learning.seed_batch.SeedBatchedDQNPolicy`, also
        the alias ``"SeedBatchedMlpPolicy"``). The class ``DQNPolicy`` itself gives SB3's
        unbatched module (what :meth:`export_seed` returns; K = 1).
    :param env: the (agent, t) view (gives the observation and action spaces).
    :param loss: ``"mse"`` (squared error, the thesis) or ``"huber"``.
    :param double_dqn: double-DQN targets (van Hasselt et al. 2016): the successor's online
        network picks the next action, its target network values it (the thesis: both the
        target network).
    :param n_seeds: K seeds at once, ``seed, seed + 1, ..., seed + K - 1`` (``seed`` is SB3's
        ``seed`` argument; when it is ``None``, a base drawn from torch's global generator).
    :param seeds: the K seeds themselves (instead of ``n_seeds``). Default: ``[seed]``, one seed
        (drawn from torch's global generator when ``seed`` is ``None``).
        Seed k's networks are initialised from ``seeds[k]`` alone, exactly as SB3's
        ``MlpPolicy`` is by ``DQN(..., seed=seeds[k])`` (see
        :mod:`~sb3_sigma.learning.seed_batch`).
    :param sparse_inputs: ``"off"`` (dense minibatches, the default), ``"on"`` (each seed's
        touched input columns only, :class:`~sb3_sigma.learning.replay.SparseInputs`) or
        ``"auto"`` (sparse where measured faster, see :attr:`uses_sparse_inputs`). Either gives
        the dense numbers to float rounding; it is not saved (a loaded learner is ``"off"``).
    :param lazy_rmsprop: on the sparse path, step torch's RMSprop lazily
        (:class:`~sb3_sigma.learning.lazy_rmsprop.LazyRMSprop`, the same state dict).
    :param engine: ``"torch"`` (autograd and torch's optimizers) or ``"numba"`` (the compiled
        step of :mod:`~sb3_sigma.learning.engine`, in place on the same parameter and
        optimizer tensors; the same numbers to float rounding). Not saved (a loaded learner is
        ``"torch"``).
    :param kwargs: passed to SB3's ``DQN``: the settings :meth:`train` uses (learning_rate,
        batch_size, gamma, max_grad_norm, policy_kwargs, seed, device) and
        ``replay_buffer_kwargs`` for :class:`~sb3_sigma.learning.replay.LearnerReplayBuffer`.
        The trainer runs the schedule itself (learning starts, target copies, exploration), so
        SB3's own settings for those are not used. SB3's ``seed`` also seeds the global random
        generators, as SB3 does.
    """

    policy_aliases = {
        **DQN.policy_aliases,
        "MlpPolicy": SeedBatchedDQNPolicy,
        "SeedBatchedMlpPolicy": SeedBatchedDQNPolicy,
    }

    def __init__(
        self,
        policy: str | type[DQNPolicy],
        env,
        loss: str = "mse",
        double_dqn: bool = False,
        n_seeds: int | None = None,
        seeds: Sequence[int] | None = None,
        sparse_inputs: str = "off",
        lazy_rmsprop: bool = True,
        engine: str = "torch",
        **kwargs,
    ) -> None:
        kwargs.setdefault("replay_buffer_class", LearnerReplayBuffer)
        if sparse_inputs not in SPARSE_MODES:
            raise ValueError(f"sparse_inputs must be one of {SPARSE_MODES}, got {sparse_inputs!r}")
        self.loss, self.double_dqn = loss, double_dqn
        if engine not in ENGINES:
            raise ValueError(f"engine must be one of {ENGINES}, got {engine!r}")
        self.sparse_inputs, self.lazy_rmsprop, self.engine = sparse_inputs, lazy_rmsprop, engine
        self.successor: NextStepDQN | None = None
        if seeds is None and n_seeds is not None:
            if n_seeds < 1:
                raise ValueError(f"n_seeds must be at least 1, got {n_seeds}")
            base = kwargs.get("seed")
            base = _drawn_seed() if base is None else base
            seeds = range(base, base + n_seeds)
        if seeds is not None:
            seeds = [int(seed) for seed in seeds]
            if not seeds:
                raise ValueError("seeds must name at least one seed")
            if self.policy_aliases.get(policy, policy) is not SeedBatchedDQNPolicy:
                raise ValueError(f"seeds need policy 'MlpPolicy', got {policy!r}")
            kwargs["policy_kwargs"] = {**(kwargs.get("policy_kwargs") or {}), "seeds": seeds}
        self.last_losses = np.full(len(seeds or [None]), np.nan)
        self._synced: list[tuple[th.Tensor, int]] | None = None  # see target_is_online
        self._sparse = False  # see uses_sparse_inputs
        self._next_values: NextValues | None = None  # the numba engine's kept successor values
        self.target_updates = 0  # calls of sync_target (polyak_update writes through .data)
        self._views = TensorViews()  # the numba engine's numpy views of the tensors
        super().__init__(policy, env, **kwargs)
        self.set_logger(Logger(folder=None, output_formats=[]))  # the trainer logs; SB3 needs one

    def _setup_model(self) -> None:
        if self.policy_class is SeedBatchedDQNPolicy and "seeds" not in self.policy_kwargs:
            seed = _drawn_seed() if self.seed is None else self.seed
            self.policy_kwargs = {**self.policy_kwargs, "seeds": [seed]}
        super()._setup_model()
        self._setup_sparse_path()

    @property
    def uses_sparse_inputs(self) -> bool:
        """:meth:`train` builds its minibatches as :class:`~sb3_sigma.learning.replay.SparseInputs`
        and steps the first layer on the touched columns only (``sparse_inputs``: ``"on"``, or
        ``"auto"`` with at least :data:`SPARSE_MIN_INPUTS` inputs and a first layer of at
        least :data:`SPARSE_MIN_HIDDEN` units). Every minibatch is then taken sparse: held
        once per distinct context it is never larger than the dense one, and one path for
        every minibatch keeps a seed's rounding the same alone and in a batch. CPU only.
        Decided when the policy is built."""
        return self._sparse

    def _sparse_path(self) -> bool:
        if self.sparse_inputs == "off" or not self.seed_batched or self.device.type != "cpu":
            return False  # on a GPU the dense batched products are the fast path
        first = self.policy.q_net.layers[0]
        wide = first.in_features >= SPARSE_MIN_INPUTS and first.out_features >= SPARSE_MIN_HIDDEN
        return self.sparse_inputs == "on" or wide

    def _setup_sparse_path(self) -> None:
        """Decide :attr:`uses_sparse_inputs` for the policy just built; on the sparse path,
        store the first layers column-major and replace the policy's torch ``RMSprop`` by
        :class:`LazyRMSprop` (the same settings and state; its state dict is torch RMSprop's)
        where ``lazy_rmsprop`` and the settings allow."""
        self._sparse = self._sparse_path()
        compiled = getattr(self, "engine", "torch") == "numba" and self.seed_batched
        if compiled:
            why = self.engine_unsupported()
            if why is not None:
                raise ValueError(f"engine 'numba' cannot train this learner: {why}")
        if not self._sparse and not compiled:
            return
        for network in (self.policy.q_net, self.policy.q_net_target):
            column_major_(network.layers[0].weight)  # a column is then one contiguous row
        if not self._sparse:
            return
        optimizer = getattr(self.policy, "optimizer", None)
        if not self.lazy_rmsprop or type(optimizer) is not th.optim.RMSprop:
            return
        group = optimizer.param_groups[0]
        if len(optimizer.param_groups) != 1 or group["momentum"] or group["centered"]:
            return
        if group["weight_decay"] or group["capturable"] or group["differentiable"]:
            return
        settings = {key: value for key, value in group.items() if key != "params"}
        lazy = LazyRMSprop(group["params"], lazy=[self.policy.q_net.layers[0].weight], **settings)
        lazy.load_state_dict(optimizer.state_dict())
        self.policy.optimizer = lazy

    @property
    def seed_batched(self) -> bool:
        """The policy holds stacked seeds (:class:`SeedBatchedDQNPolicy`); false only for SB3's
        own ``DQNPolicy`` (an exported seed)."""
        return isinstance(self.policy, SeedBatchedDQNPolicy)

    @property
    def n_seeds(self) -> int:
        """K, the number of seeds this learner trains at once."""
        return self.policy.n_seeds if self.seed_batched else 1

    @property
    def seeds(self) -> list[int]:
        """The seed of each network slice."""
        return list(self.policy.seeds) if self.seed_batched else [self.seed]

    def _excluded_save_params(self) -> list[str]:
        # The memory is the run's, not the model's: a loaded learner gets none.
        excluded = ["successor", "replay_buffer_kwargs", "last_losses", "sparse_inputs"]
        excluded += ["lazy_rmsprop", "_sparse", "_synced", "engine"]
        excluded += ["_next_values", "target_updates", "_views"]
        return [*super()._excluded_save_params(), *excluded]

    def q_values(self, observations: th.Tensor, target: bool = False) -> th.Tensor:
        """Q-values of every seed, ``[K, B, in] -> [K, B, A]`` (or from
        :class:`~sb3_sigma.learning.replay.SparseInputs`), of the online network or (with
        ``target``) of the target network. (An exported seed, :meth:`export_seed`, is for
        saving: load its zip with :meth:`load` to train or plan with it.)"""
        network = self.q_net_target if target else self.q_net
        if isinstance(observations, SparseInputs):
            return network.sparse_forward(observations)
        return network(observations)

    def train(
        self,
        gradient_steps: int,
        batch_size: int = 100,
        learning: np.ndarray | None = None,
        defer_step: bool = False,
    ) -> None:
        """``gradient_steps`` steps of the next-timestep TD loss (Eq. 4.2.1) for every seed.

        Each minibatch is ``[K, B, ...]`` (the ``[B, ...]`` one of a lone learner's buffer is
        K = 1). The loss is the sum over seeds of each seed's mean loss, so every seed gets
        exactly its own gradient (at K = 1 the sum is the mean itself, the same bits), and
        RMSprop, being elementwise, keeps every seed's state exactly that of an independent
        RMSprop. Gradient clipping (``max_grad_norm``) scales each seed's gradient by its own
        norm. The mean loss over the steps is recorded per seed in :attr:`last_losses`
        (``float64 [K]``, NaN for a seed that did not learn) and, averaged over the seeds, in
        ``last_loss``.

        :param learning: ``bool [K]``, the seeds that take these steps (default: all). The
            others draw no minibatch, and their parameters and optimizer state are put back as
            they were, so for them the steps never happened (a forced start whose memory
            restarted waits for ``learning_starts`` episodes while its companions learn). An
            optimizer that counts its steps for every seed at once (Adam's bias correction)
            cannot leave a seed out.
        :param defer_step: compute the gradients and leave them for the caller's optimizer
            step (one gradient step, every seed learning): the trainer steps every learner's
            Adam at once (:func:`~sb3_sigma.learning.joint_adam.step_together`).
        """
        if self.engine == "numba" and self.seed_batched:
            if defer_step:
                raise ValueError("the numba engine steps its optimizer itself (no defer_step)")
            self._compiled_train(gradient_steps, batch_size, learning)
            return
        if not self.policy.training:  # (a module walk, every step otherwise)
            self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        loss_fn = getattr(F, LOSSES[self.loss])
        n_seeds = self.n_seeds
        if self.successor is not None and self.successor.n_seeds != n_seeds:
            raise ValueError(
                f"this learner has {n_seeds} seeds but its successor {self.successor.n_seeds}"
            )
        # the successor's target pass takes sparse inputs too when its first layer is sparse
        own = self.uses_sparse_inputs
        following = self.successor is not None and self.successor.uses_sparse_inputs
        sparse = (own or following) and hasattr(self.replay_buffer, "sample_sparse")
        first = self.policy.q_net.layers[0] if self.seed_batched else None
        if learning is not None and learning.all():
            learning = None
        if defer_step and (gradient_steps != 1 or learning is not None):
            raise ValueError("defer_step takes one gradient step with every seed learning")
        held, only = None, {}  # a buffer that is not the run's memory takes no `learning`
        if learning is not None:
            parameters = self.policy.q_net.parameters()
            held = SeedsHeldOut(parameters, self.policy.optimizer, np.flatnonzero(~learning))
            only = {"learning": learning}
        losses = []
        for _ in range(gradient_steps):
            if sparse:
                batch = self.replay_buffer.sample_sparse(
                    batch_size, observations=own, next_observations=following, **only
                )
            else:
                batch = seed_major(self.replay_buffer.sample(batch_size, **only))
            with th.no_grad():
                if self.successor is None:
                    target = batch.rewards
                else:
                    next_q = self.successor.q_values(batch.next_observations, target=True)
                    if self.double_dqn and not self.successor.target_is_online:
                        online = self.successor.q_values(batch.next_observations)
                        picks = online.argmax(dim=2, keepdim=True)
                        next_q = next_q.gather(2, picks).squeeze(2)
                    else:  # (double DQN's pick from an online network equal to the target)
                        next_q = next_q.max(dim=2)[0]
                    target = batch.rewards + (1 - batch.dones) * self.gamma * next_q[..., None]
            if not defer_step and self._steps_in_closed_form(batch.observations):
                losses.append(self._linear_step(batch.observations, batch.actions, target))
                continue
            rows = None  # the first weight's rows on the sparse minibatch's columns
            if isinstance(batch.observations, SparseInputs):
                rows = self.q_net.first_layer_rows(batch.observations)
                for part in rows:
                    if part is not None:
                        part.requires_grad_()
                q_all = self.q_net.sparse_forward(batch.observations, rows)
            else:
                q_all = self.q_values(batch.observations)
            q = th.gather(q_all, dim=2, index=batch.actions.long())
            if n_seeds == 1:  # one fused reduction: the same bits as the sum of one mean
                loss = loss_fn(q, target)
                per_seed = loss.detach().reshape(1)
            else:
                per_seed = loss_fn(q, target, reduction="none").mean(dim=(1, 2))
                loss, per_seed = per_seed.sum(), per_seed.detach()
            for group in self.policy.optimizer.param_groups:  # zero_grad(), without its
                for parameter in group["params"]:  # dynamo guard and profiler record
                    parameter.grad = None
            loss.backward()
            if math.isfinite(self.max_grad_norm):
                parameters = list(self.policy.q_net.parameters())
                if rows is not None:  # the first weight's gradient is on its rows only
                    parameters[:1] = [part for part in rows if part is not None]
                clip_grad_norm_per_seed_(parameters, self.max_grad_norm)
            if rows is not None:
                self._set_first_layer_grad(first.weight, batch.observations, rows)
            if not defer_step:
                self.policy.optimizer.step()
            losses.append(per_seed)
        if held is not None:
            held.put_back()
        self._n_updates += gradient_steps
        if not losses:
            per_seed = np.full(n_seeds, np.nan)
        elif len(losses) == 1:
            per_seed = losses[0].cpu().numpy().astype(np.float64)
        else:
            per_seed = th.stack(losses).cpu().numpy().mean(axis=0, dtype=np.float64)
        self._record_losses(per_seed, learning)

    def _record_losses(self, per_seed: np.ndarray, learning: np.ndarray | None) -> None:
        """``last_losses`` (NaN for a seed that sat out) and SB3's ``last_loss`` of a step."""
        self.last_losses = per_seed
        if learning is not None:
            self.last_losses[~learning] = np.nan
        self.last_loss = float(per_seed[0] if self.n_seeds == 1 else per_seed.mean())

    def engine_unsupported(self) -> str | None:
        """Why the numba engine cannot train this learner (``None``: it can): it takes seed-
        batched networks on the CPU with ReLU and at most one hidden layer, and torch's plain
        RMSprop or Adam (one parameter group; no momentum, centring, weight decay, AMSGrad or
        maximize)."""
        if self.device.type != "cpu":
            return f"it runs on the CPU only, not on {self.device}"
        q_net = self.policy.q_net
        if len(q_net.layers) > 2:
            return f"it takes at most one hidden layer, not net_arch {q_net.net_arch}"
        if q_net.activation_fn is not th.nn.ReLU:
            return f"it takes the ReLU activation, not {q_net.activation_fn.__name__}"
        optimizer = self.policy.optimizer
        if not isinstance(optimizer, th.optim.RMSprop | th.optim.Adam):
            return f"it steps RMSprop or Adam, not {type(optimizer).__name__}"
        if len(optimizer.param_groups) != 1:
            return "it takes one parameter group"
        group = optimizer.param_groups[0]
        options = ("momentum", "centered", "weight_decay", "amsgrad", "maximize", "capturable")
        for option in (*options, "differentiable", "fused"):
            if group.get(option):
                return f"it takes no optimizer option {option}"
        return None

    def _compiled_train(
        self, gradient_steps: int, batch_size: int, learning: np.ndarray | None
    ) -> None:
        """:meth:`train` by the numba engine, every step in one compiled call
        (:func:`~sb3_sigma.learning.compiled_steps.train_steps`): the same draws and minibatches,
        the steps written in place into the policy's parameters and the optimizer's state."""
        from . import compiled_steps, engine

        optimizer = self.policy.optimizer
        self._update_learning_rate(optimizer)
        group = optimizer.param_groups[0]
        n_seeds, successor = self.n_seeds, self.successor
        if successor is not None and successor.n_seeds != n_seeds:
            raise ValueError(
                f"this learner has {n_seeds} seeds but its successor {successor.n_seeds}"
            )
        adam = isinstance(optimizer, th.optim.Adam)
        if learning is not None and learning.all():
            learning = None
        if adam and learning is not None:
            raise ValueError(
                "Adam counts its steps for every seed at once, so a seed cannot sit out a "
                "step; use RMSprop"
            )
        mask = np.ones(n_seeds, dtype=bool) if learning is None else learning
        network, square_avgs, exp_avgs, last, counts = self._engine_arrays(adam)
        buffer, memory = self.replay_buffer, self.replay_buffer.memory
        buffer.check_drawable(mask)
        next_uint32, generators = buffer.bit_generators()
        losses = np.full((gradient_steps, n_seeds), np.nan)
        beta1, beta2 = group.get("betas", (0.9, 0.999))
        settings = (
            engine.ADAM if adam else engine.RMSPROP, float(group["lr"]),
            float(group.get("alpha", 0.0)), float(group["eps"]), float(beta1), float(beta2),
            self.loss == "huber", float(self.max_grad_norm), int(batch_size),
        )  # fmt: skip
        memory_arrays = memory.arrays()
        successor_arrays, kept = self._successor_arrays()
        computed = compiled_steps.train_steps(
            next_uint32, generators, mask, memory_arrays, memory.reader(buffer.layout),
            successor_arrays, network, square_avgs, exp_avgs, last, counts, settings, *kept,
            losses,
        )  # fmt: skip
        if self._next_values is not None and kept[0].size:
            self._next_values.count(gradient_steps * batch_size * n_seeds, computed)
        self._synced = None  # the online network moved: it is no longer the target's copy
        self._n_updates += gradient_steps
        if gradient_steps == 1:
            per_seed = losses[0]
        else:
            per_seed = losses.mean(axis=0) if gradient_steps else np.full(n_seeds, np.nan)
        with np.errstate(over="ignore"):  # a float32, as torch's loss: past its range it is inf
            per_seed = per_seed.astype(np.float32)
        self._record_losses(per_seed, learning)

    def _engine_arrays(self, adam: bool) -> tuple[tuple, tuple, tuple, np.ndarray, tuple]:
        """The numpy views the numba engine steps in place: the network's four arrays
        (:func:`_layer_arrays`), the optimizer's state of each, as square averages and Adam's
        first moments (:func:`_optimizer_arrays`), and the lazy RMSprop's clocks (empty
        ``[K, 0]`` for another optimizer), and each parameter's step count (``float32 [1]``).
        Kept while no tensor behind them is replaced."""
        optimizer = self.policy.optimizer
        own = self._layer_parameters()
        state = optimizer.state
        tensors = [*own, *(value for p in own if p in state for value in state[p].values())]
        lazy = isinstance(optimizer, LazyRMSprop) and own[0] in optimizer._lazy
        if lazy:
            tensors.append(optimizer._lazy[own[0]])

        def make() -> tuple:
            states = [
                _optimizer_arrays(optimizer, parameter, adam, rows=j == 0)
                for j, parameter in enumerate(own)
            ]
            if len(states) == 2:  # a linear network: no output layer
                K = self.n_seeds
                empty = [np.zeros((K, 0, 0), np.float32), np.zeros((K, 0), np.float32)]
                states += [(empty[0],) * 2, (empty[1],) * 2]
            last = (
                optimizer._lazy[own[0]].numpy() if lazy else np.zeros((self.n_seeds, 0), np.int64)
            )
            counts = [state[p]["step"].numpy().reshape(1) for p in own]
            counts += [np.zeros(1, np.float32)] * (4 - len(counts))  # (a linear network)
            return tuple(s[0] for s in states), tuple(s[1] for s in states), last, tuple(counts)

        return (self._network_arrays(), *self._views.get("optimizer", tensors, make))

    def _network_arrays(self, target: bool = False) -> tuple[np.ndarray, ...]:
        """The online (or target) network as the numba engine reads it (:func:`_layer_arrays`),
        kept while no parameter behind it is replaced."""
        network = self.q_net_target if target else self.q_net
        parameters = self._layer_parameters(target)
        return self._views.get(
            "target" if target else "online", parameters, lambda: tuple(_layer_arrays(network))
        )

    def _no_network(self) -> tuple[np.ndarray, ...]:
        """Empty arrays of the types of :meth:`_network_arrays`' (``[K, 0, ...]``): a network the
        numba engine is given and does not use."""
        return self._views.get(
            "none", (), lambda: tuple(np.zeros_like(a[:, :0]) for a in self._network_arrays())
        )

    def _successor_arrays(self) -> tuple[tuple, tuple]:
        """What :func:`~sb3_sigma.learning.compiled_steps.train_steps` reads of the successor:
        ``(present, gamma, reader, target network, online network)``, and the kept values
        (:class:`~sb3_sigma.learning.next_values.NextValues`) it fills: empty where nothing is
        kept (no successor; double DQN, whose online network moves at every step)."""
        successor, buffer = self.successor, self.replay_buffer
        nothing = (np.zeros(0, np.float32), np.zeros(0, np.int64))
        if successor is None:
            reader = buffer.memory.reader(buffer.layout)
            return (False, 0.0, reader, self._network_arrays(), self._no_network()), nothing
        target = successor._network_arrays(target=True)
        if self.double_dqn:
            online, kept = successor._network_arrays(), nothing
        else:
            online = successor._no_network()
            if self._next_values is None or self._next_values.memory is not buffer.memory:
                self._next_values = NextValues(buffer.memory)
            parameters = successor._layer_parameters(target=True)
            kept = self._next_values.arrays(parameters, successor.target_updates)
        reader = buffer.memory.reader(buffer.next_layout)
        return (True, float(self.gamma), reader, target, online), kept

    def _successor_values(self, slots: np.ndarray) -> np.ndarray:
        """The successor's values ``max_a' Qhat(x_{t+1}, a')`` of ``slots`` (double DQN: the
        target network's value of the online network's choice), as the numba engine's steps
        compute them: kept between target copies where they do not depend on the online
        network."""
        from . import compiled_steps

        memory_arrays = self.replay_buffer.memory.arrays()
        (_, _, reader, target, online), kept = self._successor_arrays()
        slots = np.asarray(slots, dtype=np.int64)
        values, computed = compiled_steps.successor_values(
            slots, memory_arrays, reader, target, online, *kept
        )
        if kept[0].size:
            self._next_values.count(slots.size, computed)
        return values

    def _layer_parameters(self, target: bool = False) -> tuple[th.Tensor, ...]:
        return (self.q_net_target if target else self.q_net).layer_parameters

    def _steps_in_closed_form(self, observations) -> bool:
        """Whether :meth:`_linear_step` takes this step: a linear network (the small net) on
        dense inputs, the squared error, no clipping, and torch's plain RMSprop (no momentum,
        centring or weight decay) that has stepped before (its state exists)."""
        layers = self.q_net.layers if self.seed_batched else ()
        optimizer = self.policy.optimizer
        if len(layers) != 1 or isinstance(observations, SparseInputs) or self.loss != "mse":
            return False
        if type(optimizer) is not th.optim.RMSprop or math.isfinite(self.max_grad_norm):
            return False
        group = optimizer.param_groups[0]
        plain = not (group["momentum"] or group["centered"] or group["weight_decay"])
        plain = plain and not group["maximize"] and len(optimizer.param_groups) == 1
        return plain and all(p in optimizer.state for p in (layers[0].weight, layers[0].bias))

    @th.no_grad()
    def _linear_step(
        self, observations: th.Tensor, actions: th.Tensor, target: th.Tensor
    ) -> th.Tensor:
        """One TD step of a linear learner, its gradient in closed form: for Q = W x + b and the
        per-seed mean squared TD error of Eq. 4.2.1 over the minibatch, dL/dQ(x_j, a_j) =
        2 (Q - y_j) / B at the action taken and 0 elsewhere; dL/dW = (dL/dQ) x^T, dL/db =
        sum_j dL/dQ. It runs the operations of autograd's backward pass and of torch's RMSprop
        step, in their order and memory layouts, so it gives their bits (``tests/test_dqn.py``)
        without their per-call cost (about 40 % of a small learner's step at small K).

        :param observations: the dense minibatch ``[K, B, in]``.
        :param actions: the actions taken, ``[K, B, 1]``.
        :param target: the TD targets, ``[K, B, 1]``.
        :return: each seed's loss, ``[K]``.
        """
        layer = self.q_net.layers[0]
        columns = observations.float().transpose(1, 2)
        q_all = th.baddbmm(layer.bias.unsqueeze(2), layer.weight, columns).transpose(1, 2)
        index = actions.long()
        q = q_all.gather(2, index)
        difference = q - target
        if self.n_seeds == 1:  # the fused mean of the autograd path: the same bits
            per_seed = F.mse_loss(q, target).reshape(1)
        else:
            per_seed = difference.pow(2).mean(dim=(1, 2))
        grad_q = (difference * 2.0) * (1.0 / difference[0].numel())
        grad_out = q_all.new_zeros(q_all.shape).scatter_add_(2, index, grad_q).transpose(1, 2)
        grads = th.bmm(grad_out, columns.transpose(1, 2)), grad_out.sum(dim=2, keepdim=True)
        optimizer = self.policy.optimizer
        group = optimizer.param_groups[0]
        for parameter, grad in zip((layer.weight, layer.bias), grads, strict=True):
            grad = grad.view_as(parameter)
            state = optimizer.state[parameter]
            state["step"] += 1
            square_avg = state["square_avg"]
            square_avg.mul_(group["alpha"]).addcmul_(grad, grad, value=1 - group["alpha"])
            parameter.addcdiv_(grad, square_avg.sqrt().add_(group["eps"]), value=-group["lr"])
        return per_seed

    def _set_first_layer_grad(
        self,
        parameter: th.Tensor,
        inputs: SparseInputs,
        rows: tuple[th.Tensor, th.Tensor | None],
    ) -> None:
        """Hand the first weight's gradient on the columns of ``inputs`` (the gradients of its
        ``rows``, see :meth:`~sb3_sigma.learning.seed_batch.SeedBatchedQNetwork.first_layer_rows`)
        to the optimizer: as column gradients to :class:`LazyRMSprop`, with the rows as the
        weight's current values there, else scattered into a dense gradient."""
        optimizer = self.policy.optimizer
        parts = [(inputs.columns, inputs.valid, rows[0])]
        if inputs.shared is not None:
            parts.append((inputs.shared.columns, inputs.shared.valid, rows[1]))
        if isinstance(optimizer, LazyRMSprop):
            for columns, valid, part in parts:
                grad, weight = part.grad.transpose(1, 2), part.detach().transpose(1, 2)
                optimizer.set_column_grad(parameter, columns, grad, valid, weight)
            return
        dense = th.zeros_like(parameter)
        for columns, _, part in parts:
            grad = part.grad.transpose(1, 2)
            dense.scatter_(2, columns.unsqueeze(1).expand_as(grad), grad)
        parameter.grad = dense

    @th.no_grad()
    def history_q_values(self, history_features: th.Tensor, context: th.Tensor) -> th.Tensor:
        """Q-values of every history at once, sharing the context (thesis Alg. 2).

        The first linear layer is split into its history columns and its context columns, so the
        context (sigma_t and earlier rules, identical for every history) is multiplied once per
        seed instead of once per history; on the sparse path only its non-zero columns.

        :param history_features: ``[n_histories, d_history]`` one-hot AOH rows (all seeds).
        :param context: ``[K, d_context]``, one context per seed; or ``[d_context]``, one
            context for every seed.
        :return: ``[K, n_histories, n_actions]``; ``[n_histories, n_actions]`` for a 1-D
            context when K = 1 (a lone learner).
        """
        network, sparse = self.q_net, self.uses_sparse_inputs
        if context.dim() == 2:
            return network.history_q_values(history_features, context, sparse)
        q = network.history_q_values(history_features, context.expand(network.n_seeds, -1), sparse)
        return q[0] if network.n_seeds == 1 else q

    def certain_greedy_actions(
        self, history_features: np.ndarray, context: np.ndarray
    ) -> np.ndarray | None:
        """Each history's greedy action of every seed, ``int64 [K, n_histories]``, computed by
        the numba engine where every one is certain to be the argmax of
        :meth:`history_q_values` (:mod:`~sb3_sigma.learning.certain_greedy`); ``None`` where one
        is not (a near tie, a non-finite value) or the learner is not on the numba engine: ask
        :meth:`history_q_values`.

        :param history_features: ``float32 [n_histories, d_history]``, as for
            :meth:`history_q_values`; ``context`` ``float32 [K, d_context]``.
        """
        if self.engine != "numba" or not self.seed_batched:
            return None
        from .certain_greedy import certain_greedy_actions

        greedy = np.empty((self.n_seeds, history_features.shape[0]), dtype=np.int64)
        certain = certain_greedy_actions(history_features, context, *self._network_arrays(), greedy)
        return greedy if certain else None

    def sync_target(self) -> None:
        """Update the target network of every seed: copy the online network (``tau = 1``, the
        thesis) or move the target a fraction ``tau`` of the way (SB3's ``polyak_update``)."""
        self.target_updates += 1
        if self.tau != 1.0:
            polyak_update(self.q_net.parameters(), self.q_net_target.parameters(), self.tau)
            self._synced = None
            return
        parameters = self._network_parameters()
        half = len(parameters) // 2
        with th.no_grad():  # copy_, as load_state_dict does, without its module walk
            for target, online in zip(parameters[half:], parameters[:half], strict=True):
                target.copy_(online)
        self._synced = [(parameter, parameter._version) for parameter in parameters]

    def _network_parameters(self) -> list[th.Tensor]:
        """The online then the target network's parameters (without a module walk where the
        networks are seed-batched)."""
        if not self.seed_batched:
            return [*self.q_net.parameters(), *self.q_net_target.parameters()]
        layers = [*self.q_net.layers, *self.q_net_target.layers]
        return [parameter for layer in layers for parameter in (layer.weight, layer.bias)]

    @property
    def target_is_online(self) -> bool:
        """The target network equals the online network bit for bit: both hold the tensors
        that the last :meth:`sync_target` copied (``tau = 1``), and neither has changed since
        (a gradient step, a load or any in-place write moves a tensor's version counter; a
        write through ``.data`` does not, so none may change one network alone)."""
        synced = self._synced
        if synced is None:
            return False
        current = self._network_parameters()
        if len(current) != len(synced):
            return False
        pairs = zip(current, synced, strict=True)
        return all(p is q and p._version == version for p, (q, version) in pairs)

    def state_dict(self) -> dict:
        """Everything this learner needs to continue bit for bit (its checkpoint part), for the
        whole batch of seeds."""
        optimizer = self.policy.optimizer
        lazy = isinstance(optimizer, LazyRMSprop)
        return {
            "policy": self.policy.state_dict(),
            "optimizer": optimizer.pending_state_dict() if lazy else optimizer.state_dict(),
            "lazy": lazy,
            "n_updates": self._n_updates,
            "replay": self.replay_buffer.state_dict(),
        }

    def load_state_dict(self, state: dict) -> None:
        """Restore :meth:`state_dict` (a checkpoint of a learner with SB3's unbatched policy,
        as written before seed batching, is read into K = 1)."""
        if state.get("lazy"):
            self.policy.load_state_dict(state["policy"])
            self.policy.optimizer.load_pending_state_dict(state["optimizer"])
        else:
            self._set_policy_and_optimizer(state["policy"], state["optimizer"])
        self._n_updates = state["n_updates"]
        self.replay_buffer.load_state_dict(state["replay"])

    @classmethod
    def load(cls, path, env=None, device="auto", **kwargs) -> NextStepDQN:
        """SB3's ``load``; the zip of a lone learner (SB3's ``MlpPolicy``, as :meth:`save`
        writes it) gives a K = 1 seed-batched learner with exactly its parameters and RMSprop
        state, so it computes exactly as the learner that was saved."""
        model = super().load(path, env=env, device=device, **kwargs)
        if not model.seed_batched:
            model._batch_lone_policy()
        return model

    def _batch_lone_policy(self) -> None:
        """Replace SB3's ``DQNPolicy`` by the K = 1 seed-batched policy holding the same
        parameters and optimizer state."""
        lone = self.policy
        self.policy_class = SeedBatchedDQNPolicy
        seed = 0 if self.seed is None else self.seed  # its initialisation is overwritten below
        self.policy_kwargs = {**self.policy_kwargs, "seeds": [seed]}
        self.policy = SeedBatchedDQNPolicy(
            self.observation_space, self.action_space, self.lr_schedule, **self.policy_kwargs
        ).to(self.device)
        self._create_aliases()
        self._setup_sparse_path()
        self._set_policy_and_optimizer(lone.state_dict(), lone.optimizer.state_dict())

    def _set_policy_and_optimizer(self, policy: dict, optimizer: dict) -> None:
        if self.seed_batched and _is_unbatched(policy):
            if self.n_seeds != 1:
                raise ValueError(f"one seed's state cannot fill a learner of {self.n_seeds}")
            self.policy.load_seed_state_dict(0, policy)
            optimizer = stacked_optimizer_state(optimizer)
        else:
            self.policy.load_state_dict(policy)
        self.policy.optimizer.load_state_dict(optimizer)

    def export_seed(self, k: int, env=None) -> NextStepDQN:
        """Seed ``k`` as an ordinary single-seed learner with SB3's own ``MlpPolicy`` module
        (``DQNPolicy``, the same ``net_arch``): its online and target networks and its RMSprop
        state are seed k's, its ``seed`` is ``seeds[k]``, it has no memory. Its ``save`` writes
        the standard SB3 zip of a lone run. The global random state is left as it was.

        :param k: the seed's index, ``0 <= k < n_seeds``.
        :param env: the (agent, t) view; this learner's environment by default.
        """
        if not 0 <= k < self.n_seeds:
            raise IndexError(f"seed index {k} out of range for {self.n_seeds} seeds")
        policy_kwargs = {  # SB3's DQNPolicy takes neither; the initialisation is overwritten
            key: v for key, v in self.policy_kwargs.items() if key not in ("seeds", "weight_init")
        }
        lone = NextStepDQN(
            DQNPolicy,
            None,
            loss=self.loss,
            **{name: getattr(self, name) for name in _EXPORTED_SETTINGS},
            policy_kwargs=policy_kwargs,
            replay_buffer_kwargs={},
            device=self.device,
            _init_setup_model=False,
        )  # fmt: skip
        lone.observation_space, lone.action_space, lone.n_envs = (
            self.observation_space, self.action_space, 1,
        )  # fmt: skip
        with th.random.fork_rng(devices=[]):  # SB3 draws an initialisation, overwritten below
            lone._setup_model()
        env = self.env if env is None else env
        if env is not None:
            lone.set_env(env)
        lone.seed = self.seeds[k]
        if self.seed_batched:
            lone.policy.load_state_dict(self.policy.seed_state_dict(k))
            lone.policy.optimizer.load_state_dict(
                seed_optimizer_state(self.policy.optimizer.state_dict(), k)
            )
        else:
            lone.policy.load_state_dict(self.policy.state_dict())
            lone.policy.optimizer.load_state_dict(self.policy.optimizer.state_dict())
        lone._n_updates = self._n_updates
        lone.last_losses = self.last_losses[k : k + 1].copy()
        if hasattr(self, "last_loss"):
            lone.last_loss = float(self.last_losses[k])
        return lone

    def save_seed(self, k: int, path, env=None) -> None:
        """Write seed ``k`` as the standard SB3 zip of a lone run (:meth:`export_seed`)."""
        self.export_seed(k, env).save(path)

    def save(self, path, exclude=None, include=None) -> None:
        """SB3's ``save``. A lone learner (K = 1) is written as the standard zip of SB3's
        ``MlpPolicy`` (:meth:`save_seed` of its one seed); a batch as one zip of the batch."""
        if self.seed_batched and self.n_seeds == 1:
            self.export_seed(0).save(path, exclude, include)
        else:
            super().save(path, exclude, include)


#: ``engine`` of :class:`NextStepDQN`: torch's autograd and optimizers, or the compiled step.
ENGINES = ("torch", "numba")


def _layer_arrays(network) -> list[np.ndarray]:
    """A seed-batched network's parameters as the numpy views :func:`engine.td_step` takes:
    the first weight as rows ``[K, in, H]``, its bias, and the output layer's weight and bias
    (empty for a linear network)."""
    layers = network.layers
    arrays = [layers[0].weight.detach().transpose(1, 2).numpy(), layers[0].bias.detach().numpy()]
    if len(layers) == 2:
        arrays += [layers[1].weight.detach().numpy(), layers[1].bias.detach().numpy()]
    else:
        K = arrays[1].shape[0]
        arrays += [np.zeros((K, 0, 0), dtype=np.float32), np.zeros((K, 0), dtype=np.float32)]
    return arrays


def _optimizer_arrays(
    optimizer: th.optim.Optimizer, parameter: th.Tensor, adam: bool, rows: bool
) -> tuple[np.ndarray, np.ndarray]:
    """The optimizer state of ``parameter`` as numpy views (laid out as :func:`_layer_arrays`
    lays out the parameter): RMSprop's square average (and an unused empty array), or Adam's
    ``exp_avg_sq`` and ``exp_avg``. A state not yet made is made as torch makes it at the
    first step; a state stored in another layout than the parameter is copied into its.

    :param rows: ``parameter`` is a first weight, given as rows (``[K, in, H]``).
    """
    state = optimizer.state[parameter]
    names = ("exp_avg_sq", "exp_avg") if adam else ("square_avg",)
    if not state:  # in torch's order of the state's entries
        state["step"] = th.zeros((), dtype=th.get_default_dtype())
        for name in sorted(names):
            state[name] = th.zeros_like(parameter, memory_format=th.preserve_format)
    arrays = []
    for name in names:
        value = state[name]
        if value.stride() != parameter.stride():
            value = state[name] = th.empty_like(parameter).copy_(value)
        arrays.append(value.transpose(1, 2).numpy() if rows else value.numpy())
    if not adam:
        arrays.append(np.zeros((0,) * arrays[0].ndim, dtype=np.float32))
    return arrays[0], arrays[1]


class TensorViews:
    """Numpy views of tensors, each set made once and kept while the tensors behind it are the
    same (a tensor replaced, or its storage moved, remakes it). A view holds its tensor, so a
    kept tensor's id is never reused while the view is kept."""

    def __init__(self) -> None:
        self._kept: dict[str, tuple[tuple, object]] = {}

    def get(self, name: str, tensors: Sequence[th.Tensor], make: Callable[[], object]) -> object:
        """The views ``name`` of ``tensors``, made by ``make`` unless they are kept."""
        key = tuple((id(tensor), tensor.data_ptr()) for tensor in tensors)
        kept = self._kept.get(name)
        if kept is None or kept[0] != key:
            kept = self._kept[name] = (key, make())
        return kept[1]


#: ``sparse_inputs`` of :class:`NextStepDQN`: ``"auto"`` (sparse for wide inputs into a hidden
#: layer), ``"on"``, ``"off"`` (always dense).
SPARSE_MODES = ("auto", "on", "off")
#: ``"auto"`` takes the sparse path from this many inputs and first-layer units on. Measured
#: (benchmarks/td_step.py, one CPU thread, minibatch building included): at 2,602 inputs the
#: sparse path with the lazy RMSprop is 2-4 times faster with 100 hidden units, and no faster
#: in whole runs for a linear network (3 units), where building the sparse minibatch costs what
#: it saves.
SPARSE_MIN_INPUTS, SPARSE_MIN_HIDDEN = 256, 32

#: The SB3 settings an exported seed takes from its batch.
_EXPORTED_SETTINGS = (
    "learning_rate", "buffer_size", "learning_starts", "batch_size", "tau", "gamma",
    "target_update_interval", "max_grad_norm", "gradient_steps", "double_dqn",
)  # fmt: skip


class SeedsHeldOut:
    """Some seeds of stacked parameters kept out of the optimizer steps that follow: their
    slices of the parameters and of the optimizer state, as they are now, go back by
    :meth:`put_back` (a state that the steps created goes back to the zeros torch starts it
    from), so for them the steps never happened.

    :param parameters: stacked parameters ``[K, ...]``, all the optimizer's.
    :param optimizer: their optimizer: torch's ``RMSprop`` or :class:`LazyRMSprop`.
    :param seeds: the indices (0..K-1) of the seeds held out.
    :raises ValueError: the optimizer counts steps for all seeds at once (Adam).
    """

    def __init__(
        self, parameters: Sequence[th.Tensor], optimizer: th.optim.Optimizer, seeds: np.ndarray
    ) -> None:
        if not isinstance(optimizer, th.optim.RMSprop):
            raise ValueError(
                f"{type(optimizer).__name__} counts its steps for every seed at once, so a seed "
                "cannot sit out a step; use RMSprop"
            )
        self.optimizer, self.parameters = optimizer, list(parameters)
        self.K = self.parameters[0].shape[0]
        self.index = th.as_tensor(seeds, dtype=th.int64)
        self.values = [parameter.detach()[self.index] for parameter in self.parameters]
        self.states = [
            {name: value[self.index] for name, value in self._seed_state(parameter)}
            for parameter in self.parameters
        ]
        lazy = isinstance(optimizer, LazyRMSprop)
        self.pending = optimizer.hold_seeds(self.index) if lazy else None

    def _seed_state(self, parameter: th.Tensor):
        """The optimizer state tensors of ``parameter`` with a seed dimension."""
        for name, value in self.optimizer.state.get(parameter, {}).items():
            if th.is_tensor(value) and value.dim() and value.shape[0] == self.K:
                yield name, value

    @th.no_grad()
    def put_back(self) -> None:
        """Give the held seeds back their parameters and optimizer state."""
        for parameter, value, saved in zip(self.parameters, self.values, self.states, strict=True):
            parameter[self.index] = value
            for name, state in self._seed_state(parameter):
                state[self.index] = saved.get(name, 0.0)
        if self.pending is not None:
            self.optimizer.put_back_seeds(self.index, self.pending)


def _drawn_seed() -> int:
    """A seed for a learner given none, drawn from torch's global generator (so an unseeded
    learner is as random, and as reproducible under ``torch.manual_seed``, as SB3's)."""
    return int(th.randint(2**31 - 1, ()))


def _is_unbatched(state: dict) -> bool:
    """``state`` is the state dict of SB3's ``DQNPolicy`` (keys ``q_net.q_net.0.weight``...)."""
    return "q_net.q_net.0.weight" in state and "q_net.layers.0.weight" not in state


def seed_major(batch: ReplayBufferSamples) -> ReplayBufferSamples:
    """A minibatch with a leading seed dimension: ``[K, B, ...]`` as is, ``[B, ...]`` as
    K = 1."""
    if batch.observations.dim() == 3:
        return batch
    return ReplayBufferSamples(
        observations=batch.observations.unsqueeze(0),
        actions=batch.actions.unsqueeze(0),
        next_observations=batch.next_observations.unsqueeze(0),
        dones=batch.dones.unsqueeze(0),
        rewards=batch.rewards.unsqueeze(0),
        discounts=None if batch.discounts is None else batch.discounts.unsqueeze(0),
    )


@th.no_grad()
def clip_grad_norm_per_seed_(parameters, max_norm: float) -> th.Tensor:
    """Clip each seed's gradient by its own total 2-norm, as ``torch.nn.utils.clip_grad_norm_``
    clips a lone network's: ``g_k <- g_k * min(1, max_norm / (norm_k + 1e-6))``.

    :param parameters: parameters whose first dimension is the seed (``[K, ...]``).
    :param max_norm: the largest norm a seed's gradient keeps.
    :return: each seed's norm before clipping, ``[K]``.
    """
    grads = [p.grad for p in parameters if p.grad is not None]
    n_seeds = grads[0].shape[0]
    norms = th.stack([th.linalg.vector_norm(g.reshape(n_seeds, -1), dim=1) for g in grads])
    total = th.linalg.vector_norm(norms, dim=0)
    scale = th.clamp(max_norm / (total + 1e-6), max=1.0)
    for g in grads:
        g.mul_(scale.view(-1, *([1] * (g.dim() - 1))))
    return total


def link_successors(learners: Sequence[Sequence[NextStepDQN]]) -> None:
    """Point every learner ``learners[i][t]`` at ``learners[i][t+1]`` (the last at nothing)."""
    for chain in learners:
        for t, learner in enumerate(chain):
            learner.successor = chain[t + 1] if t + 1 < len(chain) else None
