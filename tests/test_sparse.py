"""Sparse sigma: the first layer on each seed's touched columns only, and the exact lazy RMSprop.

Both give the dense network and torch's RMSprop to float rounding. The timing of dense against
sparse (not a test) is ``python benchmarks/td_step.py``.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3 import DQN

from sb3_sigma.learning.config import RunConfig
from sb3_sigma.learning.dqn import SPARSE_MIN_HIDDEN, SPARSE_MIN_INPUTS, NextStepDQN, SeedsHeldOut
from sb3_sigma.learning.lazy_rmsprop import (
    LazyRMSprop,
    column_major_,
    column_span,
    is_column_major,
)
from sb3_sigma.learning.replay import EpisodeMemory
from sb3_sigma.learning.trainer import Trainer

BATCH, RTOL = 16, 1e-5


def trained(folder, **settings) -> Trainer:
    """A Dec-Tiger h = 3 trainer after 200 iterations (its memory full)."""
    config = RunConfig(
        horizon=3, iterations=10, buffer_size=200, batch_size=8, progress=False, **settings
    )
    trainer = Trainer(config, folder)
    for _ in range(200):
        trainer.run_iteration()
    return trainer


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A real sigma-delta run's memory (Dec-Tiger h = 3: sigma_2 has 2,592 entries, 32 of
    them non-zero under deterministic rules) and its layouts."""
    trainer = trained(
        tmp_path_factory.mktemp("run"), learner="sigma-delta", exploration="sequenced",
        learning_starts=200, seed=3,
    )  # fmt: skip
    return trainer.memory, trainer.layouts


def reordered(source: EpisodeMemory, orders: list[np.ndarray]) -> EpisodeMemory:
    """A memory of ``len(orders)`` seeds whose seed k holds the source's episodes in
    ``orders[k]``."""
    n_agents, horizon = source.histories.shape[2:]
    rules = source.rules
    memory = EpisodeMemory(
        source.capacity, n_agents, horizon, [c.size for c in source.sigmas],
        None if rules is None else [c.size for c in rules], n_seeds=len(orders),
    )  # fmt: skip
    for e in range(len(orders[0])):
        picks = np.array([order[e] for order in orders])
        memory.add(
            source.histories[0, picks], source.actions[0, picks], source.rewards[0, picks],
            [c.gather(picks) for c in source.sigmas],
            None if rules is None else [c.gather(picks) for c in rules],
        )  # fmt: skip
    return memory


@pytest.fixture(scope="module")
def memory(run):
    source, _ = run
    rng = np.random.default_rng(0)
    return reordered(source, [rng.permutation(source.size) for _ in range(3)])


class Spaces(gym.Env):
    def __init__(self, n_inputs: int) -> None:
        self.observation_space = spaces.Box(0.0, 1.0, (n_inputs,), np.float32)
        self.action_space = spaces.Discrete(3)


def chain(
    memory, layouts, mode, seeds=(1, 2, 3), hidden=16, i=1, t=1, sampling=(7, 8, 9),
    optimizer=th.optim.RMSprop, double_dqn=False,
):  # fmt: skip
    """Learner (i, t) on ``memory`` and its successor (i, t+1), with ``sparse_inputs=mode``."""

    def learner(t, seeds):
        return NextStepDQN(
            "MlpPolicy", Spaces(layouts[i][t].input_size), seeds=seeds, sparse_inputs=mode,
            learning_rate=1e-3, gamma=1.0, max_grad_norm=1.0, batch_size=BATCH, device="cpu",
            double_dqn=double_dqn,
            policy_kwargs={"net_arch": [hidden] if hidden else [], "optimizer_class": optimizer},
            replay_buffer_kwargs={
                "memory": memory, "layout": layouts[i][t],
                "next_layout": layouts[i][t + 1] if t + 1 < len(layouts[i]) else None,
                "seeds": list(sampling),
            },
        )  # fmt: skip

    head, tail = learner(t, list(seeds)), learner(t + 1, [s + 100 for s in seeds])
    head.successor = tail
    return head, tail


def train(head, tail, steps):
    for _ in range(steps):
        tail.train(1, BATCH)
        head.train(1, BATCH)


