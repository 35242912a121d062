"""bf16 autocast's matrix products emulated on CPUs without native bf16 ones (AVX2-only x86).

There aten falls back to reference kernels: a compiled ``recoil`` update under bf16 autocast took
1.56 s against 81 ms in fp32 on an AVX2-only AMD EPYC (``benchmarks/bench_precision.py``).
Emulated, a product takes the operands autocast casts to bf16, multiplies them in a float32
GEMM and rounds the result to bf16 once. A product of two bf16 numbers is exact in float32 and
the sum accumulates in float32, as in oneDNN's AVX-512-BF16 and AMX kernels and in the
reference ones: the same arithmetic, up to the order of summation (which differs between those
kernels too; ``tests/test_agents/test_bf16.py`` measures the difference). Everything else
autocast does (which ops cast, the bf16 tensors between layers) is left to autocast.

``emulated_bf16_gemms()`` installs the emulation for ``linear``, ``mm``, ``addmm``, ``bmm`` and
``baddbmm`` (the products of this package's networks) in the kernels autocast runs on a CPU,
for the duration of a ``with`` block: ``agents.precision.update_precision`` enters it around every
bf16 update on a CPU without native bf16. Other products (``matmul``, convolutions) keep
autocast's own kernels.
"""
from __future__ import annotations

import contextlib
import warnings
from typing import Optional

import torch

BF16 = torch.bfloat16


@torch.library.custom_op("imitate_agents::bf16_gemm", mutates_args=())
def bf16_gemm(a: torch.Tensor, b: torch.Tensor, bias: Optional[torch.Tensor]) -> torch.Tensor:
    """``bias + a @ b`` of bf16 operands, 2-D or batched 3-D, accumulated in float32 and rounded
    to bf16 once. An operator of its own, so that torch.compile keeps its rounding (inductor
    may drop a float32 -> bf16 -> float32 round trip it fuses)."""
    with torch.autocast("cpu", enabled=False):
        a32, b32 = a.float(), b.float()
        if a.dim() == 2:
            out = torch.mm(a32, b32) if bias is None else torch.addmm(bias.float(), a32, b32)
        else:
            out = torch.bmm(a32, b32) if bias is None else torch.baddbmm(bias.float(), a32, b32)
    return out.to(BF16)


@bf16_gemm.register_fake
def _(a: torch.Tensor, b: torch.Tensor, bias: Optional[torch.Tensor]) -> torch.Tensor:
    return a.new_empty((*a.shape[:-1], b.shape[-1]), dtype=BF16)


def _save(ctx, inputs: tuple, output: torch.Tensor) -> None:
    a, b, bias = inputs
    ctx.save_for_backward(a, b)
    ctx.bias_shape = None if bias is None else bias.shape


def _backward(ctx, grad: torch.Tensor) -> tuple:
    # The gradients of a bf16 addmm/baddbmm under autocast: bf16 products; the bias's, a bf16 sum.
    a, b = ctx.saved_tensors
    grad = grad.to(BF16)
    grad_a = bf16_gemm(grad, b.transpose(-1, -2), None) if ctx.needs_input_grad[0] else None
    grad_b = bf16_gemm(a.transpose(-1, -2), grad, None) if ctx.needs_input_grad[1] else None
    needs_bias = ctx.bias_shape is not None and ctx.needs_input_grad[2]
    return grad_a, grad_b, grad.sum_to_size(ctx.bias_shape) if needs_bias else None


bf16_gemm.register_autograd(_backward, setup_context=_save)


def _cast(value):
    """What autocast does to an argument of a bf16 op: float32 tensors become bf16."""
    return value.to(BF16) if isinstance(value, torch.Tensor) and value.dtype == torch.float32 else value


def _emulable(*tensors: Optional[torch.Tensor]) -> bool:
    """float32 or bf16 operands, outside torch.func's transforms (``agents.compile.fused_backward``),
    which a custom operator's autograd does not take: autocast's own kernels run there."""
    return (all(t is None or t.dtype in (torch.float32, BF16) for t in tensors)
            and torch._C._functorch.peek_interpreter_stack() is None)


def _as_autocast(op, *args, **kwargs) -> torch.Tensor:
    """Autocast's own kernel: the arguments cast, the op run in bf16 (reference kernels here)."""
    with torch.autocast("cpu", enabled=False):
        return op(*map(_cast, args), **{k: _cast(v) for k, v in kwargs.items()})


def _linear(input: torch.Tensor, weight: torch.Tensor, bias: Optional[torch.Tensor] = None) -> torch.Tensor:
    if not _emulable(input, weight, bias):
        return _as_autocast(torch.nn.functional.linear, input, weight, bias)
    x = _cast(input)
    out = bf16_gemm(x.reshape(-1, x.shape[-1]), _cast(weight).t(), _cast(bias))
    return out.reshape(*input.shape[:-1], weight.shape[0])


def _product(op, batched: bool):
    def product(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        if not _emulable(a, b) or a.dim() != (3 if batched else 2):
            return _as_autocast(op, a, b)
        return bf16_gemm(_cast(a), _cast(b), None)
    return product


def _product_with_bias(op, batched: bool):
    def product(bias: torch.Tensor, a: torch.Tensor, b: torch.Tensor, *, beta=1, alpha=1) -> torch.Tensor:
        if beta != 1 or alpha != 1 or not _emulable(bias, a, b) or a.dim() != (3 if batched else 2):
            return _as_autocast(op, bias, a, b, beta=beta, alpha=alpha)
        return bf16_gemm(_cast(a), _cast(b), _cast(bias))
    return product


KERNELS = {
    "linear": _linear,
    "mm": _product(torch.mm, batched=False),
    "bmm": _product(torch.bmm, batched=True),
    "addmm": _product_with_bias(torch.addmm, batched=False),
    "baddbmm": _product_with_bias(torch.baddbmm, batched=True),
}


class emulated_bf16_gemms:
    """``with emulated_bf16_gemms():`` bf16 autocast on a CPU computes ``KERNELS``' products
    emulated; on leaving, autocast's own kernels are back. Reusable, as ``torch.autocast``.

    torch.compile's caches key a graph on the traced Python code, which does not show which
    kernels autocast runs: the on-disk ones are off inside, since a graph compiled with
    autocast's own kernels would otherwise be served to an emulated run, and the other way
    round. Its in-process cache of compiled code is as blind, so a process runs all its bf16
    updates emulated or none (``agents.precision.update_precision`` decides by the CPU)."""

    def __enter__(self) -> emulated_bf16_gemms:
        import torch._functorch.config
        import torch._inductor.config

        with contextlib.ExitStack() as stack:  # undone at once if a step here fails
            library = torch.library.Library("aten", "IMPL")
            stack.callback(library._destroy)
            with warnings.catch_warnings():
                warnings.filterwarnings("ignore", "(?s).*Overriding a previously registered kernel")
                for name, kernel in KERNELS.items():
                    library.impl(name, kernel, "AutocastCPU")
            stack.enter_context(torch._inductor.config.patch(fx_graph_cache=False))
            stack.enter_context(torch._functorch.config.patch(enable_autograd_cache=False))
            self._stack = stack.pop_all()
        return self

    def __exit__(self, *exc) -> None:
        self._stack.__exit__(*exc)
