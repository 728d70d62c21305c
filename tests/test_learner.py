"""TD targets and loss against hand-computed values."""

import numpy as np
import pytest
import torch
from conftest import bf16_in_hardware
from test_replay import TWO_STEP, episodes_with_known_ends

from pongexp.agent.actor import epsilon_greedy
from pongexp.agent.learner import Learner, epsilon_at, next_actions, td_loss, td_targets
from pongexp.agent.nets import QNetwork
from pongexp.agent.replay import ReplayBuffer
from pongexp.config import make_config

Q_NEXT = torch.tensor([[1.0, 3.0, 2.0], [0.5, -1.0, 4.0], [2.0, 2.5, -3.0]])
R = torch.tensor([1.0, 0.0, -1.0])
TERM = torch.tensor([False, True, False])


def test_dqn_target_uses_max_and_stops_at_terminal():
    a = next_actions(Q_NEXT, "dqn", epsilon=1.0)
    y = td_targets(Q_NEXT, a, rewards=R, terminated=TERM, gamma=0.9)
    # 1 + .9*3 ; terminal -> r only ; -1 + .9*2.5
    assert torch.allclose(y, torch.tensor([3.7, 0.0, 1.25]))


def test_sarsa_epsilon_greedy_at_zero_is_greedy():
    a = next_actions(Q_NEXT, "sarsa", epsilon=0.0, generator=torch.Generator().manual_seed(0))
    assert a.tolist() == [1, 2, 1]


def test_sarsa_epsilon_greedy_at_one_is_uniform():
    g = torch.Generator().manual_seed(0)
    q = torch.zeros(30000, 3)
    q[:, 0] = 1.0
    a = next_actions(q, "sarsa", epsilon=1.0, generator=g)
    freq = torch.bincount(a, minlength=3).float() / len(a)
    assert torch.allclose(freq, torch.full((3,), 1 / 3), atol=0.02)
    a_half = next_actions(q, "sarsa", epsilon=0.5, generator=g)
    # greedy half + a third of the random half
    assert (a_half == 0).float().mean().item() == pytest.approx(0.5 + 0.5 / 3, abs=0.02)


def test_sarsa_stored_action_target():
    stored = torch.tensor([2, 0, 0])
    valid = torch.tensor([True, True, False])  # third: no stored action -> greedy
    a = next_actions(Q_NEXT, "sarsa", epsilon=0.3, stored=stored, stored_valid=valid, rule="stored")
    assert a.tolist() == [2, 0, 1]
    y = td_targets(Q_NEXT, a, rewards=R, terminated=TERM, gamma=0.5)
    assert torch.allclose(y, torch.tensor([1 + 0.5 * 2.0, 0.0, -1 + 0.5 * 2.5]))


def test_losses_and_mask():
    q = torch.tensor([1.0, 2.0, 5.0])
    y = torch.tensor([0.0, 0.0, 0.0])
    assert td_loss(q, y, kind="mse").item() == pytest.approx((1 + 4 + 25) / 3)
    mask = torch.tensor([True, True, False])
    assert td_loss(q, y, mask=mask, kind="mse").item() == pytest.approx(2.5)
    # huber: 0.5 x^2 below 1, |x| - 0.5 above
    assert td_loss(q, y, kind="huber").item() == pytest.approx((0.5 + 1.5 + 4.5) / 3)


def test_epsilon_schedule_is_linear_then_flat():
    cfg = make_config({"eps_start": 1.0, "eps_end": 0.02, "eps_decay_steps": 200_000})
    assert epsilon_at(0, cfg) == 1.0
    assert epsilon_at(100_000, cfg) == pytest.approx(0.51)
    assert epsilon_at(200_000, cfg) == pytest.approx(0.02)
    assert epsilon_at(10**7, cfg) == pytest.approx(0.02)


