"""The learning agent of all four methods: ``collect`` acts one step of every game into replay,
``learn`` makes the updates that are due. The loop that drives it, its evaluations and
metrics are ``agent.trainer``'s."""

from __future__ import annotations

import json
import math
import sys

import numpy as np
import torch

from pongexp.agent.actor import Actor
from pongexp.agent.env import VecEnv
from pongexp.agent.learner import Learner, epsilon_at
from pongexp.agent.nets import HIDDEN, QNetwork
from pongexp.agent.replay import Batch, ReplayBuffer, SequenceBatch
from pongexp.agent.state import Counters, RngStates, TrainingState
from pongexp.config import RunConfig
from pongexp.runtime import TrainingDiverged, native_bf16, resolve_device
from pongexp.stats import recent_mean


def replay_margins(cfg: RunConfig) -> tuple[int, int]:
    """``(ahead, lo_extra)`` of one sample, for ``ReplayBuffer.can_sample``: an n-step
    transition needs ``n_step`` entries after it; a sequence ``burn_in + seq_len + n_step - 1``
    after its start and ``burn_in`` before it."""
    if cfg.memory == "lstm":
        return cfg.burn_in + cfg.seq_len + cfg.n_step - 1, cfg.burn_in
    return cfg.n_step, 0


def sample_batch(buffer: ReplayBuffer, cfg: RunConfig) -> Batch | SequenceBatch:
    """One update's batch: ``batch_size`` n-step transitions, or ``batch_size // seq_len``
    sequences with burn-in for an LSTM (``batch_size`` counts loss-bearing steps)."""
    if cfg.memory == "lstm":
        return buffer.sample_sequences(
            max(1, cfg.batch_size // cfg.seq_len),
            burn_in=cfg.burn_in,
            seq_len=cfg.seq_len,
            n_step=cfg.n_step,
            gamma=cfg.gamma,
        )
    return buffer.sample(cfg.batch_size, cfg.n_step, cfg.gamma)


class Agent:
    """Online and target nets, their learner, replay, the actor and the counters."""

    def __init__(self, cfg: RunConfig, env: VecEnv):
        self.cfg, self.env = cfg, env
        self.device = resolve_device(cfg.device)
        if cfg.torch_threads:
            torch.set_num_threads(cfg.torch_threads)
        torch.manual_seed(cfg.seed)
        obs_shape = (cfg.frame_stack, *env.frame_shape)
        self.net = QNetwork(obs_shape, env.n_actions, cfg.memory).to(self.device)
        self.target = QNetwork(obs_shape, env.n_actions, cfg.memory).to(self.device)
        self.learner = Learner(cfg, self.net, self.target, device=self.device)
        if cfg.precision == "bf16" and not native_bf16(self.device):
            print(
                f"pongexp: warning: precision bf16 on a {self.device.type.upper()} without bf16 "
                'in hardware: torch emulates it, 13-16x slower than fp32; precision = "auto" '
                "picks fp32 here",
                file=sys.stderr,
            )
        self.hidden = HIDDEN if self.net.recurrent else 0
        self.buffer = ReplayBuffer(
            env.num_envs,
            cfg.replay_size,
            env.frame_shape,
            cfg.frame_stack,
            hidden_size=self.hidden,
            seed=cfg.seed,
        )
        self.rng = np.random.default_rng(cfg.seed)  # acting's ε-greedy choices
        self.steps = 0  # agent steps: steps of games that took an action
        self.new_steps = 0  # those of the last collect
        self.episodes = 0
        self.rewards: list[float] = []  # each episode's reward
        self.update_credit = 0.0  # updates owed, one per train_every agent steps
        self.next_sync = cfg.target_update
        self.epsilon = epsilon_at(0, cfg)  # the ε of the last step collected
        self.actor: Actor | None = None  # made by start()

    # --- acting --------------------------------------------------------------------------
    def start(self) -> None:
        """Begin fresh games, seeded by how many episodes are done (each start of the loop,
        a resume too, starts new games)."""
        cfg, env = self.cfg, self.env
        self.frames = env.reset(seed=cfg.seed * 100_003 + self.episodes * 101)
        self.actor = Actor(
            env.num_envs, cfg.frame_stack, env.frame_shape, hidden=self.hidden, device=self.device
        )
        self._return = np.zeros(env.num_envs, dtype=np.float64)
        self._length = np.zeros(env.num_envs, dtype=np.int64)

    def collect(self) -> list[tuple[float, int]]:
        """One ε-greedy step of every game, stored in replay; the (reward, length) of each
        episode that ended in it, in game order. The episodes are not counted here: the
        loop counts them (``end_episode``) while budget is left."""
        actor = self.actor
        assert actor is not None, "start() first"
        self.epsilon = epsilon_at(self.steps, self.cfg)
        actions, _ = actor.act(
            self.frames, self.learner.acting_q, epsilon=self.epsilon, rng=self.rng
        )
        frames, rewards, terminated, truncated = self.env.step(actions)
        acted = actor.has_action  # False on the step after a game's end (autoreset)
        self.buffer.add(
            self.frames,
            first=actor.first,
            actions=actions,
            rewards=rewards,
            terminated=terminated & acted,
            has_action=acted,
            state=actor.stored_state(),
        )
        self.new_steps = int(acted.sum())
        self.steps += self.new_steps
        self._return += rewards * acted
        self._length += acted
        ended = []
        for e in np.flatnonzero(actor.advance(terminated, truncated)):
            ended.append((float(self._return[e]), int(self._length[e])))
            self._return[e], self._length[e] = 0.0, 0
        self.frames = frames
        return ended

    def end_episode(self, reward: float) -> int:
        """Count an episode that ended; its index."""
        self.episodes += 1
        self.rewards.append(reward)
        return self.episodes - 1

    # --- learning ------------------------------------------------------------------------
    def updates_due(self) -> int:
        """The updates owed for the steps of the last ``collect``: one per ``train_every``
        agent steps, once ``learning_starts`` steps are done and replay holds a batch."""
        cfg = self.cfg
        if self.steps < cfg.learning_starts or not self.can_learn():
            return 0
        self.update_credit += self.new_steps / cfg.train_every
        due = 0
        while self.update_credit >= 1.0:
            self.update_credit -= 1.0
            due += 1
        return due

    def can_learn(self) -> bool:
        """Whether replay holds a batch: enough entries, and per game enough for one n-step
        transition (or one sequence with its burn-in)."""
        if len(self.buffer) < self.cfg.batch_size:
            return False
        return self.buffer.can_sample(*replay_margins(self.cfg))

    def learn(self, updates: int) -> list[dict[str, float]]:
        """``updates`` gradient steps on replay batches, at the ε of the last step collected,
        then θ⁻ ← θ if ``target_update`` agent steps passed; what each update measured."""
        measured = []
        for _ in range(updates):
            m = self.learner.update(sample_batch(self.buffer, self.cfg), self.epsilon)
            if not math.isfinite(m["loss"]):
                raise TrainingDiverged(f"loss became {m['loss']} at step {self.steps}")
            measured.append(m)
        if self.cfg.target_update and self.steps >= self.next_sync:
            self.learner.sync_target()
            self.next_sync = self.steps + self.cfg.target_update
        return measured

    def budget_left(self) -> bool:
        """Whether training goes on: episodes and agent steps left, ``stop_reward`` not reached
        (the mean of the last ``stop_window`` episodes)."""
        cfg = self.cfg
        if cfg.episodes and self.episodes >= cfg.episodes:
            return False
        if cfg.total_steps and self.steps >= cfg.total_steps:
            return False
        window = cfg.stop_window
        return not (
            len(self.rewards) >= window and recent_mean(self.rewards, window) >= cfg.stop_reward
        )

    # --- state ---------------------------------------------------------------------------
    def state(self, *, wall_seconds: float, best: dict, evals: list) -> TrainingState:
        """The training state, with the loop's parts (its clock, best snapshot, evaluations)."""
        return TrainingState(
            net=self.net.state_dict(),
            target=self.target.state_dict(),
            opt=self.learner.opt.state_dict(),
            counters=Counters(
                steps=self.steps,
                episodes=self.episodes,
                updates=self.learner.updates,
                wall_seconds=wall_seconds,
                update_credit=self.update_credit,
                next_sync=self.next_sync,
            ),
            rng=RngStates(
                numpy=json.dumps(self.rng.bit_generator.state),
                torch=torch.get_rng_state(),
                learner=self.learner.gen.get_state(),
            ),
            replay=self.buffer.state_dict(),
            rewards=list(self.rewards),
            best=dict(best),
            evals=[list(e) for e in evals],
        )

    def load_state(self, state: TrainingState) -> None:
        """Continue from a verified state (``checkpoint.load``); the loop takes its parts."""
        self.net.load_state_dict(state.net)
        self.target.load_state_dict(state.target)
        self.learner.opt.load_state_dict(state.opt)
        c = state.counters
        self.steps, self.episodes = int(c.steps), int(c.episodes)
        self.learner.updates = int(c.updates)
        self.update_credit, self.next_sync = float(c.update_credit), int(c.next_sync)
        self.rng.bit_generator.state = json.loads(state.rng.numpy)
        torch.set_rng_state(state.rng.torch)
        self.learner.gen.set_state(state.rng.learner)
        self.buffer.load_state_dict(state.replay)
        self.rewards = [float(r) for r in state.rewards]
