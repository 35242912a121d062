"""What every source of data does, and the parts of it they share.

A source (the zoo, D4RL files, Minari datasets) turns a composition into a ``Plan``: its sizes
and the recipe of its splits (``compose.SplitRecipe``). ``status`` says what stands between the
plan and data that loads, ``build`` writes the source datasets (recorded from the zoo, or
imported) and hands them to ``compose.compose_splits`` for the splits and caches. Each source
measures or reads its reference scores while it builds (the zoo from its own policies, an
import from the file's table or its episodes); the measurement of the random policy's return
and the validation of the scores are shared here. ``sources.SOURCES`` registers the sources by
the name users give (``load_dataset(source=...)``, ``--source``).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Protocol

import gymnasium as gym

from imitate_data import storage
from imitate_data.collect import Outcome, WorkerPool, base_seed, evaluate
from imitate_data.compose import SplitRecipe, metadata_problem
from imitate_data.policies import UniformRandomPolicy
from imitate_data.registry import Composition, DatasetSizes


@dataclass(frozen=True)
class Inputs:
    """Where imported data comes from: ``load_dataset``'s ``files=``, ``folder=`` and ``download=``."""

    files: dict[str, str | Path] | None = None
    folder: str | Path | None = None
    download: bool = False

    @property
    def given(self) -> bool:
        return self.files is not None or self.folder is not None or self.download


@dataclass(frozen=True)
class Plan:
    """What a source makes of a composition: its sizes and the recipe of its splits."""

    composition: Composition
    sizes: DatasetSizes
    recipe: SplitRecipe


class Source(Protocol):
    """A kind of data that composes into the benchmark datasets."""

    name: str  # what load_dataset(source=...) and --source take
    imported: bool  # data from outside the package, in a namespace of its own (listed as found on disk)
    compositions: dict[str, Composition]  # names it accepts besides the registry's (Minari: robotics)
    compositions_note: str  # what those are, for the error that names the source to use
    build_verb: str  # "building", "importing": what ``build`` does, for errors

    def plan(self, comp: Composition, sizes: DatasetSizes, inputs: Inputs) -> Plan:
        """The plan that loads or builds ``comp`` from ``inputs`` (refused where they do not apply)."""

    def recorded(self, comp: Composition, sizes: DatasetSizes) -> Plan:
        """The plan of ``comp`` as it is on disk, without its inputs (``info``, ``verify``)."""

    def status(self, plan: Plan) -> list[str]:
        """What stands between ``plan`` and data that loads (empty: ready)."""

    def build(self, plan: Plan, *, progress: bool = True, force: bool = False, jobs: int = 1) -> None:
        """Write what ``plan`` needs that is missing or stale; ``force``: its sources too. ``jobs``
        processes record episodes (the same bytes whatever their number)."""

    def describe(self, comp: Composition) -> str:
        """``comp`` named for messages (imports say their source)."""

    def build_hint(self, plan: Plan) -> str:
        """The command that makes ``plan`` ready, for the error of a load that may not build."""

    def repair(self, comp: Composition, sizes: DatasetSizes, plan: Plan | None, damaged: list[str | None]) -> str:
        """The cheapest command that repairs a composition whose ``damaged`` sources (ids; ``[None]``
        when its record is unreadable) are named by ``verify`` (``plan``: ``recorded``'s, or None)."""

    def listed(self, sizes: DatasetSizes, broken: list[str], suite: str = "locomotion") -> list[str]:
        """``imitate-data list``'s lines for this source (our own compositions: those of ``suite``,
        see ``registry.list_datasets``); a composition that cannot be read is shown as broken and
        why is appended to ``broken``."""

    def info(self, comp: Composition, metadata: dict) -> dict:
        """What ``imitate-data info`` adds for a split of this source (``metadata``: the offline split's)."""

    def make_env(self, comp: Composition, metadata: dict, **kwargs) -> gym.Env:
        """The environment to evaluate in (``ImitationDataset.make_env``)."""

    def expected_env(self, plan: Plan) -> str:
        """The environment id ``plan``'s data must record: the one its task is evaluated in."""

    def evaluation_note(self, comp: Composition, metadata: dict) -> str:
        """How far scores measured in ``make_env()`` compare with the papers'."""


def installed_version(distribution: str) -> str | None:
    """The installed version of ``distribution``, or None where it is not installed."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(distribution)
    except PackageNotFoundError:
        return None


def package_version() -> str:
    return installed_version("imitate-data") or "0+unknown"


# What a recording's bytes depend on besides the code, the zoo and the seed: the simulator and the
# numerics of the policy. Another MuJoCo release changes the physics slightly, and chaotic tasks
# (ant above all) then roll out other episodes from the same seeds.
RECORDING_STACK = ("mujoco", "gymnasium", "numpy", "torch")


def software_versions() -> dict[str, str | None]:
    """The installed versions of ``RECORDING_STACK`` (None where one is missing)."""
    return {name: installed_version(name) for name in RECORDING_STACK}


def source_problem(sid: str, fmt: int, absent: str, format_words: tuple[str, str],
                   current: Callable[[dict], str | None]) -> str | None:
    """Why source dataset ``sid`` cannot be used as it is, or None: it is ``absent`` (e.g. "is not
    built"), of another format than ``fmt`` (``format_words``: how to name the format found and
    this package's), its metadata fails ``compose.metadata_problem``, its HDF5 file does not open or
    count its episodes (``storage.structure_problem``), or ``current`` says why its recorded
    provenance (``imitate_data`` of its metadata) no longer matches."""
    if not storage.exists(sid):
        return f"{sid} {absent}"
    meta = storage.read_metadata(sid)
    recorded = meta.get("imitate_data", {})
    if recorded.get("format") != fmt:
        return f"{sid} has {format_words[0]} {recorded.get('format')}, this package {format_words[1]} {fmt}"
    if (problem := metadata_problem(sid, meta)) is not None:
        return problem
    if (problem := storage.structure_problem(sid, meta)) is not None:  # a truncated file: only remaking it mends it
        return problem
    return current(recorded)


def random_policy_outcome(env: gym.Env, task: str, sizes: DatasetSizes, progress: bool,
                          pool: WorkerPool | None = None) -> Outcome:
    """What uniform random actions (D4RL's random level) achieve over ``sizes.reference_episodes``
    episodes seeded from ``(task, sizes.seed)``: its mean return is ref_min_score as measured here."""
    policy = UniformRandomPolicy(env.action_space.low, env.action_space.high)
    return evaluate(env, policy, base_seed(task, "reference", "random", sizes.seed), sizes.reference_episodes,
                    progress, desc=f"{task} ref_min_score (random)", pool=pool)


def random_policy_return(env: gym.Env, task: str, sizes: DatasetSizes, progress: bool,
                         pool: WorkerPool | None = None) -> float:
    """ref_min_score as measured here (``random_policy_outcome``)."""
    return random_policy_outcome(env, task, sizes, progress, pool).mean_return


def checked_scores(low: float, high: float, where: str, fix: str) -> tuple[float, float]:
    """(low, high) as reference scores, or the ``DatasetError`` of scores that cannot normalise
    (not finite, or high <= low), saying ``fix``; checked before anything is written with them."""
    return storage.reference_scores({"ref_min_score": low, "ref_max_score": high}, where, fix=fix)
