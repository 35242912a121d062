"""Result files of the campaign's runs: their names (``stem_of``, ``key_of``), their schema and
checks (``check_result``, ``read_result``), and how a damaged one is set aside.

``results/runs/<algorithm>/<dataset key>/<stem>.json``, one per finished run, small and meant
to be committed. Reads JSON only (no Ray, no checkpoints)."""
from __future__ import annotations

import json
import math
import os
import re
from pathlib import Path

from imitate_data import DatasetSizes
from imitate_data.files import atomic_write_text

RUNS_ROOT = Path("runs") / "sweep"  # checkpoints and logs: not committed (runs/ is gitignored)

RESULTS_ROOT = Path("results") / "runs"  # one JSON per finished run: committed
STEM = re.compile(r"seed(?P<seed>\d+)-(?P<steps>\d+)(?P<suffix>(-[a-z0-9]+)*)")


def stem_of(seed: int, steps: int, precision: str, compile: bool) -> str:
    """The name of a run's folder and result file: fp32, the default, keeps the short name; other
    settings name themselves, so that fp32, bf16 and compiled runs never overwrite each other."""
    return f"seed{seed}-{steps}" + ("" if precision == "fp32" else f"-{precision}") + ("-compiled" if compile else "")


def key_of(dataset: str, sizes: DatasetSizes) -> str:
    """A run's dataset folder: a non-canonical size (a test or benchmark variant) gets its
    namespace appended, so that it can never pass for the protocol's dataset in a table."""
    return dataset if sizes.is_canonical else f"{dataset}@{sizes.namespace}"


class ResultError(ValueError):
    """A result file that cannot be used: unreadable, not a result, scores that are not finite, or
    another run's than its path names. It counts as unfinished (``imitate-sweep run`` sets it
    aside and runs the run again)."""


# What the table and the sweep read of every result, with its type; the others are optional.
_REQUIRED = {"algorithm": str, "dataset": str, "seed": int, "steps": int, "precision": str, "eval_every": int,
             "eval_episodes": int, "final_episodes": int, "evaluations": list, "last_evaluation": dict,
             "final_evaluation": (dict, type(None)), "wall_time_s": (int, float)}
_OPTIONAL = {"compile": bool, "options": dict, "config": dict, "sizes": (dict, type(None)), "dataset_key": str,
             "resumed_from_step": (int, type(None)), "continued_from": (str, type(None))}
SCORE_KEYS = ("normalized_score", "d4rl_normalized_score")


def check_result(result: object, path: Path) -> dict:
    """``result`` if the table can use it as the result at ``path`` (``<results>/<algorithm>/<dataset
    key>/<stem>.json``): its fields of the right types, every score finite, and the run it records
    the one its path names; else a ``ResultError`` naming ``path`` and what is wrong."""
    def bad(why: str) -> ResultError:
        return ResultError(f"{path}: {why}")

    if not isinstance(result, dict):
        raise bad(f"it holds a JSON {type(result).__name__}, not a result")
    for fields, required in ((_REQUIRED, True), (_OPTIONAL, False)):
        for key, kind in fields.items():
            if key not in result:
                if required:
                    raise bad(f"it has no {key!r}")
                continue
            if isinstance(result[key], bool) and kind is not bool or not isinstance(result[key], kind):
                raise bad(f"its {key} is {result[key]!r}, not of the type a result holds")
    rows = [("final_evaluation", result["final_evaluation"]), ("last_evaluation", result["last_evaluation"])]
    rows += [(f"evaluation {k}", row) for k, row in enumerate(result["evaluations"])]
    for where, row in rows:
        if row is None:
            continue
        scores = [row.get(key) if isinstance(row, dict) else None for key in SCORE_KEYS]
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in scores):
            raise bad(f"the scores of its {where} are {scores}, not finite numbers")
        if where != "final_evaluation" and not isinstance(row.get("step"), int):
            raise bad(f"its {where} has no step")
    try:
        sizes = DatasetSizes(**result["sizes"]) if result.get("sizes") else DatasetSizes()
    except (TypeError, ValueError) as e:
        raise bad(f"its sizes are not a dataset's ({e})") from None
    key = key_of(result["dataset"], sizes)
    if result.get("dataset_key", key) != key:
        raise bad(f"its dataset_key {result['dataset_key']!r} is not {key!r}, its dataset's and sizes'")
    named = (path.parent.parent.name, path.parent.name, path.stem)
    recorded = (result["algorithm"], key,
                stem_of(result["seed"], result["steps"], result["precision"], result.get("compile", False)))
    if named != recorded:
        raise bad(f"it records the run {'/'.join(recorded)}, not the {'/'.join(named)} its path names")
    return result


def read_result(path: Path) -> dict:
    """The result in ``path``, checked (``check_result``); a missing file raises FileNotFoundError,
    anything else that cannot be used a ``ResultError`` naming the file."""
    path = Path(path)
    try:
        result = json.loads(path.read_text())
    except FileNotFoundError:
        raise
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise ResultError(f"{path}: it cannot be read as JSON ({e})") from None
    return check_result(result, path)


def load_results(root: Path, damaged: list[str] | None = None) -> list[dict]:
    """Every result under ``root`` (``read_result``). One that cannot be used raises its
    ``ResultError``, or, with ``damaged`` given, is left out and described there."""
    results = []
    for path in sorted(Path(root).glob("*/*/*.json")):
        try:
            results.append(read_result(path))
        except ResultError as e:
            if damaged is None:
                raise
            damaged.append(str(e))
    return results


def write_json(obj: object, path: Path) -> None:
    """``obj`` as indented JSON, written atomically (never a half-written file)."""
    atomic_write_text(path, json.dumps(obj, indent=1) + "\n")


def read_json(path: Path) -> dict | None:
    """The JSON object in ``path``, or None where there is none to read (a run folder's own files,
    which the run writes again)."""
    try:
        found = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, ValueError):
        return None
    return found if isinstance(found, dict) else None


def finished_result(path: Path) -> dict | None:
    """The result in ``path`` if it reads back as the run's (``read_result``); None if it is
    missing or cannot be used (``damage`` says why)."""
    try:
        return read_result(path)
    except (FileNotFoundError, ResultError):
        return None


def damage(path: Path) -> str | None:
    """Why the result file ``path`` cannot be used, or None where it can or is not there."""
    try:
        read_result(path)
    except FileNotFoundError:
        return None
    except ResultError as e:
        return str(e)
    return None


def set_aside(path: Path) -> Path:
    """Move the damaged result ``path`` out of the run's way, to ``<name>.damaged`` (``-2``, ``-3``...
    where taken): it may be all that is left of the run, so it is never overwritten."""
    for k in range(1, 1000):
        aside = path.with_name(f"{path.name}.damaged" + (f"-{k}" if k > 1 else ""))
        try:
            os.link(path, aside)  # fails where the name is taken: nothing is replaced
        except FileExistsError:
            continue
        path.unlink()
        return aside
    raise FileExistsError(f"{path}: 999 damaged copies are already beside it; move them away")


def result_stems(root: Path, depth_glob: str) -> set[tuple[str, str, str]]:
    found = set()
    for path in Path(root).glob(depth_glob):
        algorithm, dataset, stem = path.parts[-3], path.parts[-2], path.name.removesuffix(".json")
        if STEM.fullmatch(stem):  # not temporary files nor other folders
            found.add((algorithm, dataset, stem))
    return found