def test_n_step_target_uses_the_per_sample_discount():
    a = next_actions(Q_NEXT, "dqn", epsilon=0.0)
    # rewards already summed over m steps; discount = gamma^m (0.9^3, 0.9^1, 0.9^2)
    disc = torch.tensor([0.729, 0.9, 0.81])
    y = td_targets(Q_NEXT, a, rewards=R, terminated=TERM, gamma=disc)
    assert torch.allclose(y, torch.tensor([1 + 0.729 * 3.0, 0.0, -1 + 0.81 * 2.5]))


class EntryValues(torch.nn.Module):
    """A stand-in target net for sequences: Q(s, a) = (frame value of s) + a."""

    def forward(self, obs, state=None):
        v = obs[:, :, -1, 0, 0].float()  # [T, B]
        return v.unsqueeze(-1) + torch.arange(6.0), state


def test_sequence_targets_bootstrap_n_steps_ahead_from_the_target_net():
    cfg = make_config({"memory": "lstm", "n_step": 2, "gamma": 0.5, "seq_len": 3, "burn_in": 0})
    net = QNetwork((1, 36, 36), 6, "lstm")
    learner = Learner(cfg, net, QNetwork((1, 36, 36), 6, "lstm"), device=torch.device("cpu"))
    learner.target = EntryValues()
    buf = ReplayBuffer(1, 100, (36, 36), 1, hidden_size=256, seed=0)
    episodes_with_known_ends(buf, (36, 36))
    batch = buf.sample_sequences(200, burn_in=0, seq_len=3, n_step=2, gamma=0.5)
    terms = learner.sequence_loss(batch, epsilon=0.0)
    y, mask = terms.y, batch.mask
    entry = batch.obs[:3, :, 0, 0, 0].long()
    for i, s in zip(*torch.nonzero(mask, as_tuple=True), strict=True):
        ret, disc, term, boot = TWO_STEP[int(entry[i, s])]
        assert y[i, s].item() == pytest.approx(ret + (0 if term else disc * (boot + 5)))


def test_epsilon_greedy_keeps_greedy_at_0_is_uniform_at_1_and_leaves_its_input():
    rng = np.random.default_rng(0)
    greedy = np.full(6000, 2)
    assert (epsilon_greedy(greedy, eps=0.0, rng=rng, n_actions=6) == 2).all()
    counts = np.bincount(epsilon_greedy(greedy, eps=1.0, rng=rng, n_actions=6), minlength=6)
    assert counts.min() > 850 and counts.max() < 1150  # 1000 each expected
    changed = (epsilon_greedy(greedy, eps=0.3, rng=rng, n_actions=6) != 2).mean()
    assert abs(changed - 0.3 * 5 / 6) < 0.02  # a random pick may repeat the greedy action
    assert (greedy == 2).all()


def _one_update_and_sync(memory: str, compiled: bool):
    """Loss, online parameters, and (after sync_target) Q_target as the learner computes it
    and as the plain target net does, for one update from seeded nets and batch."""
    torch.manual_seed(0)
    cfg = make_config(
        {"memory": memory, "compile": compiled, "n_step": 2, "seq_len": 3, "burn_in": 1}
    )
    net = QNetwork((1, 36, 36), 6, memory)
    learner = Learner(cfg, net, QNetwork((1, 36, 36), 6, memory), device=torch.device("cpu"))
    buf = ReplayBuffer(1, 100, (36, 36), 1, hidden_size=256 if memory == "lstm" else 0, seed=0)
    episodes_with_known_ends(buf, (36, 36))
    if memory == "lstm":
        batch = buf.sample_sequences(4, burn_in=1, seq_len=3, n_step=2, gamma=0.5)
    else:
        batch = buf.sample(8, n_step=2, gamma=0.5)
    loss = learner.update(batch, epsilon=0.0)["loss"]
    learner.sync_target()
    q_next = learner.td_terms(batch, epsilon=0.0).q_next
    with torch.no_grad():
        if memory == "lstm":
            plain = learner.target(batch.obs, batch.state)[0].gather(
                0, batch.next_index.unsqueeze(-1).expand(-1, -1, 6)
            )
        else:
            plain = learner.target(batch.next_obs)
    params = torch.cat([p.detach().flatten() for p in net.parameters()])
    return loss, params, q_next, plain


