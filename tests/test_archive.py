"""Moving a study between stores: export, import into an empty store, then grid,
train, report and evaluate use the imported runs; importing twice adds nothing; a hostile
archive is one line and writes nothing."""

from __future__ import annotations

import filecmp
import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from conftest import REPO
from mlflow.tracking import MlflowClient
from test_bad_input import hostile_pickle, set_pyfunc_flavor

from pongexp.archive.export import export_study
from pongexp.archive.import_runs import import_archive
from pongexp.archive.read import IMPORTED_FROM, ArchiveError
from pongexp.config import load_study
from pongexp.report import build as rep
from pongexp.runner import train
from pongexp.tracking.policy_load import load_policy

# one worker builds the module fixture once (make test: --dist loadgroup)
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("archive")]

STUDY = """
[study]
name = "arc"
[run]
episodes = 2
total_steps = 0
max_episode_frames = 400
num_envs = 1
learning_starts = 64
train_every = 16
batch_size = 16
checkpoint_every = 1
log_every = 50
precision = "fp32"
[grid]
algorithm = ["dqn", "sarsa"]
memory = ["none"]
seed = [0]
"""
GAMES = 2


def run_cli(args: list[str], uri: str):
    """``pongexp ARGS --tracking-uri URI`` in this process (a new interpreter would spend
    most of this file's time importing torch and MLflow)."""
    from typer.testing import CliRunner

    from pongexp.cli import app

    return CliRunner().invoke(app, [*args, "--tracking-uri", uri], catch_exceptions=False)


def new_store(folder: Path) -> str:
    """The URI of a store in ``folder``, not yet created."""
    folder.mkdir(parents=True, exist_ok=True)
    return f"sqlite:///{folder / 'mlflow.db'}"


def runs_of(uri: str) -> dict:
    """Run name -> run, for every training run of study ``arc``."""
    client = MlflowClient(uri, uri)
    exp = client.get_experiment_by_name("arc")
    if exp is None:
        return {}
    return {
        r.info.run_name: r
        for r in client.search_runs([exp.experiment_id])
        if "pongexp.cell" in r.data.tags
    }


def history(client, run) -> dict:
    return {
        key: sorted((m.step, m.timestamp, m.value) for m in client.get_metric_history(run, key))
        for key in client.get_run(run).data.metrics
    }


def version_of(client, run_id: str):
    (version,) = client.search_model_versions(f"run_id = '{run_id}'")
    return version


@pytest.fixture(scope="module")
def source(tmp_path_factory, empty_store):
    """A store with the study's two tiny finished runs, their test games cached by a report,
    exported (through the CLI) into an archive."""
    root = tmp_path_factory.mktemp("archive")
    (root / "arc.toml").write_text(STUDY)
    uri = empty_store(root / "a")
    for cfg in load_study(root / "arc.toml").cells():
        assert train(cfg, uri, progress=False).status == "finished"
    rep.build("arc", games=GAMES, tracking_uri=uri, gifs=False, progress=lambda s: None)
    out = run_cli(["export", str(root / "arc.toml"), str(root / "archive")], uri)
    assert out.exit_code == 0, out.output
    assert "exported 2 finished run(s)" in out.stdout
    return root, uri, root / "archive"


def test_archive_holds_runs_games_and_models_but_no_checkpoints(source):
    root, uri, archive = source
    manifest = json.loads((archive / "manifest.json").read_text())
    assert manifest["format"] == "pongexp-archive" and manifest["study"] == "arc"
    assert len(manifest["runs"]) == 2
    files = {
        str(p.relative_to(archive / "runs" / manifest["runs"][0]))
        for p in (archive / "runs" / manifest["runs"][0]).rglob("*")
        if p.is_file()
    }
    assert files == {
        "run.json",
        "metrics.json",
        f"eval/test_rewards-G{GAMES}-S0.json",
        "model/MLmodel",
        "model/policy.json",
        "model/weights.pt",
    }  # no checkpoint, no replay, no report run
    before = {p: p.read_bytes() for p in archive.rglob("*") if p.is_file()}
    assert export_study("arc", archive, uri, progress=lambda s: None) == 2  # idempotent
    assert {p: p.read_bytes() for p in archive.rglob("*") if p.is_file()} == before


