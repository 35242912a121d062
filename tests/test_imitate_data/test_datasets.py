"""Registry, builders, Minari compatibility and the load_dataset API, at small sizes."""
from __future__ import annotations

import json
import multiprocessing as mp
import os
import shutil
import warnings
from pathlib import Path

import h5py
import minari
import numpy as np
import pytest

from helpers import SMALL
import imitate_data
from imitate_data import DatasetError, DatasetSizes, list_datasets, load_dataset
from imitate_data import minari_writer, storage, transition_cache
from imitate_data.sources import zoo
from imitate_data.registry import COMPOSITIONS, parse_name, source_id
from imitate_data.transitions import BATCH_KEYS
from imitate_data.verify import verify


# --- names -----------------------------------------------------------------------------

def test_twelve_names_and_valid_minari_ids():
    names = list_datasets()
    assert len(names) == 12 and len(set(names)) == 12
    for task in ("hopper", "halfcheetah", "walker2d", "ant"):
        for level in ("random+expert", "medium+expert", "random+few-expert"):
            assert f"{task}-{level}" in names
    for name in names:
        comp = parse_name(name)
        for split in ("offline", "expert"):
            sid = comp.split_id(split, DatasetSizes())
            assert "+" not in sid
            namespace, dataset_name, version = minari.dataset.minari_dataset.parse_dataset_id(sid)
            assert version == 0 and namespace.startswith("imitate/")


def test_version_suffix_and_unknown_names():
    assert parse_name("hopper-random+expert-v0") == COMPOSITIONS["hopper-random+expert"]
    with pytest.raises(ValueError, match="Close matches: hopper-random\\+expert"):
        parse_name("hoper-random+expert")
    with pytest.raises(ValueError, match="version 3 does not exist"):
        parse_name("hopper-random+expert-v3")


def test_protocol_trajectory_counts():
    sizes = DatasetSizes()
    assert sizes.n_expert("hopper", "expert") == 200
    assert sizes.n_expert("walker2d", "expert") == 100
    assert sizes.n_expert("ant", "few-expert") == 30
    assert sizes.expert_split_steps == 1000 and sizes.offline_steps == 1_000_000
    assert sizes.is_canonical and not SMALL.is_canonical
    assert SMALL.namespace != sizes.namespace


# --- contents --------------------------------------------------------------------------

def test_mixture_contents(small_dataset):
    ds = small_dataset
    off, exp = ds.offline, ds.expert
    expert_attrs = storage.episode_attrs(source_id("hopper", "expert", SMALL))
    expert_steps = sum(int(a["total_steps"]) for a in expert_attrs[: SMALL.expert_trajectories])
    assert len(off) == SMALL.offline_steps + expert_steps
    assert int(off.is_expert.sum()) == expert_steps
    assert off.num_episodes == len(off.initial_observations)
    assert len(exp) == SMALL.expert_split_steps and exp.is_expert.all()
    # The expert split is the first expert transitions, which open the mixture (SMODICE order).
    np.testing.assert_array_equal(exp.observations, off.observations[: len(exp)])
    np.testing.assert_array_equal(exp.actions, off.actions[: len(exp)])
    for arrays in (off, exp):
        for key in ("observations", "actions", "next_observations", "rewards", "initial_observations"):
            assert getattr(arrays, key).dtype == np.float32
        assert arrays.terminals.dtype == bool and arrays.timeouts.dtype == bool


def test_episode_boundaries_keep_terminations_and_truncations_apart(small_dataset):
    off = small_dataset.offline
    starts = np.asarray(off.episode_starts)
    ends = np.append(starts[1:], len(off)) - 1
    np.testing.assert_array_equal(off.initial_observations, off.observations[starts])
    # Every episode ends on a termination or a truncation, and no step inside one does.
    assert (off.terminals[ends] | off.timeouts[ends]).all()
    inside = np.ones(len(off), bool)
    inside[ends] = False
    assert not (off.terminals[inside] | off.timeouts[inside]).any()
    # Within an episode, next_observations is the following observation; nothing was dropped.
    np.testing.assert_array_equal(off.next_observations[inside], off.observations[np.flatnonzero(inside) + 1])
    # Random hopper episodes terminate (falls); the source's last one was cut by the budget.
    assert off.terminals.sum() > 10 and off.timeouts[-1]


