"""The goal-conditioned compositions at tiny sizes: names, Dict observations in the Minari data and
their flat state for learners, byte-identical rebuilds, verify, Minari's reader, the environments'
checks, success rates, and the agents trained on the flat state."""
from __future__ import annotations

import warnings
from pathlib import Path

import gymnasium as gym
import minari
import numpy as np
import pytest

pytest.importorskip("gymnasium_robotics")

from imitate_data import DatasetSizes, NormalizedScore, build_dataset, goals, list_datasets, load_dataset  # noqa: E402
from imitate_data import storage, transition_cache  # noqa: E402
from imitate_data.cli import main as cli  # noqa: E402
from imitate_data.registry import GOAL_TASKS, PROTOCOL_OFFLINE_STEPS, TASKS, parse_name  # noqa: E402
from imitate_data.verify import verify  # noqa: E402
from helpers import environment  # noqa: E402

TINY = DatasetSizes(offline_steps=2000, expert_trajectories=4, few_expert_trajectories=2, expert_split_steps=100,
                    reference_episodes=3)
BUILT = ("pointmaze-umaze-random+expert", "pointmaze-umaze-medium+expert", "pointmaze-umaze-random+few-expert",
         "fetch-push-random+expert")


@pytest.fixture(scope="module")
def goal_datasets(session_env):
    """The compositions of ``BUILT``, loaded (built in the session's Minari root)."""
    with environment(session_env):
        return {name: load_dataset(name, sizes=TINY, progress=False) for name in BUILT}


def test_the_goal_conditioned_suite_is_listed_beside_the_locomotion_one(capsys):
    locomotion, goal = list_datasets(), list_datasets("goal-conditioned")
    assert len(locomotion) == 12 and {parse_name(n).task for n in locomotion} == set(TASKS)
    assert len(goal) == 15 and {parse_name(n).task for n in goal} == set(GOAL_TASKS)
    assert "pointmaze-large-random+few-expert" in goal and "fetch-reach-medium+expert" in goal
    assert list_datasets("all") == locomotion + goal
    with pytest.raises(ValueError, match="suites are"):
        list_datasets("robotics")
    assert cli(["list", "--suite", "goal-conditioned"]) == 0
    assert len(capsys.readouterr().out.strip().splitlines()) == 15


def test_a_goal_task_reads_the_default_offline_steps_as_its_own_protocol():
    assert DatasetSizes().offline_steps_of("fetch-push") == PROTOCOL_OFFLINE_STEPS["fetch-push"] == 100_000
    assert DatasetSizes().offline_steps_of("hopper") == 1_000_000
    assert TINY.offline_steps_of("pointmaze-large") == 2000
    assert DatasetSizes().n_expert("pointmaze-medium", "expert") == 200
    assert DatasetSizes().namespace == "imitate"  # the canonical goal datasets sit beside the locomotion ones


def test_the_data_keep_dict_observations_and_learners_get_their_flat_state(goal_datasets):
    for name, ds in goal_datasets.items():
        env = ds.make_env()
        layout = ds.observation_layout
        assert layout == goals.layout(env) and list(layout) == ["achieved_goal", "desired_goal", "observation"]
        width = max(stop for _, stop in layout.values())
        assert ds.offline.observations.shape[1] == ds.expert.observations.shape[1] == width
        assert env.observation_space.shape == (width,)
        source = minari.load_dataset(ds.composition.source_ids(TINY)["expert"])
        assert isinstance(source.observation_space, gym.spaces.Dict)
        episode = next(source.iterate_episodes())
        seed = storage.episode_attrs(ds.composition.source_ids(TINY)["expert"])[0]["seed"]
        flat = np.concatenate([episode.observations[key] for key in layout], axis=1)
        for key, (start, stop) in layout.items():
            np.testing.assert_array_equal(flat[:, start:stop], episode.observations[key])
        # The first expert trajectory leads the mixture; make_env() observes the same state.
        np.testing.assert_array_equal(ds.offline.observations[: len(flat) - 1], flat[:-1])
        obs, _ = env.reset(seed=int(seed))
        np.testing.assert_array_equal(obs.astype(np.float32), flat[0])


