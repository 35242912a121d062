"""Attacks of a hostile or careless user, on tiny sizes: every bad input a clear error, every
corruption caught where it is used, data never runs code (docs/guarantees.md). One section per class."""
from __future__ import annotations

import dataclasses
import json
import os
import shutil
import tempfile
import typing
from pathlib import Path

import gymnasium as gym
import h5py
import minari
import numpy as np
import pytest
from gymnasium.envs.registration import EnvSpec, WrapperSpec

from helpers import SMALL, box, episodes, make_d4rl, write_minari
from imitate_data import DatasetError, DatasetSizes, load_dataset, storage, transition_cache
from imitate_data.cli import main as data_cli
from imitate_data.export import export_d4rl, export_minari
from imitate_data.envs import EnvironmentRefused, make_dataset_env
from imitate_data.registry import parse_name, source_id
from imitate_data.verify import verify, verify_minari_dataset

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


CRAFTED_SPECS = {
    "unknown environment": EnvSpec(id="Evil-v0", entry_point="gymnasium.envs.mujoco.hopper_v5:HopperEnv"),
    "xml_file": EnvSpec(id="Hopper-v5", entry_point="gymnasium.envs.mujoco.hopper_v5:HopperEnv",
                        kwargs={"xml_file": "/etc/passwd"}),
    "another task's environment": gym.spec("Walker2d-v5"),
}


@pytest.mark.parametrize("attack", sorted(CRAFTED_SPECS))
def test_a_crafted_minari_env_spec_is_refused_at_import(attack, fresh_root):
    """Reference scores recorded, so the import itself makes no environment: the spec is checked
    as the data enters, not at the first evaluation."""
    tiny_minari_sources(spec=CRAFTED_SPECS[attack])
    with pytest.raises(EnvironmentRefused, match=r"mujoco/hopper/(expert|simple)-v0: "):
        load_dataset("hopper-random+expert", source="minari", sizes=SMALL, progress=False)
    assert not list(fresh_root.glob("imitate-minari*/**/metadata.json"))


@pytest.mark.parametrize("attack", sorted(CRAFTED_SPECS))
def test_verify_refuses_a_crafted_env_spec_of_an_import(attack, fresh_root, capsys):
    """An import whose recorded spec was changed afterwards, its metadata checksum taken again."""
    tiny_minari_sources()
    ds = load_dataset("hopper-random+expert", source="minari", sizes=SMALL, progress=False)
    path = storage.dataset_path(ds.minari_ids["offline"]) / "data" / "metadata.json"
    meta = json.loads(path.read_text())
    meta["env_spec"] = CRAFTED_SPECS[attack].to_json()
    meta["metadata_sha256"] = storage.metadata_digest(meta)
    path.write_text(json.dumps(meta))
    problems = verify("hopper-random+expert", SMALL, progress=False, source="minari")
    assert any(p.startswith(f"{ds.minari_ids['offline']}: ") and "environment" in p for p in problems), problems
    assert data_cli(["verify", "hopper-random+expert", "--source", "minari", "--sizes", SIZES, "--quiet"]) == 1
    follow(capsys.readouterr().out.split("Repair with: ")[1], capsys)  # the split is composed again
    assert verify("hopper-random+expert", SMALL, progress=False, source="minari") == []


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


def test_a_minari_export_copies_every_episode_and_refuses_a_damaged_one(copy_root, small_dataset, tmp_path):
    """Episodes are copied whole (arrays, infos, attributes; ids renumbered), each checked against
    its sha256 first: damaged data is refused, not exported under a new digest."""
    ids = export_minari(small_dataset, prefix="mine/copy", root=tmp_path / "exported")
    for split, sid in small_dataset.minari_ids.items():
        exported = ids[list(small_dataset.minari_ids).index(split)]
        with storage.episode_groups(sid) as mine, storage.episode_groups(exported, tmp_path / "exported") as theirs:
            assert len(mine) == len(theirs)
            for i in range(len(mine)):
                assert theirs[i].attrs["id"] == i and "infos" in theirs[i]
                for key in ("source", "seed", "sha256", "total_steps"):
                    assert theirs[i].attrs[key] == mine[i].attrs[key]
                for key, array in storage.read_episode(mine[i]).items():
                    np.testing.assert_array_equal(storage.read_episode(theirs[i])[key], array)
        assert (storage.read_metadata(exported, tmp_path / "exported")["content_sha256"]
                == storage.read_metadata(sid)["content_sha256"])
    with h5py.File(storage.dataset_path(source_id("hopper", "random", SMALL)) / "data" / "main_data.hdf5", "r+") as f:
        f["episode_3/actions"][0] += 0.5
    with pytest.raises(DatasetError, match=r"episode \d+ does not match its sha256.*is not copied.*`imitate-data "
                                           r"verify hopper-random\+expert --sizes"):
        export_minari(small_dataset, prefix="mine/damaged", root=tmp_path / "exported")
    assert not list((tmp_path / "exported" / "mine").glob("damaged/**/*.hdf5"))  # nothing written, not even staged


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
    return storage.dataset_path(COMP.split_id(split, SMALL)) / transition_cache.CACHE_DIR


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
    assert (_cache() / transition_cache.STAMP_FILE).is_file()
    hashed = []
    real = transition_cache.sha256_file
    monkeypatch.setattr(transition_cache, "sha256_file", lambda p: hashed.append(Path(p).name) or real(p))
    transition_cache._VERIFIED.clear()  # as a new process: only the stamp on disk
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
    assert "Repair with: `imitate-data build hopper-random+expert --force" in follow(err, capsys)  # its verify
    assert data_cli(["info", "hopper-random+expert", "--sizes", SIZES]) == 2
    assert str(path) in capsys.readouterr().err
    assert data_cli(["info", "walker2d-random+expert", "--sizes", SIZES]) == 0
    problems = verify("hopper-random+expert", SMALL, progress=False)
    assert any(str(path) in p for p in problems)
    assert data_cli(["verify", "hopper-random+expert", "--sizes", SIZES, "--quiet"]) == 1
    assert "Repair with: `imitate-data build hopper-random+expert --force" in capsys.readouterr().out


