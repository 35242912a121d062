"""Bring your own data: small files in D4RL's and Minari's exact layouts, composed with the real
protocol numbers (200 expert trajectories, walker2d 100, few-expert 30, a 1000-transition expert
split; for robotics the released ReCOIL code's), plus validation errors and round trips."""
from __future__ import annotations

import importlib.util
import json
import shutil
import sys
from pathlib import Path

import gymnasium as gym
import h5py
import minari
import numpy as np
import pytest
from gymnasium.envs.registration import EnvSpec
from helpers import box, episodes, make_d4rl, write_minari
from imitate_data import DatasetError, list_datasets, load_dataset, robotics_datasets, storage
from imitate_data.envs import EnvironmentUnavailable, make_env
from imitate_data.export import export_d4rl, export_minari
from imitate_data.files import sha256_file
from imitate_data.sources.d4rl import read_d4rl
from imitate_data.sources.minari import ROBOTICS_TASKS
from imitate_data.verify import verify_minari_dataset

HOPPER_EXPERT_ENDS = ["terminal", "terminal", "timeout"]  # every third expert trajectory times out
HAS_ROBOTICS = importlib.util.find_spec("gymnasium_robotics") is not None


# --- files in D4RL's layout --------------------------------------------------------------------

def kept_rows(layout) -> np.ndarray:
    """The file rows a protocol import keeps: all but the last of trajectories without a termination."""
    return np.concatenate([np.arange(start, start + length - (end != "terminal")) for start, length, end in layout])


@pytest.fixture(scope="module")
def d4rl_dir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("d4rl")
    expert = make_d4rl(folder / "hopper_expert-v2.hdf5", 11, 3, [6] * 210, HOPPER_EXPERT_ENDS * 70)
    random = make_d4rl(folder / "hopper_random-v2.hdf5", 11, 3, list(range(2, 12)) * 3, ["terminal", "timeout"] * 15,
                       tail=4, seed=1)
    return folder, {"expert": expert, "random": random}


@pytest.fixture(scope="module")
def module_root(tmp_path_factory):
    return tmp_path_factory.mktemp("import-root")


@pytest.fixture
def root(module_root, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(module_root))
    return module_root


@pytest.fixture
def d4rl_dataset(root, d4rl_dir):
    return load_dataset("hopper-random+expert", source="d4rl", folder=d4rl_dir[0], progress=False)


def test_d4rl_protocol(d4rl_dataset, d4rl_dir):
    ds, (folder, layouts) = d4rl_dataset, d4rl_dir
    off, exp = ds.offline, ds.expert
    first_200 = layouts["expert"][:200]
    expert_steps = sum(length - (end == "timeout") for _, length, end in first_200)
    random_steps = sum(length - (end != "terminal") for _, length, end in layouts["random"])
    assert off.num_episodes == 200 + len(layouts["random"])
    assert int(off.is_expert.sum()) == expert_steps and len(off) == expert_steps + random_steps
    # The expert split: the first 1000 expert transitions, which also open the mixture (SMODICE order).
    assert len(exp) == 1000 and exp.is_expert.all()
    np.testing.assert_array_equal(exp.observations, off.observations[:1000])
    # Timeouts are not terminals: only trajectories that terminated end on a terminal.
    n_terminal = sum(end == "terminal" for _, _, end in first_200 + layouts["random"])
    assert int(off.terminals.sum()) == n_terminal
    ends = np.append(np.asarray(off.episode_starts)[1:], len(off)) - 1
    assert (off.terminals[ends] ^ off.timeouts[ends]).all()
    # Every kept transition is a file row with its recorded next observation: nothing invented.
    with h5py.File(folder / "hopper_expert-v2.hdf5") as fe, h5py.File(folder / "hopper_random-v2.hdf5") as fr:
        rows_e, rows_r = kept_rows(first_200), kept_rows(layouts["random"])
        for key in ("observations", "next_observations", "actions", "rewards"):
            np.testing.assert_array_equal(getattr(off, key), np.concatenate([fe[key][()][rows_e], fr[key][()][rows_r]]))
        # d0: the first observation of every trajectory, expert and offline.
        firsts = [fe["observations"][s] for s, _, _ in first_200] + [fr["observations"][s] for s, _, _ in layouts["random"]]
        np.testing.assert_array_equal(off.initial_observations, np.stack(firsts))


