"""ReCOIL as its authors released it and as Table 1 ran it (``recoil``), and the paper's literal
Eq. 15 (``recoil-eq15``, an ablation).

Why the literal form is only an ablation: with zero reward, Eq. 15 is convex in V and its
gradient at V = 0 is beta times the Bellman-flow residual of d^E, which is zero whenever the
expert's visitation is reachable from d0 (it is a visitation of the expert's own policy). So
V = 0 is optimal, the learned ratio is 1 everywhere and the extraction reduces to BC on the
1000-transition expert split: ``recoil-eq15`` measured the level of ``bc`` (results/agents/README.md), and
``tests/test_agents/test_tabular.py`` checks on exact tabular duals that V = 0 minimises Eq. 15 when d^E is
reachable and does not when it is not. Table 1 came from the released method."""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import torch

from agents.divergences import get_divergence
from agents.ivlearn import DualV
from agents.algorithm import Algorithm
from agents.losses import weighted_log_likelihood_loss
from agents.networks import GaussianPolicy, TwinQ, ValueNet, adam, orthogonal_init, polyak
from agents.options import BATCH, DISCOUNT, LR, NON_NEGATIVE, POLYAK, POSITIVE, WIDTH, option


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


# Per-task settings of ``recoil`` chosen by the authors' rule (``critic_diverged``) from critic-only
# runs on each task's random+expert dataset, never from evaluation returns:
# reproduce/table1/recoil_settings.py, evidence in results/recoil_settings/. Where the rule has not yet
# decided a dataset on the ladder below, the choice of its first pass (ladder from 2.5, judged at
# every record: results/recoil_settings/first-pass/) stands. A user's ``--set temperature=...``
# still overrides.
TASK_SETTINGS: dict[str, dict] = {
    "ant": {"temperature": 2.5, "layernorm": False},
    "halfcheetah": {"temperature": 2.5, "layernorm": False},
    "hopper": {"temperature": 2.5, "layernorm": False},
    "walker2d": {"temperature": 2.5, "layernorm": False},
}
# The same rule run again on a dataset whose Table 1 critics diverged under its task's setting
# (``agents.table.critic_divergence``): its choice there replaces the task's. The Table 1 runs
# made under the task's setting are kept in results/superseded/.
DATASET_SETTINGS: dict[str, dict] = {
    "halfcheetah-random+few-expert": {"temperature": 10.0, "layernorm": True},
    "walker2d-medium+expert": {"temperature": 5.0, "layernorm": False},
}

# The released flag's default (train_offline_imitate.py: 1.0), then the released README's ladder:
# raise the temperature until Q stops diverging.
TEMPERATURES = (1.0, 2.5, 5.0, 10.0, 20.0)
# The order the settings rule tries (temperature, layernorm) in: LayerNorm only where no temperature
# holds without it (reproduce/table1/recoil_settings.py, and the test that the settings here are its choices)
RULE_ORDER = tuple((temperature, layernorm) for layernorm in (False, True) for temperature in TEMPERATURES)


def critic_warmup(gamma: float, tau: float) -> int:
    """The divergence rule's warm-up in updates: the horizon 1 / (1 - gamma) times the target
    twin's lag 1 / tau (20k for 0.99 and 0.005)."""
    return round(1 / ((1 - gamma) * tau))


def critic_not_finite(steps: list[int], q_max_abs: list[float]) -> str | None:
    """A max |Q| that is not finite: the one failure a critic cannot come back from, so the rule
    stops a run at it instead of waiting for the run's end."""
    for step, q in zip(steps, q_max_abs):
        if not math.isfinite(q):
            return f"max |Q| = {q} at step {step}"
    return None


