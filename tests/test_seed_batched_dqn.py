"""K seeds in one learner: each seed exactly as if alone, exported as a standard SB3 zip.

The benchmark of one TD step at K = 1, 10, 50 (not a test) is
``python benchmarks/td_step.py``.
"""

from __future__ import annotations

import copy
import math
import os
import subprocess
import sys
import zipfile

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3 import DQN
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from stable_baselines3.dqn.policies import DQNPolicy

from sb3_sigma.learning.dqn import NextStepDQN
from sb3_sigma.learning.seed_batch import SeedBatchedDQNPolicy

N_IN, N_NEXT, N_ACTIONS, BATCH = 12, 9, 3, 16


class Spaces(gym.Env):
    """Only the spaces of an (agent, t) view: the learners never step it."""

    def __init__(self, n_inputs: int) -> None:
        self.observation_space = spaces.Box(0.0, 1.0, (n_inputs,), np.float32)
        self.action_space = spaces.Discrete(N_ACTIONS)


class FixedReplay:
    """A replay buffer that cycles through fixed ``[K, B, ...]`` minibatches."""

    def __init__(self, batches: list[ReplayBufferSamples]) -> None:
        self.batches, self.position = batches, 0

    @classmethod
    def random(cls, n_seeds: int, n_inputs: int, n_next: int, rng, n_batches: int = 5):
        shape = (n_seeds, BATCH)

        def floats(*tail):
            return th.from_numpy(rng.random((*shape, *tail), dtype=np.float32))

        return cls(
            [
                ReplayBufferSamples(
                    observations=floats(n_inputs),
                    actions=th.from_numpy(rng.integers(0, N_ACTIONS, (*shape, 1))),
                    next_observations=floats(n_next),
                    dones=th.from_numpy((rng.random((*shape, 1)) < 0.2).astype(np.float32)),
                    rewards=floats(1) * 4 - 2,
                    discounts=None,
                )
                for _ in range(n_batches)
            ]
        )

    def part(self, index) -> FixedReplay:
        """Some seeds' minibatches (``index`` a list: ``[K', B, ...]``), or one seed's as a lone
        learner's buffer gives them (``index`` an int: ``[B, ...]``)."""
        return FixedReplay(
            [ReplayBufferSamples(*(x[index] for x in b[:5]), None) for b in self.batches]
        )

    def sample(self, batch_size: int, env=None) -> ReplayBufferSamples:
        batch = self.batches[self.position % len(self.batches)]
        self.position += 1
        return batch

    def state_dict(self) -> dict:
        return {"position": self.position}

    def load_state_dict(self, state: dict) -> None:
        self.position = state["position"]


def learner(seeds, n_inputs=N_IN, hidden=8, **kwargs) -> NextStepDQN:
    """A K-seeded learner, or (``seeds`` an int) a lone one built as the trainer builds it."""
    settings = dict(
        learning_rate=0.01, batch_size=BATCH, gamma=0.9, max_grad_norm=math.inf,
        policy_kwargs={"net_arch": [hidden] if hidden else [], "optimizer_class": th.optim.RMSprop},
        replay_buffer_kwargs={}, device="cpu",
    )  # fmt: skip
    settings.update(kwargs)
    if isinstance(seeds, int):
        return NextStepDQN("MlpPolicy", Spaces(n_inputs), seed=seeds, **settings)
    return NextStepDQN("MlpPolicy", Spaces(n_inputs), seeds=seeds, **settings)


def chain(seeds, data: FixedReplay, data_next: FixedReplay, **kwargs):
    """(agent, t) and its successor (agent, t+1), each with its own minibatches."""
    head = learner(seeds, **kwargs)
    tail = learner(_successor_seeds(seeds), n_inputs=N_NEXT, **kwargs)
    head.replay_buffer, tail.replay_buffer, head.successor = data, data_next, tail
    return head, tail


def _successor_seeds(seeds):
    return seeds + 100 if isinstance(seeds, int) else [s + 100 for s in seeds]


def train(head, tail, steps: int):
    """``steps`` lockstep iterations; the targets are copied every 25."""
    losses = []
    for step in range(steps):
        head.train(1, BATCH)
        tail.train(1, BATCH)
        losses.append(np.concatenate([head.last_losses, tail.last_losses]))
        if step % 25 == 24:
            head.sync_target()
            tail.sync_target()
    return np.array(losses)


def seed_parameters(model: NextStepDQN, k: int) -> list[th.Tensor]:
    return [p[k] for p in [*model.q_net.parameters(), *model.q_net_target.parameters()]]


SEEDS = [3, 0, 7, 5]


