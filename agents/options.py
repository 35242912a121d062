"""Options of every algorithm's ``Config``, checked in one place before anything is built.

Types come from the dataclass annotations (``bool``, ``int``, ``float``, ``str``, ``X | None``):
a bool option takes only True/False (``--set standardize=no`` is an error, not True), an int
option only integers (not 1.5, not True), a float option any finite number (not ``1e400``,
which Python reads as inf, nor NaN). Ranges are declared next to the fields with
``option(default, ...)``, a ``dataclasses.field`` whose default is the field's default::

    lr: float = option(3e-4, gt=0, le=1)

Every int and float field of a registered algorithm's Config is declared so
(``tests/test_reliability.py`` checks it); ``option(default)`` with no bounds says
"any finite number" on purpose.
"""
from __future__ import annotations

import ast
import dataclasses
import math
import numbers
import types
import typing
from dataclasses import dataclass


@dataclass(frozen=True)
class Check:
    """Bounds (``gt``/``ge``, ``lt``/``le``) and/or the allowed values (``choices``) of an option."""

    gt: float | None = None
    ge: float | None = None
    lt: float | None = None
    le: float | None = None
    choices: tuple | None = None

    def problem(self, value) -> str | None:
        if self.choices is not None and value not in self.choices:
            return f"one of {', '.join(map(str, self.choices))}"
        parts = []
        if self.gt is not None:
            parts.append(f"> {self.gt}")
        if self.ge is not None:
            parts.append(f">= {self.ge}")
        if self.lt is not None:
            parts.append(f"< {self.lt}")
        if self.le is not None:
            parts.append(f"<= {self.le}")
        ok = ((self.gt is None or value > self.gt) and (self.ge is None or value >= self.ge)
              and (self.lt is None or value < self.lt) and (self.le is None or value <= self.le))
        return None if ok else " and ".join(parts)


def option(default, *, gt=None, ge=None, lt=None, le=None, choices=None, doc: str = "") -> dataclasses.Field:
    """A Config field with ``default`` and the range its values must lie in."""
    return dataclasses.field(default=default, metadata={"check": Check(gt, ge, lt, le, tuple(choices) if choices else None),
                                                        "doc": doc})


# Ranges shared by many fields, for ``option(default, **LR)``.
LR = dict(gt=0, le=1)  # a learning rate
BATCH = dict(ge=1, le=1 << 20)  # a batch size (per source)
WIDTH = dict(ge=1, le=1 << 14)  # hidden units per layer
DISCOUNT = dict(ge=0, lt=1)  # gamma
POLYAK = dict(gt=0, le=1)  # tau
POSITIVE = dict(gt=0)
NON_NEGATIVE = dict(ge=0)


def _kinds(annotation) -> tuple[set[type], bool]:
    """({bool, int, float, str} it allows, whether None is allowed)."""
    if annotation is None or annotation is type(None):
        return set(), True
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        kinds, optional = set(), False
        for arg in typing.get_args(annotation):
            k, o = _kinds(arg)
            kinds |= k
            optional |= o
        return kinds, optional
    return {annotation}, False


def _typed(value, kinds: set[type]):
    """``value`` as the option's type, or None if it is not one."""
    if bool in kinds and isinstance(value, bool):
        return value
    if int in kinds and isinstance(value, numbers.Integral) and not isinstance(value, bool):
        return int(value)
    if float in kinds and isinstance(value, numbers.Real) and not isinstance(value, bool):
        value = float(value)
        return value if math.isfinite(value) else None
    if str in kinds and isinstance(value, str):
        return value
    return None


def _describe(kinds: set[type], optional: bool) -> str:
    names = {bool: "True or False", int: "an integer", float: "a finite number", str: "a string"}
    words = [names.get(k, k.__name__) for k in (bool, int, float, str) if k in kinds]
    words += [getattr(k, "__name__", str(k)) for k in kinds if k not in names]
    return " or ".join(words + (["None"] if optional else []))


def check_options(config_cls: type, options: dict, owner: str) -> dict:
    """``options`` checked against ``config_cls``'s fields (names, types, ranges) and converted
    (an int given for a float option becomes a float); raises ValueError naming the option,
    what it must be, and its default."""
    fields = {f.name: f for f in dataclasses.fields(config_cls)}
    unknown = sorted(set(options) - set(fields))
    if unknown:
        raise ValueError(f"{owner}: unknown option(s) {', '.join(unknown)}; options are {', '.join(sorted(fields))}.")
    hints = typing.get_type_hints(config_cls)
    checked = {}
    for key, value in options.items():
        field = fields[key]
        kinds, optional = _kinds(hints[key])
        default = field.default if field.default is not dataclasses.MISSING else None
        if value is None and optional:
            checked[key] = None
            continue
        typed = _typed(value, kinds)
        if typed is None:
            raise ValueError(f"{owner}: {key} must be {_describe(kinds, optional)}; got {value!r} "
                             f"(default {default!r}).")
        check = field.metadata.get("check")
        if check is not None and not isinstance(typed, bool) and (problem := check.problem(typed)) is not None:
            raise ValueError(f"{owner}: {key} must be {problem}; got {value!r} (default {default!r}).")
        checked[key] = typed
    return checked


def sizing_options(config: object) -> dict[str, object]:
    """The options of ``config`` that size an update's memory: its batch sizes and layer widths
    (the fields declared with the ``BATCH`` and ``WIDTH`` ranges), for the error of an update
    that asked for more memory than there is."""
    sizing = (Check(**BATCH), Check(**WIDTH))
    return {f.name: getattr(config, f.name) for f in dataclasses.fields(config) if f.metadata.get("check") in sizing}


def check_run_arguments(*, steps, seed, eval_every, eval_episodes) -> None:
    """The loop's own arguments: integers within what a run can hold."""
    bounds = {"steps": (0, 1_000_000_000), "seed": (0, 2**63 - 1), "eval_every": (1, 1_000_000_000),
              "eval_episodes": (1, 100_000)}
    values = {"steps": steps, "seed": seed, "eval_every": eval_every, "eval_episodes": eval_episodes}
    for key, value in values.items():
        low, high = bounds[key]
        if isinstance(value, bool) or not isinstance(value, numbers.Integral) or not low <= value <= high:
            why = " (a score needs at least one episode)" if key == "eval_episodes" else ""
            raise ValueError(f"{key} must be >= {low} and <= {high}, an integer{why}; got {value!r}.")
    if steps // eval_every > 100_000:
        raise ValueError(f"steps={steps} with eval_every={eval_every} would evaluate {steps // eval_every} times "
                         "(at most 100000): evaluate less often.")


def options_of(items: list[str]) -> dict:
    """``--set KEY=VALUE`` items -> options (Python literals, else plain strings); a key given
    twice is an error (which value was meant cannot be known)."""
    options = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"--set {item!r}: use KEY=VALUE")
        if key in options:
            raise ValueError(f"--set: {key} is given twice ({options[key]!r} and {value!r}); give each option once.")
        try:
            options[key] = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            options[key] = value  # a plain string, e.g. divergence=reverse_kl
    return options
