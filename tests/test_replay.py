"""Replay: stored frames come back, stacks and sequences respect episode boundaries."""

import numpy as np
import pytest
import torch
from envs import CueEnv

from pongexp.agent.actor import FrameStacker
from pongexp.agent.replay import ReplayBuffer
from pongexp.agent.trainer import Trainer
from pongexp.config import make_config

K = 4


def frame(env, ep, step):
    """A 2x2 frame that names its game, episode and step."""
    return np.array([[env, ep % 256], [step % 256, 7]], dtype=np.uint8)


def fill(buf, lengths, hidden=0):
    """Write episodes into ``buf`` the way the trainer does (next-step autoreset).

    ``lengths[e]`` is the list of episode lengths of game e; every game writes one entry per
    vector step. The hidden state stored at an entry encodes (episode, step)."""
    n = buf.num_envs
    plans = []
    for e in range(n):
        seq = []
        for ep, length in enumerate(lengths[e]):
            seq += [(ep, s, True) for s in range(length)] + [(ep, length, False)]
        plans.append(seq)
    steps = min(len(p) for p in plans)
    for i in range(steps):
        frames = np.stack([frame(e, *plans[e][i][:2]) for e in range(n)])
        first = np.array([plans[e][i][1] == 0 for e in range(n)])
        has = np.array([plans[e][i][2] for e in range(n)])
        ep = np.array([plans[e][i][0] for e in range(n)])
        st = np.array([plans[e][i][1] for e in range(n)])
        actions = (ep + st) % 6
        rewards = st.astype(np.float32)
        last = np.array([plans[e][i][1] == lengths[e][plans[e][i][0]] - 1 for e in range(n)])
        state = None
        if hidden:
            code = (ep * 1000 + st).astype(np.float32)
            h = np.repeat(code[:, None], hidden, 1) * (~first)[:, None]
            state = (h, -h)
        buf.add(
            frames,
            first=first,
            actions=actions,
            rewards=rewards,
            terminated=last & has,
            has_action=has,
            state=state,
        )
    return steps


def decode(stack):
    """(game, episode, step) of each frame of a stacked obs [..., K, 2, 2]."""
    return stack[..., 0, 0], stack[..., 0, 1], stack[..., 1, 0]


def test_transitions_come_back_as_stored_and_never_mix_episodes():
    buf = ReplayBuffer(2, 10_000, (2, 2), K, seed=0)
    fill(buf, [[3, 9, 2, 12, 5], [1, 7, 6, 1, 10]])
    b = buf.sample(4000)
    g, ep, st = decode(b.obs.numpy())
    g2, ep2, st2 = decode(b.next_obs.numpy())
    assert (ep == ep[:, -1:]).all() and (ep2 == ep[:, -1:]).all()  # one episode per stack
    assert (g == g[:, -1:]).all() and (g2 == g[:, -1:]).all()
    cur = st[:, -1].astype(int)
    # the stack is steps t-3..t clamped at the episode's first frame
    want = np.maximum(cur[:, None] + np.arange(-3, 1), 0)
    assert (st == want).all()
    assert (st2[:, -1] == cur + 1).all()
    assert (b.actions.numpy() == (ep[:, -1] + cur) % 6).all()
    assert (b.rewards.numpy() == cur).all()
    lengths = {(0, i): n for i, n in enumerate([3, 9, 2, 12, 5])}
    lengths |= {(1, i): n for i, n in enumerate([1, 7, 6, 1, 10])}
    ends = np.array(
        [cur[i] == lengths[(int(g[i, -1]), int(ep[i, -1]))] - 1 for i in range(len(cur))]
    )
    assert (b.terminated.numpy() == ends).all() and ends.any()
    # the next obs of a terminal step is the episode's last observation, which has no action
    assert not b.next_valid.numpy()[ends].any()
    assert b.next_valid.numpy()[~ends].all()


