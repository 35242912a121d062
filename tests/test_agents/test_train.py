"""The agents on a tiny dataset built in the temporary Minari root from the test zoo."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from agents import ALGORITHMS, train
from agents.cli import main as train_cli
from agents.compile import fused_backward
from agents.networks import GaussianPolicy
from agents.recoil_eq15 import recoil_extraction_weights
from helpers import SMALL, killed_at_update

FAST = {"recoil": {"batch_size": 128},
        "recoil-eq15": {"batch_size": 128, "policy_lr": 1e-3},
        "ivlearn": {"batch_size": 128, "policy_lr": 1e-3},
        "smodice": {"batch_size": 64, "disc_batch_size": 64, "disc_steps": 45},  # resumes mid-pretraining
        "oril": {"batch_size": 64, "disc_batch_size": 64, "disc_steps": 15},
        "rce": {"batch_size": 64},
        "iqlearn": {"batch_size": 64},
        "bc": {}, "bc-all": {}}


def test_bc_on_expert_data_reaches_expert_score(small_dataset, tmp_path):
    history = train("bc", small_dataset, steps=1000, eval_every=1000, eval_episodes=10, progress=False, lr=1e-3,
                    out_dir=tmp_path)
    # Random actions score 0 and the mixture-average action (bc-all) about 5 on this data; the
    # hopper's falls make single scores noisy (55-100 across seeds), so the bar is set at 50.
    assert history[-1]["normalized_score"] > 50
    # The policy itself: the expert holds (0, 0, 0.6); BC's mean action on expert states too.
    from agents.bc import BC

    policy = BC(11, 3, BC.Config(), 1)
    policy.load_state_dict(torch.load(tmp_path / "checkpoint.pt", weights_only=True)["algorithm"])
    with torch.no_grad():
        actions = policy.act(torch.as_tensor(np.asarray(small_dataset.expert.observations))).numpy()
    np.testing.assert_allclose(actions.mean(0), [0.0, 0.0, 0.6], atol=0.05)


def test_recoil_eq15_beats_bc_all_on_a_mostly_random_mixture(small_dataset):
    assert small_dataset.offline.is_expert.mean() < 0.25
    kwargs = dict(steps=1000, eval_every=1000, eval_episodes=5, progress=False)
    recoil = train("recoil-eq15", small_dataset, **kwargs, **FAST["recoil-eq15"])[-1]["normalized_score"]
    bc_all = train("bc-all", small_dataset, **kwargs, lr=1e-3)[-1]["normalized_score"]
    assert recoil > bc_all + 30, (recoil, bc_all)  # measured: recoil 55-86, bc-all 2-14 over seeds


@pytest.mark.parametrize("name", list(ALGORITHMS))
def test_resume_reproduces_the_uninterrupted_curve(name, small_dataset, tmp_path, monkeypatch):
    kwargs = dict(steps=60, eval_every=20, eval_episodes=1, progress=False, seed=3, **FAST[name])
    whole = train(name, small_dataset, out_dir=tmp_path / "whole", **kwargs)
    with killed_at_update(monkeypatch, ALGORITHMS[name], 50), pytest.raises(KeyboardInterrupt):
        train(name, small_dataset, out_dir=tmp_path / "split", **kwargs)
    resumed = train(name, small_dataset, out_dir=tmp_path / "split", resume=True, **kwargs)
    assert resumed == whole
    assert (tmp_path / "split" / "log.csv").exists() and (tmp_path / "split" / "curve.png").exists()


@pytest.mark.parametrize("name", list(ALGORITHMS))
def test_a_run_is_the_first_steps_of_a_longer_one(name, small_dataset):
    """No algorithm's trajectory depends on the run's length, which a sweep relies on when it
    continues a shorter run's checkpoint (``agents.campaign.runs.continue_shorter``)."""
    kwargs = dict(eval_every=20, eval_episodes=1, progress=False, seed=3, **FAST[name])
    longer = train(name, small_dataset, steps=60, **kwargs)
    assert train(name, small_dataset, steps=40, **kwargs) == longer[:2]


