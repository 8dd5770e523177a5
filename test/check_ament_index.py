"""After ``colcon build``: find every executable the way ``ros2 run heli_2dof <exe>`` does.

Run with the colcon workspace sourced (``source install/setup.bash``)::

    python test/check_ament_index.py --prefix install/heli_2dof [--start EXE ...]

For each executable: ``ament_index_python.get_package_prefix('heli_2dof')`` +
``lib/heli_2dof/<exe>`` exists and is executable, and its ``#!`` interpreter exists.  Then
each executable named by ``--start`` (default: all) is started with
``--ros-args -p bogus:=1`` and must exit with status 2 from the node's parameter check,
which proves that it imports our code and builds the node.  Also checks the package share
(config, launch file) and that Python imports heli_2dof from the install space, not from
the source tree.  Not a pytest module (the name does not start with ``test_``): it needs
the sourced workspace.  Exit status 0 when everything holds, 1 otherwise.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

PACKAGE = "heli_2dof"
EXECUTABLES = ("plant_sim", "fault_injector", "reference", "adaptive_controller", "lqr_controller", "recorder", "replay",
               "heli_container")
EXIT_BAD_INPUT = 2


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--prefix", required=True, type=Path, help="expected install prefix of heli_2dof")
    parser.add_argument("--start", nargs="*", default=list(EXECUTABLES), help="executables to start (default: all)")
    args = parser.parse_args()

    from ament_index_python.packages import get_package_prefix, get_package_share_directory

    failures: list[str] = []
    prefix = Path(get_package_prefix(PACKAGE)).resolve()
    print(f"AMENT_PREFIX_PATH={os.environ.get('AMENT_PREFIX_PATH', '')}")
    print(f"get_package_prefix({PACKAGE!r}) = {prefix}")
    if prefix != args.prefix.resolve():
        failures.append(f"package prefix is {prefix}, expected {args.prefix.resolve()}")

    share = Path(get_package_share_directory(PACKAGE))
    for rel in ("package.xml", "config/paper.yaml", "launch/heli.launch.py"):
        if not (share / rel).is_file():
            failures.append(f"missing {share / rel}")

    paths = {}
    for exe in EXECUTABLES:
        path = prefix / "lib" / PACKAGE / exe
        paths[exe] = path
        if not path.is_file() or not os.access(path, os.X_OK):
            failures.append(f"{exe}: {path} missing or not executable")
            continue
        first = path.read_text(errors="replace").splitlines()[0]
        interpreter = first[2:].strip().split()[0] if first.startswith("#!") else ""
        if not interpreter or not os.access(interpreter, os.X_OK):
            failures.append(f"{exe}: bad interpreter line {first!r}")
        print(f"ok   {exe}: {path} ({first})")

    # Python in the sourced workspace must import the installed copy (run outside the source
    # tree: ``python -c`` puts the working directory first on sys.path).
    where = subprocess.run([sys.executable, "-c", f"import {PACKAGE}; print({PACKAGE}.__file__)"],
                           capture_output=True, text=True, timeout=60, cwd=prefix)
    imported = Path(where.stdout.strip()).resolve() if where.returncode == 0 else None
    if imported is None or prefix not in imported.parents:
        failures.append(f"import {PACKAGE} resolves to {imported or where.stderr.strip()}, not under {prefix}")
    else:
        print(f"ok   import {PACKAGE}: {imported}")

    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    env.setdefault("ROS_DOMAIN_ID", str(92 + os.getpid() % 10))  # private, apart from the tests' 60-91
    procs = {exe: subprocess.Popen([str(paths[exe]), "--ros-args", "-p", "bogus:=1"], env=env,
                                   stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
             for exe in args.start if paths.get(exe, Path()).is_file()}
    for exe, proc in procs.items():
        try:
            out, _ = proc.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, _ = proc.communicate()
            failures.append(f"{exe}: still running after 60 s with an unknown parameter")
            continue
        last = out.strip().splitlines()[-1] if out.strip() else ""
        if proc.returncode != EXIT_BAD_INPUT or "bogus" not in out:
            failures.append(f"{exe}: expected exit {EXIT_BAD_INPUT} naming 'bogus', got {proc.returncode}: {last}")
        else:
            print(f"ok   {exe} starts: exit {proc.returncode} ({last})")

    for text in failures:
        print(f"FAIL {text}", file=sys.stderr)
    print("colcon check: " + ("FAILED" if failures else "all executables found and started"))
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
