"""RCE (Eysenbach et al., 2021) on TD3+BC, as SMODICE's authors released it (``rce_pytorch.py``,
``RCE_TD3_BC``, run by ``run_oil_examples_kitchen.py`` / ``run_oil_antmaze.py --algo_type rce``).

The critics are classifiers ``C(s, a) = sigmoid(logit)`` of "the future reaches an expert
(success) state"; the expert split's states are the success examples, paired with the target
actor's actions. Recursive classification: ``w = C'/(1 - C')`` at ``(s', pi'(s') + noise)``,
then a weighted BCE on ``[offline pairs; success pairs]`` with targets
``[gamma w / (gamma w + 1); 1]`` and weights ``[1 + gamma w; 1 - gamma]`` (RCE paper Eq. 9-10,
as the released comments say). No reward is used, the dataset's included.

Defaults are the released ones: TD3+BC's constructor defaults, batch 512 offline + 512 success
states, standardised observations and no absorbing state (the RCE runners' ``absorbing_state``
default is False). As released, the target ignores ``terminals``: the classifier's own value at
a terminal next state stands in for it. Differences from the released code: the BCE is taken
on the logits (``binary_cross_entropy_with_logits``: the same loss, without the ``log``
clamp at -100 that ``binary_cross_entropy`` on sigmoid outputs needs); the released RCE runners
also train a discriminator that RCE never reads, which is skipped; observations are standardised
with ``std`` floored at 1e-3 where the released code divides by ``std + 1e-10``; those of
``agents.td3bc``.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch.nn import functional as F

from agents.algorithm import Algorithm
from agents.td3bc import TD3BC, TD3BCConfig


@dataclass
class RCEConfig(TD3BCConfig):
    absorbing: bool = False


class RCE(Algorithm):
    Config = RCEConfig
    name = "rce"
    compiled = ("critic_loss", "actor_loss")

    def __init__(self, obs_dim: int, act_dim: int, cfg: RCEConfig, total_steps: int):
        super().__init__(obs_dim, act_dim, cfg, total_steps)
        self.td3bc = TD3BC(obs_dim, act_dim, cfg, q_value=torch.sigmoid)
        self.batch_sizes = {"offline": cfg.batch_size, "expert": cfg.batch_size}

    def critic_loss(self, offline: dict, success_obs: torch.Tensor) -> torch.Tensor:
        """The recursive classification loss (RCE Eq. 10; ``RCE_TD3_BC.train_step``), summed over
        the two critics, each a weighted mean over the ``2 n`` pairs."""
        gamma, n = self.cfg.gamma, len(offline["observations"])
        with torch.no_grad():
            c_next = torch.sigmoid(self.td3bc.target_q(offline["next_observations"])).min(0).values
            w = c_next / (1 - c_next + 1e-5)  # RCE Eq. 9; the 1e-5 is the released guard against C' = 1
            targets = torch.cat([gamma * w / (gamma * w + 1), torch.ones(n, device=w.device)])
            weights = torch.cat([1 + gamma * w, torch.full((n,), 1 - gamma, device=w.device)])
            success_actions = self.td3bc.actor_target(success_obs)
        logits = self.td3bc.critic(torch.cat([offline["observations"], success_obs]),
                                 torch.cat([offline["actions"], success_actions]))
        bce = F.binary_cross_entropy_with_logits(logits, targets.expand_as(logits), reduction="none")
        return (weights * bce).mean(1).sum()

    def actor_loss(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """TD3+BC's actor loss on the classifier's probability (``TD3BC.actor_loss``)."""
        return self.td3bc.actor_loss(obs, actions)

    def update(self, batch: dict) -> dict[str, torch.Tensor]:
        offline = batch["offline"]
        loss = self.critic_loss(offline, batch["expert"]["observations"])
        return self.td3bc.update(loss, offline["observations"], offline["actions"], self.actor_loss)

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        return self.td3bc.actor(obs)