def data_for(seeds):
    """Minibatches of (agent, t) and (agent, t+1); a seed gets the same ones whichever batch it
    is in (each seed's own stream)."""
    parts = [FixedReplay.random(1, N_IN, N_NEXT, np.random.default_rng(s)) for s in seeds]
    nexts = [FixedReplay.random(1, N_NEXT, 1, np.random.default_rng(s + 50)) for s in seeds]
    return _stack(parts), _stack(nexts)


def _stack(parts: list[FixedReplay]) -> FixedReplay:
    """K one-seed buffers as one ``[K, B, ...]`` buffer."""
    return FixedReplay(
        [
            ReplayBufferSamples(
                *(th.cat(x) for x in zip(*(b[:5] for b in batches), strict=True)), None
            )
            for batches in zip(*(p.batches for p in parts), strict=True)
        ]
    )


@pytest.mark.parametrize(
    "hidden, settings",
    [(8, {}), (0, {"loss": "huber"}), (8, {"max_grad_norm": 0.05})],
    ids=["mse", "huber-linear", "clipped"],
)
@pytest.mark.slow
def test_each_seed_trains_exactly_as_a_lone_learner(hidden, settings):
    """K = 4 in one learner vs four lone learners fed the same minibatches, 200 steps."""
    data, data_next = data_for(SEEDS)
    head, tail = chain(SEEDS, data, data_next, hidden=hidden, **settings)
    batched = train(head, tail, 200)
    for k, seed in enumerate(SEEDS):
        lone_head, lone_tail = chain(
            seed, data.part(k), data_next.part(k), hidden=hidden, **settings
        )
        assert lone_head.n_seeds == 1 and lone_head.seeds == [seed]
        lone = train(lone_head, lone_tail, 200)
        np.testing.assert_allclose(batched[:, [k, len(SEEDS) + k]], lone, rtol=1e-5)
        for model, alone in ((head, lone_head), (tail, lone_tail)):
            for a, b in zip(seed_parameters(model, k), seed_parameters(alone, 0), strict=True):
                th.testing.assert_close(a, b, rtol=1e-6, atol=1e-6)
        # Bitwise in fact (forward, backward, RMSprop and clipping are all per slice):
        assert np.array_equal(batched[:, [k, len(SEEDS) + k]], lone)
        for model, alone in ((head, lone_head), (tail, lone_tail)):
            assert all(
                th.equal(a, b)
                for a, b in zip(seed_parameters(model, k), seed_parameters(alone, 0), strict=True)
            )
    assert head.last_loss == pytest.approx(head.last_losses.mean())


def test_a_seed_does_not_depend_on_its_companions():
    """Seed 3 inside [3, 0, 7, 5] and inside [3, 9]: the same numbers, bit for bit."""
    runs = []
    for seeds in (SEEDS, [3, 9]):
        head, tail = chain(seeds, *data_for(seeds))
        runs.append((train(head, tail, 100), head, tail))
    (big, head4, tail4), (small, head2, tail2) = runs
    assert np.array_equal(big[:, [0, 4]], small[:, [0, 2]])
    for a, b in zip(seed_parameters(head4, 0), seed_parameters(head2, 0), strict=True):
        assert th.equal(a, b)


def test_initialisation_is_sb3s_mlp_policy_under_each_seed():
    """Seed k's slice is what SB3's own MlpPolicy gets from ``DQN(..., seed=seeds[k])``."""
    batch = learner(SEEDS, hidden=8)
    for k, seed in enumerate(SEEDS):
        kwargs = {"net_arch": [8]}
        sb3 = DQN("MlpPolicy", Spaces(N_IN), seed=seed, buffer_size=1, policy_kwargs=kwargs)
        own = [*sb3.q_net.parameters(), *sb3.q_net_target.parameters()]
        for a, b in zip(seed_parameters(batch, k), own, strict=True):
            assert th.equal(a, b)


