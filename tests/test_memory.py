"""The episode memory: FIFO ring, contexts stored once and sparsely, gathered exactly."""

import numpy as np

from sb3_sigma.learning.replay import ContextColumn, EpisodeMemory


def test_context_column_stores_each_distinct_row_once():
    column = ContextColumn(capacity=5, size=1000)
    dense = np.random.default_rng(0).random(1000).astype(np.float32)
    for slot in range(4):
        column.put(slot, dense)
    assert column.refcount == {0: 4} and list(column.dense_row) == [0]
    assert column.nbytes == 16 * dense.nbytes  # the pool's first allocation
    np.testing.assert_array_equal(column.gather(np.array([3, 0])), np.stack([dense, dense]))


def test_sparse_rows_are_stored_sparsely_and_gathered_exactly():
    column = ContextColumn(capacity=3, size=10_000)
    sparse = np.zeros(10_000, dtype=np.float32)
    sparse[[3, 77, 9_999]] = [0.25, 0.5, 0.25]
    column.put(0, sparse)
    assert column.nbytes == 3 * 4 + 3 * 4  # values and int32 indices
    other = np.zeros(10_000, dtype=np.float32)
    other[5] = 1.0
    column.put(1, other)
    batch = column.gather(np.array([1, 0, 1]))
    np.testing.assert_array_equal(batch, np.stack([other, sparse, other]))


def test_overwritten_rows_are_released():
    column = ContextColumn(capacity=2, size=4)
    a, b, c = (np.eye(4, dtype=np.float32)[k] for k in range(3))
    column.put(0, a)
    column.put(1, b)
    column.put(0, c)  # a has no slot left
    assert len(column.refcount) == 2
    column.put(1, c)
    assert column.refcount == {2: 2}
    column.put(1, c)  # the same row into the slot that holds it
    assert column.refcount == {2: 2}


def context(t, memory, slots, width):
    """The sigma (width 2 or 8) or rule (3 or 18) rows of step ``t`` stored for ``slots``."""
    columns = memory.sigmas if width in (2, 8) else memory.rules
    return columns[t].gather(np.array(slots))


def test_gather_into_a_narrower_slice_keeps_the_first_columns():
    column = ContextColumn(capacity=2, size=6)
    column.put(0, np.array([0, 0, 0, 0, 0, 1], dtype=np.float32))  # sparse
    column.put(1, np.arange(1, 7, dtype=np.float32))  # dense
    out = np.zeros((2, 4), dtype=np.float32)
    column.gather_into(np.array([0, 1]), out)
    np.testing.assert_array_equal(out, [[0, 0, 0, 0], [1, 2, 3, 4]])


def test_episode_memory_is_a_fifo_ring_with_state_round_trip():
    memory = EpisodeMemory(
        capacity=3, n_agents=2, horizon=2, sigma_sizes=[2, 8], rule_sizes=[3, 18]
    )
    rng = np.random.default_rng(1)
    episodes = []
    for k in range(5):
        sigmas = [
            rng.dirichlet(np.ones(2)).astype(np.float32),
            rng.dirichlet(np.ones(8)).astype(np.float32),
        ]
        rules = [np.eye(3, dtype=np.float32)[k % 3], np.zeros(18, dtype=np.float32)]
        one_seed = [[row[None] for row in rows] for rows in (sigmas, rules)]
        rewards = np.array([[[k, -k], [k, -k]]])
        memory.add(np.full((1, 2, 2), k), np.full((1, 2, 2), k % 3), rewards, *one_seed)
        episodes.append(sigmas)
    assert memory.size == 3 and memory.pos == 2
    assert sorted(memory.histories[0, :, 0, 0]) == [2, 3, 4]  # the two oldest were overwritten
    slot_of_4 = int(np.flatnonzero(memory.histories[0, :, 0, 0] == 4)[0])
    sigma, rules = (context(1, memory, [slot_of_4], k) for k in (8, 18))
    np.testing.assert_array_equal(sigma[0], episodes[4][1])
    np.testing.assert_array_equal(rules[0], np.zeros(18))
    restored = EpisodeMemory(
        capacity=3, n_agents=2, horizon=2, sigma_sizes=[2, 8], rule_sizes=[3, 18]
    )
    restored.load_state_dict(memory.state_dict())
    for t, width in ((0, 2), (1, 8)):
        a, b = (context(t, m, [0, 1, 2], width) for m in (restored, memory))
        np.testing.assert_array_equal(a, b)
    # A checkpoint written when the agents shared one reward per step ([K, capacity, h]).
    shared = dict(memory.state_dict(), rewards=memory.rewards[:, :, 0].copy())
    restored.rewards[...] = 0
    restored.load_state_dict(shared)
    np.testing.assert_array_equal(restored.rewards, memory.rewards)
    memory.clear()
    assert memory.size == 0 and all(not column.refcount for column in memory.sigmas)