def critic_diverged(steps: list[int], q_max_abs: list[float], critic_loss: list[float],
                    expert_q: float = 200.0, warmup: int = 20_000, growth: float = 1.25) -> str | None:
    """The released README's rule ("raise the temperature until the Q functions stop diverging")
    as a test on a critic run's records (one per interval), judged at its last record. Diverged
    if: a max |Q| is not finite; the critic loss at the last record is over ten times its value
    at the record nearest half-way; after ``warmup`` updates, a max |Q| over ten times the
    largest value a bounded Q can take (``expert_q`` = 2 / (1 - gamma)); or, once the half-way
    record is itself past the warm-up, the last max |Q| is above 1.1 x that bound and more than
    ``growth`` times its half-way value: Q still growing past its bound.

    The settings rule judges a run once it has made all its updates (100k), so that a Q that
    overshoots and settles passes and one that keeps rising fails; judged at every record, the
    rule stopped halfcheetah at 40k on a rise (285 -> 382) it never saw the end of.
    The warm-up is the time the fixed targets need to reach every state: about 1 / (1 - gamma)
    backups, each followed by the target twin over about 1 / tau updates (100 x 200 = 20k at the
    released gamma and tau). Growth is only judged between two records past it: inside it every
    setting overshoots and settles (hopper: 588 -> 623 -> 467 over 5k..20k). The margin
    ``growth`` is above the noise of the statistic, the largest value of one batch in the
    interval: hopper's records past the warm-up move by up to 7% between neighbours while the
    loss falls. A max over a batch that stays above the bound while it falls or holds is an
    overestimate being corrected, not divergence. Returns the reason, or None while it holds."""
    reason = critic_not_finite(steps, q_max_abs)
    if reason is not None or len(steps) < 2:
        return reason
    half = min(range(len(steps)), key=lambda i: abs(steps[i] - steps[-1] / 2))
    if not critic_loss[-1] <= 10 * critic_loss[half]:
        return (f"critic loss grew {critic_loss[-1] / critic_loss[half]:.1f}x from step {steps[half]} "
                f"to step {steps[-1]} ({critic_loss[half]:.3g} -> {critic_loss[-1]:.3g})")
    if steps[-1] >= warmup and q_max_abs[-1] > 10 * expert_q:
        return f"max |Q| = {q_max_abs[-1]:.1f} > {10 * expert_q:.0f} at step {steps[-1]}"
    if (steps[half] >= warmup and q_max_abs[-1] > 1.1 * expert_q
            and q_max_abs[-1] > growth * q_max_abs[half]):
        return (f"max |Q| = {q_max_abs[-1]:.1f} > {1.1 * expert_q:.0f} at step {steps[-1]} and up "
                f"{q_max_abs[-1] / q_max_abs[half]:.2f}x from {q_max_abs[half]:.1f} at step {steps[half]}")
    return None


def judge_critic_run(result: dict, steps: int | None = None) -> tuple[str | None, bool]:
    """A stored critic-only run (a JSON of reproduce/table1/recoil_settings.py) judged by the rule as it
    is now, under the dataclass defaults the rule compares settings at: (why it diverged, or None
    while it holds; whether it has run ``steps`` updates, by default the steps it was asked for).
    An unfinished run is judged only on finiteness: the rest waits for its last record."""
    records, defaults = result["records"], ReCOILConfig()
    finished = bool(records["step"]) and records["step"][-1] >= (result["steps"] if steps is None else steps)
    if not finished:
        return critic_not_finite(records["step"], records["q_max_abs"]), False
    return critic_diverged(records["step"], records["q_max_abs"], records["critic_loss"], defaults.expert_q,
                           critic_warmup(defaults.gamma, defaults.tau)), True


@dataclass
class ReCOILConfig:
    # The V loss temperature ("loss_temp"; 5.0 for hopper-random); per task: TASK_SETTINGS.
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
    from ``TASK_SETTINGS``, or ``DATASET_SETTINGS`` where the rule chose apart for one dataset."""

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
        return {**TASK_SETTINGS.get(task, {}), **DATASET_SETTINGS.get(dataset, {})}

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