def test_import_into_an_empty_store_recreates_runs_and_models(source, tmp_path, empty_store):
    root, uri_a, archive = source
    uri_b = empty_store(tmp_path / "b")
    out = run_cli(["import", str(archive)], uri_b)
    assert out.exit_code == 0, out.output
    assert out.stdout.count("imported as run") == 2 and "imported 2 run(s)" in out.stdout
    a, b = MlflowClient(uri_a, uri_a), MlflowClient(uri_b, uri_b)
    old, new = runs_of(uri_a), runs_of(uri_b)
    assert set(old) == set(new) == {"dqn-none-s0", "sarsa-none-s0"}
    for name, src in old.items():
        dst = new[name]
        assert dst.info.status == "FINISHED"
        assert (dst.info.start_time, dst.info.end_time) == (src.info.start_time, src.info.end_time)
        assert dst.data.params == src.data.params
        assert dst.data.tags == {**src.data.tags, IMPORTED_FROM: src.info.run_id}
        assert history(b, dst.info.run_id) == history(a, src.info.run_id)
        assert [x.path for x in b.list_artifacts(dst.info.run_id)] == ["eval"]  # no checkpoints
        v_src, v_dst = version_of(a, src.info.run_id), version_of(b, dst.info.run_id)
        assert v_dst.name == v_src.name
        assert v_dst.tags == {
            **v_src.tags,
            "pongexp.run_id": dst.info.run_id,
            IMPORTED_FROM: src.info.run_id,
        }
        # pongexp evaluate models:/NAME/VERSION loads the same net from the new store
        p_src = load_policy(f"models:/{v_src.name}/{v_src.version}", uri_a)
        p_dst = load_policy(f"models:/{v_dst.name}/{v_dst.version}", uri_b)
        for t_src, t_dst in zip(
            p_src.module.state_dict().values(), p_dst.module.state_dict().values(), strict=True
        ):
            assert torch.equal(t_src, t_dst)
    # the imported store exports the very same archive
    export_study("arc", tmp_path / "again", uri_b, progress=lambda s: None)
    assert_same_tree(archive, tmp_path / "again")
    # importing twice adds nothing
    lines = []
    assert import_archive(archive, uri_b, progress=lines.append) == (0, 2)
    assert all("skipped, already imported" in line for line in lines)
    assert set(runs_of(uri_b)) == set(new) and len(b.search_model_versions()) == 2
    # nor does importing into the store it came from
    assert import_archive(archive, uri_a, progress=lines.append) == (0, 2)
    assert {r.info.run_id for r in runs_of(uri_a).values()} == {r.info.run_id for r in old.values()}


@pytest.mark.parametrize("archived", ["today", "before python_function"])
def test_imported_models_load_through_mlflow_pyfunc(
    source, tmp_path, empty_store, monkeypatch, archived
):
    """An imported model is a python_function model that predicts what load_policy plays,
    also one archived before that flavor (its MLmodel is written anew at import)."""
    import mlflow.pyfunc
    import yaml

    _, _, archive = source
    if archived != "today":
        archive = shutil.copytree(archive, tmp_path / "old")
        for mlmodel in archive.glob("runs/*/model/MLmodel"):
            spec = yaml.safe_load(mlmodel.read_text())
            spec["flavors"] = {"pongexp": spec["flavors"]["pongexp"]}
            for key in ("signature", "saved_input_example_info"):
                spec.pop(key, None)
            mlmodel.write_text(yaml.safe_dump(spec))
    uri = empty_store(tmp_path / "b")
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)  # for MLflow's own load_model
    assert import_archive(archive, uri, progress=lambda s: None) == (2, 0)
    obs = torch.randint(0, 256, (3, 4, 80, 64), dtype=torch.uint8)
    for version in MlflowClient(uri, uri).search_model_versions():
        model_uri = f"models:/{version.name}/{version.version}"
        zeros = torch.zeros(1, 3, 256)
        with torch.no_grad():
            q, _, _ = load_policy(model_uri, uri).module(obs, zeros, zeros)
        model = mlflow.pyfunc.load_model(model_uri)
        got = model.predict({"obs": obs.numpy()})
        assert got["action"].tolist() == q.argmax(1).tolist()
        assert model.input_example["obs"].shape == (1, 4, 80, 64)


