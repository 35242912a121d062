"""``load_dataset``: a composition name in, an ``ImitationDataset`` out.

The data comes from our own zoo (``source="zoo"``, the default), from D4RL's files
(``source="d4rl"``) or from Minari datasets (``source="minari"``, also the robotics
compositions); see ``sources``."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import gymnasium as gym
import numpy as np

from imitate_data import sources, storage, transition_cache
from imitate_data.errors import DatasetError
from imitate_data.registry import Composition, DatasetSizes, InputTypeError
from imitate_data.sources import Inputs, Plan, Source
from imitate_data.transitions import Transitions


@dataclass(frozen=True)
class ImitationDataset:
    """One benchmark dataset: the ``offline`` mixture and the ``expert`` split."""

    name: str
    composition: Composition
    sizes: DatasetSizes
    offline: Transitions
    expert: Transitions
    metadata: dict = field(repr=False)
    minari_ids: dict[str, str] = field(repr=False)  # split -> Minari id

    @property
    def initial_observations(self) -> np.ndarray:
        """d0: the first observation of every trajectory of the mixture (expert and offline)."""
        return self.offline.initial_observations

    def _scores(self, keys: tuple[str, str] = ("ref_min_score", "ref_max_score")) -> tuple[float, float]:
        return storage.reference_scores(self.metadata, f"{self.name} ({self.minari_ids.get('offline')})", keys,
                                        "Its metadata is damaged: `imitate-data verify` names the command that "
                                        "repairs it.")

    @property
    def ref_min_score(self) -> float:
        return self._scores()[0]

    @property
    def ref_max_score(self) -> float:
        return self._scores()[1]

    @property
    def observation_layout(self) -> dict[str, list[int]] | None:
        """Where each entry of a goal-conditioned task's Dict observations lies in the flat state
        that ``offline``, ``expert`` and ``make_env()`` hold, ``{entry: [start, stop]}``; None for
        tasks observed as flat vectors."""
        return self.metadata["imitate_data"].get("observation_layout")

    @property
    def source(self) -> str:
        """Where the data came from: 'zoo' (ours), 'd4rl' or 'minari'."""
        return self.metadata["imitate_data"].get("source", sources.DEFAULT)

    @property
    def evaluation_note(self) -> str:
        """How far scores measured in ``make_env()`` compare with the papers'."""
        return sources.get(self.source).evaluation_note(self.composition, self.metadata)

    @property
    def approximate_scores(self) -> bool:
        """True when ``make_env()`` is not the environment the data was recorded in (D4RL's v2 data
        evaluated in Gymnasium's v5)."""
        return bool(self.metadata["imitate_data"].get("approximate_scores", False))

    def make_env(self, **kwargs) -> gym.Env:
        """The Gymnasium environment the data came from (``gym.make`` kwargs pass through); for
        D4RL data its v5 successor (see ``evaluation_note``)."""
        return sources.get(self.source).make_env(self.composition, self.metadata, **kwargs)

    def normalize_score(self, returns):
        """100 * (R - ref_min) / (ref_max - ref_min) on this package's measured reference scores."""
        return 100.0 * (np.asarray(returns, dtype=np.float64) - self.ref_min_score) / (
            self.ref_max_score - self.ref_min_score)

    def d4rl_normalize_score(self, returns):
        """The same on D4RL's reference scores (v2 environments), for comparison with papers."""
        low, high = self._scores(("d4rl_ref_min_score", "d4rl_ref_max_score"))
        return 100.0 * (np.asarray(returns, dtype=np.float64) - low) / (high - low)

    def minari_datasets(self) -> dict:
        """Both splits as ``minari.MinariDataset`` objects."""
        import minari

        for sid in self.minari_ids.values():  # else Minari fails on the first episode, naming no file
            if missing := storage.missing_sources(sid):
                raise DatasetError(storage.missing_sources_message(sid, missing))
        with storage.minari_env():  # Minari reads MINARI_DATASETS_PATH itself: give it the absolute root
            return {split: minari.load_dataset(sid) for split, sid in self.minari_ids.items()}


