"""Network pieces shared by the zoo's SAC trainer and by ``agents`` (public: ``agents`` imports
them from ``imitate_data``), and the Gaussian policy density both use."""
from __future__ import annotations

import math

import torch
from torch import nn

# Bounds of the log standard deviation of every Gaussian policy here (the zoo's actors, the
# agents' policies): std in [e^-5, e^2], as SAC's and IQL's code clamp it.
LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
_HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)
_LOG_2 = math.log(2.0)


def gaussian_log_density(z: torch.Tensor, log_std: torch.Tensor) -> torch.Tensor:
    """Per-dimension ``log N(x; mean, std)`` at the standardised residual ``z = (x - mean) / std``:
    ``-z^2 / 2 - log std - log(2 pi) / 2``. The caller forms ``z`` (by dividing by ``std`` or
    multiplying by ``exp(-log_std)``), so that each policy keeps the rounding its runs were made with."""
    return -0.5 * z.pow(2) - log_std - _HALF_LOG_2PI


def tanh_log_det(pre_tanh: torch.Tensor) -> torch.Tensor:
    """``log(1 - tanh(u)^2)``, the log-Jacobian of ``a = tanh(u)`` per dimension, written stably
    as ``2 (log 2 - u - softplus(-2u))`` (subtract it from the density of ``u``)."""
    return 2.0 * (_LOG_2 - pre_tanh - nn.functional.softplus(-2.0 * pre_tanh))


class FP32Linear(nn.Linear):
    """``nn.Linear`` that computes in float32 on float32 inputs even under autocast. For output
    layers whose values enter TD, dual or log-ratio losses: a bf16 output keeps 8 significant
    bits (a step of 1.0 near 200), and a ``.float()`` after it restores none of them."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        with torch.autocast(x.device.type, enabled=False):
            return nn.functional.linear(x.float(), self.weight, self.bias)


class EnsembleLinear(nn.Module):
    """``n`` independent linear layers applied in one batched matmul (the twin critics).
    ``fp32``: compute in float32 under autocast, as ``FP32Linear``."""

    def __init__(self, n: int, in_features: int, out_features: int, fp32: bool = False):
        super().__init__()
        bound = 1.0 / math.sqrt(in_features)  # nn.Linear's default initialisation
        self.weight = nn.Parameter(torch.empty(n, in_features, out_features).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(n, 1, out_features).uniform_(-bound, bound))
        self.fp32 = fp32

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.fp32:
            with torch.autocast(x.device.type, enabled=False):
                return torch.baddbmm(self.bias, x.float(), self.weight)
        return torch.baddbmm(self.bias, x, self.weight)


def orthogonal_init(module: nn.Module, gain: float = math.sqrt(2.0)) -> nn.Module:
    """Orthogonal weights of ``gain`` and zero biases on every dense layer of ``module`` (the
    released ReCOIL/IQL ``default_init``; each member of an ``EnsembleLinear`` on its own)."""
    with torch.no_grad():
        for layer in module.modules():
            if isinstance(layer, nn.Linear):
                nn.init.orthogonal_(layer.weight, gain)
                nn.init.zeros_(layer.bias)
            elif isinstance(layer, EnsembleLinear):
                for weight in layer.weight:
                    nn.init.orthogonal_(weight, gain)
                nn.init.zeros_(layer.bias)
    return module


class TwinQ(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 256, n: int = 2):
        super().__init__()
        self.n = n
        self.net = nn.Sequential(
            EnsembleLinear(n, obs_dim + act_dim, hidden), nn.ReLU(),
            EnsembleLinear(n, hidden, hidden), nn.ReLU(),
            EnsembleLinear(n, hidden, 1, fp32=True),
        )

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """``[n, batch]``, float32 from a float32 output layer even under bf16 autocast (the TD
        losses need the precision; hidden layers may run in bf16)."""
        x = torch.cat([obs, act], -1).unsqueeze(0).expand(self.n, -1, -1)
        return self.net(x).squeeze(-1)
