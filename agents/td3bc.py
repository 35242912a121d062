"""TD3+BC (Fujimoto & Gu, 2021), the offline RL core of ORIL and RCE as SMODICE's authors ran
them (``oril_pytorch.py``, ``rce_pytorch.py``: the two files are the same TD3+BC but for the
critic's loss and its sigmoid heads). The caller supplies the critic's loss; this module owns
the actor, the twin critic, their targets, the delayed actor step and the Polyak updates.

Differences from the released code, and why: the twin critic is one batched ensemble
(``TwinQ``) rather than two separate MLPs (the same functions, one matmul per layer); the
actor has no ``max_action`` scale (it is 1 on every task here).
"""
from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Callable

import torch
from torch.nn import functional as F

from agents.algorithm import Stateful
from agents.networks import DeterministicActor, TwinQ, adam, polyak
from agents.options import BATCH, DISCOUNT, LR, NON_NEGATIVE, POLYAK, POSITIVE, WIDTH, option


@dataclass
class TD3BCConfig:
    """The released ``ORIL`` / ``RCE_TD3_BC`` constructor defaults (TD3+BC's own), with the
    batch of SMODICE's scripts (512; TD3+BC's paper used 256) and their data pipeline:
    observations standardised by the mixture's statistics, absorbing states added."""

    gamma: float = option(0.99, **DISCOUNT)
    tau: float = option(0.005, **POLYAK)
    policy_noise: float = option(0.2, **NON_NEGATIVE)
    noise_clip: float = option(0.5, **NON_NEGATIVE)
    policy_freq: int = option(2, ge=1, le=1_000_000)
    alpha: float = option(2.5, **POSITIVE)  # lambda = alpha / mean|Q| in the actor's loss
    actor_lr: float = option(3e-4, **LR)
    critic_lr: float = option(3e-4, **LR)
    batch_size: int = option(512, **BATCH)
    hidden: int = option(256, **WIDTH)
    standardize: bool = True
    absorbing: bool = True


class TD3BC(Stateful):
    """The TD3+BC networks and steps. ``q_value`` maps the critic's raw output to the value the
    actor maximises (identity for a regression critic, ``torch.sigmoid`` for RCE's classifier
    critics, whose raw outputs are logits)."""

    state_values = ("iterations", "last_actor_loss")

    def __init__(self, obs_dim: int, act_dim: int, cfg: TD3BCConfig,
                 q_value: Callable[[torch.Tensor], torch.Tensor] = lambda q: q):
        self.cfg, self.q_value = cfg, q_value
        self.actor = DeterministicActor(obs_dim, act_dim, cfg.hidden)
        self.critic = TwinQ(obs_dim, act_dim, cfg.hidden)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.actor_opt = adam(self.actor.parameters(), lr=cfg.actor_lr)
        self.critic_opt = adam(self.critic.parameters(), lr=cfg.critic_lr)
        self.iterations = 0
        # The actor steps every policy_freq updates; the others report its last loss.
        self.last_actor_loss = torch.zeros(())

    @torch.no_grad()
    def target_q(self, next_obs: torch.Tensor) -> torch.Tensor:
        """Both target critics' raw outputs ``[2, batch]`` at ``(s', pi'(s') + clip(noise))``:
        TD3's target policy smoothing."""
        cfg = self.cfg
        action = self.actor_target(next_obs)
        noise = (torch.randn_like(action) * cfg.policy_noise).clamp(-cfg.noise_clip, cfg.noise_clip)
        return self.critic_target(next_obs, (action + noise).clamp(-1.0, 1.0))

    def actor_loss(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """``-lambda E[Q_1(s, pi(s))] + E[(pi(s) - a)^2]``, ``lambda = alpha / E|Q_1|``: the TD3+BC
        actor loss of ``oril_pytorch.py``/``rce_pytorch.py`` ``train_step`` (the squared error is
        averaged over action dimensions too, as released)."""
        pi = self.actor(obs)
        q = self.q_value(self.critic(obs, pi)[0])
        lam = self.cfg.alpha / q.abs().mean().detach()
        return -lam * q.mean() + F.mse_loss(pi, actions)

    def update(self, critic_loss: torch.Tensor, obs: torch.Tensor, actions: torch.Tensor,
               actor_loss: Callable[[torch.Tensor, torch.Tensor], torch.Tensor]) -> dict[str, torch.Tensor]:
        """One critic step on ``critic_loss``; every ``policy_freq``-th call also the actor step on
        ``actor_loss(obs, actions)`` (``self.actor_loss`` through the algorithm's own method, which
        ``compile=True`` compiles), then Polyak updates of both targets."""
        cfg = self.cfg
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_opt.step()
        self.iterations += 1
        if self.iterations % cfg.policy_freq == 0:
            loss = actor_loss(obs, actions)
            self.actor_opt.zero_grad(set_to_none=True)
            loss.backward()
            self.actor_opt.step()
            polyak(self.critic_target, self.critic, cfg.tau)
            polyak(self.actor_target, self.actor, cfg.tau)
            self.last_actor_loss = loss.detach()
        return {"critic_loss": critic_loss.detach(), "actor_loss": self.last_actor_loss}
