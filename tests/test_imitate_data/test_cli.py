"""The imitate-data command line, on a small variant (--sizes) in the temporary root."""
from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from helpers import SMALL
from imitate_data import load_dataset
from imitate_data import DatasetSizes
from imitate_data.cli import main

SIZES = ",".join(f"{k}={v}" for k, v in SMALL.__dict__.items())


def test_parse_sizes_round_trip_and_errors():
    assert DatasetSizes.parse(SIZES) == SMALL
    with pytest.raises(ValueError, match="bad item 'offline=5'"):
        DatasetSizes.parse("offline=5")


def test_list_shows_twelve(capsys):
    assert main(["list"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 12 and all(line.split()[-1] in ("ready", "built") or "not built" in line for line in lines)


def test_build_info_verify_export(tmp_path, capsys, small_dataset):
    assert main(["build", "hopper-random+expert", "--sizes", SIZES, "--quiet"]) == 0
    capsys.readouterr()
    assert main(["info", "hopper-random+expert", "--sizes", SIZES]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["status"] == "ready" and info["expert_split_transitions"] == SMALL.expert_split_steps
    assert main(["verify", "hopper-random+expert", "--sizes", SIZES, "--quiet"]) == 0
    assert "OK" in capsys.readouterr().out
    assert main(["export", "hopper-random+expert", "--format", "d4rl", "--sizes", SIZES,
                 "--output", str(tmp_path), "--quiet"]) == 0
    with h5py.File(tmp_path / "hopper-random+expert-offline.hdf5", "r") as f:
        for key in ("observations", "actions", "next_observations", "rewards", "terminals"):
            np.testing.assert_array_equal(f[key][()], getattr(small_dataset.offline, key))
        np.testing.assert_array_equal(f["timeouts"][()], small_dataset.offline.d4rl_timeouts())
        np.testing.assert_array_equal(f["infos/is_expert"][()], small_dataset.offline.is_expert)
    with h5py.File(tmp_path / "hopper-random+expert-expert.hdf5", "r") as f:
        assert len(f["rewards"]) == SMALL.expert_split_steps


def test_errors_are_one_clear_line(capsys):
    assert main(["info", "hopper-rnadom+expert"]) == 2
    err = capsys.readouterr().err
    assert "Unknown dataset 'hopper-rnadom+expert'" in err and "hopper-random+expert" in err


def test_verify_reports_problems_and_the_rebuild_command(capsys, fresh_root):
    load_dataset("hopper-random+expert", sizes=SMALL, progress=False)
    from imitate_data import storage
    from imitate_data.registry import source_id

    path = storage.dataset_path(source_id("hopper", "expert", SMALL)) / "data" / "main_data.hdf5"
    with h5py.File(path, "r+") as f:
        f["episode_0/actions"][0, 0] = 0.5 + f["episode_0/actions"][0, 0] / 2
    assert main(["verify", "hopper-random+expert", "--sizes", SIZES, "--quiet"]) == 1
    out = capsys.readouterr().out
    assert "episode 0: data does not match its sha256" in out
    assert "imitate-data build hopper-random+expert --force --sizes" in out
