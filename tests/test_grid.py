"""Grids on real stores: two local workers, a kill -9, a second run; local and PostgreSQL."""

from __future__ import annotations

import os
import signal
import subprocess
import threading
import time

import optuna
import pytest
from backends import (
    SERVER_CONNECTIONS,
    database,
    held_connections,
    mlflow_schema,
    mlflow_server,
    stores,
    total,
)
from conftest import REPO, pongexp_cmd
from mlflow.tracking import MlflowClient
from optuna.trial import TrialState

from pongexp.campaign.storage import CONNECTIONS_PER_PROCESS, StorageError, open_storage
from pongexp.campaign.workers import usable_cores, worker_threads

pytestmark = pytest.mark.slow

STUDY = """
[study]
name = "tiny"
[run]
episodes = {episodes}
total_steps = 0
max_episode_frames = {frames}
num_envs = 1
learning_starts = 100
train_every = 16
batch_size = 16
seq_len = 4
burn_in = 2
checkpoint_every = 1
precision = "fp32"
[grid]
algorithm = {algorithms}
memory = {memories}
seed = [0]
"""


def write_study(
    tmp_path, episodes=1, algorithms='["dqn", "sarsa"]', memories='["none", "lstm"]', frames=1000
):
    """A tiny grid of one seed; its episodes cut at ``frames`` (1000: 250 agent steps)."""
    p = tmp_path / "tiny.toml"
    text = STUDY.format(episodes=episodes, algorithms=algorithms, memories=memories, frames=frames)
    p.write_text(text)
    return p


def grid_cmd(study, s, workers=2):
    return [
        *pongexp_cmd(),
        "grid",
        str(study),
        "--workers",
        str(workers),
        "--storage",
        s.storage,
        "--tracking-uri",
        s.tracking_uri,
    ]


def env():
    return {**os.environ, "OMP_NUM_THREADS": "1"}


def trials(s):
    # read only: a polling reader that created the tables itself raced the grid doing so (on
    # PostgreSQL a busy machine failed the test with "An exception is raised during the commit")
    try:
        study = optuna.load_study(
            study_name="tiny:grid", storage=open_storage(s.storage, read_only=True)
        )
    except (KeyError, StorageError):  # not created yet (study, tables or journal file)
        return []
    return [t for t in study.get_trials() if "cell" in t.user_attrs]


def runs(s):
    c = MlflowClient(s.tracking_uri, s.tracking_uri)
    exp = c.get_experiment_by_name("tiny")
    return c, c.search_runs([exp.experiment_id])


@pytest.fixture(params=["local", pytest.param("postgres", marks=pytest.mark.postgres)])
def backend(request, tmp_path):
    with stores(request.param, tmp_path) as s:
        yield s


