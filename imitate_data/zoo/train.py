"""Train the zoo's policies with SAC, checkpointing everything so that a kill loses little.

    python -m imitate_data.zoo.train --task hopper            # start (or --resume)
    python -m imitate_data.zoo.ship --task hopper             # pick expert + medium, write zoo.json

The recipe (Haarnoja et al. 2018, automatic entropy tuning): tanh-Gaussian actor, twin
critics with Polyak targets, 256-256 ReLU networks, Adam 3e-4, batch 256, gamma 0.99,
tau 0.005, ``warmup_steps`` of uniform random actions, one update per environment step.

Exact resume: the whole state (networks, optimisers, entropy coefficient, replay buffer,
numpy and torch RNG states, step, evaluation history, and the running episode as MuJoCo's
full integration state) is written atomically every ``checkpoint_minutes``. Every training
episode is reset with a seed drawn from the trainer's generator, so a resumed run continues
the very same curve. Each evaluation also saves
the actor as a snapshot; ``ship`` chooses the expert (best evaluation) and the medium policy
(evaluation closest to a third of the expert's, D4RL's rule) from those snapshots.
"""
from __future__ import annotations

import argparse
import contextlib
import csv
import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import mujoco
import numpy as np
import torch
from imitate_data.progress import progress_bar

from imitate_data.collect import episode_returns
from imitate_data.files import atomic_file, atomic_torch_save
from imitate_data.nn import TwinQ
from imitate_data.policies import TanhGaussianActor
from imitate_data.registry import env_id

EVAL_SEED_BASE = 1_000_000


@dataclass
class SACConfig:
    task: str = "hopper"
    seed: int = 0
    total_steps: int = 1_000_000
    warmup_steps: int = 10_000
    buffer_size: int = 1_000_000
    batch_size: int = 256
    hidden: int = 256
    lr: float = 3e-4
    gamma: float = 0.99
    tau: float = 0.005
    eval_every: int = 10_000
    eval_episodes: int = 10
    checkpoint_minutes: float = 5.0
    # bf16 autocast of the update's matmuls (AMX); the returns are what decides whether it holds.
    bf16: bool = False
    # Adam's fused CPU kernel: one pass over the parameters instead of a dozen (5% here).
    fused_adam: bool = False


class ReplayBuffer:
    def __init__(self, obs_dim: int, act_dim: int, capacity: int):
        self.capacity, self.size, self.ptr = capacity, 0, 0
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.act = np.zeros((capacity, act_dim), np.float32)
        self.rew = np.zeros(capacity, np.float32)
        self.terminated = np.zeros(capacity, np.float32)

    def add(self, obs, act, rew, next_obs, terminated) -> None:
        i = self.ptr
        self.obs[i], self.act[i], self.rew[i] = obs, act, rew
        self.next_obs[i], self.terminated[i] = next_obs, terminated
        self.ptr = (self.ptr + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, batch_size: int, rng: np.random.Generator) -> tuple[torch.Tensor, ...]:
        idx = rng.integers(0, self.size, batch_size)
        return tuple(
            torch.from_numpy(a[idx]) for a in (self.obs, self.act, self.rew, self.next_obs, self.terminated)
        )

    def state_dict(self) -> dict:
        n = self.size
        return {
            "size": n, "ptr": self.ptr,
            **{k: torch.from_numpy(getattr(self, k)[:n].copy())
               for k in ("obs", "next_obs", "act", "rew", "terminated")},
        }

    def load_state_dict(self, state: dict) -> None:
        self.size, self.ptr = int(state["size"]), int(state["ptr"])
        for k in ("obs", "next_obs", "act", "rew", "terminated"):
            getattr(self, k)[: self.size] = state[k].numpy()


