"""A seeded fuzz of the ``heli`` command line, in this process.

Each case is an argv drawn from a seeded generator: a subcommand, its options and values
that are valid, out of range, non-finite, empty, over-long, non-ASCII, or paths that do not
exist, are too long, are files where folders are expected (and the reverse), plus ``--set``
overrides with unknown keys and bad YAML, and config files that are broken in various ways.
Each runs through :func:`heli_2dof.cli.main.main`, the console script's entry, with stderr
captured.  The property: the exit status is 0, 1, 2 or 130; bad input (2) says why in exactly
one line on stderr, a failed run (1) in at most one (a failed regression replay or ``--check``
gives its verdict on stdout); no traceback ever escapes; memory stays bounded.

Nothing long runs and no DDS graph starts: the functions where work begins once the input
is accepted (the simulators' loops, the node graph's processes, the campaign's executors and
its scheduler connection, the DDS replay node, figure and report writing) are replaced by a
stand-in that raises :class:`_Started`; a case that reaches one was accepted (counted as a
start, exit 0).  Everything before them (parsing, config loading, validation, bag reading,
output checks) is the real code.
"""

from __future__ import annotations

import contextlib
import io
import os
import random
import re
import resource
import shutil
import signal
import traceback
from pathlib import Path

import pytest

from heli_2dof.cli.main import main

ROOT = Path(__file__).resolve().parents[1]
REALTIME = ROOT / "config" / "realtime.yaml"
PAPER = ROOT / "config" / "paper.yaml"
SEED = 20261223
CASES = 2000
#: How much the process's peak resident memory may grow over all cases.
MEMORY_GROWTH_BOUND_MB = 512


class _Started(BaseException):
    """Raised by the stand-ins: the input was accepted and work would begin."""


def _started(*_args, **_kwargs):
    raise _Started


def _started_iter(*_args, **_kwargs):
    raise _Started
    yield  # noqa: unreachable - makes this a generator function, as the executors are


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """The inputs the generator picks from: configs (valid and broken), bags (valid and
    damaged), folders, files and paths that cannot be used."""
    d = tmp_path_factory.mktemp("fuzz")
    text = REALTIME.read_text()
    bag = d / "bag"
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        assert main(["sim", "--config", str(REALTIME), "--mode", "sampled", "--duration", "0.2",
                     "--bag", str(bag)]) == 0
    mcap = next(bag.glob("*.mcap"))
    damaged = d / "damaged"
    shutil.copytree(bag, damaged)
    (damaged / mcap.name).write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 2])
    nometa = d / "nometa"
    shutil.copytree(bag, nometa)
    (nometa / "metadata.yaml").unlink()
    dupmeta = d / "dupmeta"
    shutil.copytree(bag, dupmeta)
    meta = (dupmeta / "metadata.yaml").read_text()
    (dupmeta / "metadata.yaml").write_text(meta.replace("rosbag2_bagfile_information:\n",
                                                        "rosbag2_bagfile_information:\n  version: 9\n", 1))
    configs = {
        "valid": text,
        "dup_section": text + "plant_sim:\n  ros__parameters:\n    delta_g: 0.0\n",
        "dup_key": text.replace("    delta_g:", "    delta_g: 5.0\n    delta_g:", 1),
        "unclosed": "plant_sim: [unclosed\n",
        "not_mapping": "- 1\n- 2\n",
        "scalar": "42\n",
        "empty": "",
        "unknown_node": text + "planet_sim:\n  ros__parameters: {}\n",
        "no_ros_parameters": "plant_sim:\n  omega: [1, 1]\n",
        "alias_bomb": "a: &a [1, 1]\nb: &b [*a, *a]\nc: [*b, *b]\nplant_sim:\n  ros__parameters: {}\n",
        "huge_numbers": text.replace("    delta_g:", "    seed: 99999999999999999999999\n    delta_g:", 1),
        "deep": "plant_sim:\n  ros__parameters:\n    omega: " + "[" * 2000 + "]" * 2000 + "\n",
        "tabs": "plant_sim:\n\tros__parameters: {}\n",
        "binary": "\x00\x01\x02",
        "latin1": None,
    }
    paths = {}
    for name, body in configs.items():
        p = d / f"cfg_{name}.yaml"
        if body is None:
            p.write_bytes("plant_sim: {ros__parameters: {label: 'caf\xe9'}}\n".encode("latin-1"))
        else:
            p.write_text(body)
        paths[name] = str(p)
    afile = d / "afile"
    afile.write_text("not a folder")
    emptydir = d / "emptydir"
    emptydir.mkdir()
    link = d / "link"
    link.symlink_to(d / "nowhere")
    return {
        "dir": d, "configs": paths, "bags": [str(bag), str(mcap), str(damaged), str(nometa), str(dupmeta)],
        "afile": str(afile), "emptydir": str(emptydir), "link": str(link),
    }