def assert_close_states(a: NextStepDQN, b: NextStepDQN, rtol=RTOL) -> None:
    for x, y in zip(a.policy.q_net.parameters(), b.policy.q_net.parameters(), strict=True):
        th.testing.assert_close(x, y, rtol=rtol, atol=rtol * float(x.detach().abs().max()))
    sa, sb = a.policy.optimizer.state_dict(), b.policy.optimizer.state_dict()
    assert sa["param_groups"] == sb["param_groups"]
    for index, entry in sa["state"].items():
        assert float(entry["step"]) == float(sb["state"][index]["step"])
        for name, v in entry.items():  # RMSprop's square_avg, Adam's exp_avg and exp_avg_sq
            w = sb["state"][index][name]
            th.testing.assert_close(v, w, rtol=rtol, atol=rtol * float(v.abs().max()))


def test_sparse_inputs_are_the_dense_inputs(memory, run):
    """Each seed's touched columns, each once; the context (sigma and the earlier agents'
    rules) held once per distinct context of the seed's minibatch, picked by its rows."""
    _, layouts = run
    slots = np.random.default_rng(1).integers(0, memory.size, (3, 50))
    for chain_ in layouts:
        for layout in chain_:
            sparse = memory.sparse_inputs(layout, slots)
            dense = th.from_numpy(memory.inputs(layout, slots))
            assert th.equal(sparse.dense(), dense)
            for k in range(3):
                columns = sparse.all_columns[k]
                assert len(set(columns.tolist())) == len(columns)
                touched = th.nonzero(dense[k].abs().sum(0)).squeeze(1)
                valid = columns[sparse.all_valid[k]]  # a part whose rows are stored dense: all
                assert set(touched.tolist()) <= set(valid.tolist())
                context = slice(layout.history_width, layout.input_size)
                n_distinct = len(th.unique(dense[k][:, context], dim=0))
                assert int(sparse.pick[k].max()) + 1 == n_distinct
                contexts = sparse.shared.dense()[k, :n_distinct, context]
                assert len(th.unique(contexts, dim=0)) == n_distinct
    layout = layouts[1][2]  # 2,710 inputs: the minibatch touches few of them, in few contexts
    sparse = memory.sparse_inputs(layout, slots)
    assert sparse.all_columns.shape[1] < layout.input_size / 4
    assert sparse.shared.values.shape[2] < 50 / 2


@pytest.fixture(scope="module")
def stochastic(tmp_path_factory):
    """A sigma-DQN run under individual actions: its sigma rows are dense (stochastic rules)
    and few per minibatch once the greedy rules settle."""
    trainer = trained(
        tmp_path_factory.mktemp("stochastic"), learner="sigma", exploration="individual-actions",
        learning_starts=50, seed=4,
    )  # fmt: skip
    rng = np.random.default_rng(3)
    memory = reordered(trainer.memory, [rng.permutation(200) for _ in range(3)])
    return memory, trainer.layouts


def test_dense_stored_contexts_are_copied_whole_once_per_distinct_context(stochastic):
    memory, layouts = stochastic
    layout = layouts[0][2]
    assert memory.sigmas[2].dense_row  # sigma_2 rows stored dense
    slots = np.random.default_rng(1).integers(0, memory.size, (3, 50))
    sparse = memory.sparse_inputs(layout, slots)
    assert th.equal(sparse.dense(), th.from_numpy(memory.inputs(layout, slots)))
    assert sparse.shared.columns.shape[1] == layout.sigma_size  # every sigma column, valid
    assert bool(sparse.shared.valid.all())
    assert sparse.shared.values.shape[2] < 50  # each distinct sigma once
    rng = np.random.default_rng(0)  # minibatches of 16: mostly smaller than dense so
    draws = [rng.integers(0, memory.size, (3, 16)) for _ in range(20)]
    assert sum(memory.sparse_inputs(layout, d, 0.5) is not None for d in draws) >= 15


@pytest.mark.slow
def test_sparse_training_on_dense_stored_contexts_gives_the_dense_numbers(stochastic):
    memory, layouts = stochastic
    dense, sparse = (chain(memory, layouts, mode, i=0) for mode in ("off", "on"))
    train(*dense, 60)
    train(*sparse, 60)
    for a, b in zip(dense, sparse, strict=True):
        assert_close_states(a, b)
        np.testing.assert_allclose(a.last_losses, b.last_losses, rtol=RTOL)


