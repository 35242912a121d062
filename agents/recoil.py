"""ReCOIL as its authors released it and as Table 1 ran it (``recoil``): its config, the update
(V, then actor, then Q, then Polyak). The per-task settings it trains with by default are the settings rule's
(``agents.campaign.recoil_settings``); the paper's literal Eq. 15 is ``agents.recoil_eq15``."""
from __future__ import annotations

import copy
from dataclasses import dataclass

import torch

from agents.algorithm import Algorithm
from agents.campaign.recoil_settings import recoil_dataset_settings
from agents.divergences import get_divergence
from agents.losses import weighted_log_likelihood_loss
from agents.networks import GaussianPolicy, TwinQ, ValueNet, adam, orthogonal_init, polyak
from agents.options import BATCH, DISCOUNT, LR, NON_NEGATIVE, POLYAK, POSITIVE, WIDTH, option


@dataclass
class ReCOILConfig:
    # The V loss temperature ("loss_temp"; 5.0 for hopper-random); per task: agents.campaign.recoil_settings.
    temperature: float = option(5.0, **POSITIVE)
    layernorm: bool = False  # LayerNorm before each ReLU of V (released option; "walker and halfcheetah benefit")
    orthogonal_init: bool = True  # released default_init: orthogonal, gain sqrt(2), zero bias, heads included
    max_clip: float = option(7.0, **POSITIVE)
    awr_temperature: float = option(3.0, **POSITIVE)  # exp(3 (Q - V)) policy weights, capped at 100
    awr_max_weight: float = option(100.0, **POSITIVE)
    expert_q: float = option(200.0, **POSITIVE)  # Q target of expert pairs, 2 / (1 - gamma)
    reward_gap: float = option(2.0, **NON_NEGATIVE)  # mixture pairs: -2 + gamma mask V(s'); terminal: -200
    gamma: float = option(0.99, **DISCOUNT)
    tau: float = option(0.005, **POLYAK)
    lr: float = option(3e-4, **LR)
    # The actor's lr decays to 0 on a cosine over this many updates, then stays at 0: the
    # released run's length (learner_imitate.py's decay over max_steps = 1M), whatever this run's
    # length, so a run of N steps is the first N steps of the released run.
    actor_decay_steps: int = option(1_000_000, ge=1, le=1 << 40)
    batch_size: int = option(1024, **BATCH)
    hidden: int = option(256, **WIDTH)


