"""Networks shared by every algorithm: MLPs, twin critics, and the two policy families."""
from __future__ import annotations

import torch
from torch import nn

# TwinQ and orthogonal_init are the zoo's SAC's too: the algorithms take every network from here.
from imitate_data.nn import (LOG_STD_MAX, LOG_STD_MIN, FP32Linear, TwinQ, gaussian_log_density,  # noqa: F401
                             orthogonal_init, tanh_log_det)

ACTION_EPS = 1e-5  # actions are clipped to +-(1 - eps) before atanh / log-probabilities


def mlp(in_dim: int, out_dim: int, hidden: int = 256, depth: int = 2, activation=nn.ReLU,
        fp32_head: bool = False, layernorm: bool = False) -> nn.Sequential:
    """``depth`` hidden layers of ``hidden`` units. ``fp32_head``: the output layer computes in
    float32 under bf16 autocast (for outputs that enter TD, dual or log-ratio losses).
    ``layernorm``: LayerNorm before each activation (the released ReCOIL's V option)."""
    layers: list[nn.Module] = []
    for i in range(depth):
        layers.append(nn.Linear(in_dim if i == 0 else hidden, hidden))
        if layernorm:
            layers.append(nn.LayerNorm(hidden))
        layers.append(activation())
    layers.append((FP32Linear if fp32_head else nn.Linear)(hidden, out_dim))
    return nn.Sequential(*layers)


class ValueNet(nn.Module):
    """``V(s)``, float32 out of a float32 output layer even under bf16 autocast: bf16's step is
    1.0 near the values of 200 the released ReCOIL learns, larger than the TD errors it fits."""

    def __init__(self, obs_dim: int, hidden: int = 256, layernorm: bool = False):
        super().__init__()
        self.net = mlp(obs_dim, 1, hidden, fp32_head=True, layernorm=layernorm)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs).squeeze(-1)


class GaussianPolicy(nn.Module):
    """Gaussian with a tanh-squashed mean and a state-independent log-std in [LOG_STD_MIN,
    LOG_STD_MAX] = [-5, 2]: the policy of IQL and of the released ReCOIL code. Deterministic
    action: the mean."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 256):
        super().__init__()
        self.net = mlp(obs_dim, act_dim, hidden)
        self.log_std = nn.Parameter(torch.zeros(act_dim))

    def log_prob(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        # The Normal density written out: torch.distributions' object costs ~10% of a BC step.
        mean = torch.tanh(self.net(obs).float())
        log_std = self.log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)
        return gaussian_log_density((actions - mean) * torch.exp(-log_std), log_std).sum(-1)

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net(obs).float())


class TanhGaussianPolicy(nn.Module):
    """Tanh-squashed Gaussian with state-dependent log-std (SAC, SMODICE's policy). Its density
    is torch.distributions' ``Normal`` (whose rounding the recorded runs followed), corrected
    for the tanh by ``tanh_log_det``."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 256):
        super().__init__()
        self.net = mlp(obs_dim, 2 * act_dim, hidden)

    def _mean_log_std(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = self.net(obs).float().chunk(2, -1)
        return mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def log_prob(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        mean, log_std = self._mean_log_std(obs)
        actions = actions.clamp(-1 + ACTION_EPS, 1 - ACTION_EPS)
        pre_tanh = torch.atanh(actions)
        normal = torch.distributions.Normal(mean, log_std.exp())
        return (normal.log_prob(pre_tanh) - torch.log1p(-actions.pow(2))).sum(-1)

    def sample(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = self._mean_log_std(obs)
        pre_tanh = mean + log_std.exp() * torch.randn_like(mean)
        action = torch.tanh(pre_tanh)
        normal = torch.distributions.Normal(mean, log_std.exp())
        log_prob = (normal.log_prob(pre_tanh) - tanh_log_det(pre_tanh)).sum(-1)
        return action, log_prob

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self._mean_log_std(obs)[0])


def polyak(target: nn.Module, source: nn.Module, tau: float) -> None:
    with torch.no_grad():
        for tp, p in zip(target.parameters(), source.parameters()):
            tp.lerp_(p, tau)


def adam(parameters, lr: float, **kwargs) -> torch.optim.Adam:
    """Adam with the fused kernel: one pass over all parameters (+37% updates/s for BC at
    batch 256 on one core here, same results up to float rounding)."""
    return torch.optim.Adam(parameters, lr=lr, fused=True, **kwargs)


class DeterministicActor(nn.Module):
    """TD3's actor: ``a = tanh(MLP(s))``. The released TD3+BC scales by ``max_action``, which is
    1 on every task here, so there is no scale."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 256):
        super().__init__()
        self.net = mlp(obs_dim, act_dim, hidden)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net(obs).float())

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        return self(obs)
