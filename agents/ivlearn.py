"""IV-Learn: dual-V offline imitation from expert data only (Eq. 87, Appendix A.4.1)."""
from __future__ import annotations

from dataclasses import dataclass

import torch

from agents.dual_v import DualV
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