def test_d4rl_metadata_scores_env_and_namespace(d4rl_dataset, d4rl_dir):
    ds, folder = d4rl_dataset, d4rl_dir[0]
    meta = ds.metadata["imitate_data"]
    assert ds.source == meta["source"] == "d4rl" and ds.approximate_scores
    assert "Hopper-v2" in ds.evaluation_note and "approximate" in ds.evaluation_note
    assert (ds.ref_min_score, ds.ref_max_score) == (-20.272305, 3234.3)
    np.testing.assert_allclose(ds.normalize_score([3234.3]), [100.0])
    assert meta["inputs"]["expert"] == [sha256_file(folder / "hopper_expert-v2.hdf5")]
    assert len(ds.metadata["content_sha256"]) == 64
    env = ds.make_env()
    assert env.spec.id == "Hopper-v5" and env.observation_space.shape == (11,)
    assert all(sid.startswith("imitate-d4rl/hopper/") for sid in ds.minari_ids.values())
    assert not any(sid.startswith("imitate/") for sid in minari.list_local_datasets())
    source = storage.read_metadata("imitate-d4rl/hopper/expert-v0")["imitate_data"]
    assert source["dropped"] == {"timeout": 70} and source["drop_timeouts"]
    for sid in minari.list_local_datasets():
        assert verify_minari_dataset(sid) == [], sid
    # A second load maps the caches without importing again.
    again = load_dataset("hopper-random+expert", source="d4rl", folder=folder, build=False)
    assert again.metadata["content_sha256"] == ds.metadata["content_sha256"]


def test_d4rl_walker2d_and_few_expert_protocol_counts(root, d4rl_dir, tmp_path):
    make_d4rl(tmp_path / "walker2d_expert-v2.hdf5", 17, 6, [35] * 110, ["timeout"] * 110)
    make_d4rl(tmp_path / "walker2d_medium-v2.hdf5", 17, 6, [9] * 5, ["terminal"] * 5, seed=2)
    make_d4rl(tmp_path / "walker2d_random-v2.hdf5", 17, 6, [7] * 6, ["terminal"] * 6, seed=3)
    walker = load_dataset("walker2d-medium+expert", source="d4rl", folder=tmp_path, progress=False)
    assert walker.offline.num_episodes == 100 + 5 and int(walker.offline.is_expert.sum()) == 100 * 34
    assert walker.metadata["imitate_data"]["recipe"]["expert_trajectories"] == 100
    few = load_dataset("walker2d-random+few-expert", source="d4rl", folder=tmp_path, progress=False)
    assert few.offline.num_episodes == 30 + 6 and int(few.offline.is_expert.sum()) == 30 * 34
    np.testing.assert_array_equal(few.expert.observations, walker.expert.observations)  # one expert split
    # The expert split must lie inside the mixture: 30 six-step trajectories cannot hold 1000 transitions.
    with pytest.raises(DatasetError, match="30 expert trajectories hold 170 transitions, fewer than the 1000"):
        load_dataset("hopper-random+few-expert", source="d4rl", folder=d4rl_dir[0], progress=False)


def test_changed_input_is_imported_again_and_a_copy_is_not(root, d4rl_dir, tmp_path):
    folder = tmp_path / "d4rl"
    shutil.copytree(d4rl_dir[0], folder)  # same bytes, new paths and times: no new import
    before = load_dataset("hopper-random+expert", source="d4rl", folder=d4rl_dir[0], progress=False)
    copy = load_dataset("hopper-random+expert", source="d4rl", folder=folder, build=False)
    assert copy.metadata["content_sha256"] == before.metadata["content_sha256"]
    make_d4rl(folder / "hopper_random-v2.hdf5", 11, 3, [5] * 20, ["terminal"] * 20, seed=7)
    with pytest.raises(DatasetError, match="imported from other data"):
        load_dataset("hopper-random+expert", source="d4rl", folder=folder, build=False)
    changed = load_dataset("hopper-random+expert", source="d4rl", folder=folder, progress=False)
    assert changed.metadata["content_sha256"] != before.metadata["content_sha256"]
    assert changed.offline.num_episodes == 200 + 20


