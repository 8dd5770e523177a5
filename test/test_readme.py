"""The README's examples do what the README says.

The ``heli sim`` examples are run (shortened to half a second of simulated time, which is
where a diverging example fails: the mixed-sign one left its bounds at 0.02 s), in process,
into a temporary folder; the ``ros2 run`` block, which needs the ROS 2 CLI, is read.
"""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def bash_blocks(text: str) -> list[str]:
    return re.findall(r"```bash\n(.*?)```", text, re.S)


def commands(block: str) -> list[str]:
    """The block's commands, continuation lines joined, comments dropped."""
    joined = re.sub(r"\\\n\s*", " ", block)
    return [line.split(" #")[0].strip() for line in joined.splitlines() if line.strip() and not line.startswith("#")]


SIM_EXAMPLES = [c for b in bash_blocks(README) for c in commands(b) if c.startswith(".venv/bin/heli sim ")]


def test_the_readme_has_heli_sim_examples():
    assert len(SIM_EXAMPLES) >= 3, SIM_EXAMPLES


@pytest.mark.parametrize("command", SIM_EXAMPLES)
def test_heli_sim_example_completes(command, tmp_path, capsys):
    from heli_2dof.cli.main import main

    argv = shlex.split(command)[1:]
    i = argv.index("--bag")
    argv[i + 1] = str(tmp_path / Path(argv[i + 1]).name)
    code = main([*argv, "--set", "plant_sim.duration_s=0.5"])
    out = capsys.readouterr()
    assert code == 0, out.out[-1500:] + out.err[-1500:]


def test_the_reproducible_ros2_run_block_sets_no_parameter_while_running():
    """A ``ros2 param set`` races the run's start, so a block that says its run is the same on
    any machine sets every parameter at start-up."""
    (block,) = [b for b in bash_blocks(README) if "the same on any machine" in b]
    racing = [c for c in commands(block) if re.search(r"(^|\s|;)ros2 param set\b", c)]
    assert racing == [], racing
    assert any(c.startswith("ros2 run heli_2dof plant_sim ") for c in commands(block))