class ReCOIL(Algorithm):
    """ReCOIL as released by its authors (chufanchen/ReCOIL ``offline/``) and run
    for the paper's Table 1. Per update: V, then actor, then Q, then Polyak. It differs from Eq. 15:
    a twin Q with fixed targets (+200 on expert pairs, the LSIQ trick) stands in for the dual
    variable, V is a Gumbel/linex regression onto min Q (reverse KL, semi-gradient), and the
    policy is advantage-weighted BC on the mixture half. Output layers of V and Q compute in
    float32 under bf16 autocast (``FP32Linear``). The per-task temperature and LayerNorm come
    from the settings rule (``agents.campaign.recoil_settings``)."""

    Config = ReCOILConfig
    name = "recoil"
    compiled = ("target_q", "value_loss", "advantage_weights", "policy_loss", "critic_loss")
    diagnostics = ("q_max_abs", "q_expert_mean", "q_offline_mean", "v_mean", "awr_weight_mean",
                   "awr_weight_capped")

    def __init__(self, obs_dim: int, act_dim: int, cfg: ReCOILConfig, total_steps: int):
        super().__init__(obs_dim, act_dim, cfg, total_steps)
        self.rkl = get_divergence("reverse_kl")
        value = ValueNet(obs_dim, cfg.hidden, layernorm=cfg.layernorm)
        critic = TwinQ(obs_dim, act_dim, cfg.hidden)
        policy = GaussianPolicy(obs_dim, act_dim, cfg.hidden)
        if cfg.orthogonal_init:
            for module in (value, critic, policy):
                orthogonal_init(module)
        # Made in the order above (it fixes the initial weights), assigned in the order of the
        # checkpoints' keys (agents.algorithm): value, critic and its target, policy.
        self.value, self.critic = value, critic
        self.critic_target = copy.deepcopy(critic).requires_grad_(False)
        self.policy = policy
        self.value_opt = adam(self.value.parameters(), lr=cfg.lr)
        self.critic_opt = adam(self.critic.parameters(), lr=cfg.lr)
        self.policy_opt = adam(self.policy.parameters(), lr=cfg.lr)
        self.policy_schedule = torch.optim.lr_scheduler.CosineAnnealingLR(self.policy_opt, cfg.actor_decay_steps)
        self.batch_sizes = {"offline": cfg.batch_size, "expert": cfg.batch_size}

    @classmethod
    def dataset_defaults(cls, task: str, dataset: str) -> dict:
        return recoil_dataset_settings(task, dataset)

    @torch.no_grad()
    def target_q(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """``min`` of the target twin: what V regresses onto and the advantage is taken from."""
        return self.critic_target(obs, actions).min(0).values

    def value_loss(self, obs: torch.Tensor, q_target: torch.Tensor, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        """The released V loss, Eq. 62's semi-gradient dual-V with reverse KL (X-QL's Gumbel
        regression, Lemma 6) onto min of the target Q: ``e^{-m} (e^z - z - 1)`` on the mixture
        half, ``z = min((Q - V)/temp, 7)``, ``m = max(max z, -1)`` (stop-gradient). ``e^z - z - 1 =
        f*(z + 1) - (z + 1)`` for reverse KL's ``f*(u) = e^{u-1}`` (Table 2). Returns the loss and V."""
        cfg = self.cfg
        v = self.value(obs)
        z = ((q_target - v) / cfg.temperature).clamp(max=cfg.max_clip)
        m = z.max().clamp(min=-1.0).detach()
        return (torch.exp(-m) * (self.rkl.f_star(z + 1.0) - (z + 1.0)))[:n].mean(), v.detach()

    @torch.no_grad()
    def advantage_weights(self, states: torch.Tensor, q_target: torch.Tensor, n: int
                          ) -> tuple[torch.Tensor, torch.Tensor]:
        """The updated V on ``states`` (current then next states, one pass) and the AWR weights
        ``min(exp(3 (Q - V)), 100)`` of the mixture half."""
        v_new = self.value(states)
        weights = torch.exp(self.cfg.awr_temperature * (q_target[:n] - v_new[:n])).clamp(max=self.cfg.awr_max_weight)
        return v_new, weights

    def policy_loss(self, obs: torch.Tensor, actions: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        """Advantage-weighted BC, ``-E[w log pi(a|s)]`` (Eq. 45's weighted BC with AWR's weights)."""
        return weighted_log_likelihood_loss(self.policy, obs, actions, weights)

    def policy_step(self, obs: torch.Tensor, actions: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        """One actor step on the mixture pairs' ``policy_loss`` and one step of its cosine schedule
        (held at 0 past ``actor_decay_steps``, as optax's cosine decay; torch's would rise again);
        returns the loss."""
        loss_pi = self.policy_loss(obs, actions, weights)
        self.policy_opt.zero_grad(set_to_none=True)
        loss_pi.backward()
        self.policy_opt.step()
        if self.policy_schedule.last_epoch < self.cfg.actor_decay_steps:
            self.policy_schedule.step()
        return loss_pi

    def critic_loss(self, obs: torch.Tensor, actions: torch.Tensor, v_next: torch.Tensor, terminals: torch.Tensor,
                    n: int) -> torch.Tensor:
        """The Q of ReCOIL-Q (Eq. 14) as released (``update_q``): fixed targets in place of the
        reward, bounded as in LSIQ: expert pairs (rows ``n:``) -> 200, mixture pairs -> ``-2 + gamma V(s')``,
        terminal mixture pairs -> ``-2 + gamma * -200``. Summed over the twin critics."""
        q = self.critic(obs, actions)
        target = self.mixture_q_target(v_next, terminals)
        return (0.5 * (q[:, n:] - self.cfg.expert_q) ** 2 + 0.5 * (q[:, :n] - target) ** 2).mean(1).sum()

    def mixture_q_target(self, v_next: torch.Tensor, terminals: torch.Tensor) -> torch.Tensor:
        """Eq. 14's fixed target of a mixture pair as released: ``-2 + gamma V(s')``, and
        ``-2 + gamma * -200`` where the pair ends its episode."""
        cfg = self.cfg
        mask = 1.0 - terminals.float()
        return -cfg.reward_gap + cfg.gamma * (mask * v_next + (1 - mask) * -cfg.expert_q)

    def update(self, batch: dict, train_policy: bool = True) -> dict[str, torch.Tensor]:
        """One released update: V, actor, Q, Polyak. ``train_policy=False`` skips the actor step:
        V and Q never read the policy, so they follow a full run's trajectory
        (``reproduce/table1/recoil_settings.py``)."""
        mix, exp = batch["offline"], batch["expert"]
        n = len(mix["observations"])
        obs = torch.cat([mix["observations"], exp["observations"]])
        actions = torch.cat([mix["actions"], exp["actions"]])
        q_target = self.target_q(obs, actions)

        loss_v, v = self.value_loss(obs, q_target, n)
        self.value_opt.zero_grad(set_to_none=True)
        loss_v.backward()
        self.value_opt.step()

        v_new, weights = self.advantage_weights(torch.cat([obs, mix["next_observations"]]), q_target, n)
        v_next = v_new[2 * n:]
        loss_pi = self.policy_step(obs[:n], actions[:n], weights) if train_policy else torch.zeros(())

        loss_q = self.critic_loss(obs, actions, v_next, mix["terminals"], n)
        self.critic_opt.zero_grad(set_to_none=True)
        loss_q.backward()
        self.critic_opt.step()
        polyak(self.critic_target, self.critic, self.cfg.tau)
        return {"value_loss": loss_v.detach(), "policy_loss": loss_pi.detach(), "critic_loss": loss_q.detach(),
                # diagnostics on this batch (target Q; expert split = rows n:, mixture = :n)
                "q_max_abs": q_target.abs().max(), "q_expert_mean": q_target[n:].mean(),
                "q_offline_mean": q_target[:n].mean(), "v_mean": v[:n].mean(),
                "awr_weight_mean": weights.mean(),
                "awr_weight_capped": (weights >= self.cfg.awr_max_weight).float().mean()}

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        return self.policy.act(obs)
