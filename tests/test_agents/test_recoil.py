"""ReCOIL as released: fp32 value heads under bf16, released initialisation and options, the
divergence rule of the per-task settings, and the diagnostics it logs."""
from __future__ import annotations

import ast
import json
import math
from pathlib import Path

import pytest
import torch

from agents import train
from agents.discriminator import Discriminator, DiscriminatorOptions
from agents.networks import TwinQ, ValueNet
from agents.campaign.recoil_settings import (DATASET_SETTINGS, RULE_ORDER, TASK_SETTINGS, critic_diverged,
                                             critic_not_finite, judge_critic_run)
from agents.recoil import ReCOIL, ReCOILConfig
from imitate_data import parse_dataset_name

SETTINGS_RESULTS = Path(__file__).resolve().parents[2] / "results" / "recoil_settings"


def _shift_output_bias(module: torch.nn.Module, value: float) -> None:
    with torch.no_grad():
        list(module.parameters())[-1].fill_(value)


@pytest.mark.parametrize("make", [lambda: ValueNet(11), lambda: TwinQ(11, 3)])
def test_value_heads_resolve_a_thousandth_near_200_under_bf16(make):
    """bf16's step near 200 is 1.0; the float32 output layer keeps changes of 1e-3."""
    net = make()
    obs, act = torch.randn(64, 11), torch.rand(64, 3) * 2 - 1
    run = (lambda: net(obs)) if isinstance(net, ValueNet) else (lambda: net(obs, act))
    _shift_output_bias(net, 200.0)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        before = run()
        _shift_output_bias(net, 200.001)
        after = run()
    assert before.dtype == torch.float32 and before.abs().mean() > 100
    torch.testing.assert_close(after - before, torch.full_like(before, 1e-3), rtol=0, atol=1e-4)


def test_discriminator_logits_are_float32_and_its_first_layer_stays_as_released():
    disc = Discriminator(11, 3, DiscriminatorOptions())
    first, last = disc.net[0].weight.clone(), disc.net[-1].weight.clone()
    x_e, x_o = torch.randn(32, 11) + 1.0, torch.randn(32, 11)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert disc.logits(x_e).dtype == torch.float32
        for _ in range(3):
            disc.update({"expert": {"observations": x_e}, "offline": {"observations": x_o}})
    assert torch.equal(disc.net[0].weight, first)  # released: the optimiser holds the trunk only
    assert not torch.equal(disc.net[-1].weight, last)
    trained = Discriminator(11, 3, DiscriminatorOptions(train_first_layer=True))
    before = trained.net[0].weight.clone()
    trained.update({"expert": {"observations": x_e}, "offline": {"observations": x_o}})
    assert not torch.equal(trained.net[0].weight, before)


def test_released_initialisation_and_layernorm():
    agent = ReCOIL(11, 3, ReCOIL.Config(layernorm=True), total_steps=10)
    dense = [m for net in (agent.value, agent.policy) for m in net.modules() if isinstance(m, torch.nn.Linear)]
    assert len(dense) == 6
    weights = [layer.weight for layer in dense] + list(agent.critic.net[0].weight)  # critic: [in, out] per twin
    for w in weights:  # orthogonal with gain sqrt(2): W W^T = 2 I on the smaller side
        w = w if w.shape[0] <= w.shape[1] else w.T
        torch.testing.assert_close(w @ w.T, 2.0 * torch.eye(len(w)), atol=1e-4, rtol=0)
    assert not any(layer.bias.any() for layer in dense) and not agent.critic.net[0].bias.any()
    kinds = [type(m).__name__ for m in agent.value.net]
    assert kinds == ["Linear", "LayerNorm", "ReLU", "Linear", "LayerNorm", "ReLU", "FP32Linear"]
    assert not any(isinstance(m, torch.nn.LayerNorm) for m in agent.policy.modules())  # V only
    assert torch.equal(agent.critic_target.net[0].weight, agent.critic.net[0].weight)