def test_file_without_next_observations_drops_what_it_cannot_know(tmp_path):
    path = tmp_path / "hopper_random-v2.hdf5"
    layout = make_d4rl(path, 11, 3, [4, 5, 1, 6], ["terminal", "timeout", "timeout", "terminal"], tail=3,
                       next_observations=False)
    with pytest.warns(UserWarning, match="no next_observations.*2 terminated episodes"):
        imported = read_d4rl(path, "hopper")
    assert [len(e) for e in imported.episodes] == [3, 4, 5, 2]  # the 1-step timeout episode leaves nothing
    assert imported.notes["dropped"] == {"terminal_without_next_observation": 2, "timeout": 2, "end_of_file": 1,
                                         "empty_episodes": 1}
    with h5py.File(path) as f:
        obs = f["observations"][()]
    for episode, (start, length, _) in zip(imported.episodes, [layout[i] for i in (0, 1, 3, 4)]):
        np.testing.assert_array_equal(episode.observations, obs[start:start + len(episode) + 1])  # all recorded rows
        assert episode.truncations[-1] and not episode.terminations.any()


def test_keeping_timeouts_is_possible_where_their_next_state_is_known(d4rl_dir):
    folder, layouts = d4rl_dir
    imported = read_d4rl(folder / "hopper_random-v2.hdf5", "hopper", drop_timeouts=False)
    assert sum(len(e) for e in imported.episodes) == sum(length for _, length, _ in layouts["random"])
    assert imported.notes["dropped"] == {}


def test_ant_v2_observations_become_ant_v5_ones(tmp_path):
    path = tmp_path / "ant_expert-v2.hdf5"
    make_d4rl(path, 111, 8, [3, 3], ["terminal", "terminal"])
    imported = read_d4rl(path, "ant")
    with h5py.File(path) as f:
        obs = f["observations"][()]
    np.testing.assert_array_equal(imported.episodes[0].observations[:3], np.delete(obs[:3], range(27, 33), axis=1))
    assert imported.spaces.observation_space.shape == (105,) and "observation_conversion" in imported.notes


# --- validation of foreign files -------------------------------------------------------------

def _edit(path: Path, key: str, value=None) -> None:
    with h5py.File(path, "r+") as f:
        del f[key]
        if value is not None:
            f[key] = value


@pytest.mark.parametrize("edit, message", [
    (lambda p, n: _edit(p, "timeouts"), r"hopper_expert-v2.hdf5: key 'timeouts' is missing"),
    (lambda p, n: _edit(p, "rewards", np.zeros((n, 2), np.float32)), r"hopper_expert-v2.hdf5: 'rewards' has shape \(1260, 2\), expected \(1260,\)"),
    (lambda p, n: _edit(p, "terminals", np.zeros(n - 1, bool)), r"hopper_expert-v2.hdf5: 'terminals' has shape \(1259,\)"),
    (lambda p, n: _edit(p, "observations", np.zeros(n, np.float32)), r"hopper_expert-v2.hdf5: 'observations' has shape \(1260,\)"),
    (lambda p, n: _edit(p, "actions", np.where(np.arange(n)[:, None] == 5, np.nan, np.zeros((n, 3), np.float32))),
     r"hopper_expert-v2.hdf5: 'actions' holds NaN or inf \(first at row 5\)"),
    (lambda p, n: _edit(p, "observations", np.zeros((n, 17), np.float32)),
     r"hopper_expert-v2.hdf5: 'observations' has 17 columns but Hopper-v5 has 11"),
    (lambda p, n: _edit(p, "timeouts", np.full(n, 2, np.int8)), r"hopper_expert-v2.hdf5: 'timeouts' must hold booleans"),
])
def test_bad_d4rl_files_name_the_file_and_the_key(tmp_path, d4rl_dir, edit, message):
    path = tmp_path / "hopper_expert-v2.hdf5"
    shutil.copy(d4rl_dir[0] / "hopper_expert-v2.hdf5", path)
    edit(path, 1260)
    with pytest.raises(DatasetError, match=message):
        read_d4rl(path, "hopper")