def test_dense_pool_reuses_released_rows():
    column = ContextColumn(capacity=2, size=8)
    rng = np.random.default_rng(3)
    rows = [rng.random(8).astype(np.float32) + 0.1 for _ in range(40)]
    for k, row in enumerate(rows):
        column.put(k % 2, row)
    assert len(column.pool) == 16  # never more than two rows alive
    np.testing.assert_array_equal(column.gather(np.array([0, 1])), np.stack(rows[-2:]))


def test_seeds_keep_their_own_episodes_and_share_stored_contexts():
    """K seeds in one ring: seed k's minibatch reads only seed k's episodes; a context several
    seeds hold is stored once."""
    from sb3_sigma.core.inputs import input_layout
    from sb3_sigma.core.problems import dectiger

    layout = input_layout(dectiger(), 1, 1, sees_sigma=True)
    memory = EpisodeMemory(capacity=4, n_agents=2, horizon=2, sigma_sizes=[2, 72], n_seeds=3)
    rng = np.random.default_rng(5)
    for k in range(6):
        histories = rng.integers(0, 6, size=(3, 2, 2))
        sigma_1 = np.stack([np.full(72, 1 / 72), np.eye(72)[k], np.eye(72)[5 - k]]).astype(
            np.float32
        )
        sigma_0 = np.full((3, 2), 0.5, dtype=np.float32)  # b0: the same for every seed
        memory.add(histories, histories % 3, rng.random((3, 2, 2)), [sigma_0, sigma_1])
    assert memory.sigmas[0].refcount == {0: 12}  # 3 seeds x 4 slots, one stored row
    slots = np.array([[0, 1], [2, 3], [3, 0]])
    batch = memory.inputs(layout, slots)
    assert batch.shape == (3, 2, layout.input_size)
    for k in range(3):
        expected = layout.encode(
            memory.histories[k, slots[k], 1, 1], memory.sigmas[1].gather(k * 4 + slots[k])
        )
        np.testing.assert_array_equal(batch[k], expected)


def sparse_rows(rng: np.random.Generator, n: int, size: int) -> list[np.ndarray]:
    rows = []
    for _ in range(n):
        row = np.zeros(size, dtype=np.float32)
        row[rng.choice(size, size=rng.integers(1, 6), replace=False)] = rng.random(1) + 0.5
        rows.append(row)
    return rows


def test_sparse_rows_live_in_an_arena_that_is_compacted_as_rows_are_released():
    rng = np.random.default_rng(1)
    column = ContextColumn(capacity=8, size=200)
    held = {}
    for step, row in enumerate(sparse_rows(rng, 3_000, 200)):
        slot = step % 8
        column.put(slot, row)
        held[slot] = row
    assert column.arena_live == sum(int(np.count_nonzero(row)) for row in held.values())
    assert len(column.arena_values) <= 1024  # compacted, never grown past what 8 rows need
    assert column.nbytes == 8 * column.arena_live
    slots = np.array([7, 0, 3, 3])
    np.testing.assert_array_equal(column.gather(slots), np.stack([held[s] for s in slots]))
    pick, pointers, columns, values = column.csr(slots, 200)
    assert pick[2] == pick[3] and len(pointers) == 4  # three distinct rows
    for j, s in enumerate(slots):
        part = slice(pointers[pick[j]], pointers[pick[j] + 1])
        np.testing.assert_array_equal(columns[part], np.flatnonzero(held[s]))
        np.testing.assert_array_equal(values[part], held[s][np.flatnonzero(held[s])])


def test_a_checkpoint_with_each_sparse_row_as_its_own_arrays_still_loads():
    rng = np.random.default_rng(2)
    rows = sparse_rows(rng, 4, 50)
    column = ContextColumn(capacity=4, size=50)
    for slot, row in enumerate(rows):
        column.put(slot, row)
    state = column.state_dict()
    for key in ("slot_record", "sparse_record", "record_start", "record_length", "free_records"):
        del state[key]
    for key in ("arena_columns", "arena_values", "arena_end", "arena_live"):
        del state[key]
    state["sparse"] = {  # the former layout: entry -> (values, int32 columns)
        entry: (row[np.flatnonzero(row)], np.flatnonzero(row).astype(np.int32))
        for entry, row in enumerate(rows)
    }
    loaded = ContextColumn(capacity=4, size=50)
    loaded.load_state_dict(state)
    np.testing.assert_array_equal(loaded.gather(np.arange(4)), np.stack(rows))
    loaded.put(0, rows[1])  # and goes on storing
    np.testing.assert_array_equal(loaded.gather(np.array([0, 1])), np.stack([rows[1], rows[1]]))


