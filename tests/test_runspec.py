"""The shared run path: tune and bench held to the sweep's refusals (the same draw checks,
the same schema), and run folders that one process writes at a time."""

import os
import subprocess
import sys

import pytest

from ehss_jax.cli import main

TUNE = """
scenario = "fig4.10"
controller = "bs_tv"
n_train = 4
n_test = 4
[set]
"sim.ts" = 1e-4
"sim.t_final" = 0.02
{sample}
[tune]
steps = 1
[tune.params."controller.lam_max"]
low = 5.0
high = 200.0
[[tune.objective]]
metric = "rms_error"
"""

BAD_SAMPLES = [
    # An untruncated normal on a mass draws negative masses.
    ('[sample."plant.mt"]\ndist = "normal"\nmean = 70.0\nstd = 2000.0', "sample.plant.mt: draw"),
    # Uniform stiffness errors below -kl: the true plant has negative stiffness.
    ('[sample."plant.dkl"]\ndist = "uniform"\nlow = -20000.0\nhigh = 0.0', "kl + dkl"),
    # Seeds are drawn per sample from the seed: a distribution over one would be overwritten.
    ('[sample."disturbance.seed"]\ndist = "uniform"\nlow = 0.0\nhigh = 100.0', "sample.disturbance.seed"),
]


@pytest.mark.parametrize("sample,needle", BAD_SAMPLES)
def test_tuning_draws_are_refused_like_the_sweeps(tmp_path, capsys, sample, needle):
    cfg = tmp_path / "t.toml"
    cfg.write_text(TUNE.format(sample=sample))
    out = tmp_path / "run"
    assert main(["tune", str(cfg), "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err, err
    assert not out.exists()
    # The sweep refuses the same distribution with the same rule.
    sweep = tmp_path / "s.toml"
    sweep.write_text('scenario = "fig4.10"\nn_samples = 16\n[set]\n"sim.ts" = 1e-4\n"sim.t_final" = 0.02\n' + sample)
    assert main(["sweep", str(sweep), "--out", str(tmp_path / "sw"), "--no-progress"]) == 2
    assert needle.split(":")[0] in capsys.readouterr().err


def test_sensor_seed_is_not_a_tuning_distribution(tmp_path, capsys):
    cfg = tmp_path / "t.toml"
    cfg.write_text(TUNE.format(sample='[sample."sensor.seed"]\ndist = "uniform"\nlow = 0.0\nhigh = 100.0')
                   .replace('controller = "bs_tv"', 'controller = "bs_tv"\n').replace(
                       '"sim.t_final" = 0.02', '"sim.t_final" = 0.02\n"observer.kind" = "high_gain"'))
    assert main(["tune", str(cfg), "--out", str(tmp_path / "r"), "--no-progress"]) == 2
    assert "sample.sensor.seed" in capsys.readouterr().err


def test_a_bench_condition_may_not_override_a_gain_set(tmp_path, capsys):
    (tmp_path / "g.toml").write_text('[set]\n"controller.lam_max" = 40.0\n"controller.eps1" = 2.0\n')
    (tmp_path / "b.toml").write_text(
        'controllers = ["bs_tv"]\nn_samples = 2\n[gains]\nbs_tv = { tuned = "g.toml" }\n'
        '[[condition]]\nname = "c"\nscenario = "fig4.10"\n[condition.set]\n"sim.ts" = 1e-4\n'
        '"sim.t_final" = 0.02\n"controller.lam_max" = 35.0\n')
    assert main(["bench", str(tmp_path / "b.toml"), "--out", str(tmp_path / "r"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "controller.lam_max" in err and "gains.bs_tv.tuned" in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("path", ["/dev/zero", "FOLDER"])
def test_a_set_file_must_be_a_regular_file(tmp_path, capsys, path):
    path = str(tmp_path) if path == "FOLDER" else path
    assert main(["simulate", "fig4.10", "--set-file", path]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and ("regular file" in err or "cannot read" in err), err


def test_a_toml_file_over_the_size_limit_is_refused(tmp_path, capsys):
    big = tmp_path / "big.toml"
    big.write_text("# " + "x" * 10_000_001 + "\n[set]\n")
    assert main(["simulate", "fig4.10", "--set-file", str(big)]) == 2
    assert "10 MB" in capsys.readouterr().err


def test_a_locked_tune_folder_is_refused(tmp_path):
    """A second writer of a tuning folder is refused while the first holds its lock."""
    from ehss_jax.runspec import lock

    out = tmp_path / "run"
    out.mkdir()
    (out / "config.toml").write_text("")
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time\nfrom ehss_jax.runspec import lock\n"
                               f"lock({str(out)!r}); print('held', flush=True); time.sleep(60)"],
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        from ehss_jax.errors import ConfigError

        with pytest.raises(ConfigError, match="another ehss process"):
            lock(str(out))
    finally:
        holder.kill()
        holder.wait()
    lock(str(out))  # free again once the holder is gone
    assert os.path.exists(out / ".lock")


def test_one_paired_rule():
    import numpy as np

    from ehss_jax.runspec import scores, wins

    a = scores([1.0, 2.0, 5.0, np.nan, 3.0], [False, False, True, False, True])
    b = scores([2.0, 1.0, 1.0, 4.0, 3.0], [False, False, False, False, True])
    # a wins, b wins, a diverged, a's value not finite, both diverged: a tie.
    np.testing.assert_array_equal(wins(a, b), [1.0, 0.0, 0.0, 0.0, 0.5])
