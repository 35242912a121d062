"""Settings of ``recoil`` by the authors' rule, from critic-only runs (no policy, no evaluation).

    python reproduce/table1/recoil_settings.py --tasks hopper halfcheetah walker2d ant [--steps 100000]
    python reproduce/table1/recoil_settings.py --datasets walker2d-medium+expert

The released rule: start from the temperature flag's default, 1.0, and raise it through 2.5, 5,
10, 20 (the released README's ladder) until the Q functions stop diverging. V and Q never read the
policy, so ``ReCOIL.update(train_policy=False)`` follows the V/Q trajectory of a full run, and no
evaluation return is ever looked at. For each dataset (``--tasks`` names ``<task>-random+expert``,
where ``agents.campaign.recoil_settings.TASK_SETTINGS`` was chosen; ``--datasets`` any other, for a cell whose
Table 1 critics diverged under its task's setting), seed 0, settings are tried in the order
layernorm off, then on (only where no temperature passes without it), temperatures ascending.
Each setting runs all ``--steps`` updates (only a max |Q| that is no longer finite stops it
early) and is then judged by ``agents.campaign.recoil_settings.critic_diverged`` on its records, so that a Q that
overshoots and settles passes and one that keeps rising fails; the first that holds is the
dataset's choice. Records every ``--record-every`` updates: the mean critic loss over the
interval and the largest max |Q| of the target twin on any batch in it, and, as evidence beside
the rule (it never reads them), the AWR weights' interval means (their mean and the fraction at
the cap) and, on a fixed probe of offline transitions, the fraction of the policy's weight that
falls on the expert's transitions (provenance read for this record only).

Each setting is a resumable unit (checkpoint under runs/recoil_settings/, result JSON under
results/recoil_settings/<dataset>/): rerunning the command continues where it stopped. Writes
results/recoil_settings/table.md and one figure per dataset; the random+expert choices are to be
copied into ``agents.campaign.recoil_settings.TASK_SETTINGS``, the others into ``agents.campaign.recoil_settings.DATASET_SETTINGS`` (the
table prints them in that form).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from agents.campaign.recoil_settings import RULE_ORDER, critic_not_finite, judge_critic_run
from agents.campaign.results import write_json
from agents.checkpoint import holding
from agents.loop import Learner
from agents.registry import ALGORITHMS
from imitate_data import list_datasets, load_dataset
from imitate_data.files import TensorFileError, atomic_torch_save, load_tensors

ROOT = Path(__file__).resolve().parents[2]
ReCOIL = ALGORITHMS["recoil"]
RESULTS = ROOT / "results" / "recoil_settings"
RUNS = ROOT / "runs" / "recoil_settings"
PROBE_SIZE = 16_384  # offline transitions on which the expert's share of the policy weight is read


def setting_name(temperature: float, layernorm: bool) -> str:
    return f"temp{temperature:g}-ln{int(layernorm)}"


def result_path(dataset: str, temperature: float, layernorm: bool) -> Path:
    return RESULTS / dataset / f"{setting_name(temperature, layernorm)}.json"


def probe_indices(learner: Learner) -> torch.Tensor:
    """A fixed sample of offline transitions, drawn apart from the training generator."""
    generator = torch.Generator().manual_seed(PROBE_SIZE)
    return torch.randint(0, len(learner.data.offline), (PROBE_SIZE,), generator=generator)


@torch.no_grad()
def expert_weight_share(learner: Learner, idx: torch.Tensor, is_expert: torch.Tensor) -> float:
    """The fraction of the AWR weight ``min(exp(3 (min Q' - V)), 100)`` on the probe's transitions
    that falls on the expert's (``is_expert``: provenance, read here as evidence only)."""
    agent, offline = learner.algorithm, learner.data.offline
    obs, actions = offline.observations.index_select(0, idx), offline.actions.index_select(0, idx)
    with learner.autocast:  # the modules themselves: the compiled methods keep their batch shapes
        advantage = agent.critic_target(obs, actions).min(0).values.float() - agent.value(obs).float()
    weights = torch.exp(agent.cfg.awr_temperature * advantage).clamp(max=agent.cfg.awr_max_weight)
    return float((weights * is_expert).sum() / weights.sum())


def run_setting(dataset_name: str, temperature: float, layernorm: bool, steps: int, record_every: int,
                precision: str, seed: int = 0, run: bool = True) -> dict:
    """Critic-only updates until the rule fails or ``steps``; resumable. ``run=False`` only
    judges the stored result. Returns the result."""
    name, path = setting_name(temperature, layernorm), result_path(dataset_name, temperature, layernorm)
    checkpoint = RUNS / dataset_name / name / "checkpoint.pt"
    if path.exists():
        # A result is judged again by the rule as it is now: one that no longer fails and has
        # updates left continues from its checkpoint (or starts over without one).
        result = json.loads(path.read_text())
        reason, finished = judge_critic_run(result, ReCOIL.Config(), steps)
        if reason is not None or finished or not run:
            return {**result, "passed": reason is None and finished, "reason": reason}
    checkpoint.parent.mkdir(parents=True, exist_ok=True)
    with holding(checkpoint.parent):  # a second process on the same setting is refused, not interleaved
        return _train_setting(dataset_name, temperature, layernorm, steps, record_every, precision, seed,
                              checkpoint, path)


def _train_setting(dataset_name: str, temperature: float, layernorm: bool, steps: int, record_every: int,
                   precision: str, seed: int, checkpoint: Path, path: Path) -> dict:
    """``run_setting``'s updates, in the setting's folder it holds: from ``checkpoint`` if there is one,
    the result written to ``path``."""
    dataset = load_dataset(dataset_name)
    # the dataclass defaults but for the setting tried, as the rule compares settings, not the task's choice
    learner = Learner.build("recoil", dataset, steps=steps, seed=seed, precision=precision,
                            **dataclasses.asdict(ReCOIL.Config(temperature=temperature, layernorm=layernorm)))
    agent, generator = learner.algorithm, learner.generator
    records = {"step": [], "critic_loss": [], "q_max_abs": [], "value_loss": [], "v_mean": [], "q_expert_mean": [],
               "awr_weight_mean": [], "awr_weight_capped": [], "expert_weight_share": []}
    probe = probe_indices(learner)
    probe_is_expert = torch.as_tensor(np.asarray(dataset.offline.is_expert)[probe.numpy()]).float()
    step = 0
    if checkpoint.exists():
        try:
            state = load_tensors(checkpoint)
        except TensorFileError as e:
            raise TensorFileError(f"{checkpoint}: {e}. Delete it to run the setting again from its start.") from None
        agent.load_state_dict(state["algorithm"])
        generator.set_state(state["generator"])
        torch.set_rng_state(state["torch_rng"])
        step, records = state["step"], state["records"]
    learner.compile()  # as train(compile=True), the setting of the Table 1 runs
    reason = critic_not_finite(records["step"], records["q_max_abs"])
    bar = tqdm(total=steps, initial=step, desc=f"{dataset_name} {checkpoint.parent.name}", dynamic_ncols=True)
    while step < steps and reason is None:
        sums = {k: 0.0 for k in ("critic_loss", "value_loss", "v_mean", "q_expert_mean", "awr_weight_mean",
                                 "awr_weight_capped")}
        q_max = 0.0
        for _ in range(record_every):
            logs = learner.update(train_policy=False)
            for k in sums:
                sums[k] += float(logs[k])
            q = float(logs["q_max_abs"])
            q_max = q if not q <= q_max else q_max  # a NaN, once seen, stays
        step += record_every
        bar.update(record_every)
        records["step"].append(step)
        records["q_max_abs"].append(q_max)
        for k, total in sums.items():
            records[k].append(total / record_every)
        records["expert_weight_share"].append(expert_weight_share(learner, probe, probe_is_expert))
        reason = critic_not_finite(records["step"], records["q_max_abs"])
        bar.set_postfix(q_max=f"{q_max:.0f}", loss=f"{records['critic_loss'][-1]:.3g}")
        atomic_torch_save({"algorithm": agent.state_dict(), "generator": generator.get_state(),
                           "torch_rng": torch.get_rng_state(), "step": step, "records": records}, checkpoint)
    bar.close()
    if reason is None:  # the rule's judgement of a stored run, on this one's records
        reason, _ = judge_critic_run({"steps": steps, "records": records}, ReCOIL.Config())
    result = {"task": dataset.composition.task, "dataset": dataset.name, "temperature": temperature,
              "layernorm": layernorm, "seed": seed, "precision": precision, "steps": steps,
              "record_every": record_every, "probe_expert_fraction": float(probe_is_expert.mean()),
              "passed": reason is None, "reason": reason, "records": records}
    write_json(result, path)
    return result


@dataclasses.dataclass
class Choice:
    """A dataset's settings tried in the rule's order, and what the rule made of them."""
    tried: list[dict]
    chosen: dict | None = None  # the first that passed
    exhausted: bool = False  # every setting in the rule's order failed: none passes

    @property
    def outcome(self) -> str:
        if self.chosen:
            return "passed"
        return "no setting passed" if self.exhausted else "in progress"


def choose(dataset: str, steps: int, record_every: int, precision: str, run: bool = True) -> Choice:
    """The dataset's settings in the rule's order up to the first that passes; ``run=False`` only
    reads finished results (and stops at the first missing or unfinished one)."""
    tried = []
    for temperature, layernorm in RULE_ORDER:
        if not run and not result_path(dataset, temperature, layernorm).exists():
            return Choice(tried)
        result = run_setting(dataset, temperature, layernorm, steps, record_every, precision, run=run)
        tried.append(result)
        if result["passed"]:
            return Choice(tried, chosen=result)
        if result["reason"] is None:  # not finished yet (read-only pass)
            return Choice(tried)
    return Choice(tried, exhausted=True)


def plot(dataset: str, tried: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_q, ax_loss) = plt.subplots(1, 2, figsize=(10, 3.2))
    for r in tried:
        label = f"{setting_name(r['temperature'], r['layernorm'])}{' (diverged)' if r['reason'] else ''}"
        ax_q.plot(r["records"]["step"], r["records"]["q_max_abs"], marker=".", label=label)
        ax_loss.plot(r["records"]["step"], r["records"]["critic_loss"], marker=".", label=label)
    ax_q.axhline(1.1 * ReCOIL.Config.expert_q, color="k", ls="--", lw=0.8)
    ax_q.set_yscale("log")
    ax_loss.set_yscale("log")
    for ax, title in ((ax_q, "max |Q| of the target twin"), (ax_loss, "critic loss")):
        ax.set_xlabel("critic updates")
        ax.set_title(f"{dataset}: {title}", fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(RESULTS / f"{dataset}.png", dpi=100)
    plt.close(fig)


def _outcome(result: dict) -> str:
    if result["passed"]:
        return "passed"
    return result["reason"].replace("|", "&#124;") if result["reason"] else "holding (unfinished)"


def write_table(choices: dict[str, Choice], command: str) -> None:
    lines = ["# recoil: settings by the divergence rule (critic-only runs)", "",
             f"Command: `{command}`", "",
             "Rule (`agents.campaign.recoil_settings.critic_diverged`, judged once a setting has made all its updates; a max |Q| that "
             "is not finite stops it at once): max |Q| of the target twin stays finite; the critic loss at the "
             "last record is not ten times its half-way value; after the warm-up of 1 / ((1 - gamma) tau) = 20k "
             "updates, the last max |Q| is under 10 x 200 and not above 1.1 x 200 while up over 1.25x on the "
             "half-way record. Settings tried in order (layernorm off first, temperatures 1 (the released flag's "
             "default), 2.5, 5, 10, 20). No policy is trained and no return is evaluated. Evidence beside the "
             "rule (it reads none of it), at the last record: the fraction of the AWR weights at the cap of 100 "
             "(training batches), and the expert's share of the policy weight on a fixed probe of offline "
             "transitions, against the expert's share of those transitions.", "",
             "| dataset | setting | outcome | critic updates | final critic loss | max max-abs-Q | last max-abs-Q "
             "| AWR weights at cap | expert's weight share (of data) |", "|---|---|---|---|---|---|---|---|---|"]
    for dataset, choice in choices.items():
        for r in choice.tried:
            rec = r["records"]
            lines.append(f"| {dataset} | {setting_name(r['temperature'], r['layernorm'])} | "
                         f"{_outcome(r)} | {rec['step'][-1] if rec['step'] else 0} | "
                         f"{rec['critic_loss'][-1]:.3g} | {max(rec['q_max_abs']):.1f} | {rec['q_max_abs'][-1]:.1f} | "
                         f"{rec['awr_weight_capped'][-1]:.1%} | "
                         f"{rec['expert_weight_share'][-1]:.1%} ({r['probe_expert_fraction']:.1%}) |")
    lines += ["", "Chosen (by dataset; `agents.campaign.recoil_settings.TASK_SETTINGS` holds each task's random+expert choice, "
              "`agents.campaign.recoil_settings.DATASET_SETTINGS` the others):", "",
              "```python"]
    lines += [f"{dataset!r}: {{'temperature': {c.chosen['temperature']}, 'layernorm': {c.chosen['layernorm']}}},"
              if c.chosen else f"# {dataset}: {c.outcome}" for dataset, c in choices.items()]
    lines += ["```", ""] + [f"![{dataset}]({dataset}.png)" for dataset in choices]
    (RESULTS / "table.md").write_text("\n".join(lines) + "\n")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="*", default=[], help="each task's random+expert dataset")
    parser.add_argument("--datasets", nargs="*", default=[], help="any other dataset, e.g. walker2d-medium+expert")
    parser.add_argument("--steps", type=int, default=100_000)
    parser.add_argument("--record-every", type=int, default=5000)
    parser.add_argument("--precision", default="bf16", choices=["fp32", "bf16"])
    args = parser.parse_args()
    datasets = [f"{task}-random+expert" for task in args.tasks] + args.datasets
    if not datasets:
        parser.error("name --tasks or --datasets")
    torch.set_num_threads(1)
    choices = {}
    for dataset in datasets:
        choices[dataset] = choose(dataset, args.steps, args.record_every, args.precision)
        plot(dataset, choices[dataset].tried)
    # The table covers every dataset with results on disk, so runs of one dataset per core share it.
    for folder in sorted(p for p in RESULTS.iterdir() if p.name in list_datasets()):
        if folder.name not in choices:
            choices[folder.name] = choose(folder.name, args.steps, args.record_every, args.precision, run=False)
    order = sorted(choices, key=lambda name: list_datasets().index(name))  # task by task, as Table 1
    write_table({d: choices[d] for d in order}, "python reproduce/table1/recoil_settings.py --datasets " + " ".join(order)
                + f" --steps {args.steps} --record-every {args.record_every} --precision {args.precision}")
    print((RESULTS / "table.md").read_text())


if __name__ == "__main__":
    main()