def test_put_rows_is_put_one_row_after_the_other():
    rng = np.random.default_rng(3)
    rows = np.stack(sparse_rows(rng, 12, 40))
    rows[[2, 7]] = rows[0]  # repeats within one call
    rows[5] = rng.random(40).astype(np.float32)  # a dense row
    one, many = ContextColumn(capacity=6, size=40), ContextColumn(capacity=6, size=40)
    for start in (0, 6):
        for slot in range(6):
            one.put(slot, rows[start + slot])
        many.put_rows(np.arange(6), rows[start : start + 6])
    assert one.refcount == many.refcount and one.digest_of == many.digest_of
    for name in ("slot_entry", "slot_record", "slot_row"):
        np.testing.assert_array_equal(getattr(one, name), getattr(many, name))


def test_csr_orders_distinct_rows_by_entry_and_leaves_its_scratch_clean():
    rng = np.random.default_rng(4)
    rows = np.stack(sparse_rows(rng, 5, 30))
    rows[1] = rng.random(30).astype(np.float32)  # dense rows sit in the pool, sparse in the arena
    rows[3] = rng.random(30).astype(np.float32)
    column = ContextColumn(capacity=6, size=30)
    for slot, row in enumerate(rows):
        column.put(slot, row)
    slots = np.array([4, 1, 4, 0, 3, 1, 2])
    pick, pointers, columns, values = column.csr(slots, 30)
    entries = column.slot_entry[slots]
    distinct = np.unique(entries)
    np.testing.assert_array_equal(pick, np.searchsorted(distinct, entries))
    for j, s in enumerate(slots):
        part = slice(pointers[pick[j]], pointers[pick[j] + 1])
        np.testing.assert_array_equal(columns[part], np.flatnonzero(rows[s]))
        np.testing.assert_array_equal(values[part], rows[s][np.flatnonzero(rows[s])])
    assert (column.arrays()[-1] == -1).all()


def test_rows_repeated_from_the_previous_call_get_the_entries_hashing_gives():
    rng = np.random.default_rng(4)
    base = np.stack(sparse_rows(rng, 4, 40))
    signed = base.copy()
    signed[1, np.flatnonzero(signed[1] == 0)[0]] = -0.0  # equal floats, other bytes
    calls = [base, base, signed, base[[1, 0, 3, 2]], base[[1, 0, 3, 2]], base]
    shortcut, hashed = ContextColumn(capacity=8, size=40), ContextColumn(capacity=8, size=40)
    hashed._repeated_entries = lambda rows: [-1] * len(rows)
    for n, rows in enumerate(calls):
        slots = np.arange(4) + 4 * (n % 2)  # the ring wraps: earlier entries are released
        for column in (shortcut, hashed):
            column.put_rows(slots, rows)
        assert shortcut.refcount == hashed.refcount and shortcut.digest_of == hashed.digest_of
        np.testing.assert_array_equal(shortcut.slot_entry, hashed.slot_entry)
    assert shortcut.next_id == hashed.next_id == 5  # four rows, and the -0.0 one of its own


def test_a_loaded_state_forgets_the_previous_calls_rows():
    rng = np.random.default_rng(5)
    first, other = np.stack(sparse_rows(rng, 3, 30)), np.stack(sparse_rows(rng, 3, 30))
    saved = ContextColumn(capacity=3, size=30)
    saved.put_rows(np.arange(3), other)  # entries 0-2 hold other rows
    state = saved.state_dict()
    column, fresh = ContextColumn(capacity=3, size=30), ContextColumn(capacity=3, size=30)
    column.put_rows(np.arange(3), first)  # entries 0-2 hold the first rows
    column.load_state_dict(state)
    fresh.load_state_dict(saved.state_dict())
    for c in (column, fresh):
        c.put_rows(np.arange(3), first)
    np.testing.assert_array_equal(column.gather(np.arange(3)), first)
    assert column.refcount == fresh.refcount and column.digest_of == fresh.digest_of