class SAC:
    def __init__(self, obs_dim: int, act_dim: int, cfg: SACConfig):
        self.cfg = cfg
        self.actor = TanhGaussianActor(obs_dim, act_dim, cfg.hidden)
        self.critic = TwinQ(obs_dim, act_dim, cfg.hidden)
        self.critic_target = TwinQ(obs_dim, act_dim, cfg.hidden)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.requires_grad_(False)
        self.log_alpha = torch.zeros(1, requires_grad=True)
        self.target_entropy = -float(act_dim)
        fused = cfg.fused_adam or None
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.lr, fused=fused)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.lr, fused=fused)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=cfg.lr)

    def _autocast(self):
        if self.cfg.bf16:
            return torch.autocast("cpu", dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def update(self, obs, act, rew, next_obs, terminated) -> dict[str, float]:
        alpha = self.log_alpha.exp().detach()
        with self._autocast():
            with torch.no_grad():
                next_act, next_logp = self.actor.sample(next_obs)
                next_q = self.critic_target(next_obs, next_act).min(0).values.float()
                target = rew + self.cfg.gamma * (1.0 - terminated) * (next_q - alpha * next_logp.float())
            critic_loss = ((self.critic(obs, act).float() - target) ** 2).mean(1).sum()
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_opt.step()

        with self._autocast():
            new_act, logp = self.actor.sample(obs)
            logp = logp.float()
            q = self.critic(obs, new_act).min(0).values.float()
            actor_loss = (alpha * logp - q).mean()
        self.actor_opt.zero_grad(set_to_none=True)
        actor_loss.backward()  # critic grads from this pass are cleared before its next step
        self.actor_opt.step()

        alpha_loss = -(self.log_alpha * (logp.detach() + self.target_entropy)).mean()
        self.alpha_opt.zero_grad(set_to_none=True)
        alpha_loss.backward()
        self.alpha_opt.step()

        with torch.no_grad():
            for p, tp in zip(self.critic.parameters(), self.critic_target.parameters()):
                tp.lerp_(p, self.cfg.tau)
        return {"critic_loss": critic_loss.item(), "actor_loss": actor_loss.item(), "alpha": alpha.item()}

    def state_dict(self) -> dict:
        return {
            "actor": self.actor.state_dict(), "critic": self.critic.state_dict(),
            "critic_target": self.critic_target.state_dict(), "log_alpha": self.log_alpha.detach().clone(),
            "actor_opt": self.actor_opt.state_dict(), "critic_opt": self.critic_opt.state_dict(),
            "alpha_opt": self.alpha_opt.state_dict(),
        }

    def load_state_dict(self, state: dict) -> None:
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.critic_target.load_state_dict(state["critic_target"])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        self.alpha_opt.load_state_dict(state["alpha_opt"])


def evaluate(actor: TanhGaussianActor, task: str, episodes: int, seed_base: int = EVAL_SEED_BASE,
             deterministic: bool = True) -> np.ndarray:
    """Undiscounted returns of ``episodes`` seeded episodes (seeds ``seed_base + k``); sampled
    actions draw their noise from a generator seeded with ``seed_base``."""
    generator = torch.Generator().manual_seed(seed_base)

    @torch.no_grad()
    def act(obs: np.ndarray) -> np.ndarray:
        mean, log_std = actor(torch.as_tensor(obs, dtype=torch.float32))
        pre = mean if deterministic else mean + log_std.exp() * torch.randn(mean.shape, generator=generator)
        return torch.tanh(pre).numpy()

    with gym.make(env_id(task)) as env:
        return episode_returns(env, act, episodes, seed_base)


class Trainer:
    LOG_FIELDS = ("step", "episodes", "eval_return_mean", "eval_return_std", "alpha",
                  "critic_loss", "actor_loss", "wall_s")

    def __init__(self, cfg: SACConfig, run_dir: Path):
        self.cfg, self.run_dir = cfg, run_dir
        (run_dir / "snapshots").mkdir(parents=True, exist_ok=True)
        self.env = gym.make(env_id(cfg.task))
        obs_dim = self.env.observation_space.shape[0]
        act_dim = self.env.action_space.shape[0]
        if not (np.all(self.env.action_space.low == -1) and np.all(self.env.action_space.high == 1)):
            raise ValueError(f"{env_id(cfg.task)}: the tanh actor assumes actions in [-1, 1]")
        torch.manual_seed(cfg.seed)
        self.rng = np.random.default_rng(cfg.seed)
        self.agent = SAC(obs_dim, act_dim, cfg)
        self.buffer = ReplayBuffer(obs_dim, act_dim, cfg.buffer_size)
        self.step, self.episodes, self.wall_s = 0, 0, 0.0
        self.history: list[dict] = []
        self.last_losses: dict[str, float] = {}
        self.obs: np.ndarray | None = None  # None between episodes

    @property
    def checkpoint_file(self) -> Path:
        return self.run_dir / "checkpoint.pt"

    def save(self) -> None:
        atomic_torch_save({
            "config": dataclasses.asdict(self.cfg), "step": self.step, "episodes": self.episodes,
            "wall_s": self.wall_s, "agent": self.agent.state_dict(), "buffer": self.buffer.state_dict(),
            "numpy_rng": self.rng.bit_generator.state, "torch_rng": torch.get_rng_state(),
            "history": self.history, "last_losses": self.last_losses, "episode": self._env_state(),
        }, self.checkpoint_file)

    def load(self) -> None:
        state = torch.load(self.checkpoint_file, map_location="cpu", weights_only=True)
        saved = SACConfig(**state["config"])
        if dataclasses.replace(saved, total_steps=self.cfg.total_steps) != self.cfg:
            raise ValueError(f"{self.checkpoint_file} was made with another config: {saved}")
        self.step, self.episodes, self.wall_s = state["step"], state["episodes"], state["wall_s"]
        self.agent.load_state_dict(state["agent"])
        self.buffer.load_state_dict(state["buffer"])
        self.rng.bit_generator.state = state["numpy_rng"]
        torch.set_rng_state(state["torch_rng"])
        self.history, self.last_losses = state["history"], state["last_losses"]
        self._restore_env(state["episode"])
        self._rewrite_log()  # drop log rows written after this checkpoint

    def _rewrite_log(self) -> None:
        with atomic_file(self.run_dir / "log.csv") as tmp, open(tmp, "w", newline="") as f:
            writer = csv.DictWriter(f, self.LOG_FIELDS)
            writer.writeheader()
            writer.writerows(self.history)

    def _evaluate(self) -> None:
        returns = evaluate(self.agent.actor, self.cfg.task, self.cfg.eval_episodes)
        row = {"step": self.step, "episodes": self.episodes, "eval_return_mean": float(returns.mean()),
               "eval_return_std": float(returns.std()), "alpha": self.last_losses.get("alpha", 1.0),
               "critic_loss": self.last_losses.get("critic_loss", float("nan")),
               "actor_loss": self.last_losses.get("actor_loss", float("nan")), "wall_s": round(self.wall_s, 1)}
        self.history.append(row)
        atomic_torch_save(self.agent.actor.state_dict(),
                          self.run_dir / "snapshots" / f"step_{self.step:07d}.pt")
        self._rewrite_log()

    def _env_state(self) -> dict | None:
        """The running episode, exactly: MuJoCo's full integration state (warm-start included),
        the time-limit counter and the current observation. None between episodes."""
        if self.obs is None:
            return None
        sim = self.env.unwrapped
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        state = np.empty(mujoco.mj_stateSize(sim.model, spec))
        mujoco.mj_getState(sim.model, sim.data, state, spec)
        return {"mj_state": torch.from_numpy(state), "elapsed_steps": self.env._elapsed_steps,
                "obs": torch.from_numpy(self.obs.copy())}

    def _restore_env(self, saved: dict | None) -> None:
        self.obs = None
        if saved is None:
            return
        self.env.reset(seed=0)
        sim = self.env.unwrapped
        mujoco.mj_setState(sim.model, sim.data, saved["mj_state"].numpy(), mujoco.mjtState.mjSTATE_INTEGRATION)
        self.env._elapsed_steps = saved["elapsed_steps"]
        self.obs = saved["obs"].numpy().copy()

    def run(self) -> None:
        cfg = self.cfg
        bar = progress_bar(total=cfg.total_steps, initial=self.step, desc=f"SAC {cfg.task}", unit="step",
                   dynamic_ncols=True)
        if self.history:
            bar.set_postfix(eval_return=f"{self.history[-1]['eval_return_mean']:.0f}")
        last_save = time.monotonic()
        while self.step < cfg.total_steps:
            t0 = time.perf_counter()
            if self.obs is None:
                # Seeded from the trainer's generator, so no environment RNG needs saving.
                self.obs, _ = self.env.reset(seed=int(self.rng.integers(2**31)))
            if self.step < cfg.warmup_steps:
                action = self.rng.uniform(-1.0, 1.0, self.env.action_space.shape).astype(np.float32)
            else:
                action = self.agent.actor.act(self.obs)
            next_obs, rew, terminated, truncated, _ = self.env.step(action)
            self.buffer.add(self.obs, action, rew, next_obs, float(terminated))
            self.obs = next_obs
            if terminated or truncated:
                self.obs = None
                self.episodes += 1
            self.step += 1
            if self.step >= cfg.warmup_steps:
                self.last_losses = self.agent.update(*self.buffer.sample(cfg.batch_size, self.rng))
            if self.step % cfg.eval_every == 0:
                self._evaluate()
                bar.set_postfix(eval_return=f"{self.history[-1]['eval_return_mean']:.0f}")
            self.wall_s += time.perf_counter() - t0
            bar.update(1)
            if time.monotonic() - last_save > 60 * cfg.checkpoint_minutes:
                self.save()
                last_save = time.monotonic()
        self.save()
        bar.close()


def default_run_dir(task: str, seed: int) -> Path:
    return Path("runs") / "zoo" / f"{task}-seed{seed}"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    for field in dataclasses.fields(SACConfig):
        if field.type == "bool":
            parser.add_argument(f"--{field.name.replace('_', '-')}", action="store_true")
        else:
            parser.add_argument(f"--{field.name.replace('_', '-')}", type=type(field.default),
                                default=field.default)
    parser.add_argument("--run-dir", type=Path, default=None, help="default: runs/zoo/<task>-seed<seed>")
    parser.add_argument("--resume", action="store_true", help="continue from the run's checkpoint")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1 core)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    cfg = SACConfig(**{f.name: getattr(args, f.name) for f in dataclasses.fields(SACConfig)})
    run_dir = args.run_dir or default_run_dir(cfg.task, cfg.seed)
    trainer = Trainer(cfg, run_dir)
    if args.resume:
        if not trainer.checkpoint_file.exists():
            raise SystemExit(f"--resume: no checkpoint at {trainer.checkpoint_file}; start without --resume")
        trainer.load()
    elif trainer.checkpoint_file.exists():
        raise SystemExit(f"{trainer.checkpoint_file} exists: pass --resume to continue it, "
                         "or choose another --run-dir/--seed")
    trainer.run()


if __name__ == "__main__":
    main()