def test_divergence_rule():
    steps = [10_000, 20_000, 30_000, 40_000]
    assert critic_diverged(steps, [150, 180, 199, 210], [50, 40, 45, 60]) is None
    assert critic_diverged([5000, 10_000], [600, 700], [50, 40]) is None  # overshoot in the warm-up
    assert critic_diverged(steps, [600, 500, 450, 400], [50, 40, 45, 40]) is None  # above the bound, falling
    assert "up 1.28x" in critic_diverged(steps, [150, 180, 199, 230], [50, 40, 45, 60])
    assert critic_diverged(steps, [300, 360, 380, 400], [50, 40, 45, 40]) is None  # within the noise margin
    # growth against a record inside the warm-up is the transient, not divergence
    assert critic_diverged([5000, 10_000, 15_000, 20_000], [250, 250, 260, 320], [900, 50, 40, 40]) is None
    assert "> 2000" in critic_diverged([10_000, 20_000, 30_000], [300, 400, 2500], [50, 40, 45])
    assert "max |Q|" in critic_diverged(steps, [150, math.nan, 190, 190], [50, 40, 45, 60])
    assert "max |Q|" in critic_diverged(steps, [math.inf, 180, 190, 190], [50, 40, 45, 60])
    assert "grew" in critic_diverged(steps, [150, 180, 199, 210], [50, 40, 45, 450])  # 10x over 20k..40k
    assert critic_diverged(steps, [150, 180, 199, 210], [5000, 400, 45, 60]) is None  # falling is fine
    assert critic_not_finite(steps, [150, 180, 199, 210]) is None
    assert "nan" in critic_not_finite(steps, [150, math.nan, 190, 190])


def test_a_critic_run_is_judged_on_its_whole_course():
    """A Q that overshoots its bound and settles by the run's end passes; one that rises to the
    end fails; an unfinished run is only failed for a max |Q| that is not finite."""
    steps = list(range(10_000, 100_001, 10_000))
    overshoot = [250, 285, 382, 420, 400, 350, 300, 280, 260, 250]  # halfcheetah's 40k rise, then settling
    rising = [250, 285, 382, 420, 500, 600, 700, 800, 900, 1000]
    loss = [50.0] * 10

    def result(q, upto=10):
        return {"steps": 100_000, "records": {"step": steps[:upto], "q_max_abs": q[:upto], "critic_loss": loss[:upto]}}

    assert judge_critic_run(result(overshoot), ReCOILConfig()) == (None, True)
    assert "up 2.00x" in judge_critic_run(result(rising), ReCOILConfig())[0]
    assert judge_critic_run(result(rising, upto=6), ReCOILConfig()) == (None, False)  # 600 at 60k: not judged yet
    assert "nan" in judge_critic_run(result([250, math.nan] + rising[2:], upto=4), ReCOILConfig())[0]


def _first_pass_choices() -> dict[str, dict]:
    """The settings the first pass chose (its table's ``python`` block)."""
    text = (SETTINGS_RESULTS / "first-pass" / "table.md").read_text()
    block = text.split("```python\n")[1].split("```")[0]
    return {line.split(":")[0].strip("'"): ast.literal_eval(line.split(": ", 1)[1].rstrip(","))
            for line in block.splitlines() if line.startswith("'")}


def _rule_choice(folder: Path) -> tuple[str, dict | None]:
    """The divergence rule applied again, in its order, to one dataset's committed critic-only
    results: ("passed", setting), ("none passed", None) or ("in progress", None)."""
    for temperature, layernorm in RULE_ORDER:
        path = folder / f"temp{temperature:g}-ln{int(layernorm)}.json"
        if not path.exists():
            return "in progress", None
        reason, finished = judge_critic_run(json.loads(path.read_text()), ReCOILConfig())
        if reason is None:
            return ("passed", {"temperature": temperature, "layernorm": layernorm}) if finished else ("in progress", None)
    return "none passed", None


