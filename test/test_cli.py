"""The real `heli` command: bad input exits 2 with a one-line reason and leaves no bag."""

import subprocess
import sys

import pytest

from heli_2dof.sim.config import apply_overrides, load_config, parse_override
from heli_common.errors import ConfigError
from test.helpers import PAPER, ROOT, duplicated_key_config, heli





def test_set_parses_yaml_values_and_nested_names():
    cfg = apply_overrides(load_config(PAPER), [
        "plant_sim.omega=[-1.0,1.0]", "plant_sim.delta_g=0.2",
        "fault_injector.faults.paper_bias.start_s=3.0",
    ])
    assert cfg["plant_sim"]["omega"] == [-1.0, 1.0]
    assert cfg["plant_sim"]["delta_g"] == 0.2
    assert cfg["fault_injector"]["faults"]["paper_bias"]["start_s"] == 3.0
    assert load_config(PAPER)["plant_sim"]["omega"] == [1.0, 1.0]  # the file's copy is untouched
    with pytest.raises(ConfigError, match="unknown node 'plant'"):
        parse_override("plant.omega=[1,1]")
    with pytest.raises(ConfigError, match="expected NODE.PARAM=VALUE"):
        parse_override("plant_sim.omega")


@pytest.mark.parametrize(("args", "needle"), [
    (["--set", "plant_sim.omgea=[1.0,1.0]"], "plant_sim: unknown key 'omgea'"),
    (["--set", "plant_sim.omega=[1.0]"], "plant_sim.omega: expected 2 nonzero finite numbers"),
    (["--set", "plant_sim.omega=[1.0,0.0]"], "plant_sim.omega: expected 2 nonzero"),
    (["--set", "adaptive_controller.k1=[25.0,-1.0]"], "adaptive_controller.k1: expected 2 positive"),
    (["--set", "adaptive_controller.lambda=.nan"], "adaptive_controller.lambda: expected a finite number"),
    (["--set", "adaptive_controller.gamma=0"], "adaptive_controller.gamma: expected a positive number"),
    (["--set", "reference.amplitude_deg=[10.0,.inf]"], "reference.amplitude_deg"),
    (["--set", "fault_injector.faults.paper_bias.start_s=-1"], "fault_injector.faults.paper_bias.start_s"),
    (["--rate", "-5"], "--rate: expected a number in [0.001, 1000000.0], got -5"),
])
@pytest.mark.slow
def test_bad_input_exits_2_with_one_line_and_no_bag(tmp_path, args, needle):
    bag = tmp_path / "bag"
    r = heli("sim", "--config", PAPER, "--mode", "sampled", "--duration", "0.1", "--bag", str(bag), *args)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], r.stderr
    assert "Traceback" not in r.stderr
    assert not (bag / "metadata.yaml").exists()


@pytest.mark.slow
def test_missing_and_broken_config_files(tmp_path):
    r = heli("sim", "--config", str(tmp_path / "nope.yaml"), "--mode", "sampled", "--bag", str(tmp_path / "b"))
    assert r.returncode == 2 and "no such file" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    bad = tmp_path / "bad.yaml"
    bad.write_text("plant_sim: [unclosed\n")
    r = heli("sim", "--config", str(bad), "--mode", "sampled", "--bag", str(tmp_path / "b"))
    assert r.returncode == 2 and "not valid YAML" in r.stderr
    odd = tmp_path / "odd.yaml"
    odd.write_text("plant_sim:\n  omega: [1, 1]\n")
    r = heli("sim", "--config", str(odd), "--mode", "sampled", "--bag", str(tmp_path / "b"))
    assert r.returncode == 2 and "ros__parameters" in r.stderr
    assert not (tmp_path / "b").exists()


@pytest.mark.slow
def test_usage_errors_exit_2(tmp_path):
    r = heli("sim", "--config", PAPER, "--mode", "fast", "--bag", str(tmp_path / "b"))
    assert r.returncode == 2 and "invalid choice" in r.stderr
    r = heli("analyze", str(tmp_path / "missing_bag"))
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1


@pytest.mark.slow
def test_sim_writes_bag_and_prints_metrics_and_refuses_overwrite(tmp_path):
    bag = tmp_path / "lqr"
    r = heli("sim", "--config", PAPER, "--mode", "sampled", "--controller", "lqr", "--duration", "6", "--bag", str(bag))
    assert r.returncode == 0, r.stderr
    assert (bag / "metadata.yaml").is_file() and (bag / "lqr_0.mcap").is_file()
    assert "pitch" in r.stdout and "yaw" in r.stdout
    r2 = heli("sim", "--config", PAPER, "--mode", "sampled", "--controller", "lqr", "--duration", "1", "--bag", str(bag))
    assert r2.returncode == 2 and "already exists" in r2.stderr
    r3 = heli("analyze", str(bag), "--json")
    assert r3.returncode == 0 and '"pitch"' in r3.stdout


def test_failed_run_exits_1_but_keeps_its_bag(tmp_path):
    # The paper's gains sampled at 1 kHz diverge (docs/design.md section 3): the run stops at
    # the state bounds, the bag is complete and finite, and the exit status is 1.
    bag = tmp_path / "diverge"
    r = heli("sim", "--config", PAPER, "--mode", "sampled", "--rate", "1000", "--duration", "1", "--bag", str(bag))
    assert r.returncode == 1, r.stderr
    assert "bounds" in r.stderr
    assert (bag / "metadata.yaml").is_file()


