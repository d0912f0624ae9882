"""Real learning: a fixed seed of sigma-delta-DQN finds the exact Dec-Tiger h=3 optimum.

Four short budgets, none the thesis's: an older hand-made one (fewer iterations, a larger step
size and rewards scaled by 0.02, dense first layers over the AOH statistic), the tuned
``fast-oh`` preset, ``fast-oh-expected-5k`` (the first 5,000 of ``sigma-delta``'s 10,000
iterations, with expected rewards; the quick start's until 2026-12-22; both retired to
``experiments/presets/``) and ``quick``, the README's quick start (2,500 iterations); each runs in
a quarter of a minute to over a minute.
(``fast``, over the AOH statistic, ends optimal for seed 9 too, but its two minutes repeat what
the first test covers.)
Few seeds reach the optimum at these budgets, and which ones depends on float rounding: the seeds
here were screened with the package's reproducible MKL setting (``sb3_sigma/__init__.py``),
seeds 0-19 at the older budget (only 8 and 12 reach it; dense first layers,
``sparse_inputs="off"``), 0-11 of ``fast`` (4, 8 and 9 end optimal) and of ``fast-oh`` (0, 1, 6,
9 and 10), 0-49 of ``fast-oh-expected-5k`` (all but 1 and 6) and of ``quick`` (all but 5, 15,
29, 38 and 45). Before that setting, on another machine, the seeds that did were others (0 and
3).
"""

import pytest

from sb3_sigma.learning.config import RunConfig
from sb3_sigma.learning.presets import RETIRED_DIR
from sb3_sigma.learning.trainer import Trainer

pytestmark = pytest.mark.slow  # real learning, a quarter of a minute to over a minute a test


def test_sigma_delta_dqn_reaches_the_exact_optimum(tmp_path):
    config = RunConfig(
        horizon=3, learner="sigma-delta", exploration="sequenced", net="large", seed=8,
        iterations=2_000, learning_starts=200, buffer_size=2_000, target_update_interval=200,
        learning_rate=0.003, reward_scale=0.02, eval_interval=250, eval_episodes=100,
        final_eval_episodes=1_000, progress=False, sparse_inputs="off",
    )  # fmt: skip
    trainer = Trainer(config, tmp_path)
    trainer.train()
    first = [h for h in trainer.history[0] if h["optimal"]]
    assert first, [round(h["exact_value"], 3) for h in trainer.history[0]]
    assert first[0]["exact_value"] == pytest.approx(5.190812, abs=1e-6)
    assert first[0]["equilibrium"]
    assert trainer.history[0][0]["exact_value"] < 0  # it did not start there


@pytest.mark.parametrize(
    ("preset", "seed"),
    [
        # its inputs are narrow, its first layers dense; of seeds 0-11, 0, 6 and 7 end optimal
        # with either engine (torch also 2, 3, 9; numba 8, 10)
        (RETIRED_DIR / "fast-oh.toml", 0),
        (RETIRED_DIR / "fast-oh-expected-5k.toml", 0),  # the quick start's until 2026-12-22
        # (0-7 but 1 and 6)
        ("quick", 0),  # the README's quick start (seeds 0-7 but 5 end optimal)
    ],
    ids=["fast-oh", "fast-oh-expected-5k", "quick"],
)
def test_a_tuned_preset_reaches_the_exact_optimum(tmp_path, preset, seed):
    """``train.py --preset PRESET`` on one seed: the same numbers alone as in the batch of seeds
    it was screened in (0-11; the quick starts' 0-49), where it ends optimal."""
    from sb3_sigma.learning.presets import load_preset

    settings = load_preset(str(preset)).settings  # a shipped name, or a retired preset's file
    config = RunConfig(**{**settings, "seed": seed, "progress": False, "final_eval_episodes": 100})
    trainer = Trainer(config, tmp_path)
    (result,) = trainer.train()
    assert result["optimal"] and result["exact_value"] == pytest.approx(5.190812, abs=1e-6)
    assert trainer.history[0][0]["exact_value"] < 0  # it did not start there
