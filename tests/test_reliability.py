"""Attacks of a hostile or careless user, on tiny sizes: every bad input a clear error, every
corruption caught where it is used, data never runs code (issue 14). One section per class."""
from __future__ import annotations

import dataclasses
import json
import os
import shutil
from pathlib import Path

import gymnasium as gym
import h5py
import minari
import numpy as np
import pytest
from gymnasium.envs.registration import EnvSpec, WrapperSpec

from conftest import SMALL
from imitate_data import DatasetError, DatasetSizes, load_dataset, storage
from imitate_data.cli import main as data_cli
from imitate_data.export import export_d4rl, export_minari
from imitate_data.importers import EnvironmentRefused, make_dataset_env
from imitate_data.registry import parse_name, source_id
from imitate_data.verify import verify, verify_minari_dataset
from test_importers import box, episodes, make_d4rl, write_minari

SIZES = ",".join(f"{k}={v}" for k, v in SMALL.__dict__.items())
COMP = parse_name("hopper-random+expert")


@pytest.fixture
def copy_root(small_dataset, tmp_path, monkeypatch):
    """A private copy of the session's small hopper-random+expert (sources, splits, caches) to damage."""
    root = tmp_path / "minari"
    shutil.copytree(storage.minari_root() / SMALL.namespace, root / SMALL.namespace, symlinks=True)
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return root


def tiny_minari_sources(rng_seed: int = 0, spec: EnvSpec | None = None) -> None:
    """mujoco/hopper/{expert,simple}-v0 in Minari's layout, big enough for SMALL's recipe."""
    rng = np.random.default_rng(rng_seed)
    spec = spec or gym.spec("Hopper-v5")
    write_minari("mujoco/hopper/expert-v0", episodes(rng, 5, 30, 11, 3), box(11), box(3, 1), spec,
                 ref_min_score=-20.0, ref_max_score=3000.0)
    write_minari("mujoco/hopper/simple-v0", episodes(rng, 4, 20, 11, 3, "terminations"), box(11), box(3, 1), spec)


# --- data never runs code ------------------------------------------------------------------------

EVIL_SPECS = {
    "unregistered id": EnvSpec(id="Evil-v0", entry_point="subprocess:run", kwargs={"args": ["touch", "x"]}),
    "entry point of the data": EnvSpec(id="Hopper-v5", entry_point="subprocess:run", kwargs={"args": ["touch", "x"]}),
    "wrapper of the data": EnvSpec(id="Hopper-v5", entry_point="gymnasium.envs.mujoco.hopper_v5:HopperEnv",
                                   additional_wrappers=(WrapperSpec("Run", "subprocess:run", {}),)),
    "file named by kwargs": EnvSpec(id="Hopper-v5", entry_point="gymnasium.envs.mujoco.hopper_v5:HopperEnv",
                                    kwargs={"xml_file": "/etc/passwd"}),
    "kwargs the task does not take": EnvSpec(id="Hopper-v5", entry_point="gymnasium.envs.mujoco.hopper_v5:HopperEnv",
                                             kwargs={"args": ["touch", "x"]}),
    "kwarg of the wrong type": EnvSpec(id="Hopper-v5", entry_point="gymnasium.envs.mujoco.hopper_v5:HopperEnv",
                                       kwargs={"frame_skip": "4; rm -rf /"}),
    "not a MuJoCo or robotics task": EnvSpec(id="CartPole-v1",
                                             entry_point="gymnasium.envs.classic_control.cartpole:CartPoleEnv"),
}


