"""Transitions' views for other libraries: D4RL's flags, d3rlpy's MDPDataset, torchrl's replay
buffer. The d3rlpy and torchrl tests run where those libraries are installed (their extras) and
skip elsewhere; see docs/interop.md for the environment that runs them."""
from __future__ import annotations

import dataclasses
import sys

import h5py
import numpy as np
import pytest
import torch

from imitate_data.export import export_d4rl
from imitate_data.transitions import Transitions


def two_episodes(overlap: bool = True) -> Transitions:
    """5 + 3 transitions; the first episode terminates on its last allowed step (both flags set, as
    Gymnasium allows), the second is truncated."""
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(10, 4)).astype(np.float32)  # two episodes of T + 1 observations
    first, second = obs[:6], obs[6:]
    terminals = np.array([0, 0, 0, 0, 1, 0, 0, 0], bool)
    timeouts = np.array([0, 0, 0, 0, overlap, 0, 0, 1], bool)
    return Transitions(observations=np.concatenate([first[:-1], second[:-1]]),
                       actions=rng.uniform(-1, 1, (8, 2)).astype(np.float32),
                       next_observations=np.concatenate([first[1:], second[1:]]),
                       rewards=rng.normal(size=8).astype(np.float32), terminals=terminals, timeouts=timeouts,
                       is_expert=np.array([1] * 5 + [0] * 3, bool), episode_starts=np.array([0, 5]),
                       initial_observations=np.stack([first[0], second[0]]))


def test_d4rl_layout_terminal_wins_and_the_data_keep_both_flags():
    t = two_episodes()
    d4rl = t.as_d4rl()
    assert not (d4rl["terminals"] & d4rl["timeouts"]).any()
    np.testing.assert_array_equal(d4rl["terminals"], t.terminals)
    np.testing.assert_array_equal(d4rl["timeouts"], [0, 0, 0, 0, 0, 0, 0, 1])
    assert t.timeouts[4] and t.terminals[4]  # the arrays themselves keep what Gymnasium recorded
    dropped = t.as_d4rl(drop_timeouts=True)  # the terminal step is a transition D4RL keeps
    assert len(dropped["rewards"]) == 7 and dropped["terminals"][4] and "timeouts" not in dropped


def test_d4rl_export_terminal_wins(small_dataset, tmp_path):
    # The small dataset has no step with both flags: give its offline split one, as the full-size
    # hopper-random+expert has (transition 50047).
    off = small_dataset.offline
    end = int(off.episode_starts[1]) - 1
    terminals, timeouts = off.terminals.copy(), off.timeouts.copy()
    terminals[end] = timeouts[end] = True
    ds = dataclasses.replace(small_dataset, offline=dataclasses.replace(off, terminals=terminals, timeouts=timeouts))
    path = export_d4rl(ds, tmp_path)[0]
    with h5py.File(path, "r") as f:
        assert f["terminals"][end] and not f["timeouts"][end]
        assert not (f["terminals"][()] & f["timeouts"][()]).any()
        np.testing.assert_array_equal(f["timeouts"][()], timeouts & ~terminals)


def test_missing_library_is_one_line_naming_the_extra(monkeypatch):
    t = two_episodes()
    for module, call in (("d3rlpy", t.to_d3rlpy), ("tensordict", t.to_torchrl)):
        monkeypatch.setitem(sys.modules, module, None)  # import fails as if not installed
        monkeypatch.setitem(sys.modules, f"{module}.dataset", None)
        with pytest.raises(ImportError, match=r"needs (d3rlpy|torchrl), which is not installed .*pip install "
                                              r"'imitate-data\[(d3rlpy|torchrl)\]'") as info:
            call()
        assert "\n" not in str(info.value)


# --- d3rlpy ----------------------------------------------------------------------------------

def test_to_d3rlpy_episodes_and_sampled_batches_equal_our_arrays(small_dataset):
    d3rlpy = pytest.importorskip("d3rlpy")
    off = small_dataset.offline
    dataset = off.to_d3rlpy()
    assert isinstance(dataset, d3rlpy.dataset.MDPDataset)
    assert len(dataset.episodes) == off.num_episodes
    ends = np.append(off.episode_starts[1:], len(off))
    for episode, start, end in zip(dataset.episodes, off.episode_starts, ends):
        np.testing.assert_array_equal(episode.observations, off.observations[start:end])
        np.testing.assert_array_equal(episode.actions, off.actions[start:end])
        np.testing.assert_array_equal(episode.rewards[:, 0], off.rewards[start:end])
        assert bool(episode.terminated) == bool(off.terminals[end - 1])
    # d3rlpy's own sampler: every sampled transition is one of ours, next observation included.
    np.random.seed(0)
    batch = dataset.sample_transition_batch(256)
    rows = {tuple(o): i for i, o in enumerate(np.asarray(off.observations))}
    idx = np.array([rows[tuple(o)] for o in batch.observations])
    np.testing.assert_array_equal(batch.actions, off.actions[idx])
    np.testing.assert_array_equal(batch.rewards[:, 0], off.rewards[idx])
    np.testing.assert_array_equal(batch.terminals[:, 0].astype(bool), off.terminals[idx])
    inside = ~off.terminals[idx]  # d3rlpy's next observation after a terminal step is zeros
    np.testing.assert_array_equal(batch.next_observations[inside], off.next_observations[idx][inside])