@pytest.mark.parametrize("hidden", [0, 16])
@pytest.mark.slow
def test_sparse_training_gives_the_dense_numbers(memory, run, hidden):
    _, layouts = run
    dense, sparse = (chain(memory, layouts, mode, hidden=hidden) for mode in ("off", "on"))
    assert type(dense[0].policy.optimizer) is th.optim.RMSprop
    assert isinstance(sparse[0].policy.optimizer, LazyRMSprop)
    train(*dense, 100)
    train(*sparse, 100)
    for a, b in zip(dense, sparse, strict=True):
        assert_close_states(a, b)
        np.testing.assert_allclose(a.last_losses, b.last_losses, rtol=RTOL)


def test_sparse_with_adam_and_double_dqn_gives_the_dense_numbers(memory, run):
    """--optimizer adam --double-dqn on the sparse path: the first weight's gradient is made
    dense for Adam (which moves untouched columns too), and the double-DQN target takes the
    successor's online pass on sparse inputs."""
    _, layouts = run
    dense, sparse = (
        chain(memory, layouts, mode, optimizer=th.optim.Adam, double_dqn=True)
        for mode in ("off", "on")
    )
    assert type(sparse[0].policy.optimizer) is th.optim.Adam
    train(*dense, 40)
    train(*sparse, 40)
    for a, b in zip(dense, sparse, strict=True):
        assert_close_states(a, b)
        np.testing.assert_allclose(a.last_losses, b.last_losses, rtol=RTOL)


def test_sparse_with_plain_rmsprop_gives_the_dense_numbers(memory, run):
    _, layouts = run
    dense = chain(memory, layouts, "off")
    plain = chain(memory, layouts, "on")
    for learner in plain:  # the sparse path, the first weight's gradient made dense
        learner.lazy_rmsprop = False
        learner._setup_model()
    assert type(plain[0].policy.optimizer) is th.optim.RMSprop
    train(*dense, 30)
    train(*plain, 30)
    for a, b in zip(dense, plain, strict=True):
        assert_close_states(a, b)