@pytest.mark.parametrize("attack", sorted(EVIL_SPECS))
def test_a_crafted_env_spec_is_refused_and_runs_nothing(attack, fresh_root, tmp_path):
    tiny_minari_sources()
    ds = load_dataset("hopper-random+expert", source="minari", sizes=SMALL, progress=False)
    marker = tmp_path / "ran"
    spec = EVIL_SPECS[attack]
    if "args" in spec.kwargs:  # what subprocess.run would have run
        spec = dataclasses.replace(spec, kwargs={"args": ["touch", str(marker)]})
    evil = dataclasses.replace(ds, metadata={**ds.metadata, "env_spec": spec.to_json()})
    with pytest.raises(EnvironmentRefused, match=rf"Refusing to make environment '{spec.id}'"):
        evil.make_env()
    from agents import train
    with pytest.raises(EnvironmentRefused):  # evaluation makes the environment the same way
        train("bc", evil, steps=1, eval_every=1, eval_episodes=1, progress=False, batch_size=8)
    assert not marker.exists()
    assert ds.make_env().spec.id == "Hopper-v5"  # the recorded, registered task still is made


def test_a_minari_input_naming_code_is_refused_at_import(fresh_root, tmp_path):
    marker = tmp_path / "ran"
    spec = EnvSpec(id="Hopper-v5", entry_point="subprocess:run", kwargs={"args": ["touch", str(marker)]})
    rng = np.random.default_rng(0)
    # No reference scores recorded: the importer must make the environment to measure ref_min_score.
    write_minari("mujoco/hopper/expert-v0", episodes(rng, 5, 30, 11, 3), box(11), box(3, 1), spec)
    write_minari("mujoco/hopper/simple-v0", episodes(rng, 4, 20, 11, 3), box(11), box(3, 1), spec)
    with pytest.raises(EnvironmentRefused, match="entry point 'subprocess:run'"):
        load_dataset("hopper-random+expert", source="minari", sizes=SMALL, progress=False)
    assert not marker.exists()


def test_a_malformed_env_spec_is_a_clear_error():
    with pytest.raises(EnvironmentRefused, match="imitate-x/offline-v0: the recorded env_spec cannot be read"):
        make_dataset_env({"dataset_id": "imitate-x/offline-v0", "env_spec": "{not json"})


# --- export: every format from every source kind ---------------------------------------------------

def _imported(kind: str, tmp_path: Path):
    if kind == "zoo":
        return load_dataset("hopper-random+expert", sizes=SMALL, progress=False)
    if kind == "d4rl":
        make_d4rl(tmp_path / "hopper_expert-v2.hdf5", 11, 3, [30] * 6, ["terminal", "timeout"] * 3)
        make_d4rl(tmp_path / "hopper_random-v2.hdf5", 11, 3, [9] * 5, ["terminal"] * 5, seed=1)
        return load_dataset("hopper-random+expert", source="d4rl", folder=tmp_path, sizes=SMALL, progress=False)
    tiny_minari_sources()
    return load_dataset("hopper-random+expert", source="minari", sizes=SMALL, progress=False)


@pytest.mark.parametrize("kind", ["zoo", "d4rl", "minari"])
def test_every_export_format_from_every_source_kind(kind, copy_root, tmp_path, monkeypatch, capsys):
    ds = _imported(kind, tmp_path)
    paths = export_d4rl(ds, tmp_path / "d4rl")
    with h5py.File(paths[0]) as f:
        np.testing.assert_array_equal(f["actions"][()], ds.offline.actions)
    ids = export_minari(ds, prefix=f"mine/{kind}", root=tmp_path / "exported")
    assert ids == [f"mine/{kind}/offline-v0", f"mine/{kind}/expert-v0"]
    # and through the command line, into the current root (the zoo case failed there in Minari)
    args = ["export", "hopper-random+expert", "--format", "minari", "--sizes", SIZES, "--id", f"cli/{kind}", "--quiet"]
    args += {"zoo": [], "d4rl": ["--source", "d4rl", "--d4rl-dir", str(tmp_path)], "minari": ["--source", "minari"]}[kind]
    assert data_cli(args) == 0, capsys.readouterr().err
    for root, sid, split in [(tmp_path / "exported", ids[0], ds.offline), (storage.minari_root(), f"cli/{kind}/offline-v0", ds.offline)]:
        monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
        exported = minari.load_dataset(sid)
        assert exported.total_steps == len(split)
        assert exported.storage.metadata["ref_max_score"] == ds.ref_max_score
        assert verify_minari_dataset(sid) == []


