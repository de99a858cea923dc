import json
import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pyarrow.parquet as pq
import pytest

from ehss_jax.cli import main
from ehss_jax.metrics import METRIC_NAMES

SMALL = """
name = "small"
scenario = "fig4.6"
controllers = ["bs_tv", "smcd"]
n_samples = 3
seed = 7
tolerance = 0.004
quantiles = [0.1, 0.5, 0.9]
chunk_size = 4

[set]
"sim.ts" = 1e-4
"sim.t_final" = 0.3

[grid]
"disturbance.amplitude" = [0.05, 0.1]

[sample."plant.dkl"]
dist = "uniform"
low = -2500.0
high = 2500.0
"""


def write(tmp_path, text, name="c.toml"):
    p = tmp_path / name
    p.write_text(text)
    return str(p)


def table(d):
    return pq.read_table(os.path.join(d, "results.parquet"))


def run_sweep(tmp_path, text, out="out", extra=()):
    cfg = write(tmp_path, text)
    out = str(tmp_path / out)
    assert main(["sweep", cfg, "--out", out, "--no-progress", *extra]) == 0
    return out


def cli(args, **kw):
    return subprocess.run([sys.executable, "-m", "ehss_jax.cli", *args], capture_output=True, text=True, **kw)


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("small")
    return run_sweep(tmp, SMALL)


def test_outputs_and_columns(small_run):
    t = table(small_run)
    assert t.column_names[:2] == ["sample_id", "controller"]
    assert "plant.dkl" in t.column_names and "disturbance.amplitude" in t.column_names
    assert t.column_names[-len(METRIC_NAMES):] == list(METRIC_NAMES)
    assert t.num_rows == 2 * 2 * 3
    for f in ("summary.json", "summary.md", "config.toml", "plots/histogram.png",
              "plots/map_plant.dkl.png", "plots/map_disturbance.amplitude.png"):
        assert os.path.exists(os.path.join(small_run, f)), f
    cfg = open(os.path.join(small_run, "config.toml")).read()
    assert "[provenance]" in cfg and "seed = 7" in cfg and "devices" in cfg
    # Common random numbers: both laws and both grid points see the same dkl draws.
    rows = t.to_pylist()
    dkl = {(r["controller"], r["sample_id"]): r["plant.dkl"] for r in rows}
    for j in range(3):
        assert dkl[("bs_tv", j)] == dkl[("smcd", j)] == dkl[("bs_tv", 3 + j)]


def test_rows_equal_simulate_json(small_run, capsys):
    rows = table(small_run).to_pylist()
    kind = {"bs_tv": "bs_tv", "smcd": "smcd"}
    for r in (rows[0], rows[4], rows[-1]):
        args = ["simulate", "fig4.6", "--json", "--set", "sim.ts=1e-4", "--set", "sim.t_final=0.3",
                "--set", f"plant.dkl={r['plant.dkl']!r}", "--set", f"disturbance.amplitude={r['disturbance.amplitude']!r}",
                "--set", f"controller.kind={kind[r['controller']]}"]
        capsys.readouterr()
        assert main(args) == 0
        m = json.loads(capsys.readouterr().out)["metrics"]
        for k in METRIC_NAMES:
            if k == "diverged_time":
                assert m[k] is None and np.isinf(r[k])
            else:
                # A sweep's chunk and `simulate` are two compiled programs (vector and scalar
                # code, other FMA contractions); the pure-sign laws carry that round-off to 1e-10.
                assert m[k] == pytest.approx(r[k], rel=1e-9, abs=0), k


