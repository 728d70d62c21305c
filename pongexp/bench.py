"""``pongexp bench``: throughput of each hot loop on this machine, printed as a table.

1. raw ale-py vector env (random actions, no Python preprocessing)
2. acting path: env + crop + frame stack + network forward + ε-greedy, same number of games,
   and the forward pass alone (on few cores it competes with the emulator for the CPU)
3. updates/s at the study's batch size, both memories, fp32 and bf16
4. end-to-end training steps/s for the study's profile (no MLflow)
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

import numpy as np
import torch

from pongexp.agent.actor import Actor
from pongexp.agent.agent import replay_margins, sample_batch
from pongexp.agent.env import PongVecEnv
from pongexp.agent.learner import Learner
from pongexp.agent.nets import HIDDEN, QNetwork
from pongexp.agent.replay import ReplayBuffer
from pongexp.config import RunConfig, StudyConfig
from pongexp.runtime import native_bf16, resolve_precision

if TYPE_CHECKING:
    from rich.table import Table


def with_memory(cfg, memory: str):
    """``cfg`` with another memory (same n-step returns, same batch of loss-bearing steps)."""
    return cfg.replace(memory=memory)


def resolved(cfg):
    """``cfg`` with ``precision = "auto"`` replaced by what this machine computes in."""
    return cfg.replace(precision=resolve_precision(cfg.precision, torch.device("cpu")))


def _timed(fn, seconds: float) -> float:
    """Calls of ``fn`` per second over about ``seconds`` (after one warm-up call)."""
    fn()
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        fn()
        n += 1
    return n / (time.perf_counter() - t0)


def bench_env_raw(cfg, num_envs: int, seconds: float) -> float:
    from ale_py.vector_env import AtariVectorEnv

    env = AtariVectorEnv(
        cfg.game,
        num_envs,
        img_height=80,
        img_width=64,
        stack_num=cfg.frame_stack,
        frameskip=cfg.frame_skip,
        repeat_action_probability=cfg.repeat_action_probability,
        noop_max=cfg.noop_max,
        reward_clipping=False,
    )
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    rate = _timed(lambda: env.step(rng.integers(0, 6, num_envs)), seconds) * num_envs
    env.close()
    return rate


def bench_acting(cfg, num_envs: int, seconds: float) -> float:
    """Agent steps/s of acting as training acts (``Actor``), without storing or learning."""
    env = PongVecEnv(cfg, num_envs)
    net = QNetwork((cfg.frame_stack, *env.frame_shape), env.n_actions, cfg.memory)
    hidden = HIDDEN if net.recurrent else 0
    actor = Actor(num_envs, cfg.frame_stack, env.frame_shape, hidden=hidden)
    frames = env.reset(seed=0)
    rng = np.random.default_rng(0)
    learner = Learner(
        cfg, net, QNetwork(net.obs_shape, env.n_actions, cfg.memory), device=torch.device("cpu")
    )

    def step():
        nonlocal frames
        actions, _ = actor.act(frames, learner.acting_q, epsilon=0.1, rng=rng)
        frames, _, term, trunc = env.step(actions)
        actor.advance(term, trunc)

    rate = _timed(step, seconds) * num_envs
    env.close()
    return rate


def bench_forward(cfg, num_envs: int, seconds: float) -> float:
    """Forward passes/s of the acting network on ``num_envs`` stacked observations."""
    shape = (cfg.frame_stack, *PongVecEnv.frame_shape)
    net = QNetwork(shape, 6, cfg.memory)
    learner = Learner(cfg, net, QNetwork(shape, 6, cfg.memory), device=torch.device("cpu"))
    obs = torch.randint(0, 255, (num_envs, *shape), dtype=torch.uint8)
    state = net.initial_state(num_envs) if net.recurrent else None

    def fwd():
        learner.acting_q(obs, state)

    return _timed(fwd, seconds)


def bench_updates(cfg, memory: str, precision: str, seconds: float) -> float:
    cfg = with_memory(cfg, memory).replace(precision=precision)
    shape = (cfg.frame_stack, 80, 64)
    net, tgt = QNetwork(shape, 6, memory), QNetwork(shape, 6, memory)
    learner = Learner(cfg, net, tgt, device=torch.device("cpu"))
    n = 4
    buf = ReplayBuffer(
        n, 4000, (80, 64), cfg.frame_stack, hidden_size=HIDDEN if net.recurrent else 0
    )
    rng = np.random.default_rng(0)
    for i in range(4000 // n):
        frames = rng.integers(0, 255, (n, 80, 64), dtype=np.uint8)
        first = np.full(n, i % 500 == 0)
        st = (np.zeros((n, HIDDEN), np.float32),) * 2 if net.recurrent else None
        buf.add(
            frames,
            first=first,
            actions=rng.integers(0, 6, n),
            rewards=np.zeros(n),
            terminated=np.zeros(n, bool),
            has_action=np.ones(n, bool),
            state=st,
        )

    def upd():
        learner.update(sample_batch(buf, cfg), 0.1)

    return _timed(upd, seconds)


def bench_train(cfg, steps: int, acting_rate: float) -> tuple[float, int]:
    """Training steps/s once learning runs: learning starts as soon as replay holds one batch,
    and those first steps (at about ``acting_rate``) are taken out of both counts."""
    from pongexp.agent.trainer import Trainer

    # vector steps before replay can give a batch (Agent.can_learn)
    needed = ReplayBuffer.entries_needed(*replay_margins(cfg))
    warm = max(-(-cfg.batch_size // cfg.num_envs), needed) * cfg.num_envs
    # no evaluation games: the final one would be timed as training
    cfg = cfg.replace(
        total_steps=steps + warm, episodes=0, learning_starts=0, eval_every=0, register="final"
    )
    res = Trainer(cfg, progress=False).run()
    return (res.steps - warm) / max(res.wall_seconds - warm / acting_rate, 1e-9), res.updates


def update_key(cfg) -> tuple:
    """What an update's cost depends on: profiles alike in these share one measurement."""
    seq = (cfg.seq_len, cfg.burn_in, cfg.n_step) if cfg.memory == "lstm" else ()
    return (cfg.memory, cfg.precision, cfg.batch_size, cfg.compile, *seq)


