"""Bad input under ``ulimit -v 4000000`` (a 4 GB address space): the real ``heli`` command
(and a node) in a child process with RLIMIT_AS set, as a user's shell limit would.

Covers the scheduler addresses of ``heli sweep --scheduler`` (a service that is not dask, one
that never answers, ``inproc://``, a cluster without workers), config files or a node's
``--params-file`` that give a key twice, and a decompression bomb (a bag whose zstd chunk
expands 3 GiB past what it declares) in every command that reads a bag.  Each must end with exit 1 or 2, one line saying why,
no traceback; and a valid run must still work under the same limit (numba, numpy and the
project fit in it).
"""

from __future__ import annotations

import os
import resource
import subprocess
import sys
from pathlib import Path

import pytest

from test.bags import bomb_bag
from test.helpers import duplicated_key_config, loopback_server

ROOT = Path(__file__).resolve().parents[1]
REALTIME = ROOT / "config" / "realtime.yaml"
#: ``ulimit -v 4000000``: KiB.
AS_LIMIT_BYTES = 4_000_000 * 1024


def _limit() -> None:
    resource.setrlimit(resource.RLIMIT_AS, (AS_LIMIT_BYTES, AS_LIMIT_BYTES))


def _run(cmd: list[str], timeout: float = 300) -> subprocess.CompletedProcess:
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=ROOT, env=env, preexec_fn=_limit)


def heli(*args: str) -> subprocess.CompletedProcess:
    return _run([sys.executable, "-m", "heli_2dof.cli.main", *args])


def _sweep(out: Path, *extra: str) -> list[str]:
    return ["sweep", "--config", str(REALTIME), "--scenarios", "2", "--seed", "0", "--duration", "2", "--onset",
            "1,1.5", "--out", str(out), *extra]


def _refused(r: subprocess.CompletedProcess, code: int, needle: str) -> None:
    lines = r.stderr.strip().splitlines()
    assert r.returncode == code and "Traceback" not in r.stderr, (r.returncode, r.stderr[-3000:])
    assert len(lines) == 1 and needle in lines[0], r.stderr[-3000:]


@pytest.mark.slow
def test_a_valid_run_works_under_the_limit(tmp_path):
    r = heli("sim", "--config", str(REALTIME), "--mode", "sampled", "--duration", "0.5", "--bag", str(tmp_path / "b"))
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr[-3000:]
    assert (tmp_path / "b" / "metadata.yaml").is_file()


@pytest.mark.slow
@pytest.mark.parametrize("server", ["http", "silent"])
def test_scheduler_that_is_not_dask_under_the_limit(tmp_path, server):
    reply = b"HTTP/1.1 400 Bad Request\r\nContent-Length: 0\r\nConnection: close\r\n\r\n" if server == "http" else None
    with loopback_server(reply) as (port, accepted):
        r = heli(*_sweep(tmp_path / "out", "--scheduler", f"tcp://127.0.0.1:{port}", "--connect-timeout", "2"))
    assert accepted
    _refused(r, 2, "what answers is not a dask scheduler" if server == "http" else
             "cannot connect to a dask scheduler within 2 s")
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_inproc_scheduler_under_the_limit(tmp_path):
    _refused(heli(*_sweep(tmp_path / "out", "--scheduler", "inproc://x")), 2,
             "--scheduler: the transport inproc:// is not supported")


@pytest.mark.slow
def test_cluster_without_workers_under_the_limit(tmp_path):
    from distributed import LocalCluster

    with LocalCluster(n_workers=0, processes=False, host="127.0.0.1", dashboard_address=None,
                      protocol="tcp") as cluster:
        r = heli(*_sweep(tmp_path / "out", "--scheduler", cluster.scheduler_address, "--worker-timeout", "1"))
    lines = [ln for ln in r.stderr.strip().splitlines() if not ln.startswith("heli sweep (scenario-seconds)")]
    assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr[-3000:]
    assert len(lines) == 2 and "has no worker" in lines[0], lines  # said while waiting
    assert "no worker for 1 s (--worker-timeout)" in lines[1], lines


@pytest.mark.slow
@pytest.mark.parametrize("command", ["sim", "run", "sweep", "paper"])
def test_duplicate_keys_under_the_limit(tmp_path, command):
    path, key, first, second = duplicated_key_config(tmp_path, "section" if command in ("sim", "paper") else "key")
    out = tmp_path / "out"
    args = {"sim": ["sim", "--config", str(path), "--mode", "sampled", "--bag", str(out)],
            "run": ["run", "--config", str(path), "--lockstep", "--bag", str(out)],
            "sweep": _sweep(out)[:2] + [str(path)] + _sweep(out)[3:],
            "paper": ["paper", "--config", str(path), "--out", str(out)]}[command]
    _refused(heli(*args), 2, f"duplicate key {key!r} at {path}:{second} (first at {path}:{first})")
    assert not out.exists()


@pytest.mark.slow
def test_node_params_file_with_a_key_twice_under_the_limit(tmp_path):
    from heli_2dof.ros.launcher import node_command

    path, key, first, second = duplicated_key_config(tmp_path, "key")
    _refused(_run(node_command("plant_sim") + ["--ros-args", "--params-file", str(path)]), 2,
             f"duplicate key {key!r} at {path}:{second} (first at {path}:{first})")


@pytest.fixture(scope="module")
def bomb(tmp_path_factory) -> Path:

    return bomb_bag(tmp_path_factory.mktemp("bomb") / "bomb", 3 << 30)


@pytest.mark.slow
@pytest.mark.parametrize("command", [["bag", "info"], ["analyze"], ["replay"], ["bag", "recover"]],
                         ids=lambda c: " ".join(c))
def test_a_decompression_bomb_under_the_limit(bomb, tmp_path, command):
    """Expanded, the chunk alone would need 3 GiB (each command did expand it); refused at its
    declared size, each command ends as for any damaged chunk."""
    if command[-1] == "recover":
        r = heli(*command, str(bomb), "--out", str(tmp_path / "out"))
        assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr[-3000:]
        assert "chunk decompressed to more than" in r.stdout, r.stdout
        return
    r = heli(*command, str(bomb))
    r.stderr = "\n".join(line for line in r.stderr.splitlines() if "[replay]: replaying " not in line)
    _refused(r, 2, "chunk decompressed to more than")
