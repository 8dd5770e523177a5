"""`heli sim` and `heli run` refuse inputs that cannot make a run, each with one line and exit 2;
a run that stops before its first sample says so (exit 1); a Ctrl-C while the bag is being
written keeps what was written."""

from __future__ import annotations

import pytest

from heli_2dof.cli.main import main

from test.helpers import PAPER, ROOT

REALTIME = str(ROOT / "config" / "realtime.yaml")  # sampled at 1 kHz, stays in its bounds


def sim(capsys, tmp_path, *args, mode="sampled", config=PAPER):
    """``heli sim`` in-process: (exit status, stderr lines)."""
    code = main(["sim", "--config", config, "--mode", mode, "--bag", str(tmp_path / "bag"), *args])
    return code, capsys.readouterr().err.strip().splitlines()


@pytest.mark.parametrize(("args", "mode", "needle"), [
    (["--duration", "1e-12"], "sampled",
     "--duration: expected a run of at least one control period (0.001 s at plant_sim.control_rate_hz 1000 Hz)"),
    (["--rate", "0.01"], "sampled",
     "plant_sim.duration_s: expected a run of at least one control period (100 s at --rate 0.01 Hz), got 20 s"),
    (["--rate", "1e-9"], "sampled", "--rate: expected a number in [0.001, 1000000.0], got 1e-09"),
    (["--duration", "1e-12"], "continuous", "--duration: expected a run of at least one recording period"),
    (["--duration", "1", "--record-rate", "0.5"], "continuous",
     "--duration: expected a run of at least one recording period (2 s at --record-rate 0.5 Hz)"),
    (["--set", "plant_sim.initial_state=[1.0e+300,0.0,0.0,0.0]"], "sampled",
     "plant_sim.initial_state: expected a state inside the state bounds |theta|, |psi| <= [90, 360] deg"),
    (["--set", "plant_sim.initial_state=[0.0,0.0,0.0,40.0]"], "continuous",
     "(velocity_limit_deg_s), got [0, 0, 0, 40] rad, rad/s"),
])
def test_a_run_of_no_sample_is_refused_at_validation(capsys, tmp_path, args, mode, needle):
    code, err = sim(capsys, tmp_path, *args, mode=mode)
    assert code == 2, err
    assert len(err) == 1 and needle in err[0], err
    assert not (tmp_path / "bag").exists()


# (a lambda whose square underflows, 1e-300, gave the same; validation now refuses it, exit 2)
@pytest.mark.parametrize("override", ["plant_sim.noise_std=[1.0e+300,0.0,0.0,0.0]"])
def test_a_run_non_finite_from_the_start_says_so(capsys, tmp_path, override):
    code, err = sim(capsys, tmp_path, "--duration", "1", "--set", override)
    assert code == 1, err
    assert len(err) == 1, err
    assert "non-finite command at t=0.0000 s; no samples" in err[0], err
    assert "bounds" not in err[0]
    from heli_bag.info import bag_info

    info = bag_info(tmp_path / "bag")  # complete and verified: the run's status only
    assert info["message_count"] == 1