def test_lazy_rmsprop_is_torch_rmsprop_with_untouched_columns():
    K, n_out, n_in, steps = 3, 4, 40, 60
    rng = np.random.default_rng(0)
    start = th.from_numpy(rng.standard_normal((K, n_out, n_in)).astype(np.float32))
    plain = th.nn.Parameter(start.clone())
    lazy = column_major_(th.nn.Parameter(start.clone()))
    dense_opt = th.optim.RMSprop([plain], lr=0.01)
    lazy_opt = LazyRMSprop([lazy], lazy=[lazy], lr=0.01)
    for step in range(steps):
        width = int(rng.integers(1, 8))
        columns = np.stack([rng.choice(n_in // 2, width, replace=False) for _ in range(K)])
        columns = np.sort(columns, axis=1)
        valid = rng.random((K, width)) < 0.8  # some padding columns (zero gradient)
        grad = rng.standard_normal((K, n_out, width)).astype(np.float32) * valid[:, None]
        columns, grad, valid = (th.from_numpy(x) for x in (columns, grad, valid))
        full = th.zeros(K, n_out, n_in).scatter_(2, columns.unsqueeze(1).expand_as(grad), grad)
        plain.grad = full
        dense_opt.step()
        if step % 10 == 9:  # now and then a dense gradient
            lazy.grad = full.clone()
        else:
            lazy_opt.set_column_grad(lazy, columns, grad, valid)
        lazy_opt.step()
        lazy.grad = None
        if step == steps // 2:  # reading the state mid-way changes nothing but rounding
            lazy_opt.state_dict()
    state, lazy_state = dense_opt.state_dict(), lazy_opt.state_dict()
    th.testing.assert_close(lazy.detach(), plain.detach(), rtol=1e-6, atol=1e-7)
    assert float(lazy_state["state"][0]["step"]) == steps
    th.testing.assert_close(
        lazy_state["state"][0]["square_avg"], state["state"][0]["square_avg"], rtol=1e-6, atol=0
    )
    assert lazy_state["param_groups"] == state["param_groups"]
    untouched = lazy[:, :, n_in // 2 :]  # never had a gradient: never moved, v never set
    assert th.equal(untouched, start[:, :, n_in // 2 :])
    fresh = th.optim.RMSprop([th.nn.Parameter(start.clone())], lr=0.01)
    fresh.load_state_dict(lazy_state)  # a standard torch RMSprop state


@pytest.mark.parametrize(
    "columns",
    [[[0, 3, 5, 7], [1, 2, 8, 11]], [[2, 3, 4, 5], [2, 3, 4, 5]]],
    ids=["gathered", "one-range"],  # one range for every seed: stepped in place, as views
)
def test_lazy_rmsprop_on_columns_stepped_every_time_is_torchs_bitwise(columns):
    """Columns with a gradient at every step (no missed decays) take exactly torch's update,
    whether the step gathers their weights or is handed them (and their gradient as rows)."""
    K, n_out, n_in = 2, 5, 12
    columns = th.tensor(columns)
    assert (column_span(columns) is not None) == (columns[0, 0] == columns[1, 0])
    width = columns.shape[1]
    rng = np.random.default_rng(3)
    start = th.from_numpy(rng.standard_normal((K, n_out, n_in)).astype(np.float32))
    plain = th.nn.Parameter(start.clone())
    dense_opt = th.optim.RMSprop([plain], lr=0.01, alpha=0.9)
    lazy = [column_major_(th.nn.Parameter(start.clone())) for _ in range(2)]
    lazy_opts = [LazyRMSprop([w], lazy=[w], lr=0.01, alpha=0.9) for w in lazy]
    for _ in range(30):
        grad = th.from_numpy(rng.standard_normal((K, width, n_out)).astype(np.float32))
        full = th.zeros(K, n_out, n_in)
        full.scatter_(2, columns.unsqueeze(1).expand(-1, n_out, -1), grad.transpose(1, 2))
        plain.grad = full
        dense_opt.step()
        lazy_opts[0].set_column_grad(lazy[0], columns, grad.transpose(1, 2).contiguous())
        current = lazy[1].detach().gather(2, columns.unsqueeze(1).expand(-1, n_out, -1))
        lazy_opts[1].set_column_grad(lazy[1], columns, grad.transpose(1, 2), weight=current)
        for optimizer in lazy_opts:
            optimizer.step()
    square_avg = dense_opt.state_dict()["state"][0]["square_avg"]
    for w, optimizer in zip(lazy, lazy_opts, strict=True):
        assert th.equal(w.detach(), plain.detach())  # untouched columns never moved
        assert th.equal(optimizer.state_dict()["state"][0]["square_avg"], square_avg)


def test_a_seed_held_out_of_lazy_steps_is_as_if_it_never_took_them():
    """Seed 1 sits out steps 20-39 (a forced start waiting for its memory) while seeds 0 and 2
    step: every seed's weights and square averages are those of torch's RMSprop on that seed
    alone, taking only its own steps (to float rounding: the lazy decays are one rounding)."""
    K, n_out, n_in, steps, held = 3, 4, 30, 60, range(20, 40)
    rng = np.random.default_rng(1)
    start = th.from_numpy(rng.standard_normal((K, n_out, n_in)).astype(np.float32))
    alone = [th.nn.Parameter(start[k : k + 1].clone()) for k in range(K)]
    alone_bias = [th.nn.Parameter(th.zeros(1, n_out)) for _ in range(K)]
    alone_opts = [th.optim.RMSprop([w, b], lr=0.01) for w, b in zip(alone, alone_bias, strict=True)]
    lazy = column_major_(th.nn.Parameter(start.clone()))
    bias = th.nn.Parameter(th.zeros(K, n_out))  # a parameter torch's RMSprop steps itself
    lazy_opt = LazyRMSprop([lazy, bias], lazy=[lazy], lr=0.01)
    for step in range(steps):
        columns = th.from_numpy(np.stack([rng.choice(n_in, 5, replace=False) for _ in range(K)]))
        grad = th.from_numpy(rng.standard_normal((K, n_out, 5)).astype(np.float32))
        full = th.zeros(K, n_out, n_in).scatter_(2, columns.unsqueeze(1).expand_as(grad), grad)
        for k in range(K):
            if not (k == 1 and step in held):
                alone[k].grad, alone_bias[k].grad = full[k : k + 1], th.ones(1, n_out) * step
                alone_opts[k].step()
        out = SeedsHeldOut([lazy, bias], lazy_opt, np.array([1])) if step in held else None
        lazy_opt.set_column_grad(lazy, columns, grad)
        bias.grad = th.ones(K, n_out) * step
        lazy_opt.step()
        if out is not None:
            out.put_back()
    state = lazy_opt.state_dict()["state"][0]["square_avg"]
    for k in range(K):
        assert th.equal(bias[k : k + 1], alone_bias[k])
        th.testing.assert_close(lazy[k : k + 1].detach(), alone[k].detach(), rtol=1e-6, atol=1e-7)
        expected = alone_opts[k].state_dict()["state"][0]["square_avg"]
        th.testing.assert_close(state[k : k + 1], expected, rtol=1e-6, atol=0)


def test_a_lazy_rmsprop_that_never_stepped_reads_and_saves_as_torchs(run, tmp_path):
    """A run whose memory never reached --learning-starts saves its models (it used to fail
    with KeyError 'step': reading the clock added an empty state)."""
    memory, layouts = run
    head, _ = chain(memory, layouts, "on")
    optimizer = head.policy.optimizer
    assert isinstance(optimizer, LazyRMSprop)
    optimizer.flush()
    assert optimizer.state_dict()["state"] == {}
    head.save(tmp_path / "never.zip")
    assert NextStepDQN.load(tmp_path / "never.zip").n_seeds == 3


def test_lazy_rmsprop_refuses_what_it_cannot_do_exactly():
    weight = column_major_(th.nn.Parameter(th.zeros(2, 3, 4)))
    assert is_column_major(weight)
    with pytest.raises(ValueError, match="momentum"):
        LazyRMSprop([weight], lazy=[weight], momentum=0.9)
    with pytest.raises(ValueError, match="column-major"):
        row_major = th.nn.Parameter(th.zeros(2, 3, 4))
        LazyRMSprop([row_major], lazy=[row_major])


@pytest.mark.slow
def test_a_seed_does_not_depend_on_its_companions_on_the_sparse_path(run):
    source, layouts = run
    rng = np.random.default_rng(2)
    orders = [rng.permutation(source.size) for _ in range(3)]
    batch = chain(reordered(source, orders), layouts, "on", seeds=(1, 2, 3), sampling=(7, 8, 9))
    alone = chain(reordered(source, orders[1:2]), layouts, "on", seeds=(2,), sampling=(8,))
    train(*batch, 40)
    train(*alone, 40)
    for together, lone in zip(batch, alone, strict=True):
        for x, y in zip(
            together.policy.q_net.parameters(), lone.policy.q_net.parameters(), strict=True
        ):
            th.testing.assert_close(
                x[1], y[0], rtol=1e-6, atol=1e-6 * float(y.detach().abs().max())
            )
        np.testing.assert_allclose(together.last_losses[1], lone.last_losses[0], rtol=1e-6)
        seed = together.export_seed(1).policy.optimizer.state_dict()["state"]
        own = lone.export_seed(0).policy.optimizer.state_dict()["state"]
        for index, entry in own.items():
            v = entry["square_avg"]
            atol = 1e-6 * float(v.abs().max())  # as the parameters: rounding near zero
            th.testing.assert_close(seed[index]["square_avg"], v, rtol=1e-6, atol=atol)


def test_save_and_load_round_trip_on_the_sparse_path(run, tmp_path):
    source, layouts = run
    one = reordered(source, [np.arange(source.size)])
    _, tail = chain(one, layouts, "on", seeds=(5,), sampling=(11,), hidden=100)
    _, dense = chain(one, layouts, "off", seeds=(5,), sampling=(11,), hidden=100)
    tail.train(30, BATCH)  # the last step's learner: 2,710 inputs
    dense.train(30, BATCH)
    tail.policy.optimizer.flush()  # the live state as the zip holds it
    tail.save(tmp_path / "tail.zip")
    stock = DQN.load(tmp_path / "tail.zip", device="cpu")  # SB3's own MlpPolicy and RMSprop
    assert type(stock.policy.optimizer) is th.optim.RMSprop
    for a, b in zip(stock.q_net.parameters(), dense.policy.q_net.parameters(), strict=True):
        th.testing.assert_close(a, b[0], rtol=RTOL, atol=RTOL * float(b.detach().abs().max()))
    stock_state = stock.policy.optimizer.state_dict()["state"]
    for index, entry in dense.policy.optimizer.state_dict()["state"].items():
        v = entry["square_avg"][0]
        atol = RTOL * float(v.abs().max())  # as assert_close_states: rounding near zero
        th.testing.assert_close(stock_state[index]["square_avg"], v, rtol=RTOL, atol=atol)
    loaded = NextStepDQN.load(tmp_path / "tail.zip", device="cpu", sparse_inputs="on")
    assert loaded.uses_sparse_inputs and isinstance(loaded.policy.optimizer, LazyRMSprop)
    loaded.replay_buffer = tail.replay_buffer
    sampling = tail.replay_buffer.state_dict()
    tail.train(5, BATCH)
    tail.replay_buffer.load_state_dict(sampling)
    loaded.train(5, BATCH)  # continues exactly as the learner that was saved
    for a, b in zip(tail.policy.q_net.parameters(), loaded.policy.q_net.parameters(), strict=True):
        assert th.equal(a, b)
    assert_close_states(tail, loaded, rtol=0)


def test_auto_takes_the_sparse_path_for_wide_inputs_into_a_hidden_layer(memory, run):
    _, layouts = run
    assert layouts[1][1].input_size < SPARSE_MIN_INPUTS <= layouts[1][2].input_size
    head, tail = chain(memory, layouts, "auto", hidden=SPARSE_MIN_HIDDEN)
    assert not head.uses_sparse_inputs and type(head.policy.optimizer) is th.optim.RMSprop
    assert tail.uses_sparse_inputs and isinstance(tail.policy.optimizer, LazyRMSprop)
    _, linear = chain(memory, layouts, "auto", hidden=0)
    assert not linear.uses_sparse_inputs


def test_reading_or_checkpointing_the_state_never_changes_a_run(run):
    """A learner whose state is read (a zip) or checkpointed and restored every step computes
    bitwise what one left alone computes: the lazy decays stay pending in both."""
    source, layouts = run
    one = reordered(source, [np.arange(source.size)])
    _, alone = chain(one, layouts, "on", seeds=(5,), sampling=(11,), hidden=100)
    _, read = chain(one, layouts, "on", seeds=(5,), sampling=(11,), hidden=100)
    _, restored = chain(one, layouts, "on", seeds=(5,), sampling=(11,), hidden=100)
    for _ in range(20):
        for learner in (alone, read, restored):
            learner.train(1, BATCH)
        read.export_seed(0)
        restored.load_state_dict(restored.state_dict())
    for other in (read, restored):
        for a, b in zip(alone.policy.q_net.parameters(), other.policy.q_net.parameters(),
                        strict=True):  # fmt: skip
            assert th.equal(a, b)
        assert_close_states(alone, other, rtol=0)


def test_planning_on_the_sparse_path_multiplies_only_the_non_zero_context(run):
    """The Q-values of every history from the non-zero context columns equal the dense
    product's to float rounding (each seed its own context, some all zero)."""
    source, layouts = run
    layout = layouts[1][2]
    _, tail = chain(source, layouts, "on", seeds=(1, 2, 3), hidden=100)
    rng = np.random.default_rng(4)
    context = np.zeros((3, layout.context_size), dtype=np.float32)
    for k, count in enumerate((32, 150, 0)):
        context[k, rng.choice(layout.context_size, count, replace=False)] = rng.random(count)
    histories, context = th.from_numpy(layout.history_table), th.from_numpy(context)
    network = tail.q_net
    sparse = network.history_q_values(histories, context, sparse_context=True)
    dense = network.history_q_values(histories, context, sparse_context=False)
    th.testing.assert_close(sparse, dense, rtol=1e-5, atol=1e-6)
    assert tail.uses_sparse_inputs  # so the learner plans this way


def test_lazy_rmsprop_steps_with_the_live_step_size_after_a_load():
    """After ``load_state_dict`` (which replaces torch's group dicts) a lazy column steps with
    the step size the group holds now, as the dense columns do: a schedule that writes
    ``lr`` reaches it."""
    weight = column_major_(th.nn.Parameter(th.ones(1, 2, 3)))
    optimizer = LazyRMSprop([weight], lazy=[weight], lr=0.01)
    optimizer.load_state_dict(optimizer.state_dict())
    optimizer.param_groups[0]["lr"] = 0.0
    columns = th.tensor([[1]])
    optimizer.set_column_grad(weight, columns, th.ones(1, 2, 1))
    optimizer.step()
    assert th.equal(weight.detach(), th.ones(1, 2, 3))