# --- names that become paths -----------------------------------------------------------------------

@pytest.mark.parametrize("field, value", [("seed", "/../../../x"), ("seed", 1.5), ("seed", None), ("seed", True),
                                          ("offline_steps", float("nan")), ("offline_steps", 1e12),
                                          ("offline_steps", 10**12), ("expert_trajectories", "3"), ("seed", -1)])
def test_sizes_are_integers_in_bounds(field, value):
    with pytest.raises(ValueError, match=f"DatasetSizes.{field} must be"):
        DatasetSizes(**{field: value})


@pytest.mark.parametrize("prefix", ["../../x", "/abs/x", "a/../b", "a//b", "a b", "a/.hidden", "x" * 300])
def test_export_ids_stay_inside_the_root(prefix, copy_root, tmp_path, capsys):
    ds = load_dataset("hopper-random+expert", sizes=SMALL, build=False)
    before = sorted(p for p in tmp_path.rglob("*"))
    with pytest.raises(ValueError, match="Bad dataset id"):
        export_minari(ds, prefix=prefix)
    assert data_cli(["export", "hopper-random+expert", "--format", "minari", "--sizes", SIZES, "--id", prefix]) == 2
    assert "Bad dataset id" in capsys.readouterr().err
    assert sorted(p for p in tmp_path.rglob("*")) == before  # nothing written anywhere


def test_ids_read_from_data_cannot_leave_the_root(copy_root):
    for bad in ("../../etc/passwd-v0", "/etc/x-v0", "a/./b-v0", None):
        with pytest.raises(ValueError):
            storage.dataset_path(bad)
    # A split whose episode links point outside the root is refused, not followed.
    offline = storage.dataset_path(COMP.split_id("offline", SMALL)) / "data" / "main_data.hdf5"
    outside = copy_root.parent / "elsewhere.hdf5"
    with h5py.File(outside, "w") as f:
        f.create_group("episode_0")
    with h5py.File(offline, "r+") as f:
        del f["episode_0"]
        f["episode_0"] = h5py.ExternalLink(os.path.relpath(outside, offline.parent), "/episode_0")
    with storage.episode_groups(COMP.split_id("offline", SMALL)) as groups:
        with pytest.raises(DatasetError, match="outside the Minari root"):
            groups[0]


