"""The expert-vs-offline discriminator shared by SMODICE and ORIL, and the pretraining phase
both run it in (SMODICE's released ``discriminator_pytorch.py`` and ``run_oil_observations.py``).

The released scripts train the discriminator first (``disc_iterations`` = 1000 epochs over the
expert data in batches of 256, i.e. about 4000 steps on one 1000-step trajectory) and then
freeze it; it is never co-trained. Here the first ``disc_steps`` updates of the training loop
train only the discriminator and every later update trains the agent on its frozen reward, so
a checkpoint taken in either phase resumes exactly.

Differences from the released code, and why:

* Released ``run_oil_observations.py`` always builds ``Discriminator_SA`` and trains it on
  observations only: ``--state`` is parsed with ``type=bool``, so every value given to it is
  True, and ``expert_input`` holds observations whatever the flag (a state-action run would fail
  on the layer sizes). The Table 1 runs of SMODICE and ORIL therefore used D(s): the default here
  (``state_only=False`` gives D(s, a), one MLP on ``concat(s, a)``, an option the released code
  does not reach).
* Its optimiser holds only ``trunk``: the first layer (``state_trunk``, obs -> 256, tanh) stays at
  its random initialisation. That is the default here too (``train_first_layer=False``, our first
  ``nn.Linear``: the same shapes); ``train_first_layer=True`` trains every layer, as the GAIL
  discriminator it was adapted from does.
* Batches are drawn uniformly with replacement (the loop's sampler), not in shuffled epochs.
* The reward is the logit itself; the released ``log sigma(d) - log(1 - sigma(d))`` is the
  same number but overflows to inf once ``sigma(d)`` rounds to 1.
* ``disc_steps`` counts against the loop's ``steps``: ``steps=1_000_000`` trains the agent for
  ``1_000_000 - disc_steps`` updates (the released scripts run 1M agent updates after it).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F

from agents.algorithm import Algorithm, Stateful
from agents.networks import adam, mlp
from agents.options import BATCH, LR, NON_NEGATIVE, WIDTH, option


@dataclass
class DiscriminatorOptions:
    state_only: bool = True  # D(s), what the released runs used (module docstring); False: D(s, a)
    train_first_layer: bool = False  # released: only the trunk after the first layer is trained
    disc_steps: int = option(4000, ge=0, le=100_000_000)  # 1000 epochs x ceil(1000 expert transitions / 256 per batch)
    disc_batch_size: int = option(256, **BATCH)  # per source, as the released DataLoaders
    disc_lr: float = option(3e-4, **LR)
    grad_penalty: float = option(10.0, **NON_NEGATIVE)
    disc_hidden: int = option(256, **WIDTH)


class Discriminator(Stateful):
    """``D(x) = sigma(MLP_tanh(x))`` trained to output 1 on expert inputs and 0 on offline ones;
    its logit estimates ``log d^E(x) / d^O(x)``. ``x`` is the state (with its absorbing
    indicator, when the data has one) or the state-action pair."""

    state_values = ("steps", "last_loss")

    def __init__(self, obs_dim: int, act_dim: int, opts: DiscriminatorOptions):
        self.opts = opts
        self.net = mlp(obs_dim if opts.state_only else obs_dim + act_dim, 1, opts.disc_hidden, activation=nn.Tanh,
                       fp32_head=True)  # its logit is the reward, a log-ratio
        if not opts.train_first_layer:
            self.net[0].requires_grad_(False)  # stays at its random initialisation, as released
        self.optimizer = adam([p for p in self.net.parameters() if p.requires_grad], lr=opts.disc_lr)
        self.steps = 0
        self.last_loss = torch.zeros(())

    @property
    def pretraining(self) -> bool:
        return self.steps < self.opts.disc_steps

    @property
    def batch_sizes(self) -> dict[str, int]:
        return {"expert": self.opts.disc_batch_size, "offline": self.opts.disc_batch_size}

    def inputs(self, transitions: dict) -> torch.Tensor:
        if self.opts.state_only:
            return transitions["observations"]
        return torch.cat([transitions["observations"], transitions["actions"]], -1)

    def logits(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x).squeeze(-1)

    def loss(self, expert_x: torch.Tensor, offline_x: torch.Tensor) -> torch.Tensor:
        """``BCE(D(x_E), 1) + BCE(D(x_O), 0) + lambda E[(||grad_x D(x_hat)||_2 - 1)^2]`` with
        ``x_hat = u x_E + (1 - u) x_O``, ``u ~ U(0, 1)`` per pair (``discriminator_pytorch.py``,
        ``update`` and ``compute_grad_pen``; the penalty of WGAN-GP). The penalty is on the
        logit, as released. Needs batches of equal size."""
        logits = self.logits(torch.cat([expert_x, offline_x]))
        n = len(expert_x)
        bce = (F.binary_cross_entropy_with_logits(logits[:n], torch.ones_like(logits[:n]))
               + F.binary_cross_entropy_with_logits(logits[n:], torch.zeros_like(logits[n:])))
        u = torch.rand(n, 1, device=expert_x.device)
        mixed = (u * expert_x + (1 - u) * offline_x).requires_grad_(True)
        grad, = torch.autograd.grad(self.logits(mixed).sum(), mixed, create_graph=True)
        return bce + self.opts.grad_penalty * (grad.norm(dim=1) - 1).pow(2).mean()

    def update(self, batch: dict) -> torch.Tensor:
        loss = self.loss(self.inputs(batch["expert"]), self.inputs(batch["offline"]))
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        self.steps += 1
        self.last_loss = loss.detach()
        return self.last_loss

    @torch.no_grad()
    def reward(self, transitions: dict) -> torch.Tensor:
        """``log D / (1 - D)``, the logit: approximately ``log d^E / d^O`` (``predict_reward``)."""
        return self.logits(self.inputs(transitions))


class DiscriminatorRewardAlgorithm(Algorithm):
    """Base of SMODICE and ORIL: while the discriminator is pretraining, an update trains only
    it (on ``disc_batch_size`` expert and offline samples); afterwards ``agent_update`` trains
    the agent on the offline batch with the frozen discriminator's reward in place of the
    environment's.

    Subclasses set ``self.discriminator``, ``self.agent_batch_sizes`` and ``log_keys`` (the
    agent's log names: every update returns the same keys, so the log's columns never change;
    the agent's read 0 during pretraining, ``disc_loss`` keeps its final value after it)."""

    discriminator: Discriminator
    agent_batch_sizes: dict[str, int]
    log_keys: tuple[str, ...]

    @property
    def batch_sizes(self) -> dict[str, int]:
        return self.discriminator.batch_sizes if self.discriminator.pretraining else self.agent_batch_sizes

    def agent_update(self, batch: dict, reward: torch.Tensor) -> dict[str, torch.Tensor]:
        raise NotImplementedError

    def frozen_reward(self, offline: dict) -> torch.Tensor:
        """The frozen discriminator's reward on the offline batch: a method of the algorithm so
        that ``compile=True`` can compile it (its tanh layers run eagerly in bf16 otherwise)."""
        return self.discriminator.reward(offline)

    def update(self, batch: dict) -> dict[str, torch.Tensor]:
        if self.discriminator.pretraining:
            disc_loss = self.discriminator.update(batch)
            return {**{key: torch.zeros(()) for key in self.log_keys}, "disc_loss": disc_loss}
        logs = self.agent_update(batch, self.frozen_reward(batch["offline"]))
        return {**logs, "disc_loss": self.discriminator.last_loss}