def _long_paths(tmp_path):
    """A path over PATH_MAX (no component over NAME_MAX), and one whose last component is over NAME_MAX."""
    from heli_common.validate import NAME_MAX, PATH_MAX

    deep = tmp_path.joinpath(*["d" * 200] * (PATH_MAX // 200 + 1))
    return [(deep, "(PATH_MAX)"), (tmp_path / ("x" * (NAME_MAX + 1)), "(NAME_MAX)")]


@pytest.mark.parametrize("command", ["sim", "run"])
def test_over_long_paths_are_one_line_and_exit_2(capsys, tmp_path, command):
    mode = ["--mode", "sampled"] if command == "sim" else ["--lockstep"]
    for path, limit in _long_paths(tmp_path):
        for option, args in (("--bag", ["--config", PAPER, "--bag", str(path)]),
                             ("--config", ["--config", str(path), "--bag", str(tmp_path / "bag")])):
            code = main([command, *mode, "--duration", "0.1", *args])
            err = capsys.readouterr().err.strip().splitlines()
            assert code == 2, err
            assert len(err) == 1 and err[0].startswith(f"heli {command}: error: {option}: ") and limit in err[0], err
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # nothing created


@pytest.mark.parametrize("command", ["sim", "run"])
def test_a_symlinked_bag_is_refused_and_nothing_is_written_through_it(capsys, tmp_path, command):
    mode = ["--mode", "sampled"] if command == "sim" else ["--lockstep"]
    target = tmp_path / "elsewhere"
    target.mkdir()
    (target / "elsewhere_0.mcap").write_bytes(b"not ours")  # a 'bag file' that --overwrite would delete
    (tmp_path / "link").symlink_to(target)
    (tmp_path / "dangling").symlink_to(tmp_path / "nowhere")
    for name in ("link", "dangling"):
        for extra in ([], ["--overwrite"]):
            code = main([command, *mode, "--config", PAPER, "--duration", "0.1", "--bag", str(tmp_path / name), *extra])
            err = capsys.readouterr().err.strip().splitlines()
            assert code == 2, err
            assert len(err) == 1 and f"--bag {str(tmp_path / name)!r}: is a symbolic link" in err[0], err
    assert sorted(p.name for p in target.iterdir()) == ["elsewhere_0.mcap"]
    assert (target / "elsewhere_0.mcap").read_bytes() == b"not ours"
    assert not (tmp_path / "nowhere").exists()


def test_the_bag_writer_refuses_a_symlink(tmp_path):
    from heli_bag import BagWriter
    from heli_bag.errors import BagError

    (tmp_path / "real").mkdir()
    (tmp_path / "link").symlink_to(tmp_path / "real")
    with pytest.raises(BagError, match="is a symbolic link"):
        BagWriter(tmp_path / "link", overwrite=True)
    assert list((tmp_path / "real").iterdir()) == []


def test_checked_path_limits():
    from heli_common.errors import ConfigError
    from heli_common.validate import NAME_MAX, PATH_MAX, checked_path

    assert str(checked_path("--bag", "a/b")) == "a/b"
    assert str(checked_path("--bag", "/" + "x" * NAME_MAX)) == "/" + "x" * NAME_MAX
    for bad, needle in (("", "expected a path"), (None, "expected a path"), ("a\0b", "NUL byte"),
                        ("/" + "x" * (NAME_MAX + 1), "(NAME_MAX)"), ("/a" * PATH_MAX, "(PATH_MAX)")):
        with pytest.raises(ConfigError, match=r"^--bag: .*" + needle.replace("(", r"\(").replace(")", r"\)")):
            checked_path("--bag", bad)


@pytest.mark.parametrize("command", ["sim", "run"])
@pytest.mark.parametrize(("override", "needle"), [
    ("plant_sim.seed=99999999999999999999999", "plant_sim.seed: expected an integer in [0, 9223372036854775807]"),
    ("plant_sim.physics_rate_hz=1.0e+9", "plant_sim.physics_rate_hz: expected a number in (0, 1000000.0]"),
])
def test_values_no_run_can_use_are_refused_by_both_commands(capsys, tmp_path, command, override, needle):
    mode = ["--mode", "sampled"] if command == "sim" else ["--lockstep"]
    code = main([command, *mode, "--config", PAPER, "--duration", "0.1", "--set", override,
                 "--bag", str(tmp_path / "bag")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2, err
    assert len(err) == 1 and needle in err[0], err
    assert not (tmp_path / "bag").exists()


def test_the_largest_seed_runs(capsys, tmp_path):
    code, err = sim(capsys, tmp_path, "--duration", "0.05", "--set", f"plant_sim.seed={2**63 - 1}",
                    "--set", "plant_sim.noise_std=[0.001,0.001,0.0,0.0]", config=REALTIME)
    assert code == 0, err


def test_local_workers_are_bounded_by_the_cpus_and_the_memory(capsys, tmp_path, monkeypatch):
    from heli_2dof.campaign import engine
    from heli_common import memory
    from heli_common.errors import HeliInputError

    cpus = engine.usable_cpus()
    out = tmp_path / "out"
    code = main(["sweep", "--config", PAPER, "--scenarios", "2", "--seed", "0", "--duration", "1", "--onset", "0.2,0.5",
                 "--out", str(out), "--workers", "1024"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2, err
    assert len(err) == 1 and f"--workers: expected an integer in [1, {4 * cpus}] (4 per usable CPU, {cpus} CPUs), " \
                              "got 1024" in err[0], err
    assert not out.exists()
    assert engine.check_local_workers(None) == min(cpus, 4 * cpus)
    assert engine.check_local_workers(4 * cpus) == 4 * cpus
    # with room for 3 workers only (the per-process RLIMIT_AS does not count: each worker has its own)
    seen = []
    monkeypatch.setattr(memory, "available", lambda **kw: seen.append(kw) or (3 * engine.WORKER_BYTES, "MemAvailable"))
    assert engine.check_local_workers(3) == 3 and seen[-1] == {"this_process": False}
    assert engine.check_local_workers(None) == min(cpus, 3)
    with pytest.raises(HeliInputError, match=r"^--workers: expected an integer in \[1, 3\] \(100 MiB each in 0.3 GiB, "
                                             r"MemAvailable\), got 4$"):
        engine.check_local_workers(4)


@pytest.mark.slow
def test_ctrl_c_while_the_bag_is_written_keeps_every_sample_written_so_far(tmp_path):
    """SIGINT once the bag file has grown past its first chunks: exit 130, a message that says
    the bag holds the samples written so far, a bag that verifies, metadata that counts what
    the file holds, and the run status 'interrupted' in it."""
    import os
    import signal
    import subprocess
    import sys
    import time

    import yaml

    from heli_2dof.analysis.bagdata import last_statuses
    from heli_bag import BagReader
    from heli_bag.info import bag_info

    bag = tmp_path / "bag"
    mcap = bag / "bag_0.mcap"
    n = 300_000  # samples: many write blocks after the file's first 64 KiB
    proc = subprocess.Popen([sys.executable, "-m", "heli_2dof.cli.main", "sim", "--config", REALTIME, "--mode",
                             "sampled", "--controller", "lqr", "--duration", str(n / 1000), "--bag", str(bag)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        deadline = time.monotonic() + 600  # a safety net only: the event ends the wait
        while proc.poll() is None and time.monotonic() < deadline:
            if mcap.exists() and mcap.stat().st_size >= 1 << 16:  # the writing has begun
                break
            time.sleep(0.005)
        assert proc.poll() is None, f"heli sim ended before the writing was seen: {proc.communicate()}"
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=600)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, err
    assert "Traceback" not in err, err
    info = bag_info(bag)  # verifies every chunk
    assert info["verified"]
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    counted = {e["topic_metadata"]["name"]: e["message_count"] for e in meta["topics_with_message_count"]}
    held: dict[str, int] = {}
    with BagReader(bag) as reader:
        for topic, _, _ in reader.raw_messages():
            held[topic] = held.get(topic, 0) + 1
    assert meta["message_count"] == sum(held.values()) == info["message_count"]
    assert {t: c for t, c in counted.items() if c} == held
    written = held.get("/heli/joint_states", 0)
    assert 0 < written < n, held  # what was written before the Ctrl-C is kept
    assert held["/heli/voltage_cmd"] == held["/clock"] == written and held["/diagnostics"] == 1
    last = err.strip().splitlines()[-1]
    assert last == (f"heli sim: interrupted: while writing the bag {str(bag)!r}: it holds the first {written} of {n} "
                    f"samples (t <= {(written - 1) / 1000:.3f} s), and its metadata counts what the file holds (the "
                    "run had ended completed)"), err
    _, message = last_statuses(bag, ["heli/run"])["heli/run"]
    assert message.startswith(f"interrupted while writing the bag, which holds the first {written} of {n} samples")
    assert os.path.getsize(mcap) == info["bag_size_bytes"]


def _limited(address_space: int):
    """preexec_fn: the child runs under RLIMIT_AS = ``address_space`` bytes (ulimit -v)."""
    import resource

    return lambda: resource.setrlimit(resource.RLIMIT_AS, (address_space, address_space))


@pytest.mark.parametrize(("mode", "duration", "limit"), [
    ("sampled", "100000", None),  # the accepted maximum, 10^8 samples: 140 GiB, over every limit
    ("continuous", "3000", "the address space left under RLIMIT_AS (ulimit -v)"),
])
def test_a_run_that_cannot_fit_in_memory_is_refused_up_front(tmp_path, mode, duration, limit):
    import subprocess
    import sys

    bag = tmp_path / "bag"
    # under a 4 GB address space (a run that went ahead there would end in a MemoryError)
    r = subprocess.run([sys.executable, "-m", "heli_2dof.cli.main", "sim", "--config", PAPER, "--mode", mode,
                        "--duration", duration, "--bag", str(bag)], capture_output=True, text=True, cwd=ROOT,
                       timeout=600, preexec_fn=_limited(4 * 10**9))
    assert r.returncode == 2, r.stderr[-2000:]
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr[-2000:]
    assert lines[0].startswith(f"heli sim: error: --duration: a run of {duration} s needs about "), lines
    assert f"({int(duration) * 1000} samples at " in lines[0] and " GiB are available (" in lines[0], lines
    if limit is not None:  # 4.3 GiB: over the 4 GB address space, whatever the machine's memory
        assert limit in lines[0], lines
    assert not bag.exists()


def test_check_memory_names_the_memory_needed_and_the_limit(tmp_path, monkeypatch):
    from heli_2dof.sim import runs
    from heli_2dof.sim.config import load_config
    from heli_2dof.sim.scenario import build_scenario
    from heli_common import memory
    from heli_common.errors import ConfigError

    scn = build_scenario(load_config(REALTIME), "lqr", mode="sampled", duration_s=10.0)
    need = runs.run_memory_bytes(scn, 10_000)
    assert need == runs.RUN_BASE_BYTES + 10_000 * (runs.SAMPLE_BYTES + 6 * runs.DIAGNOSTIC_BYTES)  # no state, 6 columns
    monkeypatch.setattr(memory, "available", lambda **kw: (need, "the cgroup's memory.max"))
    runs.check_memory(scn, 10_000, "--duration", "1000 Hz")  # fits exactly
    monkeypatch.setattr(memory, "available", lambda **kw: (need - 1, "the cgroup's memory.max"))
    with pytest.raises(ConfigError, match=r"^--duration: a run of 10 s needs about 0\.1 GiB of memory \(10000 samples "
                                          r"at 1000 Hz, 1\.1 kB each\); 0\.1 GiB are available \(the cgroup's "
                                          r"memory\.max\); shorten the run or lower the rate$"):
        runs.check_memory(scn, 10_000, "--duration", "1000 Hz")
    monkeypatch.setattr(memory, "available", lambda **kw: (None, ""))
    runs.check_memory(scn, 10**9, "--duration", "1000 Hz")  # no limit known: not refused


@pytest.mark.bench  # a peak-memory measurement: it depends on what else runs, so make bench runs it
@pytest.mark.parametrize(("config", "controller", "mode"), [
    (REALTIME, "adaptive", "sampled"), (REALTIME, "lqr", "sampled"), (PAPER, "adaptive", "continuous")])
def test_the_memory_estimate_bounds_what_a_run_uses(config, controller, mode, tmp_path):
    """The peak resident memory that 100000 more samples add stays within the estimate
    (memory, not time: a slower machine does not change it)."""
    import os
    import subprocess
    import sys

    from heli_2dof.sim import runs
    from heli_2dof.sim.config import load_config
    from heli_2dof.sim.scenario import build_scenario

    def peak(duration):
        proc = subprocess.Popen([sys.executable, "-m", "heli_2dof.cli.main", "sim", "--config", config, "--mode", mode,
                                 "--controller", controller, "--duration", str(duration), "--bag",
                                 str(tmp_path / f"bag{duration}")], stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL, cwd=ROOT)
        _, status, usage = os.wait4(proc.pid, 0)
        proc.returncode = os.waitstatus_to_exitcode(status)
        assert proc.returncode == 0
        return usage.ru_maxrss * 1024

    peak(1)  # the compiled kernels in numba's cache before anything is measured
    used = peak(120) - peak(20)
    scn = build_scenario(load_config(config), controller, mode=mode)
    estimate = runs.run_memory_bytes(scn, 100_000) - runs.run_memory_bytes(scn, 0)
    # the bound is the point; under memory pressure the kernel may keep less of a process
    # resident, so the check that the estimate is not far above is loose
    assert used <= estimate <= 3 * used, (used, estimate)


@pytest.mark.parametrize("where", ["simulate", "write_trajectory"])
def test_running_out_of_memory_anyway_is_one_line_and_exit_1(capsys, tmp_path, monkeypatch, where):
    from heli_2dof.sim import runs

    def no_memory(*args, **kwargs):
        raise MemoryError

    monkeypatch.setattr(runs, where, no_memory)
    code, err = sim(capsys, tmp_path, "--duration", "0.1", config=REALTIME)
    assert code == 1, err
    assert len(err) == 1 and err[0].startswith("heli sim: run failed: out of memory while "), err


@pytest.mark.parametrize("when", ["third block", "close"])
def test_a_sigint_while_writing_stops_at_a_block_or_lets_the_bag_finish(tmp_path, monkeypatch, when):
    """In-process, a SIGINT sent from inside the writer: at its third block of samples the
    writing stops after that block; while the bag is being closed, the bag is finished."""
    import os
    import signal

    from heli_2dof.sim import record
    from heli_2dof.sim.config import load_config
    from heli_2dof.sim.runs import simulate
    from heli_bag import BagWriter
    from heli_bag.info import bag_info
    from heli_common import interrupts

    monkeypatch.setattr(record, "WRITE_BLOCK", 10)
    scn, traj = simulate(load_config(REALTIME), "lqr", mode="sampled", duration_s=0.2)
    assert len(traj.t) == 200
    calls = []
    write_rows, close = BagWriter.write_rows, BagWriter.close

    def rows_then_sigint(self, *args):
        write_rows(self, *args)
        calls.append(len(args[2]))
        if when == "third block" and len(calls) == 3:
            os.kill(os.getpid(), signal.SIGINT)  # marked pending: no KeyboardInterrupt in here

    def sigint_then_close(self):
        if when == "close":
            os.kill(os.getpid(), signal.SIGINT)
        close(self)

    monkeypatch.setattr(BagWriter, "write_rows", rows_then_sigint)
    monkeypatch.setattr(BagWriter, "close", sigint_then_close)
    bag = tmp_path / "bag"
    try:
        with pytest.raises(interrupts.Interrupted) as exc:
            record.write_trajectory(traj, scn, bag)
    finally:
        interrupts.taken()
    assert signal.getsignal(signal.SIGINT) is not None  # the handler before the write is back
    info = bag_info(bag)
    counts = {t["name"]: t["count"] for t in info["topics"]}
    if when == "third block":
        held = sum(calls)  # the first block ends at the first /heli/fault_state, after sample 0
        assert len(calls) == 3 and held == counts["/heli/joint_states"] == counts["/clock"] and 20 < held <= 30
        assert str(exc.value).startswith(f"while writing the bag {str(bag)!r}: it holds the first {held} of 200 "
                                         f"samples (t <= {(held - 1) / 1000:.3f} s)")
    else:
        assert counts["/heli/joint_states"] == 200 and sum(calls) == 200
        assert str(exc.value) == f"the bag {str(bag)!r} was finished first and holds all 200 samples of the run"
    assert counts["/diagnostics"] == 1