def test_wraparound_keeps_only_whole_stacks():
    buf = ReplayBuffer(1, 50, (2, 2), K, seed=1)
    fill(buf, [[40, 30, 25]])
    b = buf.sample(2000)
    g, ep, st = decode(b.obs.numpy())
    assert (ep == ep[:, -1:]).all()
    # entries: episode 0 = 0..40, episode 1 = 41..71, episode 2 = 72..97; 50 held = 48..97,
    # i.e. episode 1 from its step 7 on: no stack may reach back past that
    assert ep.min() >= 1
    assert (st[ep[:, -1] == 1] >= 7).all() and (ep[:, -1] == 1).any()


def test_frame_stacker_matches_replay_rule():
    fs = FrameStacker(1, K, (2, 2))
    out = [fs.push(frame(0, 0, 0)[None], np.array([True])).copy()]
    for s in range(1, 3):
        out.append(fs.push(frame(0, 0, s)[None], np.array([False])).copy())
    out.append(fs.push(frame(0, 1, 0)[None], np.array([True])).copy())
    steps = [decode(o[0])[2].tolist() for o in out]
    assert steps == [[0, 0, 0, 0], [0, 0, 0, 1], [0, 0, 1, 2], [0, 0, 0, 0]]
    assert decode(out[-1][0])[1].tolist() == [1, 1, 1, 1]


@pytest.mark.parametrize("burn_in", [0, 3])
def test_sequences_respect_episodes_and_use_the_stored_state(burn_in):
    seq_len = 5
    buf = ReplayBuffer(2, 10_000, (2, 2), K, hidden_size=3, seed=2)
    fill(buf, [[3, 9, 2, 12, 5, 8], [1, 7, 6, 1, 10, 4]], hidden=3)
    b = buf.sample_sequences(3000, burn_in=burn_in, seq_len=seq_len)
    L = burn_in + seq_len
    assert b.obs.shape[:2] == (L + 1, 3000) and b.mask.shape == (L, 3000)
    g, ep, st = decode(b.obs.numpy()[..., -1, :, :][:, :, None])  # newest frame per step
    ep, st = ep[..., 0], st[..., 0]
    mask = b.mask.numpy()
    first_ep, first_st = ep[0], st[0]
    # every loss-bearing step and its next obs lie in the sequence's first episode
    assert ((ep[:-1] == first_ep) | ~mask).all()
    assert ((ep[1:] == first_ep) | ~mask).all()
    # the state handed to the learner is the one stored at acting time for the first step
    h = b.state[0].numpy()[0]
    assert np.allclose(h[:, 0], (first_ep.astype(int) * 1000 + first_st) * (first_st != 0))
    assert np.allclose(b.state[1].numpy()[0], -h)
    # burn-in: the first steps carry no loss, unless the sequence starts its episode
    mid = first_st > 0
    if burn_in:
        assert not mask[:burn_in, mid].any()
        assert mask[0, ~mid].all()  # started at the episode start from the zero state
    assert mask.any(axis=0).all()  # every sequence trains on at least its anchor


def test_state_dict_round_trip_reproduces_samples():
    buf = ReplayBuffer(2, 500, (2, 2), K, hidden_size=3, seed=3)
    fill(buf, [[30, 50, 20], [40, 40, 40]], hidden=3)
    saved = {
        k: (v.clone() if isinstance(v, torch.Tensor) else v) for k, v in buf.state_dict().items()
    }
    other = ReplayBuffer(2, 500, (2, 2), K, hidden_size=3, seed=99)
    other.load_state_dict(saved)
    a, b = buf.sample(64), other.sample(64)
    assert torch.equal(a.obs, b.obs) and torch.equal(a.actions, b.actions)


