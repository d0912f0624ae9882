"""The numba engine (``--engine numba``): the torch engine's runs to float rounding, each seed
independent of its batch companions, and a resumed run equal to the uninterrupted one."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch as th

from sb3_sigma.errors import ConfigError
from sb3_sigma.learning.config import RunConfig
from sb3_sigma.learning.lazy_rmsprop import LazyRMSprop
from sb3_sigma.learning.trainer import Trainer

pytest.importorskip("numba")

#: The largest difference allowed between the engines, relative to each tensor's largest value.
TOLERANCE = 1e-5


def small(**overrides) -> RunConfig:
    settings = dict(
        horizon=3, iterations=1_000, buffer_size=100, learning_starts=20, batch_size=8,
        target_update_interval=15, eval_interval=1_000, eval_episodes=20,
        final_eval_episodes=50, progress=False,
    )  # fmt: skip
    settings.update(overrides)
    return RunConfig(**settings)


def trained(config: RunConfig, folder, iterations: int, seeds=None) -> Trainer:
    trainer = Trainer(config, folder, seeds)
    for _ in range(iterations):
        trainer.run_iteration()
    return trainer


def relative_difference(a: th.Tensor, b: th.Tensor) -> float:
    return float((a - b).abs().max() / a.abs().max().clamp(min=1e-12))


def learner_tensors(learner) -> list[th.Tensor]:
    """A learner's parameters (online and target) and its optimizer state, as read."""
    tensors = list(learner.policy.state_dict().values())
    for entry in learner.policy.optimizer.state_dict()["state"].values():
        tensors += [entry[name] for name in sorted(entry) if entry[name].dim()]
    return tensors


def assert_same_learner_tensors(a: Trainer, b: Trainer) -> None:
    """Every learner's parameters and optimizer state, bit for bit."""
    for chain_a, chain_b in zip(a.learners, b.learners, strict=True):
        for x_learner, y_learner in zip(chain_a, chain_b, strict=True):
            pairs = zip(learner_tensors(x_learner), learner_tensors(y_learner), strict=True)
            for x, y in pairs:
                assert th.equal(x, y)


CASES = [  # (settings, seeds)
    (dict(learner="idqn", exploration="individual-actions", net="small"), None),
    (dict(learner="idqn", exploration="joint-rules", net="large"), [0, 1, 2, 3]),
    (
        dict(
            learner="sigma",
            exploration="individual-actions",
            net="large",
            loss="huber",
            max_grad_norm=0.5,
            double_dqn=True,
        ),
        None,
    ),  # fmt: skip
    (
        dict(learner="sigma", exploration="individual-rules", net="small", statistic="oh"),
        [0, 1, 2, 3],
    ),  # fmt: skip
    (dict(learner="sigma", exploration="joint-rules", net="small", gradient_steps=2), None),
    (
        dict(
            learner="sigma",
            exploration="individual-actions",
            net="small",
            restarts=2,
            expected_rewards=True,
            weight_init="glorot",
        ),
        [0, 1],
    ),  # fmt: skip
    (dict(learner="sigma-delta", exploration="sequenced", net="small"), [0, 1, 2, 3]),
    (dict(learner="sigma-delta", exploration="sequenced", net="large"), [0, 1, 2, 3]),
    (
        dict(
            learner="sigma-delta",
            exploration="sequenced",
            net="large",
            statistic="oh",
            sparse_inputs="off",
            double_dqn=True,
        ),
        None,
    ),  # fmt: skip
    (
        dict(learner="sigma-delta", exploration="sequenced", net="large", optimizer="adam"),
        [0, 1, 2],
    ),  # fmt: skip
    (
        dict(
            learner="sigma-delta",
            exploration="sequenced",
            net="small",
            sparse_inputs="on",
            tau=0.3,
            target_update_interval=4,
            learning_rate_final=0.0,
        ),
        None,
    ),  # fmt: skip
]


