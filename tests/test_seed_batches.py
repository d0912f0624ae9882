"""Many seeds in one process (``train.py --seeds``): each seed exactly as if trained alone."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch as th
from test_scripts import ROOT, TINY, assert_one_line_error, run

from sb3_sigma.errors import ConfigError, DivergedError
from sb3_sigma.learning.config import RunConfig, parse_seeds, seeds_label
from sb3_sigma.learning.trainer import Trainer


def small(**overrides) -> RunConfig:
    settings = dict(
        horizon=3, iterations=40, buffer_size=600, learning_starts=50, batch_size=16,
        target_update_interval=60, eval_interval=100, eval_episodes=20, final_eval_episodes=50,
        progress=False, learning_rate=0.01, net="small",
    )  # fmt: skip
    settings.update(overrides)
    return RunConfig(**settings)


def trajectory(trainer: Trainer, k: int, iterations: int) -> tuple[list, list, list]:
    """Seed k's episodes (histories, actions) and TD losses per learner, one entry per
    iteration, and its greedy rules every 25 iterations."""
    episodes, losses, rules = [], [], []
    for _ in range(iterations):
        trainer.run_iteration()
        slot = (trainer.memory.pos - 1) % trainer.memory.capacity
        episodes.append(
            (trainer.memory.histories[k, slot].copy(), trainer.memory.actions[k, slot].copy())
        )
        losses.append([[learner.last_losses[k] for learner in chain] for chain in trainer.learners])
        if trainer.iteration % 25 == 0:
            rules.append(trainer.greedy_policy(k))
    return episodes, np.array(losses), rules


@pytest.mark.parametrize(
    "learner, exploration, horizon, net",
    [
        ("sigma-delta", "sequenced", 3, "large"),  # the t=2 learners on the sparse path
        ("sigma", "individual-actions", 2, "small"),  # dense sigma (stochastic rules)
        ("idqn", "individual-rules", 3, "small"),
    ],
)
@pytest.mark.slow
def test_a_seed_trains_alike_alone_and_inside_a_batch(tmp_path, learner, exploration, horizon, net):
    """The independence test: seed 3 alone and seed 3 inside seeds 0-7 take the same
    actions and greedy rules for 500 iterations after learning starts; their losses agree to
    1e-5 relative (bitwise on the dense path; the sparse path's batch-wide choice of a dense
    minibatch, when a seed touches most columns, changes the rounding)."""
    config = small(learner=learner, exploration=exploration, seed=3, horizon=horizon, net=net)
    steps = config.learning_starts + 500
    alone = trajectory(Trainer(config, tmp_path / "alone"), 0, steps)
    batch = Trainer(config, tmp_path / "batch" / "b", seeds=range(8))
    together = trajectory(batch, 3, steps)
    for (h1, a1), (h2, a2) in zip(alone[0], together[0], strict=True):
        np.testing.assert_array_equal(h1, h2)
        np.testing.assert_array_equal(a1, a2)
    trained = alone[1][config.learning_starts :]
    assert np.isfinite(trained).all() and (trained > 0).all()
    np.testing.assert_allclose(together[1], alone[1], rtol=1e-5)
    if net == "small":
        np.testing.assert_array_equal(together[1], alone[1])
    for rules_alone, rules_together in zip(alone[2], together[2], strict=True):
        for joint_alone, joint_together in zip(rules_alone, rules_together, strict=True):
            for rule_alone, rule_together in zip(joint_alone, joint_together, strict=True):
                np.testing.assert_array_equal(rule_alone, rule_together)


@pytest.mark.slow
def test_a_diverged_seed_stops_alone_and_the_others_finish_as_alone(tmp_path):
    config = small(iterations=120, eval_interval=40, log_dir=str(tmp_path))
    lone = Trainer.create(
        small(iterations=120, eval_interval=40, log_dir=str(tmp_path / "a"), seed=0), ["t"]
    )
    (expected,) = lone.train()
    batch = Trainer.create(config, ["t"], seeds=[0, 1])
    with th.no_grad():
        batch.learners[1][2].q_net.layers[0].weight[1] = float("nan")
    with pytest.raises(
        DivergedError,
        match=r"1 of 2 seeds diverged \(seed 1; seed 1 at iteration 1: agent 1 at t=2",
    ):
        batch.train()
    diverged = batch.runs[1].read_results()
    assert diverged["status"] == "diverged" and diverged["iteration"] == 1
    assert not batch.runs[1].models.exists()
    finished = batch.runs[0].read_results()
    for key in ("mean_reward", "std_reward", "exact_value", "optimal", "equilibrium", "iterations"):
        assert finished[key] == pytest.approx(expected[key], rel=1e-12), key
    assert finished["seeds_in_process"] == 2


def test_seeds_are_parsed_and_named():
    assert parse_seeds("0-4,10") == [0, 1, 2, 3, 4, 10]
    assert parse_seeds("7") == [7]
    for bad, fragment in (("3,3", "twice"), ("4-2", "not a list"), ("a", "not a list"),
                          ("0-2000", "more than"),
                          ("3999999-4000001", "go up to 4,000,000")):  # fmt: skip
        with pytest.raises(ConfigError, match=fragment):
            parse_seeds(bad)
    assert seeds_label(range(5)) == "0-4" and seeds_label([0, 3, 7]) == "0_3_7"
    config = RunConfig(seed=0)
    assert config.batch_name([0, 1]) == "dectiger-h3-sigma-delta-sequenced-large-seeds0-1"
    assert config.seed_config(5).run_name() == "dectiger-h3-sigma-delta-sequenced-large-s5"
    named = RunConfig(name="grid")
    assert named.batch_name([2, 3]) == "grid-seeds2-3" and named.seed_config(2).name == "grid-s2"


FORCED = dict(
    learner="sigma-delta", exploration="sequenced", force_policy=["OL", "Li", "Li"],
    iterations=100, learning_starts=50, buffer_size=200, eval_interval=50,
    force_max_iterations=400, checkpoint_interval=25,
)  # fmt: skip


class Interrupted(Exception):
    pass


def saved_learners(folder) -> list[tuple[dict, dict]]:
    """Every saved learner's parameters and optimizer state."""
    from sb3_sigma.learning.dqn import NextStepDQN

    saved = []
    for path in sorted((folder / "models").glob("*.zip")):
        learner = NextStepDQN.load(path)
        saved.append((learner.policy.state_dict(), learner.policy.optimizer.state_dict()["state"]))
    return saved