def bench_end_to_end(cfg, seconds: float, updates: dict) -> tuple[float, float, float]:
    """(steps/s of training, its bound, the serial ceiling) for one profile; ``updates``
    caches updates/s by ``update_key``."""
    act = bench_acting(cfg, cfg.num_envs, seconds / 2)
    key = update_key(cfg)
    if key not in updates:
        updates[key] = bench_updates(cfg, cfg.memory, cfg.precision, seconds)
    upd = updates[key] * cfg.train_every  # agent steps/s that learning alone allows
    bound, serial = min(act, upd), 1.0 / (1.0 / act + 1.0 / upd)
    sps, _ = bench_train(cfg, max(4 * cfg.num_envs, int(serial * seconds * 2)), act)
    return sps, bound, serial


def _profile_label(label: str, c) -> str:
    return (
        f"{label} ({c.memory}, {c.precision}{', compiled' if c.compile else ''}, "
        f"{c.num_envs} games, "
        f"{c.batch_size} every {c.train_every} steps"
        + (f", sequences of {c.burn_in} + {c.seq_len}" if c.memory == "lstm" else "")
        + ")"
    )


def _add_acting_rows(tab: Table, cfg: RunConfig, *, num_envs: int, seconds: float) -> None:
    """The raw env's row, then each memory's acting path and its network forward pass."""
    raw = bench_env_raw(cfg, num_envs, seconds)
    tab.add_row(f"ale-py vector env, {num_envs} games", f"{raw:,.0f} steps/s", "random actions")
    env_ms = 1000 * num_envs / raw
    for mem in ("none", "lstm"):
        act = bench_acting(with_memory(cfg, mem), num_envs, seconds)
        tab.add_row(
            f"acting path ({mem}), {num_envs} games",
            f"{act:,.0f} steps/s",
            f"{act / raw:.0%} of raw",
        )
        fwd_ms = 1000 / bench_forward(with_memory(cfg, mem), num_envs, seconds / 2)
        tab.add_row(
            f"  of which network forward ({mem}, {cfg.precision}), {num_envs} obs",
            f"{fwd_ms:.2f} ms",
            f"a raw env step of {num_envs} games: {env_ms:.2f} ms",
        )