@pytest.mark.parametrize("settings, seeds", CASES)
def test_numba_engine_trains_as_torch(tmp_path, settings, seeds):
    """200 iterations (181 of them learning) with each engine: the same episodes in the memory,
    the same losses and the same networks and optimizer states, to float rounding."""
    runs = [
        trained(small(engine=engine, **settings), tmp_path / engine, 200, seeds)
        for engine in ("torch", "numba")
    ]
    torch_run, numba_run = runs
    for name in ("histories", "actions", "rewards"):
        assert np.array_equal(getattr(torch_run.memory, name), getattr(numba_run.memory, name))
    assert np.all(torch_run.loss_counts == 181)
    losses = np.abs(torch_run.loss_sums - numba_run.loss_sums)
    assert np.all(losses <= TOLERANCE * np.abs(torch_run.loss_sums))
    assert np.all(numba_run.loss_sums > 0)
    for chain_a, chain_b in zip(torch_run.learners, numba_run.learners, strict=True):
        for a, b in zip(chain_a, chain_b, strict=True):
            assert a.engine == "torch" and b.engine == "numba"
            assert type(a.policy.optimizer) is type(b.policy.optimizer)
            tensors = zip(learner_tensors(a), learner_tensors(b), strict=True)
            for x, y in tensors:
                assert relative_difference(x, y) <= TOLERANCE


@pytest.mark.parametrize("net", ["small", "large"])
def test_numba_engine_leaves_a_seed_out_as_torch(tmp_path, net):
    """A seed whose memory restarts (as when its forcing phase ends) sits out the steps until
    its memory holds ``learning_starts`` episodes again, on either engine alike, while its
    companions learn."""
    runs = []
    for engine in ("torch", "numba"):
        config = small(engine=engine, learner="sigma-delta", exploration="sequenced", net=net)
        trainer = trained(config, tmp_path / engine, 60, [0, 1, 2])
        trainer.memory.clear([1])
        for _ in range(60):
            trainer.run_iteration()
        runs.append(trainer)
    torch_run, numba_run = runs
    assert list(numba_run.loss_counts) == [101, 41 + 41, 101] == list(torch_run.loss_counts)
    assert np.array_equal(torch_run.memory.histories, numba_run.memory.histories)
    for chain_a, chain_b in zip(torch_run.learners, numba_run.learners, strict=True):
        for a, b in zip(chain_a, chain_b, strict=True):
            for x, y in zip(learner_tensors(a), learner_tensors(b), strict=True):
                assert relative_difference(x, y) <= TOLERANCE


def test_lazy_rmsprop_is_what_the_numba_engine_steps_on_wide_inputs(tmp_path):
    """sigma-delta's large net at t = 2 takes the lazy RMSprop on either engine, and the numba
    engine keeps its columns' pending decays as torch's does."""
    settings = dict(learner="sigma-delta", exploration="sequenced", net="large")
    runs = [
        trained(small(engine=engine, **settings), tmp_path / engine, 60, [0, 1])
        for engine in ("torch", "numba")
    ]
    a, b = (run.learners[0][2].policy.optimizer for run in runs)
    assert isinstance(a, LazyRMSprop) and isinstance(b, LazyRMSprop)
    (last_a,), (last_b,) = a._lazy.values(), b._lazy.values()
    assert th.equal(last_a, last_b)
    assert bool((last_b < int(b.state[next(iter(b._lazy))]["step"])).any())  # decays pending


@pytest.mark.parametrize("net", ["small", "large"])
def test_numba_seed_alone_equals_the_seed_in_a_batch(tmp_path, net):
    """Seed 3 trained alone and inside the batch of seeds 0-7: the same bits."""
    config = small(engine="numba", learner="sigma-delta", exploration="sequenced", net=net)
    alone = trained(config, tmp_path / "alone", 120, [3])
    batch = trained(config, tmp_path / "batch", 120, list(range(8)))
    assert np.array_equal(alone.memory.histories[0], batch.memory.histories[3])
    for chain_a, chain_b in zip(alone.learners, batch.learners, strict=True):
        for a, b in zip(chain_a, chain_b, strict=True):
            for name, x in a.policy.state_dict().items():
                assert th.equal(x[0], b.policy.state_dict()[name][3]), name