def test_rows_that_are_not_consecutive_trajectories_are_refused(tmp_path, d4rl_dir):
    path = tmp_path / "hopper_expert-v2.hdf5"
    shutil.copy(d4rl_dir[0] / "hopper_expert-v2.hdf5", path)
    with h5py.File(path, "r+") as f:
        f["next_observations"][2] += 1.0
    with pytest.raises(DatasetError, match="'next_observations' row 2 differs from 'observations' row 3"):
        read_d4rl(path, "hopper")


def test_mismatched_files_of_one_composition(fresh_root, tmp_path, d4rl_dir):
    make_d4rl(tmp_path / "hopper_random-v2.hdf5", 12, 3, [5] * 4, ["terminal"] * 4)
    with pytest.raises(DatasetError, match=r"hopper_random-v2.hdf5 has 12-dim 'observations' but .*hopper_expert-v2.hdf5 has 11"):
        load_dataset("hopper-random+expert", source="d4rl", progress=False, files={
            "random": tmp_path / "hopper_random-v2.hdf5", "expert": d4rl_dir[0] / "hopper_expert-v2.hdf5"})
    assert not list(fresh_root.rglob("metadata.json"))  # refused before anything was written


def test_missing_files_and_wrong_arguments_say_what_to_do(fresh_root, tmp_path, monkeypatch):
    monkeypatch.setenv("IMITATE_DATA_D4RL_DIR", str(tmp_path))
    with pytest.raises(FileNotFoundError, match=r"hopper_random-v2.hdf5 not found.*folder="):
        load_dataset("hopper-random+expert", source="d4rl")
    with pytest.raises(ValueError, match="files lacks 'expert'"):
        load_dataset("hopper-random+expert", source="d4rl", files={"random": tmp_path / "x.hdf5"})
    with pytest.raises(ValueError, match="use source='minari'"):
        load_dataset("pen-human+expert", source="d4rl")
    with pytest.raises(ValueError, match="use source='minari'"):
        load_dataset("pen-human+expert")
    with pytest.raises(ValueError, match="source='d4rl' or 'minari'"):
        load_dataset("hopper-random+expert", files={"random": "x"})
    with pytest.raises(DatasetError, match=r"mujoco/ant/simple-v0 is not in the local Minari root.*download=True"):
        load_dataset("ant-random+expert", source="minari")
    assert len(list_datasets()) == 12 and "pen-human+expert" in robotics_datasets()


# --- round trips -----------------------------------------------------------------------------

def qlearning_view(f: h5py.File) -> dict[str, np.ndarray]:
    """What code written for d4rl.qlearning_dataset reads from a flat file: rows in order, timeout
    rows skipped, the next observation taken from the following row (the last row has none)."""
    keep = ~f["timeouts"][()][:-1]
    obs = f["observations"][()]
    return {"observations": obs[:-1][keep], "next_observations": obs[1:][keep], "actions": f["actions"][:-1][keep],
            "rewards": f["rewards"][:-1][keep], "terminals": f["terminals"][:-1][keep]}


def test_d4rl_export_imports_back_identical(d4rl_dataset, tmp_path):
    ds = d4rl_dataset
    paths = export_d4rl(ds, tmp_path)
    for path, transitions in zip(paths, (ds.offline, ds.expert)):
        episodes = read_d4rl(path, "hopper", drop_timeouts=False).episodes  # ours: every next state is in the file
        arrays = {"observations": [e.observations[:-1] for e in episodes],
                  "next_observations": [e.observations[1:] for e in episodes], "actions": [e.actions for e in episodes],
                  "rewards": [e.rewards for e in episodes], "terminals": [e.terminations for e in episodes],
                  "timeouts": [e.truncations for e in episodes]}
        for key, parts in arrays.items():
            np.testing.assert_array_equal(np.concatenate(parts), getattr(transitions, key), err_msg=f"{path} {key}")
        np.testing.assert_array_equal(np.cumsum([0] + [len(e) for e in episodes[:-1]]), transitions.episode_starts)
        np.testing.assert_array_equal(np.stack([e.observations[0] for e in episodes]), transitions.initial_observations)
        with h5py.File(path) as f:
            np.testing.assert_array_equal(f["infos/is_expert"][()], transitions.is_expert)
            view, ours = qlearning_view(f), transitions.as_d4rl(drop_timeouts=True)
        for key in ("observations", "actions", "rewards", "terminals"):
            np.testing.assert_array_equal(view[key], ours[key])
        # qlearning_dataset's next observation of a terminal row is the next episode's first: ours is true.
        inside = ~view["terminals"]
        np.testing.assert_array_equal(view["next_observations"][inside], ours["next_observations"][inside])