def assert_same_tree(left: Path, right: Path) -> None:
    cmp = filecmp.dircmp(left, right)
    stack = [cmp]
    while stack:
        c = stack.pop()
        assert not (c.left_only or c.right_only or c.diff_files or c.funny_files), c.report()
        _, mismatch, errors = filecmp.cmpfiles(c.left, c.right, c.common_files, shallow=False)
        assert not mismatch and not errors, (c.left, mismatch, errors)
        stack.extend(c.subdirs.values())


def test_grid_train_and_report_use_the_imported_runs(source, tmp_path, monkeypatch, empty_store):
    root, _, archive = source
    uri = empty_store(tmp_path / "b")
    import_archive(archive, uri, progress=lambda s: None)
    before = {name: r.info.run_id for name, r in runs_of(uri).items()}
    study = str(root / "arc.toml")
    storage = f"journal:{tmp_path / 'optuna.journal'}"
    out = run_cli(["grid", study, "--storage", storage], uri)
    assert out.exit_code == 0, out.output
    assert "all 2 cells are done; nothing to do" in out.stdout, out.output  # no worker started

    def no_training(*args, **kwargs):
        raise AssertionError("a cell was trained")

    monkeypatch.setattr("pongexp.agent.trainer.Trainer.run", no_training)
    out = run_cli(["train", "--study", study, "--algorithm", "sarsa", "-q"], uri)
    assert out.exit_code == 0 and "nothing to do" in out.stdout, out.output
    after = runs_of(uri)
    assert {name: r.info.run_id for name, r in after.items()} == before  # no run trained
    client = MlflowClient(uri, uri)
    assert all(
        [x.path for x in client.list_artifacts(r.info.run_id)] == ["eval"] for r in after.values()
    )  # no checkpoint was written either

    def no_games(*args, **kwargs):
        raise AssertionError("the report played a game")

    monkeypatch.setattr("pongexp.report.games.evaluate_model", no_games)
    r = rep.build("arc", games=GAMES, tracking_uri=uri, gifs=False, progress=lambda s: None)
    assert len(r.models) == 2 and all(m.eval_seconds is None for m in r.models)
    assert all(len(m.rewards) == GAMES for m in r.models)
    assert len(r.table1) == 2 and (r.table1["steps"] > 0).all()


def test_report_no_play_refuses_uncached_games_in_one_line_and_writes_nothing(
    source, tmp_path, empty_store
):
    root, _, archive = source
    uri = empty_store(tmp_path / "b")
    import_archive(archive, uri, progress=lambda s: None)
    out_dir = tmp_path / "rep"
    study = str(root / "arc.toml")
    for extra, needle in (
        (["--games", str(GAMES + 1)], f"no cached {GAMES + 1} test games of seed 0"),
        (["--games", str(GAMES), "--replay"], "--no-play plays none"),
    ):
        out = run_cli(["report", study, "--no-play", "--out", str(out_dir), *extra], uri)
        lines = out.stderr.strip().splitlines()
        assert out.exit_code == 2 and len(lines) == 1 and needle in lines[0], out.output
        assert not out_dir.exists()
    # (with the games cached it plays none and writes the report: the reproduce test below)