def test_minari_reads_every_dataset(small_dataset):
    ids = minari.list_local_datasets()
    comp = small_dataset.composition
    expected = [comp.split_id(s, SMALL) for s in ("offline", "expert")] + list(comp.source_ids(SMALL).values())
    for sid in expected:
        assert sid in ids
    offline = minari.load_dataset(comp.split_id("offline", SMALL))
    assert offline.total_steps == len(small_dataset.offline)
    assert offline.total_episodes == small_dataset.offline.num_episodes
    flat_obs = np.concatenate([e.observations[:-1] for e in offline.iterate_episodes()])
    np.testing.assert_array_equal(flat_obs, small_dataset.offline.observations)
    first = next(iter(offline.iterate_episodes()))
    assert first.infos == {}
    # Minari's own normaliser uses the same reference scores (as a fraction).
    r = np.array([small_dataset.ref_max_score])
    np.testing.assert_allclose(minari.get_normalized_score(offline, r), 1.0)
    assert set(small_dataset.minari_datasets()) == {"offline", "expert"}


def test_splits_link_to_sources_instead_of_copying(small_dataset):
    comp = small_dataset.composition
    offline_file = storage.dataset_path(comp.split_id("offline", SMALL)) / "data" / "main_data.hdf5"
    random_file = storage.dataset_path(source_id("hopper", "random", SMALL)) / "data" / "main_data.hdf5"
    assert offline_file.stat().st_size < random_file.stat().st_size / 10
    with h5py.File(offline_file, "r") as f:
        assert isinstance(f.get("episode_0", getlink=True), h5py.ExternalLink)


def test_declared_spaces_match_the_stored_dtype(small_dataset):
    for sid in small_dataset.minari_ids.values():
        dataset = minari.load_dataset(sid)
        episode = next(iter(dataset.iterate_episodes()))
        assert dataset.observation_space.dtype == episode.observations.dtype == np.float32
        assert dataset.action_space.dtype == episode.actions.dtype == np.float32
        assert dataset.observation_space.contains(episode.observations[0])


def copy_splits_without_sources(small_dataset, session_env, root) -> None:
    for sid in small_dataset.minari_ids.values():
        shutil.copytree(os.path.join(session_env["MINARI_DATASETS_PATH"], sid), root / sid)


def test_a_split_copied_without_its_sources_names_them_and_the_fix(small_dataset, session_env, fresh_root):
    copy_splits_without_sources(small_dataset, session_env, fresh_root)
    offline = small_dataset.minari_ids["offline"]
    sources = [source_id("hopper", level, SMALL) for level in ("random", "expert")]
    assert storage.missing_sources(offline) == sources
    assert storage.missing_sources(small_dataset.minari_ids["expert"]) == []  # it holds its own episodes
    fix = (r"Copy the source folders too .*`imitate-data export hopper-random\+expert --sizes "
           + ",".join(f"{k}={v}" for k, v in SMALL.__dict__.items()) + " --format minari`")
    with pytest.raises(DatasetError, match=f"{offline} links to the episodes of {sources[0]}, {sources[1]}, which are "
                                           f"not in the Minari root .*{fix}"):
        load_dataset("hopper-random+expert", sizes=SMALL, build=False)
    with pytest.raises(DatasetError, match=fix):  # Minari itself would fail on the first episode, naming no file
        from imitate_data.dataset import ImitationDataset

        ImitationDataset(**{**small_dataset.__dict__}).minari_datasets()
    with pytest.raises(DatasetError, match=f"{offline} links to the episodes of {sources[0]}, {sources[1]}, which"):
        transition_cache.flatten(offline)  # what a rebuild of its cache, or an export, reads
    assert any(p.startswith(f"{offline} links to the episodes of") for p in verify("hopper-random+expert", SMALL))


