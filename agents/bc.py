"""Behaviour cloning: maximum likelihood on the expert split (``bc``) or on the whole
offline mixture (``bc-all``, SMODICE's BC baseline)."""
from __future__ import annotations

from dataclasses import dataclass

import torch

from agents.algorithm import Algorithm
from agents.losses import weighted_log_likelihood_loss
from agents.networks import GaussianPolicy, adam
from agents.options import BATCH, LR, WIDTH, option


@dataclass
class BCConfig:
    lr: float = option(3e-4, **LR)
    batch_size: int = option(256, **BATCH)
    hidden: int = option(256, **WIDTH)
    standardize: bool = False


class BC(Algorithm):
    Config = BCConfig
    name = "bc"
    source = "expert"
    fused = {"loss": "policy"}
    batch_keys = ("observations", "actions")

    def __init__(self, obs_dim: int, act_dim: int, cfg: BCConfig, total_steps: int):
        super().__init__(obs_dim, act_dim, cfg, total_steps)
        self.policy = GaussianPolicy(obs_dim, act_dim, cfg.hidden)
        self.optimizer = adam(self.policy.parameters(), lr=cfg.lr)
        self.batch_sizes = {self.source: cfg.batch_size}

    @classmethod
    def reads_offline(cls, cfg: BCConfig) -> bool:
        return cls.source == "offline" or cfg.standardize

    def loss(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Negative log-likelihood of the data's actions (Eq. 44 with d* the data itself)."""
        return weighted_log_likelihood_loss(self.policy, obs, actions, torch.ones(len(obs)))

    def update(self, batch: dict) -> dict[str, torch.Tensor]:
        data = batch[self.source]
        loss = self.loss(data["observations"], data["actions"])
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        return {"policy_loss": loss.detach()}

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        return self.policy.act(obs)


class BCAll(BC):
    name = "bc-all"
    source = "offline"
