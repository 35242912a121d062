"""Sweeps on a local Ray started once for the module: two short runs on the tiny dataset."""
from __future__ import annotations

import dataclasses
import json
import os
import re
import shutil
import signal
import sys
import threading
import time

import pytest
import torch

import imitate_data
from agents import ALGORITHMS
from agents.loop import EVAL_SEED_BASE
from agents.checkpoint import CheckpointError
from agents.campaign.cli import main, plan
from agents.campaign.protocol import paper_scores
from agents.campaign.results import ResultError, write_json
from agents.campaign.runs import FINAL_SEED_BASE, Run, execute, final_evaluation, restore, trained_state, unfinished
from agents.campaign.sweep import run_in_process, run_sweep
from helpers import SMALL, environment
from imitate_data import list_datasets
from imitate_data.collect import Rollouts

ray = pytest.importorskip("ray")  # the `test` extra installs it; without it only these tests skip

SIZES = ",".join(f"{k}={v}" for k, v in SMALL.__dict__.items())
KEY = f"hopper-random+expert@{SMALL.namespace}"
STEPS = 600
SETTINGS = dict(eval_every=100, eval_episodes=2, final_episodes=3, sizes=SMALL,
                options={"lr": 1e-3, "standardize": True})  # standardize: the final evaluation's data path too
# What differs between two runs of the same unit by design: when, where and how long.
VOLATILE = {"wall_time_s", "resumed_from_step", "host", "cpu_capability", "finished", "git_commit", "git_dirty"}


@pytest.fixture(scope="module")
def local_ray(session_env, small_dataset):
    # Ray's workers run at nice 15 unless told otherwise: beside training jobs they would get
    # almost no CPU and the test would time out.
    # The workers inherit the test's Minari root and zoo. A Ray of its own even where a cluster
    # runs on this machine (a sweep in progress): the workers must inherit this test's
    # environment, and a cluster refuses num_cpus.
    with environment(session_env | {"RAY_worker_niceness": "0"}):
        ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
        yield
        ray.shutdown()


def sweep_runs(root):
    return plan(["bc", "bc-all"], ["hopper-random+expert"], [0], STEPS, runs_root=root / "runs",
                results_root=root / "results", **SETTINGS)


@pytest.fixture(scope="module")
def whole(local_ray, tmp_path_factory):
    root = tmp_path_factory.mktemp("sweep")
    runs = sweep_runs(root)
    finished, failed = run_sweep(runs, progress=False)
    assert not failed and sorted(r.label for r in finished) == sorted(r.label for r in runs)  # in finishing order
    return root, runs


def read(run) -> dict:
    return json.loads(run.result_path.read_text())


def test_the_sweep_writes_one_result_per_run_and_skips_them_next_time(whole):
    root, runs = whole
    for run in runs:
        assert run.result_path == root / "results" / run.algorithm / KEY / f"seed0-{STEPS}.json"
        result = read(run)
        assert [row["step"] for row in result["evaluations"]] == list(range(100, STEPS + 1, 100))
        assert result["config"] == dataclasses.asdict(ALGORITHMS[run.algorithm].Config(lr=1e-3, standardize=True))
        assert result["final_evaluation"]["episodes"] == 3 and len(result["final_evaluation"]["returns"]) == 3
        assert result["precision"] == "fp32" and result["steps"] == STEPS
        assert result["package_version"] == imitate_data.__version__
        assert "git_commit" in result and result["resumed_from_step"] == 0
    mtimes = [run.result_path.stat().st_mtime_ns for run in runs]
    start = time.perf_counter()
    assert run_sweep(sweep_runs(root), progress=False) == ([], [])
    assert time.perf_counter() - start < 1.0
    assert [run.result_path.stat().st_mtime_ns for run in runs] == mtimes


def test_a_killed_worker_is_retried_and_resumes_to_the_uninterrupted_result(whole, tmp_path):
    _, reference = whole
    runs = sweep_runs(tmp_path)
    victim = runs[0]
    outcome = []
    sweep = threading.Thread(target=lambda: outcome.append(run_sweep(runs, progress=False)))
    sweep.start()
    killed_at = None
    while sweep.is_alive() and killed_at is None:
        checkpoint = victim.run_dir / "checkpoint.pt"
        if checkpoint.exists() and (victim.run_dir / "worker.json").exists():
            killed_at = torch.load(checkpoint, weights_only=True)["step"]
            os.kill(json.loads((victim.run_dir / "worker.json").read_text())["pid"], signal.SIGKILL)
        time.sleep(0.02)
    sweep.join(timeout=900)  # a retried worker starts a fresh process: minutes on a machine busy with training
    assert not sweep.is_alive(), "the sweep did not finish within 900 s of the kill"
    assert killed_at is not None and killed_at < STEPS, "the run finished before it could be killed"
    finished, failed = outcome[0]
    assert not failed and len(finished) == 2
    resumed = read(victim)
    assert 0 < resumed["resumed_from_step"] < STEPS  # Ray retried it and it resumed
    for run, ref in zip(runs, reference):
        got, want = read(run), read(ref)
        assert {k: v for k, v in got.items() if k not in VOLATILE} == {k: v for k, v in want.items() if k not in VOLATILE}


