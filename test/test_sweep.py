"""`heli sweep`: seeded scenarios, campaign outputs, worst-case bags, pool and Dask, acceptance.

Failure handling: an --out that cannot be created is refused before the campaign runs; the
summary is written before the worst-case re-runs, a failed re-run is reported and the others
go on; a chunk's unexpected exception is one line naming the chunk; the summary files are
UTF-8 in any locale; the progress line says how the campaign ended.

The acceptance tests run a small seeded campaign with config/realtime.yaml at
1 kHz and at 500 Hz and assert the issue's thresholds on it.
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from heli_2dof.analysis.metrics import AXES, load_run, metrics
from heli_2dof.campaign.engine import (
    BIAS_STEP_V,
    DELTA_RANGE,
    FAULT_KINDS,
    LOE_RHO,
    MULTISINE_AMPLITUDE_DEG,
    MULTISINE_FREQ_RAD_S,
    OMEGA_MAGNITUDE,
    CampaignSpec,
    _run_inline,
    _run_pool,
    check_scheduler,
    draw_scenario,
    error_text,
    run_campaign,
    scenario_config,
)
from heli_2dof.campaign.summary import csv_text, rows
from heli_2dof.cli.main import main
from heli_2dof.sim.config import apply_overrides, load_config
from heli_common.errors import HeliInputError, HeliRunError
from heli_2dof.sim.scenario import build_scenario
from heli_2dof.cli.sweep import _create_out
from heli_sim.plant import DEFAULT_PHYSICS_RATE_HZ, Plant, plant_from_config

from test.helpers import ISSUE_REF, loopback_server  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "config" / "paper.yaml"
REALTIME = ROOT / "config" / "realtime.yaml"
PAPER_SAMPLED = ["adaptive_controller.lambda=0.1", "plant_sim.physics_rate_hz=1000.0"]


def heli(*args, timeout=120, **kw):
    return subprocess.run([sys.executable, "-m", "heli_2dof.cli.main", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT, **kw)


@contextlib.contextmanager
def _nothing():
    yield


def base_cfg():
    return load_config(REALTIME) if REALTIME.is_file() else apply_overrides(load_config(PAPER), PAPER_SAMPLED)


# ----------------------------------------------------------------------------- scenarios
def test_scenarios_are_seeded_reproducible_and_in_range():
    spec = CampaignSpec(400, 7, 1000.0, 20.0).validated()
    draws = [draw_scenario(spec, i) for i in range(spec.scenarios)]
    assert draws[123] == draw_scenario(CampaignSpec(124, 7, 500.0, 10.0, onset_s=(3.0, 8.0)), 123)  # (seed, i) only
    assert draws[5] != draw_scenario(CampaignSpec(400, 8, 1000.0, 20.0), 5)
    omega = np.array([d.omega for d in draws])
    assert np.all((np.abs(omega) >= OMEGA_MAGNITUDE[0]) & (np.abs(omega) <= OMEGA_MAGNITUDE[1]))
    signs = {tuple(np.sign(o)) for o in omega}
    assert signs == {(1, 1), (1, -1), (-1, 1), (-1, -1)}  # each axis's sign is independent
    for arr in (np.array([d.delta_f for d in draws]), np.array([d.delta_g for d in draws])):
        assert np.all((arr >= DELTA_RANGE[0]) & (arr <= DELTA_RANGE[1])) and arr.std() > 0.1
    assert {d.fault for d in draws} == set(FAULT_KINDS) and {d.reference for d in draws} == {"sine", "multisine"}
    assert all(3.0 <= d.onset_s <= 8.0 for d in draws) and len({d.onset_s for d in draws}) == len(draws)
    for d in draws:
        p = d.fault_params
        if d.fault == "loe":
            assert all(LOE_RHO[0] <= r <= LOE_RHO[1] for r in p["rho"])
        elif d.fault == "bias_step":
            assert all(abs(b) <= BIAS_STEP_V for b in p["bias_v"])
        elif d.fault == "paper_bias":
            assert p["amplitude_v"] == [5.0, -5.0] and p["frequency_rad_s"] == 1.0
        elif d.fault == "stuck":
            assert len(p["actuators"]) == 1
        else:  # reversal: one actuator or both
            assert p["actuators"] in (["pitch"], ["yaw"], ["pitch", "yaw"])
        if d.reference == "multisine":
            r = d.reference_params
            assert all(MULTISINE_FREQ_RAD_S[0] <= w <= MULTISINE_FREQ_RAD_S[1] for w in r["frequencies_rad_s"])
            assert all(lo <= a <= hi for a, (lo, hi) in zip(r["amplitude_deg"], MULTISINE_AMPLITUDE_DEG))
    reversals = {tuple(d.fault_params["actuators"]) for d in draws if d.fault == "reversal"}
    assert reversals == {("pitch",), ("yaw",), ("pitch", "yaw")}
    # another fault list keeps the plants and references of the same (seed, index)
    only_loe = draw_scenario(CampaignSpec(400, 7, 1000.0, 20.0, faults=("loe",)), 9)
    assert (only_loe.omega, only_loe.delta_f, only_loe.reference_params) == (
        draws[9].omega, draws[9].delta_f, draws[9].reference_params)


def test_scenario_config_is_a_complete_valid_config():
    base = base_cfg()
    spec = CampaignSpec(50, 2, 500.0, 6.0, onset_s=(1.0, 3.0)).validated()
    for i in range(0, 50, 7):
        d = draw_scenario(spec, i)
        cfg = scenario_config(base, spec, d)
        scn = build_scenario(cfg, "adaptive", mode="sampled")
        assert scn.plant.uncertainty.omega.tolist() == list(d.omega)
        assert scn.plant.control_rate_hz == 500.0 and scn.duration_s == 6.0
        assert [f.name for f in scn.faults.faults] == [d.fault] and scn.faults.faults[0].start_s == d.onset_s
        yd, yd_dot, _ = scn.reference(0.0)
        assert np.allclose(yd, 0.0, atol=1e-15)  # every reference starts at X1(0) = 0
    assert base == base_cfg()  # the base config is not modified


# ----------------------------------------------------------------------------- CLI input
@pytest.mark.parametrize(("args", "needle"), [
    (["--scenarios", "0"], "--scenarios: expected an integer in [1,"),
    (["--scenarios", "x"], "--scenarios: invalid int value"),
    (["--seed", "-1"], "--seed: expected an integer in [0,"),
    (["--rate", "0"], "--rate: expected a positive number"),
    (["--duration", "-2"], "--duration: expected a positive number"),
    (["--controllers", "adaptive,pid"], "--controllers: expected a comma-separated list of adaptive, conventional, lqr, lqr_i, got 'pid'"),
    (["--controllers", "lqr,lqr"], "--controllers: each entry at most once"),
    (["--faults", "loe,meteor"], "--faults: expected a comma-separated list of paper_bias, loe, bias_step, stuck, reversal, got 'meteor'"),
    (["--references", "square"], "--references: expected a comma-separated list of sine, multisine, got 'square'"),
    (["--onset", "3"], "--onset: expected LO,HI"),
    (["--onset", "3,9"], "--onset: expected 0 <= LO <= HI < duration = 4 s"),
    (["--workers", "0"], "--workers: expected an integer in [1, "),
    (["--chunk", "0"], "--chunk: expected an integer in [1,"),
    (["--scheduler", "tcp://127.0.0.1"], "--scheduler: expected a scheduler address"),
    (["--scheduler", "tcp://127.0.0.1:1234", "--workers", "2"], "--workers: applies to local runs only"),
    (["--connect-timeout", "0"], "--connect-timeout: expected a positive number"),
    (["--set", "plant_sim.omgea=[1.0,1.0]"], "plant_sim: unknown key 'omgea'"),
    (["--set", "adaptive_controller.gamma=0"], "adaptive_controller.gamma: expected a positive number"),
    (["--config", "/nonexistent.yaml"], "no such file"),
])
def test_bad_input_exits_2_with_one_line_and_writes_nothing(tmp_path, capsys, args, needle):
    out = tmp_path / "out"
    base = ["sweep", "--config", str(REALTIME if REALTIME.is_file() else PAPER), "--scenarios", "2", "--seed", "0",
            "--duration", "4", "--onset", "1,2", "--out", str(out)]
    # later flags win in argparse, so the bad value replaces the valid one; in-process main()
    # (the real parser and handler; test_unreachable_... runs the command as a process)
    with pytest.raises(SystemExit) if args[0] in ("--scenarios",) and args[1] == "x" else _nothing():
        code = main([*base, *args])
        assert code == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and "Traceback" not in err, err
    assert not out.exists()


@pytest.mark.slow
def test_unreachable_scheduler_and_non_empty_out_are_bad_input(tmp_path):
    args = ["sweep", "--config", str(PAPER), "--set", "adaptive_controller.lambda=0.1", "--scenarios", "2",
            "--seed", "0", "--duration", "2", "--onset", "1,1.5"]
    r = heli(*args, "--out", str(tmp_path / "o1"), "--scheduler", "tcp://127.0.0.1:9",
             "--connect-timeout", "1")  # nothing listens on port 9
    assert r.returncode == 2 and "--scheduler tcp://127.0.0.1:9: cannot connect" in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    other = tmp_path / "o2"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    r = heli(*args, "--out", str(other))
    assert r.returncode == 2 and "--overwrite" in r.stderr
    r = heli(*args, "--out", str(other), "--overwrite")
    assert r.returncode == 2 and "did not write ('notes.txt')" in r.stderr
    assert (other / "notes.txt").read_text() == "mine"


@pytest.mark.parametrize(("address", "needle"), [
    ("inproc://x", "the transport inproc:// is not supported"),
    ("tls://127.0.0.1:8786", "the transport tls:// is not supported"),
    ("ucx://127.0.0.1:8786", "the transport ucx:// is not supported"),
    ("tcp://127.0.0.1", "expected a scheduler address tcp://HOST:PORT (port 1-65535)"),
    ("tcp://127.0.0.1:0", "(port 1-65535), got 'tcp://127.0.0.1:0'"),
    ("tcp://127.0.0.1:65536", "(port 1-65535)"),
    ("tcp://:8786", "'' is not a host name"),
    ("tcp://999.0.0.1:8786", "'999.0.0.1' is not an IPv4 address"),
    ("tcp://[::zz]:8786", "'[::zz]' is not an IPv6 address"),
    ("tcp://-sched.example:8786", "'-sched.example' is not a host name"),
    ("tcp://a..b:8786", "'a..b' is not a host name"),
    ("tcp://sched_1:8786", "'sched_1' is not a host name"),
    ("tcp://127.0.0.1:8786/path", "expected a scheduler address tcp://HOST:PORT"),
    ("x" * 5000, "expected a scheduler address tcp://HOST:PORT"),
])
def test_scheduler_address_is_tcp_host_port(address, needle):
    with pytest.raises(HeliInputError) as err:
        check_scheduler(address)
    assert needle in str(err.value) and "\n" not in str(err.value) and len(str(err.value)) < 200, str(err.value)


def test_valid_scheduler_addresses_are_normalised_to_tcp():
    assert check_scheduler("127.0.0.1:8786") == "tcp://127.0.0.1:8786"
    assert check_scheduler("tcp://[::1]:8786") == "tcp://[::1]:8786"
    assert check_scheduler("tcp://sched-1.example.org:08786") == "tcp://sched-1.example.org:8786"
    assert check_scheduler("localhost:1") == "tcp://localhost:1"


def _sweep_args(out, *extra):
    return ["sweep", "--config", str(REALTIME if REALTIME.is_file() else PAPER), "--scenarios", "2", "--seed", "0",
            "--duration", "2", "--onset", "1,1.5", "--out", str(out), *extra]


@pytest.mark.parametrize(("reply", "needle"), [
    (b"HTTP/1.1 400 Bad Request\r\nContent-Length: 0\r\nConnection: close\r\n\r\n",
     "what answers is not a dask scheduler (MemoryError"),  # dask reads the reply as a frame header
    (None, "cannot connect to a dask scheduler within 1 s (--connect-timeout)"),  # accepts, never answers
])
def test_a_scheduler_address_that_is_not_dask_is_refused_in_one_line(tmp_path, capsys, reply, needle):
    import gc

    out = tmp_path / "out"
    with loopback_server(reply) as (port, accepted):
        code = main(_sweep_args(out, "--scheduler", f"tcp://127.0.0.1:{port}", "--connect-timeout", "1"))
        gc.collect()  # a half-made dask Client would complain when collected
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert accepted  # the command did reach the server
    assert code == 2 and len(lines) == 1 and "Traceback" not in err, err
    assert f"--scheduler tcp://127.0.0.1:{port}: {needle}" in lines[0], lines[0]
    assert not out.exists()


def test_inproc_scheduler_is_refused_before_anything_runs(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(_sweep_args(out, "--scheduler", "inproc://x")) == 2
    err = capsys.readouterr().err
    assert err.strip().splitlines() == ["heli sweep: error: --scheduler: the transport inproc:// is not supported, "
                                        "expected a scheduler address tcp://HOST:PORT (port 1-65535), got 'inproc://x'"]
    assert not out.exists()


@pytest.mark.parametrize("value", ["0", "-1", "nan", "inf", "1e9"])
def test_worker_timeout_is_checked(tmp_path, capsys, value):
    assert main(_sweep_args(tmp_path / "out", "--worker-timeout", value)) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "--worker-timeout: expected a" in lines[0], lines


def test_a_cluster_without_workers_says_so_and_fails_after_the_worker_timeout(tmp_path, capsys):
    from distributed import LocalCluster

    out = tmp_path / "out"
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, host="127.0.0.1",
                      dashboard_address=None, protocol="tcp") as cluster:
        cluster.scale(0)  # every worker gone
        deadline = time.monotonic() + 60
        while cluster.scheduler_info["workers"] and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not cluster.scheduler_info["workers"]
        code = main(_sweep_args(out, "--scheduler", cluster.scheduler_address, "--worker-timeout", "1"))
    err = capsys.readouterr().err
    lines = [ln for ln in err.strip().splitlines() if not ln.startswith("heli sweep (scenario-seconds)")]
    address = cluster.scheduler_address
    assert code == 1 and "Traceback" not in err, err
    assert lines == [f"heli sweep: waiting: the scheduler at {address} has no worker; giving up after 1 s "
                     "(--worker-timeout)",
                     f"heli sweep: run failed: --scheduler {address}: no worker for 1 s (--worker-timeout); the "
                     "chunks that did not finish were not run"], err


def test_a_campaign_waiting_for_a_worker_goes_on_when_one_joins():
    from distributed import LocalCluster

    said: list[str] = []
    with LocalCluster(n_workers=0, processes=False, host="127.0.0.1", dashboard_address=None,
                      protocol="tcp") as cluster:

        def say(line: str) -> None:
            said.append(line)
            if "waiting" in line:
                cluster.scale(1)  # a worker comes back while the chunks wait

        result = _campaign(scheduler=cluster.scheduler_address, worker_timeout_s=600.0, say=say)
    assert result.complete and result.executor.startswith("dask tcp://127.0.0.1")
    assert len(said) == 2 and "has no worker" in said[0] and "a worker joined" in said[1], said


def test_out_that_cannot_be_created_is_refused_before_the_campaign(tmp_path, capsys):
    blocker = tmp_path / "afile"
    blocker.write_text("not a folder")
    code = main(["sweep", "--config", str(PAPER), "--set", "adaptive_controller.lambda=0.1", "--scenarios", "2",
                 "--seed", "0", "--duration", "2", "--onset", "1,1.5", "--workers", "1", "--out", str(blocker / "sub")])
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and "Traceback" not in captured.err, captured.err
    assert f"--out {str(blocker / 'sub')!r}: cannot create the folder: {str(blocker)!r} is not a folder" in lines[0]
    assert "scenarios x" not in captured.out  # refused before the campaign ran
    assert blocker.read_text() == "not a folder"
    # what run_campaign calls before the first chunk (the creation itself, one line too)
    with pytest.raises(HeliInputError, match=r"--out .*: cannot create the folder or write in it: Not a directory"):
        _create_out(blocker / "sub" / "deeper")
    _create_out(tmp_path / "new" / "out")
    assert (tmp_path / "new" / "out").is_dir() and not any((tmp_path / "new" / "out").iterdir())  # probe removed


@pytest.mark.slow
def test_failed_worst_case_rerun_is_reported_and_the_summary_and_other_bags_are_written(tmp_path, monkeypatch, capsys):
    import heli_2dof.sim.runs as runs

    out = tmp_path / "camp"
    real = runs.simulate_to_bag
    seen = []

    def simulate_to_bag(cfg, controller, *, bag, **kw):
        summary = json.loads((out / "summary.json").read_text())  # written before the re-runs
        seen.append((controller, summary["campaign"].get("worst_bags_pending"), len(summary["rows"])))
        if controller == "lqr_i" and not bag.parent.exists():
            bag.parent.parent.mkdir(parents=True, exist_ok=True)
            bag.parent.write_text("blocks worst/lqr_i/")  # the real writer fails on it (a BagError)
        return real(cfg, controller, bag=bag, **kw)

    monkeypatch.setattr(runs, "simulate_to_bag", simulate_to_bag)
    code = main(["sweep", "--config", str(PAPER), *[a for o in PAPER_SAMPLED for a in ("--set", o)],
                 "--scenarios", "3", "--seed", "2", "--duration", "2", "--onset", "1,1.5", "--faults", "loe,bias_step",
                 "--workers", "1", "--out", str(out)])
    err = capsys.readouterr().err
    summary = json.loads((out / "summary.json").read_text())
    worst = summary["worst"]
    failed = [w for w in worst if w.get("error")]
    assert code == 1 and "Traceback" not in err, err
    assert seen and all(pending is True and n == 6 for _, pending, n in seen)  # complete summary, re-runs pending
    assert [c for c, _, _ in seen] == [w["controller"] for w in worst]  # every worst case was tried
    assert "worst_bags_pending" not in summary["campaign"] and len(summary["rows"]) == 6
    assert {w["controller"] for w in failed} == {"lqr_i"} and all(w["controller"] == "lqr_i" for w in failed)
    assert len(failed) == sum(w["controller"] == "lqr_i" for w in worst) >= 1
    for w in failed:
        assert w["error"].startswith("BagError: ") and "\n" not in w["error"] and w["bag"] is None
        assert not w["rerun_matches"]
    for w in worst:
        if w["controller"] == "adaptive":
            assert w["rerun_matches"] and (out / w["bag"] / "metadata.yaml").is_file(), w
    lines = [ln for ln in err.splitlines() if "failed, no bag: BagError:" in ln]
    assert len(lines) == len(failed) and all(ln.startswith("heli sweep: error: re-run of lqr_i ") for ln in lines)
    assert f"{len(failed)} of {len(worst)} worst-case re-runs failed" in err
    md = (out / "summary.md").read_text()
    assert "Re-runs that failed (no bag)" in md and md.count("BagError") == len(failed)
    assert (out / "distributions.png").is_file()


def test_unexpected_worker_exception_is_one_line_naming_the_chunk():
    assert error_text(RuntimeError("first line\nsecond")) == "RuntimeError: first line"
    assert error_text(KeyError()) == "KeyError"
    spec = CampaignSpec(6, 0, 1000.0, 1.0, onset_s=(0.2, 0.5)).validated()
    bad = ([], spec, [3, 4, 5], "adaptive")  # not a config: an AttributeError inside run_chunk
    with pytest.raises(HeliRunError) as inline:
        list(_run_inline([bad]))
    msg = str(inline.value)
    assert "chunk of scenarios 3-5 (adaptive) failed: AttributeError: 'list' object has no attribute" in msg
    with pytest.raises(HeliRunError) as pooled:  # raised in a real worker process
        list(_run_pool([bad], 1))
    msg = str(pooled.value)
    assert "chunk of scenarios 3-5 (adaptive) failed in a worker process: AttributeError:" in msg
    assert "\n" not in msg


@pytest.mark.slow
def test_summary_files_are_utf8_in_an_ascii_locale(tmp_path):
    cfg = tmp_path / "paramètres.yaml"  # a non-ASCII path, written into summary.md
    cfg.write_text("".join(ln for ln in PAPER.read_text().splitlines(keepends=True) if "physics_rate_hz" not in ln))
    env = {**os.environ, "LC_ALL": "C", "LANG": "C", "PYTHONUTF8": "0", "PYTHONCOERCECLOCALE": "0"}
    out = tmp_path / "out"
    r = heli("sweep", "--config", str(cfg), "--set", "adaptive_controller.lambda=0.1", "--scenarios", "2",
             "--seed", "3", "--duration", "1.2", "--onset", "0.5,0.8", "--faults", "loe", "--workers", "1",
             "--no-bags", "--out", str(out), env=env)
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
    assert "paramètres.yaml" in (out / "summary.md").read_text(encoding="utf-8")
    assert json.loads((out / "summary.json").read_text(encoding="utf-8"))["campaign"]["config"] == str(cfg)
    # the physics rate the config leaves out is the plant's one default
    summary = json.loads((out / "summary.json").read_text())
    assert summary["campaign"]["physics_rate_hz"] == DEFAULT_PHYSICS_RATE_HZ
    assert plant_from_config({}).physics_rate_hz == DEFAULT_PHYSICS_RATE_HZ
    assert Plant.__dataclass_fields__["physics_rate_hz"].default == DEFAULT_PHYSICS_RATE_HZ


# ----------------------------------------------------------------------------- outputs
@pytest.mark.slow
def test_campaign_writes_summary_and_worst_case_bags_that_analyze_to_the_same_numbers(tmp_path):
    out = tmp_path / "camp"
    r = heli("sweep", "--config", str(PAPER), "--set", "adaptive_controller.lambda=0.1",
             "--set", "plant_sim.physics_rate_hz=1000.0", "--scenarios", "6", "--seed", "4", "--duration", "3",
             "--onset", "1.2,2", "--faults", "loe,bias_step,stuck", "--out", str(out), "--workers", "1")
    assert r.returncode == 0, r.stderr
    for f in ("summary.csv", "summary.json", "summary.md", "distributions.png"):
        assert (out / f).is_file() and (out / f).stat().st_size > 100, f
    with open(out / "summary.csv") as fh:
        table = list(csv.DictReader(fh))
    assert len(table) == 12 and {t["controller"] for t in table} == {"adaptive", "lqr_i"}
    assert [t["index"] for t in table[:6]] == [str(i) for i in range(6)]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["campaign"]["scenarios"] == 6 and summary["verdict"] in ("PASS", "FAIL")
    md = (out / "summary.md").read_text()
    assert "## Acceptance" in md and "(not required)" in md and "adaptive below lqr_i" in md
    assert not ISSUE_REF.search(md), ISSUE_REF.search(md)  # a summary states results, not history
    worst = summary["worst"]
    faults_present = {t["fault"] for t in table}
    assert {(w["controller"], w["fault"]) for w in worst} == {(c, f) for c in ("adaptive", "lqr_i") for f in faults_present}
    by_key = {(t["controller"], int(t["index"])): t for t in table}
    for w in worst:
        assert w["rerun_matches"], w
        m = metrics(load_run(out / w["bag"]))  # what `heli analyze` says about the bag
        row = by_key[(w["controller"], w["index"])]
        assert m["status"] == row["status"]
        for axis in AXES:
            for win in ("pre", "post"):
                got = (m["axes"][axis][win] or {}).get("rmse_deg")
                want = row[f"rms_{win}_{axis}_deg"]
                if want == "":
                    assert got is None or math.isnan(got)
                else:
                    assert got == pytest.approx(float(want), rel=1e-9, abs=1e-12)


def _campaign(**kw):
    base = apply_overrides(load_config(PAPER), PAPER_SAMPLED)
    spec = CampaignSpec(7, 5, 1000.0, 2.0, faults=("paper_bias", "loe", "bias_step"), onset_s=(1.0, 1.5))
    return run_campaign(base, spec, ("adaptive", "lqr_i"), chunk=3, **kw)


@pytest.mark.slow
def test_process_pool_and_dask_give_the_inline_result_exactly():
    inline = _campaign(workers=1)
    assert inline.complete and inline.executor.startswith("inline")
    pool = _campaign(workers=2)
    assert pool.executor.startswith("process pool") and pool.complete
    assert csv_text(rows(pool)) == csv_text(rows(inline))

    from distributed import LocalCluster

    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None, protocol="tcp") as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        workers = cluster.scheduler_info["workers"]
        assert workers and all(w.startswith("tcp://127.0.0.1:") for w in workers)  # loopback only
        dask = _campaign(scheduler=cluster.scheduler_address)
    assert dask.executor.startswith("dask tcp://127.0.0.1") and dask.complete
    assert csv_text(rows(dask)) == csv_text(rows(inline))


def test_a_held_interrupt_is_remembered_until_taken():
    """A stop signal that the pool's submits held is raised as one that :func:`check` raises
    again, until a handler says it has taken it."""
    from heli_common import interrupts

    try:
        with pytest.raises(KeyboardInterrupt):
            interrupts.interrupt()
        assert interrupts.pending()
        with pytest.raises(KeyboardInterrupt):
            interrupts.check()
        interrupts.taken()
        assert not interrupts.pending()
        interrupts.check()
    finally:
        interrupts.taken()


@pytest.mark.slow
def test_ctrl_c_stops_cleanly_with_a_partial_summary_and_no_orphans(tmp_path):
    import psutil

    out = tmp_path / "camp"
    p = subprocess.Popen(
        [sys.executable, "-m", "heli_2dof.cli.main", "sweep", "--config", str(PAPER), "--set", "adaptive_controller.lambda=0.1",
         "--set", "plant_sim.physics_rate_hz=1000.0", "--scenarios", "1000", "--seed", "1", "--duration", "20",
         "--out", str(out), "--workers", "2", "--chunk", "2"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    err_lines: list[str] = []
    reader = threading.Thread(target=lambda: err_lines.extend(p.stderr), daemon=True)
    reader.start()
    label = "heli sweep (scenario-seconds):"
    try:
        deadline = time.monotonic() + 30
        children: list = []
        while time.monotonic() < deadline and len(children) < 2:  # the pool's workers are up
            time.sleep(0.2)
            children = [c for c in psutil.Process(p.pid).children() if "python" in c.name()]
        assert len(children) >= 2, "the worker processes did not start"
        deadline = time.monotonic() + 40
        while time.monotonic() < deadline and not any(ln.startswith(label) for ln in err_lines):
            time.sleep(0.2)  # chunks finish and the progress line is shown
        time.sleep(0.5)
        p.send_signal(signal.SIGINT)
        p.wait(timeout=30)
        reader.join(timeout=10)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    stderr = "".join(err_lines)
    assert p.returncode == 130, stderr
    assert "Traceback" not in stderr and "interrupted" in stderr
    progress = [ln for ln in err_lines if ln.startswith(label)]
    assert progress, stderr
    assert progress[-1].startswith(f"{label} interrupted in ") and f"{label} done" not in stderr, stderr
    md = (out / "summary.md").read_text()
    assert "INTERRUPTED: partial campaign" in md
    assert json.loads((out / "summary.json").read_text())["campaign"]["interrupted"] is True
    assert not (out / "worst").exists()
    gone = psutil.wait_procs(children, timeout=10)[1]
    assert not gone, f"orphaned workers: {gone}"


# ----------------------------------------------------------------------------- acceptance
# config/realtime.yaml's sampled-data design against the issue's thresholds, on a seeded
# campaign small enough for CI: 24 scenarios x 8 s, the required fault kinds (the paper's
# bias, loss of effectiveness, bias step) and both references, onset in [2, 5] s.
ACCEPTANCE = ["--scenarios", "24", "--seed", "0", "--duration", "8", "--onset", "2,5",
              "--faults", "paper_bias,loe,bias_step", "--references", "sine,multisine", "--no-bags"]


@pytest.mark.slow
@pytest.mark.skipif(not REALTIME.is_file(), reason="needs config/realtime.yaml (the sampled-data design)")
@pytest.mark.parametrize(("rate", "scale"), [(1000, 1.0), (500, 2.0)])
def test_acceptance_realtime_config(tmp_path, rate, scale):
    out = tmp_path / f"acc{rate}"
    r = heli("sweep", "--config", str(REALTIME), "--rate", str(rate), *ACCEPTANCE, "--out", str(out), "--check")
    summary = json.loads((out / "summary.json").read_text())
    groups = {(g["controller"], g["fault"]): g for g in summary["groups"]}
    req = groups[("adaptive", "required")]
    assert req["n"] == 24
    assert req["diverged"] == 0, "adaptive diverged"
    for axis in AXES:
        assert req[f"median_{axis}_deg"] <= 0.02 * scale, (axis, req)
        assert req[f"worst_{axis}_deg"] <= 0.1 * scale, (axis, req)
    comp = {c["fault"]: c for c in summary["comparison"]}["required"]
    if rate == 1000:
        assert comp["below_pitch"] >= 0.95 and comp["below_yaw"] >= 0.95, comp
    assert summary["threshold_scale"] == scale
    assert r.returncode == 0 and summary["verdict"] == "PASS", r.stdout + r.stderr