@pytest.mark.parametrize(
    "options",
    [
        dict(net="large"),
        dict(
            optimizer="adam",
            tau=0.3,
            target_update_interval=4,
            gradient_steps=2,
            double_dqn=True,
            loss="huber",
            learning_rate_final=0.0,
        ),  # fmt: skip
    ],
)
def test_numba_run_resumes_bit_for_bit(tmp_path, options):
    """A numba run checkpointed halfway (through the checkpoint file) and restored into a new
    trainer ends with the networks and optimizer states of the run that never stopped."""
    config = small(engine="numba", learner="sigma-delta", exploration="sequenced", **options)
    whole = trained(config, tmp_path / "whole", 90, [0, 1])
    half = trained(config, tmp_path / "half", 50, [0, 1])
    th.save(half.state_dict(), tmp_path / "checkpoint.pt")
    resumed = Trainer(config, tmp_path / "resumed", [0, 1])
    resumed.load_state_dict(th.load(tmp_path / "checkpoint.pt", weights_only=False))
    for _ in range(40):
        resumed.run_iteration()
    assert_same_learner_tensors(whole, resumed)


@pytest.mark.parametrize("optimizer", ["rmsprop", "adam"])
def test_numba_steps_follow_tensors_replaced_mid_run(tmp_path, optimizer):
    """The engine keeps numpy views of the parameters and optimizer states between steps; a
    checkpoint loaded into a trainer that has already stepped replaces the optimizer's state
    tensors, and the steps that follow write into the new ones, as in the run never
    interrupted."""
    config = small(engine="numba", learner="sigma-delta", exploration="sequenced",
                   optimizer=optimizer)  # fmt: skip
    whole = trained(config, tmp_path / "whole", 90, [0, 1])
    half = trained(config, tmp_path / "half", 50, [0, 1])
    th.save(half.state_dict(), tmp_path / "checkpoint.pt")
    for _ in range(7):  # steps the checkpoint does not hold
        half.run_iteration()
    half.load_state_dict(th.load(tmp_path / "checkpoint.pt", weights_only=False))
    for _ in range(40):
        half.run_iteration()
    assert_same_learner_tensors(whole, half)


def test_tensor_views_are_remade_when_a_tensor_moves():
    from sb3_sigma.learning.dqn import TensorViews

    views, made = TensorViews(), []
    weight = th.zeros(2, 3)

    def make():
        made.append(weight.numpy())
        return made[-1]

    first = views.get("w", [weight], make)
    assert views.get("w", [weight], make) is first and len(made) == 1
    weight.add_(1.0)  # written in place: the same view sees it
    assert views.get("w", [weight], make)[0, 0] == 1.0 and len(made) == 1
    weight.data = th.full((2, 3), 5.0)  # new storage: a new view
    assert views.get("w", [weight], make)[0, 0] == 5.0 and len(made) == 2
    other = th.ones(2, 3)
    assert views.get("w", [other], lambda: other.numpy()) is not made[-1]


def test_engine_setting(tmp_path):
    """``--engine numba`` on a run it cannot take is refused naming the option and the fix; a
    run folder records the engine that ran; a config written before the setting reads as
    torch's."""
    with pytest.raises(ConfigError, match="--engine numba runs on the CPU only.*--engine torch"):
        RunConfig(engine="numba", device="cuda").validate()
    assert RunConfig(engine="auto", device="cuda").resolved_engine == "torch"
    trainer = Trainer.create(small(engine="numba", log_dir=str(tmp_path), name="n"), ["t"])
    assert json.loads(trainer.folder.config.read_text())["engine"] == "numba"
    data = small().to_dict()
    del data["engine"]
    assert RunConfig.from_dict(data).engine == "torch"
