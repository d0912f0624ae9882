"""The DQN of one (agent, timestep): an SB3 ``DQN`` whose TD target uses the NEXT timestep's
target network (thesis Eq. 4.2.1, Alg. 4 line 28).

    y = r                                              at the last step (t = h - 1)
    y = r + gamma * max_a' Qhat^i_{t+1}(next input, a')  otherwise

``Qhat^i_{t+1}`` is the target network of :attr:`NextStepDQN.successor`, the same agent's learner
of step t+1. The successor is a link, not a saved parameter: :func:`link_successors` restores it
after SB3's ``load``. Everything else (policy, optimizer state, saving as a standard SB3 zip) is
SB3's own.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch as th
import torch.nn.functional as F
from stable_baselines3 import DQN
from stable_baselines3.common.logger import Logger

from .config import LOSSES
from .replay import LearnerReplayBuffer


class NextStepDQN(DQN):
    """The learner Q^i_t.

    :param policy: SB3 policy (``"MlpPolicy"``).
    :param env: the (agent, t) view (gives the observation and action spaces).
    :param loss: ``"mse"`` (squared error, the thesis) or ``"huber"``.
    :param kwargs: passed to SB3's ``DQN``: the settings :meth:`train` uses (learning_rate,
        batch_size, gamma, max_grad_norm, policy_kwargs, seed, device) and
        ``replay_buffer_kwargs`` for :class:`~sb3_sigma.learning.replay.LearnerReplayBuffer`.
        The trainer runs the schedule itself (learning starts, target copies, exploration), so
        SB3's own settings for those are not used.
    """

    def __init__(self, policy, env, loss: str = "mse", **kwargs) -> None:
        kwargs.setdefault("replay_buffer_class", LearnerReplayBuffer)
        self.loss = loss
        self.successor: NextStepDQN | None = None
        super().__init__(policy, env, **kwargs)
        self.set_logger(Logger(folder=None, output_formats=[]))  # the trainer logs; SB3 needs one

    def _excluded_save_params(self) -> list[str]:
        # The memory is the run's, not the model's: a loaded learner gets none.
        return [*super()._excluded_save_params(), "successor", "replay_buffer_kwargs"]

    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        """``gradient_steps`` steps of the next-timestep TD loss; the mean loss is recorded."""
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        loss_fn = getattr(F, LOSSES[self.loss])
        losses = []
        for _ in range(gradient_steps):
            batch = self.replay_buffer.sample(batch_size)
            with th.no_grad():
                if self.successor is None:
                    target = batch.rewards
                else:
                    next_q = self.successor.q_net_target(batch.next_observations).max(dim=1)[0]
                    target = batch.rewards + (1 - batch.dones) * self.gamma * next_q[:, None]
            q = th.gather(self.q_net(batch.observations), dim=1, index=batch.actions.long())
            loss = loss_fn(q, target)
            self.policy.optimizer.zero_grad()
            loss.backward()
            if np.isfinite(self.max_grad_norm):
                th.nn.utils.clip_grad_norm_(self.policy.parameters(), self.max_grad_norm)
            self.policy.optimizer.step()
            losses.append(loss.item())
        self._n_updates += gradient_steps
        self.last_loss = float(np.mean(losses))

    @th.no_grad()
    def history_q_values(self, history_features: th.Tensor, context: th.Tensor) -> th.Tensor:
        """Q-values of every history at once, sharing the context (thesis Alg. 2).

        The first linear layer is split into its history columns and its context columns, so the
        context (sigma_t and earlier rules, identical for every history) is multiplied once
        instead of once per history.

        :param history_features: ``[n_histories, d_history]`` one-hot AOH rows.
        :param context: ``[d_context]``.
        :return: ``[n_histories, n_actions]``.
        """
        layers = self.q_net.q_net
        first = layers[0]
        d = history_features.shape[1]
        hidden = history_features @ first.weight[:, :d].T + (
            first.weight[:, d:] @ context + first.bias
        )
        for layer in layers[1:]:
            hidden = layer(hidden)
        return hidden

    def sync_target(self) -> None:
        """Copy the online network into the target network."""
        self.q_net_target.load_state_dict(self.q_net.state_dict())

    def state_dict(self) -> dict:
        """Everything this learner needs to continue bit for bit (its checkpoint part)."""
        return {
            "policy": self.policy.state_dict(),
            "optimizer": self.policy.optimizer.state_dict(),
            "n_updates": self._n_updates,
            "replay": self.replay_buffer.state_dict(),
        }

    def load_state_dict(self, state: dict) -> None:
        self.policy.load_state_dict(state["policy"])
        self.policy.optimizer.load_state_dict(state["optimizer"])
        self._n_updates = state["n_updates"]
        self.replay_buffer.load_state_dict(state["replay"])


def link_successors(learners: Sequence[Sequence[NextStepDQN]]) -> None:
    """Point every learner ``learners[i][t]`` at ``learners[i][t+1]`` (the last at nothing)."""
    for chain in learners:
        for t, learner in enumerate(chain):
            learner.successor = chain[t + 1] if t + 1 < len(chain) else None
