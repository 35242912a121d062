"""The settings rule of ``recoil`` (Table 1's method) and what it chose: the released README's
"raise the temperature until the Q functions stop diverging" as a test on a critic run's
records (``critic_diverged``), the ladder it climbs (``RULE_ORDER``), and the per-task and
per-dataset settings it chose (``TASK_SETTINGS``, ``DATASET_SETTINGS``) that ``recoil`` trains
with by default (``recoil_dataset_settings``).

The rule is the campaign's, not the algorithm's: reports read it here (``protocol``), and
``reproduce/table1/recoil_settings.py`` runs it. It reads a run's logged statistics and the
config values it judges them at (``expert_q``, ``gamma``, ``tau``), never the algorithm's code.
"""
from __future__ import annotations

import math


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
# (``agents.campaign.protocol.critic_divergence``): its choice there replaces the task's. The Table 1 runs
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


def recoil_dataset_settings(task: str, dataset: str) -> dict:
    """The settings the rule chose for ``dataset`` (a dataset of ``task``): its task's, replaced by
    the dataset's own where the rule chose apart for it."""
    return {**TASK_SETTINGS.get(task, {}), **DATASET_SETTINGS.get(dataset, {})}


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


def judge_critic_run(result: dict, config: object, steps: int | None = None) -> tuple[str | None, bool]:
    """A stored critic-only run (a JSON of reproduce/table1/recoil_settings.py) judged by the rule as it
    is now, at ``config``'s ``expert_q``, ``gamma`` and ``tau`` (the dataclass defaults the rule
    compares settings at): (why it diverged, or None while it holds; whether it has run ``steps``
    updates, by default the steps it was asked for). An unfinished run is judged only on
    finiteness: the rest waits for its last record."""
    records = result["records"]
    finished = bool(records["step"]) and records["step"][-1] >= (result["steps"] if steps is None else steps)
    if not finished:
        return critic_not_finite(records["step"], records["q_max_abs"]), False
    return critic_diverged(records["step"], records["q_max_abs"], records["critic_loss"], config.expert_q,
                           critic_warmup(config.gamma, config.tau)), True