def test_n_step_returns_stop_at_the_end_of_the_episode():
    gamma, n = 0.9, 3
    buf = ReplayBuffer(2, 10_000, (2, 2), K, seed=0)
    lens = [[3, 9, 2, 12, 5], [1, 7, 6, 1, 10]]
    fill(buf, lens)
    b = buf.sample(4000, n_step=n, gamma=gamma)
    g, ep, st = decode(b.obs.numpy())
    g2, ep2, st2 = decode(b.next_obs.numpy())
    cur = st[:, -1].astype(int)
    length = np.array([lens[int(a)][int(c)] for a, c in zip(g[:, -1], ep[:, -1], strict=True)])
    m = np.minimum(n, length - cur)  # rewards are the step indices: r_t = t
    want = np.array(
        [sum(gamma**k * (s + k) for k in range(j)) for s, j in zip(cur, m, strict=True)]
    )
    assert np.allclose(b.rewards.numpy(), want)
    assert np.allclose(b.discount.numpy(), gamma**m)
    assert (ep2 == ep[:, -1:]).all() and (st2[:, -1] == cur + m).all()  # never the next episode
    assert (b.terminated.numpy() == (cur + m == length)).all()
    assert (m < n).any() and (m == n).any()


def test_n_step_return_of_a_truncated_episode_bootstraps_from_its_last_observation():
    buf = ReplayBuffer(1, 100, (2, 2), 1, seed=0)
    t = np.array([True])
    f = np.array([False])
    # episode 0: three steps with rewards 1, 2, 4, cut by the time limit (never terminal),
    # its last observation (no action), then episode 1 with rewards 100, 100, ...
    for i, (r, first, has) in enumerate([(1, t, t), (2, f, t), (4, f, t), (0, f, f)]):
        frame = np.full((1, 2, 2), i, np.uint8)
        buf.add(
            frame,
            first=first,
            actions=np.array([i]),
            rewards=np.array([r]),
            terminated=f,
            has_action=has,
        )
    for i in range(6):
        buf.add(
            np.full((1, 2, 2), 10 + i, np.uint8),
            first=t if i == 0 else f,
            actions=np.array([0]),
            rewards=np.array([100.0]),
            terminated=f,
            has_action=t,
        )
    b = buf.sample(400, n_step=3, gamma=0.5)
    start = b.obs.numpy()[:, 0, 0, 0]
    for s0, r, d, nxt in [
        (0, 1 + 2 * 0.5 + 4 * 0.25, 0.125, 3),
        (1, 2 + 4 * 0.5, 0.25, 3),
        (2, 4, 0.5, 3),
    ]:
        sel = start == s0
        assert sel.any()
        assert np.allclose(b.rewards.numpy()[sel], r) and np.allclose(b.discount.numpy()[sel], d)
        assert (b.next_obs.numpy()[sel, 0, 0, 0] == nxt).all()
        assert not b.terminated.numpy()[sel].any() and not b.next_valid.numpy()[sel].any()


def test_can_sample_says_exactly_when_an_n_step_transition_or_a_sequence_exists():
    buf = ReplayBuffer(2, 1000, (2, 2), K, hidden_size=3, seed=0)
    z = np.zeros((2, 3), np.float32)
    for t in range(40):
        for ahead, extra, draw in (
            (10, 0, lambda: buf.sample(4, n_step=10)),
            (12, 4, lambda: buf.sample_sequences(2, burn_in=4, seq_len=8)),
        ):
            ready = buf.can_sample(ahead, extra)
            assert ready == (t >= ahead + 1 + extra)  # t entries per game so far
            assert ready == (t >= ReplayBuffer.entries_needed(ahead, extra))
            if ready:
                draw()
            else:
                with pytest.raises(ValueError, match="too few entries"):
                    draw()
        frames = np.zeros((2, 2, 2), np.uint8)
        acts, rew = np.zeros(2, np.int64), np.zeros(2, np.float32)
        buf.add(
            frames,
            first=np.full(2, t == 0),
            actions=acts,
            rewards=rew,
            terminated=np.zeros(2, bool),
            has_action=np.ones(2, bool),
            state=(z, z),
        )


@pytest.mark.parametrize("memory, n_step", [("none", 10), ("lstm", 1)])
def test_a_run_learning_from_step_0_waits_for_whole_n_step_transitions_or_sequences(memory, n_step):
    env = CueEnv(4)
    cfg = make_config(
        dict(
            num_envs=4,
            memory=memory,
            n_step=n_step,
            episodes=0,
            total_steps=200,
            batch_size=8,  # fewer entries than one 10-step transition or sequence needs
            learning_starts=0,
            train_every=4,
            seq_len=8,
            burn_in=4,
            log_every=10**9,
        )
    )
    res = Trainer(cfg, env=env, progress=False).run()
    assert res.steps >= 200 and res.updates > 0


