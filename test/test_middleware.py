"""The packaged Fast DDS profile (heli_2dof.ros.middleware, docs/nodes.md "Middleware settings")."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from heli_2dof.ros import middleware as mw
from heli_2dof.ros.launcher import graph_env
from heli_common.errors import HeliInputError

#: Starts a participant and a writer, as every node does: Fast DDS reads the profile then.
PARTICIPANT = """
import rclpy
from sensor_msgs.msg import JointState
rclpy.init()
node = rclpy.create_node("heli_profile_check")
node.create_publisher(JointState, "/heli/profile_check", 10)
node.destroy_node()
rclpy.shutdown()
print("participant ok")
"""


def clean_env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in (*mw.PROFILE_ENVS, mw.SWITCH_ENV, "RMW_IMPLEMENTATION")}
    env.update(extra)
    return env


def test_the_profile_is_set_unless_the_caller_chose_otherwise() -> None:
    env = clean_env()
    assert mw.use_profile(env) == str(mw.PROFILE) and env[mw.PROFILE_ENV] == str(mw.PROFILE)
    assert mw.PROFILE.is_file()
    for extra in ({mw.PROFILE_ENV: "/my/profile.xml"}, {"FASTDDS_DEFAULT_PROFILES_FILE": "/my/profile.xml"},
                  {mw.SWITCH_ENV: "off"}, {"RMW_IMPLEMENTATION": "rmw_cyclonedds_cpp"}):
        env = clean_env(**extra)
        assert mw.use_profile(env) is None, extra
        assert env.get(mw.PROFILE_ENV) == extra.get(mw.PROFILE_ENV), extra  # the caller's, or none
    assert mw.use_profile(clean_env(RMW_IMPLEMENTATION="rmw_fastrtps_cpp", **{mw.SWITCH_ENV: "on"}))


def test_a_bad_switch_is_bad_input_naming_it(monkeypatch, capsys) -> None:
    with pytest.raises(ValueError, match=r"HELI_DDS_PROFILE='sometimes': expected on or off"):
        mw.use_profile(clean_env(**{mw.SWITCH_ENV: "sometimes"}))
    monkeypatch.setenv(mw.SWITCH_ENV, "sometimes")
    with pytest.raises(HeliInputError, match="HELI_DDS_PROFILE"):
        graph_env(domain_id=0)
    from heli_2dof.ros import container

    assert container.main(["--nodes", "plant_sim"]) == 2  # before rclpy starts
    assert "HELI_DDS_PROFILE='sometimes'" in capsys.readouterr().err


def test_heli_runs_graph_gets_the_profile(monkeypatch) -> None:
    for k in (*mw.PROFILE_ENVS, mw.SWITCH_ENV):
        monkeypatch.delenv(k, raising=False)
    assert graph_env(domain_id=0)[mw.PROFILE_ENV] == str(mw.PROFILE)
    monkeypatch.setenv(mw.PROFILE_ENV, "/my/profile.xml")
    assert graph_env(domain_id=0)[mw.PROFILE_ENV] == "/my/profile.xml"


def _participant(profile: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", PARTICIPANT], env=clean_env(**{mw.PROFILE_ENV: str(profile)}),
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, timeout=60)


def test_fast_dds_reads_the_packaged_profile_without_an_error(tmp_path) -> None:
    ok = _participant(mw.PROFILE)
    assert ok.returncode == 0 and "participant ok" in ok.stdout, ok.stdout
    assert "XMLPARSER" not in ok.stdout and "Error" not in ok.stdout, ok.stdout  # Fast DDS logs to stdout
    # The check can fail: a misspelt element is reported by Fast DDS's parser.
    bad = tmp_path / "bad.xml"
    bad.write_text(mw.PROFILE.read_text().replace("nackSupressionDuration", "nackSuppressionDuration"))
    broken = _participant(bad)
    assert "XMLPARSER" in broken.stdout and "nackSuppressionDuration" in broken.stdout, broken.stdout