def test_glorot_initialisation_is_keras_dense_under_each_seed(tmp_path):
    """``weight_init="glorot"``: Glorot-uniform weights (limit sqrt(6 / (in + out))), zero
    biases, target equal to online, each seed from its own generator whatever its companions;
    the exported seed is SB3's plain zip with those weights."""
    kwargs = {"net_arch": [8], "optimizer_class": th.optim.RMSprop, "weight_init": "glorot"}
    batch = learner(SEEDS, policy_kwargs=kwargs)
    alone = learner([SEEDS[2]], policy_kwargs=kwargs)
    default = learner(SEEDS)
    for k in range(len(SEEDS)):
        online = seed_parameters(batch, k)
        for layer in batch.q_net.layers:
            n_out, n_in = layer.weight.shape[1:]
            limit = math.sqrt(6 / (n_in + n_out))
            weight = layer.weight[k]
            assert weight.abs().max() <= limit and weight.abs().max() > 0.5 * limit
            assert th.equal(layer.bias[k], th.zeros(n_out))
        half = len(online) // 2
        for a, b in zip(online[:half], online[half:], strict=True):
            assert th.equal(a, b)  # the target starts as the online network
        assert not th.equal(online[0], seed_parameters(default, k)[0])
    for a, b in zip(seed_parameters(batch, 2), seed_parameters(alone, 0), strict=True):
        assert th.equal(a, b)
    batch.save_seed(1, tmp_path / "seed.zip")
    plain = DQN.load(tmp_path / "seed.zip")
    assert type(plain.policy) is DQNPolicy
    for a, b in zip(plain.q_net.parameters(), batch.q_net.parameters(), strict=True):
        assert th.equal(a, b[1])
    with pytest.raises(ValueError, match="weight_init must be one of torch, glorot"):
        learner(SEEDS, policy_kwargs={**kwargs, "weight_init": "he"})


def test_exported_seed_is_a_standard_sb3_zip(tmp_path):
    data, data_next = data_for(SEEDS)
    head, tail = chain(SEEDS, data, data_next, hidden=8)
    train(head, tail, 30)
    k = 2
    head.save_seed(k, tmp_path / "seed.zip")
    with zipfile.ZipFile(tmp_path / "seed.zip") as archive:
        assert {"data", "policy.pth", "policy.optimizer.pth"} <= set(archive.namelist())
    x = th.rand(7, N_IN)
    expected = head.q_values(x.expand(len(SEEDS), -1, -1))[k].detach()

    plain = DQN.load(tmp_path / "seed.zip")  # SB3 alone: its own MlpPolicy module
    assert type(plain.policy) is DQNPolicy and plain.seed == SEEDS[k]
    for a, b in zip(plain.q_net.parameters(), head.q_net.parameters(), strict=True):
        assert th.equal(a, b[k])
    with th.no_grad():  # SB3's nn.Linear vs the batched kernel: the same to float rounding
        th.testing.assert_close(plain.q_net(x), expected, rtol=1e-6, atol=1e-6)

    loaded = NextStepDQN.load(tmp_path / "seed.zip", env=Spaces(N_IN))
    assert isinstance(loaded.policy, SeedBatchedDQNPolicy) and loaded.seeds == [SEEDS[k]]
    with th.no_grad():
        assert th.equal(loaded.q_net(x), expected)  # the training code path: bit for bit
    # The RMSprop state came along: the loaded learner continues as seed k of the batch does.
    loaded.successor = learner(SEEDS[k] + 100, n_inputs=N_NEXT)
    loaded.successor.policy.load_seed_state_dict(0, tail.policy.seed_state_dict(k))
    loaded.replay_buffer = data.part([k])
    loaded.replay_buffer.position = head.replay_buffer.position
    for _ in range(20):
        head.train(1, BATCH)
        loaded.train(1, BATCH)
        assert loaded.last_losses[0] == head.last_losses[k]
    for a, b in zip(loaded.q_net.parameters(), head.q_net.parameters(), strict=True):
        assert th.equal(a[0], b[k])


def test_seed_arguments():
    assert learner(5).seeds == [5]
    model = NextStepDQN("MlpPolicy", Spaces(N_IN), n_seeds=3, seed=5, replay_buffer_kwargs={})
    assert model.seeds == [5, 6, 7] and model.q_net.layers[0].weight.shape == (3, 64, N_IN)
    with pytest.raises(ValueError, match="MlpPolicy"):
        NextStepDQN("CnnPolicy", Spaces(N_IN), seeds=[1, 2], replay_buffer_kwargs={})


def test_a_lone_learner_saves_sb3s_format_and_a_batch_saves_itself(tmp_path):
    lone, batch = learner(4), learner([4, 1])
    lone.save(tmp_path / "lone.zip")
    assert type(DQN.load(tmp_path / "lone.zip").policy) is DQNPolicy
    batch.save(tmp_path / "batch.zip")
    again = NextStepDQN.load(tmp_path / "batch.zip", env=Spaces(N_IN))
    assert again.seeds == [4, 1]
    for a, b in zip(again.q_net.parameters(), batch.q_net.parameters(), strict=True):
        assert th.equal(a, b)


