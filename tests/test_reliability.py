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
