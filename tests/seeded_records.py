"""What seeded short runs record, to compare two commits bit for bit on one machine.

    python tests/seeded_records.py OUT.json [ARCHIVE]

Trains each method on the small envs of ``tests/envs.py`` and on real Pong for a few thousand
agent steps (one torch thread, fp32) and writes every metric record but the clock's (steps
per second, wall seconds, timestamps), the final weights' checksum, and, with ``ARCHIVE`` (a
study's archive), the rewards of two test games of each seed-0 model archived. Two commits train
alike on this machine when their files are equal (``cmp``); kernels round differently on
another CPU or thread count, so the file is compared only with one from the same machine.
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from envs import CueEnv, MemoryEnv  # noqa: E402

from pongexp.config import make_config  # noqa: E402

CLOCK = {"steps_per_second", "episode_wall_seconds", "episode_wall_seconds_by_step"}
METHODS = [("dqn", "none"), ("dqn", "lstm"), ("sarsa", "none"), ("sarsa", "lstm")]


def _small(env, algorithm: str, memory: str, steps: int, **kw):
    values = dict(
        algorithm=algorithm,
        memory=memory,
        num_envs=env.num_envs,
        episodes=0,
        total_steps=steps,
        lr=1e-3,
        batch_size=32,
        replay_size=4000,
        learning_starts=300,
        train_every=2,
        target_update=200,
        eps_decay_steps=steps // 2,
        eps_end=0.05,
        gamma=0.9,
        seq_len=8,
        burn_in=4,
        log_every=100,
        torch_threads=1,
        precision="fp32",
        eval_every=0,
    )
    return make_config({**values, **kw})


def _pong(algorithm: str, memory: str, steps: int):
    return make_config(
        dict(
            algorithm=algorithm,
            memory=memory,
            num_envs=4,
            episodes=0,
            total_steps=steps,
            batch_size=32,
            replay_size=5000,
            learning_starts=400,
            train_every=4,
            target_update=500,
            eps_decay_steps=steps,
            seq_len=8,
            burn_in=4,
            n_step=3,
            log_every=200,
            eval_every=steps // 2,
            eval_games=2,
            torch_threads=1,
            precision="fp32",
            max_episode_frames=2000,
        )
    )


def _train(cfg, env=None, eval_env=None) -> dict:
    from pongexp.agent.trainer import Trainer

    trainer = Trainer(cfg, env=env, progress=False, eval_env=eval_env)
    trainer.run()
    records = [r for r in trainer.take_metrics() if r[0] not in CLOCK]
    digest = hashlib.sha256()
    net = trainer.agent.net if hasattr(trainer, "agent") else trainer.net  # before: trainer.net
    for name, tensor in sorted(net.state_dict().items()):
        digest.update(name.encode() + tensor.detach().cpu().numpy().tobytes())
    return {"records": [[r[0], r[1], r[2]] for r in records], "weights": digest.hexdigest()}


def _archived_games(archive: Path) -> dict:
    from pongexp.agent.play import env_for, play
    from pongexp.tracking.policy_load import load_policy_folder

    out = {}
    for model in sorted(archive.glob("runs/*-s0-*/model")):
        policy = load_policy_folder(str(model))
        env = env_for(policy.meta, 2)
        rewards, _ = play(policy.module, env, 2, seed=0, frame_stack=policy.meta["obs_shape"][0])
        env.close()
        out[model.parent.name] = rewards.tolist()
    return out


def main() -> None:
    torch.set_num_threads(1)
    out: dict = {}
    for algorithm, memory in METHODS:
        for n_step in (1, 3):
            key = f"cue-{algorithm}-{memory}-n{n_step}"
            out[key] = _train(_small(CueEnv(4), algorithm, memory, 2000, n_step=n_step), CueEnv(4))
        key = f"memory-{algorithm}-{memory}"
        cfg = _small(MemoryEnv(8), algorithm, memory, 2000, eval_every=1000, eval_games=4)
        out[key] = _train(cfg, MemoryEnv(8), MemoryEnv(4))
        out[f"pong-{algorithm}-{memory}"] = _train(_pong(algorithm, memory, 2400))
        print(key, "done", flush=True)
    if len(sys.argv) > 2:
        out["archived_games"] = _archived_games(Path(sys.argv[2]))
    Path(sys.argv[1]).write_text(json.dumps(out, indent=1, sort_keys=True))


if __name__ == "__main__":
    main()