def test_reproduce_rebuilds_a_published_report_and_names_each_file_that_differs(
    source, tmp_path, empty_store, monkeypatch
):
    # results/NAME as a study publishes it: the report, and beside it the archive it came from
    from typer.testing import CliRunner

    from pongexp.cli import app

    root, _, archive = source
    uri = empty_store(tmp_path / "p")
    import_archive(archive, uri, progress=lambda s: None)
    published = tmp_path / "results" / "arc"
    study = str(root / "arc.toml")
    out = run_cli(
        ["report", study, "--games", str(GAMES), "--no-gif", "--out", str(published)], uri
    )
    assert out.exit_code == 0, out.output
    shutil.copytree(archive, published / "archive")
    files = [p for p in published.iterdir() if p.is_file()]

    def no_games(*args, **kwargs):
        raise AssertionError("a test game was played")

    monkeypatch.setattr("pongexp.report.games.evaluate_model", no_games)
    monkeypatch.chdir(tmp_path)  # results/arc by default, its archive beside it

    def reproduce():
        return CliRunner().invoke(app, ["reproduce", study, "--games", str(GAMES)])

    ok = reproduce()
    assert ok.exit_code == 0, ok.output
    assert "2 games cached" in ok.stdout  # what it does, line by line, then the verdict
    verdict = f"results/arc: {len(files)} files rebuilt byte for byte from results/arc/archive"
    assert ok.stdout.splitlines()[-1] == verdict, ok.stdout
    # a published table edited, a figure gone and a stray file: each named, and status 1
    table = published / "per_model.csv"
    table.write_text(table.read_text() + "\n")
    (published / "fig_runs.png").unlink()
    (published / "old.csv").write_text("x\n")
    bad = reproduce()
    assert bad.exit_code == 1 and "byte for byte" not in bad.stdout, bad.output
    assert bad.stderr.splitlines() == [
        "results/arc/old.csv: published, not rebuilt",
        "results/arc/fig_runs.png: rebuilt, not published",
        "results/arc/per_model.csv: differs",
        "results/arc: 3 file(s) not as rebuilt from results/arc/archive",
    ]
    missing = CliRunner().invoke(app, ["reproduce", study, "--results", str(tmp_path / "none")])
    assert missing.exit_code == 2 and "is not a folder" in missing.stderr, missing.output


def test_grid_queues_only_the_cells_the_archive_lacks(source, tmp_path, empty_store):
    from pongexp.campaign import grid

    root, _, archive = source
    part = tmp_path / "part"
    shutil.copytree(archive, part)
    manifest = json.loads((part / "manifest.json").read_text())
    manifest["runs"] = [name for name in manifest["runs"] if name.startswith("dqn-")]
    (part / "manifest.json").write_text(json.dumps(manifest))
    uri = empty_store(tmp_path / "b")
    assert import_archive(part, uri, progress=lambda s: None) == (1, 0)
    storage = f"journal:{tmp_path / 'optuna.journal'}"
    cell_queue, queued, _ = grid.prepare(load_study(root / "arc.toml"), storage, uri)
    text, count = grid.status_table(cell_queue)
    assert queued == 1 and count["done"] == 1 and count["waiting"] == 1, text
    (waiting,) = [c for c in grid.workqueue.cell_states(cell_queue) if c.state == "waiting"]
    assert waiting.name == "sarsa-none-s0"


# --- a hostile archive: one line, nothing written ---------------------------------------------
def _run_dir(archive: Path) -> Path:
    return next(p for p in sorted((archive / "runs").iterdir()) if p.name.startswith("dqn"))


def _edit_run(archive: Path, **changes) -> None:
    path = _run_dir(archive) / "run.json"
    path.write_text(json.dumps({**json.loads(path.read_text()), **changes}))


def dotdot_artifact(archive: Path, tmp: Path) -> str:
    _edit_run(archive, artifacts=["eval/../../../manifest.json"])
    return "leaves its folder"


def absolute_artifact(archive: Path, tmp: Path) -> str:
    _edit_run(archive, artifacts=["/etc/hostname"])
    return "is absolute"


def dotdot_run_folder(archive: Path, tmp: Path) -> str:
    manifest = json.loads((archive / "manifest.json").read_text())
    (archive / "manifest.json").write_text(json.dumps({**manifest, "runs": ["../../a"]}))
    return "is not a plain name"


def symlinked_game(archive: Path, tmp: Path) -> str:
    (secret := tmp / "secret.json").write_text('{"rewards": [21]}')
    game = next((_run_dir(archive) / "eval").iterdir())
    game.unlink()
    game.symlink_to(secret)
    return "is a symlink"


def oversized_run_json(archive: Path, tmp: Path) -> str:
    path = _run_dir(archive) / "run.json"
    path.write_text(path.read_text() + " " * (1 << 20))
    return "run.json is too large"


def malformed_manifest(archive: Path, tmp: Path) -> str:
    (archive / "manifest.json").write_text('{"format": "pongexp-archive", ')
    return "manifest.json is not valid JSON"


def bad_metric_record(archive: Path, tmp: Path) -> str:
    (_run_dir(archive) / "metrics.json").write_text('{"loss": [[0, 1, "x"]]}')
    return "[step, timestamp, value]"


