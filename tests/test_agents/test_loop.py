"""agents/loop.py: the logs (TensorBoard events beside the default log.csv and curve.png), the
update's precision context and ``Learner``, the loop's algorithm as benchmarks build it."""
from __future__ import annotations

import copy
import sys

import pytest
import torch

from agents import ALGORITHMS, train
from agents.cli import main as train_cli
from helpers import SMALL, killed_at_update

SIZES_ARG = ",".join(f"{k}={v}" for k, v in SMALL.__dict__.items())
KWARGS = dict(steps=40, eval_every=20, eval_episodes=1, progress=False, seed=1)


def read_events(folder) -> dict[str, list[tuple[int, float]]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(folder))
    events.Reload()
    return {tag: [(e.step, e.value) for e in events.Scalars(tag)] for tag in events.Tags()["scalars"]}


@pytest.mark.parametrize("name", ["bc", "recoil"])  # recoil: the value diagnostics
def test_tensorboard_gets_every_logged_scalar_and_the_csv_stays_identical(name, small_dataset, tmp_path):
    pytest.importorskip("tensorboard")
    plain = train(name, small_dataset, out_dir=tmp_path / "csv", **KWARGS)
    history = train(name, small_dataset, out_dir=tmp_path / "tb", log="tensorboard", **KWARGS)
    assert history == plain
    assert (tmp_path / "tb" / "log.csv").read_bytes() == (tmp_path / "csv" / "log.csv").read_bytes()
    assert (tmp_path / "tb" / "curve.png").exists() and not (tmp_path / "csv" / "tensorboard").exists()
    scalars = read_events(tmp_path / "tb" / "tensorboard")
    diagnostics = ALGORITHMS[name].diagnostics
    expected = {("eval" if key in ("return_mean", "return_std", "normalized_score", "d4rl_normalized_score")
                 else "diagnostics" if key in diagnostics else "train") + f"/{key}": key
                for key in history[0] if key != "step"}
    assert set(scalars) == set(expected)
    assert any(tag.startswith("train/") for tag in scalars)
    if diagnostics:
        assert {f"diagnostics/{key}" for key in diagnostics} <= set(scalars)
    for tag, key in expected.items():
        assert [step for step, _ in scalars[tag]] == [row["step"] for row in history]
        assert [value for _, value in scalars[tag]] == pytest.approx([row[key] for row in history], rel=1e-6)


def test_tensorboard_resume_has_each_step_once(small_dataset, tmp_path, monkeypatch):
    pytest.importorskip("tensorboard")
    with killed_at_update(monkeypatch, ALGORITHMS["bc"], 30), pytest.raises(KeyboardInterrupt):
        train("bc", small_dataset, out_dir=tmp_path, log="tensorboard", **KWARGS)
    history = train("bc", small_dataset, out_dir=tmp_path, log="tensorboard", resume=True, **KWARGS)
    scalars = read_events(tmp_path / "tensorboard")
    assert [step for step, _ in scalars["eval/normalized_score"]] == [20, 40]
    assert [v for _, v in scalars["eval/normalized_score"]] == pytest.approx([r["normalized_score"] for r in history])


def test_tensorboard_from_the_cli(tmp_path):
    pytest.importorskip("tensorboard")
    out = tmp_path / "run"
    assert train_cli(["bc", "--dataset", "hopper-random+expert", "--sizes", SIZES_ARG, "--steps", "20",
                      "--eval-every", "20", "--eval-episodes", "1", "--out", str(out), "--log", "tensorboard"]) == 0
    assert "eval/normalized_score" in read_events(out / "tensorboard")