def test_the_settings_in_code_are_the_rules_choices_in_the_committed_results():
    """TASK_SETTINGS and DATASET_SETTINGS hold what reproduce/table1/recoil_settings.py chose (never a
    hand-picked setting), and every DATASET_SETTINGS entry has its committed critic-only runs; a
    dataset the rule has not decided yet keeps the first pass's choice."""
    first_pass = _first_pass_choices()
    folders = {name: SETTINGS_RESULTS / name for name in first_pass}
    folders |= {p.name: p for p in SETTINGS_RESULTS.iterdir() if p.is_dir() and p.name != "first-pass"}
    assert set(DATASET_SETTINGS) <= set(folders)
    assert {f"{task}-random+expert" for task in TASK_SETTINGS} <= set(folders)
    for dataset, folder in folders.items():
        outcome, setting = _rule_choice(folder)
        if outcome == "in progress" and dataset in first_pass:
            outcome, setting = "passed", first_pass[dataset]
        composition = parse_dataset_name(dataset)
        if (composition.offline_level, composition.expert_level) == ("random", "expert"):
            assert outcome == "passed" and TASK_SETTINGS[composition.task] == setting, dataset
        elif outcome == "passed":
            assert DATASET_SETTINGS.get(dataset) == setting, dataset
        else:  # still being tried, or nothing passed: the task's setting stands
            assert dataset not in DATASET_SETTINGS, (dataset, outcome)


def test_critic_targets_are_the_released_fixed_ones():
    """Eq. 14 as released: 200 on expert pairs, -2 + 0.99 V(s') on mixture pairs, and
    -2 + 0.99 * -200 = -200 on a mixture pair that ends its episode; the loss is 0 at them."""
    recoil = ReCOIL(3, 2, ReCOILConfig(), total_steps=10)
    v_next, terminals = torch.tensor([10.0, -50.0, 10.0]), torch.tensor([0.0, 0.0, 1.0])
    target = recoil.mixture_q_target(v_next, terminals)
    torch.testing.assert_close(target, torch.tensor([7.9, -51.5, -200.0]))
    q = torch.cat([target, torch.full((3,), 200.0)]).expand(2, 6)  # twin critics, mixture then expert rows
    recoil.critic = lambda obs, actions: q
    obs, actions = torch.zeros(6, 3), torch.zeros(6, 2)
    assert recoil.critic_loss(obs, actions, v_next, terminals, 3) == 0
    # one unit more of V(s') moves the two non-terminal targets by 0.99: 0.5 x 0.99^2 on each,
    # averaged over the three (mixture, expert) row pairs and summed over the twin critics
    torch.testing.assert_close(recoil.critic_loss(obs, actions, v_next + 1.0, terminals, 3),
                               torch.tensor(2 * (2 * 0.5 * 0.99 ** 2) / 3))


def test_task_then_dataset_settings_apply_and_user_options_win(small_dataset, monkeypatch):
    composition = small_dataset.composition
    monkeypatch.setitem(TASK_SETTINGS, composition.task, {"temperature": 10.0, "layernorm": True})
    kwargs = dict(steps=2, eval_every=2, eval_episodes=1, progress=False, batch_size=32)
    seen = []
    original = ReCOIL.__init__

    def spy(self, obs_dim, act_dim, cfg, total_steps):
        seen.append(cfg)
        original(self, obs_dim, act_dim, cfg, total_steps)

    monkeypatch.setattr(ReCOIL, "__init__", spy)
    train("recoil", small_dataset, **kwargs)
    train("recoil", small_dataset, temperature=2.5, **kwargs)
    monkeypatch.setitem(DATASET_SETTINGS, composition.name, {"temperature": 20.0})
    monkeypatch.setitem(DATASET_SETTINGS, f"{composition.task}-other+expert", {"temperature": 5.0})
    train("recoil", small_dataset, **kwargs)
    train("recoil", small_dataset, layernorm=False, **kwargs)
    assert [(cfg.temperature, cfg.layernorm) for cfg in seen] == [(10.0, True), (2.5, True), (20.0, True),
                                                                  (20.0, False)]