# --- checkpoints refuse what is not theirs -------------------------------------------------------

RUN = dict(steps=20, eval_every=10, eval_episodes=1, progress=False, batch_size=16)


@pytest.fixture
def run_dir(small_dataset, tmp_path):
    from agents import train

    out = tmp_path / "run"
    history = train("bc", small_dataset, out_dir=out, **{**RUN, "steps": 10})
    return out, history


@pytest.mark.parametrize("where", [0.3, 0.5, 0.7, 0.9])
def test_a_bit_flipped_checkpoint_is_refused(where, run_dir, small_dataset):
    from agents import train
    from agents.checkpoint import CheckpointError

    out, _ = run_dir
    path = out / "checkpoint.pt"
    _flip(path, int(path.stat().st_size * where))
    with pytest.raises(CheckpointError, match=rf"{path} is damaged"):
        train("bc", small_dataset, out_dir=out, resume=True, **RUN)


def test_altered_weights_with_valid_crcs_are_refused(run_dir, small_dataset):
    import torch

    from agents import train
    from agents.checkpoint import CheckpointError

    out, _ = run_dir
    state = torch.load(out / "checkpoint.pt", weights_only=True)
    next(iter(state["algorithm"]["policy"].values())).add_(1e-3)  # a careful edit: the zip is rewritten whole
    torch.save(state, out / "checkpoint.pt")
    with pytest.raises(CheckpointError, match="do not match the sha256 it was saved with"):
        train("bc", small_dataset, out_dir=out, resume=True, **RUN)