def newer_format(archive: Path, tmp: Path) -> str:
    manifest = json.loads((archive / "manifest.json").read_text())
    (archive / "manifest.json").write_text(json.dumps({**manifest, "format_version": 2}))
    return "format version 2 is not 1"


def pickled_weights(archive: Path, tmp: Path) -> str:
    model = _run_dir(archive) / "model"
    hostile_pickle(model / "weights.pt", tmp / "PWNED")
    policy = json.loads((model / "policy.json").read_text())
    policy["weights_sha256"] = hashlib.sha256((model / "weights.pt").read_bytes()).hexdigest()
    (model / "policy.json").write_text(json.dumps(policy))
    return "is not a state_dict of tensors"


def killed_run(archive: Path, tmp: Path) -> str:
    _edit_run(archive, status="KILLED")  # stopped by hand: not a pruned tuning trial
    return "is not FINISHED"


def orphan_trial(archive: Path, tmp: Path) -> str:
    run = json.loads((_run_dir(archive) / "run.json").read_text())
    _edit_run(archive, tags={**run["tags"], "mlflow.parentRunId": "0" * 32})
    return "is not in the archive"


def _edit_json(path: Path, edit) -> None:
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data))


def _metric_key(name: str):
    def metric_key_mlflow_refuses(archive: Path, tmp: Path) -> str:
        _edit_json(_run_dir(archive) / "metrics.json", lambda m: m.update({name: [[0, 1, 2.0]]}))
        return f"metric {name!r} is not a name"

    return metric_key_mlflow_refuses


def foreign_loader(archive: Path, tmp: Path) -> str:
    set_pyfunc_flavor(_run_dir(archive) / "model", {"loader_module": "evil_loader"})
    return "names the loader module 'evil_loader'"


def pickled_python_model(archive: Path, tmp: Path) -> str:
    conf = {"loader_module": "mlflow.pyfunc.model", "python_model": "python_model.pkl"}
    set_pyfunc_flavor(_run_dir(archive) / "model", conf)
    return "carries a pickled python_model"


def _param_key(name: str):
    def param_key_mlflow_refuses(archive: Path, tmp: Path) -> str:
        _edit_json(_run_dir(archive) / "run.json", lambda r: r["params"].update({name: "1"}))
        return f"key {name!r} is not a valid name"

    return param_key_mlflow_refuses


def step_past_int64(archive: Path, tmp: Path) -> str:
    _edit_json(_run_dir(archive) / "metrics.json", lambda m: m.update({"loss": [[2**63, 1, 0.5]]}))
    return "[step, timestamp, value]"


def timestamp_past_int64(archive: Path, tmp: Path) -> str:
    _edit_json(_run_dir(archive) / "metrics.json", lambda m: m.update({"loss": [[0, 2**64, 0.5]]}))
    return "[step, timestamp, value]"


def run_name_tag_differs(archive: Path, tmp: Path) -> str:
    _edit_json(_run_dir(archive) / "run.json", lambda r: r["tags"].update({"mlflow.runName": "x"}))
    return "tag mlflow.runName is not its run_name"


def model_seed_not_a_number(archive: Path, tmp: Path) -> str:
    _edit_json(
        _run_dir(archive) / "run.json", lambda r: r["model"]["tags"].update({"pongexp.seed": "abc"})
    )
    return "model tags: pongexp.seed 'abc' is not a seed"


def model_of_another_study(archive: Path, tmp: Path) -> str:
    _edit_json(
        _run_dir(archive) / "run.json",
        lambda r: r["model"]["tags"].update({"pongexp.study": "other"}),
    )
    return "model tags: pongexp.study 'other' is not 'arc'"


def _games(rewards):
    def cached_games_that_no_game_gives(archive: Path, tmp: Path) -> str:
        game = next((_run_dir(archive) / "eval").iterdir())
        count = int(game.name.split("-G")[1].split("-")[0])
        data = json.loads(game.read_text())
        data["rewards"] = rewards(count)
        game.write_text(json.dumps(data).replace("Infinity", "1e999"))
        return "reward" if len(data["rewards"]) == count else f"list of {count} rewards"

    return cached_games_that_no_game_gives