def test_fused_backward_gives_autograds_gradients():
    policy = GaussianPolicy(11, 3)
    obs, actions = torch.randn(256, 11), torch.rand(256, 3) * 1.8 - 0.9
    loss = lambda o, a: -policy.log_prob(o, a).mean()
    expected_loss = loss(obs, actions)
    expected = torch.autograd.grad(expected_loss, list(policy.parameters()))
    fused_loss = fused_backward(policy, loss)(obs, actions)
    assert fused_loss.item() == pytest.approx(expected_loss.item(), rel=1e-5)
    (2.0 * fused_loss).backward()  # the seed's scale reaches the gradients
    for p, g in zip(policy.parameters(), expected):
        torch.testing.assert_close(p.grad, 2.0 * g, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("name", ["bc", "iqlearn", "smodice", "recoil", "oril", "rce", "ivlearn", "recoil-eq15"])
def test_compiled_losses_follow_the_eager_run(name, small_dataset, tmp_path):
    """compile=True changes float rounding only; a run resumes only with its own setting."""
    assert ALGORITHMS[name].compiled or ALGORITHMS[name].fused
    kwargs = dict(steps=40, eval_every=20, eval_episodes=1, progress=False, seed=1, **FAST[name])
    eager = train(name, small_dataset, **kwargs)
    compiled = train(name, small_dataset, compile=True, out_dir=tmp_path, **kwargs)
    for row_e, row_c in zip(eager, compiled):
        for key in row_e:
            if key.endswith("loss"):
                assert row_c[key] == pytest.approx(row_e[key], rel=1e-4, abs=1e-6), key
    with pytest.raises(ValueError, match="compile=True"):
        train(name, small_dataset, resume=True, out_dir=tmp_path, **kwargs)


def test_same_seed_same_curve_other_seed_other_curve(small_dataset):
    kwargs = dict(steps=30, eval_every=10, eval_episodes=1, progress=False, **FAST["recoil"])
    assert train("recoil", small_dataset, seed=1, **kwargs) == train("recoil", small_dataset, seed=1, **kwargs)
    assert train("recoil", small_dataset, seed=1, **kwargs) != train("recoil", small_dataset, seed=2, **kwargs)


def test_bad_options_fail_clearly(small_dataset):
    with pytest.raises(ValueError, match="Unknown algorithm 'recoill'.*did you mean recoil"):
        train("recoill", small_dataset, steps=10)
    with pytest.raises(ValueError, match="steps must be >= 0"):
        train("recoil", small_dataset, steps=-1)
    with pytest.raises(ValueError, match="unknown option.*betta.*options are"):
        train("recoil", small_dataset, steps=10, betta=0.3)
    no_expert = dataclasses.replace(small_dataset, expert=None)
    with pytest.raises(ValueError, match="has no expert split"):
        train("recoil", no_expert, steps=10)
    with pytest.raises(ValueError, match="unknown f-divergence .kl-ish.; known: forward_kl"):
        train("recoil-eq15", small_dataset, steps=1, divergence="kl-ish")


def test_extraction_weights_match_the_tabular_rule():
    """Per-sample weights reproduce E_{d*}[h] on a tiny discrete example (unclipped)."""
    from agents.tabular.extraction import recoil_extraction_weights as tabular_weights

    rng = np.random.default_rng(0)
    d_e, d_r, d_star = (rng.dirichlet(np.ones(6)) for _ in range(3))
    beta = 0.4
    mixture = beta * d_e + (1 - beta) * d_r
    w = (beta * d_star + (1 - beta) * d_r) / mixture
    h = rng.standard_normal(6)
    w_e, w_r = recoil_extraction_weights(torch.tensor(w), torch.tensor(w), beta, clip_negative=False)
    per_sample = (d_e * w_e.numpy() * h).sum() + (d_r * w_r.numpy() * h).sum()
    np.testing.assert_allclose(per_sample, (d_star * h).sum(), rtol=1e-10)
    np.testing.assert_allclose((mixture * tabular_weights(w, d_e, d_r, beta) * h).sum(), (d_star * h).sum())


def test_cli_trains_and_prints_the_score(capsys, small_dataset, tmp_path):
    sizes = ",".join(f"{k}={v}" for k, v in SMALL.__dict__.items())
    assert train_cli(["bc", "--steps", "20", "--eval-every", "20", "--eval-episodes", "1", "--sizes", sizes,
                      "--out", str(tmp_path / "run"), "--set", "lr=0.001"]) == 0
    assert "normalized score" in capsys.readouterr().out
    assert train_cli(["nope", "--steps", "1", "--sizes", sizes]) == 2
    assert "Unknown algorithm" in capsys.readouterr().err