NUMBERS = ["0", "-1", "1", "2", "0.05", "0.2", "1e-12", "1e-300", "1e300", "1e9", "100000", "1e5", "nan", "NaN",
           "inf", "-inf", "", " ", "1" * 400, "0x10", "1_000", "\u0663", "99999999999999999999999", "-0", "5e-324",
           "abc", "1,2", "2.5e", "--", "1e-9", "1000", "500", "3"]
INTS = ["0", "1", "2", "-1", "7", "1024", "1025", "99999999999999999999999", "1e3", "", "x", "3", "1" * 400]


def _paths(rng: random.Random, files, *, new: bool) -> str:
    d = Path(files["dir"])
    long_name = "n" * 300
    choices = [
        str(d / f"out{rng.randrange(10 ** 9)}"),  # new, usable
        files["afile"], files["emptydir"], files["link"], str(Path(files["afile"]) / "sub"),
        str(d / long_name), str(d / "/".join(["x" * 200] * 30)), "", "-", "/dev/null",
        str(d / "bägé ✓ 📦"), str(d / "nonexistent" / "deeper"), "/proc/self/nope",
    ]
    if not new:
        choices += files["bags"] * 3
    return rng.choice(choices)


SET_KEYS = ["plant_sim.omega", "plant_sim.delta_g", "plant_sim.delta_f", "plant_sim.seed", "plant_sim.physics_rate_hz",
            "plant_sim.initial_state", "plant_sim.noise_std", "plant_sim.control_rate_hz", "plant_sim.duration_s",
            "adaptive_controller.lambda", "adaptive_controller.gamma", "adaptive_controller.k1",
            "reference.type", "reference.amplitude_deg", "fault_injector.faults.paper_bias.start_s",
            "fault_injector.faults", "recorder.compression", "plant_sim.omgea", "planet.x", "plant_sim",
            "plant_sim.", ".x", "lqr_controller.q", "plant_sim.\u00fcml"]
SET_VALUES = ["[1.0, 1.0]", "[1e300, 1e300, 1e300, 1e300]", "[1.0]", ".nan", ".inf", "-1", "0", "1e-300", "",
              "[", "{a: 1, a: 2}", "&a [1, 2]", "[" * 500 + "]" * 500, "step", "bogus", "!!python/object:os.system",
              "99999999999999999999999", "[0.0, 0.0, 0.0, 0.0]", "1e9", "{type: bias}", "'\u2603'", "null", "~",
              "[1, 2, 3]", "x" * 3000, "[1.0, .nan]", "true"]


def _set(rng: random.Random) -> str:
    r = rng.random()
    if r < 0.05:
        return rng.choice(["noequals", "=1", "plant_sim=1", "plant_sim.omega==1", ""])
    return f"{rng.choice(SET_KEYS)}={rng.choice(SET_VALUES)}"


def _config(rng: random.Random, files) -> str:
    if rng.random() < 0.5:
        return files["configs"]["valid"]
    return rng.choice(list(files["configs"].values()) + [files["afile"] + "/x", files["emptydir"], "",
                                                          "/dev/null", str(Path(files["dir"]) / ("c" * 5000))])


def _opt(rng: random.Random, pool: list[str], valid: str) -> str:
    return valid if rng.random() < 0.4 else rng.choice(pool)