@pytest.mark.parametrize("net, sparse_inputs", [("small", "auto"), ("large", "off")])
@pytest.mark.slow
def test_forced_starts_train_in_a_batch_as_alone(tmp_path, net, sparse_inputs):
    """Table 9.3's forced starts in one batch: the seeds' forcing phases end at different
    iterations, each restarts its own memory and waits for its own learning_starts while the
    others learn, and each ends its own budget; interrupted after some seeds finished and
    resumed, every seed's results, networks and RMSprop state are bitwise its lone run's. (On
    the sparse path they agree to float rounding, as for any batch; the lazy RMSprop's part
    is tested in test_sparse.)"""
    seeds = list(range(6))
    settings = dict(FORCED, net=net, sparse_inputs=sparse_inputs)
    lone = {}
    for seed in seeds:
        config = small(**settings, seed=seed, log_dir=str(tmp_path / "lone"))
        (lone[seed],) = Trainer.create(config, ["test"]).train()
    ends = {result["force_phase_iterations"] for result in lone.values()}
    assert len(ends) > 1  # the phases end apart, so the batch holds seeds out

    def interrupt(trainer, evaluations):
        if trainer.iteration == 250:
            raise Interrupted

    batch = Trainer.create(small(**settings, log_dir=str(tmp_path / "batch")), ["test"], seeds)
    with pytest.raises(Interrupted):
        batch.train(on_evaluation=interrupt)
    early = [k for k in seeds if lone[k]["iterations"] < 250]
    assert early and batch.finished == [k in early for k in seeds]
    resumed = Trainer.resume(batch.folder.path)
    assert resumed.finished == batch.finished
    results = resumed.train()
    assert [result["run"] for result in results] == [folder.name for folder in batch.runs]
    for k, (result, folder) in enumerate(zip(results, batch.runs, strict=True)):
        alone = lone[k]
        for key in ("iterations", "force_phase_iterations", "exact_value", "mean_reward", "best"):
            assert result[key] == alone[key], key
        assert result["best"]["iteration"] > result["force_phase_iterations"]
        assert result["seeds_in_process"] == 6
        mine = saved_learners(folder.path)
        theirs = saved_learners(tmp_path / "lone" / alone["run"])
        for (params, state), (lone_params, lone_state) in zip(mine, theirs, strict=True):
            for name, value in params.items():
                assert th.equal(value, lone_params[name]), name
            for index, entry in state.items():
                assert th.equal(entry["square_avg"], lone_state[index]["square_avg"])


def test_forced_batches_refuse_an_optimizer_with_a_shared_step_count(tmp_path):
    forced = small(force_policy=["OL", "OL", "OL"], optimizer="adam")
    with pytest.raises(ConfigError, match="one seed per process"):
        Trainer(forced, tmp_path / "b", seeds=[0, 1])
    Trainer(small(force_policy=["OL", "OL", "OL"]), tmp_path / "c", seeds=[0, 1])  # RMSprop


BATCH = [*TINY, "--iterations", "400", "--checkpoint-interval", "100", "--learner", "sigma",
         "--exploration", "individual-rules", "--net", "small"]  # fmt: skip