def test_summary_statistics_against_numpy(small_run):
    t = table(small_run).to_pylist()
    s = json.load(open(os.path.join(small_run, "summary.json")))
    for g in s["groups"]:
        amp = g["point"]["disturbance.amplitude"]
        sel = [r for r in t if r["controller"] == g["controller"] and r["disturbance.amplitude"] == amp]
        for metric in ("rms_error", "iae", "max_abs_error_ss"):
            v = np.array([r[metric] for r in sel])
            st = g["metrics"][metric]
            assert st["mean"] == pytest.approx(np.mean(v), rel=1e-12)
            assert st["std"] == pytest.approx(np.std(v), rel=1e-12)
            assert st["max"] == pytest.approx(np.max(v), rel=1e-12)
            assert st["q0.9"] == pytest.approx(np.quantile(v, 0.9), rel=1e-12)
        ok = np.array([r["max_abs_error_ss"] <= 0.004 for r in sel])
        assert g["success_probability"] == pytest.approx(ok.mean())
    for c in s["paired"]:
        a = sorted((r for r in t if r["controller"] == c["a"]), key=lambda r: r["sample_id"])
        b = sorted((r for r in t if r["controller"] == c["b"]), key=lambda r: r["sample_id"])
        pts = [(x, y) for x, y in zip(a, b) if x["sample_id"] // 3 == c["grid_point"]]
        m = c["metric"]  # unset in SMALL: the default, the metric success is judged on
        assert m == "max_abs_error_ss"
        assert c["fraction_a_beats_b"] == pytest.approx(np.mean([x[m] < y[m] for x, y in pts]))


def test_determinism_by_seed(small_run, tmp_path):
    again = run_sweep(tmp_path, SMALL, out="again", extra=["--chunk-size", "4"])
    assert table(again).equals(table(small_run))
    other = run_sweep(tmp_path, SMALL.replace("seed = 7", "seed = 8"), out="other")
    assert not np.array_equal(table(other).column("plant.dkl").to_numpy(), table(small_run).column("plant.dkl").to_numpy())


def test_diverged_rollouts_counted_and_excluded(tmp_path):
    text = SMALL.replace('[sample."plant.dkl"]', '[sample."plant.stroke"]').replace(
        "low = -2500.0\nhigh = 2500.0", "low = 0.02\nhigh = 0.6").replace("n_samples = 3", "n_samples = 8")
    out = run_sweep(tmp_path, text)
    t = table(out).to_pylist()
    s = json.load(open(os.path.join(out, "summary.json")))
    total_div = sum(g["diverged"] for g in s["groups"])
    assert total_div == sum(r["diverged"] for r in t) > 0
    for g in s["groups"]:
        amp = g["point"]["disturbance.amplitude"]
        sel = [r for r in t if r["controller"] == g["controller"] and r["disturbance.amplitude"] == amp
               and not r["diverged"]]
        assert g["diverged"] + len(sel) == g["rollouts"]
        if sel:
            assert g["metrics"]["rms_error"]["mean"] == pytest.approx(np.mean([r["rms_error"] for r in sel]))
            assert all(np.isfinite(v) for k, v in g["metrics"]["iae"].items() if k != "worst")
        # The worst case counts a divergence: a group with one reports it, never a finite max.
        for name in ("iae", "rms_error"):
            w = g["metrics"][name]["worst"]
            if g["diverged"]:
                assert w == "diverged"
            else:
                assert w == pytest.approx(max(r[name] for r in sel))
    md = open(os.path.join(out, "summary.md")).read()
    assert "diverged" in md.split("## Worst case")[1]


BAD_CONFIGS = [
    ('scenario = "fig4.6"\n[grid]\n"plant.nope" = [1.0]\n', "plant.nope"),
    ('scenario = "fig4.6"\n[sample."plant.dkl"]\ndist = "cauchy"\nlow = 0.0\nhigh = 1.0\n', "dist"),
    ('scenario = "fig4.6"\n[grid]\n"plant.dkl" = []\n', "grid.plant.dkl"),
    ('scenario = "fig4.6"\nn_samples = 0\n', "n_samples"),
    ('scenario = "fig4.6"\nn_samples = -3\n', "n_samples"),
    ('scenario = "fig4.6"\n[sample."plant.dkl"]\ndist = "uniform"\nlow = "abc"\nhigh = 1.0\n', "low"),
    ('scenario = "fig4.6"\n[grid]\n"plant.mt" = [70.0, -1.0]\n', "plant.mt"),
    ('scenario = "fig4.99"\n', "unknown scenario"),
    ('scenario = "fig4.6"\ncontrollers = ["pid"]\n', "controllers"),
    ('scenario = "fig4.6"\nbogus = 1\n', "bogus"),
    # A gain one law lacks, in a sweep of two laws: refused, naming the law that lacks it.
    ('scenario = "fig4.16-tv"\ncontrollers = ["bs_tv", "smc"]\n[set]\n"controller.W" = 1e7\n', "bs_tv lacks it"),
    ('scenario = "fig4.16-tv"\ncontrollers = ["bs_tv", "smc", "smcd"]\n[grid]\n"controller.lam_max" = [50.0]\n',
     "smc, smcd lack it"),
    ('scenario = "fig4.6"\n[set]\n"sim.ts" = 20.0\n', "sim.ts"),
    ('scenario = "fig4.6"\n[sample."plant.u_max"]\ndist = "loguniform"\nlow = 0.0\nhigh = 0.1\n', "low"),
    ('scenario = "fig4.6"\n[grid\n', "TOML"),
    ('scenario = "fig4.6"\nmetric = "est_rms_position"\n', "est_rms_position"),
    ('scenario = "fig5.2-hg"\ncontrollers = ["bs_const"]\n[grid]\n"observer.kind" = ["none", "kalman"]\n', "observer.kind"),
    ('scenario = "fig5.2-hg"\ncontrollers = ["bs_const"]\n[grid]\n"sensor.noise_std" = [-1.0]\n', "sensor.noise_std"),
    # The observer estimates pressure: its sensor has no pressure noise (state feedback's has).
    ('scenario = "fig5.2-hg"\n[grid]\n"sensor.pressure_noise_std" = [0.0, 1e4]\n', "no rollout of scenario fig5.2-hg"),
]


@pytest.mark.parametrize("text,needle", BAD_CONFIGS, ids=[n for _, n in BAD_CONFIGS])
def test_bad_config_refused_before_compute(tmp_path, text, needle):
    cfg = write(tmp_path, text)
    out = tmp_path / "out"
    r = cli(["sweep", cfg, "--out", str(out)], cwd=tmp_path, timeout=120)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], r.stderr
    assert "Traceback" not in r.stderr
    assert not out.exists() and not (tmp_path / "runs").exists()