def test_minari_export_is_standalone(d4rl_dataset, tmp_path, monkeypatch):
    ds = d4rl_dataset
    ids = export_minari(ds, root=tmp_path / "exported")
    assert ids == ["imitate-d4rl-export/hopper/random-expert/offline-v0", "imitate-d4rl-export/hopper/random-expert/expert-v0"]
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "exported"))
    for sid, transitions in zip(ids, (ds.offline, ds.expert)):
        with h5py.File(storage.dataset_path(sid) / "data" / "main_data.hdf5") as f:
            assert not any(isinstance(f.get(k, getlink=True), h5py.ExternalLink) for k in f)
        exported = minari.load_dataset(sid)
        assert exported.total_steps == len(transitions) and exported.storage.metadata["ref_max_score"] == 3234.3
        np.testing.assert_array_equal(np.concatenate([e.actions for e in exported.iterate_episodes()]), transitions.actions)
        assert verify_minari_dataset(sid) == []
    with pytest.raises(ValueError, match=r"'\+'"):
        export_minari(ds, prefix="mine/hopper+expert")


# --- Minari datasets -------------------------------------------------------------------------

def test_minari_mujoco_with_measured_reference_scores(fresh_root):
    rng = np.random.default_rng(0)
    spec = gym.spec("Hopper-v5")
    expert = episodes(rng, 205, 6, 11, 3)
    for e in expert:  # an expert above random actions (reference scores need max > min)
        e["rewards"] = e["rewards"] + 100.0
    write_minari("mujoco/hopper/expert-v0", expert, box(11), box(3, 1), spec)
    write_minari("mujoco/hopper/simple-v0", episodes(rng, 4, 20, 11, 3, "terminations"), box(11), box(3, 1), spec)
    ds = load_dataset("hopper-random+expert", source="minari", progress=False)
    assert ds.offline.num_episodes == 204 and int(ds.offline.is_expert.sum()) == 1200 and len(ds.expert) == 1000
    assert int(ds.offline.terminals.sum()) == 4
    how = ds.metadata["imitate_data"]["reference_scores"]
    assert how["ref_min_score"].startswith("measured") and "mujoco/hopper/expert-v0" in how["ref_max_score"]
    expert_returns = [e["rewards"].astype(np.float32).sum(dtype=np.float64) for e in expert]
    assert ds.ref_max_score == pytest.approx(np.mean(expert_returns), rel=1e-5)
    assert 0 < ds.ref_min_score < 100  # uniform random actions on Hopper-v5 fall within ~20 steps
    assert ds.source == "minari" and not ds.approximate_scores and "simple-v0" in ds.evaluation_note
    assert "imitate-minari/hopper/simple-v0" in ds.metadata["imitate_data"]["recipe"]["offline_source"]
    assert ds.make_env().spec.id == "Hopper-v5"


def test_minari_reference_scores_taken_from_the_expert_dataset(fresh_root):
    rng = np.random.default_rng(1)
    spec = gym.spec("Walker2d-v5")
    write_minari("mujoco/walker2d/expert-v0", episodes(rng, 101, 11, 17, 6), box(17), box(6, 1), spec,
                 ref_min_score=1.5, ref_max_score=4500.0)
    write_minari("mujoco/walker2d/medium-v0", episodes(rng, 3, 9, 17, 6), box(17), box(6, 1), spec)
    ds = load_dataset("walker2d-medium+expert", source="minari", progress=False)
    assert (ds.ref_min_score, ds.ref_max_score) == (1.5, 4500.0) and ds.offline.num_episodes == 100 + 3
    assert ds.metadata["imitate_data"]["reference_scores"]["ref_max_score"] == "taken from the metadata of mujoco/walker2d/expert-v0"