def episodes_with_known_ends(buf, shape=(2, 2)):
    """One game, stack 1, frame value = absolute entry index i, action i % 6. Episode A ends
    terminal (rewards 1, 2, 4, 8; entry 4 its last observation), episode B is cut by the time
    limit (16, 32, 64; entry 8), episode C goes on (rewards 1 from entry 9)."""
    t, f = np.array([True]), np.array([False])
    plan = [(1, t, t, f), (2, f, t, f), (4, f, t, f), (8, f, t, t), (0, f, f, f)]
    plan += [(16, t, t, f), (32, f, t, f), (64, f, t, f), (0, f, f, f)]
    plan += [(1, t if i == 0 else f, t, f) for i in range(12)]
    for i, (r, first, has, term) in enumerate(plan):
        buf.add(
            np.full((1, *shape), i, np.uint8),
            first=first,
            actions=np.array([i % 6]),
            rewards=np.array([r]),
            terminated=term,
            has_action=has,
        )


# entry -> (2-step return with γ = 0.5, γ^m, terminal, entry the target bootstraps from)
TWO_STEP = {
    0: (1 + 0.5 * 2, 0.25, False, 2),
    1: (2 + 0.5 * 4, 0.25, False, 3),
    2: (4 + 0.5 * 8, 0.25, True, 4),  # the episode ends on the second reward
    3: (8, 0.5, True, 4),  # the last step before the terminal observation
    5: (16 + 0.5 * 32, 0.25, False, 7),
    6: (32 + 0.5 * 64, 0.25, False, 8),  # bootstraps from the time-limit observation
    7: (64, 0.5, False, 8),  # cut by the time limit: never the next episode
    **{i: (1.5, 0.25, False, i + 2) for i in range(9, 19)},  # mid-episode
}


def test_n_step_sequences_match_hand_computed_targets_at_terminal_truncated_and_mid_episode():
    buf = ReplayBuffer(1, 100, (2, 2), 1, hidden_size=3, seed=0)
    episodes_with_known_ends(buf)
    b = buf.sample_sequences(400, burn_in=0, seq_len=3, n_step=2, gamma=0.5)
    assert b.obs.shape[0] == 3 + 2 - 1 + 1  # unrolled n - 1 steps further
    entry = b.obs.numpy()[:, :, 0, 0, 0].astype(int)  # [L+n, B]
    mask = b.mask.numpy()
    seen = set()
    for i, s in zip(*np.nonzero(mask), strict=True):
        ret, disc, term, boot = TWO_STEP[entry[i, s]]
        assert b.rewards[i, s].item() == pytest.approx(ret)
        assert b.discount[i, s].item() == pytest.approx(disc)
        assert bool(b.terminated[i, s]) == term
        assert entry[b.next_index[i, s], s] == boot
        assert b.next_actions[i, s].item() == boot % 6  # the action stored at that entry
        assert bool(b.next_valid[i, s]) == (boot not in (4, 8))
        seen.add(int(entry[i, s]))
    assert {2, 3, 6, 7, 9} <= seen
    assert not (set(entry[:3][mask]) & {4, 8})  # a last observation takes no action: no loss


def test_sequences_with_one_step_bootstrap_from_the_next_step():
    buf = ReplayBuffer(2, 10_000, (2, 2), K, hidden_size=3, seed=2)
    fill(buf, [[3, 9, 2, 12, 5, 8], [1, 7, 6, 1, 10, 4]], hidden=3)
    b = buf.sample_sequences(500, burn_in=2, seq_len=5, n_step=1, gamma=0.9)
    assert b.obs.shape[0] == 2 + 5 + 1
    assert (b.next_index.numpy() == np.arange(7)[:, None] + 1).all()
    assert torch.allclose(b.discount, torch.full((7, 500), 0.9))
