"""The baselines SMODICE, ORIL, RCE and IQ-Learn at small sizes: the shared discriminator, the
losses against the released formulas, SMODICE's weights, default batches, options, and that no
imitation method reads the dataset's reward. (Training, evaluation, checkpoints and exact resume
through the loop are in test_agents.py, parametrised over every registered algorithm.)"""
from __future__ import annotations

import math

import pytest
import torch
from torch.nn import functional as F

from agents import ALGORITHMS, train
from agents.data import prepare
from agents.discriminator import Discriminator, DiscriminatorOptions

BASELINES = ("smodice", "oril", "rce", "iqlearn")
FIELDS = ("observations", "actions", "next_observations", "terminals")


@pytest.fixture(autouse=True)
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def auc(positive: torch.Tensor, negative: torch.Tensor) -> float:
    """P(score of a positive > score of a negative), by ranks (Mann-Whitney U)."""
    ranks = torch.cat([positive, negative]).argsort().argsort().double() + 1
    n_p, n_n = len(positive), len(negative)
    return float((ranks[:n_p].sum() - n_p * (n_p + 1) / 2) / (n_p * n_n))


def build(name: str, dataset, **options):
    cls = ALGORITHMS[name]
    cfg = cls.Config(**options)
    data = prepare(dataset, getattr(cfg, "standardize", False), getattr(cfg, "absorbing", False))
    return cls(data.obs_dim, data.act_dim, cfg, 100), data


def test_discriminator_separates_expert_from_random_states(small_dataset):
    data = prepare(small_dataset, standardize=True)
    offline = data.offline
    g = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    expert = offline.observations[offline.is_expert]
    random = offline.observations[~offline.is_expert]
    expert, random = expert[torch.randperm(len(expert), generator=g)], random[torch.randperm(len(random), generator=g)]
    n_e, n_r = len(expert) // 2, len(random) // 2  # train on one half of each, score the other
    disc = Discriminator(data.obs_dim, data.act_dim, DiscriminatorOptions(disc_batch_size=64))
    for _ in range(100):
        disc.update({"expert": {"observations": expert[torch.randint(0, n_e, (64,), generator=g)]},
                     "offline": {"observations": random[torch.randint(0, n_r, (64,), generator=g)]}})
    with torch.no_grad():
        held_out = auc(disc.logits(expert[n_e:]), disc.logits(random[n_r:]))
    assert held_out > 0.9, held_out  # measured 0.98-0.99 over seeds 0-3


def test_smodice_weights_concentrate_on_expert_transitions(small_dataset):
    torch.manual_seed(0)
    smodice, data = build("smodice", small_dataset, batch_size=128, disc_batch_size=64, disc_steps=150)
    g = torch.Generator().manual_seed(0)
    for _ in range(350):
        smodice.update(data.sample(smodice.batch_sizes, g))
    assert not smodice.discriminator.pretraining
    w = smodice.importance_weights({k: getattr(data.offline, k) for k in FIELDS})
    is_expert = data.offline.is_expert
    w_expert, w_random = w[is_expert].mean().item(), w[~is_expert].mean().item()
    assert w_expert > 3 * w_random, (w_expert, w_random)  # measured 10.7-13.1x over seeds 0-3


def test_smodice_losses_are_the_released_formulas():
    """smodice_pytorch.py: KL loss log E[exp e], weights exp(e); chi: E[e^2/2 + e], relu(e + 1)."""
    torch.manual_seed(0)
    e, v0 = torch.randn(64, dtype=torch.float64) * 3, torch.randn(64, dtype=torch.float64)
    cls = ALGORITHMS["smodice"]
    kl, chi = (cls(5, 2, cls.Config(divergence=f), 1) for f in ("reverse_kl", "chi2"))
    base = 0.01 * v0.mean()
    torch.testing.assert_close(kl.value_loss(v0, e), base + torch.log(torch.exp(e).mean()))
    torch.testing.assert_close(kl.weights_from_residual(e), torch.exp(e))
    torch.testing.assert_close(chi.value_loss(v0, e), base + (0.5 * e ** 2 + e).mean())
    torch.testing.assert_close(chi.weights_from_residual(e), torch.relu(e + 1))
    # The normalised KL form stays finite where exp(e) overflows.
    assert math.isfinite(kl.value_loss(v0.float(), torch.full((4,), 200.0)).item())