def _actions(edit, needle: str):
    def cached_action_statistics_that_do_not_add_up(archive: Path, tmp: Path) -> str:
        game = next((_run_dir(archive) / "eval").iterdir())
        game.write_text(json.dumps(edit(json.loads(game.read_text()))))
        return needle

    return cached_action_statistics_that_do_not_add_up


@pytest.mark.parametrize(
    "spoil",
    [
        dotdot_artifact,
        absolute_artifact,
        dotdot_run_folder,
        symlinked_game,
        oversized_run_json,
        malformed_manifest,
        bad_metric_record,
        newer_format,
        pickled_weights,
        foreign_loader,
        pickled_python_model,
        killed_run,
        orphan_trial,
        # what MLflow or the report would refuse later: once a traceback after the store
        # was opened, a report traceback, a model counted in another study, 50 games as 1
        _metric_key("a//b"),
        _metric_key("/abc"),
        _metric_key("./abc"),
        _param_key("a//b"),
        step_past_int64,
        timestamp_past_int64,
        run_name_tag_differs,
        model_seed_not_a_number,
        model_of_another_study,
        _games(lambda n: []),
        _games(lambda n: [0.0] * (n + 1)),
        _games(lambda n: [float("nan")] * n),
        _games(lambda n: [float("inf")] * n),
        _games(lambda n: [22.0] * n),
        _actions(lambda d: d | {"action_steps": d["action_steps"][1:]}, "games each"),
        _actions(lambda d: d | {"action_counts": [[1] * 19] * len(d["rewards"])}, "add up"),
        _actions(lambda d: d | {"action_changes": d["action_steps"]}, "add up"),
        _actions(lambda d: {k: v for k, v in d.items() if k != "action_counts"}, "games each"),
    ],
)
def test_hostile_archive_is_one_line_and_writes_nothing(source, tmp_path, spoil):
    _, _, archive = source
    bad = tmp_path / "bad"
    shutil.copytree(archive, bad)
    needle = spoil(bad, tmp_path)
    with pytest.raises(ArchiveError) as refused:
        import_archive(bad, new_store(tmp_path / "b"), progress=lambda s: None)
    assert needle in str(refused.value) and "\n" not in str(refused.value), str(refused.value)
    assert not (tmp_path / "b" / "mlflow.db").exists()  # checked before the store is opened
    assert not (tmp_path / "PWNED").exists()


def test_hostile_archive_at_the_command_line_is_one_line_and_status_2(source, tmp_path):
    _, _, archive = source
    bad = tmp_path / "bad"
    shutil.copytree(archive, bad)
    needle = dotdot_artifact(bad, tmp_path)
    out = run_cli(["import", str(bad)], new_store(tmp_path / "b"))
    assert out.exit_code == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and needle in lines[0], out.output
    assert not out.stdout and not (tmp_path / "b" / "mlflow.db").exists()


def test_export_into_an_archive_of_another_study_is_refused(source, tmp_path):
    _, uri, archive = source
    copy = tmp_path / "copy"
    shutil.copytree(archive, copy)
    with pytest.raises(ArchiveError, match="holds study 'arc', not 'other'"):
        export_study("other", copy, uri, progress=lambda s: None)
    assert_same_tree(archive, copy)


@pytest.mark.parametrize("name", ["x/../../victim", "x y?"])
def test_a_run_renamed_to_no_plain_folder_name_is_refused_before_export_writes(
    source, tmp_path, name
):
    # run names are editable in the UI: one with /../ once had export delete a folder outside
    # the archive and write there; one with other characters made an archive import refuses
    root, _, _ = source
    shutil.copytree(root / "a", tmp_path / "a")
    uri = f"sqlite:///{tmp_path / 'a' / 'mlflow.db'}"
    client = MlflowClient(uri, uri)
    client.update_run(next(iter(runs_of(uri).values())).info.run_id, name=name)
    victim = tmp_path / "victim-" / "kept.txt"
    victim.parent.mkdir()
    victim.write_text("mine")
    with pytest.raises(ArchiveError, match=r"is not a plain name|leaves runs/") as e:
        export_study("arc", tmp_path / "archive", uri, progress=lambda s: None)
    assert "\n" not in str(e.value) and "named" in str(e.value)
    assert victim.read_text() == "mine" and not (tmp_path / "archive" / "runs").exists()


