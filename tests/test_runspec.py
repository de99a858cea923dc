"""The shared run path: tune and bench held to the sweep's refusals (the same draw checks,
the same schema), and run folders that one process writes at a time."""

import math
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
method = "gradient"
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


def test_more_devices_than_cores_is_refused(tmp_path):
    """Without XLA_FLAGS the CPU is split into one host device per core at most, so a count
    beyond the cores is refused in one line (before, 1000 host devices were made and ran)."""
    cfg = tmp_path / "s.toml"
    cfg.write_text('scenario = "fig4.10"\n[set]\n"sim.ts" = 1e-4\n"sim.t_final" = 0.02\n')
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    n = (os.cpu_count() or 1) + 1
    r = subprocess.run([sys.executable, "-m", "ehss_jax.cli", "sweep", str(cfg), "--devices", str(n), "--dry-run"],
                       capture_output=True, text=True, env=env)
    assert r.returncode == 2, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and f"--devices: {n}" in r.stderr


def _checkpoint_state(cfg, **over):
    import dataclasses

    import jax.numpy as jnp

    from ehss_jax.tune.methods import GradientState
    from ehss_jax.tune.run import build_optimizer

    u = jnp.full(len(cfg.params), 0.5)
    # Shaped as a real step's: the estimate's record and a history row (what the checkpoint
    # reader checks).
    info = {"objective": 0.1, "grad_norm": 0.1, "grad_snr": 2.0, "n_masked": 0, "n_grad_dropped": 0}
    state = GradientState(step=1, steps=cfg.steps, budget=None, seed=0, u=u, g=(0.1,), info=info,
                          opt_state=build_optimizer(cfg).init(u), J=0.1, scale=1.0,
                          history=({"step": 0, "fpe": 4.0, "rollouts": 4, "skipped": False, "grad_norm": math.inf},),
                          curve=(), wall_s=1.0, train_initial=0.1, rollouts=4,
                          grad_rollouts=4, fd_rollouts=0, best_J=0.1, best_u=(0.5,), best_step=0, fd_first=math.inf)
    return dataclasses.replace(state, **over)


def _tune_cfg(tmp_path, steps=1):
    import tomllib

    from ehss_jax.tune.config import parse

    text = TUNE.format(sample="").replace("steps = 1", f"steps = {steps}")
    (tmp_path / "t.toml").write_text(text)
    return parse(tomllib.loads(text), text)


def test_a_checkpoint_keeps_non_finite_numbers(tmp_path):
    """A gradient check that is not finite (inf) survives the checkpoint, so the run resumes
    (before, inf became null and the resume failed comparing None with a float)."""
    import jax.numpy as jnp

    from ehss_jax.tune.run import _load_checkpoint, _save_checkpoint

    cfg = _tune_cfg(tmp_path)
    _save_checkpoint(str(tmp_path), cfg, _checkpoint_state(cfg, fd_last=math.nan), 4.5)
    back, ratio, _ = _load_checkpoint(str(tmp_path), cfg)
    assert ratio == 4.5
    assert back.fd_first == math.inf and math.isnan(back.fd_last)
    assert back.history[0]["grad_norm"] == math.inf
    assert jnp.allclose(back.u, 0.5)


