"""Bad input: one clear line on stderr, a non-zero exit, nothing recorded lost."""

import pytest
import torch
from conftest import REPO
from conftest import run_pongexp as run

DEMO = str(REPO / "studies" / "demo.toml")


@pytest.mark.parametrize(
    "args, needle",
    [
        (["train", "--study", DEMO, "--algorithm", "ppo"], "algorithm"),
        (["train", "--study", DEMO, "--set", "lr=-1"], "lr"),
        (["train", "--study", DEMO, "--set", "gamma=2"], "gamma"),
        (["train", "--study", DEMO, "--set", "nonsense=2"], "nonsense"),
        (["train", "--study", "no/such/study.toml"], "not found"),
        (
            ["train", "--study", DEMO, "--tracking-uri", "postgresql://nobody@127.0.0.1:1/x"],
            "not reachable",
        ),
    ],
)
def test_bad_input_is_one_line_and_non_zero(args, needle, cli_env, tmp_path):
    out = run(args, cli_env, tmp_path)
    assert out.returncode != 0
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and needle in lines[0], out.stderr


@pytest.mark.parametrize(
    "args, needle",
    [
        (["evaluate", "x", "--games", str(10**30)], "'--games': Input should be less than"),
        (["evaluate", "x", "--games", str(10**20)], "'--games': Input should be less than"),
        (["bench", "--num-envs", "0"], "'--num-envs': Input should be greater"),
        (["bench", "--num-envs", "-3"], "'--num-envs': Input should be greater"),
        (["bench", "--seconds", "-1"], "'--seconds': Input should be greater"),
        (["grid", DEMO, "--status", "--storage", "journal:/dev/null"], "not a regular file"),
        (["grid", DEMO, "--storage", "journal:/dev/full"], "not a regular file"),
    ],
)
def test_a_value_without_bounds_is_refused_before_any_work(args, needle, cli_env, tmp_path):
    # each once overflowed, ran without end, crashed (a segmentation fault at 0 games), or
    # read /dev/full until the kernel killed it
    out = run(args, cli_env, tmp_path)
    assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr[-2000:]
    assert needle in out.stderr, out.stderr


def test_corrupted_checkpoint_is_a_clear_error(tmp_path):
    from pongexp.tracking.checkpoint import CheckpointError, read_checkpoint

    good = tmp_path / "ok.pt"
    torch.save({"counters": {"steps": 1}}, good)
    assert read_checkpoint(good)["counters"]["steps"] == 1
    bad = tmp_path / "bad.pt"
    bad.write_bytes(good.read_bytes()[:40])
    with pytest.raises(CheckpointError, match="corrupted"):
        read_checkpoint(bad)


@pytest.mark.slow  # trains on real Pong
def test_corrupted_checkpoint_in_a_run_stops_the_resume(cli_env, tmp_path):
    common = [
        "train",
        "--study",
        DEMO,
        "-q",
        "--set",
        "num_envs=1",
        "--set",
        "episodes=1",
        "--set",
        "max_episode_frames=1000",
        "--set",
        "total_steps=0",
        "--set",
        "learning_starts=100000",
    ]
    # a run that checkpointed and was then interrupted: mark it RUNNING again, corrupt its file
    out = run(common, cli_env, tmp_path)
    assert out.returncode == 0, out.stderr
    from mlflow.tracking import MlflowClient

    uri = cli_env["MLFLOW_TRACKING_URI"]
    c = MlflowClient(uri, uri)
    run_ = c.search_runs([c.get_experiment_by_name("demo").experiment_id])[0]
    c.update_run(run_.info.run_id, status="FAILED")
    ckpt = next(tmp_path.glob("mlartifacts/**/checkpoints/ckpt-*.pt"))
    ckpt.write_bytes(b"not a checkpoint")
    out = run(common, cli_env, tmp_path)
    assert out.returncode != 0
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "corrupted" in lines[0], out.stderr
    # what was recorded is still there
    assert len(c.get_metric_history(run_.info.run_id, "episode_reward")) == 1


def test_worker_for_a_study_never_tuned_is_one_line_and_writes_nothing(cli_env, tmp_path):
    import optuna

    from pongexp.campaign.grid import queue_name
    from pongexp.campaign.storage import open_storage

    journal = tmp_path / "q.journal"
    args = ["worker", "--study", "real", "--tune", "--storage", f"journal:{journal}"]
    out = run(args, cli_env, tmp_path)
    lines = out.stderr.strip().splitlines()
    assert out.returncode == 2 and len(lines) == 1 and "does not exist" in lines[0], out.stderr
    assert not journal.exists()
    optuna.create_study(study_name=queue_name("real"), storage=open_storage(f"journal:{journal}"))
    before = journal.read_bytes()
    out = run(args, cli_env, tmp_path)  # a grid of that name is not a tuning study
    lines = out.stderr.strip().splitlines()
    assert out.returncode == 2 and len(lines) == 1, out.stderr
    assert "no tuning study named 'real'" in lines[0] and "pongexp tune STUDY_FILE" in lines[0]
    assert journal.read_bytes() == before


def test_worker_help_covers_grids_and_tuning(cli_env, tmp_path):
    out = run(["worker", "--help"], cli_env, tmp_path)
    assert out.returncode == 0, out.stderr
    assert "--tune" in out.stdout and "--worker-index" in out.stdout and "tuning" in out.stdout


def test_help_names_the_toml_tables_it_means(cli_env, tmp_path):
    out = run(["tune", "--help"], cli_env, tmp_path)
    assert out.returncode == 0, out.stderr
    assert "study TOML file with a [tune] table" in out.stdout  # not eaten as markup


def test_every_lazily_named_user_error_exists():
    # the one-line errors of modules not yet imported are named as strings: a rename would
    # silently turn that one line into a traceback
    import importlib

    from pongexp.cli.errors import LAZY_USER_ERRORS

    for module, name in LAZY_USER_ERRORS.items():
        error = getattr(importlib.import_module(module), name)
        assert isinstance(error, type) and issubclass(error, Exception), (module, name)
