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


def test_d_max_is_a_design_constant_unless_the_oracle_is_asked_for():
    from ehss_jax.scenarios import build

    # The figure's nominal amplitude, whatever the disturbance is set to.
    assert float(build("fig4.6", {"disturbance.amplitude": "0.05"}).controller.d_max) == 0.1
    assert float(build("fig4.17-smc", {"controller.kind": "bs_tv"}).controller.d_max) == 0.3
    assert float(build("fig4.6", {"disturbance.amplitude": "0.05", "controller.d_max": "0.2"}).controller.d_max) == 0.2
    assert float(build("fig4.6").controller.d_max) == 0.1
    # The oracle, explicitly: the true |amplitude|.
    assert float(build("fig4.6", {"disturbance.amplitude": "-0.05", "controller.d_max": "true"}).controller.d_max) == 0.05
    assert float(build("fig5.2", {"disturbance.amplitude": "0.2", "observer.d_max": "true"}).observer.d_max) == 0.2
    assert float(build("fig5.2", {"disturbance.amplitude": "0.2"}).observer.d_max) == 0.1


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
    (["simulate", "fig4.6", "--set", "observer.omega=500"], "runs no observer"),
    (["simulate", "fig5.2-hg", "--set", "observer.omega=-5"], "observer.omega"),
    (["simulate", "fig5.2-hg", "--set", "sensor.noise_std=-1e-5"], "sensor.noise_std"),
    (["simulate", "fig5.2-hg", "--set", "observer.kind=kalman"], "allowed"),
    (["simulate", "fig5.2", "--set", "observer.omega=500"], "unknown key"),
    (["simulate", "fig6.18", "--set", "contact.v0=0"], "contact.v0"),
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


def test_observer_and_adaptive_metrics_in_json(capsys):
    from ehss_jax.metrics import ADAPTIVE_METRIC_NAMES, OBSERVER_METRIC_NAMES

    base = ["--json", "--set", "sim.ts=1e-4", "--set", "sim.t_final=0.2"]
    assert main(["simulate", "fig5.2-hg", *base, "--set", "sensor.noise_std=1e-5"]) == 0
    m = json.loads(capsys.readouterr().out)["metrics"]
    assert tuple(m) == METRIC_NAMES + OBSERVER_METRIC_NAMES
    assert main(["simulate", "fig6.9-hg", *base]) == 0
    m = json.loads(capsys.readouterr().out)["metrics"]
    assert tuple(m) == METRIC_NAMES + OBSERVER_METRIC_NAMES + ADAPTIVE_METRIC_NAMES
    assert isinstance(m["theta_final"], list) and len(m["theta_final"]) == 5  # 4 of the law, 1 of the observer
    assert m["theta_max_abs"] >= max(abs(v) for v in m["theta_final"])
    # An observer can be put on any law: here on the chapter 4 time-varying law.
    assert main(["simulate", "fig4.6", *base, "--set", "observer.kind=high_gain"]) == 0
    assert tuple(json.loads(capsys.readouterr().out)["metrics"]) == METRIC_NAMES + OBSERVER_METRIC_NAMES


def test_list_names_chapter_5_and_6_figures():
    for fig in [f"fig5.{i}" for i in range(2, 8)] + [f"fig6.{i}" for i in (2, 3, 4, 5, 6, 7)] + \
               [f"fig6.{i}" for i in range(9, 17)] + ["fig6.18", "fig6.19", "fig6.20", "fig6.21a", "fig6.21c"]:
        assert fig in REGISTRY, fig
    assert REGISTRY["fig5.2"].observer == "thesis" and REGISTRY["fig5.2-hg"].observer == "high_gain"


def test_observer_plot_shows_estimates(tmp_path):
    import numpy as np

    plot, traj = tmp_path / "p.png", tmp_path / "t.npz"
    assert main(["simulate", "fig6.9-hg", "--set", "sim.ts=1e-4", "--set", "sim.t_final=0.2",
                 "--plot", str(plot), "--save-trajectory", str(traj)]) == 0
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    data = np.load(traj)
    assert data["x_hat"].shape == data["x"].shape and data["theta"].shape[1] == 5


def test_show_names_each_kind_as_set_takes_it():
    """``ehss show`` gives ``controller.kind``, ``observer.kind`` and ``disturbance.kind`` as the
    names ``--set`` accepts (``smc``, not ``SlidingModeClassical``): for every scenario, setting
    them back builds the same components."""
    from ehss_jax.scenarios import build
    from ehss_jax.show import resolve

    for name in REGISTRY:
        params, scn = resolve(name)
        kinds = {k: params[k]["value"] for k in ("controller.kind", "observer.kind", "disturbance.kind") if k in params}
        again = build(name, kinds)
        for part in ("controller", "observer", "disturbance"):
            assert type(getattr(again, part)) is type(getattr(scn, part)), (name, part, kinds)
        assert params["controller.kind"]["meaning"] == f"the law ({type(scn.controller).__name__})"
