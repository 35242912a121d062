"""The sources of data, registered by the name users give them (``load_dataset(source=...)``,
``imitate-data ... --source``). ``get`` looks a name up once; everything after works on the
``Source`` it returns (``sources.base``), so a new source is one module and one entry here."""
from __future__ import annotations

import difflib

from imitate_data.registry import Composition, InputTypeError, normalise_name, registered
from imitate_data.sources.base import Inputs, Plan, Source
from imitate_data.sources.d4rl import D4RLSource
from imitate_data.sources.minari import MinariSource
from imitate_data.sources.zoo import ZooSource

SOURCES: dict[str, Source] = {source.name: source for source in (ZooSource(), D4RLSource(), MinariSource())}
DEFAULT = "zoo"


def get(name: object) -> Source:
    """The source called ``name``; a clear error for anything else."""
    if not isinstance(name, str):
        raise InputTypeError(f"source must be one of {', '.join(map(repr, SOURCES))}, not {type(name).__name__} "
                             f"({name!r}).")
    if name not in SOURCES:
        raise ValueError(f"source={name!r}: the sources are {', '.join(map(repr, SOURCES))} ({DEFAULT!r}: our own "
                         "data, the others import data).")
    return SOURCES[name]


def composition(name: object, source: Source) -> Composition:
    """The composition ``name`` names for ``source``: one of the registry's, or one of the names
    of the source's own (Minari's robotics compositions); a name of another source's says which.
    Every name a user gives comes in here, and is checked and normalised once (``normalise_name``)."""
    base = normalise_name(name)
    for owner in SOURCES.values():
        if base in owner.compositions:
            if owner is not source:
                raise ValueError(f"{base} is a {owner.compositions_note}: use source={owner.name!r}.")
            return owner.compositions[base]
    try:
        return registered(base)
    except ValueError as e:
        for owner in SOURCES.values():
            if close := difflib.get_close_matches(base, owner.compositions, n=3, cutoff=0.6):
                raise ValueError(f"{e} Compositions of source={owner.name!r} close to it: "
                                 f"{', '.join(close)}.") from None
        raise


__all__ = ["DEFAULT", "SOURCES", "Inputs", "Plan", "Source", "composition", "get"]
