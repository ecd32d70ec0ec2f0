"""The daemon's decompositions on a Dask cluster (``[solver] scheduler``): a real
``distributed.LocalCluster`` of worker processes started here, a real daemon
process connected to it, and a scheduler address nothing answers on."""

from __future__ import annotations

import os
import socket
import tempfile
from collections.abc import Iterator
from pathlib import Path

import h5py
import pytest
from clihelp import mpitof as run_cli
from test_daemon import running_daemon, wait_for, wait_sweep, write_config

from mpitof.config import load_config
from mpitof.errors import ConfigError

distributed = pytest.importorskip("distributed")


def cluster_config(directory: Path, scheduler: str, *, timeout_s: float = 10.0, **options) -> Path:
    """A daemon config (``tests/test_daemon.py``'s) with ``[solver] scheduler``."""
    path = write_config(directory, solve=True, **options)
    text = path.read_text().replace(
        "[solver]\n", f'[solver]\nscheduler = "{scheduler}"\nscheduler_timeout_s = {timeout_s!r}\n', 1
    )
    path.write_text(text)
    return path


def closed_port() -> int:
    """A local TCP port nothing listens on (bound, then released)."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@pytest.fixture
def directory() -> Iterator[Path]:
    with tempfile.TemporaryDirectory(prefix="mpc-", dir="/tmp") as name:
        yield Path(name)


@pytest.mark.parametrize(
    "address", ["127.0.0.1:8786", "http://127.0.0.1:8786", "tcp://127.0.0.1", "tcp://host:0", "tcp://:8786"]
)
def test_a_scheduler_that_is_not_an_address_is_refused_in_one_line(tmp_path, address):
    path = tmp_path / "bad.toml"
    path.write_text(f'[solver]\nscheduler = "{address}"\n')
    with pytest.raises(ConfigError) as caught:
        load_config(path)
    message = str(caught.value)
    assert "\n" not in message and "scheduler" in message and "tcp://HOST:PORT" in message, message


def test_a_scheduler_address_is_taken_as_given(tmp_path):
    path = tmp_path / "good.toml"
    path.write_text('[solver]\nscheduler = "tls://cluster.lab:8786"\n')
    assert load_config(path).solver.scheduler == "tls://cluster.lab:8786"


@pytest.mark.slow  # a cluster of worker processes and a daemon: several seconds
def test_the_cluster_decomposes_a_submitted_sweep(directory):
    with distributed.LocalCluster(
        n_workers=1, threads_per_worker=1, processes=True, dashboard_address=":0", host="127.0.0.1"
    ) as cluster, distributed.Client(cluster) as client:
        cluster_pids = set(client.run(os.getpid).values())
        config = cluster_config(directory, cluster.scheduler_address)
        with running_daemon(directory, config=config) as daemon:
            with daemon.client() as api:
                job = api.submit({"output": "on-cluster.h5"})
                done = wait_sweep(api, job["id"])
                status = api.status()
            run = done["runs"][0]
            assert run["state"] == "complete" and run["solve"]["state"] == "done", run
            assert run["solve"]["summary"][0].startswith("decomposition:") and run["solve"]["time_s"] > 0
            assert status["solver"]["worker_pid"] is None  # no local worker process was started
            assert status["solver"]["done"] == 1
            (event,) = daemon.events("solve_done")
            assert event["scheduler"] == cluster.scheduler_address
            host, _, pid = event["worker"].rpartition(":")
            assert int(pid) in cluster_pids and int(pid) not in (daemon.proc.pid, os.getpid())
    with h5py.File(directory / "data" / "on-cluster.h5", "r") as h5:
        decomposition = h5["entry/decomposition"]
        assert decomposition["depth"].shape == (1, 120, 160)
        assert decomposition.attrs["fingerprint"]  # written by the batch task, not the local worker


def test_an_unreachable_scheduler_fails_the_solve_and_captures_go_on(directory):
    address = f"tcp://127.0.0.1:{closed_port()}"
    config = cluster_config(directory, address, timeout_s=0.5, frequencies="1:3")
    with running_daemon(directory, config=config) as daemon, daemon.client() as api:
        first = wait_sweep(api, api.submit({"output": "a.h5"})["id"])
        second = wait_sweep(api, api.submit({"output": "b.h5"})["id"])
        for job in (first, second):
            run = job["runs"][0]
            assert job["state"] == "done" and run["state"] == "complete", job
            assert run["solve"]["state"] == "failed"
            error = run["solve"]["error"]
            assert "\n" not in error and address in error and "did not answer" in error, error
        assert api.status()["solver"]["failed"] == 2
    for name in ("a.h5", "b.h5"):
        with h5py.File(directory / "data" / name, "r") as h5:
            assert h5["entry"].attrs["status"] == "complete" and "decomposition" not in h5["entry"]


@pytest.mark.slow  # a daemon stopped while it waits for a silent scheduler; the path above runs in the subset
def test_sigterm_stops_the_daemon_while_it_waits_for_a_silent_scheduler(directory):
    with socket.socket() as silent:  # accepts connections (the kernel's backlog) and never says a word
        silent.bind(("127.0.0.1", 0))
        silent.listen(8)
        address = f"tcp://127.0.0.1:{silent.getsockname()[1]}"
        config = cluster_config(directory, address, timeout_s=600.0, frequencies="1:3")
        with running_daemon(directory, config=config) as daemon:
            with daemon.client() as api:
                job = api.submit({"output": "a.h5"})
                wait_for(lambda: daemon.events("solve_started"), "the decomposition to start")
            code, _ = daemon.stop()
            assert code == 0, daemon.log()
            assert not daemon.events("stop_timeout"), daemon.log()
            assert daemon.events("solve_interrupted")[0]["job"] == job["id"]
    with h5py.File(directory / "data" / "a.h5", "r") as h5:
        assert h5["entry"].attrs["status"] == "complete"


def test_without_dask_the_daemon_says_so_in_one_line_at_start(directory):
    shadow = directory / "shadow"  # a ``distributed`` that cannot be imported, first on the path
    shadow.mkdir()
    (shadow / "distributed.py").write_text('raise ImportError("No module named distributed")\n')
    config = cluster_config(directory, "tcp://127.0.0.1:8786")
    proc = run_cli("daemon", "--config", str(config), cwd=directory, PYTHONPATH=str(shadow))
    assert proc.returncode == 7, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if not line.startswith("{")]  # the rest: JSON log lines
    assert lines == ["mpitof daemon needs distributed for [solver] scheduler, which is not installed: "
                     "pip install 'mpitof[cluster]'"], proc.stderr
