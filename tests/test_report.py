"""Issue 11: what a scenario resolves to, the batch API's rules, units and nulls."""

import json
import math

import numpy as np
import pytest

from ehss_jax import PlantParams, build, build_batch, simulate_batch
from ehss_jax.cli import main
from ehss_jax.checks import numerical_warnings
from ehss_jax.scenarios import ConfigError


def _show(capsys, *args):
    capsys.readouterr()
    assert main(["show", *args, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_show_lists_every_parameter_with_value_unit_and_source(capsys):
    j = _show(capsys, "fig4.16-tv")
    p = j["parameters"]
    nominal = PlantParams()
    for f in ("B", "Vt", "gamma", "alpha", "k", "Ps", "Pr", "S", "b", "kl", "dkl", "mt", "u_max", "stroke"):
        entry = p[f"plant.{f}"]
        assert entry["value"] == pytest.approx(float(getattr(nominal, f)))
        assert entry["unit"] and entry["source"]
    assert p["plant.kl"]["unit"] == "N/m" and "Table 4.1" in p["plant.kl"]["source"]
    assert p["disturbance.amplitude"]["unit"] == "m/s"
    scn = build("fig4.16-tv")
    assert p["controller.lam_max"]["value"] == pytest.approx(float(scn.controller.lam_max))
    assert p["sim.n_steps"]["value"] == scn.n_steps
    # An untuned default says so; an override says where it came from.
    smc = _show(capsys, "fig4.16-smc", "--set", "controller.W=2e7")["parameters"]
    assert "untuned" in smc["controller.lam_s"]["source"]
    assert smc["controller.W"]["value"] == 2e7 and smc["controller.W"]["source"] == "--set"


def test_show_prints_what_a_sine_demands():
    """0.05 m at 17 Hz: A sqrt((kl + dkl - mt w^2)^2 + (b w)^2) / S against Pd, computed here."""
    import ehss_jax.show as S

    scn = build("fig4.13")
    d = S.demand(scn)
    p = PlantParams()
    w = 2 * math.pi * 17.0
    P = 0.05 * math.sqrt((12500 + 2500 - 70 * w * w) ** 2 + (590 * w) ** 2) / 1.5e-3
    assert d["peak_pressure_over_Pd"] == pytest.approx(P / float(p.Pd))
    assert d["peak_pressure_over_Pd"] == pytest.approx(0.88, abs=0.01)
    assert d["peak_flow_m3_s"] == pytest.approx(1.5e-3 * 0.05 * w)
    assert S.demand(build("fig4.16-tv")) is None  # a constant demands no flow in steady state


def test_build_batch_equals_the_cli_row_for_row(capsys):
    dkl = np.array([-2000.0, 500.0, 2400.0])
    amp = np.array([0.0, 0.15, 0.3])
    sets = {"sim.ts": 1e-4, "sim.t_final": 0.3, "controller.kind": "smc"}
    m = simulate_batch(build_batch("fig4.16-tv", {**sets, "plant.dkl": dkl, "disturbance.amplitude": amp}, 3))
    rows = m.to_dict()
    for i in range(3):
        capsys.readouterr()
        args = ["simulate", "fig4.16-tv", "--json"] + sum(
            (["--set", f"{k}={v}"] for k, v in {**sets, "plant.dkl": repr(float(dkl[i])),
                                                 "disturbance.amplitude": repr(float(amp[i]))}.items()), [])
        assert main(args) == 0
        cli = json.loads(capsys.readouterr().out)["metrics"]
        for k, v in cli.items():
            if v is None or isinstance(v, bool):
                assert rows[k][i] == v, k
            else:
                assert rows[k][i] == pytest.approx(v, rel=1e-12, abs=0), k
    table = m.to_table()
    assert table.num_rows == 3 and set(table.column_names) >= {"rms_error", "diverged", "diverged_cause"}


def test_build_batch_follows_the_cli_rules():
    b = build_batch("fig4.10", {"disturbance.amplitude": np.array([0.0, -0.2])}, 2)
    assert np.allclose(b.controller.d_max, 0.1)  # a design constant: the figure's amplitude
    b = build_batch("fig4.10", {"disturbance.amplitude": np.array([0.0, -0.2]), "controller.d_max": "true"}, 2)
    assert np.allclose(b.controller.d_max, [0.0, 0.2])  # the oracle, asked for
    assert np.allclose(build_batch("fig4.10", {"disturbance.amplitude": np.array([0.1, 0.2]),
                                               "controller.d_max": 0.5}, 2).controller.d_max, 0.5)
    for values, needle in (({"plant.mt": -1.0}, "plant.mt"), ({"plant.dkl": np.zeros(3)}, "length n = 2"),
                           ({"plant.dkl": np.array([-13000.0, 0.0])}, r"kl \+ dkl"),
                           ({"sim.ts": np.array([1e-4, 1e-5])}, "structural"), ({"plant.nope": 1.0}, "plant.nope"),
                           ({"plant.dmt": np.array([0.0, -80.0])}, "plant.dmt")):
        with pytest.raises(ConfigError, match=needle):
            build_batch("fig4.10", values, 2)


def test_a_window_never_reached_is_null_not_zero(capsys):
    capsys.readouterr()
    assert main(["simulate", "fig4.16-tv", "--set", "controller.kind=smc", "--set", "controller.lam_s=10",
                 "--set", "plant.dkl=-6000", "--set", "sim.ts=1e-4", "--set", "sim.t_final=2", "--json"]) == 0
    m = json.loads(capsys.readouterr().out)["metrics"]
    assert m["diverged"] and m["diverged_time"] < 2 * 0.7  # diverged before the window opened
    assert m["rms_error"] is None and m["max_abs_error_ss"] is None
    assert main(["simulate", "fig4.16-tv", "--set", "controller.kind=smc", "--set", "controller.lam_s=10",
                 "--set", "plant.dkl=-6000", "--set", "sim.ts=1e-4", "--set", "sim.t_final=2"]) == 0
    text = capsys.readouterr().out
    assert "rms_error            null" in text and "iae" in text and "mm s" in text
    assert "diverged_cause       2 (beyond the stroke)" in text


def test_numerical_warnings():
    w = numerical_warnings(build("fig4.16-tv", {"sim.ts": 1e-4, "sim.t_final": 2.0}))
    assert any("95 %" in x for x in w) and any("pure-sign" in x for x in w)
    # A 10 s horizon at 1e-5 with a boundary layer: nothing to say.
    assert numerical_warnings(build("fig4.16-tv", {"controller.phi": 100.0})) == []


def test_a_swept_amplitude_leaves_d_max_at_the_design_value_and_the_gains_say_which():
    from ehss_jax.runspec import make_batch
    from ehss_jax.show import gains_text, law_gains

    cols = {"disturbance.amplitude": np.array([0.0, 0.15, 0.3])}
    b = make_batch("fig4.10", {}, {}, cols, np.arange(3), 3, ["disturbance.amplitude"])
    assert np.allclose(b.controller.d_max, 0.1) and np.allclose(b.disturbance.amplitude, [0.0, 0.15, 0.3])
    assert "d_max=0.1," in gains_text(law_gains("fig4.10", "bs_tv", {}, ("disturbance.amplitude",)))
    oracle = {"controller.d_max": "true"}
    b = make_batch("fig4.10", oracle, {}, cols, np.arange(3), 3, ["disturbance.amplitude"])
    assert np.allclose(b.controller.d_max, [0.0, 0.15, 0.3])
    assert "d_max=true," in gains_text(law_gains("fig4.10", "bs_tv", oracle, ("disturbance.amplitude",)))
    # A law without the bound ignores it in a paired sweep, as any key it lacks.
    b = make_batch("fig4.10", {**oracle, "controller.kind": "smc"}, {}, cols, np.arange(3), 3,
                   ["disturbance.amplitude"], skip_missing=True)
    assert not hasattr(b.controller, "d_max")