RESUME = SMALL.replace("n_samples = 3", "n_samples = 12").replace("chunk_size = 4", "chunk_size = 2")


@pytest.mark.slow
def test_kill_and_resume_equals_uninterrupted(tmp_path):
    ref = run_sweep(tmp_path, RESUME, out="ref")
    cfg = write(tmp_path, RESUME, "r.toml")
    out = tmp_path / "killed"
    for sig in (signal.SIGKILL, signal.SIGTERM, signal.SIGINT):
        # The run holds after its first new chunk (a test hook), so the signal always lands
        # part-way, however loaded the machine.
        env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2", "EHSS_TEST_HOLD_AT": "chunk"}
        args = ["sweep", cfg, "--out", str(out), "--no-progress"]
        if out.exists():
            args.append("--resume")
        held = out / ".held-chunk"
        if held.exists():
            held.unlink()
        p = subprocess.Popen([sys.executable, "-m", "ehss_jax.cli", *args], env=env,
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        while not held.exists():
            assert p.poll() is None, "the sweep ended before its first chunk"
            time.sleep(0.05)
        p.send_signal(sig)
        p.wait(timeout=60)
    done = len(list((out / "chunks").glob("*.parquet")))
    assert done == 3  # one chunk per interrupted run
    assert not (out / "results.parquet").exists()
    assert main(["sweep", "--resume", str(out), "--no-progress"]) == 0
    assert table(str(out)).equals(table(ref))


def _free_port():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


@pytest.mark.slow
def test_two_processes_equal_single_process(tmp_path, small_run):
    cfg = write(tmp_path, SMALL)
    out = tmp_path / "dist"
    addr = f"127.0.0.1:{_free_port()}"
    # Same local device count as the reference run, so each chunk runs the same program.
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    procs = [subprocess.Popen([sys.executable, "-m", "ehss_jax.cli", "sweep", cfg, "--out", str(out),
                               "--no-progress", "--coordinator", addr, "--num-processes", "2",
                               "--process-id", str(i)], env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for i in range(2)]
    for p in procs:
        _, err = p.communicate(timeout=300)
        assert p.returncode == 0, err[-2000:]
    assert table(str(out)).equals(table(small_run))


MIXED = """
name = "mixed"
scenario = "fig5.2-hg"
controllers = ["bs_const", "adaptive"]
n_samples = 2
seed = 1
chunk_size = 4

[set]
"sim.ts" = 1e-4
"sim.t_final" = 0.2
"sensor.noise_std" = 1e-5

[grid]
"observer.kind" = ["none", "high_gain"]
"""


@pytest.mark.slow
def test_observer_metrics_through_a_sweep(tmp_path):
    """Structures with and without an observer, with and without adaptation, in one
    sweep: their metric columns merge (null where a structure lacks one), the summary
    has statistics where they exist, and rows equal ``ehss simulate``."""
    out = run_sweep(tmp_path, MIXED)
    rows = table(out).to_pylist()
    assert len(rows) == 2 * 2 * 2
    for r in rows:
        has_obs = r["observer.kind"] == "high_gain"
        assert (r["est_rms_position"] is not None) == has_obs
        assert (r["theta_final_0"] is not None) == (r["controller"] == "adaptive")
        assert "theta_final_4" not in r  # the high-gain observer does not adapt
    s = json.load(open(os.path.join(out, "summary.json")))
    for g in s["groups"]:
        est = g["metrics"]["est_rms_position"]["mean"]
        assert (est is not None) == (g["point"]["observer.kind"] == "high_gain")
    assert "Estimation error" in open(os.path.join(out, "summary.md")).read()
    r = next(r for r in rows if r["observer.kind"] == "high_gain" and r["controller"] == "adaptive")
    from ehss_jax.closed_loop import simulate
    from ehss_jax.scenarios import build, set_leaves

    seed = r["disturbance.seed"]
    scn = build("fig5.2-hg", {"sim.ts": 1e-4, "sim.t_final": 0.2, "sensor.noise_std": 1e-5,
                              "controller.kind": "adaptive"})
    m = simulate(set_leaves(scn, {"disturbance.seed": seed})).as_dict()
    assert m["est_rms_position"] == pytest.approx(r["est_rms_position"], rel=1e-12)
    assert [r[f"theta_final_{i}"] for i in range(4)] == pytest.approx(list(np.asarray(m["theta_final"])), rel=1e-12)


SWEEPS = os.path.join(os.path.dirname(__file__), "..", "sweeps")


@pytest.mark.parametrize("name", sorted(f for f in os.listdir(SWEEPS) if f.endswith(".toml")
                                        and not f.startswith(("tune-", "bench-", "front-"))))
def test_shipped_sweep_configs_load_and_plan(name):
    from ehss_jax.sweep.config import load
    from ehss_jax.sweep.plan import make_plan

    cfg = load(os.path.join(SWEEPS, name))
    plan = make_plan(cfg)
    assert plan.rollouts > 0 and cfg.name == name[:-5]
    if name == "observer-noise-bandwidth.toml":
        assert cfg.metric == "est_rms_position" and plan.uses_sensor()
        assert plan.rollouts == 7 * 4 * cfg.n_samples


def test_the_dry_run_calibrates_each_structure(tmp_path, capsys, monkeypatch):
    """A random disturbance steps far slower than a constant one: the estimate calibrates the
    first chunk of each structure and adds, per chunk, its steps at that structure's rate and,
    per compiled program, that structure's compile time (here from known stand-ins)."""
    import ehss_jax.sweep.run as run

    cfg = tmp_path / "s.toml"
    cfg.write_text('scenario = "fig4.16-tv"\ncontrollers = ["bs_tv", "smc"]\nn_samples = 3\n[set]\n"sim.ts" = 1e-3\n'
                   '"sim.t_final" = 0.05\n[grid]\n"disturbance.kind" = ["constant", "random"]\n')
    rates = {"constant": (1e6, 2.0), "random": (1e5, 5.0)}
    seen = []

    def fake(runner, chunk=None):
        kind = dict(chunk.structural)["disturbance.kind"]
        seen.append(kind)
        return rates[kind]

    monkeypatch.setattr(run, "calibrate", fake)
    capsys.readouterr()
    assert main(["sweep", str(cfg), "--dry-run"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert sorted(seen) == ["constant", "random"] and info["calibrated_structures"] == 2
    # 2 laws x 2 kinds = 4 chunks of 3 rows padded to the chunk width, 50 periods each; 4 programs.
    w = info["chunk_width"]
    want = sum(2 * w * 50 / rates[k][0] + 2 * rates[k][1] for k in rates)
    assert info["estimated_s"] == pytest.approx(want)
    assert info["calibration_rollout_steps_per_s"] == 1e5


@pytest.mark.parametrize("crowded", [False, True])
def test_a_crowded_process_frees_its_programs_between_structures(tmp_path, monkeypatch, crowded):
    """Each compiled program holds ~170 memory mappings, and a grid over a structural key
    compiles one per value and law: a process that passes Linux's limit segfaults in XLA's
    compiler (``ehss_jax/_memory.py``). Crowded, the sweep frees the compiled programs after each
    structure's last chunk (2 laws x 2 delays = 4 here, two chunks each), not within one; not
    crowded, never. Freeing changes no result."""
    import jax

    import ehss_jax._memory as memory

    text = ('name = "delays"\nscenario = "fig4.16-tv"\ncontrollers = ["bs_tv", "smc"]\nn_samples = 3\nseed = 1\n'
            'chunk_size = 2\n[set]\n"sim.ts" = 1e-4\n"sim.t_final" = 0.02\n[grid]\n"sim.delay" = [0, 2]\n'
            '[sample."plant.dkl"]\ndist = "uniform"\nlow = -2500.0\nhigh = 2500.0\n')
    real, calls = jax.clear_caches, []
    monkeypatch.setattr(jax, "clear_caches", lambda: (calls.append(1), real())[1])
    monkeypatch.setattr(memory, "map_limit", lambda: 0 if crowded else 1 << 40)
    out = run_sweep(tmp_path, text, out="freed")
    assert len(calls) == (4 if crowded else 0)
    monkeypatch.setattr(memory, "map_limit", lambda: 1 << 40)
    ref = run_sweep(tmp_path, text, out="kept")
    assert table(out).equals(table(ref))
