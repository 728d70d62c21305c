"""`pongexp bench` runs every measurement to the end and prints each figure (no timing asserted)."""

import re

import pytest
from conftest import REPO, bf16_in_hardware

from pongexp.agent.trainer import Trainer
from pongexp.bench import run_bench
from pongexp.config import load_study

S = r"[\s│]+"  # between two cells
E2E = S + r"[\d,]+" + S + r"[\d,]+ \(serial [\d,]+\)" + S + r"\d+%"  # steps/s, bound, of bound
RATIO = S + r"study [\d.]+x \(bound [\d.]+x\)"


@pytest.mark.slow  # every measurement, real Pong among them
def test_bench_prints_every_figure_for_the_fast_profile_beside_its_baseline(capsys, monkeypatch):
    # the fast profile's 10-step returns once crashed bench's end-to-end run (learning from step 0)
    monkeypatch.setenv("COLUMNS", "250")  # one table row per line

    def no_games(self, ts):  # evaluation games would be timed as training (fast.toml has them)
        raise AssertionError("bench played evaluation games inside its timed training")

    monkeypatch.setattr(Trainer, "evaluate", no_games)
    study = load_study(str(REPO / "studies" / "fast.toml"))
    baseline = load_study(str(REPO / "studies" / "fast-batch32.toml"))
    run_bench(study, {"num_envs": 2}, num_envs=2, seconds=0.1, baseline=baseline)
    out = capsys.readouterr().out
    p = "(bf16|fp32)"  # "auto": what this CPU computes in (the next test checks which)
    for row in (
        r"ale-py vector env, 2 games" + S + r"[\d,]+ steps/s",
        r"acting path \(none\), 2 games" + S + r"[\d,]+ steps/s",
        r"acting path \(lstm\), 2 games" + S + r"[\d,]+ steps/s",
        r"network forward \(none, " + p + r"\), 2 obs" + S + r"[\d.]+ ms",
        r"updates \(none, fp32\), batch 64" + S + r"[\d,.]+ updates/s",
        r"updates \(lstm, bf16\), batch 64" + S + r"[\d,.]+ updates/s",
        r"study profile \(none, " + p + r", 2 games, 64 every 4 steps\)" + E2E,
        r"study profile \(lstm, " + p + r", 2 games, 64 every 4 steps, sequences of 4 \+ 8\)" + E2E,
        # --set changes the study only: the baseline is its file (8 games)
        r"baseline fast-batch32 \(none, " + p + r", 8 games, 32 every 2 steps\)" + E2E + RATIO,
        r"baseline fast-batch32 \(lstm, " + p + r", 8 games, 32 every 2 steps, "
        r"sequences of 4 \+ 8\)" + E2E + RATIO,
        r"paper profile \(none, fp32, 1 games, 128 every 1 steps\)" + E2E,
        r"paper profile \(lstm, fp32, 1 games, 128 every 1 steps, sequences of 4 \+ 8\)" + E2E,
    ):
        assert re.search(row, out), f"{row!r} not in:\n{out}"


@pytest.mark.parametrize("present", [True, False])
def test_a_baseline_with_other_sequences_gets_its_own_update_figure(capsys, monkeypatch, present):
    # the bound of a profile comes from its own updates: a baseline that differs in seq_len
    # once reused the study's update rate, so its bound ratio read 1.00x whatever it was;
    # and "auto" is measured as what it computes in on this CPU (fp32 without bf16 hardware)
    import dataclasses

    from pongexp import bench

    monkeypatch.setenv("COLUMNS", "250")  # one table row per line
    measured = []

    def spy(cfg, memory, precision, seconds):  # which updates are measured, not how fast
        measured.append((memory, precision, cfg.batch_size, cfg.seq_len))
        return 10.0

    monkeypatch.setattr(bench, "bench_updates", spy)
    monkeypatch.setattr(bench, "bench_train", lambda cfg, steps, rate: (1.0, 0))
    # and no real Pong: the emulator's figures are the test above's
    monkeypatch.setattr(bench, "bench_env_raw", lambda cfg, num_envs, seconds: 100.0)
    monkeypatch.setattr(bench, "bench_acting", lambda cfg, num_envs, seconds: 50.0)
    bf16_in_hardware(monkeypatch, present)
    p = "bf16" if present else "fp32"
    study = load_study(str(REPO / "studies" / "fast.toml"))
    study = dataclasses.replace(study, base={**study.base, "precision": "auto"})
    baseline = dataclasses.replace(study, name="seq16", base={**study.base, "seq_len": 16})
    run_bench(study, {"num_envs": 2}, num_envs=2, seconds=0.05, baseline=baseline)
    assert ("lstm", p, 64, 16) in measured and ("lstm", p, 64, 8) in measured
    assert measured.count(("lstm", p, 64, 8)) == 1  # the study's, measured once
    assert measured.count(("none", p, 64, 16)) == 0  # no sequences: the study's figure
    out = capsys.readouterr().out
    assert "sequences of 4 + 16" in out
    assert f"study profile (lstm, {p}, 2 games" in out
    assert f"bf16 in hardware: {'yes' if present else 'no'}" in out
