"""Real servers on loopback for the scale-out tests: a PostgreSQL server from Debian's package and a Dask cluster
(scheduler and two workers), each started by its fixture and stopped by pid; and the in-process reference run."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.fixtures.sessions import artifact_digests

SCENES = ("first", "second")
BIN = Path(sys.executable).parent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait_port(port: int, proc: subprocess.Popen[bytes], what: str, timeout_s: float = 60.0) -> None:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if proc.poll() is not None:
            raise RuntimeError(f"{what} exited with {proc.returncode} before listening on {port}")
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.2)
    raise TimeoutError(f"{what} did not listen on 127.0.0.1:{port} within {timeout_s} s")


def _stop(pid: int, sig: int = signal.SIGTERM, timeout_s: float = 30.0) -> None:
    """Signal ``pid`` and wait until it is gone (SIGKILL after ``timeout_s``)."""
    try:
        os.kill(pid, sig)
    except ProcessLookupError:
        return
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return
        try:
            os.waitpid(pid, os.WNOHANG)
        except ChildProcessError:
            pass
        time.sleep(0.1)
    os.kill(pid, signal.SIGKILL)


def _pg_bin() -> Path | None:
    found = sorted(Path("/usr/lib/postgresql").glob("*/bin/initdb"))
    return found[-1].parent if found else None


@pytest.fixture(scope="module")
def postgres_url() -> Iterator[str]:
    """A throwaway PostgreSQL server (initdb in a temp folder, loopback only, trust auth) and its database
    ``dagster``; the URL. Stopped by the postmaster's pid at the end. Root cannot run PostgreSQL: as root the
    server runs as the ``postgres`` user the Debian package creates."""
    pg = _pg_bin()
    if pg is None:
        pytest.skip("PostgreSQL server binaries not found under /usr/lib/postgresql (Debian package postgresql; "
                    "make setup installs it)")
    as_user: list[str] = []
    folder = Path(tempfile.mkdtemp(prefix="umi-pg-"))
    if os.geteuid() == 0:
        import pwd

        try:
            pw = pwd.getpwnam("postgres")
        except KeyError:
            pytest.skip("running as root and there is no postgres user to run the server as")
        os.chown(folder, pw.pw_uid, pw.pw_gid)
        as_user = ["runuser", "-u", "postgres", "--"]
    data, port = folder / "data", free_port()

    def run(*cmd: object) -> None:
        subprocess.run([*as_user, *map(str, cmd)], check=True, capture_output=True)

    run(pg / "initdb", "-D", data, "-U", "umi", "--auth=trust", "--no-sync")
    run(pg / "pg_ctl", "-D", data, "-l", folder / "server.log", "-w", "-o",
        f"-p {port} -k {folder} -c listen_addresses=127.0.0.1 -c fsync=off", "start")
    pid = int((data / "postmaster.pid").read_text().splitlines()[0])
    try:
        run(pg / "createdb", "-h", "127.0.0.1", "-p", port, "-U", "umi", "dagster")
        yield f"postgresql+psycopg2://umi@127.0.0.1:{port}/dagster"
    finally:
        _stop(pid, signal.SIGINT)  # PostgreSQL's fast shutdown
        shutil.rmtree(folder, ignore_errors=True)


@pytest.fixture(scope="module")
def dask_scheduler(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A Dask scheduler and two single-threaded workers on loopback (separate processes, as on two machines);
    the scheduler's address. Workers are not daemonic, so a stage's own process pool can start inside them."""
    port = free_port()
    logs = tmp_path_factory.mktemp("dask")
    env = {**os.environ, "DASK_DISTRIBUTED__WORKER__DAEMON": "False", "OMP_NUM_THREADS": "1"}
    procs: list[subprocess.Popen[bytes]] = []
    try:
        procs.append(subprocess.Popen([str(BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port", str(port),
                                       "--no-dashboard"], env=env, stdout=(logs / "scheduler.log").open("wb"),
                                      stderr=subprocess.STDOUT))
        _wait_port(port, procs[0], "dask scheduler")
        address = f"tcp://127.0.0.1:{port}"
        for i in range(2):
            procs.append(subprocess.Popen([str(BIN / "dask"), "worker", address, "--nthreads", "1", "--nworkers", "1",
                                           "--no-dashboard", "--name", f"w{i}"], env=env,
                                          stdout=(logs / f"worker{i}.log").open("wb"), stderr=subprocess.STDOUT))
        from distributed import Client

        with Client(address, timeout=60) as c:
            c.wait_for_workers(2, timeout=60)
        yield address
    finally:
        for p in reversed(procs):
            _stop(p.pid)


def scene_root(tmp: Path, session, scenes: tuple[str, ...] = SCENES) -> Path:
    """A data root holding ``scenes``, each a copy of ``session``'s scene folder."""
    root = tmp / "umi_data"
    for s in scenes:
        shutil.copytree(session.scene_dir, root / "sessions" / s)
    return root


def reference_run(root: Path, scenes: tuple[str, ...]) -> dict[str, dict[str, str]]:
    """Run ``scenes`` of ``root`` in process on a throwaway embedded SQLite instance, note the Parquet digests
    per scene (what every other way of running must reproduce byte for byte), then remove every output again
    (artifacts and catalog), so the way under test starts from the raw scenes at the same paths."""
    from dagster import DagsterInstance

    from pipelines.run import materialize_scene

    home = Path(tempfile.mkdtemp(prefix="umi-ref-home-"))
    (home / "dagster.yaml").write_text("telemetry:\n  enabled: false\n")
    try:
        with DagsterInstance.from_config(str(home)) as instance:
            for s in scenes:
                assert materialize_scene(s, instance, root=root).success
    finally:
        shutil.rmtree(home, ignore_errors=True)
    digests = {s: artifact_digests(root, s) for s in scenes}
    shutil.rmtree(root / "artifacts")
    (root / "catalog.duckdb").unlink()
    return digests
