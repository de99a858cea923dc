import json
import os
import subprocess
import sys

import pytest

from ehss_jax.cli import main
from ehss_jax.metrics import METRIC_NAMES
from ehss_jax.scenarios import REGISTRY


def run_cli(args, cwd=None):
    return subprocess.run([sys.executable, "-m", "ehss_jax.cli", *args], capture_output=True, text=True,
                          cwd=cwd, timeout=600)


def test_simulate_json_has_exactly_the_metric_keys(capsys):
    rc = main(["simulate", "fig4.6", "--json", "--set", "sim.ts=1e-4", "--set", "sim.t_final=0.5",
               "--set", "disturbance.amplitude=0.05"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert out["scenario"] == "fig4.6"
    assert out["overrides"] == {"sim.ts": "1e-4", "sim.t_final": "0.5", "disturbance.amplitude": "0.05"}
    assert tuple(out["metrics"]) == METRIC_NAMES
    assert out["metrics"]["diverged"] is False


def test_d_max_follows_disturbance_amplitude():
    from ehss_jax.scenarios import build

    assert float(build("fig4.6", {"disturbance.amplitude": "0.05"}).controller.d_max) == 0.05
    assert float(build("fig4.6", {"disturbance.amplitude": "0.05", "controller.d_max": "0.2"}).controller.d_max) == 0.2
    assert float(build("fig4.6").controller.d_max) == 0.1


def test_list_names_every_scenario(capsys):
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    for name in REGISTRY:
        assert name in out
    for name in ("fig4.2", "fig4.13", "fig4.14-smcd", "fig4.15-tv", "fig4.17-smc"):
        assert name in REGISTRY


BAD = [
    (["simulate", "fig9.9"], "unknown scenario"),
    (["simulate", "fig4.6", "--set", "controller.nope=1"], "unknown key"),
    (["simulate", "fig4.6", "--set", "plant.mt=abc"], "not a number"),
    (["simulate", "fig4.6", "--set", "sim.ts=0"], "sim.ts"),
    (["simulate", "fig4.6", "--set", "sim.ts=20"], "sim.t_final"),
    (["simulate", "fig4.6", "--set", "plant.mt=-1"], "plant.mt"),
    (["simulate", "fig4.6", "--set", "plant.S=0"], "plant.S"),
    (["simulate", "fig4.6", "--set", "controller.eps1=0"], "controller.eps1"),
    (["simulate", "fig4.6", "--set", "sim.solver=rk99"], "allowed"),
    (["simulate", "fig4.6", "--set", "nokey"], "KEY=VALUE"),
    (["simulate", "fig4.6", "--set", "plant.dkl=-20000"], "plant.dkl"),
    (["simulate", "fig4.6", "--bogus"], "unrecognized"),
]


@pytest.mark.parametrize("args,needle", BAD, ids=[" ".join(a[1:]) for a, _ in BAD])
def test_bad_input_one_line_exit_2_nothing_written(tmp_path, args, needle):
    plot = tmp_path / "p.png"
    traj = tmp_path / "t.npz"
    r = run_cli([*args, "--plot", str(plot), "--save-trajectory", str(traj)], cwd=tmp_path)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert needle in lines[0]
    assert "Traceback" not in r.stderr
    assert r.stdout == ""
    assert not plot.exists() and not traj.exists()
    assert os.listdir(tmp_path) == []


def test_plot_and_trajectory_written(tmp_path):
    plot, traj = tmp_path / "p.png", tmp_path / "t.npz"
    rc = main(["simulate", "fig4.14-smcd", "--set", "sim.ts=1e-4", "--set", "sim.t_final=0.3",
               "--plot", str(plot), "--save-trajectory", str(traj)])
    assert rc == 0
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    import numpy as np

    data = np.load(traj)
    assert data["x"].shape[1] == 3 and data["t"][-1] == pytest.approx(0.3)