@pytest.mark.parametrize("memory", ["none", "lstm"])
def test_compiled_update_matches_eager_and_reads_weights_loaded_after_compiling(memory):
    loss, params, q_next, plain = _one_update_and_sync(memory, compiled=False)
    c_loss, c_params, c_q_next, c_plain = _one_update_and_sync(memory, compiled=True)
    assert c_loss == pytest.approx(loss, rel=1e-4)
    torch.testing.assert_close(c_params, params, rtol=1e-4, atol=1e-6)
    # sync_target loads new weights into a target net compiled before: no stale graph
    torch.testing.assert_close(c_q_next, c_plain, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(q_next, plain, rtol=1e-4, atol=1e-5)


def test_training_flushes_denormals_on_every_torch_thread():
    """Adam's moments sink below 1e-38 in a long run, where x86 arithmetic is ~100x slower:
    importing the trainer sets flush-to-zero before torch starts its threads, so a parallel
    op on denormal inputs gives zeros on both threads' halves (a thread without it: not)."""
    import subprocess
    import sys

    code = (
        "import pongexp.agent.trainer, torch; torch.set_num_threads(2)\n"
        "x = torch.full((1 << 22,), 1e-39)\n"
        "print(torch.set_flush_denormal(True), int((x * 1.0).count_nonzero()))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    supported, nonzero = out.stdout.split()
    if supported != "True":
        pytest.skip("this CPU cannot flush denormals")
    assert int(nonzero) == 0


def _first_loss(precision: str) -> float:
    torch.manual_seed(0)
    cfg = make_config({"precision": precision, "n_step": 2})
    net = QNetwork((1, 36, 36), 6, "none")
    learner = Learner(cfg, net, QNetwork((1, 36, 36), 6, "none"), device=torch.device("cpu"))
    buf = ReplayBuffer(1, 100, (36, 36), 1, seed=0)
    episodes_with_known_ends(buf, (36, 36))
    return learner.update(buf.sample(8, n_step=2, gamma=0.5), epsilon=0.0)["loss"]


@pytest.mark.parametrize("present", [True, False])
def test_auto_precision_is_bf16_only_where_the_cpu_has_it(monkeypatch, present):
    """bf16 autocast on a CPU without AMX or AVX512-BF16 is emulated, 13-16x slower than
    fp32: "auto" computes in bf16 where the hardware has it and in fp32 elsewhere."""
    from pongexp.runtime import resolve_precision

    bf16_in_hardware(monkeypatch, present)
    cpu = torch.device("cpu")
    assert resolve_precision("auto", cpu) == ("bf16" if present else "fp32")
    assert resolve_precision("bf16", cpu) == "bf16" and resolve_precision("fp32", cpu) == "fp32"
    fp32, bf16, auto = (_first_loss(p) for p in ("fp32", "bf16", "auto"))
    assert bf16 != fp32  # bf16 rounds the convolutions: another loss
    assert auto == (bf16 if present else fp32)


@pytest.mark.parametrize("precision, warned", [("bf16", True), ("auto", False), ("fp32", False)])
def test_bf16_asked_of_a_cpu_without_it_gets_one_warning_line(
    monkeypatch, capsys, precision, warned
):
    from envs import CueEnv

    from pongexp.agent.trainer import Trainer

    bf16_in_hardware(monkeypatch, False)
    cfg = make_config({"precision": precision, "episodes": 1})
    Trainer(cfg, env=CueEnv(2), progress=False)
    err = capsys.readouterr().err
    assert ("warning: precision bf16" in err) is warned
    assert err.count("\n") == int(warned)
