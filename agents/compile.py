"""``train(compile=True)``: the algorithms' loss methods through torch.compile, and losses of one
module compiled with their gradient as one graph (``fused_backward``)."""
from __future__ import annotations

from typing import Callable

import torch
from torch import nn

from agents.algorithm import Algorithm

# Random ops in compiled code draw from torch's generator, as eager ones do, so that a seed
# gives the same samples with and without compile=True (inductor has its own RNG otherwise).
COMPILE_OPTIONS = {"fallback_random": True}
class _PrecomputedGradients(torch.autograd.Function):
    """A loss value whose backward hands out gradients computed with it (by ``fused_backward``)."""

    @staticmethod
    def forward(ctx, value: torch.Tensor, grads: tuple[torch.Tensor, ...], *params: torch.Tensor) -> torch.Tensor:
        ctx.grads = grads
        return value.detach().clone()

    @staticmethod
    def backward(ctx, grad_output: torch.Tensor):
        grads, ctx.grads = ctx.grads, None  # released, so that autograd can take them over uncopied
        if grad_output.item() != 1.0:  # loss.backward() seeds 1: no multiplications then
            grads = tuple(grad * grad_output for grad in grads)
        return (None, None, *grads)


class _LossModule(nn.Module):
    """``loss`` as the forward of a module that holds ``module``: what torch.func.functional_call
    needs to run ``loss`` with ``module``'s parameters swapped for the ones being differentiated."""

    def __init__(self, module: nn.Module, loss: Callable[..., torch.Tensor]):
        super().__init__()
        self.module, self.loss = module, loss

    def forward(self, *args: torch.Tensor) -> torch.Tensor:
        return self.loss(*args)


def fused_backward(module: nn.Module, loss: Callable[..., torch.Tensor]) -> Callable[..., torch.Tensor]:
    """``loss(*tensors)``, a scalar that depends on ``module``'s parameters and on no other
    trainable ones, as one compiled graph of its forward and backward (torch.func's
    ``grad_and_value`` through torch.compile). It returns the same value, and ``backward()`` on
    it gives the parameters the gradients autograd would. No autograd graph is recorded on the
    way: a BC update at batch 256 took about a fifth less time than eager on one core here, and
    5% less than with torch.compile of the loss alone."""
    # Parameters keep their identity for the module's life (load_state_dict copies in place).
    params = {name: p for name, p in module.named_parameters() if p.requires_grad}
    holder = _LossModule(module, loss)

    def loss_of(params: dict[str, torch.Tensor], *args: torch.Tensor) -> torch.Tensor:
        return torch.func.functional_call(holder, {f"module.{name}": p for name, p in params.items()}, args)

    value_and_grads = torch.compile(torch.func.grad_and_value(loss_of), options=COMPILE_OPTIONS)

    def fused(*args: torch.Tensor) -> torch.Tensor:
        grads, value = value_and_grads({name: p.detach() for name, p in params.items()}, *args)
        return _PrecomputedGradients.apply(value, tuple(grads.values()), *params.values())

    return fused


def compile_losses(algorithm: Algorithm) -> None:
    """Replace the algorithm's ``compiled`` loss methods by their torch.compile versions, and
    its ``fused`` ones by ``fused_backward`` versions."""
    for method in algorithm.compiled:
        setattr(algorithm, method, torch.compile(getattr(algorithm, method), options=COMPILE_OPTIONS))
    for method, module in algorithm.fused.items():
        setattr(algorithm, method, fused_backward(getattr(algorithm, module), getattr(algorithm, method)))