def test_minari_reads_every_split_and_source(goal_datasets):
    for ds in goal_datasets.values():
        ids = [*ds.minari_ids.values(), *ds.composition.source_ids(TINY).values()]
        for sid in ids:
            data = minari.load_dataset(sid)
            steps = 0
            for episode in data.iterate_episodes():
                t = len(episode.rewards)
                steps += t
                assert set(episode.observations) == {"achieved_goal", "desired_goal", "observation"}
                assert all(len(v) == t + 1 for v in episode.observations.values()) and len(episode.actions) == t
                for i in (0, t):
                    assert data.observation_space.contains({k: v[i] for k, v in episode.observations.items()})
            assert steps == data.total_steps
        splits = ds.minari_datasets()
        assert splits["offline"].total_steps == len(ds.offline) and splits["expert"].total_steps == len(ds.expert) == 100


def test_a_standalone_export_keeps_the_dict_and_the_outcomes(goal_datasets):
    from imitate_data.export import export_minari

    ds = goal_datasets["fetch-push-random+expert"]
    ids = export_minari(ds, "mine/push")
    for split, sid in zip(ds.minari_ids, ids):
        data = minari.load_dataset(sid)
        assert isinstance(data.observation_space, gym.spaces.Dict)
        outcomes = [[(a["sha256"], storage.recorded_success(a)) for a in storage.episode_attrs(i)]
                    for i in (sid, ds.minari_ids[split])]
        assert outcomes[0] == outcomes[1] and any(s is not None for _, s in outcomes[0])
        np.testing.assert_array_equal(transition_cache.flatten(sid)["observations"], getattr(ds, split).observations)


def test_verify_passes(goal_datasets):
    for name in goal_datasets:
        assert verify(name, TINY, progress=False) == [], name


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and p.name not in (".lock", transition_cache.STAMP_FILE)}


def test_two_builds_are_byte_identical(goal_datasets, isolated, fresh_root):
    build_dataset("pointmaze-umaze-random+expert", sizes=TINY, progress=False)
    build_dataset("fetch-push-random+expert", sizes=TINY, progress=False, jobs=2)  # workers make Fetch too
    for task in ("pointmaze-umaze", "fetch-push"):
        first = _files(Path(isolated["MINARI_DATASETS_PATH"]) / TINY.namespace / task)
        second = _files(fresh_root / TINY.namespace / task)
        assert any(name.endswith("main_data.hdf5") for name in second) and any(name.endswith(".npy") for name in second)
        for name in second:  # the session root holds more compositions of the task
            assert second[name] == first[name], name


def test_reference_scores_and_success_rates_are_measured_and_recorded(goal_datasets):
    for name, ds in goal_datasets.items():
        meta = ds.metadata
        assert ds.ref_min_score < ds.ref_max_score
        assert (meta["d4rl_ref_min_score"], meta["d4rl_ref_max_score"]) == (ds.ref_min_score, ds.ref_max_score)
        assert meta["ref_max_success_rate"] >= 0.9 and meta["ref_min_success_rate"] < meta["ref_max_success_rate"]
        expert_id = ds.composition.source_ids(TINY)["expert"]
        expert = storage.read_metadata(expert_id)
        assert expert["imitate_data"]["success_rate"] == 1.0 and expert["ref_max_success_rate"] == meta["ref_max_success_rate"]
        assert all(a["success"] for a in storage.episode_attrs(expert_id))
        assert ds.metadata["imitate_data"]["zoo"]["expert"] == expert["imitate_data"]["policy_sha256"]
        assert "scripted expert" in expert["algorithm_name"]


@pytest.mark.parametrize("task", sorted(GOAL_TASKS))
def test_the_flat_environments_pass_gymnasiums_checker(task):
    from gymnasium.utils.env_checker import check_env

    env = goals.make_env(task)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # infinite bounds, and a wrapped environment: warnings, not failures
        check_env(env, skip_render_check=True)
    scored = NormalizedScore(env, -50.0, 0.0)
    scored.reset(seed=0)
    done = False
    while not done:
        _, _, terminated, truncated, info = scored.step(scored.action_space.sample())
        done = terminated or truncated
    assert isinstance(info["episode_success"], bool) and "normalized_score" in info


@pytest.mark.parametrize("name", ["recoil", "smodice", "bc"])
def test_agents_train_on_the_flat_state(name, goal_datasets, tmp_path):
    from agents import train

    fast = {"recoil": {"batch_size": 64}, "smodice": {"batch_size": 64, "disc_batch_size": 64, "disc_steps": 10},
            "bc": {}}[name]
    history = train(name, goal_datasets["pointmaze-umaze-random+expert"], steps=20, eval_every=20, eval_episodes=1,
                    progress=False, out_dir=tmp_path, **fast)
    assert np.isfinite(history[-1]["normalized_score"]) and (tmp_path / "checkpoint.pt").exists()
    assert 0.0 <= history[-1]["success_rate"] <= 1.0