def _add_update_rows(tab: Table, cfg: RunConfig, seconds: float) -> dict:
    """A row of updates/s for each memory and precision; returns them by ``update_key``."""
    ups: dict = {}
    for mem in ("none", "lstm"):
        for prec in ("fp32", "bf16"):
            rate = bench_updates(cfg, mem, prec, seconds)
            ups[update_key(with_memory(cfg, mem).replace(precision=prec))] = rate
            tab.add_row(
                f"updates ({mem}, {prec}{', compiled' if cfg.compile else ''}), "
                f"batch {cfg.batch_size}",
                f"{rate:,.1f} updates/s",
                f"{1000 / rate:.1f} ms each",
            )
    return ups


def _profiles(cfg: RunConfig, baseline: StudyConfig | None) -> list[tuple[str, RunConfig]]:
    """The end-to-end profiles by label: the study's, the baseline's as its file has it, and
    the paper's."""
    paper = cfg.replace(num_envs=1, batch_size=128, train_every=1, precision="fp32", compile=False)
    profiles = [("study profile", cfg)]
    if baseline is not None:
        profiles.append((f"baseline {baseline.name}", resolved(baseline.run_config())))
    profiles.append(("paper profile", paper))
    return profiles


def _add_end_to_end_rows(
    tab: Table, profiles: list[tuple[str, RunConfig]], *, seconds: float, updates: dict
) -> None:
    """A row for each memory and profile; a baseline's row gives the study's figures as
    ratios of its own. ``updates``: updates/s by ``update_key``, those missing measured."""
    figures = {}
    for mem in ("none", "lstm"):
        for label, c in profiles:
            c = with_memory(c, mem)
            sps, bound, serial = bench_end_to_end(c, seconds, updates)
            figures[label, mem] = sps, bound
            ratio = ""
            if label.startswith("baseline"):
                study_sps, study_bound = figures["study profile", mem]
                ratio = f"study {study_sps / sps:.2f}x (bound {study_bound / bound:.2f}x)"
            tab.add_row(
                _profile_label(label, c),
                f"{sps:,.0f}",
                f"{bound:,.0f} (serial {serial:,.0f})",
                f"{sps / bound:.0%}",
                ratio,
            )


def run_bench(
    study: StudyConfig,
    overrides: dict,
    num_envs: int,
    seconds: float,
    baseline: StudyConfig | None = None,
) -> None:
    """Print every figure; the study's run values (with ``overrides``) set batch size,
    precision and profile. With ``baseline`` (another study, e.g. the profile as it is on
    main) its end-to-end figures, as its file has them (``overrides`` change the study only),
    are measured in the same run and the study's are given as ratios of them."""
    from rich.console import Console
    from rich.table import Table

    cfg = resolved(study.run_config(overrides))
    con = Console()
    bf16 = "yes" if native_bf16(torch.device("cpu")) else "no (emulated, slow)"
    con.print(
        f"torch {torch.__version__}, {torch.get_num_threads()} threads, bf16 in hardware: "
        f"{bf16}; study {study.name}: batch {cfg.batch_size}, train_every {cfg.train_every}, "
        f"num_envs {cfg.num_envs}"
    )
    tab = Table("measure", "figure", "note")
    _add_acting_rows(tab, cfg, num_envs=num_envs, seconds=seconds)
    updates = _add_update_rows(tab, cfg, seconds)
    con.print(tab)
    tab = Table("end-to-end profile", "steps/s", "bound", "of bound", "study / baseline")
    _add_end_to_end_rows(tab, _profiles(cfg, baseline), seconds=seconds, updates=updates)
    con.print(tab)
    con.print(
        "bound = min(acting, updates/s × train_every); serial = both times added, the "
        "ceiling when acting and learning alternate."
    )