@pytest.mark.parametrize("damage", ["no wall_s", "u shape", "u outside the box", "history length", "other code"])
def test_a_damaged_checkpoint_is_refused_in_one_line(tmp_path, capsys, damage):
    import dataclasses

    import numpy as np

    from ehss_jax.tune.run import _save_checkpoint

    cfg = _tune_cfg(tmp_path, steps=3)
    out = tmp_path / "run"
    assert main(["tune", str(tmp_path / "t.toml"), "--out", str(out), "--dry-run"]) == 0
    out.mkdir(exist_ok=True)
    from ehss_jax.runspec import write_config

    write_config(str(out), "tune", cfg.text, cfg.seed, cfg.fingerprint(), [])
    state = _checkpoint_state(cfg)
    if damage == "u shape":
        state = dataclasses.replace(state, u=np.full(3, 0.5))
    elif damage == "u outside the box":
        state = dataclasses.replace(state, u=np.full(1, 7.0))
    elif damage == "history length":
        state = dataclasses.replace(state, history=())
    _save_checkpoint(str(out), cfg, state, 4.0)
    if damage in ("other code", "no wall_s"):
        import io
        import json

        z = dict(np.load(out / "checkpoint.npz"))
        meta = json.loads(bytes(z["meta"]).decode())
        if damage == "other code":
            meta["code"] = "0.0.1+mold"
        else:
            meta.pop("wall_s")
        z["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
        buf = io.BytesIO()
        np.savez(buf, **z)
        (out / "checkpoint.npz").write_bytes(buf.getvalue())
    capsys.readouterr()
    assert main(["tune", "--resume", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and ("corrupt" in err[0] or "another version" in err[0]), err


def test_resume_of_a_folder_before_its_first_checkpoint_is_bound_to_its_config(tmp_path, capsys):
    cfg = _tune_cfg(tmp_path)
    out = tmp_path / "run"
    out.mkdir()
    from ehss_jax.runspec import write_config

    write_config(str(out), "tune", cfg.text, cfg.seed, cfg.fingerprint(), [])
    other = tmp_path / "other.toml"
    other.write_text((tmp_path / "t.toml").read_text().replace("steps = 1", "steps = 2"))
    assert main(["tune", str(other), "--resume", str(out), "--no-progress"]) == 2
    assert "another config" in capsys.readouterr().err


def test_a_truncated_normal_samples_the_truncated_law():
    """Draws of a normal truncated to [mean + 2 std, mean + 3 std] follow scipy's truncnorm
    (Kolmogorov-Smirnov), and a window too far in the tail is refused, never clipped."""
    from scipy import stats

    from ehss_jax.errors import ConfigError
    from ehss_jax.runspec import draw, sample_spec

    spec = sample_spec("plant.b", {"dist": "normal", "mean": 500.0, "std": 20.0, "low": 540.0, "high": 560.0})
    v = draw({"plant.b": spec}, 3, 4000)["plant.b"]
    assert v.min() >= 540.0 and v.max() <= 560.0
    assert stats.kstest((v - 500.0) / 20.0, stats.truncnorm(2.0, 3.0).cdf).pvalue > 0.01
    with pytest.raises(ConfigError, match="too far in the tail"):
        sample_spec("plant.b", {"dist": "normal", "mean": 500.0, "std": 1.0, "low": 550.0, "high": 551.0})


def test_an_empty_steady_state_window_is_refused(capsys):
    for sets in (["sim.t_final=1e-4", "sim.ts=1e-4"], ["sim.ss_fraction=1e-9"]):
        assert main(["simulate", "fig4.10", *[a for s in sets for a in ("--set", s)]]) == 2
        err = capsys.readouterr().err
        assert "steady-state window" in err and len(err.strip().splitlines()) == 1


def test_a_weight_that_would_overflow_is_refused(tmp_path, capsys):
    cfg = tmp_path / "t.toml"
    cfg.write_text(TUNE.format(sample="") + "weight = 1e308\n")
    assert main(["tune", str(cfg), "--out", str(tmp_path / "r"), "--no-progress"]) == 2
    assert "weight" in capsys.readouterr().err and not (tmp_path / "r").exists()


@pytest.mark.slow
def test_a_sweep_drawing_a_category_plots(tmp_path):
    """A choice over disturbance.kind is drawn per sample; its map plot places the categories
    (before, the plot tried to turn 'random' into a float after the results were written)."""
    cfg = tmp_path / "s.toml"
    cfg.write_text('scenario = "fig4.10"\ncontrollers = ["bs_tv", "smc"]\nn_samples = 4\nmetric = "max_abs_error_ss"\n'
                   '[set]\n"sim.ts" = 1e-4\n"sim.t_final" = 0.02\n'
                   '[sample."disturbance.kind"]\ndist = "choice"\nvalues = ["constant", "random"]\n')
    out = tmp_path / "o"
    assert main(["sweep", str(cfg), "--out", str(out), "--no-progress"]) == 0
    assert (out / "plots" / "map_disturbance.kind.png").exists()


def test_whole_horizon_current_metrics_are_never_null(capsys):
    """A plant whose constants overflow the law (Vt = 1e-300) gives a non-finite current in the
    first period: the rollout diverges there, and the current metrics cover the finite currents
    (before, control_effort and max_abs_u were null)."""
    import json

    assert main(["simulate", "fig4.10", "--set", "plant.Vt=1e-300", "--set", "sim.t_final=0.01",
                 "--set", "sim.ts=1e-4", "--json"]) == 0
    m = json.loads(capsys.readouterr().out)["metrics"]
    assert m["diverged"] and m["diverged_cause"] == 1
    for k in ("control_effort", "max_abs_u", "chattering", "iae", "ise"):
        assert m[k] is not None and math.isfinite(m[k]), k


KILL_CFG = """
scenario = "fig4.10"
controller = "bs_tv"
seed = 2
n_train = 2
n_test = 2
[set]
"sim.ts" = 1e-3
"sim.t_final" = 0.02
{extra}
[tune]
method = "gradient"
steps = 4
checkpoint_every = 2
# Pinned: the measured cost of a gradient rollout is timing, which sets the baseline's share
# of the budget; a resume keeps its run's measurement, the uninterrupted reference has its own.
fpe_per_grad_rollout = 4.0
[tune.params."controller.lam_max"]
low = 5.0
high = 200.0
[[tune.objective]]
metric = "rms_error"
"""


@pytest.fixture(scope="module")
def kill_refs(tmp_path_factory):
    """Uninterrupted runs: an ordinary one, and one whose every rollout leaves the stroke (its
    gradient checks are not finite)."""
    d = tmp_path_factory.mktemp("kill")
    out = {}
    for label, extra in (("finite", ""), ("non-finite", '"plant.stroke" = 1e-4')):
        cfg = d / f"{label}.toml"
        cfg.write_text(KILL_CFG.format(extra=extra))
        ref = d / f"{label}-ref"
        r = subprocess.run([sys.executable, "-m", "ehss_jax.cli", "tune", str(cfg), "--out", str(ref), "--no-progress"],
                           capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
        out[label] = (cfg, ref)
    import json

    assert json.load(open(out["non-finite"][1] / "tune.json"))["gradient_check"]["rel_error_first"] is None
    return out


@pytest.mark.slow
@pytest.mark.parametrize("phase", ["checkpoint", "baseline", "held_out", "outputs"])
@pytest.mark.parametrize("label", ["finite", "non-finite"])
def test_kill_at_any_phase_resumes_to_the_uninterrupted_result(tmp_path, kill_refs, phase, label):
    import json
    import tomllib

    cfg, ref = kill_refs[label]
    out = tmp_path / "run"
    env = dict(os.environ, EHSS_TEST_KILL_AT=phase)
    r = subprocess.run([sys.executable, "-m", "ehss_jax.cli", "tune", str(cfg), "--out", str(out), "--no-progress"],
                       capture_output=True, text=True, env=env)
    assert r.returncode == -9, r.stderr  # killed where the hook stands, never after a sleep
    assert not (out / "tune.json").exists()
    r = subprocess.run([sys.executable, "-m", "ehss_jax.cli", "tune", "--resume", str(out), "--no-progress"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    for f in ("gains.toml", "gains-baseline.toml"):
        assert tomllib.load(open(out / f, "rb")) == tomllib.load(open(ref / f, "rb")), f
    a, b = json.load(open(out / "tune.json")), json.load(open(ref / "tune.json"))
    for key in ("params", "objective", "gradient_check", "baseline", "selected_step", "skipped_steps"):
        if key == "baseline":
            a[key].pop("wall_s", None), b[key].pop("wall_s", None)
        assert a[key] == b[key], key


def test_output_files_follow_the_umask(tmp_path):
    """Every output is written atomically through a temporary file; it ends with the mode an
    ordinary write gives under the user's umask (before: 0600, unreadable to colleagues)."""
    import stat

    from ehss_jax._io import atomic_write_text

    old = os.umask(0o022)
    try:
        atomic_write_text(str(tmp_path / "a.txt"), "x")
        os.umask(0o077)
        atomic_write_text(str(tmp_path / "b.txt"), "x")
    finally:
        os.umask(old)
    assert stat.S_IMODE(os.stat(tmp_path / "a.txt").st_mode) == 0o644
    assert stat.S_IMODE(os.stat(tmp_path / "b.txt").st_mode) == 0o600


def test_show_says_infeasible_with_the_largest_amplitude_that_fits(capsys):
    """5 cm at 17 Hz: with the load pressure across the valve (4.1) the flow needs 35 mA, more
    than a 20 mA valve gives, so 'INFEASIBLE', with the largest amplitude that fits; both checked here
    by an independent root-find (scipy's brentq) on the same necessary conditions."""
    from scipy.optimize import brentq

    from ehss_jax.plant import PlantParams
    from ehss_jax.scenarios import build
    from ehss_jax.show import demand

    p = PlantParams()
    Pd, k, S, u_max = float(p.Pd), float(p.k), float(p.S), 0.02
    beta, mt, b = 12500.0 + 2500.0, 70.0, 590.0
    w = 2 * math.pi * 17.0

    def needed(a):  # the current at each phase, its worst
        import numpy as np

        th = np.linspace(0, 2 * np.pi, 20001)
        x1 = a * (beta * np.sin(th) + b * w * np.cos(th) - mt * w * w * np.sin(th)) / S
        q = S * a * w * np.cos(th)
        return np.max(np.abs(q) / (k * np.sqrt(Pd - np.sign(q) * x1)))

    d = demand(build("fig4.13", {"plant.u_max": "0.02"}))
    assert d["current_needed_A"] == pytest.approx(needed(0.05), rel=1e-3)
    assert d["current_needed_A"] > u_max and not d["feasible"]
    a_max = brentq(lambda a: needed(a) - u_max, 1e-4, 0.05)
    assert d["largest_amplitude_m"] == pytest.approx(a_max, rel=1e-3)
    assert main(["show", "fig4.13", "--set", "plant.u_max=0.02"]) == 0
    out = capsys.readouterr().out
    assert "INFEASIBLE" in out and f"{1e3 * d['largest_amplitude_m']:.3g} mm" in out
    assert main(["show", "fig4.10", "--set", "reference.amplitude=0.005"]) == 0
    assert "  feasible:" in capsys.readouterr().out


@pytest.mark.slow
def test_a_second_resume_of_a_running_tune_is_refused(tmp_path, kill_refs):
    """One writer per tuning folder: while a run holds its lock (held after its first checkpoint
    by a test hook), a second 'ehss tune --resume' of the folder is refused in one line."""
    cfg, _ = kill_refs["finite"]
    out = tmp_path / "run"
    holder = subprocess.Popen([sys.executable, "-m", "ehss_jax.cli", "tune", str(cfg), "--out", str(out),
                               "--no-progress"], env=dict(os.environ, EHSS_TEST_HOLD_AT="checkpoint"),
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        import time

        while not (out / ".held-checkpoint").exists():
            assert holder.poll() is None, "the run ended before its first checkpoint"
            time.sleep(0.05)
        r = subprocess.run([sys.executable, "-m", "ehss_jax.cli", "tune", "--resume", str(out), "--no-progress"],
                           capture_output=True, text=True)
        assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
        assert "another ehss process" in r.stderr
    finally:
        holder.kill()
        holder.wait()


def test_a_sweep_folder_of_other_code_is_not_resumed(tmp_path, capsys):
    """A folder written by another version (here: before the code version was recorded) would mix
    two versions' results in one table; it is refused."""
    import json

    cfg = tmp_path / "s.toml"
    cfg.write_text('scenario = "fig4.10"\nn_samples = 2\n[set]\n"sim.ts" = 1e-3\n"sim.t_final" = 0.02\n')
    out = tmp_path / "o"
    assert main(["sweep", str(cfg), "--out", str(out), "--no-progress"]) == 0
    meta = json.load(open(out / "plan.json"))
    meta.pop("code")
    (out / "plan.json").write_text(json.dumps(meta))
    capsys.readouterr()
    assert main(["sweep", "--resume", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "another version of ehss" in err and len(err.strip().splitlines()) == 1


@pytest.mark.slow
def test_bench_resume_checks_its_sweep_folders_first(tmp_path, capsys):
    import os as _os

    golden = _os.path.join(_os.path.dirname(__file__), "golden", "bench.toml")
    out = tmp_path / "b"
    assert main(["bench", golden, "--out", str(out), "--no-progress"]) == 0
    plan = next((out / "sweeps").rglob("plan.json"))
    plan.write_text("{corrupt")
    capsys.readouterr()
    assert main(["bench", golden, "--resume", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "plan.json is corrupt" in err[0] and "Traceback" not in err[0]
