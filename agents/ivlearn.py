"""IV-Learn: dual-V offline imitation from expert data only (Eq. 87, Appendix A.4.1)."""
from __future__ import annotations

from dataclasses import dataclass

import torch

from agents.divergences import get_divergence
from agents.algorithm import Algorithm
from agents.losses import weighted_log_likelihood_loss
from agents.networks import GaussianPolicy, ValueNet, adam
from agents.options import BATCH, DISCOUNT, LR, POSITIVE, WIDTH, option


@dataclass
class IVLearnConfig:
    divergence: str = "chi2"
    alpha: float = option(0.1, **POSITIVE)
    gamma: float = option(0.99, **DISCOUNT)
    semi_gradient: bool = False
    value_lr: float = option(3e-4, **LR)
    policy_lr: float = option(3e-5, **LR)
    batch_size: int = option(1024, **BATCH)
    hidden: int = option(256, **WIDTH)
    standardize: bool = False
    absorbing: bool = False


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


class IVLearn(DualV):
    Config = IVLearnConfig
    name = "ivlearn"

    def __init__(self, obs_dim: int, act_dim: int, cfg: IVLearnConfig, total_steps: int):
        super().__init__(obs_dim, act_dim, cfg, total_steps)
        self.batch_sizes = {"expert": cfg.batch_size, "expert_initial": cfg.batch_size}

    @classmethod
    def reads_offline(cls, cfg: IVLearnConfig) -> bool:
        return cfg.standardize  # its batches and d0 are the expert split's

    def value_loss(self, expert: dict, initial: torch.Tensor):
        """Eq. 87 with the temperature of Eq. 8 and the positivity-constrained f_p* (Eq. 59):

            (1-gamma) E_d0[V(s0)] + alpha E_{d^E}[f_p*(y / alpha)],  y = gamma (1-done) V(s') - V(s),

        with d0 the first states of the expert trajectories (expert data only)."""
        cfg = self.cfg
        n = len(expert["observations"])
        v_all = self.value(torch.cat([expert["observations"], initial, expert["next_observations"]]))
        v, v0, v_next = v_all[:n], v_all[n: n + len(initial)], v_all[n + len(initial):]
        if cfg.semi_gradient:
            v_next = v_next.detach()
        y = cfg.gamma * (1.0 - expert["terminals"].float()) * v_next - v
        loss = (1 - cfg.gamma) * v0.mean() + cfg.alpha * self.f.fp_star(y / cfg.alpha).mean()
        return loss, y.detach()

    def update(self, batch: dict) -> dict[str, torch.Tensor]:
        expert = batch["expert"]
        loss_v, y = self.value_loss(expert, batch["expert_initial"])
        # d*/d^E (Eq. 58): weighted BC on the expert data, Method 1.
        loss_pi, w = self.step(loss_v, expert["observations"], expert["actions"],
                               lambda: self.f.fp_star_prime(y / self.cfg.alpha))
        return {"value_loss": loss_v.detach(), "policy_loss": loss_pi, "w_expert": w.mean()}
