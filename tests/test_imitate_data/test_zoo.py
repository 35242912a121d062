"""The SAC trainer's checkpoints, exact resume after kill -9, shipping, and the shipped zoo."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

from helpers import make_zoo
from imitate_data import policies
from imitate_data.files import sha256_file
from imitate_data.zoo import ship as ship_module
from imitate_data.zoo.train import main as train_main

TINY = ["--task", "hopper", "--warmup-steps", "100", "--eval-every", "200", "--eval-episodes", "1",
        "--batch-size", "64", "--hidden", "32"]


def _log(run: Path) -> str:
    return (run / "log.csv").read_text()


def _rows(run: Path) -> list[str]:
    """The log without its last column (wall-clock seconds differ between runs)."""
    return [line.rsplit(",", 1)[0] for line in _log(run).splitlines()]


def _actor(run: Path) -> dict:
    return torch.load(run / "checkpoint.pt", weights_only=True)["agent"]["actor"]


def test_resume_continues_the_same_curve(tmp_path):
    whole, split = tmp_path / "whole", tmp_path / "split"
    train_main(TINY + ["--total-steps", "600", "--run-dir", str(whole)])
    train_main(TINY + ["--total-steps", "330", "--run-dir", str(split)])  # stops mid-episode
    train_main(TINY + ["--total-steps", "600", "--run-dir", str(split), "--resume"])
    assert _rows(whole) == _rows(split) and len(_rows(whole)) == 4
    for key, value in _actor(whole).items():
        torch.testing.assert_close(value, _actor(split)[key], rtol=0, atol=0)


def test_refuses_to_overwrite_or_resume_nothing(tmp_path):
    with pytest.raises(SystemExit, match="no checkpoint"):
        train_main(TINY + ["--total-steps", "10", "--run-dir", str(tmp_path / "none"), "--resume"])
    train_main(TINY + ["--total-steps", "10", "--run-dir", str(tmp_path / "done")])
    with pytest.raises(SystemExit, match="pass --resume"):
        train_main(TINY + ["--total-steps", "10", "--run-dir", str(tmp_path / "done")])


def test_kill_minus_nine_loses_only_work_since_the_checkpoint(tmp_path):
    run, whole = tmp_path / "killed", tmp_path / "whole"
    args = TINY + ["--total-steps", "1400", "--checkpoint-minutes", "0.002"]
    cmd = [sys.executable, "-m", "imitate_data.zoo.train", *args, "--run-dir", str(run)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 60
    while time.time() < deadline and not (run / "log.csv").exists():
        time.sleep(0.05)
    time.sleep(0.5)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    state = torch.load(run / "checkpoint.pt", weights_only=True)  # never a torn file
    assert 0 < state["step"] < 1400
    train_main(args + ["--run-dir", str(run), "--resume"])
    train_main(args + ["--run-dir", str(whole)])
    assert _rows(run) == _rows(whole)


def test_ship_picks_expert_and_medium_and_hashes_them(tmp_path, monkeypatch):
    run = tmp_path / "run"
    train_main(TINY + ["--total-steps", "800", "--run-dir", str(run)])
    zoo = tmp_path / "zoo"
    entry = ship_module.ship("hopper", run, episodes=2, candidates=2, zoo=zoo)
    history = [l.split(",") for l in _log(run).splitlines()[1:]]
    assert entry["expert"]["step"] in [int(h[0]) for h in history]
    assert "fraction_of_expert" in entry["medium"] and entry["training"]["env_steps_trained"] == 800  # last evaluation
    manifest = json.loads((zoo / "zoo.json").read_text())
    for level in ("expert", "medium"):
        assert manifest["hopper"][level]["sha256"] == sha256_file(zoo / "hopper" / f"{level}.pt")
    ship_module.plot_curve(run / "log.csv", "hopper", entry, tmp_path / "curve.png")
    assert (tmp_path / "curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    monkeypatch.setenv("IMITATE_DATA_ZOO", str(zoo))
    policy = policies.load_policy("hopper", "expert", deterministic=True)
    assert policy(np.zeros(11), np.random.default_rng(0)).shape == (3,)
    # A replaced or corrupted checkpoint is refused, with the way to restore it (git only for the shipped zoo).
    (zoo / "hopper" / "expert.pt").write_bytes((zoo / "hopper" / "medium.pt").read_bytes())
    with pytest.raises(ValueError, match=r"does not match zoo.json.*Replace it \(and its sha256 in zoo.json\).*"
                                         "unset IMITATE_DATA_ZOO"):
        policies.load_policy("hopper", "expert")


def test_numpy_policy_matches_the_torch_actor():
    torch.manual_seed(0)
    actor = policies.TanhGaussianActor(11, 3)
    policy = policies.ZooPolicy(actor.state_dict(), "expert", deterministic=True)
    obs = np.random.default_rng(0).standard_normal(11)
    np.testing.assert_allclose(policy(obs, np.random.default_rng(0)), actor.act(obs, deterministic=True), atol=1e-5)


SHIPPED = [(task, level) for task, entry in json.loads(
    (policies.SHIPPED_ZOO / "zoo.json").read_text() if (policies.SHIPPED_ZOO / "zoo.json").exists() else "{}"
).items() for level in ("expert", "medium") if level in entry]


@pytest.mark.parametrize("task,level", SHIPPED)
def test_shipped_checkpoint_loads_matches_its_hash_and_acts(task, level, monkeypatch):
    monkeypatch.delenv("IMITATE_DATA_ZOO")
    entry = policies.zoo_manifest()[task][level]
    assert sha256_file(policies.checkpoint_path(task, level)) == entry["sha256"]
    policy = policies.load_policy(task, level)  # weights_only load + hash check
    from imitate_data.registry import env_id

    env = gym.make(env_id(task))
    obs, _ = env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(100):
        action = policy(obs, rng)
        assert env.action_space.contains(action)
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            break
    assert entry["return_deterministic"]["episodes"] == 100


class _RunsOnLoad:
    """Unpickled by a full ``torch.load``, it would create ``marker``: a hostile zoo file."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


@pytest.mark.parametrize("content", ["pickle", "other tensors"])
def test_a_zoo_file_that_is_not_an_actor_is_a_clear_error_and_runs_nothing(content, tmp_path, monkeypatch, capsys):
    """Its zoo.json agrees (a zoo made by hand, or both files replaced): what it holds is still refused,
    naming the file, and never with torch's advice to load it with weights_only=False."""
    from imitate_data.cli import main as data_cli

    zoo, marker = tmp_path / "zoo", tmp_path / "ran"
    make_zoo(zoo)
    path = zoo / "hopper" / "expert.pt"
    torch.save(_RunsOnLoad(marker) if content == "pickle" else {"weights": torch.zeros(3)}, path)
    manifest = json.loads((zoo / "zoo.json").read_text())
    manifest["hopper"]["expert"]["sha256"] = sha256_file(path)
    (zoo / "zoo.json").write_text(json.dumps(manifest))
    monkeypatch.setenv("IMITATE_DATA_ZOO", str(zoo))
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    with pytest.raises(ValueError, match=rf"{path} is not a zoo policy: .*IMITATE_DATA_ZOO") as caught:
        policies.load_policy("hopper", "expert")
    assert "weights_only" not in str(caught.value)
    assert data_cli(["build", "hopper-random+expert", "--sizes", "offline_steps=100", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{path} is not a zoo policy" in err and "weights_only" not in err
    assert not marker.exists()