def test_rce_loss_is_the_released_bce_on_sigmoid_critics(small_dataset):
    rce, data = build("rce", small_dataset, batch_size=32)
    batch = data.sample(rce.batch_sizes, torch.Generator().manual_seed(0))
    offline, success = batch["offline"], batch["expert"]["observations"]
    torch.manual_seed(1)
    ours = rce.critic_loss(offline, success)
    torch.manual_seed(1)  # the same target-policy noise
    with torch.no_grad():
        q_next = torch.sigmoid(rce.td3bc.target_q(offline["next_observations"])).min(0).values
        w = q_next / (1 - q_next + 1e-5)
        targets = torch.cat([0.99 * w / (0.99 * w + 1), torch.ones(32)])
        weights = torch.cat([1 + 0.99 * w, 0.01 * torch.ones(32)])
        q1, q2 = torch.sigmoid(rce.td3bc.critic(torch.cat([offline["observations"], success]),
                                              torch.cat([offline["actions"], rce.td3bc.actor_target(success)])))
    released = F.binary_cross_entropy(q1, targets, weight=weights) + F.binary_cross_entropy(q2, targets, weight=weights)
    torch.testing.assert_close(ours.detach(), released, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("value_term,chi2_on", [("v0", "all"), ("value", "all"), ("value_expert", "expert")])
def test_iqlearn_loss_is_the_released_iq_loss(small_dataset, value_term, chi2_on):
    iq, data = build("iqlearn", small_dataset, batch_size=32, value_term=value_term, chi2_on=chi2_on)
    # A deterministic policy sample, so both sides see the same V whatever order they sample in.
    iq.policy.sample = lambda obs: (iq.policy.act(obs), iq.policy.log_prob(obs, iq.policy.act(obs)))
    with torch.no_grad():  # a target critic that differs from the critic
        for p in iq.critic_target.parameters():
            p.add_(0.1 * torch.randn_like(p))
    batch = data.sample({"expert": 32, "offline": 32}, torch.Generator().manual_seed(0))
    offline = batch["offline"] if iq.uses_offline else None
    ours = iq.critic_loss(batch["expert"], offline)

    # iq.py iq_loss with use_target=True and a single Q critic (order: expert, then policy slot).
    parts = [batch["expert"]] + ([offline] if offline is not None else [])
    obs, actions, next_obs, done = (torch.cat([p[k] for p in parts]) for k in FIELDS)
    is_expert = torch.arange(len(obs)) < 32

    def get_v(critic, s):
        a, log_pi = iq.policy.sample(s)
        return critic(s, a)[0] - 0.01 * log_pi

    with torch.no_grad():
        y = (1 - done.float()) * 0.99 * get_v(iq.critic_target, next_obs)
        current_q, current_v = iq.critic(obs, actions)[0], get_v(iq.critic, obs)
        loss = -(current_q - y)[is_expert].mean()
        loss += {"v0": 0.01 * get_v(iq.critic, obs[is_expert]).mean(),
                 "value": (current_v - y).mean(),
                 "value_expert": (current_v - y)[is_expert].mean()}[value_term]
        chi2 = (current_q - y) ** 2
        loss += 1 / (4 * 0.5) * (chi2.mean() if chi2_on == "all" else chi2[is_expert].mean())
    torch.testing.assert_close(ours.detach(), loss, rtol=1e-5, atol=1e-5)


def released_defaults(name: str) -> dict[str, int]:
    return {"smodice": {"offline": 512, "initial": 512}, "oril": {"offline": 512},
            "rce": {"offline": 512, "expert": 512}, "iqlearn": {"expert": 256, "offline": 256}}[name]


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
@pytest.mark.parametrize("name", BASELINES)
def test_every_baseline_updates_at_its_default_batch(name, precision, small_dataset):
    options = {"disc_steps": 1} if name in ("smodice", "oril") else {}
    torch.manual_seed(0)
    algorithm, data = build(name, small_dataset, **options)
    g = torch.Generator().manual_seed(0)
    autocast = torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16")
    if name in ("smodice", "oril"):
        assert algorithm.batch_sizes == {"expert": 256, "offline": 256}  # the discriminator's
        with autocast:
            algorithm.update(data.sample(algorithm.batch_sizes, g))
    assert algorithm.batch_sizes == released_defaults(name)
    for _ in range(2):  # TD3+BC's actor steps every second update
        batch = data.sample(algorithm.batch_sizes, g)
        with autocast:
            logs = algorithm.update(batch)
    assert all(torch.isfinite(v) and v.dtype == torch.float32 for v in logs.values()), logs
    if name in ("oril", "rce"):
        assert logs["actor_loss"] != 0


@pytest.mark.parametrize("name", BASELINES)
def test_the_dataset_reward_is_never_read(name, small_dataset):
    def run(scramble: bool):
        torch.manual_seed(0)
        options = {"disc_steps": 2, "disc_batch_size": 16} if name in ("smodice", "oril") else {}
        algorithm, data = build(name, small_dataset, batch_size=16, **options)
        g, noise = torch.Generator().manual_seed(0), torch.Generator().manual_seed(1)
        for _ in range(5):
            batch = data.sample(algorithm.batch_sizes, g)
            if scramble:
                batch = {key: {**part, "rewards": 100 * torch.randn(part["rewards"].shape, generator=noise)}
                         if isinstance(part, dict) else part for key, part in batch.items()}
            logs = algorithm.update(batch)
        with torch.no_grad():
            return logs, algorithm.act(data.offline.observations[:50])

    (logs, actions), (logs_scrambled, actions_scrambled) = run(False), run(True)
    assert logs.keys() == logs_scrambled.keys()
    assert all(torch.equal(logs[k], logs_scrambled[k]) for k in logs)
    assert torch.equal(actions, actions_scrambled)


@pytest.mark.parametrize("name,options", [
    ("smodice", {"divergence": "chi2", "state_only": False}),
    ("oril", {"state_only": False}),
    ("iqlearn", {"value_term": "value"}),
    ("iqlearn", {"value_term": "value_expert", "chi2_on": "expert"}),
], ids=["smodice-chi2-sa", "oril-sa", "iqlearn-value", "iqlearn-value_expert"])
def test_options_train_through_the_loop(name, options, small_dataset):
    if name in ("smodice", "oril"):
        options = {**options, "disc_steps": 10, "disc_batch_size": 32}
    history = train(name, small_dataset, steps=30, eval_every=30, eval_episodes=1, progress=False,
                    batch_size=32, **options)
    assert all(math.isfinite(v) for v in history[-1].values()), history[-1]


def test_bad_baseline_options_fail_clearly(small_dataset):
    with pytest.raises(ValueError, match="smodice: divergence must be 'reverse_kl' or 'chi2'"):
        train("smodice", small_dataset, steps=1, divergence="hellinger")
    with pytest.raises(ValueError, match="iqlearn: value_term must be one of v0, value_expert, value"):
        train("iqlearn", small_dataset, steps=1, value_term="vo")
    with pytest.raises(ValueError, match="iqlearn: chi2_on must be one of all, expert"):
        train("iqlearn", small_dataset, steps=1, chi2_on="policy")


def test_td3bc_actor_and_targets_step_every_policy_freq_updates(small_dataset):
    rce, data = build("rce", small_dataset, batch_size=16, policy_freq=3)
    g = torch.Generator().manual_seed(0)
    snapshot = lambda: [p.clone() for m in (rce.td3bc.actor, rce.td3bc.actor_target, rce.td3bc.critic_target)
                        for p in m.parameters()]
    before = snapshot()
    for step in range(1, 4):
        rce.update(data.sample(rce.batch_sizes, g))
        moved = [not torch.equal(a, b) for a, b in zip(before, snapshot())]
        assert all(moved) if step == 3 else not any(moved), step
