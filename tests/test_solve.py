"""``ehss show --solve KEY``: the bound it finds is the feasibility boundary of the demand check,
feasible just inside and infeasible just outside."""

import json
import math

import pytest

from ehss_jax.cli import main
from ehss_jax.show import demand, resolve, solve


def _feasible(name, ov):
    return demand(resolve(name, ov)[1])["feasible"]


@pytest.mark.parametrize("name", ["fig4.13", "fig4.10"])
def test_the_solved_values_sit_on_the_feasibility_boundary(name):
    scn = resolve(name, {})[1]
    f = solve(scn, "reference.frequency")["value"]
    a = solve(scn, "reference.amplitude")["value"]
    u = solve(scn, "plant.u_max")["value"]
    for key, v, inside, outside in (("reference.frequency", f, 0.999, 1.001), ("reference.amplitude", a, 0.999, 1.001),
                                    ("plant.u_max", u, 1.001, 0.999)):
        assert 0 < v < math.inf, key
        assert _feasible(name, {key: v * inside}) and not _feasible(name, {key: v * outside}), (key, v)
    # Every lower frequency is feasible too (a scan here, independent of the solver's grid).
    assert all(_feasible(name, {"reference.frequency": f * x}) for x in (0.01, 0.1, 0.3, 0.6, 0.9))


def test_solve_on_the_cli(capsys, refused, tmp_path):
    assert main(["show", "fig4.13", "--solve", "plant.u_max", "--json"]) == 0
    s = json.loads(capsys.readouterr().out)["solve"]
    assert s["key"] == "plant.u_max" and s["direction"] == "min"
    assert main(["show", "fig4.13", "--solve", "plant.u_max"]) == 0
    assert f"{1e3 * s['value']:.6g} mA" in capsys.readouterr().out
    refused(["show", "fig4.13", "--solve", "controller.W"], tmp_path / "x", "allowed: reference.frequency")
    refused(["show", "fig4.16-tv", "--solve", "plant.u_max"], tmp_path / "x", "not a sine")
