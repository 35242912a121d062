"""The paper's literal Eq. 15 (``recoil-eq15``), an ablation of ``recoil`` (ReCOIL as released),
and the extraction weights of its Method 1.

Why the literal form is only an ablation: with zero reward, Eq. 15 is convex in V and its
gradient at V = 0 is beta times the Bellman-flow residual of d^E, which is zero whenever the
expert's visitation is reachable from d0 (it is a visitation of the expert's own policy). So
V = 0 is optimal, the learned ratio is 1 everywhere and the extraction reduces to BC on the
1000-transition expert split: ``recoil-eq15`` measured the level of ``bc`` (results/agents/README.md), and
``tests/test_agents/test_tabular.py`` checks on exact tabular duals that V = 0 minimises Eq. 15 when d^E is
reachable and does not when it is not. Table 1 came from the released method."""
from __future__ import annotations

from dataclasses import dataclass

import torch

from agents.dual_v import DualV
from agents.options import BATCH, DISCOUNT, LR, POSITIVE, WIDTH, option


@dataclass
class ReCOILEq15Config:
    divergence: str = "chi2"  # Table 3
    beta: float = option(0.5, gt=0, lt=1)  # mixture weight; equal expert and offline batches sample d_mix at 0.5
    alpha: float = option(0.1, **POSITIVE)  # temperature (Table 3)
    gamma: float = option(0.99, **DISCOUNT)
    semi_gradient: bool = False  # stop the gradient through gamma V(s') (X-QL style) or not
    value_lr: float = option(3e-4, **LR)  # Table 3
    policy_lr: float = option(3e-5, **LR)  # Table 3
    batch_size: int = option(1024, **BATCH)  # per source, as the released code (1024 expert + 1024 offline)
    hidden: int = option(256, **WIDTH)
    clip_negative_weights: bool = True
    standardize: bool = False
    absorbing: bool = False


class ReCOILEq15(DualV):
    """ReCOIL-V exactly as Lemma 4 / Eq. 15 state it, with weighted-BC policy extraction
    (Appendix A.1.3, Method 1). An ablation: with zero reward V = 0 is optimal whenever d^E is
    reachable from d0 (module docstring), so this reduces to BC on the expert split."""

    Config = ReCOILEq15Config
    name = "recoil-eq15"

    def __init__(self, obs_dim: int, act_dim: int, cfg: ReCOILEq15Config, total_steps: int):
        super().__init__(obs_dim, act_dim, cfg, total_steps)
        self.batch_sizes = {"expert": cfg.batch_size, "offline": cfg.batch_size, "initial": cfg.batch_size}

    def value_loss(self, expert: dict, offline: dict, initial: torch.Tensor):
        """Eq. 15 with zero reward, temperature ``alpha`` as in Eq. 8 and f_p* of A.2 (Eq. 59):

            beta (1-gamma) E_d0[V(s0)] + alpha E_{d_mix}[f_p*(y / alpha)] - (1-beta) E_{d^R}[y],
            y(s, s') = gamma (1 - done) V(s') - V(s),  d_mix = beta d^E + (1-beta) d^R.
        """
        cfg = self.cfg
        n_e, n_r = len(expert["observations"]), len(offline["observations"])
        states = torch.cat([expert["observations"], offline["observations"], initial])
        next_states = torch.cat([expert["next_observations"], offline["next_observations"]])
        v_all = self.value(torch.cat([states, next_states]))
        v, v0, v_next = v_all[: n_e + n_r], v_all[n_e + n_r: len(states)], v_all[len(states):]
        if cfg.semi_gradient:
            v_next = v_next.detach()
        not_done = 1.0 - torch.cat([expert["terminals"], offline["terminals"]]).float()
        y = cfg.gamma * not_done * v_next - v
        y_e, y_r = y[:n_e], y[n_e:]
        phi = lambda u: cfg.alpha * self.f.fp_star(u / cfg.alpha)
        loss = (cfg.beta * (1 - cfg.gamma) * v0.mean() + cfg.beta * phi(y_e).mean()
                + (1 - cfg.beta) * phi(y_r).mean() - (1 - cfg.beta) * y_r.mean())
        return loss, y.detach(), n_e

    def update(self, batch: dict) -> dict[str, torch.Tensor]:
        cfg = self.cfg
        expert, offline = batch["expert"], batch["offline"]
        loss_v, y, n_e = self.value_loss(expert, offline, batch["initial"])
        w = self.f.fp_star_prime(y / cfg.alpha)  # the ratio of Eq. 9 / Eq. 58
        obs = torch.cat([expert["observations"], offline["observations"]])
        actions = torch.cat([expert["actions"], offline["actions"]])
        loss_pi, weights = self.step(loss_v, obs, actions, lambda: torch.cat(recoil_extraction_weights(
            w[:n_e], w[n_e:], cfg.beta, cfg.clip_negative_weights)))
        return {"value_loss": loss_v.detach(), "policy_loss": loss_pi,
                "w_expert": weights[:n_e].mean(), "w_offline": w[n_e:].mean()}


def recoil_extraction_weights(w_expert: torch.Tensor, w_offline: torch.Tensor, beta: float,
                              clip_negative: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-sample weights that make weighted BC maximum likelihood on d* (Method 1, Eq. 44-45).

    At the optimum of Eq. 15 the learned ratio is the *mixture* ratio of Lemma 4,
    ``w = f_p*'(y) = (beta d* + (1-beta) d^R) / (beta d^E + (1-beta) d^R)``, not ``d*/d^R``.
    So ``w d_mix = beta d* + (1-beta) d^R`` and, for any ``h`` (here ``log pi``),

        E_{d*}[h] = E_{d^E}[w h] + ((1-beta)/beta) E_{d^R}[(w - 1) h]:

    weight ``w`` on expert samples and ``((1-beta)/beta)(w - 1)`` on offline samples (batches
    of equal size). Weighting by ``w`` alone would fit ``beta d* + (1-beta) d^R``: the replay's
    own actions would leak in with weight ``1 - beta``. The offline weights are negative where
    the agent visits a pair less often than the replay does; only their sum with the expert
    term is non-negative per state-action, and a single negative sample makes the Gaussian
    likelihood unbounded, so by default they are clipped at 0 (those samples then carry no
    weight). ``agents.tabular.extraction`` checks the unclipped rule on exact tabular ratios.
    """
    offline = (1.0 - beta) / beta * (w_offline - 1.0)
    return w_expert, offline.clamp(min=0.0) if clip_negative else offline