@pytest.mark.slow
def test_a_killed_batch_resumes_to_each_seed_alone(tmp_path):
    """Each seed's folder of a batch matches its lone run, also after SIGKILL and --resume."""
    lone = [
        subprocess.Popen(
            [
                sys.executable,
                str(ROOT / "train.py"),
                *BATCH,
                "--seed",
                str(seed),
                "--name",
                f"lone-s{seed}",
            ],
            cwd=tmp_path,
            stdout=subprocess.DEVNULL,
        )  # fmt: skip
        for seed in (0, 1)
    ]
    process = subprocess.Popen(
        [sys.executable, str(ROOT / "train.py"), *BATCH, "--seeds", "0-1", "--name", "pair"],
        cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    batch = tmp_path / "runs" / "pair-seeds0-1"
    deadline = time.time() + 240
    while not (batch / "checkpoint.pt").exists() and time.time() < deadline:
        time.sleep(0.05)
    time.sleep(0.3)
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    assert [p.wait() for p in lone] == [0, 0]
    assert not (tmp_path / "runs" / "pair-s0" / "results.json").exists()
    seed_folder = tmp_path / "runs" / "pair-s1"
    refused = run("train.py", "--resume", seed_folder, cwd=tmp_path, check=False)
    assert_one_line_error(refused, "seed 1 of a batch", f"--resume {batch}")
    resumed = run("train.py", "--resume", batch, "--no-progress", cwd=tmp_path)
    assert f"{batch}: 2 seeds, " in resumed.stdout.splitlines()[-1]
    record = json.loads((batch / "batch.json").read_text())
    assert record == {"seeds": [0, 1], "runs": ["pair-s0", "pair-s1"]}
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    for seed in (0, 1):
        folder = tmp_path / "runs" / f"pair-s{seed}"
        assert json.loads((folder / "config.json").read_text())["seed"] == seed
        assert not (folder / "checkpoint.pt").exists()
        lone = json.loads((tmp_path / "runs" / f"lone-s{seed}" / "results.json").read_text())
        mine = json.loads((folder / "results.json").read_text())
        for key in ("mean_reward", "std_reward", "optimal", "equilibrium", "iterations"):
            assert mine[key] == lone[key], key
        assert mine["exact_value"] == pytest.approx(lone["exact_value"], rel=1e-12)
        assert mine["best"]["iteration"] == lone["best"]["iteration"]
        assert (folder / "best_models" / "agent0_t0.zip").is_file()
        curves = []
        for name in (f"lone-s{seed}", f"pair-s{seed}"):
            events = EventAccumulator(str(tmp_path / "runs" / name / "tb"))
            events.Reload()
            curves.append([(e.step, e.value) for e in events.Scalars("eval/mean_reward")])
        assert curves[1] == curves[0] and [s for s, _ in curves[0]] == list(range(100, 401, 100))
        evaluated = run("evaluate.py", folder, "--episodes", "200", cwd=tmp_path)
        assert f"{lone['exact_value']:.4f}" in evaluated.stdout
    finished = run("train.py", "--resume", batch, cwd=tmp_path, check=False)
    assert_one_line_error(finished, "already finished")


@pytest.mark.parametrize(
    "flags, fragment",
    [
        (["--seeds", "0-1", "--seed", "3"], "--seed and --seeds"),
        (["--seeds", "1,1"], "twice"),
        pytest.param(
            ["--seeds", "0-1", "--force-policy", "OL,OL,OL", "--optimizer", "adam"],
            "one seed per process",
            marks=pytest.mark.slow,  # it builds the learners first
        ),
        (["--seeds", "0-1", "--device", "gpu"], "--device"),
    ],
)
def test_train_rejects_impossible_batches(tmp_path, flags, fragment):
    result = run("train.py", *TINY, *flags, cwd=tmp_path, check=False)
    assert_one_line_error(result, fragment)
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").iterdir())


@pytest.mark.slow
def test_evaluate_points_from_a_batch_folder_to_its_seeds(tmp_path):
    Trainer.create(small(iterations=60, log_dir=str(tmp_path), name="b"), ["t"], seeds=[0, 1])
    result = run("evaluate.py", tmp_path / "b-seeds0-1", cwd=tmp_path, check=False)
    assert_one_line_error(result, "is the batch folder of seeds [0, 1]", "b-s0")


def test_one_seed_of_seeds_is_a_lone_run_named_like_a_batch_seed(tmp_path):
    trainer = Trainer.create(small(log_dir=str(tmp_path), name="g"), ["t"], seeds=[5])
    assert trainer.n_seeds == 1 and trainer.folder.name == "g-s5" and trainer.seeds == [5]
    assert trainer.folder.read_config().seed == 5
