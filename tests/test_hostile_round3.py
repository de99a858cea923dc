"""Issue 38 (hostile input, round three), the faults fixed so far: integers too big for a float,
unbounded budgets, denormal limits, front limits whose names collide, and a rank_by objective on
a metric the bench does not measure. Each refused in one line, exit 2, nothing written."""

import pytest

from ehss_jax.errors import ConfigError
from ehss_jax.tune import config as C

HUGE = 10 ** 400

TUNE = {"scenario": "fig4.6", "controller": "smc", "n_train": 2, "n_test": 2, "set": {"sim.t_final": 0.1},
        "tune": {"method": "cmaes", "budget": 8, "baseline": "none",
                 "params": {"controller.W": {"low": 1e5, "high": 1e9}}, "objective": [{"metric": "rms_error"}]}}


def _tune(**tune):
    raw = {**TUNE, "tune": {**TUNE["tune"], **tune}}
    return C.parse(raw, "", "t")


@pytest.mark.parametrize("tune,needle", [
    ({"constraint": [{"metric": "control_effort", "max": HUGE}]}, "tune.constraint[0].max"),
    ({"constraint": [{"metric": "control_effort", "max": 5e-324}]}, "tune.constraint[0].max"),
    ({"front": {"metric": "control_effort", "limits": [1.0, HUGE]}}, "tune.front.limits[1]"),
    ({"front": {"metric": "control_effort", "limits": [1e-300]}}, "tune.front.limits[0]"),
    ({"front": {"metric": "control_effort", "limits": [1.0, 1.0000001]}}, "both named '1'"),
    ({"budget": HUGE}, "tune.budget"),
    ({"budget": 10 ** 9}, "tune.budget"),
])
def test_tune_numbers_refused_in_one_line(tune, needle):
    with pytest.raises(ConfigError) as e:
        _tune(**tune)
    msg = str(e.value)
    assert needle in msg and "\n" not in msg and len(msg) < 400, msg


def test_limits_in_range_still_parse():
    cfg = _tune(front={"metric": "control_effort", "limits": [1e-6, 1.0, 1.001]})
    assert cfg.front.limits == (1e-6, 1.0, 1.001)


BENCH = """
name = "h"
controllers = ["bs_tv", "smc"]
n_samples = 2
{extra}

[[condition]]
name = "c"
scenario = "fig4.6"
[condition.set]
"sim.t_final" = 0.1
"""


@pytest.mark.parametrize("extra,flags,needle", [
    ("[tune]\nmethod = \"cmaes\"\nbudget = " + str(HUGE) + "\n[tune.params.bs_tv.\"controller.lam_max\"]\nlow = 5.0\n"
     "high = 50.0\n[tune.params.smc.\"controller.W\"]\nlow = 1e5\nhigh = 1e9\n[[tune.objective]]\nmetric = \"rms_error\"\n",
     ["--tune"], "tune.budget"),
    ('rank_by = "objective"\n[tune]\n[[tune.objective]]\nmetric = "est_rms_position"\n', [], "est_rms_position"),
])
def test_bench_inputs_refused(tmp_path, refused, extra, flags, needle):
    p = tmp_path / "b.toml"
    p.write_text(BENCH.format(extra=extra))
    refused(["bench", str(p), *flags, "--out", str(tmp_path / "out")], tmp_path / "out", needle)


def test_a_front_file_with_a_huge_limit_is_refused(tmp_path, refused):
    fd = tmp_path / "front-smc"
    fd.mkdir()
    (fd / "gains-1.toml").write_text('[set]\n"controller.W" = 1e7\n\n[front]\nmetric = "control_effort"\n'
                                     f'reduce = "mean"\nlevel = 0.0\nlabel = "mean(control_effort)"\npoint = "1"\n'
                                     f"limit = {HUGE}\n")
    p = tmp_path / "b.toml"
    p.write_text(BENCH.format(extra='[gains]\nsmc = { front = "front-smc/" }'))
    refused(["bench", str(p), "--out", str(tmp_path / "out")], tmp_path / "out", "[front].limit")