def test_to_d3rlpy_takes_the_full_size_overlap():
    """d3rlpy refuses a row with both flags ("terminals and timeouts never become True at the same
    time"): the synthetic split has one, to_d3rlpy's dataset has it as a terminal."""
    pytest.importorskip("d3rlpy")
    dataset = two_episodes().to_d3rlpy()
    assert [bool(e.terminated) for e in dataset.episodes] == [True, False]
    assert [e.size() for e in dataset.episodes] == [5, 3]


def test_d3rlpy_bc_trains_on_our_split(small_dataset):
    d3rlpy = pytest.importorskip("d3rlpy")
    torch.manual_seed(0)
    dataset = small_dataset.expert.to_d3rlpy()
    bc = d3rlpy.algos.BCConfig(batch_size=64).create(device="cpu:0")
    bc.build_with_dataset(dataset)
    batch = dataset.sample_transition_batch(64)
    losses = [bc.update(batch)["loss"] for _ in range(30)]
    assert np.isfinite(losses).all() and losses[-1] < losses[0]
    action = bc.predict(small_dataset.expert.observations[:4])
    assert action.shape == (4, 3) and np.abs(action).max() <= 1.0 + 1e-6


# --- torchrl ---------------------------------------------------------------------------------

def test_to_torchrl_samples_our_arrays_without_copying_them(small_dataset):
    pytest.importorskip("torchrl")
    off = small_dataset.offline
    buffer = off.to_torchrl(batch_size=128)
    assert len(buffer) == len(off)
    storage = buffer._storage._storage  # the TensorDict the buffer holds: views of the mapped cache
    assert storage["observation"].data_ptr() == np.asarray(off.observations).ctypes.data
    assert buffer._storage._rows.data_ptr() == np.asarray(off.observations).ctypes.data  # the packed rows it gathers
    assert storage["next", "reward"].data_ptr() == np.asarray(off.rewards).ctypes.data
    torch.manual_seed(0)
    batch = buffer.sample()
    idx = batch["index"].numpy()
    assert batch.batch_size == torch.Size([128])
    for ours, theirs in (("observations", ("observation",)), ("actions", ("action",)),
                         ("next_observations", ("next", "observation")), ("is_expert", ("is_expert",))):
        np.testing.assert_array_equal(batch[theirs].numpy(), np.asarray(getattr(off, ours))[idx])
    np.testing.assert_array_equal(batch["next", "reward"][:, 0].numpy(), off.rewards[idx])
    np.testing.assert_array_equal(batch["next", "terminated"][:, 0].numpy(), off.terminals[idx])
    np.testing.assert_array_equal(batch["next", "truncated"][:, 0].numpy(), off.timeouts[idx])
    np.testing.assert_array_equal(batch["next", "done"][:, 0].numpy(), off.terminals[idx] | off.timeouts[idx])


def test_torchrl_keeps_gymnasiums_flags_and_refuses_writes():
    pytest.importorskip("torchrl")
    buffer = two_episodes().to_torchrl(batch_size=16)
    storage = buffer._storage._storage
    assert bool(storage["next", "terminated"][4]) and bool(storage["next", "truncated"][4])
    with pytest.raises(RuntimeError, match="doesn.t allow writing"):  # it would write into the read-only cache
        buffer.extend(storage[:2].clone())
    # Arrays not laid out as the cache: torchrl's own storage, the same batches.
    from torchrl.data import TensorStorage

    assert type(buffer._storage) is TensorStorage
    batch = buffer.sample()
    np.testing.assert_array_equal(batch["observation"].numpy(), two_episodes().observations[batch["index"].numpy()])


def test_d3rlpy_bc_and_td3plusbc_fit_and_evaluate_in_the_datasets_env(small_dataset):
    """What a d3rlpy user does: one call of ours, then d3rlpy's own fit and evaluator (Hopper-v5)."""
    d3rlpy = pytest.importorskip("d3rlpy")
    from d3rlpy.logging import NoopAdapterFactory
    from d3rlpy.metrics import EnvironmentEvaluator

    for config, split in ((d3rlpy.algos.BCConfig(batch_size=64), small_dataset.expert),
                          (d3rlpy.algos.TD3PlusBCConfig(batch_size=64), small_dataset.offline)):
        algo = config.create(device="cpu:0")
        results = algo.fit(split.to_d3rlpy(), n_steps=20, n_steps_per_epoch=20, show_progress=False,
                           evaluators={"env": EnvironmentEvaluator(small_dataset.make_env(), n_trials=1)},
                           logger_adapter=NoopAdapterFactory())
        epoch, metrics = results[-1]
        assert epoch == 1 and np.isfinite(metrics["env"]) and metrics["env"] > 0  # a Hopper return


def test_a_torchrl_user_trains_on_the_buffer(small_dataset):
    """What a torchrl user does: one call of ours, then torchrl's sampling in a training loop
    (behaviour cloning of the expert split with a TorchRL MLP)."""
    pytest.importorskip("torchrl")
    from torchrl.modules import MLP

    torch.manual_seed(0)
    buffer = small_dataset.expert.to_torchrl(batch_size=64)
    policy = MLP(in_features=11, out_features=3, num_cells=[64, 64])
    optimizer = torch.optim.Adam(policy.parameters(), lr=1e-3)
    losses = []
    for _ in range(200):
        batch = buffer.sample()
        loss = ((policy(batch["observation"]) - batch["action"]) ** 2).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert np.mean(losses[-20:]) < 0.2 * np.mean(losses[:20])
    with torch.no_grad():  # the expert holds (0, 0, 0.6) with a little noise
        mean_action = policy(torch.as_tensor(np.asarray(small_dataset.expert.observations))).mean(0).numpy()
    np.testing.assert_allclose(mean_action, [0.0, 0.0, 0.6], atol=0.1)