def test_bad_minari_episode_names_dataset_episode_and_key(fresh_root):
    rng = np.random.default_rng(2)
    bad = episodes(rng, 205, 6, 11, 3)
    bad[7]["rewards"][2] = np.nan
    write_minari("mujoco/hopper/expert-v0", bad, box(11), box(3, 1), gym.spec("Hopper-v5"))
    write_minari("mujoco/hopper/medium-v0", episodes(rng, 2, 5, 11, 3), box(11), box(3, 1), gym.spec("Hopper-v5"))
    with pytest.raises(DatasetError, match=r"mujoco/hopper/expert-v0 episode 7: 'rewards' holds NaN"):
        load_dataset("hopper-medium+expert", source="minari", progress=False)


# --- robotics ----------------------------------------------------------------------------------

PEN_SPEC = EnvSpec(id="AdroitHandPen-v1", entry_point="gymnasium_robotics.envs.adroit_hand.adroit_pen:AdroitHandPenEnv",
                   max_episode_steps=100, kwargs={"reward_type": "dense"})
KITCHEN_SPEC = EnvSpec(id="FrankaKitchen-v1", entry_point="gymnasium_robotics.envs.franka_kitchen:KitchenEnv",
                       max_episode_steps=280, kwargs={"tasks_to_complete": ["microwave", "kettle", "light switch",
                                                                            "slide cabinet"]})
needs_robotics = pytest.mark.skipif(not HAS_ROBOTICS, reason="gymnasium-robotics is not installed (extra 'robotics')")


def test_adroit_composition_follows_the_released_code(fresh_root):
    rng = np.random.default_rng(3)
    refs = {"ref_min_score": 96.262799, "ref_max_score": 3076.8331017826877}
    write_minari("D4RL/pen/expert-v2", episodes(rng, 205, 3, 45, 24), box(45), box(24, 1), PEN_SPEC, **refs)
    write_minari("D4RL/pen/human-v2", episodes(rng, 3, 20, 45, 24), box(45), box(24, 1), PEN_SPEC, **refs)
    ds = load_dataset("pen-human+expert", source="minari", progress=False)
    assert ds.offline.num_episodes == 200 + 3 and int(ds.offline.is_expert.sum()) == 600
    assert len(ds.expert) == 100 and (ds.ref_min_score, ds.ref_max_score) == tuple(refs.values())
    assert ds.metadata["imitate_data"]["reference_scores"]["ref_min_score"] == "taken from the metadata of D4RL/pen/expert-v2"
    assert "AdroitHandPen-v1" in ds.evaluation_note and ds.minari_ids["offline"] == "imitate-minari/pen/human-expert/offline-v0"
    if HAS_ROBOTICS:
        env = ds.make_env()
        assert env.observation_space.shape == (45,) and env.action_space.shape == (24,)


def test_kitchen_composition_and_its_environment(fresh_root):
    rng = np.random.default_rng(4)
    obs_space = gym.spaces.Dict({"observation": box(59), "achieved_goal": gym.spaces.Dict({"kettle": box(7)})})
    write_minari("D4RL/kitchen/complete-v2", episodes(rng, 2, 190, 59, 9, state_key="observation"), obs_space,
                 box(9, 1), KITCHEN_SPEC)
    write_minari("D4RL/kitchen/mixed-v2", episodes(rng, 3, 15, 59, 9, state_key="observation"), obs_space, box(9, 1),
                 KITCHEN_SPEC)
    ds = load_dataset("kitchen-mixed+complete", source="minari", progress=False)
    assert ds.offline.observations.shape[1] == 59 and len(ds.expert) == 183
    assert ds.offline.num_episodes == 1 + 3 and int(ds.offline.is_expert.sum()) == 190
    assert (ds.ref_min_score, ds.ref_max_score) == (0.0, 4.0)  # D4RL's: the ports record none
    assert storage.read_metadata("imitate-minari/kitchen/complete-v0")["imitate_data"]["observation_key"] == "observation"
    if HAS_ROBOTICS:
        try:
            env = ds.make_env()
        except EnvironmentUnavailable as e:
            assert "FrankaKitchen-v1" in str(e) and "mujoco" in str(e)
        else:
            assert env.observation_space.shape == (59,)


@needs_robotics
@pytest.mark.parametrize("task", sorted(ROBOTICS_TASKS))
def test_robotics_environments_can_be_made(task):
    spec = ROBOTICS_TASKS[task]
    try:
        env = make_env(spec.env_id)
    except EnvironmentUnavailable as e:
        assert task == "kitchen" and "FrankaKitchen-v1 cannot be made with mujoco" in str(e)
        return
    obs = env.observation_space["observation"] if spec.observation_key else env.observation_space
    assert obs.shape == (spec.obs_dim,) and env.action_space.shape == (spec.act_dim,)
    env.reset(seed=0)