def test_heli_sim_loads_only_what_it_uses(tmp_path):
    """Lean start-up: a sampled `heli sim` with a bag loads neither rclpy (heli_bag.cdr
    serialises the messages) nor scipy.linalg (numba's BLAS probe imported it: 0.14 to 0.21 s;
    numba itself imports the scipy package), matplotlib or dask."""
    code = ("import sys\nfrom heli_2dof.cli.main import main\n"
            f"code = main(['sim', '--config', {str(ROOT / 'config' / 'realtime.yaml')!r}, '--mode', 'sampled', "
            f"'--duration', '0.2', '--bag', {str(tmp_path / 'bag')!r}])\n"
            "print(code, *sorted(m for m in ('rclpy', 'scipy.linalg', 'matplotlib', 'dask') if m in sys.modules))\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split()[-1] == "0", r.stdout  # exit status 0, and none of them imported


def test_an_lqr_design_still_imports_scipy_after_the_kernels_load():
    """The BLAS probe is skipped only while numba loads its CPU target: scipy.linalg
    imports as usual afterwards (the LQR designs use it)."""
    code = ("import heli_common.jit, sys\nassert 'scipy.linalg' not in sys.modules\n"
            "import scipy.linalg\nprint(scipy.linalg.solve_discrete_are.__name__)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert r.returncode == 0 and r.stdout.strip() == "solve_discrete_are", r.stderr


REALTIME = ROOT / "config" / "realtime.yaml"


@pytest.mark.parametrize("kind", ["section", "key"])
@pytest.mark.parametrize("command", ["sim", "run", "sweep", "paper", "replay"])
def test_duplicate_yaml_keys_are_refused_naming_the_key_and_both_lines(tmp_path, capsys, command, kind):
    from heli_2dof.cli.main import main

    path, key, first, second = duplicated_key_config(tmp_path, kind)
    out = tmp_path / "out"
    argv = {
        "sim": ["sim", "--config", str(path), "--mode", "sampled", "--duration", "0.1", "--bag", str(out)],
        "run": ["run", "--config", str(path), "--lockstep", "--duration", "0.1", "--bag", str(out)],
        "sweep": ["sweep", "--config", str(path), "--scenarios", "2", "--seed", "0", "--duration", "2",
                  "--onset", "1,1.5", "--workers", "1", "--out", str(out)],
        "paper": ["paper", "--config", str(path), "--duration", "0.1", "--out", str(out)],
        "replay": ["replay", str(tmp_path / "no_bag"), "--through", "adaptive", "--config", str(path)],
    }[command]
    assert main(argv) == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert f"duplicate key {key!r} at {path}:{second} (first at {path}:{first})" in lines[0], lines[0]
    assert not out.exists()


def test_duplicate_keys_in_a_set_value_are_refused():
    with pytest.raises(ConfigError, match=r"--set fault_injector.faults: duplicate key 'a' at line 1 \(first at line 1\)"):
        parse_override("fault_injector.faults={a: {type: bias}, a: {type: loe}}")
    assert parse_override("plant_sim.omega=[1.0, 1.0]")[2] == [1.0, 1.0]


def test_yaml_nested_deeper_than_the_limit_is_refused_in_one_line(tmp_path, capsys):
    from heli_2dof.cli.main import main
    from heli_common import yamlio

    deep = "[" * (yamlio.MAX_DEPTH + 1) + "]" * (yamlio.MAX_DEPTH + 1)
    assert yamlio.load("[" * yamlio.MAX_DEPTH + "]" * yamlio.MAX_DEPTH) is not None  # the limit itself passes
    with pytest.raises(ConfigError, match=f"--set plant_sim.omega: lists or mappings nested deeper than "
                                          f"{yamlio.MAX_DEPTH} levels"):
        apply_overrides(load_config(PAPER), [f"plant_sim.omega={'[' * 500 + ']' * 500}"])  # was a RecursionError
    cfg = tmp_path / "deep.yaml"
    cfg.write_text(f"plant_sim:\n  ros__parameters:\n    omega: {deep}\n")
    assert main(["sim", "--config", str(cfg), "--mode", "sampled", "--bag", str(tmp_path / "b")]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and f"{cfg}': lists or mappings nested deeper than" in lines[0], lines


@pytest.mark.parametrize("value", ["[1.0]", "{type: sine}"])
def test_set_type_to_a_list_or_mapping_is_a_validation_error(value):
    from heli_2dof.sim.scenario import build_scenario

    for key in ("reference.type", "fault_injector.faults.paper_bias.type"):
        cfg = apply_overrides(load_config(PAPER), [f"{key}={value}"])  # was a TypeError (unhashable)
        with pytest.raises(ConfigError, match=f"{key}: expected one of"):
            build_scenario(cfg, "adaptive", mode="sampled", duration_s=0.1)


def test_paper_out_that_cannot_be_created_is_bad_input(tmp_path, capsys):
    from heli_2dof.cli.main import main

    blocker = tmp_path / "afile"
    blocker.write_text("x")
    assert main(["paper", "--out", str(blocker / "sub"), "--duration", "0.1"]) == 2  # was NotADirectoryError
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and f"--out {str(blocker / 'sub')!r}: cannot create the folder" in lines[0], lines
    assert "Not a directory" in lines[0] and blocker.read_text() == "x"
