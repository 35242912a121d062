"""The dual-V base of IV-Learn and ``recoil-eq15``: a value network trained on a dual-V objective
of the chosen f, and a policy extracted from its ratio by weighted BC."""
from __future__ import annotations

import torch

from agents.algorithm import Algorithm
from agents.divergences import get_divergence
from agents.losses import weighted_log_likelihood_loss
from agents.networks import GaussianPolicy, ValueNet, adam


class DualV(Algorithm):
    """A value network trained on a dual-V objective of the chosen f, and a policy extracted
    from the ratio ``f_p*'(y / alpha)`` (Eq. 9 / 58) by weighted BC (App. A.1.3, Method 1).
    Subclasses give the objective (``value_loss``) and the weights (``update``)."""

    compiled = ("value_loss", "policy_loss")

    def __init__(self, obs_dim: int, act_dim: int, cfg, total_steps: int):
        super().__init__(obs_dim, act_dim, cfg, total_steps)
        self.f = get_divergence(cfg.divergence)
        self.value = ValueNet(obs_dim, cfg.hidden)
        self.policy = GaussianPolicy(obs_dim, act_dim, cfg.hidden)
        self.value_opt = adam(self.value.parameters(), lr=cfg.value_lr)
        self.policy_opt = adam(self.policy.parameters(), lr=cfg.policy_lr)

    def step(self, loss_v: torch.Tensor, obs: torch.Tensor, actions: torch.Tensor,
             weights_of) -> tuple[torch.Tensor, torch.Tensor]:
        """One value step on ``loss_v``, then one weighted-BC step with ``weights_of()``
        (called after the value step, as in the released code's order)."""
        self.value_opt.zero_grad(set_to_none=True)
        loss_v.backward()
        self.value_opt.step()
        weights = weights_of()
        loss_pi = self.policy_loss(obs, actions, weights)
        self.policy_opt.zero_grad(set_to_none=True)
        loss_pi.backward()
        self.policy_opt.step()
        return loss_pi.detach(), weights

    def policy_loss(self, obs: torch.Tensor, actions: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        """Weighted BC, ``-E[w log pi(a|s)]`` (Eq. 45, Appendix A.1.3 Method 1)."""
        return weighted_log_likelihood_loss(self.policy, obs, actions, weights)

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        return self.policy.act(obs)
