"""Losses shared by several algorithms (each algorithm's own stay in its file, beside its update)."""
from __future__ import annotations

import torch
from torch import nn


def weighted_log_likelihood_loss(policy: nn.Module, obs: torch.Tensor, actions: torch.Tensor,
                                 weights: torch.Tensor) -> torch.Tensor:
    """``-E[w log pi(a|s)]``: weighted behaviour cloning (Eq. 45, Appendix A.1.3 Method 1)."""
    return -(weights.detach() * policy.log_prob(obs, actions)).mean()