def test_load_dataset_says_when_it_re_records_a_missing_source(small_dataset, session_env, fresh_root, capsys):
    copy_splits_without_sources(small_dataset, session_env, fresh_root)
    again = load_dataset("hopper-random+expert", sizes=SMALL, progress=True)
    err = capsys.readouterr().err
    random_source = source_id("hopper", "random", SMALL)
    assert f"{random_source} is missing, but {small_dataset.minari_ids['offline']} links to its episodes" in err
    assert f"re-record missing source {random_source}" in err  # the progress bar's label
    assert again.metadata["content_sha256"] == small_dataset.metadata["content_sha256"]
    np.testing.assert_array_equal(again.offline.observations, small_dataset.offline.observations)


def test_metadata_reference_scores_and_provenance(small_dataset):
    meta = small_dataset.metadata
    assert meta["num_episodes_average_score"] == SMALL.reference_episodes
    assert (meta["d4rl_ref_min_score"], meta["d4rl_ref_max_score"]) == (-20.272305, 3234.3)
    zoo = json.loads(open(os.path.join(os.environ["IMITATE_DATA_ZOO"], "zoo.json")).read())
    assert meta["imitate_data"]["zoo"]["expert"] == zoo["hopper"]["expert"]["sha256"]
    # the simulator stack it was recorded with (another MuJoCo rolls out other episodes)
    from importlib.metadata import version
    assert meta["imitate_data"]["software"] == {name: version(name) for name in ("mujoco", "gymnasium", "numpy", "torch")}
    assert meta["imitate_data"]["package_version"] == imitate_data.__version__ == version("imitate-data")
    assert len(meta["content_sha256"]) == 64
    ds = small_dataset
    np.testing.assert_allclose(ds.normalize_score([ds.ref_min_score, ds.ref_max_score]), [0.0, 100.0])
    np.testing.assert_allclose(ds.d4rl_normalize_score([3234.3]), [100.0])
    # ref_min_score is the mean return of 5 seeded random-policy episodes: re-measure it.
    import gymnasium as gym
    from imitate_data.collect import base_seed, mean_return
    from imitate_data.policies import UniformRandomPolicy

    env = gym.make("Hopper-v5")
    low = mean_return(env, UniformRandomPolicy(env.action_space.low, env.action_space.high),
                      base_seed("hopper", "reference", "random", 0), SMALL.reference_episodes, progress=False)
    assert low == pytest.approx(ds.ref_min_score)


def test_make_env_is_the_source_env(small_dataset):
    env = small_dataset.make_env()
    assert env.spec.id == "Hopper-v5" and env.spec.max_episode_steps == 1000
    assert env.observation_space.shape == small_dataset.offline.observations.shape[1:]


# --- Transitions -------------------------------------------------------------------------

def test_sample_as_d4rl_and_torch(small_dataset):
    off = small_dataset.offline
    batch = off.sample(256, np.random.default_rng(0))
    again = off.sample(256, np.random.default_rng(0))
    assert batch["observations"].shape == (256, 11) and batch["actions"].shape == (256, 3)
    for key in batch:
        np.testing.assert_array_equal(batch[key], again[key])
    d4rl = off.as_d4rl()
    assert set(d4rl) == {"observations", "actions", "next_observations", "rewards", "terminals", "timeouts"}
    dropped = off.as_d4rl(drop_timeouts=True)
    assert len(dropped["rewards"]) == len(off) - int(off.d4rl_timeouts().sum()) and "timeouts" not in dropped
    tt = off.to_torch()
    import torch

    tb = tt.sample(64, torch.Generator().manual_seed(0))
    assert tb["observations"].dtype == torch.float32 and tb["observations"].shape == (64, 11)
    # the packed rows give back each field of the same transitions
    idx = torch.randint(0, len(off), (64,), generator=torch.Generator().manual_seed(0)).numpy()
    for key in BATCH_KEYS:
        np.testing.assert_array_equal(tb[key].numpy(), np.asarray(getattr(off, key))[idx])
    some = tt.sample(64, torch.Generator().manual_seed(0), keys=("actions", "terminals"))
    assert set(some) == {"actions", "terminals"}
    for key in some:
        np.testing.assert_array_equal(some[key].numpy(), tb[key].numpy())
    assert tt.sample_initial_observations(8).shape == (8, 11)