def test_relative_and_empty_minari_root(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MINARI_DATASETS_PATH", "rel-root")
    assert storage.minari_root() == tmp_path / "rel-root"
    ds = load_dataset("hopper-random+expert", sizes=SMALL, progress=False)  # builds from nothing here
    assert (tmp_path / "rel-root" / SMALL.namespace / "hopper" / "random-v0" / "data" / "main_data.hdf5").is_file()
    assert ds.minari_datasets()["offline"].total_steps == len(ds.offline)
    monkeypatch.chdir(tmp_path.parent)  # a relative root keeps the meaning it had when first seen
    assert storage.minari_root() == tmp_path / "rel-root"
    assert verify("hopper-random+expert", SMALL, progress=False) == []
    # An empty value means Minari's default under the home folder (a fake one here).
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.setenv("MINARI_DATASETS_PATH", "")
    assert storage.minari_root() == tmp_path / "home" / ".minari" / "datasets"
    with storage.minari_env():
        assert minari.list_local_datasets() == {}


# --- the transition cache is checked where it is used --------------------------------------------

def _cache(split: str = "offline") -> Path:
    return storage.dataset_path(COMP.split_id(split, SMALL)) / storage.CACHE_DIR


def _flip(path: Path, offset: int) -> None:
    with open(path, "r+b") as f:
        f.seek(offset)
        byte = f.read(1)
        f.seek(offset)
        f.write(bytes([byte[0] ^ 0x10]))


@pytest.mark.parametrize("damage", ["transitions data", "is_expert data", "header edited", "header broken"])
def test_a_damaged_cache_is_caught_on_load_and_rebuilt(damage, copy_root, small_dataset):
    path = _cache() / ("is_expert.npy" if damage == "is_expert data" else "transitions.npy")
    if damage.endswith("data"):
        _flip(path, path.stat().st_size - 7)
    else:
        raw = path.read_bytes()
        n = len(small_dataset.offline)
        head = raw[:128].replace(f"({n}, ".encode(), f"({n - 1}, ".encode()) if damage == "header edited" \
            else raw[:128].replace(b"False", b"Fa(((")  # np.load raised a raw tokenize.TokenError here
        assert len(head) == 128 and head != raw[:128]
        path.write_bytes(head + raw[128:])
    with pytest.raises(DatasetError, match=rf"{path.name} does not match its sha256.*imitate-data build hopper-random"):
        load_dataset("hopper-random+expert", sizes=SMALL, build=False)
    ds = load_dataset("hopper-random+expert", sizes=SMALL, progress=False)  # build=True remakes it
    np.testing.assert_array_equal(ds.offline.observations, small_dataset.offline.observations)
    np.testing.assert_array_equal(ds.offline.is_expert, small_dataset.offline.is_expert)


def test_a_verified_cache_is_not_hashed_again_until_it_changes(copy_root, monkeypatch):
    load_dataset("hopper-random+expert", sizes=SMALL, build=False)  # the copy: new inodes, so hashed once
    assert (_cache() / storage.STAMP_FILE).is_file()
    hashed = []
    real = storage.sha256_file
    monkeypatch.setattr(storage, "sha256_file", lambda p: hashed.append(Path(p).name) or real(p))
    storage._VERIFIED.clear()  # as a new process: only the stamp on disk
    load_dataset("hopper-random+expert", sizes=SMALL, build=False)
    assert hashed == []
    # A write that restores the mtime by hand still changes the ctime: the next load hashes again.
    path = _cache() / "terminals.npy"
    stat = path.stat()
    _flip(path, stat.st_size - 1)
    os.utime(path, ns=(stat.st_atime_ns, stat.st_mtime_ns))
    with pytest.raises(DatasetError, match="terminals.npy does not match its sha256"):
        load_dataset("hopper-random+expert", sizes=SMALL, build=False)
    assert "terminals.npy" in hashed


def test_the_minari_files_are_verified_when_the_cache_is_rebuilt(copy_root):
    sid = source_id("hopper", "random", SMALL)
    with h5py.File(storage.dataset_path(sid) / "data" / "main_data.hdf5", "r+") as f:
        f["episode_3/rewards"][0] += 1.0
    shutil.rmtree(_cache())
    with pytest.raises(DatasetError, match=r"episode \d+ does not match its sha256.*imitate-data verify"):
        load_dataset("hopper-random+expert", sizes=SMALL, progress=False)


def test_stale_staging_folders_of_caches_and_datasets_are_cleared(copy_root):
    stale = [_cache().parent / ".tmp-transitions-123-dead", _cache().parent.parent / ".tmp-offline-v0-9-dead"]
    for folder in stale:
        (folder / "data").mkdir(parents=True)
    shutil.rmtree(_cache("expert"))  # something to build, so that the build takes the task's lock
    load_dataset("hopper-random+expert", sizes=SMALL, progress=False)
    assert not any(folder.exists() for folder in stale)


# --- metadata that decides results is checksummed and validated ----------------------------------

def _edit_metadata(sid: str, keep_checksum: bool = True, **changes) -> None:
    path = storage.dataset_path(sid) / "data" / "metadata.json"
    meta = json.loads(path.read_text())
    for key, value in changes.items():
        if value is None:
            del meta[key]
        else:
            meta[key] = value
    if not keep_checksum:  # as a dataset written before metadata_sha256 existed
        del meta["metadata_sha256"]
    path.write_text(json.dumps(meta))


def test_edited_reference_scores_are_caught_by_load_and_verify(copy_root, small_dataset, capsys):
    split = COMP.split_id("offline", SMALL)
    _edit_metadata(split, ref_max_score=small_dataset.ref_max_score * 2)
    with pytest.raises(DatasetError, match="metadata.json was edited or damaged"):
        load_dataset("hopper-random+expert", sizes=SMALL, build=False)
    assert any("edited or damaged" in p for p in verify("hopper-random+expert", SMALL, progress=False))
    assert data_cli(["verify", "hopper-random+expert", "--sizes", SIZES, "--quiet"]) == 1
    out = capsys.readouterr().out
    assert "Repair with: `imitate-data build hopper-random+expert --sizes" in out and "--force" not in out
    assert data_cli(["build", "hopper-random+expert", "--sizes", SIZES, "--quiet"]) == 0  # that repairs it
    assert load_dataset("hopper-random+expert", sizes=SMALL, build=False).ref_max_score == small_dataset.ref_max_score
    # In a source (the authority) only re-recording repairs it.
    _edit_metadata(source_id("hopper", "expert", SMALL), ref_min_score=-1e9)
    with pytest.raises(DatasetError, match="edited or damaged.*--force"):
        load_dataset("hopper-random+expert", sizes=SMALL, progress=False)
    assert data_cli(["verify", "hopper-random+expert", "--sizes", SIZES, "--quiet"]) == 1
    assert "Repair with: `imitate-data build hopper-random+expert --force --sizes" in capsys.readouterr().out


@pytest.mark.parametrize("change, message", [
    ({"ref_max_score": "same"}, "must exceed ref_min_score"),
    ({"ref_min_score": None}, "has no ref_min_score"),
    ({"ref_max_score": float("inf")}, "not a finite number"),
    ({"ref_max_score": "high"}, "not a finite number"),
])
def test_scores_are_validated_also_without_a_checksum(change, message, copy_root, small_dataset):
    """Datasets written before metadata_sha256 existed: the scores themselves are checked."""
    if change.get("ref_max_score") == "same":
        change = {"ref_max_score": small_dataset.ref_min_score}
    for sid in [source_id("hopper", lvl, SMALL) for lvl in ("random", "expert")] + list(small_dataset.minari_ids.values()):
        _edit_metadata(sid, keep_checksum=False, **change)
    with pytest.raises(DatasetError, match=message):
        load_dataset("hopper-random+expert", sizes=SMALL, build=False)
    broken = dataclasses.replace(small_dataset, metadata={**small_dataset.metadata, **{k: v for k, v in change.items()
                                                                                        if v is not None}})
    if change.get("ref_min_score", 0) is None:
        broken.metadata.pop("ref_min_score")
    with pytest.raises(DatasetError, match=message):
        broken.normalize_score(100.0)


def test_a_split_whose_scores_differ_from_its_source_is_composed_again(copy_root, small_dataset):
    split = COMP.split_id("expert", SMALL)
    _edit_metadata(split, keep_checksum=False, ref_max_score=small_dataset.ref_max_score + 1)
    ds = load_dataset("hopper-random+expert", sizes=SMALL, progress=False)
    assert storage.read_metadata(split)["ref_max_score"] == small_dataset.ref_max_score == ds.ref_max_score
    assert "metadata_sha256" in storage.read_metadata(split)


@pytest.mark.parametrize("garbage", ["{broken", "[]", "{}", '{"content_sha256": 3, "total_steps": 1, "total_episodes": 1}'])
def test_one_corrupt_metadata_json_does_not_stop_list_or_info(garbage, copy_root, capsys):
    path = storage.dataset_path(source_id("hopper", "expert", SMALL)) / "data" / "metadata.json"
    path.write_text(garbage)
    assert data_cli(["list", "--sizes", SIZES]) == 1
    out, err = capsys.readouterr()
    lines = out.strip().splitlines()
    assert len(lines) == 12 and sum("broken" in line for line in lines) == 3  # the hopper compositions
    assert all("not built" in line for line in lines if not line.startswith("hopper"))
    assert str(path) in err
    assert data_cli(["info", "hopper-random+expert", "--sizes", SIZES]) == 2
    assert str(path) in capsys.readouterr().err
    assert data_cli(["info", "walker2d-random+expert", "--sizes", SIZES]) == 0
    problems = verify("hopper-random+expert", SMALL, progress=False)
    assert any(str(path) in p for p in problems)