def test_tensorboard_clear_errors_with_or_without_it(small_dataset, tmp_path, monkeypatch, capsys):
    with pytest.raises(ValueError, match="log must be one of 'csv', 'tensorboard', got 'wandb'"):
        train("bc", small_dataset, log="wandb", **KWARGS)
    with pytest.raises(ValueError, match="log='tensorboard' writes into the run folder: pass out_dir"):
        train("bc", small_dataset, log="tensorboard", **KWARGS)
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)  # as if tensorboard were not installed
    capsys.readouterr()
    assert train_cli(["bc", "--sizes", SIZES_ARG, "--steps", "20", "--out", str(tmp_path / "other"),
                      "--log", "tensorboard"]) == 2
    err = capsys.readouterr().err.strip()
    assert "needs tensorboard, which is not installed" in err and "pip install 'imitate-data[tensorboard]'" in err
    assert len(err.splitlines()) == 1
    assert not (tmp_path / "other").exists()  # refused before the run folder is made


def test_a_network_stepped_inside_an_update_is_seen_with_its_new_weights_under_bf16():
    """The update's bf16 context keeps no weight-cast cache: a network used, stepped and used
    again in one update (ReCOIL's V) computes with its new weights."""
    from agents.precision import update_precision

    layer, x = torch.nn.Linear(4, 4), torch.randn(2, 4)
    with update_precision("cpu", "bf16"):
        before = layer(x)
        with torch.no_grad():
            layer.weight.add_(1.0)
        after = layer(x)
    assert before.dtype == torch.bfloat16
    with torch.no_grad():
        expected = torch.nn.functional.linear(x.bfloat16(), layer.weight.bfloat16(), layer.bias.bfloat16())
    assert torch.equal(after, expected) and not torch.equal(before, after)


def same_state(a, b) -> bool:
    """Nested state dicts equal, tensors bit for bit."""
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(same_state(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(same_state(x, y) for x, y in zip(a, b))
    return torch.equal(a, b) if isinstance(a, torch.Tensor) else a == b


def test_a_learner_updates_as_train_does_and_its_twin_starts_where_it_started(small_dataset):
    from agents.loop import Learner

    learner = Learner.build("rce", small_dataset, steps=6, seed=2, batch_size=64)
    twin = learner.twin(precision="bf16")
    assert twin.data is learner.data and (learner.precision, twin.precision) == ("fp32", "bf16")
    start = copy.deepcopy(learner.algorithm.state_dict())  # state_dict holds the live tensors
    logs = learner.update(6)
    trained = train("rce", small_dataset, steps=6, eval_every=6, eval_episodes=1, progress=False, seed=2,
                    batch_size=64)
    assert trained[-1]["critic_loss"] == float(logs["critic_loss"])  # the same batches and updates
    fresh = learner.twin()
    assert same_state(fresh.algorithm.state_dict(), start)  # networks drawn again from the seed
    assert not same_state(learner.algorithm.state_dict(), start)
    fresh.update(6)  # and the same batches again
    assert same_state(fresh.algorithm.state_dict(), learner.algorithm.state_dict())


def test_a_learner_of_an_unknown_algorithm_names_the_close_ones(small_dataset):
    from agents.loop import Learner

    with pytest.raises(ValueError, match="Unknown algorithm 'rec'.*did you mean"):
        Learner.build("rec", small_dataset, steps=1)


@pytest.mark.parametrize("native", [True, False])
def test_auto_precision_takes_bf16_only_where_the_cpu_has_native_bf16(small_dataset, tmp_path, monkeypatch, native):
    """Without native bf16 (AVX2-only CPUs) bf16 runs emulated products, a little slower than
    fp32 (benchmarks/bench_precision.py): "auto" then trains in fp32 and says so in the
    checkpoint; an explicit "bf16" is honoured."""
    from agents import checkpoint as checkpoints
    from agents import precision

    monkeypatch.setattr(precision, "native_bf16", lambda device="cpu": native)
    train("bc", small_dataset, steps=4, eval_every=4, eval_episodes=1, progress=False, precision="auto",
          out_dir=tmp_path / "auto", batch_size=32)
    assert checkpoints.load(tmp_path / "auto" / "checkpoint.pt")["precision"] == ("bf16" if native else "fp32")
    assert precision.resolve_precision("bf16") == "bf16"
    with pytest.raises(ValueError, match="precision must be one of 'fp32', 'bf16', 'auto', got 'fp16'"):
        precision.resolve_precision("fp16")
