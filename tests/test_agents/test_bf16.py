"""agents/bf16.py: emulated bf16 products against autocast's own kernels (the reference ones on
a CPU without native bf16, oneDNN's elsewhere), eager, compiled, and in ReCOIL's updates."""
from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from agents import precision
from agents.bf16 import emulated_bf16_gemms
from agents.loop import Learner


def bf16_steps(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """|a - b| in steps of bf16 (8 significant bits) at the largest magnitude of ``a``: the
    scale of the tensor, as a gradient that sums to nearly 0 has no bf16 step of its own."""
    return (a.float() - b.float()).abs() / (torch.exp2(torch.floor(torch.log2(a.float().abs().max())) - 7))


def seeded_tensors(shapes: list[tuple[int, ...]]) -> list[torch.Tensor]:
    gen = torch.Generator().manual_seed(0)
    return [torch.randn(shape, generator=gen) for shape in shapes]


CASES = {  # op, argument shapes (256-long sums: the order of summation shows)
    "linear": (F.linear, [(64, 256), (128, 256), (128,)]),
    "linear 3-D input, no bias": (F.linear, [(2, 32, 256), (128, 256)]),
    "linear 1-D input": (F.linear, [(256,), (128, 256), (128,)]),
    "mm": (torch.mm, [(64, 256), (256, 96)]),
    "addmm": (torch.addmm, [(96,), (64, 256), (256, 96)]),
    "bmm": (torch.bmm, [(2, 64, 256), (2, 256, 32)]),
    "baddbmm": (torch.baddbmm, [(2, 1, 32), (2, 64, 256), (2, 256, 32)]),
}


def output_and_gradients(op, inputs: list[torch.Tensor], autocast: bool = True) -> list[torch.Tensor]:
    leaves = [x.clone().requires_grad_() for x in inputs]
    with torch.autocast("cpu", dtype=torch.bfloat16, cache_enabled=False, enabled=autocast):
        out = op(*leaves)
    out.float().sin().sum().backward()
    return [out] + [leaf.grad for leaf in leaves]


@pytest.mark.parametrize("case", CASES)
def test_emulated_products_and_their_gradients_are_autocasts_up_to_the_order_of_summation(case):
    op, shapes = CASES[case]
    inputs = seeded_tensors(shapes)
    native = output_and_gradients(op, inputs)
    with emulated_bf16_gemms():
        emulated = output_and_gradients(op, inputs)
    fp32 = output_and_gradients(op, inputs, autocast=False)
    for name, a, b, full in zip(["output"] + [f"grad {i}" for i in range(len(inputs))], native, emulated, fp32):
        assert a.dtype == b.dtype and a.shape == b.shape, name
        steps = bf16_steps(a, b)
        # a float32 sum in another order rounds to the neighbouring bf16 now and then
        assert steps.max() <= 1 and (steps > 0).float().mean() < 0.01, (name, steps.max(), (steps > 0).float().mean())
        # and the emulation does round: float32's results are elsewhere
        assert (full.float() != b.float()).float().mean() > 0.5, name
    assert native[0].dtype == torch.bfloat16
    # on leaving, autocast's own kernels are back (a 256-long sum shows which one ran)
    again = output_and_gradients(op, inputs)
    assert all(torch.equal(a, b) for a, b in zip(again, native))


def test_compiled_emulated_products_round_as_eager_ones():
    """inductor keeps the bf16 rounding of an emulated product (an operator of its own): compiled
    and eager results part by float32 rounding, far less than bf16 and float32 results part."""
    weights = [w.requires_grad_() for w in seeded_tensors([(256, 11), (256,), (256, 256), (256,), (1, 256)])]
    obs = seeded_tensors([(64, 11)])[0]

    def loss(x: torch.Tensor) -> torch.Tensor:
        h = F.relu(F.linear(x, weights[0], weights[1]))
        h = F.layer_norm(F.linear(h, weights[2], weights[3]), (256,))
        return F.linear(h, weights[4]).float().square().mean()

    results = {}
    for name, fn, bf16 in (("eager", loss, True), ("compiled", torch.compile(loss), True), ("fp32", loss, False)):
        with emulated_bf16_gemms(), torch.autocast("cpu", dtype=torch.bfloat16, cache_enabled=False, enabled=bf16):
            value = fn(obs)
        results[name] = [value, *torch.autograd.grad(value, weights)]
    for eager, compiled, fp32 in zip(*results.values()):
        assert (compiled - eager).abs().max() < 0.05 * (fp32 - eager).abs().max()


def test_update_precision_emulates_the_products_only_on_a_cpu_without_native_bf16(monkeypatch):
    x, weight, bias = seeded_tensors([(64, 256), (128, 256), (128,)])
    emulated = F.linear(x.bfloat16().float(), weight.bfloat16().float(), bias.bfloat16().float()).bfloat16()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        autocasts = F.linear(x, weight, bias)
    assert not torch.equal(emulated, autocasts)  # this seed's sums round apart somewhere
    for native, expected in ((False, emulated), (True, autocasts)):
        monkeypatch.setattr(precision, "native_bf16", lambda device="cpu": native)
        context = precision.update_precision("cpu", "bf16")
        for _ in range(2):  # reusable, as a Learner enters it every update
            with context:
                assert torch.equal(F.linear(x, weight, bias), expected)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert torch.equal(F.linear(x, weight, bias), autocasts)


def test_recoil_updates_with_emulated_products_follow_autocasts_far_closer_than_fp32(small_dataset, monkeypatch):
    """Three ReCOIL updates: emulated and autocast's kernels part by float32 sums' rounding,
    orders of magnitude less than bf16 and fp32 part."""
    monkeypatch.setattr(precision, "native_bf16", lambda device="cpu": False)
    emulated = Learner.build("recoil", small_dataset, steps=100, seed=0, precision="bf16", batch_size=64)
    runs = {"emulated": emulated, "autocast": emulated.twin(), "fp32": emulated.twin(precision="fp32")}
    runs["autocast"].autocast = torch.autocast("cpu", dtype=torch.bfloat16, cache_enabled=False)
    for learner in runs.values():
        learner.update(3)
    params = {name: torch.cat([p.detach().flatten() for module in vars(learner.algorithm).values()
                               if isinstance(module, torch.nn.Module) for p in module.parameters()])
              for name, learner in runs.items()}
    # the reference kernels where the CPU has no native bf16, oneDNN's where it has
    to_emulated = (params["emulated"] - params["autocast"]).abs().max()
    to_fp32 = (params["fp32"] - params["autocast"]).abs().max()
    assert 0 < to_fp32 and to_emulated < 0.05 * to_fp32, (to_emulated, to_fp32)


def test_compiled_losses_under_torch_func_train_with_the_emulation_installed(small_dataset, monkeypatch):
    """BC's loss and gradient are one torch.func graph (``fused_backward``), where a custom
    operator's autograd is refused: autocast's own kernels run there, and it trains."""
    monkeypatch.setattr(precision, "native_bf16", lambda device="cpu": False)
    learner = Learner.build("bc", small_dataset, steps=10, seed=0, precision="bf16", batch_size=32)
    before = [p.detach().clone() for p in learner.algorithm.policy.parameters()]
    learner.compile()
    logs = learner.update(2)
    assert all(torch.isfinite(value).all() for value in logs.values())
    assert not all(torch.equal(a, b) for a, b in zip(before, learner.algorithm.policy.parameters()))