def test_the_final_evaluation_rebuilds_the_trained_policy(whole, small_dataset):
    _, runs = whole
    run = runs[1]  # bc-all on standardised observations
    returns = final_evaluation(run, small_dataset, trained_state(run, small_dataset), run.eval_episodes,
                               seed_base=EVAL_SEED_BASE).returns
    assert returns.mean() == read(run)["evaluations"][-1]["return_mean"]


def test_a_run_folder_restores_the_learner_it_trained(whole):
    _, runs = whole
    run = runs[1]  # standardised observations: the restored data path must be the run's
    restored = Run.from_folder(run.run_dir)
    assert restored.spec() == run.spec() and restored.run_dir == run.run_dir
    state, learner = restore(restored)
    assert state["step"] == STEPS
    returns = learner.evaluate(run.final_episodes, seed_base=FINAL_SEED_BASE).returns
    assert returns.tolist() == read(run)["final_evaluation"]["returns"]


def test_a_longer_run_continues_a_finished_shorter_one_and_is_the_run_from_scratch(whole, tmp_path):
    _, runs = whole
    longer = dataclasses.replace(runs[0], steps=STEPS + 300, runs_root=tmp_path / "runs",
                                 results_root=tmp_path / "results")
    shutil.copytree(runs[0].run_dir, longer.run_dir.parent / runs[0].run_dir.name)
    other_seed = dataclasses.replace(runs[0], seed=1, runs_root=longer.runs_root)  # not the same run: ignored
    shutil.copytree(runs[0].run_dir, other_seed.run_dir)
    write_json(other_seed.spec(), other_seed.run_dir / "run.json")
    scratch = dataclasses.replace(longer, runs_root=tmp_path / "scratch", results_root=tmp_path / "scratch-results")
    run_in_process([longer, scratch])
    continued, fresh = read(longer), read(scratch)
    assert continued["continued_from"] == runs[0].stem and continued["resumed_from_step"] == STEPS
    assert fresh["continued_from"] is None and fresh["resumed_from_step"] == 0
    assert continued["evaluations"][: STEPS // 100] == read(runs[0])["evaluations"]
    assert ({k: v for k, v in continued.items() if k not in VOLATILE | {"continued_from"}}
            == {k: v for k, v in fresh.items() if k not in VOLATILE | {"continued_from"}})


def test_a_damaged_checkpoint_is_refused_before_a_run_resumes_from_it(whole, tmp_path):
    _, runs = whole
    run = dataclasses.replace(runs[0], runs_root=tmp_path / "runs", results_root=tmp_path / "results")
    shutil.copytree(runs[0].run_dir, run.run_dir)
    checkpoint = run.run_dir / "checkpoint.pt"
    state = torch.load(checkpoint, weights_only=True)
    state["step"] -= 100  # a step other than the one its sha256 was taken with
    torch.save(state, checkpoint)
    with pytest.raises(CheckpointError, match=re.escape(str(checkpoint)) + ".*do not match the sha256.*--overwrite"):
        execute(run)


def test_other_settings_never_reuse_a_result(whole):
    root, runs = whole
    other = [dataclasses.replace(run, eval_every=200) for run in runs]
    with pytest.raises(ValueError, match="made with other settings.*eval_every=100 there, 200 here"):
        run_sweep(other, progress=False)


def test_a_changed_dataset_default_never_reuses_a_result(whole, monkeypatch):
    root, runs = whole
    bc = ALGORITHMS["bc"]
    assert runs[0].config()["batch_size"] != 64
    monkeypatch.setattr(bc, "dataset_defaults", classmethod(
        lambda cls, task, dataset: {"batch_size": 64} if dataset == "hopper-random+expert" else {}))
    with pytest.raises(ValueError, match=r"made with other settings \(config batch_size=\d+ there, 64 here\)"):
        run_sweep(runs, progress=False)


def test_status_without_ray(whole, monkeypatch, capsys):
    root, runs = whole
    shutil.copytree(runs[0].run_dir, runs[0].run_dir.with_name(f"seed1-{STEPS}"))  # a checkpoint, no result
    monkeypatch.setitem(sys.modules, "ray", None)
    assert main(["status", "--results", str(root / "results"), "--runs", str(root / "runs"), "--algorithms", "bc",
                 "bc-all", "--datasets", "hopper-random+expert", "--sizes", SIZES, "--seeds", "0", "1", "2",
                 "--steps", str(STEPS)]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    states = [line.split()[:2] + [line.split()[3]] for line in lines[:-1]]
    assert states == [["done", "bc", "seed0-600"], ["running", "bc", "seed1-600"], ["missing", "bc", "seed2-600"],
                      ["done", "bc-all", "seed0-600"], ["missing", "bc-all", "seed1-600"],
                      ["missing", "bc-all", "seed2-600"]]
    assert lines[-1] == "2 done, 1 running, 3 missing"
    shutil.rmtree(runs[0].run_dir.with_name(f"seed1-{STEPS}"))


def test_table_on_partial_results_marks_the_missing_cells(whole, tmp_path, monkeypatch):
    root, runs = whole
    shutil.copytree(root / "results", tmp_path / "results")
    (tmp_path / "results" / runs[1].result_path.relative_to(root / "results")).unlink()  # bc-all not done
    monkeypatch.setitem(sys.modules, "ray", None)
    assert main(["table", "--results", str(tmp_path / "results"), "--out", str(tmp_path / "table1"),
                 "--algorithms", "bc", "bc-all", "recoil", "--datasets", "hopper-random+expert", KEY]) == 0
    md = (tmp_path / "table1.md").read_text()
    bc = read(runs[0])["final_evaluation"]["d4rl_normalized_score"]
    assert f"| {KEY} | {bc:.1f} ± 0.0 (n=1) | missing | missing |" in md
    assert "| hopper-random+expert | missing | missing | missing [95.04 ± 4.48] |" in md  # the paper's ReCOIL
    assert (tmp_path / "table1.png").stat().st_size > 10_000


def test_the_paper_table_names_every_dataset_and_known_algorithms():
    scores, source = paper_scores()
    assert "Table 1" in source and len(scores) == 48
    assert {d for _, d in scores} == set(list_datasets())
    assert {a for a, _ in scores} <= set(ALGORITHMS)
    assert scores[("smodice", "ant-random+few-expert")] == (-6.10, 7.85)


def test_run_without_ray_fails_in_one_line_naming_the_extra(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)
    assert main(["run", "--algorithms", "bc", "--steps", "10"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and 'pip install -e ".[sweep]"' in err


def test_a_run_whose_twin_has_a_result_or_runs_first_is_not_trained(tmp_path, capsys):
    """ivlearn reads the expert split only: on a task's three datasets one run trains; bc-all
    (the offline mixture) trains on each. A twin's result counts only with the run's settings."""
    hopper = ["hopper-random+expert", "hopper-medium+expert", "hopper-random+few-expert"]
    runs = plan(["ivlearn", "bc-all"], hopper + ["walker2d-random+expert"], [0], 100,
                runs_root=tmp_path / "runs", results_root=tmp_path / "results")
    by = {(run.algorithm, run.dataset): run for run in runs}
    todo, twinned = unfinished(runs)
    assert todo == [by["ivlearn", "hopper-random+expert"], by["ivlearn", "walker2d-random+expert"]] + [
        by["bc-all", d] for d in hopper + ["walker2d-random+expert"]]
    assert twinned == [(by["ivlearn", d], by["ivlearn", "hopper-random+expert"]) for d in hopper[1:]]

    medium = by["ivlearn", "hopper-medium+expert"]
    score = {"episodes": 50, "normalized_score": 1.0, "d4rl_normalized_score": 1.0}
    row = {"step": 100, "normalized_score": 1.0, "d4rl_normalized_score": 1.0}
    write_json(medium.spec() | {"config": medium.config(), "final_evaluation": score, "last_evaluation": row,
                                "evaluations": [row], "wall_time_s": 1.0}, medium.result_path)
    todo, twinned = unfinished(runs)
    assert by["ivlearn", "hopper-random+expert"] not in todo
    assert twinned == [(by["ivlearn", d], medium) for d in hopper if d != medium.dataset]
    other = [dataclasses.replace(run, options={"alpha": 0.5}) for run in runs if run.algorithm == "ivlearn"]
    assert dataclasses.replace(by["ivlearn", "hopper-random+expert"], options={"alpha": 0.5}) in unfinished(other)[0]

    assert main(["status", "--results", str(tmp_path / "results"), "--runs", str(tmp_path / "runs"),
                 "--algorithms", "ivlearn", "--datasets", *hopper, "walker2d-random+expert", "--seeds", "0",
                 "--steps", "100"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert [line.split()[0] for line in lines[:-1]] == ["twin", "done", "twin", "missing"]
    assert lines[0].endswith("hopper-medium+expert's run stands for it")
    assert lines[-1] == "1 done, 2 twin, 0 running, 1 missing"


def copied(whole, tmp_path) -> list[Run]:
    """The whole sweep's runs, their folders and results copied under ``tmp_path`` (to damage)."""
    root, runs = whole
    shutil.copytree(root / "runs", tmp_path / "runs")
    shutil.copytree(root / "results", tmp_path / "results")
    return [dataclasses.replace(run, runs_root=tmp_path / "runs", results_root=tmp_path / "results") for run in runs]


def test_a_damaged_result_is_unfinished_named_by_status_and_moved_aside_before_its_rerun(whole, tmp_path, capsys):
    runs = copied(whole, tmp_path)
    victim = runs[0]
    good = victim.result_path.read_text()
    victim.result_path.write_text(good[: len(good) // 2])  # truncated by hand
    assert main(["status", "--results", str(tmp_path / "results"), "--runs", str(tmp_path / "runs"),
                 "--algorithms", "bc", "bc-all", "--datasets", "hopper-random+expert", "--sizes", SIZES,
                 "--seeds", "0", "--steps", str(STEPS)]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0].startswith("damaged  bc ") and f"{victim.result_path}: it cannot be read as JSON" in lines[0]
    assert lines[1].startswith("done     bc-all ") and lines[-1] == "1 done, 1 damaged, 0 running, 0 missing"
    assert unfinished(runs)[0] == [victim]
    assert run_in_process(runs) == [victim]  # resumes from its last checkpoint: no step is trained again
    assert (victim.result_path.parent / f"{victim.result_path.name}.damaged").read_text() == good[: len(good) // 2]
    rerun, before = json.loads(victim.result_path.read_text()), json.loads(good)
    assert {k: v for k, v in rerun.items() if k not in VOLATILE} == {k: v for k, v in before.items() if k not in VOLATILE}
    assert "moved aside to seed0-600.json.damaged" in capsys.readouterr().out


def test_a_run_whose_scores_are_not_finite_writes_no_result(whole, tmp_path, monkeypatch):
    import numpy as np

    import agents.campaign.runs as runs_module

    runs = copied(whole, tmp_path)
    victim = runs[0]
    victim.result_path.unlink()
    (victim.run_dir / "final.json").unlink()
    monkeypatch.setattr(runs_module, "final_evaluation",
                        lambda *args, **kwargs: Rollouts(np.full(victim.final_episodes, np.nan), None))
    with pytest.raises(ResultError, match=re.escape(victim.label) + r": its result is not written.*final_evaluation "
                                                                      r"are \[nan"):
        run_in_process(runs)
    assert not victim.result_path.exists()


@pytest.mark.parametrize("address, init, message", [
    ("auto", "no cluster", "--address auto joins a Ray cluster started on this machine, and none runs here: start one "
                           "with `RAY_worker_niceness=0 ray start --head`"),
    ("ray://192.0.2.1:10001", "no answer", "no Ray cluster answered at --address ray://192.0.2.1:10001 within 1 s "
                                           "(--connect-timeout)"),
])
def test_an_address_without_a_cluster_is_one_clear_line(address, init, message, tmp_path, monkeypatch, capsys):
    """Ray's own ConnectionError (what ray.init raises with no cluster running), and an address
    that never answers (Ray waits half a minute and more): one line, the second after --connect-timeout."""
    def no_cluster(**kwargs):
        raise ConnectionError("Could not find any running Ray instance. Please specify the one to connect to by "
                              "setting `--address` flag or `RAY_ADDRESS` environment variable.")

    monkeypatch.setattr(ray, "is_initialized", lambda: False)
    monkeypatch.setattr(ray, "init", no_cluster if init == "no cluster" else lambda **kwargs: time.sleep(5))
    start = time.perf_counter()
    assert main(["run", "--address", address, "--connect-timeout", "1", "--algorithms", "bc", "--datasets",
                 "hopper-random+expert", "--sizes", SIZES, "--seeds", "0", "--steps", "10",
                 "--results", str(tmp_path / "results"), "--runs", str(tmp_path / "runs")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err, err
    assert time.perf_counter() - start < 4
