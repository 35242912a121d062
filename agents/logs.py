"""What a run writes as it goes, one writer a format: ``log.csv``, ``curve.png`` and, with
``log="tensorboard"``, TensorBoard events."""
from __future__ import annotations

import csv
from pathlib import Path

from imitate_data.files import atomic_file

LOGS = ("csv", "tensorboard")


def write_csv_log(history: list[dict], path: Path) -> None:
    """``log.csv``: one row per evaluation, rewritten whole (atomically) at each."""
    with atomic_file(path) as tmp, open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, list(history[0]))
        writer.writeheader()
        writer.writerows(history)


def plot_curve(history: list[dict], path: Path, title: str, diagnostics: tuple[str, ...] = ()) -> None:
    """``curve.png``: the normalized score at each evaluation, and beside it the algorithm's value
    diagnostics where it has any."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2 if diagnostics else 1, figsize=(10 if diagnostics else 5, 3.2), squeeze=False)
    steps = [row["step"] for row in history]
    ax = axes[0, 0]
    ax.plot(steps, [row["normalized_score"] for row in history], marker="o")
    ax.set_xlabel("gradient steps")
    ax.set_ylabel("normalized score")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    if diagnostics:  # last update's values at each evaluation; symlog: Q near 200, weights near 0
        ax = axes[0, 1]
        for key in diagnostics:
            ax.plot(steps, [row[key] for row in history], marker=".", label=key)
        ax.set_yscale("symlog", linthresh=1.0)
        ax.set_xlabel("gradient steps")
        ax.set_title("value diagnostics (last batch)", fontsize=9)
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_file(path) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)


class TensorBoardLog:
    """Every scalar of the history's rows as TensorBoard events in ``<run>/tensorboard/``: tags
    ``eval/`` (returns, scores), ``diagnostics/`` (the algorithm's value diagnostics) and
    ``train/`` (losses and the rest of the last update's logs), at the row's step."""

    FOLDER = "tensorboard"
    EVAL_KEYS = ("return_mean", "return_std", "normalized_score", "d4rl_normalized_score")

    @staticmethod
    def writer_class() -> type:
        """torch's ``SummaryWriter``, or one line naming the extra that installs TensorBoard."""
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError as e:
            raise ImportError(f"log='tensorboard' needs tensorboard, which is not installed ({e}): pip install "
                              "'imitate-data[tensorboard]'.") from None
        return SummaryWriter

    def __init__(self, out: Path, diagnostics: tuple[str, ...], resume_step: int | None):
        # A resumed run hides what a killed one wrote after its checkpoint (its rows are written again).
        purge = None if resume_step is None else resume_step + 1
        self.writer = self.writer_class()(log_dir=str(out / self.FOLDER), purge_step=purge)
        self.diagnostics = diagnostics

    def tag(self, key: str) -> str:
        group = "eval" if key in self.EVAL_KEYS else "diagnostics" if key in self.diagnostics else "train"
        return f"{group}/{key}"

    def write(self, row: dict) -> None:
        for key, value in row.items():
            if key != "step":
                self.writer.add_scalar(self.tag(key), value, row["step"])
        self.writer.flush()  # readable at once, and nothing of an evaluation is lost to a kill after it

    def close(self) -> None:
        self.writer.close()
