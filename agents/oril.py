"""ORIL (Zolna et al., 2020) as SMODICE's authors released it: TD3+BC trained on the reward of
a pretrained, frozen discriminator (``oril_pytorch.py`` run by ``run_oil_observations.py
--algo_type oril``).

The reward is the discriminator's logit ``log D / (1 - D)`` on the offline batch (state-only by
default, ``state_only=False`` for D(s, a)); the dataset's reward is never read. Defaults are the
released ones: TD3+BC's constructor defaults, batch 512, the discriminator of
``agents.discriminator``, and SMODICE's data pipeline (standardised observations, absorbing
states). The defaults (D(s), first layer untrained) are what the released scripts run and what
the results use; the ReCOIL paper's Appendix C says "ORIL and RCE share the same state-action
based discriminator as in SMODICE": ``state_only=False`` is that option.
Differences from the released code: those of ``agents.discriminator`` and
``agents.td3bc``; observations are standardised with ``std`` floored at 1e-3
(``observation_stats``) where the released code divides by ``std + 1e-10``.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from agents.discriminator import Discriminator, DiscriminatorOptions, DiscriminatorRewardAlgorithm
from agents.td3bc import TD3BC, TD3BCConfig


@dataclass
class ORILConfig(TD3BCConfig, DiscriminatorOptions):
    pass


class ORIL(DiscriminatorRewardAlgorithm):
    Config = ORILConfig
    name = "oril"
    compiled = ("critic_loss", "actor_loss", "frozen_reward")
    log_keys = ("critic_loss", "actor_loss")

    def __init__(self, obs_dim: int, act_dim: int, cfg: ORILConfig, total_steps: int):
        super().__init__(obs_dim, act_dim, cfg, total_steps)
        self.discriminator = Discriminator(obs_dim, act_dim, cfg)
        self.td3bc = TD3BC(obs_dim, act_dim, cfg)
        self.agent_batch_sizes = {"offline": cfg.batch_size}

    def critic_loss(self, offline: dict, reward: torch.Tensor) -> torch.Tensor:
        """TD3's clipped double-Q regression ``sum_i E[(Q_i(s, a) - y)^2]``,
        ``y = r + gamma (1 - done) min_j Q'_j(s', a~')`` with ``r`` the discriminator's reward
        (``oril_pytorch.py``, ``ORIL.train_step``)."""
        not_done = 1.0 - offline["terminals"].float()
        target = reward + self.cfg.gamma * not_done * self.td3bc.target_q(offline["next_observations"]).min(0).values
        q = self.td3bc.critic(offline["observations"], offline["actions"])
        return (q - target).pow(2).mean(1).sum()

    def actor_loss(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """TD3+BC's actor loss (``TD3BC.actor_loss``)."""
        return self.td3bc.actor_loss(obs, actions)

    def agent_update(self, batch: dict, reward: torch.Tensor) -> dict[str, torch.Tensor]:
        offline = batch["offline"]
        return self.td3bc.update(self.critic_loss(offline, reward), offline["observations"], offline["actions"],
                                 self.actor_loss)

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        return self.td3bc.actor(obs)
