"""SMODICE (Ma et al., 2022) as its authors released it (``smodice_pytorch.py`` run by
``run_oil_observations.py``): dual-V off-policy imitation under the coverage assumption.

1. A discriminator between expert and offline states is pretrained and frozen
   (``agents.discriminator``); its logit is the reward ``r = log d^E / d^O``, i.e. the
   ``r^imit = -log d^R / d^E`` of the paper's Eq. 105-108. The dataset's reward is never read.
2. V minimises Eq. 108 with that reward (``value_loss``).
3. The policy is weighted BC with the detached importance weights ``w = f*'(e)`` (Eq. 9; SMODICE
   Eq. 21) and a learned entropy bonus (target entropy ``-|A|``).

Defaults are the released MuJoCo ones (``configs/oil_observations_default.py``): KL, batch 512
offline + 512 initial states, Adam 3e-4 everywhere, V weight decay 1e-4, 256-256 networks,
gamma 0.99, observations standardised by the mixture's mean/std and SMODICE's absorbing state.
The discriminator is state-only and only its layers after the first are trained, as the released
scripts run it (``agents.discriminator``): the results use these defaults. The ReCOIL paper says
it gave SMODICE state-action expert data (its didactic study "modif[ies] SMODICE to incorporate
state-action expert data"; Appendix C): ``state_only=False`` is that option.

Differences from the released code, and why:

* Standardisation divides by ``std`` floored at 1e-3 (``Transitions.observation_stats``); the
  released code divides by ``std + 1e-10``. Only constant observation dimensions differ.
* The policy optimiser's lr is ``policy_lr`` = 3e-4: the released SMODICE builds it with ``lr``
  (3e-4); its config's ``actor_lr`` (3e-5) is never read by SMODICE, so it is not used here.
* ``reward_scale`` and ``standardize_reward`` of the released config act only on the dataset's
  reward, which the discriminator's replaces, so they have no counterpart.
* The KL loss ``log E[exp e]`` is computed with the batch maximum factored out (the same value,
  without overflow); the policy's mean is not clamped to +-7.24 (``tanh`` of it differs from 1 by
  under 1e-6) and actions are clipped to +-(1 - 1e-5) before ``atanh`` (released: 1e-6); the
  networks keep torch's default initialisation (released: Xavier-uniform for V and the policy).
* Those of ``agents.discriminator`` (every layer trained, the pretraining counts against ``steps``).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from agents.discriminator import Discriminator, DiscriminatorOptions, DiscriminatorRewardAlgorithm
from agents.divergences import get_divergence
from agents.losses import weighted_log_likelihood_loss
from agents.networks import TanhGaussianPolicy, ValueNet, adam
from agents.options import BATCH, DISCOUNT, LR, NON_NEGATIVE, WIDTH, option

CHI2_TEMPERATURE = 0.5  # SMODICE's f(t) = (t - 1)^2 / 2 is Table 2's Pearson f at temperature 1/2


@dataclass
class SMODICEConfig(DiscriminatorOptions):
    divergence: str = "reverse_kl"  # released --f kl (MuJoCo default); "chi2" is --f chi (kitchen)
    gamma: float = option(0.99, **DISCOUNT)
    value_lr: float = option(3e-4, **LR)
    value_weight_decay: float = option(1e-4, **NON_NEGATIVE)  # v_l2_reg, as Adam's (coupled) weight decay
    policy_lr: float = option(3e-4, **LR)
    entropy_lr: float = option(3e-4, **LR)
    target_entropy: float | None = option(None)  # any finite number; None: -|A|
    batch_size: int = option(512, **BATCH)
    hidden: int = option(256, **WIDTH)
    standardize: bool = True
    absorbing: bool = True


class SMODICE(DiscriminatorRewardAlgorithm):
    Config = SMODICEConfig
    name = "smodice"
    compiled = ("losses", "frozen_reward")
    log_keys = ("value_loss", "policy_loss", "entropy_coeff", "w_mean")

    def __init__(self, obs_dim: int, act_dim: int, cfg: SMODICEConfig, total_steps: int):
        super().__init__(obs_dim, act_dim, cfg, total_steps)
        self.f = get_divergence(cfg.divergence)
        if self.f.name not in ("reverse_kl", "chi2"):
            raise ValueError(f"smodice: divergence must be 'reverse_kl' or 'chi2' (the two the released "
                             f"code defines), got {cfg.divergence!r}")
        self.target_entropy = -float(act_dim) if cfg.target_entropy is None else cfg.target_entropy
        self.discriminator = Discriminator(obs_dim, act_dim, cfg)
        self.value = ValueNet(obs_dim, cfg.hidden)
        self.policy = TanhGaussianPolicy(obs_dim, act_dim, cfg.hidden)
        self.entropy = nn.ParameterDict({"log_coeff": nn.Parameter(torch.zeros(()))})
        self.value_opt = adam(self.value.parameters(), lr=cfg.value_lr, weight_decay=cfg.value_weight_decay)
        self.policy_opt = adam(self.policy.parameters(), lr=cfg.policy_lr)
        self.entropy_opt = adam(self.entropy.parameters(), lr=cfg.entropy_lr)
        self.agent_batch_sizes = {"offline": cfg.batch_size, "initial": cfg.batch_size}

    def residual(self, offline: dict, reward: torch.Tensor, v: torch.Tensor, v_next: torch.Tensor) -> torch.Tensor:
        """``e = r + gamma (1 - done) V(s') - V(s)``: the backup ``T_imit V - V`` of Eq. 108."""
        return reward + self.cfg.gamma * (1.0 - offline["terminals"].float()) * v_next - v

    def value_loss(self, v0: torch.Tensor, e: torch.Tensor) -> torch.Tensor:
        """Eq. 108, ``(1 - gamma) E_d0[V(s0)] + E_{d^O}[f*(e)]``, as SMODICE's ``v_loss`` (its Eq. 20).

        KL (f(t) = t log t): the released code uses the normalised (Donsker-Varadhan) form
        ``log E[exp e] = log E[f*(e + 1)]`` rather than ``E[f*(e)]``: it is Eq. 108 minimised in
        closed form over a constant shift of V (exactly so where no transition is terminal), so
        both have the same minimisers up to that constant. Chi-square: SMODICE's
        ``f(t) = (t - 1)^2 / 2`` has ``f*(e) = e + e^2/2 = alpha f_Table2*(e / alpha)``, ``alpha = 1/2``.
        """
        if self.f.name == "reverse_kl":
            m = e.max().detach()  # exact: f*(u) = exp(u - 1) factors as exp(m) f*(u - m)
            conjugate = m + torch.log(self.f.f_star(e - m + 1.0).mean())
        else:
            conjugate = (CHI2_TEMPERATURE * self.f.f_star(e / CHI2_TEMPERATURE)).mean()
        return (1 - self.cfg.gamma) * v0.mean() + conjugate

    def weights_from_residual(self, e: torch.Tensor) -> torch.Tensor:
        """``d*/d^O`` at the dual optimum (Eq. 9; SMODICE Eq. 21): ``exp(e) = f*'(e + 1)`` for KL
        (matching the normalised loss), ``relu(e + 1) = f_p*'(e / alpha)`` for chi-square (the
        released weights are the positivity-constrained ratio, its loss the unconstrained f*)."""
        if self.f.name == "reverse_kl":
            return self.f.f_star_prime(e + 1.0)
        return self.f.fp_star_prime(e / CHI2_TEMPERATURE)

    @torch.no_grad()
    def importance_weights(self, transitions: dict) -> torch.Tensor:
        """The policy's weights ``w(s, a, s')`` on any transitions (e.g. the whole mixture)."""
        n = len(transitions["observations"])
        v_all = self.value(torch.cat([transitions["observations"], transitions["next_observations"]]))
        e = self.residual(transitions, self.discriminator.reward(transitions), v_all[:n], v_all[n:])
        return self.weights_from_residual(e)

    def policy_loss(self, obs: torch.Tensor, actions: torch.Tensor,
                    w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Weighted BC ``-E[w log pi(a|s)]`` (Eq. 45; SMODICE Eq. 22) plus ``alpha E[log pi(a~|s)]``
        on freshly sampled actions, and the temperature's loss ``-log alpha (log pi + H_target)``
        (``SMODICE.policy_loss``; the released loss is in ``log alpha``, not ``alpha``)."""
        _, log_pi = self.policy.sample(obs)
        coeff = self.entropy["log_coeff"].exp().detach()
        loss_pi = weighted_log_likelihood_loss(self.policy, obs, actions, w) + coeff * log_pi.mean()
        loss_coeff = -(self.entropy["log_coeff"] * (log_pi.detach() + self.target_entropy)).mean()
        return loss_pi, loss_coeff

    def losses(self, offline: dict, initial: torch.Tensor, reward: torch.Tensor
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """The value, policy and temperature losses of one update, and the weights ``w``."""
        obs, n0 = offline["observations"], len(initial)
        n = len(obs)
        v_all = self.value(torch.cat([initial, obs, offline["next_observations"]]))
        e = self.residual(offline, reward, v_all[n0: n0 + n], v_all[n0 + n:])
        loss_v = self.value_loss(v_all[:n0], e)
        w = self.weights_from_residual(e.detach())
        loss_pi, loss_coeff = self.policy_loss(obs, offline["actions"], w)
        return loss_v, loss_pi, loss_coeff, w

    def agent_update(self, batch: dict, reward: torch.Tensor) -> dict[str, torch.Tensor]:
        loss_v, loss_pi, loss_coeff, w = self.losses(batch["offline"], batch["initial"], reward)
        optimizers = (self.value_opt, self.policy_opt, self.entropy_opt)
        for opt in optimizers:
            opt.zero_grad(set_to_none=True)
        # One backward for the three: each loss reaches only its own parameters (w, the
        # coefficient in loss_pi and log pi in loss_coeff are detached), so the gradients are
        # those of three separate backwards.
        (loss_v + loss_pi + loss_coeff).backward()
        for opt in optimizers:
            opt.step()
        return {"value_loss": loss_v.detach(), "policy_loss": loss_pi.detach(),
                "entropy_coeff": self.entropy["log_coeff"].detach().exp(), "w_mean": w.mean()}

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        return self.policy.act(obs)