def test_damaged_cached_games_in_the_store_are_refused_before_export_writes_them(source, tmp_path):
    # once copied as they were, into an archive that import then refused
    _, _, archive = source
    uri = new_store(tmp_path / "b")
    import_archive(archive, uri, progress=lambda s: None)
    first = min(runs_of(uri).values(), key=lambda r: r.info.run_name)  # the first exported
    root = Path(first.info.artifact_uri.removeprefix("file://"))
    cache = root / "eval" / f"test_rewards-G{GAMES}-S0.json"
    data = json.loads(cache.read_text())
    cache.write_text(json.dumps(data | {"action_counts": data["action_counts"][1:]}))
    with pytest.raises(ArchiveError) as refused:
        export_study("arc", tmp_path / "out", uri, progress=lambda s: None)
    msg = str(refused.value)
    assert first.info.run_id in msg and "action statistics are not" in msg and "\n" not in msg
    assert "0 of 2 run(s) were written" in msg
    assert not (tmp_path / "out").exists()


def test_export_onto_a_full_disk_is_one_line_and_leaves_nothing(source, small_disk):
    # once a traceback and an empty runs/ left behind
    _, uri, _ = source
    small_disk.fill()
    with pytest.raises(ArchiveError, match=r"cannot be written: No space left") as e:
        export_study("arc", small_disk.path / "archive", uri, progress=lambda s: None)
    assert "\n" not in str(e.value)
    assert sorted(p.name for p in small_disk.path.iterdir()) == ["filler"]  # nothing left


def test_refused_import_leaves_a_store_as_it_was(source, tmp_path, empty_store):
    _, _, archive = source
    uri = empty_store(tmp_path / "b")
    import_archive(archive, uri, progress=lambda s: None)
    db = tmp_path / "b" / "mlflow.db"
    files = {p: p.read_bytes() for p in (tmp_path / "b").rglob("*") if p.is_file()}
    bad = tmp_path / "bad"
    shutil.copytree(archive, bad)
    dotdot_artifact(bad, tmp_path)
    with pytest.raises(ArchiveError, match="leaves its folder"):
        import_archive(bad, uri, progress=lambda s: None)
    assert {p: p.read_bytes() for p in (tmp_path / "b").rglob("*") if p.is_file()} == files
    assert db.exists()


def test_make_archive_writes_a_new_studys_archive_where_no_folder_was(source, tmp_path):
    # the first `make archive` of a study: results/NAME/ does not exist yet
    root, uri, archive = source
    venv = Path(sys.executable).parent.parent
    if not (venv / ".done").exists():
        pytest.skip("not run from the Makefile's virtual environment")
    target = tmp_path / "results" / "arc" / "archive"
    make = ["make", "-s", "-C", str(REPO), "archive", f"VENV={venv}"]
    make += [f"STUDY={root / 'arc.toml'}", f"ARCHIVE={target}", f"TRACKING_URI={uri}"]
    out = subprocess.run(make, capture_output=True, text=True, timeout=600, check=False)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "exported 2 finished run(s)" in out.stdout
    manifest = json.loads((target / "manifest.json").read_text())
    assert manifest["runs"] == json.loads((archive / "manifest.json").read_text())["runs"]


def test_make_grid_imports_the_study_archive_first_and_trains_nothing(
    source, tmp_path, empty_store
):
    root, _, archive = source
    venv = Path(sys.executable).parent.parent
    if not (venv / ".done").exists():
        pytest.skip("not run from the Makefile's virtual environment")
    uri = empty_store(tmp_path / "m")
    make = [
        "make",
        "-s",
        "-C",
        str(REPO),
        "grid",
        f"VENV={venv}",
        f"STUDY={root / 'arc.toml'}",
        f"ARCHIVE={archive}",
        f"TRACKING_URI={uri}",
        f"STORAGE=journal:{tmp_path / 'optuna.journal'}",
    ]
    out = subprocess.run(make, capture_output=True, text=True, timeout=600, check=False)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "imported 2 run(s)" in out.stdout and "all 2 cells are done" in out.stdout, out.stdout
    assert set(runs_of(uri)) == {"dqn-none-s0", "sarsa-none-s0"}
