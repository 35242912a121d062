"""IQ-Learn (Garg et al., 2021) offline, as its authors released it (``iq_learn/iq.py``
``iq_loss`` with the SAC agent of ``agent/sac.py`` and ``train_iq.py``'s ``iq_update``), the
offline mixture in the slot of the online replay ("policy") batch.

IQ-Learn is dual-Q for imitation with zero reward (paper Eq. 10, Lemma 1): a soft Q, with
``V(s) = Q(s, a~pi) - tau log pi(a|s)``, minimises

    E_{d^E}[y] + E_S[alpha f*(y/alpha) - y] + (value term),   y = gamma (1 - done) V'(s') - Q(s, a),

with f the Pearson chi-square of ``agents.divergences``: ``alpha f*(y/alpha) - y = y^2/(4 alpha)``,
so this is the released ``-E_E[Q - gamma V'] + 1/(4 alpha) E_S[(Q - gamma V')^2]`` and, for
``S = d^E``, exactly Eq. 10's ``E_{d^E}[alpha f*(y/alpha)]``. ``S`` is ``chi2_on``: "all" is
expert and offline samples (the released ``method.regularize=True`` of its MuJoCo scripts),
"expert" the expert ones (``method.chi=True`` of its offline scripts). Value terms
(``method.loss``): ``v0`` = (1 - gamma) E[V(s)], which the released code evaluates on the expert
batch's states rather than on d0 (its 128 initial states are never used), kept so;
``value_expert`` = E_{d^E}[V(s) - gamma (1 - done) V'(s')], Eq. 10's d0 term telescoped along
expert trajectories (Eq. 90-98); ``value`` the same over expert and offline samples. V' is the
target critic's. The actor is SAC's, ``E[tau log pi(a|s) - Q(s, a)]``, on expert states only
(``iq_update`` with ``offline=True``); Polyak averaging every step.

Defaults are the released MuJoCo settings (``conf/agent/sac.yaml``, ``conf/env/hopper.yaml``,
``scripts/run_mujoco.sh`` for Hopper): ``v0`` with the regulariser on all samples, one Q network
(``SingleQCritic``), temperature 1e-2 not learned (``learn_temp: false``), alpha 0.5, batch 256
per source, critic lr 3e-4, actor lr 3e-5, tau 0.005, gamma 0.99, 256-256 networks, raw
observations. The ReCOIL paper ran ``v0`` and ``value`` and kept the better one.

Differences from the released code, and why: the actor's log-std is clamped to [-5, 2] (released:
``tanh`` rescaled into [-5, 2]) and the networks keep torch's default initialisation (released:
orthogonal), as for every tanh-Gaussian policy of the package; the sampled actions that define V
in the critic's loss carry no gradient into the actor (the released code's gradient there is
cleared before the actor's step, so it is never used); samples are drawn with replacement.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass

import torch

from agents.divergences import get_divergence
from agents.algorithm import Algorithm
from agents.networks import TanhGaussianPolicy, TwinQ, adam, polyak
from agents.options import BATCH, DISCOUNT, LR, POLYAK, POSITIVE, WIDTH, option

VALUE_TERMS = ("v0", "value_expert", "value")
CHI2_SAMPLES = ("all", "expert")


@dataclass
class IQLearnConfig:
    value_term: str = option("v0", choices=VALUE_TERMS)  # run_mujoco.sh for Hopper/Walker2d; "value" for HalfCheetah/Ant
    chi2_on: str = option("all", choices=CHI2_SAMPLES)  # method.regularize=True (MuJoCo scripts); "expert": method.chi=True
    alpha: float = option(0.5, **POSITIVE)  # method.alpha: the regulariser is 1/(4 alpha) E[(Q - gamma V')^2]
    temperature: float = option(1e-2, **POSITIVE)  # agent.init_temp (ant: 1e-3), fixed
    gamma: float = option(0.99, **DISCOUNT)
    tau: float = option(0.005, **POLYAK)
    critic_lr: float = option(3e-4, **LR)
    actor_lr: float = option(3e-5, **LR)
    batch_size: int = option(256, **BATCH)
    hidden: int = option(256, **WIDTH)
    standardize: bool = False
    absorbing: bool = False


class IQLearn(Algorithm):
    Config = IQLearnConfig
    name = "iqlearn"
    compiled = ("critic_loss", "actor_loss")

    def __init__(self, obs_dim: int, act_dim: int, cfg: IQLearnConfig, total_steps: int):
        super().__init__(obs_dim, act_dim, cfg, total_steps)
        for option, value, choices in (("value_term", cfg.value_term, VALUE_TERMS),
                                       ("chi2_on", cfg.chi2_on, CHI2_SAMPLES)):
            if value not in choices:
                raise ValueError(f"iqlearn: {option} must be one of {', '.join(choices)}; got {value!r}")
        self.f = get_divergence("chi2")
        self.critic = TwinQ(obs_dim, act_dim, cfg.hidden, n=1)  # a single Q, as SingleQCritic
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.policy = TanhGaussianPolicy(obs_dim, act_dim, cfg.hidden)
        self.critic_opt = adam(self.critic.parameters(), lr=cfg.critic_lr)
        self.policy_opt = adam(self.policy.parameters(), lr=cfg.actor_lr)
        self.uses_offline = cfg.value_term == "value" or cfg.chi2_on == "all"
        self.batch_sizes = {"expert": cfg.batch_size, **({"offline": cfg.batch_size} if self.uses_offline else {})}

    def soft_value(self, critic: TwinQ, obs: torch.Tensor) -> torch.Tensor:
        """``V(s) = Q(s, a) - tau log pi(a|s)``, ``a ~ pi(.|s)`` (``SAC.getV``/``get_targetV``)."""
        with torch.no_grad():
            action, log_pi = self.policy.sample(obs)
        return critic(obs, action)[0] - self.cfg.temperature * log_pi

    def critic_loss(self, expert: dict, offline: dict | None) -> torch.Tensor:
        """The loss of the module docstring (Eq. 10 with ``f`` = chi-square; ``iq_loss``)."""
        cfg = self.cfg
        parts = [expert] + ([offline] if offline is not None else [])
        cat = lambda key: torch.cat([p[key] for p in parts])
        obs, n_e = cat("observations"), len(expert["observations"])
        with torch.no_grad():
            v_next = (1.0 - cat("terminals").float()) * cfg.gamma * self.soft_value(
                self.critic_target, cat("next_observations"))
        y = v_next - self.critic(obs, cat("actions"))[0]
        y_s = y if cfg.chi2_on == "all" else y[:n_e]
        loss = y[:n_e].mean() + (cfg.alpha * self.f.f_star(y_s / cfg.alpha) - y_s).mean()
        if cfg.value_term == "v0":
            return loss + (1 - cfg.gamma) * self.soft_value(self.critic, obs[:n_e]).mean()
        n = n_e if cfg.value_term == "value_expert" else len(obs)
        return loss + (self.soft_value(self.critic, obs[:n]) - v_next[:n]).mean()

    def actor_loss(self, obs: torch.Tensor) -> torch.Tensor:
        """SAC's actor loss ``E[tau log pi(a|s) - Q(s, a)]``, ``a ~ pi(.|s)`` reparameterised."""
        action, log_pi = self.policy.sample(obs)
        return (self.cfg.temperature * log_pi - self.critic(obs, action)[0]).mean()

    def update(self, batch: dict) -> dict[str, torch.Tensor]:
        expert = batch["expert"]
        loss_q = self.critic_loss(expert, batch.get("offline"))
        self.critic_opt.zero_grad(set_to_none=True)
        loss_q.backward()
        self.critic_opt.step()

        loss_pi = self.actor_loss(expert["observations"])
        self.policy_opt.zero_grad(set_to_none=True)
        loss_pi.backward()
        self.policy_opt.step()
        polyak(self.critic_target, self.critic, self.cfg.tau)
        return {"critic_loss": loss_q.detach(), "actor_loss": loss_pi.detach()}

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        return self.policy.act(obs)