def test_diagnostics_are_logged_and_drawn(small_dataset, tmp_path):
    history = train("recoil", small_dataset, steps=20, eval_every=10, eval_episodes=1, progress=False,
                    batch_size=64, out_dir=tmp_path, precision="bf16")
    row = history[-1]
    for key in ReCOIL.diagnostics:
        assert math.isfinite(row[key]), key
    assert 0.0 <= row["awr_weight_capped"] <= 1.0 and row["q_max_abs"] >= abs(row["q_offline_mean"])
    from PIL import Image

    assert Image.open(tmp_path / "curve.png").size[0] >= 900  # the second panel is there


def test_a_short_run_is_the_first_steps_of_a_longer_one(small_dataset, tmp_path):
    """The actor's schedule spans the released 1M updates whatever ``steps`` is: a compiled 2k-step
    run logs exactly the first 2k steps of a 4k-step run, and resuming the 2k run with
    ``steps=4000`` continues that same run."""
    kwargs = dict(seed=3, eval_every=500, eval_episodes=1, progress=False, batch_size=16, compile=True)
    short = train("recoil", small_dataset, steps=2000, out_dir=tmp_path / "run", **kwargs)
    long = train("recoil", small_dataset, steps=4000, **kwargs)
    assert [row["step"] for row in short] == [500, 1000, 1500, 2000]
    assert short == long[:4]
    resumed = train("recoil", small_dataset, steps=4000, out_dir=tmp_path / "run", resume=True, **kwargs)
    assert resumed == long


def test_the_actor_schedule_is_the_released_cosine_and_holds_at_zero_after_it(small_dataset):
    agent = ReCOIL(11, 3, ReCOILConfig(actor_decay_steps=4, batch_size=8), total_steps=100)
    obs, actions, weights = torch.zeros(8, 11), torch.zeros(8, 3), torch.ones(8)
    rates = []
    for _ in range(7):
        rates.append(agent.policy_opt.param_groups[0]["lr"])
        agent.policy_step(obs, actions, weights)
    expected = [3e-4 * 0.5 * (1 + math.cos(math.pi * min(t, 4) / 4)) for t in range(7)]
    assert rates == pytest.approx(expected, abs=1e-12)
    assert ReCOILConfig().actor_decay_steps == 1_000_000  # learner_imitate.py: decay over max_steps


def test_a_setting_held_by_another_process_is_refused_not_interleaved(tmp_path, monkeypatch):
    """Two runs of the settings script on one dataset would write one checkpoint in turns: the
    second is refused while the first holds the setting's folder."""
    import importlib.util
    import sys
    import threading

    from agents.checkpoint import holding
    from imitate_data import FolderInUse

    script = Path(__file__).resolve().parents[2] / "reproduce" / "table1" / "recoil_settings.py"
    spec = importlib.util.spec_from_file_location("recoil_settings_script", script)
    settings = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, spec.name, settings)  # its dataclasses look their module up there
    spec.loader.exec_module(settings)
    monkeypatch.setattr(settings, "RUNS", tmp_path / "runs")
    monkeypatch.setattr(settings, "RESULTS", tmp_path / "results")
    folder = tmp_path / "runs" / "hopper-random+expert" / "temp1-ln0"
    folder.mkdir(parents=True)
    held, release = threading.Event(), threading.Event()

    def another_process() -> None:  # a lock holds across processes and threads, not within one thread
        with holding(folder):
            held.set()
            release.wait(60)

    holder = threading.Thread(target=another_process)
    holder.start()
    try:
        assert held.wait(60)
        with pytest.raises(FolderInUse, match="another run trains into it"):
            settings.run_setting("hopper-random+expert", 1.0, False, 10, 5, "fp32")
    finally:
        release.set()
        holder.join()
    assert not (tmp_path / "results").exists()