def test_a_checkpoint_of_an_unbatched_learner_loads_into_one_seed():
    """Checkpoints written before seed batching hold SB3's DQNPolicy state: still readable."""
    lone = learner(4)
    memory = lone.replay_buffer  # a LearnerReplayBuffer: its sampler state is in checkpoints
    lone.replay_buffer = FixedReplay.random(1, N_IN, 1, np.random.default_rng(0)).part(0)
    lone.train(3, BATCH)
    lone.replay_buffer = memory
    state = lone.export_seed(0).state_dict()
    assert "q_net.q_net.0.weight" in state["policy"]  # SB3's own DQNPolicy keys
    again = learner(9)
    again.load_state_dict(state)
    expected, restored = lone.state_dict(), again.state_dict()
    for key, value in expected["policy"].items():
        assert th.equal(restored["policy"][key], value)
    for index, entry in expected["optimizer"]["state"].items():
        assert th.equal(restored["optimizer"]["state"][index]["square_avg"], entry["square_avg"])


def test_history_q_values_equal_the_full_forward_pass():
    model = learner([3, 0, 7], n_inputs=N_IN, hidden=8)
    d_history, n_histories = 5, 11
    histories = th.from_numpy(
        np.random.default_rng(0).random((n_histories, d_history), dtype=np.float32)
    )
    contexts = th.rand(3, N_IN - d_history)
    full = th.cat([histories.expand(3, -1, -1), contexts[:, None].expand(-1, n_histories, -1)], 2)
    with th.no_grad():
        expected = model.q_net(full)
    shared = model.history_q_values(histories, contexts)
    assert shared.shape == (3, n_histories, N_ACTIONS)
    th.testing.assert_close(shared, expected, rtol=1e-5, atol=1e-5)
    lone = learner(3, n_inputs=N_IN, hidden=8)  # seed 3 alone, the planner's 1-D context: [n, A]
    assert th.equal(lone.history_q_values(histories, contexts[0]), shared[0])
    everything = th.rand(n_histories, N_IN)  # no context at all (i-DQN)
    with th.no_grad():
        expected = model.q_net(everything)
    th.testing.assert_close(
        model.history_q_values(everything, th.zeros(3, 0)), expected, rtol=1e-5, atol=1e-5
    )


def test_state_dict_round_trip_continues_bit_for_bit():
    seeds = [3, 0, 7]
    head, tail = chain(seeds, *data_for(seeds))
    train(head, tail, 30)
    saved = copy.deepcopy([head.state_dict(), tail.state_dict()])
    expected = train(head, tail, 20)
    again_head, again_tail = chain([11, 12, 13], *data_for(seeds))  # other initial weights
    again_head.load_state_dict(saved[0])
    again_tail.load_state_dict(saved[1])
    assert np.array_equal(train(again_head, again_tail, 20), expected)
    for a, b in zip(again_head.q_net.parameters(), head.q_net.parameters(), strict=True):
        assert th.equal(a, b)


def test_a_successor_with_other_seed_counts_is_refused():
    head, tail = learner([1, 2]), learner([1, 2, 3], n_inputs=N_NEXT)
    head.successor = tail
    head.replay_buffer = FixedReplay.random(2, N_IN, N_NEXT, np.random.default_rng(0))
    with pytest.raises(ValueError, match="successor"):
        head.train(1, BATCH)


ALIGNMENT_PROBE = """
import sb3_sigma, os, torch as th
th.set_num_threads(1)  # as the trainer runs (--torch-threads 1)
th.manual_seed(0)
W, X, b = th.randn(4, 3, 77), th.randn(4, 50, 77).transpose(1, 2), th.randn(4, 3, 1)
out = th.baddbmm(b, W, X)
alone = [th.baddbmm(b[k:k + 1].clone(), W[k:k + 1].clone(), X[k:k + 1].clone()) for k in range(4)]
print(os.environ["MKL_CBWR"], all(th.equal(out[k:k + 1], alone[k]) for k in range(4)))
"""


@pytest.mark.slow
def test_importing_the_package_makes_a_seeds_products_independent_of_its_offset():
    """Seed k's slice of stacked weights (3 x 77 floats: odd seeds sit at unaligned offsets)
    gives the bits of the same seed alone, in a process whose environment does not set
    MKL_CBWR (the package asks MKL for reproducible results; see sb3_sigma/__init__.py)."""
    env = {key: value for key, value in os.environ.items() if key != "MKL_CBWR"}
    result = subprocess.run(
        [sys.executable, "-c", ALIGNMENT_PROBE], capture_output=True, text=True, env=env,
        timeout=120,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert result.stdout.split() == ["AVX2,STRICT", "True"]
