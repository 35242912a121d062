"""The precision of a run's updates: fp32, or bf16 autocast with the products in native kernels
or emulated (``agents.bf16``); ``"auto"`` picks bf16 where the device has native kernels."""
from __future__ import annotations

import contextlib

import torch

from agents.bf16 import emulated_bf16_gemms

PRECISIONS = ("fp32", "bf16", "auto")


def native_bf16(device: str = "cpu") -> bool:
    """Whether ``device`` runs bf16 matmuls in hardware kernels: on a CPU, oneDNN's bf16 path
    (AVX-512 or AMX). Without it, bf16 updates run with emulated products (``agents.bf16``)."""
    kind = device.split(":")[0]
    if kind == "cuda":
        return torch.cuda.is_bf16_supported()
    return kind == "cpu" and torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported()


def resolve_precision(precision: str, device: str = "cpu") -> str:
    """``precision`` itself, or for ``"auto"`` bf16 where ``device`` has native bf16, else fp32
    (emulated bf16 costs a little more than fp32: ``benchmarks/bench_precision.py``)."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(map(repr, PRECISIONS))}, got {precision!r}")
    if precision == "auto":
        return "bf16" if native_bf16(device) else "fp32"
    return precision


def update_precision(device: str, precision: str) -> contextlib.AbstractContextManager:
    """The context of one update: bf16 autocast for ``precision="bf16"``, without autocast's
    weight-cast cache. An update steps a network and may use it again (ReCOIL's V after its
    step), and the cache would serve the pre-step bf16 weights until the region ends. Compiled
    losses cast inside their graphs, so their results are the same either way. On a CPU without
    native bf16 the products inside are emulated (``agents.bf16``): autocast's reference kernels
    there took 14-19x fp32's time."""
    if precision != "bf16":
        return contextlib.nullcontext()
    kind = device.split(":")[0]
    autocast = torch.autocast(kind, dtype=torch.bfloat16, cache_enabled=False)
    if kind != "cpu" or native_bf16(device):
        return autocast
    return _Both(emulated_bf16_gemms(), autocast)


class _Both:
    """Two reusable contexts entered as one, reusable too (a generator context is not)."""

    def __init__(self, outer: contextlib.AbstractContextManager, inner: contextlib.AbstractContextManager):
        self.outer, self.inner = outer, inner

    def __enter__(self) -> None:
        self.outer.__enter__()
        try:
            self.inner.__enter__()
        except BaseException:
            self.outer.__exit__(None, None, None)
            raise

    def __exit__(self, *exc) -> None:
        try:
            self.inner.__exit__(*exc)
        finally:
            self.outer.__exit__(*exc)