# --- builds: determinism, isolation, atomicity, concurrency --------------------------------

def test_same_seed_same_bytes(small_dataset, fresh_root):
    again = load_dataset("hopper-random+expert", sizes=SMALL, progress=False)
    assert again.metadata["content_sha256"] == small_dataset.metadata["content_sha256"]
    for key in ("observations", "actions", "rewards", "terminals", "timeouts"):
        np.testing.assert_array_equal(getattr(again.offline, key), getattr(small_dataset.offline, key))
    other_seed = load_dataset("hopper-random+expert", sizes=DatasetSizes(**{**SMALL.__dict__, "seed": 1}),
                              progress=False)
    assert other_seed.metadata["content_sha256"] != small_dataset.metadata["content_sha256"]


def _files(root) -> dict[str, bytes]:
    """Every file of the datasets under ``root`` (the verified stamps hold inode numbers: left out)."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and p.name not in (".lock", transition_cache.STAMP_FILE)}


def test_a_build_in_two_processes_gives_the_same_bytes(small_dataset, fresh_root, isolated):
    from imitate_data import build_dataset

    build_dataset("hopper-random+expert", sizes=SMALL, progress=False, jobs=2)
    one_process = _files(Path(isolated["MINARI_DATASETS_PATH"]) / SMALL.namespace / "hopper")
    two = _files(fresh_root / SMALL.namespace / "hopper")
    for name in two:  # the session root holds more compositions; these are the ones built here
        assert two[name] == one_process[name], name
    assert any(name.endswith("main_data.hdf5") for name in two) and any(name.endswith(".npy") for name in two)


def test_collect_in_a_pool_matches_one_process():
    import gymnasium as gym

    from imitate_data import policies
    from imitate_data.collect import WorkerPool, collect

    env = gym.make("Hopper-v5")
    policy = policies.load_policy("hopper", "random", env.action_space)
    with WorkerPool(2) as pool:
        for kwargs in (dict(steps=1), dict(steps=137), dict(steps=2000), dict(episodes=3, min_steps=200)):
            alone = collect(env, policy, 7, progress=False, **kwargs)
            pooled = collect(env, policy, 7, progress=False, pool=pool, **kwargs)
            assert len(alone) == len(pooled), kwargs
            for a, b in zip(alone, pooled):
                for key in ("observations", "actions", "rewards", "terminations", "truncations", "seed"):
                    np.testing.assert_array_equal(getattr(a, key), getattr(b, key), err_msg=str(kwargs))
    with pytest.raises(ValueError, match="jobs must be a whole number"):
        WorkerPool(0)


def _flatten_through_h5py(sid: str, monkeypatch) -> dict[str, np.ndarray]:
    from imitate_data import hdf5_direct

    def unsupported(*args, **kwargs):
        raise hdf5_direct.Unsupported("test")

    with monkeypatch.context() as m:
        m.setattr(hdf5_direct.EpisodeReader, "episode", unsupported)
        return transition_cache.flatten(sid)


def _assert_same_arrays(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> None:
    assert a.keys() == b.keys()
    for key in a:
        assert a[key].dtype == b[key].dtype and a[key].shape == b[key].shape, key
        assert a[key].tobytes() == b[key].tobytes(), key


def test_the_direct_reader_gives_what_h5py_gives(small_dataset, monkeypatch):
    for sid in small_dataset.minari_ids.values():
        _assert_same_arrays(transition_cache.flatten(sid), _flatten_through_h5py(sid, monkeypatch))


def test_a_layout_the_direct_reader_does_not_know_is_read_through_h5py(private_copy, monkeypatch):
    sid = parse_name("hopper-random+expert").split_id("expert", SMALL)
    before = transition_cache.flatten(sid)
    with h5py.File(storage.dataset_path(sid) / "data" / "main_data.hdf5", "r+") as f:
        for i in range(len(f)):
            group = f[f"episode_{i}"]
            for key in ("observations", "rewards"):  # chunked and compressed: no contiguous bytes to map
                data = group[key][()]
                del group[key]
                group.create_dataset(key, data=data, chunks=True, compression="gzip")
    _assert_same_arrays(transition_cache.flatten(sid), before)


def test_small_build_never_loads_under_canonical_name(small_dataset):
    with pytest.raises(DatasetError, match="imitate/hopper/random-v0 is not built"):
        load_dataset("hopper-random+expert", build=False)


def test_interrupted_build_leaves_nothing_that_loads(fresh_root, monkeypatch):
    calls = {"n": 0}
    real = minari_writer.write_minari_dataset

    def dies_during_second_write(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt  # as a kill in the middle of recording
        return real(*args, **kwargs)

    monkeypatch.setattr(minari_writer, "write_minari_dataset", dies_during_second_write)
    with pytest.raises(KeyboardInterrupt):
        load_dataset("hopper-random+expert", sizes=SMALL, progress=False)
    monkeypatch.setattr(minari_writer, "write_minari_dataset", real)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a half-written dataset would warn "Misconfigured"
        visible = minari.list_local_datasets()
    assert list(visible) == [source_id("hopper", "random", SMALL)]  # only the finished source
    # A killed process leaves a hidden staging folder: the next build clears it and finishes.
    stale = storage.dataset_path(source_id("hopper", "expert", SMALL)).parent / ".tmp-expert-v0-1-dead"
    (stale / "data").mkdir(parents=True)
    ds = load_dataset("hopper-random+expert", sizes=SMALL, progress=False)
    assert not stale.exists() and len(ds.expert) == SMALL.expert_split_steps
    assert verify("hopper-random+expert", SMALL, progress=False) == []


def _build_in_child(env: dict, queue) -> None:
    os.environ.update(env)
    from imitate_data import load_dataset as load

    ds = load("hopper-random+expert", sizes=SMALL, progress=False)
    queue.put(ds.metadata["content_sha256"])


def test_two_processes_building_at_once_end_with_one_valid_copy(fresh_root, isolated):
    env = {**isolated, "MINARI_DATASETS_PATH": str(fresh_root)}
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    procs = [ctx.Process(target=_build_in_child, args=(env, queue)) for _ in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(120)
        assert p.exitcode == 0
    assert queue.get() == queue.get()
    assert verify("hopper-random+expert", SMALL, progress=False) == []
    assert not list(fresh_root.rglob(".tmp-*"))


# --- corruption and bad input --------------------------------------------------------------

@pytest.fixture
def private_copy(fresh_root):
    load_dataset("hopper-random+expert", sizes=SMALL, progress=False)
    return fresh_root


def test_verify_names_a_corrupted_episode(private_copy):
    sid = source_id("hopper", "random", SMALL)
    with h5py.File(storage.dataset_path(sid) / "data" / "main_data.hdf5", "r+") as f:
        f["episode_3/rewards"][0] += 1.0
    problems = verify("hopper-random+expert", SMALL, progress=False)
    assert f"{sid} episode 3: data does not match its sha256" in problems


def test_nan_in_data_is_an_error_not_a_result(private_copy):
    comp = parse_name("hopper-random+expert")
    sid = source_id("hopper", "random", SMALL)
    with h5py.File(storage.dataset_path(sid) / "data" / "main_data.hdf5", "r+") as f:
        f["episode_2/observations"][1, 0] = np.nan
    shutil.rmtree(storage.dataset_path(comp.split_id("offline", SMALL)) / transition_cache.CACHE_DIR)
    with pytest.raises(DatasetError, match="observations holds NaN or inf"):
        load_dataset("hopper-random+expert", sizes=SMALL, progress=False)
    assert any("NaN" in p for p in verify("hopper-random+expert", SMALL, progress=False))


def test_truncated_cache_is_detected(private_copy):
    comp = parse_name("hopper-random+expert")
    cache = storage.dataset_path(comp.split_id("offline", SMALL)) / transition_cache.CACHE_DIR / "transitions.npy"
    with open(cache, "r+b") as f:
        f.truncate(cache.stat().st_size // 2)
    with pytest.raises(DatasetError, match="transitions.npy is truncated"):
        load_dataset("hopper-random+expert", sizes=SMALL, build=False)
    # The cache is derived data: a load that may build remakes it from the Minari files.
    ds = load_dataset("hopper-random+expert", sizes=SMALL, progress=False)
    assert ds.offline.observations.shape[0] == len(ds.offline)


def test_truncated_hdf5_names_the_file(private_copy):
    sid = source_id("hopper", "random", SMALL)
    path = storage.dataset_path(sid) / "data" / "main_data.hdf5"
    with open(path, "r+b") as f:
        f.truncate(path.stat().st_size // 3)
    problems = verify("hopper-random+expert", SMALL, progress=False)
    assert any(str(path) in p and "truncated or corrupt" in p for p in problems)


def test_dataset_from_another_zoo_is_refused(private_copy, tmp_path, monkeypatch):
    from helpers import make_zoo

    make_zoo(tmp_path / "zoo2", seed=1)
    monkeypatch.setenv("IMITATE_DATA_ZOO", str(tmp_path / "zoo2"))
    with pytest.raises(DatasetError, match="recorded by another expert policy.*--force"):
        load_dataset("hopper-random+expert", sizes=SMALL, progress=False)


def test_missing_checkpoint_fails_at_once_with_its_name(fresh_root, tmp_path, monkeypatch):
    monkeypatch.setenv("IMITATE_DATA_ZOO", str(tmp_path / "empty-zoo"))
    with pytest.raises(FileNotFoundError, match="expert policy for hopper.*empty-zoo/hopper/expert.pt"):
        load_dataset("hopper-random+expert", sizes=SMALL, progress=False)
    assert not list(fresh_root.rglob("metadata.json"))


def test_medium_and_few_expert_compositions_share_sources(small_dataset):
    few = load_dataset("hopper-random+few-expert", sizes=SMALL, progress=False)
    medium = load_dataset("hopper-medium+expert", sizes=SMALL, progress=False)
    assert few.metadata["imitate_data"]["recipe"]["expert_trajectories"] == SMALL.few_expert_trajectories
    assert few.offline.is_expert.sum() < small_dataset.offline.is_expert.sum()
    # One expert split, environment and reference scores: what expert_split_origin promises.
    for other in (few, medium):
        assert other.composition.expert_split_origin(SMALL) == small_dataset.composition.expert_split_origin(SMALL)
        for key in ("observations", "actions", "next_observations", "rewards", "terminals", "timeouts",
                    "initial_observations"):
            np.testing.assert_array_equal(getattr(other.expert, key), getattr(small_dataset.expert, key))
        assert (other.ref_min_score, other.ref_max_score) == (small_dataset.ref_min_score, small_dataset.ref_max_score)
        assert other.metadata["env_spec"] == small_dataset.metadata["env_spec"]
    assert parse_name("walker2d-random+expert").expert_split_origin(SMALL) != few.composition.expert_split_origin(SMALL)
    assert few.composition.expert_split_origin(DatasetSizes()) == "imitate/hopper/expert-v0[:1000]"
    assert medium.metadata["imitate_data"]["recipe"]["offline_source"] == source_id("hopper", "medium", SMALL)
    assert zoo.status(medium.composition, SMALL) == []


def test_dataset_of_another_format_version_is_refused(private_copy):
    sid = source_id("hopper", "random", SMALL)
    path = storage.dataset_path(sid) / "data" / "metadata.json"
    meta = json.loads(path.read_text())
    meta["imitate_data"]["format"] = 99
    path.write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match="has format 99, this package reads format 0.*--force"):
        load_dataset("hopper-random+expert", sizes=SMALL, progress=False)