def _argv(rng: random.Random, files) -> list[str]:
    cmd = rng.choice(["sim", "sim", "run", "sweep", "sweep", "analyze", "paper", "replay", "replay", "bag info",
                      "bag recover", "other"])
    n, i = lambda valid: _opt(rng, NUMBERS, valid), lambda valid: _opt(rng, INTS, valid)
    sets = [a for _ in range(rng.choice([0, 0, 1, 2])) for a in ("--set", _set(rng))]
    if cmd == "sim":
        argv = ["sim", "--config", _config(rng, files), "--mode", rng.choice(["sampled", "continuous", "fast", ""]),
                "--bag", _paths(rng, files, new=True), *sets]
        for flag, valid in (("--rate", "1000"), ("--duration", "0.2"), ("--record-rate", "1000")):
            if rng.random() < 0.5:
                argv += [flag, n(valid)]
        argv += rng.choice([[], ["--overwrite"], ["--controller", rng.choice(["adaptive", "lqr", "lqr_i", "pid"])]])
    elif cmd == "run":
        argv = ["run", rng.choice(["--lockstep", "--realtime", "--lockstep"]), "--bag", _paths(rng, files, new=True),
                *sets]
        if rng.random() < 0.7:
            argv += ["--config", _config(rng, files)]
        for flag, pool, valid in (("--rate", NUMBERS, "500"), ("--duration", NUMBERS, "0.2"),
                                  ("--domain-id", INTS, "7"), ("--rt-priority", INTS, "0"),
                                  ("--cpu-dma-latency", INTS, "-1"), ("--cpu-affinity", INTS + ["0,1", "a-b"], "0"),
                                  ("--compose", ["loop", "none", "all", "some"], "loop")):
            if rng.random() < 0.3:
                argv += [flag, _opt(rng, pool, valid)]
        argv += rng.choice([[], ["--keep-ros-env"], ["--lock-memory"], ["--rt-strict"], ["--overwrite"]])
    elif cmd == "sweep":
        argv = ["sweep", "--config", _config(rng, files), "--scenarios", i("2"), "--seed", i("0"),
                "--out", _paths(rng, files, new=True), *sets]
        for flag, pool, valid in (("--rate", NUMBERS, "1000"), ("--duration", NUMBERS, "2"),
                                  ("--onset", NUMBERS + ["1,1.5", "1,nan", "3,1", "1,2,3"], "1,1.5"),
                                  ("--controllers", ["adaptive", "lqr,lqr", "pid", "", "adaptive,lqr_i,"], "adaptive"),
                                  ("--faults", ["loe", "meteor", "", "loe,loe"], "loe"),
                                  ("--references", ["sine", "square", ""], "sine"),
                                  ("--profile", ["default", "rig", "x"], "default"),
                                  ("--workers", INTS, "1"), ("--chunk", INTS, "1"),
                                  ("--scheduler", ["inproc://x", "tcp://127.0.0.1:8786", "127.0.0.1", "tcp://:1",
                                                   "tls://h:1", "x" * 3000, "tcp://[::1]:0", ""], "tcp://127.0.0.1:8786"),
                                  ("--connect-timeout", NUMBERS, "1"), ("--worker-timeout", NUMBERS, "1")):
            if rng.random() < 0.25:
                argv += [flag, _opt(rng, pool, valid)]
        argv += rng.choice([[], ["--no-bags"], ["--overwrite"], ["--check"]])
    elif cmd == "analyze":
        argv = ["analyze", *[_paths(rng, files, new=False) for _ in range(rng.choice([1, 1, 2]))]]
        argv += rng.choice([[], [], ["--json"], ["--plots", _paths(rng, files, new=True)],
                            ["--report", _paths(rng, files, new=True)]])
    elif cmd == "paper":
        argv = ["paper", "--out", _paths(rng, files, new=True), *sets]
        if rng.random() < 0.6:
            argv += ["--config", _config(rng, files)]
        if rng.random() < 0.5:
            argv += ["--duration", n("0.2")]
        if rng.random() < 0.2:
            argv += ["--graph", "--rate", n("1000")]
    elif cmd == "replay":
        argv = ["replay", _paths(rng, files, new=False)]
        if rng.random() < 0.5:
            argv += ["--through", rng.choice(["adaptive", "lqr", "lqr_i", "conventional", "pid"])]
            if rng.random() < 0.8:
                argv += ["--config", _config(rng, files)]
            if rng.random() < 0.3:
                argv += ["--tolerance", n("0.01")]
            argv += sets
        for flag, pool, valid in (("--rate", NUMBERS, "1"), ("--start-offset", NUMBERS, "0"),
                                  ("--clock-rate", NUMBERS, "100"), ("--wait-for-subscribers", NUMBERS, "0"),
                                  ("--remap", ["/a:=/b", "a", ":=", "/heli/joint_states:=/x"], "/a:=/b"),
                                  ("--topics", ["/heli/joint_states", "", "/nope"], "/heli/joint_states")):
            if rng.random() < 0.15:
                argv += [flag, _opt(rng, pool, valid)]
        argv += rng.choice([[], [], ["--loop"], ["--clock"]])
    elif cmd == "bag info":
        argv = ["bag", "info", _paths(rng, files, new=False)] + rng.choice([[], ["--json"], ["--no-verify"]])
    elif cmd == "bag recover":
        src = _paths(rng, files, new=False)
        if src in files["bags"] and rng.random() < 0.3:
            src = _paths(rng, files, new=True)  # a recovery reads and rewrites the whole bag: fewer of them
        if src in files["bags"]:  # recover may rewrite a bag in place: work on a copy
            copy = Path(files["dir"]) / f"copy{rng.randrange(10 ** 9)}"
            shutil.copytree(src, copy) if Path(src).is_dir() else shutil.copy(src, copy)
            src = str(copy)
        argv = ["bag", "recover", src] + rng.choice([[], ["--out", _paths(rng, files, new=True)]])
    else:
        argv = rng.choice([[], ["--help"], ["fly"], ["sim", "--bogus"], ["bag"], ["bag", "fix", "x"], ["-x"],
                           ["sweep", "--scenarios"], ["\u2603"], ["run", "--lockstep", "--realtime", "--bag", "b"]])
    if rng.random() < 0.05 and len(argv) > 2:  # drop one argument
        del argv[rng.randrange(1, len(argv))]
    return argv