def test_cli_exports_imported_data(root, d4rl_dir, tmp_path, capsys):
    from imitate_data.cli import main

    folder = d4rl_dir[0]
    assert main(["export", "hopper-random+expert", "--source", "d4rl", "--format", "minari", "--d4rl-dir", str(folder),
                 "--output", str(tmp_path / "exported"), "--id", "mine/hopper-mix", "--quiet"]) == 0
    assert capsys.readouterr().out.split() == ["mine/hopper-mix/offline-v0", "mine/hopper-mix/expert-v0"]
    assert (tmp_path / "exported" / "mine/hopper-mix/offline-v0/data/main_data.hdf5").is_file()
    assert main(["export", "hopper-random+expert", "--source", "d4rl", "--format", "d4rl", "--output", str(tmp_path),
                 "--file", f"random={folder / 'hopper_random-v2.hdf5'}", "--file",
                 f"expert={folder / 'hopper_expert-v2.hdf5'}", "--quiet"]) == 0
    with h5py.File(tmp_path / "hopper-random+expert-expert.hdf5") as f:
        assert len(f["rewards"]) == 1000
    assert main(["export", "hopper-random+expert", "--source", "d4rl", "--format", "d4rl", "--file", "random"]) == 2
    assert "--file: bad item 'random'" in capsys.readouterr().err


def test_an_environment_that_cannot_be_made_says_what_to_install(monkeypatch):
    # The entry point a spec names is never imported (data never runs code): only the registry's is.
    spec = EnvSpec(id="AdroitHandPen-v1", entry_point="no_such_robotics_package.adroit:AdroitHandPenEnv")
    with pytest.raises(EnvironmentUnavailable, match=r"AdroitHandPen-v1"):
        make_env(spec)
    # Without gymnasium-robotics the robotics ids are not registered: the error says what to install.
    monkeypatch.setitem(sys.modules, "gymnasium_robotics", None)
    monkeypatch.delitem(gym.registry, "AdroitHandPen-v1", raising=False)
    with pytest.raises(EnvironmentUnavailable, match=r"needs the module 'gymnasium_robotics'.*imitate-data\[robotics\]"):
        make_env("AdroitHandPen-v1")


def test_cli_builds_lists_describes_and_verifies_imported_data(fresh_root, d4rl_dir, capsys):
    from imitate_data.cli import main

    folder = str(d4rl_dir[0])
    assert main(["info", "hopper-random+expert", "--source", "d4rl"]) == 2
    assert "has not been imported from d4rl" in capsys.readouterr().err
    assert main(["build", "hopper-random+expert", "--source", "d4rl", "--d4rl-dir", folder, "--quiet"]) == 0
    assert capsys.readouterr().out.strip() == "hopper-random+expert: ready"
    assert main(["list"]) == 0
    imported = capsys.readouterr().out.split("imported (--source):")[1].split()
    assert imported == ["hopper-random+expert", "ready", "--source", "d4rl", "(imitate-d4rl)"]
    assert main(["info", "hopper-random+expert", "--source", "d4rl"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["status"] == "ready" and info["expert_split_transitions"] == 1000
    assert info["sources"] == {"offline": "imitate-d4rl/hopper/random-v0", "expert": "imitate-d4rl/hopper/expert-v0"}
    assert set(info["inputs"]) == {"random", "expert"}  # the sha256s of the files each level came from
    assert main(["verify", "hopper-random+expert", "--source", "d4rl", "--quiet"]) == 0
    assert "OK" in capsys.readouterr().out

    path = storage.dataset_path("imitate-d4rl/hopper/expert-v0") / "data" / "main_data.hdf5"
    with h5py.File(path, "r+") as f:
        f["episode_3/rewards"][0] += 1.0
    assert main(["verify", "hopper-random+expert", "--source", "d4rl", "--quiet"]) == 1
    out = capsys.readouterr().out
    assert "imitate-d4rl/hopper/expert-v0 episode 3: data does not match its sha256" in out
    assert "imitate-data build hopper-random+expert --source d4rl" in out