def check_arguments(sizes: object, files: object = None, folder: object = None) -> None:
    """Clear errors for arguments of the wrong type, before anything is read or written (the
    name's are ``sources.composition``'s)."""
    if not isinstance(sizes, DatasetSizes):
        raise InputTypeError(f"sizes must be a DatasetSizes, e.g. DatasetSizes(offline_steps=5000) (or "
                             f"DatasetSizes.parse('offline_steps=5000')), not {type(sizes).__name__} ({sizes!r}).")
    if files is not None and (not isinstance(files, dict)
                              or not all(isinstance(k, str) and isinstance(v, (str, Path)) for k, v in files.items())):
        raise InputTypeError(f"files must map levels to paths, e.g. {{'random': 'hopper_random-v2.hdf5', 'expert': "
                             f"'hopper_expert-v2.hdf5'}}, not {files!r}.")
    if folder is not None and not isinstance(folder, (str, Path)):
        raise InputTypeError(f"folder must be a path, not {type(folder).__name__} ({folder!r}).")


def build_dataset(name: str, sizes: DatasetSizes = DatasetSizes(), *, progress: bool = True,
                  force: bool = False, jobs: int = 1) -> None:
    """Record and compose ``name`` (and its sources) from the zoo unless already built and
    current; ``jobs`` processes record (the same bytes whatever their number)."""
    check_arguments(sizes)
    zoo = sources.get(sources.DEFAULT)
    zoo.build(zoo.plan(sources.composition(name, zoo), sizes, Inputs()), progress=progress, force=force, jobs=jobs)


def make_ready(source: Source, plan: Plan, *, build: bool = True, progress: bool = True, jobs: int = 1) -> None:
    """Check ``plan``'s status; build what it lacks (unless ``build`` is False: then say how) with
    ``jobs`` recording processes, and check again: afterwards it loads, or this raised why not."""
    comp = plan.composition
    problems = source.status(plan)
    if not problems:
        return
    if not build:
        raise DatasetError(f"{source.describe(comp)} is not ready: {'; '.join(problems)}. {source.build_hint(plan)}")
    source.build(plan, progress=progress, jobs=jobs)
    problems = source.status(plan)
    if problems:
        raise DatasetError(f"{source.describe(comp)}: still not ready after {source.build_verb}: {'; '.join(problems)}")


def load_dataset(name: str, *, build: bool = True, progress: bool = True, sizes: DatasetSizes = DatasetSizes(),
                 source: str = "zoo", files: dict[str, str | Path] | None = None, folder: str | Path | None = None,
                 download: bool = False, jobs: int = 1) -> ImitationDataset:
    """Load a composition such as ``hopper-random+expert``, building it first if needed (``jobs``
    processes record; the bytes are the same whatever their number).

    ``sizes`` other than the protocol's give a separate dataset (its own Minari namespace).
    ``source="d4rl"`` composes D4RL's files (``files={"random": path, "expert": path}``, or
    ``folder`` / ``$IMITATE_DATA_D4RL_DIR`` holding ``hopper_random-v2.hdf5`` ...);
    ``source="minari"`` composes datasets in the local Minari root (``download=True``: let
    Minari fetch them), including the robotics compositions (``robotics_datasets()``).
    """
    check_arguments(sizes, files, folder)
    found = sources.get(source)
    plan = found.plan(sources.composition(name, found), sizes, Inputs(files, folder, download))
    make_ready(found, plan, build=build, progress=progress, jobs=jobs)
    return load_splits(plan.composition, sizes, plan.recipe.split_ids)


def load_splits(comp: Composition, sizes: DatasetSizes, split_ids: dict[str, str]) -> ImitationDataset:
    """The splits ``split_ids`` as they are on disk, no status checks (``load_dataset`` makes them ready first)."""
    splits = {split: Transitions(**transition_cache.load_cache(sid)) for split, sid in split_ids.items()}
    ds = ImitationDataset(comp.name, comp, sizes, splits["offline"], splits["expert"],
                          storage.read_metadata(split_ids["offline"]), split_ids)
    ds._scores()  # the scores that normalise every result: checked before anything trains on the data
    return ds