@pytest.mark.parametrize("damage", ["empty", "truncated", "not a zip"])
def test_a_truncated_or_empty_checkpoint_names_the_file(damage, run_dir, small_dataset):
    from agents import train
    from agents.checkpoint import CheckpointError

    out, _ = run_dir
    path = out / "checkpoint.pt"
    raw = path.read_bytes()
    path.write_bytes({"empty": b"", "truncated": raw[: len(raw) // 2], "not a zip": b"PK" + raw[2:][::-1]}[damage])
    with pytest.raises(CheckpointError, match=rf"{path} is damaged.*--overwrite"):
        train("bc", small_dataset, out_dir=out, resume=True, **RUN)


def test_resume_refuses_another_dataset_or_sizes(run_dir, small_dataset):
    from agents import train
    from agents.checkpoint import CheckpointError

    out, _ = run_dir
    other_sizes = dataclasses.replace(small_dataset, sizes=DatasetSizes(**{**SMALL.__dict__, "seed": 1}))
    other_data = dataclasses.replace(small_dataset, name="hopper-medium+expert",
                                     metadata={**small_dataset.metadata, "content_sha256": "0" * 64})
    for other, what in ((other_sizes, "sizes"), (other_data, "content_sha256")):
        with pytest.raises(CheckpointError, match=rf"was trained on hopper-random\+expert .*{what}=.*not resuming"):
            train("bc", other, out_dir=out, resume=True, **RUN)
    history = train("bc", small_dataset, out_dir=out, resume=True, **RUN)  # its own data still resumes
    assert [row["step"] for row in history] == [10, 20]


def test_an_earlier_run_is_not_overwritten_without_the_flag(run_dir, small_dataset, capsys):
    from agents import train
    from agents.checkpoint import CheckpointError
    from agents.cli import main as train_cli

    out, first = run_dir
    before = (out / "checkpoint.pt").read_bytes()
    with pytest.raises(CheckpointError, match="already holds a run.*--resume.*--overwrite"):
        train("bc", small_dataset, out_dir=out, **RUN)
    assert (out / "checkpoint.pt").read_bytes() == before
    assert train_cli(["bc", "--steps", "10", "--eval-every", "10", "--eval-episodes", "1", "--sizes", SIZES,
                      "--out", str(out), "--set", "batch_size=16"]) == 2
    assert "already holds a run" in capsys.readouterr().err
    again = train("bc", small_dataset, out_dir=out, overwrite=True, **{**RUN, "steps": 10})
    assert again == first  # replaced by an identical run (same seed, same curve)


def test_interrupted_writes_leave_no_temporary_files_after_the_next_start(run_dir, small_dataset):
    from agents import train

    out, _ = run_dir
    stale = [out / ".checkpoint.pt.x1y2.tmp", out / "log.csv.tmp", out / "curve.tmp.png"]
    for path in stale:
        path.write_bytes(b"half")
    train("bc", small_dataset, out_dir=out, resume=True, **RUN)
    assert not any(path.exists() for path in stale)


@pytest.mark.parametrize("removed", [("sha256", "dataset", "format"), ("dataset",), ("name",),
                                     ("dataset/content_sha256",), ("dataset/sizes",)])
def test_a_checkpoint_without_its_identity_is_refused(removed, run_dir, small_dataset):
    """Fields removed (and the sha256 taken again, as an editor would): nothing says what it was
    trained on any more, so it is refused, never resumed with a warning on other data."""
    import torch

    from agents import train
    from agents.checkpoint import CheckpointError, state_digest

    out, _ = run_dir
    state = torch.load(out / "checkpoint.pt", weights_only=True)
    for key in removed:
        parent, _, child = key.partition("/")
        del (state[parent] if child else state)[child or parent]
    if "sha256" in state:
        state["sha256"] = state_digest(state)
    torch.save(state, out / "checkpoint.pt")
    other = dataclasses.replace(small_dataset, name="hopper-medium+expert",
                                metadata={**small_dataset.metadata, "content_sha256": "0" * 64})
    with pytest.raises(CheckpointError, match=rf"{out / 'checkpoint.pt'} (lacks|records its dataset).*not resumed"
                                              r".*--overwrite"):
        train("bc", other, out_dir=out, resume=True, **RUN)


def test_a_checkpoint_holding_a_pickle_is_refused_without_torch_s_advice(run_dir, small_dataset, tmp_path):
    import torch

    from agents import train
    from agents.checkpoint import CheckpointError

    out, _ = run_dir
    marker = tmp_path / "ran"
    torch.save({"algorithm": _PickleRunning(marker)}, out / "checkpoint.pt")  # a valid zip; its pickle runs a command
    with pytest.raises(CheckpointError) as caught:
        train("bc", small_dataset, out_dir=out, resume=True, **RUN)
    assert str(out / "checkpoint.pt") in str(caught.value) and "nothing in it was run" in str(caught.value)
    assert "weights_only" not in str(caught.value) and not marker.exists()


class _PickleRunning:
    """Unpickled by a full ``torch.load``, it would create ``marker``: what a hostile file does."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def test_a_second_run_into_a_held_out_is_refused_and_a_killed_run_s_lock_does_not_block(small_dataset, tmp_path,
                                                                                         capsys):
    """Two imitate-train into one --out: the second is refused while the first trains (with
    --resume or --overwrite too) and the first goes on undisturbed; once the first is killed
    (kill -9: its lock file stays), the folder is free again."""
    import signal
    import subprocess
    import sys
    import time

    from agents.checkpoint import LOCK
    from agents.cli import main as train_cli

    out = tmp_path / "run"
    args = ["bc", "--sizes", SIZES, "--eval-every", "10", "--eval-episodes", "1", "--set", "batch_size=16"]
    first = subprocess.Popen([sys.executable, "-m", "agents.cli", *args, "--steps", "1000000", "--out", str(out)],
                             stderr=subprocess.DEVNULL, env={**os.environ, "PYTHONPATH": str(Path(__file__).parents[1])})
    try:
        deadline = time.monotonic() + 120
        while not (out / "checkpoint.pt").exists():  # it holds the folder and has written a checkpoint
            assert first.poll() is None and time.monotonic() < deadline, "the first run did not start"
            time.sleep(0.1)
        for extra in ([], ["--resume"], ["--overwrite"]):
            assert train_cli([*args, "--steps", "10", "--out", str(out), *extra]) == 2
            err = capsys.readouterr().err
            assert f"{out} is in use by pid {first.pid} on " in err and "another --out" in err, err
        assert first.poll() is None  # still training
    finally:
        first.send_signal(signal.SIGKILL)
        first.wait()
    assert (out / LOCK).exists()
    assert train_cli([*args, "--steps", "10", "--out", str(out), "--overwrite"]) == 0


@pytest.mark.parametrize("make", ["file", "unwritable"])
def test_an_out_that_is_a_file_or_unwritable_is_refused_before_training(make, small_dataset, tmp_path, monkeypatch):
    import errno as errno_

    from agents import train

    out = tmp_path / "out"
    if make == "file":
        out.write_text("not a folder")
        match = f"{out} is a file, not a folder"
    else:
        real = tempfile.mkstemp

        def denied(*args, **kwargs):  # as a folder without write permission (tests may run as root)
            if str(kwargs.get("dir", "")).startswith(str(out)):
                raise PermissionError(errno_.EACCES, "Permission denied", str(out))
            return real(*args, **kwargs)

        monkeypatch.setattr(tempfile, "mkstemp", denied)
        match = f"Cannot write the run folder \\(--out\\) {out}: it needs write access"
    with pytest.raises(DatasetError, match=match):
        train("bc", small_dataset, out_dir=out, **RUN)


# --- options of every algorithm: types from the annotations, ranges next to the fields ------------

@pytest.mark.parametrize("name, options, message", [
    ("recoil-eq15", {"standardize": "no"}, "recoil-eq15: standardize must be True or False; got 'no'"),
    ("bc", {"lr": 1e400}, "bc: lr must be a finite number; got inf"),
    ("recoil-eq15", {"hidden": 0}, "recoil-eq15: hidden must be >= 1"),
    ("recoil-eq15", {"beta": 2}, "recoil-eq15: beta must be > 0 and < 1; got 2"),
    ("recoil-eq15", {"beta": 0}, "recoil-eq15: beta must be > 0 and < 1; got 0"),
    ("bc", {"lr": "abc"}, "bc: lr must be a finite number; got 'abc'"),
    ("bc", {"batch_size": 0}, "bc: batch_size must be >= 1"),
    ("bc", {"batch_size": -1}, "bc: batch_size must be >= 1"),
    ("bc", {"batch_size": 1.5}, "bc: batch_size must be an integer; got 1.5"),
    ("smodice", {"gamma": 1.0}, "smodice: gamma must be >= 0 and < 1"),
    ("rce", {"policy_freq": 0}, "rce: policy_freq must be >= 1"),
    ("iqlearn", {"value_term": "vo"}, "iqlearn: value_term must be one of v0, value_expert, value"),
    ("recoil", {"tau": float("nan")}, "recoil: tau must be a finite number"),
    ("recoil", {"temperature": 0}, "recoil: temperature must be > 0"),
    ("oril", {"disc_steps": True}, "oril: disc_steps must be an integer; got True"),
    ("recoil", {"awr_max_weight": -1.0}, "recoil: awr_max_weight must be > 0; got -1.0"),
    ("smodice", {"grad_penalty": -10.0}, "smodice: grad_penalty must be >= 0; got -10.0"),
])
def test_bad_options_are_clear_errors_before_anything_runs(name, options, message, small_dataset):
    from agents import train

    with pytest.raises(ValueError, match=message.replace("(", r"\(")):
        train(name, small_dataset, **RUN | options)


@pytest.mark.parametrize("argument, value", [("eval_episodes", 0), ("eval_every", 0), ("steps", 1.5),
                                             ("steps", 10**12), ("seed", "1")])
def test_bad_loop_arguments_are_clear_errors(argument, value, small_dataset):
    from agents import train

    with pytest.raises(ValueError, match=f"{argument} must be"):
        train("bc", small_dataset, **{**RUN, argument: value})


def test_bad_options_on_the_command_line(capsys):
    from agents.cli import main as train_cli

    for item, message in (("standardize=no", "standardize must be True or False; got 'no'"),
                          ("lr=1e400", "lr must be a finite number; got inf"), ("lr=abc", "got 'abc'")):
        assert train_cli(["bc", "--steps", "1", "--sizes", SIZES, "--set", item]) == 2
        assert message in capsys.readouterr().err
    assert train_cli(["bc", "--steps", "1", "--sizes", SIZES, "--eval-episodes", "0"]) == 2
    assert "eval_episodes must be >= 1" in capsys.readouterr().err


def test_every_numeric_option_declares_its_range():
    """A number taken without a range (a negative batch size, a zero temperature) fails far from
    the cause, or not at all: every int/float field is an ``option``, unbounded only on purpose."""
    from agents import ALGORITHMS
    from agents.options import _kinds  # how check_options reads an annotation, Unions included

    undeclared = []
    for name, cls in ALGORITHMS.items():
        hints = typing.get_type_hints(cls.Config)
        for field in dataclasses.fields(cls.Config):
            if _kinds(hints[field.name])[0] & {int, float} and "check" not in field.metadata:
                undeclared.append(f"{name}.{field.name}")
    assert undeclared == []


def test_every_default_config_passes_its_own_checks():
    from agents import ALGORITHMS
    from agents.loop import make_config

    for cls in ALGORITHMS.values():
        default = make_config(cls, {})
        assert make_config(cls, dataclasses.asdict(default)) == default


# --- API inputs ------------------------------------------------------------------------------------

@pytest.mark.parametrize("call, message", [
    (lambda: load_dataset(None), "dataset name must be a string"),
    (lambda: load_dataset(3), "dataset name must be a string"),
    (lambda: load_dataset("hopper-random+expert", sizes="small"), "sizes must be a DatasetSizes"),
    (lambda: load_dataset("hopper-random+expert", sizes={"offline_steps": 5}), "sizes must be a DatasetSizes"),
    (lambda: load_dataset("hopper-random+expert", source=None), "source must be"),
    (lambda: load_dataset("hopper-random+expert", source="d4rl", files={"random": None}), "files must map"),
    (lambda: DatasetSizes(offline_steps=5000.0), "must be an integer"),
    (lambda: DatasetSizes.parse("offline_steps=99999999999"), r"must be in \[1, 10000000\]"),
])
def test_api_inputs_of_the_wrong_kind_are_clear_errors(call, message, fresh_root):
    with pytest.raises(ValueError, match=message):
        call()
    assert not fresh_root.exists() or not any(fresh_root.rglob("*"))  # nothing was written


def _exit_code(main, argv: list[str]) -> int:
    """``main(argv)``'s exit code, also where argparse itself exits (its errors raise SystemExit)."""
    try:
        return main(argv)
    except SystemExit as e:
        return e.code


@pytest.mark.parametrize("command, argv, message", [
    ("data", ["build", "hopper-random+expert", "--sizes", "offline_steps=3000,offline_steps=4000"],
     "offline_steps is given twice (3000 and 4000)"),
    ("data", ["build", "hopper-random+expert", "--source", "d4rl", "--file", "random=a.hdf5", "--file",
              "random=b.hdf5", "--file", "expert=c.hdf5"], "random is given twice (a.hdf5 and b.hdf5)"),
    ("data", ["build", "hopper-random+expert", "--jobs", "1", "--jobs", "2"], "--jobs: given twice (1, then 2)"),
    ("data", ["export", "hopper-random+expert", "--format", "d4rl", "--format", "minari"], "--format: given twice"),
    ("data", ["export", "hopper-random+expert", "--format", "d4rl", "--id", "mine/x"], "--id names Minari datasets"),
    ("train", ["bc", "--set", "lr=1e-3", "--set", "lr=1e-4"], "lr is given twice (0.001 and '1e-4')"),
    ("train", ["bc", "--steps", "10", "--steps=20"], "--steps: given twice (10, then 20)"),
    ("train", ["bc", "--resume", "--overwrite", "--out", "OUT"], "resume and overwrite contradict each other"),
    ("sweep", ["run", "--algorithms", "bc", "--steps", "10", "--steps", "20"], "--steps: given twice"),
    ("sweep", ["run", "--algorithms", "bc", "--steps", "10", "--set", "lr=1", "--set", "lr=2"], "lr is given twice"),
    ("sweep", ["status", "--precision", "bf16"], "--precision names the runs of --seeds and --steps"),
])
def test_options_that_contradict_themselves_are_errors(command, argv, message, fresh_root, tmp_path, capsys):
    """A repeated key or option would be taken by its last value without a word (which one was
    meant cannot be known); each is refused before anything is read or written."""
    from agents.cli import main as train_cli
    from agents.campaign.cli import main as sweep_cli

    if command == "sweep" and argv[0] == "run":
        pytest.importorskip("ray")  # without it, run stops first at the missing extra
    argv = [str(tmp_path / "out") if a == "OUT" else a for a in argv] + (["--sizes", SIZES] if command == "train" else [])
    main = {"data": data_cli, "train": train_cli, "sweep": sweep_cli}[command]
    assert _exit_code(main, argv) == 2
    assert message in capsys.readouterr().err
    assert not fresh_root.exists() or not any(fresh_root.rglob("*.hdf5"))


# --- resources: read-only root, full disk, foreign actions, umask ----------------------------------

def test_a_read_only_root_is_a_clear_error(fresh_root, monkeypatch):
    import errno as errno_

    fresh_root.mkdir()
    if os.geteuid() != 0:
        fresh_root.chmod(0o555)
    else:  # root ignores permissions: the file system says read-only instead
        real = Path.mkdir

        def read_only(self, *args, **kwargs):
            if str(self).startswith(str(fresh_root)):
                raise OSError(errno_.EROFS, "Read-only file system", str(self))
            return real(self, *args, **kwargs)

        monkeypatch.setattr(Path, "mkdir", read_only)
    try:
        with pytest.raises(DatasetError, match=rf"Cannot write the lock of {fresh_root}.*needs write access.*"
                                               r"Point MINARI_DATASETS_PATH at a writable folder"):
            load_dataset("hopper-random+expert", sizes=SMALL, progress=False)
    finally:
        fresh_root.chmod(0o755)


def test_options_that_multiply_processes_are_bounded_by_the_cores(fresh_root, capsys):
    from agents.cli import main as train_cli
    from imitate_data import build_dataset
    from imitate_data.files import machine_cores

    too_many = machine_cores() + 1
    assert data_cli(["build", "hopper-random+expert", "--sizes", SIZES, "--jobs", "100000", "--quiet"]) == 2
    assert f"jobs must be a whole number of processes from 1 to {machine_cores()}" in capsys.readouterr().err
    with pytest.raises(ValueError, match=f"from 1 to {machine_cores()}.*not {too_many}"):
        build_dataset("hopper-random+expert", sizes=SMALL, jobs=too_many)
    assert not fresh_root.exists() or not any(fresh_root.rglob("*.hdf5"))  # nothing recorded, no process started
    assert _exit_code(train_cli, ["bc", "--sizes", SIZES, "--threads", str(too_many)]) == 2
    assert f"--threads must be in [1, {machine_cores()}]" in capsys.readouterr().err


def test_an_update_that_asks_for_more_memory_than_there_is_names_the_options(small_dataset, monkeypatch, tmp_path,
                                                                             capsys):
    """A batch size and width the ranges allow can still ask for more than the machine has: the
    allocator's failure (a real one: 1 PiB) becomes an error naming the options and the memory asked."""
    import torch

    from agents import ALGORITHMS, train
    from agents.cli import main as train_cli
    from agents.loop import OutOfMemory

    monkeypatch.setattr(ALGORITHMS["bc"], "update", lambda self, batch: torch.empty(1 << 50, dtype=torch.uint8))
    with pytest.raises(OutOfMemory, match=r"bc: an update asked for 1.0 PiB at once, more than fits \(.* available "
                                          r"here\).*batch_size=16, hidden=256"):
        train("bc", small_dataset, **RUN)
    assert train_cli(["bc", "--sizes", SIZES, "--steps", "5", "--set", "batch_size=16", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "imitate-train: error: bc: an update asked for 1.0 PiB" in err and "Traceback" not in err


def test_a_cache_larger_than_the_memory_is_refused_before_it_is_made(copy_root, monkeypatch):
    shutil.rmtree(_cache())
    monkeypatch.setattr(transition_cache, "available_memory", lambda: 1 << 10)
    with pytest.raises(DatasetError, match=r"needs about [\d.]+ KiB for \d+ transitions, but 1.0 KiB are available.*"
                                           r"--sizes offline_steps"):
        load_dataset("hopper-random+expert", sizes=SMALL, progress=False)
    assert not _cache().exists()


def test_a_build_without_the_disk_it_needs_stops_before_recording(fresh_root, monkeypatch):
    import collections

    usage = collections.namedtuple("usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda path: usage(10**9, 10**9 - 1000, 1000))
    with pytest.raises(DatasetError, match=r"has 0.0 MB free, but this needs about [\d.]+ MB.*MINARI_DATASETS_PATH"):
        load_dataset("hopper-random+expert", sizes=SMALL, progress=False)
    assert not list(fresh_root.rglob("metadata.json"))


def test_a_full_disk_during_a_write_names_the_path(copy_root, monkeypatch):
    import errno as errno_

    def full(*args, **kwargs):
        raise OSError(errno_.ENOSPC, "No space left on device", str(args[0]))

    shutil.rmtree(_cache())
    monkeypatch.setattr(np, "save", full)
    with pytest.raises(DatasetError, match=r"Cannot write the transition cache .*: it needs free space on that disk"):
        load_dataset("hopper-random+expert", sizes=SMALL, progress=False)


def test_d4rl_actions_outside_the_action_space_are_refused_at_import(fresh_root, tmp_path):
    make_d4rl(tmp_path / "hopper_expert-v2.hdf5", 11, 3, [30] * 6, ["terminal", "timeout"] * 3)
    make_d4rl(tmp_path / "hopper_random-v2.hdf5", 11, 3, [9] * 5, ["terminal"] * 5, seed=1)
    with h5py.File(tmp_path / "hopper_random-v2.hdf5", "r+") as f:
        f["actions"][7, 2] = 1.5
    with pytest.raises(DatasetError, match=r"hopper_random-v2.hdf5: 'actions' row 7 column 2 is 1.5, outside "
                                           r"Hopper-v5's action space \[-1.0, 1.0\]"):
        load_dataset("hopper-random+expert", source="d4rl", folder=tmp_path, sizes=SMALL, progress=False)
    assert not list(fresh_root.rglob("metadata.json"))


@pytest.mark.parametrize("umask", [0o022, 0o077, 0o002])
def test_exported_files_and_checkpoints_respect_the_umask(umask, copy_root, small_dataset, tmp_path):
    from agents import train

    old = os.umask(umask)
    try:
        paths = export_d4rl(small_dataset, tmp_path / "d4rl")
        train("bc", small_dataset, out_dir=tmp_path / "run", **{**RUN, "steps": 10})
    finally:
        os.umask(old)
    for path in [*paths, tmp_path / "run" / "checkpoint.pt"]:
        assert path.stat().st_mode & 0o777 == 0o666 & ~umask, path


def test_verify_names_the_cheapest_repair(copy_root, capsys):
    # Only a cache is damaged: a plain build (no --force, which would re-record the sources).
    _flip(_cache("expert") / "transitions.npy", 200)
    assert data_cli(["verify", "hopper-random+expert", "--sizes", SIZES, "--quiet"]) == 1
    out = capsys.readouterr().out
    assert "Repair with: `imitate-data build hopper-random+expert --sizes" in out and "--force" not in out
    # The expert split's own data is damaged: that same plain build composes it again.
    path = storage.dataset_path(COMP.split_id("expert", SMALL)) / "data" / "main_data.hdf5"
    with h5py.File(path, "r+") as f:
        f["episode_0/rewards"][0] += 1.0
    assert data_cli(["verify", "hopper-random+expert", "--sizes", SIZES, "--quiet"]) == 1
    assert "--force" not in capsys.readouterr().out
    assert data_cli(["build", "hopper-random+expert", "--sizes", SIZES, "--quiet"]) == 0
    assert verify("hopper-random+expert", SMALL, progress=False) == []


def test_a_truncated_split_is_repaired_by_a_plain_build(copy_root, capsys):
    path = storage.dataset_path(COMP.split_id("offline", SMALL)) / "data" / "main_data.hdf5"
    with open(path, "r+b") as f:
        f.truncate(path.stat().st_size // 2)
    assert any("truncated or corrupt" in p for p in verify("hopper-random+expert", SMALL, progress=False))
    assert data_cli(["verify", "hopper-random+expert", "--sizes", SIZES, "--quiet"]) == 1
    assert "Repair with: `imitate-data build hopper-random+expert --sizes" in capsys.readouterr().out
    assert data_cli(["build", "hopper-random+expert", "--sizes", SIZES, "--quiet"]) == 0
    assert verify("hopper-random+expert", SMALL, progress=False) == []


def test_an_export_folder_that_is_a_file_is_a_clear_error(copy_root, tmp_path, capsys):
    target = tmp_path / "taken"
    target.write_text("a file")
    for fmt in ("d4rl", "minari"):
        assert data_cli(["export", "hopper-random+expert", "--format", fmt, "--sizes", SIZES, "--output", str(target),
                         "--quiet"]) == 2
        assert f"{target} is a file, not a folder" in capsys.readouterr().err
    assert target.read_text() == "a file"


# --- every printed repair hint is the exact command that repairs what it names -------------------

def follow(message: str, capsys) -> str:
    """Run the first command in backticks of ``message`` as a user would paste it, after checking
    that it names this variant (a hint without --sizes would build the canonical dataset, and
    leave the variant as it was); returns what it printed."""
    import re
    import shlex
    import subprocess

    commands = re.findall(r"`((?:imitate-data|rm) [^`]+)`", message)
    assert commands, f"no command in: {message}"
    argv = shlex.split(commands[0])
    if argv[0] == "rm":
        subprocess.run(argv, check=True)
        return ""
    assert "--sizes" in argv and DatasetSizes.parse(argv[argv.index("--sizes") + 1]) == SMALL, commands[0]
    capsys.readouterr()
    code = data_cli(argv[1:] + ["--quiet"])
    out, err = capsys.readouterr()
    assert code == (1 if argv[1] == "verify" else 0), err
    return out + err


def test_a_damaged_cache_of_a_variant_is_repaired_by_its_hint(copy_root, small_dataset, capsys):
    _flip(_cache() / "transitions.npy", _cache().joinpath("transitions.npy").stat().st_size - 7)
    with pytest.raises(DatasetError) as caught:
        load_dataset("hopper-random+expert", sizes=SMALL, build=False)
    follow(str(caught.value), capsys)
    ds = load_dataset("hopper-random+expert", sizes=SMALL, build=False)
    np.testing.assert_array_equal(ds.offline.observations, small_dataset.offline.observations)


def test_an_unreadable_source_names_force_and_force_repairs_it(copy_root, small_dataset, capsys):
    path = storage.dataset_path(source_id("hopper", "random", SMALL)) / "data" / "main_data.hdf5"
    with open(path, "r+b") as f:
        f.truncate(path.stat().st_size // 2)
    for attempt in (lambda: load_dataset("hopper-random+expert", sizes=SMALL, progress=False),
                    lambda: data_cli(["build", "hopper-random+expert", "--sizes", SIZES, "--quiet"])):
        try:
            assert attempt() == 2
            message = capsys.readouterr().err
        except DatasetError as e:
            message = str(e)
        assert "cannot be read" in message and "--force" in message, message
    follow(message, capsys)
    ds = load_dataset("hopper-random+expert", sizes=SMALL, build=False)
    np.testing.assert_array_equal(ds.offline.observations, small_dataset.offline.observations)  # the same bytes again
    assert verify("hopper-random+expert", SMALL, progress=False) == []


def test_a_damaged_source_episode_leads_through_verify_to_its_repair(copy_root, small_dataset, capsys):
    with h5py.File(storage.dataset_path(source_id("hopper", "random", SMALL)) / "data" / "main_data.hdf5", "r+") as f:
        f["episode_3/rewards"][0] += 1.0
    shutil.rmtree(_cache())
    with pytest.raises(DatasetError, match="does not match its sha256") as caught:
        load_dataset("hopper-random+expert", sizes=SMALL, progress=False)
    printed = follow(str(caught.value), capsys)  # verify: what is damaged, and the command that repairs it
    assert "Repair with: `imitate-data build hopper-random+expert --force" in printed
    follow(printed, capsys)
    assert verify("hopper-random+expert", SMALL, progress=False) == []
    ds = load_dataset("hopper-random+expert", sizes=SMALL, build=False)
    np.testing.assert_array_equal(ds.offline.rewards, small_dataset.offline.rewards)


def test_a_variant_not_built_names_the_build_that_makes_it(fresh_root, capsys):
    with pytest.raises(DatasetError, match="is not ready") as caught:
        load_dataset("hopper-random+expert", sizes=SMALL, build=False)
    follow(str(caught.value), capsys)
    assert len(load_dataset("hopper-random+expert", sizes=SMALL, build=False).offline) > SMALL.offline_steps


def test_a_cache_folder_replaced_by_a_symlink_is_a_clear_error_and_its_hint_repairs_it(copy_root, tmp_path, capsys):
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / "mine.txt").write_text("not the package's")
    shutil.rmtree(_cache())
    _cache().symlink_to(elsewhere)
    with pytest.raises(DatasetError, match=rf"{_cache()} is a symbolic link") as caught:
        load_dataset("hopper-random+expert", sizes=SMALL, progress=False)
    assert (elsewhere / "mine.txt").read_text() == "not the package's"  # neither written through nor removed
    follow(str(caught.value), capsys)
    assert not _cache().is_symlink() and (elsewhere / "mine.txt").exists()
    assert len(load_dataset("hopper-random+expert", sizes=SMALL, progress=False).offline) > 0
    assert not _cache().is_symlink()


def test_a_split_copied_without_its_sources_names_the_export_that_stands_alone(copy_root, tmp_path, monkeypatch,
                                                                                capsys):
    split = COMP.split_id("offline", SMALL)
    alone = tmp_path / "alone"
    shutil.copytree(storage.dataset_path(split), alone / split)
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(alone))
    with pytest.raises(DatasetError, match="links to the episodes of") as caught:
        with storage.episode_groups(split) as groups:
            groups[0]
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(copy_root))  # "where the sources are"
    follow(str(caught.value), capsys)
    exported = split.replace("/", "-export/", 1)
    assert verify_minari_dataset(exported) == []
    assert storage.read_metadata(exported)["content_sha256"] == storage.read_metadata(split)["content_sha256"]


def test_a_damaged_cache_of_a_d4rl_import_is_repaired_by_the_command_verify_prints(fresh_root, tmp_path, capsys):
    ds = _imported("d4rl", tmp_path)
    _flip(storage.dataset_path(ds.minari_ids["expert"]) / transition_cache.CACHE_DIR / "transitions.npy", 200)
    assert data_cli(["verify", "hopper-random+expert", "--source", "d4rl", "--sizes", SIZES, "--quiet"]) == 1
    printed = capsys.readouterr().out
    assert "--file expert=" in printed and "--file random=" in printed  # the files it was imported from
    follow(printed.split("Repair with: ")[1], capsys)
    assert verify("hopper-random+expert", SMALL, progress=False, source="d4rl") == []