def _run_case(argv: list[str]) -> tuple[object, str]:
    err = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        try:
            code: object = main(argv)
        except SystemExit as exc:
            code = exc.code
        except _Started:
            code = "started"
        except BaseException:  # noqa: BLE001 - the property under test: nothing else escapes
            code = "raised"
            err.write(traceback.format_exc())
    return code, err.getvalue()


def test_cli_fuzz_exits_0_1_2_or_130_with_one_line_and_no_traceback(files, monkeypatch):
    import heli_2dof.analysis.plots as plots
    import heli_2dof.cli.main as cli
    import heli_2dof.analysis.report as report
    import heli_2dof.campaign.engine as engine
    import heli_2dof.cli.replay as replay
    import heli_2dof.ros.launcher as launcher
    import heli_2dof.sim.runs as runs

    for module, name, stand_in in ((runs, "run_sampled", _started), (runs, "run_continuous", _started),
                                   (launcher, "_run_in", _started), (engine, "_connect", _started),
                                   (engine, "_run_inline", _started_iter), (engine, "_run_pool", _started_iter),
                                   (replay, "_run_node", _started), (plots, "plot_run", _started),
                                   (plots, "plot_overlay", _started), (report, "write_report", _started)):
        monkeypatch.setattr(module, name, stand_in)
    parser = cli.build_parser()  # the same parser for every case: building it is most of a case's time
    monkeypatch.setattr(cli, "build_parser", lambda: parser)
    cwd = Path(files["dir"]) / "cwd"  # relative paths ("", "-") land in the test's folder
    cwd.mkdir(exist_ok=True)
    monkeypatch.chdir(cwd)
    for var in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE"):  # heli run sets them for its graph
        monkeypatch.setenv(var, os.environ.get(var, ""))
    handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    rng = random.Random(SEED)
    peak0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    outcomes: dict[object, int] = {}
    bad: dict[str, list[str]] = {}  # what broke the property (the command and the last line) -> cases
    try:
        for case in range(CASES):
            argv = _argv(rng, files)
            code, err = _run_case(argv)
            outcomes[code] = outcomes.get(code, 0) + 1
            lines = err.strip().splitlines()
            if (code not in (0, 1, 2, 130, "started") or "Traceback" in err or (code == 2 and len(lines) != 1)
                    or (code == 1 and len(lines) > 1)):
                last = re.sub(r"'[^']*'", "'...'", lines[-1])[:200] if lines else "nothing on stderr"
                what = f"{' '.join(argv[:2] if argv[:1] == ['bag'] else argv[:1])}: exit {code!r}: {last}"
                bad.setdefault(what, []).append(f"case {case}: {argv!r}"[:600] + "\n" + err[-2500:])
    finally:
        for sig, handler in handlers.items():
            signal.signal(sig, handler)
    grown_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 - peak0
    assert sum(outcomes.values()) == CASES >= 2000
    assert not bad, (f"{sum(map(len, bad.values()))} of {CASES} cases broke the property; outcomes {outcomes}:\n"
                     + "\n".join(f"{len(v)} x {k}" for k, v in bad.items()) + "\nfirst:\n"
                     + "\n".join(v[0] for v in list(bad.values())[:3]))
    assert outcomes.get(2, 0) > CASES // 4 and outcomes.get("started", 0) > CASES // 40, outcomes  # both sides seen
    assert grown_mb < MEMORY_GROWTH_BOUND_MB, f"peak resident memory grew by {grown_mb:.0f} MB"