def each_cell_ran_exactly_once(s, stdout: str, workers: int) -> None:
    """The grid's 4 cells are 4 FINISHED runs, one registered version each, and 4 COMPLETE
    trials that name them; each of ``workers`` workers on its share of the cores."""
    c, rs = runs(s)
    assert len(rs) == 4 and all(r.info.status == "FINISHED" for r in rs)
    assert len({r.data.tags["pongexp.cell"] for r in rs}) == 4
    threads = str(max(1, usable_cores() // workers))  # 2 workers on 2 cores: 1 thread each
    assert {r.data.tags["pongexp.torch_threads"] for r in rs} == {threads}
    assert f"starting {workers} worker(s) of {threads} torch thread(s)\n" in stdout
    ts = trials(s)
    assert len(ts) == 4 and all(t.state == TrialState.COMPLETE for t in ts)
    assert {t.user_attrs["run_id"] for t in ts} == {r.info.run_id for r in rs}
    # the progress `grid --status` shows: each run's agent steps at its end
    steps = {r.info.run_id: int(r.data.metrics["total_steps"]) for r in rs}
    assert {t.user_attrs["run_id"]: t.user_attrs["progress"]["steps"] for t in ts} == steps
    for r in rs:
        name = f"pong-{r.data.tags['pongexp.algorithm']}-{r.data.tags['pongexp.memory']}"
        assert [v.run_id for v in c.search_model_versions(f"name = '{name}'")] == [r.info.run_id]


def test_two_workers_run_each_cell_exactly_once(tmp_path):
    # on PostgreSQL: the four workers' test below
    study = write_study(tmp_path)
    with stores("local", tmp_path) as s:
        out = subprocess.run(
            grid_cmd(study, s), cwd=tmp_path, env=env(), capture_output=True, text=True, timeout=600
        )
        assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
        each_cell_ran_exactly_once(s, out.stdout, workers=2)
        again = subprocess.run(
            grid_cmd(study, s), cwd=tmp_path, env=env(), capture_output=True, text=True, timeout=300
        )
        assert again.returncode == 0 and "nothing to do" in again.stdout
        assert len(runs(s)[1]) == 4 and len(trials(s)) == 4


def test_kill_9_of_a_worker_and_sigterm_to_the_grid_then_grid_again_finishes(backend, tmp_path):
    # a stretch of work ends badly: one worker is killed, then the grid (started in the
    # background, where Ctrl-C is ignored) gets `kill PID`; its other worker must end its
    # run KILLED, not train on without it; the same command then resumes both runs
    # whole games (~850 agent steps): time to see both runs logging before either ends
    study = write_study(tmp_path, episodes=3, memories='["none"]', frames=108_000)
    proc = subprocess.Popen(
        grid_cmd(study, backend),
        cwd=tmp_path,
        env=env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    started: dict[str, tuple[int, str]] = {}  # cell: (its worker's pid, its run), once logged
    t0 = time.time()
    while len(started) < 2 and time.time() - t0 < 300:
        assert proc.poll() is None, proc.stdout.read()[-3000:]
        running = {
            t.user_attrs["cell"]: int(t.user_attrs["pid"])
            for t in trials(backend)
            if t.state == TrialState.RUNNING and "pid" in t.user_attrs
        }
        if len(running) == 2 and _has_experiment(backend):
            c, rs = runs(backend)
            for r in rs:
                cell = r.data.tags["pongexp.cell"]
                if cell in running and c.get_metric_history(r.info.run_id, "episode_reward"):
                    started[cell] = (running[cell], r.info.run_id)
        time.sleep(1.0)  # each look reads both stores: CPU the workers need
    assert len(started) == 2, "the two workers reached no checkpoint"
    victim, other = sorted(started)
    os.kill(started[victim][0], signal.SIGKILL)
    proc.send_signal(signal.SIGTERM)  # the grid's process alone, not its group
    first = proc.communicate(timeout=120)[0]
    assert proc.returncode == 128 + signal.SIGTERM, first[-3000:]
    with pytest.raises(ProcessLookupError):
        os.kill(started[other][0], 0)  # gone with the grid
    c, rs = runs(backend)
    status = {r.data.tags["pongexp.cell"]: r.info.status for r in rs}
    assert status == {victim: "RUNNING", other: "KILLED"}  # a kill -9 ends nothing
    out = subprocess.run(
        grid_cmd(study, backend),
        cwd=tmp_path,
        env=env(),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    assert "re-queued 1 cell" in out.stdout  # the dead worker's; the stopped one queued again
    c, rs = runs(backend)
    assert len(rs) == 2 and all(r.info.status == "FINISHED" for r in rs)
    assert {r.data.tags["pongexp.cell"]: r.info.run_id for r in rs} == {
        cell: run_id for cell, (_, run_id) in started.items()
    }  # each resumed in its own run
    for _, run_id in started.values():
        steps = sorted(m.step for m in c.get_metric_history(run_id, "episode_reward"))
        assert steps == [0, 1, 2]
    for cell in started:
        states = [t.state for t in trials(backend) if t.user_attrs["cell"] == cell]
        assert states.count(TrialState.COMPLETE) == 1 and TrialState.FAIL in states


@pytest.mark.postgres
def test_four_workers_on_postgresql_run_each_cell_once_within_the_connection_bound(tmp_path):
    # every process of a grid holds at most CONNECTIONS_PER_PROCESS to the Optuna database,
    # and the mlflow server its pools; sampled from /proc while the grid runs
    study = write_study(tmp_path)
    workers = 4
    with stores("postgres", tmp_path) as s:
        proc = subprocess.Popen(
            grid_cmd(study, s, workers=workers),
            cwd=tmp_path,
            env=env(),
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        optuna: dict[str, int] = {}
        server: dict[str, int] = {}
        t0 = time.time()
        while proc.poll() is None and time.time() - t0 < 600:
            optuna = max(optuna, held_connections(proc.pid), key=total)
            server = max(server, held_connections(s.server_pid), key=total)
            time.sleep(0.1)
        out = proc.communicate(timeout=60)[0]
        assert proc.returncode == 0, out[-3000:]
        each_cell_ran_exactly_once(s, out, workers=workers)
    print(
        f"grid of {workers} workers: peak {total(optuna)} Optuna connections "
        f"(bound {(workers + 1) * CONNECTIONS_PER_PROCESS}), {total(server)} MLflow "
        f"server connections (bound {SERVER_CONNECTIONS})"
    )
    assert 1 <= total(optuna) <= (workers + 1) * CONNECTIONS_PER_PROCESS, optuna
    assert 1 <= total(server) <= SERVER_CONNECTIONS, server


@pytest.mark.postgres
def test_an_mlflow_server_under_32_clients_stays_within_the_connection_bound(tmp_path):
    # 32 threads log metrics and read registered models at once, more than the server's pools
    # hold; its connections are sampled from /proc until every thread is done
    clients = 32
    with (
        database(mlflow_schema()) as backend,
        mlflow_server(backend, tmp_path / "artifacts") as server,
    ):
        url = server.url
        experiment = MlflowClient(url).create_experiment("load")
        errors: list[BaseException] = []

        def client(i: int) -> None:
            try:
                c = MlflowClient(url, url)
                run_id = c.create_run(experiment).info.run_id
                c.create_registered_model(f"m{i}")
                for step in range(15):
                    c.log_metric(run_id, "x", step, step=step)
                    c.get_registered_model(f"m{i}")
            except BaseException as e:  # noqa: BLE001 - reported by the main thread
                errors.append(e)

        threads = [threading.Thread(target=client, args=(i,)) for i in range(clients)]
        for t in threads:
            t.start()
        peak: dict[str, int] = {}
        while any(t.is_alive() for t in threads):
            peak = max(peak, held_connections(server.pid), key=total)
            time.sleep(0.05)
        for t in threads:
            t.join()
        history = MlflowClient(url).search_runs([experiment], max_results=clients)
    assert not errors, errors[0]
    bound = SERVER_CONNECTIONS
    print(f"mlflow server, {clients} clients: peak {total(peak)} connections (bound {bound})")
    assert len(history) == clients
    # the message says which process held how many at the peak
    assert 1 <= total(peak) <= bound, peak


def _has_experiment(s):
    c = MlflowClient(s.tracking_uri, s.tracking_uri)
    return c.get_experiment_by_name("tiny") is not None


def test_bad_storage_url_is_one_line_and_writes_nothing(tmp_path):
    study = write_study(tmp_path)
    for url in (
        "postgresql://nobody@127.0.0.1:1/none",
        f"journal:{tmp_path}/no/dir/x.journal",
        "redis-ish",
    ):
        out = subprocess.run(
            [
                *pongexp_cmd(),
                "grid",
                str(study),
                "--storage",
                url,
                "--tracking-uri",
                f"sqlite:///{tmp_path / 'mlflow.db'}",
            ],
            cwd=tmp_path,
            env=env(),
            capture_output=True,
            text=True,
            timeout=120,
        )
        lines = out.stderr.strip().splitlines()
        assert out.returncode != 0 and len(lines) == 1 and "storage" in lines[0], out.stderr
    assert not (tmp_path / "mlflow.db").exists() and not (tmp_path / "mlartifacts").exists()


@pytest.mark.parametrize(
    ("args", "environ", "workers"),
    [([], {}, None), ([], {"OMP_NUM_THREADS": "1"}, None), (["WORKERS=1"], {}, 1)],
)
def test_make_grid_starts_one_single_thread_worker_per_core(args, environ, workers):
    cores = usable_cores()
    outer = ("MAKEFLAGS", "MAKELEVEL", "MFLAGS")  # as from a shell, not from `make test`
    out = subprocess.run(
        ["make", "--no-print-directory", "-n", "grid", "STUDY=studies/demo.toml", *args],
        cwd=REPO,
        env={**{k: v for k, v in os.environ.items() if k not in outer}, **environ},
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    line = out.stdout.strip().splitlines()[-1]
    assert line.endswith(f"pongexp grid studies/demo.toml --workers {workers or cores}"), line
    assert worker_threads(workers or cores)[0] == (cores if workers == 1 else 1)


def test_stop_after_starts_no_cell_and_a_second_grid_finishes(tmp_path):
    study = write_study(tmp_path, algorithms='["dqn"]', memories='["none"]')
    with stores("local", tmp_path) as s:

        def grid_for(minutes: str) -> subprocess.CompletedProcess:
            cmd = [*grid_cmd(study, s), "--stop-after", minutes]
            return subprocess.run(
                cmd, cwd=tmp_path, env=env(), capture_output=True, text=True, timeout=300
            )

        out = grid_for("0")
        assert out.returncode == 1, out.stderr
        # one cell, so one of the 2 workers asked for, on every core
        cores = usable_cores()
        started = f"starting 1 worker(s) of {cores} torch thread(s) (1 cell(s) waiting; 2 asked"
        assert started in out.stdout, out.stdout
        assert out.stdout.count("--stop-after reached") == 2  # the worker: serve, then its exit
        assert "1 cell(s) not done" in out.stdout
        assert [t.state for t in trials(s)] == [TrialState.WAITING]  # queued, never started
        assert runs(s)[1] == []
        out = grid_for("60")
        assert out.returncode == 0, out.stderr
        assert "all 1 cells are done" in out.stdout and "--stop-after reached" not in out.stdout
        ((run,),) = [runs(s)[1]]
        assert run.info.status == "FINISHED" and run.data.tags["pongexp.torch_threads"] == str(
            cores
        )


def test_a_grid_that_changed_trains_its_new_cells_though_the_queue_holds_done_ones(tmp_path):
    """The done cells of an earlier grid in the same queue are not the study's own: a grid
    whose seed (or any [run] value) changed trains its new cells instead of saying all is done."""
    study = write_study(tmp_path, algorithms='["dqn"]', memories='["none"]')
    with stores("local", tmp_path) as s:

        def grid() -> subprocess.CompletedProcess:
            return subprocess.run(
                grid_cmd(study, s, workers=1),
                cwd=tmp_path,
                env=env(),
                capture_output=True,
                text=True,
                timeout=300,
            )

        assert grid().returncode == 0
        study.write_text(study.read_text().replace("seed = [0]", "seed = [1]"))
        out = grid()
        assert out.returncode == 0, out.stdout + out.stderr
        assert "0 of 1 cells done, 1 queued now" in out.stdout
        assert "all 1 cells are done" in out.stdout and "nothing to do" not in out.stdout
        finished = {r.data.params["seed"] for r in runs(s)[1] if r.info.status == "FINISHED"}
        assert finished == {"0", "1"}
