"""Real learning: a fixed seed of sigma-delta-DQN finds the exact Dec-Tiger h=3 optimum.

Three short budgets, none the thesis's: an older hand-made one (fewer iterations, a larger step
size and rewards scaled by 0.02), the tuned ``fast`` preset, and the tuned ``fast-oh`` preset of
the README's quick start; each runs in at most about a minute. At the older budget few seeds
reach the optimum and which ones depends on float rounding, so its test pins the dense first
layers (``sparse_inputs="off"``), on which seed 0 does; the sparse path gives the dense numbers
to float rounding (tests/test_sparse.py).
"""

import pytest

from sb3_sigma.learning.config import RunConfig
from sb3_sigma.learning.trainer import Trainer


def test_sigma_delta_dqn_reaches_the_exact_optimum(tmp_path):
    config = RunConfig(
        horizon=3, learner="sigma-delta", exploration="sequenced", net="large", seed=0,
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
    "preset",
    [
        # seed 3 is one of the 11 of seeds 0-49 that end optimal (experiments/results/presets);
        # its first layers of 16 units are dense
        "fast",
        # the README's quick start; seed 3 is one of its 21 of seeds 0-49 that end optimal; its
        # inputs are narrow, so its first layers are dense
        "fast-oh",
    ],
)
def test_a_tuned_preset_reaches_the_exact_optimum_on_seed_3(tmp_path, preset):
    """``train.py --preset PRESET`` on seed 3: the same numbers alone as in the batch of seeds
    0-49, where it ends optimal."""
    from sb3_sigma.learning.presets import load_preset

    settings = load_preset(preset).settings
    config = RunConfig(**{**settings, "seed": 3, "progress": False, "final_eval_episodes": 100})
    trainer = Trainer(config, tmp_path)
    (result,) = trainer.train()
    assert result["optimal"] and result["exact_value"] == pytest.approx(5.190812, abs=1e-6)
    assert trainer.history[0][0]["exact_value"] < 0  # it did not start there
