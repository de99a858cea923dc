"""Issue 12: hostile input. Property tests over the validation layer (every refusal a
one-line ConfigError, never another exception, nothing written), and CLI cases per
fault class."""

import os
import subprocess
import sys

import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from ehss_jax.cli import main
from ehss_jax.scenarios import ConfigError, all_keys, build

# Derandomized by default, so that a pass here is a pass in CI; EHSS_HYPOTHESIS_RANDOM=1 draws new
# examples on every run (a CI run once found a TOML key holding a newline that way).
SETTINGS = settings(max_examples=int(os.environ.get("EHSS_HYPOTHESIS_EXAMPLES", 120)), deadline=None,
                    derandomize=not os.environ.get("EHSS_HYPOTHESIS_RANDOM"),
                    suppress_health_check=[HealthCheck.too_slow])

scalars = st.one_of(st.booleans(), st.integers(min_value=-(2**70), max_value=2**70),
                    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=12))
values = st.recursive(scalars, lambda c: st.one_of(st.lists(c, max_size=3),
                                                   st.dictionaries(st.text(max_size=8), c, max_size=3)),
                      max_leaves=6)
KEYS = sorted(all_keys())


def _one_line(e: Exception):
    msg = str(e)
    assert msg and msg.isprintable(), msg  # no newline, carriage return or other control character


def _parse_or_refuse(parse, raw):
    try:
        parse(raw)
    except ConfigError as e:
        _one_line(e)


SWEEP_TOP = ["name", "scenario", "controllers", "n_samples", "seed", "tolerance", "quantiles", "metric",
             "metrics", "aggregate", "chunk_size", "set", "grid", "sample", "bogus"]


@SETTINGS
@given(st.dictionaries(st.sampled_from(SWEEP_TOP), values, max_size=5),
       st.dictionaries(st.sampled_from(KEYS), values, max_size=3))
@example(top={"set": {"\n": False}}, section={})  # found in CI: the key is quoted in the message
@example(top={"grid": {"a\r\x1b[2J": [1.0]}}, section={})
def test_sweep_configs_parse_or_refuse_in_one_line(top, section):
    from ehss_jax.sweep.config import parse
    from ehss_jax.sweep.plan import make_plan

    raw = {"scenario": "fig4.6", "set": {"sim.t_final": 0.01, "sim.ts": 1e-3}, **top}
    for sec in ("set", "grid", "sample"):
        if sec in top and isinstance(top[sec], dict):
            raw[sec] = {**top[sec], **section}

    def go(r):
        make_plan(parse(r))

    _parse_or_refuse(go, raw)


TUNE_KEYS = ["steps", "optimizer", "learning_rate", "schedule", "clip", "gradient", "phi_train", "curriculum",
             "checkpoint_every", "baseline", "fd_step", "grad_outlier", "params", "objective", "junk"]


@SETTINGS
@given(st.dictionaries(st.sampled_from(TUNE_KEYS), values, max_size=4),
       st.dictionaries(st.sampled_from(["low", "high", "scale", "init", "x"]), values, max_size=4),
       st.dictionaries(st.sampled_from(["metric", "reduce", "alpha", "q", "weight", "y"]), values, max_size=4))
def test_tune_configs_parse_or_refuse_in_one_line(tune, param, term):
    from ehss_jax.tune.config import parse

    raw = {"scenario": "fig4.10", "n_train": 2, "set": {"sim.ts": 1e-3, "sim.t_final": 0.01},
           "tune": {"params": {"controller.lam_max": {"low": 1.0, "high": 50.0, **param}},
                    "objective": [{"metric": "rms_error", **term}], **tune}}
    _parse_or_refuse(parse, raw)


@SETTINGS
@given(st.dictionaries(st.sampled_from(["name", "controllers", "gains", "n_samples", "seed", "tolerance",
                                        "chunk_size", "condition", "extra"]), values, max_size=4),
       st.dictionaries(st.sampled_from(["name", "scenario", "set", "sample", "other"]), values, max_size=3))
@example(top={}, cond={"sample": {"": False}})  # found by hypothesis: a sample spec that is not a table
def test_bench_configs_parse_or_refuse_in_one_line(top, cond):
    from ehss_jax.bench.config import parse

    raw = {"controllers": ["bs_tv"], "condition": [{"name": "c", "scenario": "fig4.6",
                                                    "set": {"sim.ts": 1e-3, "sim.t_final": 0.01}, **cond}], **top}
    _parse_or_refuse(parse, raw)


@SETTINGS
@given(st.sampled_from(KEYS), st.one_of(st.text(max_size=20), st.sampled_from(
    ["1e400", "-1e400", "nan", "inf", "1.5", "0", "-0", "2e9", "1e-300", " 3 ", "0x10"])))
def test_set_values_build_or_refuse_in_one_line(key, value):
    try:
        build("fig4.10", {key: value, "sim.t_final": "0.01", "sim.ts": "1e-3"})
    except ConfigError as e:
        _one_line(e)


@SETTINGS
@given(st.text(max_size=60))
def test_malformed_toml_is_refused(tmp_path_factory, text):
    from ehss_jax.sweep.config import load

    d = tmp_path_factory.mktemp("toml")
    p = d / "c.toml"
    p.write_text(text)
    try:
        load(str(p))
    except ConfigError as e:
        _one_line(e)
    assert sorted(os.listdir(d)) == ["c.toml"]


# ------------------------------------------------------------------ CLI cases per fault class


def _refused(capsys, args, tmp_path=None, written=()):
    capsys.readouterr()
    rc = main(args)
    err = capsys.readouterr().err.strip()
    assert rc == 2, (args, err)
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    for w in written:
        assert not os.path.exists(w), w
    return err


SMALL = 'scenario = "fig4.6"\nn_samples = 2\n[set]\n"sim.ts" = 1e-3\n"sim.t_final" = 0.01\n'


def test_output_paths_are_checked_before_compute(capsys, tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    sim = ["simulate", "fig4.10", "--set", "sim.t_final=0.01"]
    long = "a" * 250 + ".png"
    for args in (sim + ["--plot", str(ro / "p.png")], sim + ["--plot", str(tmp_path)],
                 sim + ["--save-trajectory", "/proc/x.npz"], sim + ["--plot", str(tmp_path / long)],
                 sim + ["--save-trajectory", str(tmp_path / "ok.npz"), "--plot", str(f / "p.png")],
                 ["claims", "--out", str(ro / "c.md")]):
        if os.geteuid() == 0 and str(ro) in " ".join(args):
            continue  # root writes anywhere; the other cases still hold
        _refused(capsys, args, written=[tmp_path / "ok.npz"])
    cfg = tmp_path / "s.toml"
    cfg.write_text(SMALL)
    for out in (str(f), str(f / "sub"), ""):
        _refused(capsys, ["sweep", str(cfg), "--out", out, "--no-progress"])


@pytest.mark.parametrize("text,needle", [
    ('scenario = "fig4.6"\ncontrollers = [["bs_tv"]]\n', "controllers"),
    ('scenario = "fig4.6"\nset = 5\n', "set"),
    ('scenario = "fig4.6"\ngrid = [1]\n', "grid"),
    ('scenario = "fig4.6"\nsample = [1]\n', "sample"),
    ('scenario = "fig4.6"\nseed = 99999999999999999999\n', "seed"),
    ('scenario = "fig4.6"\nname = {a = 1}\n', "name"),
    ('scenario = "fig4.6"\nname = "../../x"\n', "name"),
    ('scenario = "fig4.6"\nname = "/tmp/abs"\n', "name"),
    ('scenario = "fig4.6"\nn_samples = 1000000000000\n', "n_samples"),
    ('scenario = "fig4.6"\n[grid]\n"plant.dkl" = [' + ", ".join(["1.0"] * 400) + ']\n"plant.b" = ['
     + ", ".join(["1.0"] * 400) + "]\n", "grid"),
    ('scenario = "fig4.6"\n[set]\n"sim.substeps" = 1.5\n', "sim.substeps"),
    ('scenario = "fig4.6"\n[set]\n"disturbance.kind" = "random"\n"disturbance.seed" = 1.5\n', "disturbance.seed"),
    ('scenario = "fig4.6"\n[set]\n"disturbance.kind" = "random"\n"disturbance.seed" = 4294967296\n',
     "disturbance.seed"),
    ('scenario = "fig4.6"\nn_samples = 50\n[sample."plant.mt"]\ndist = "normal"\nmean = 70.0\nstd = 60.0\n',
     "plant.mt"),
    ('scenario = "fig4.6"\nn_samples = 50\n[sample."plant.dkl"]\ndist = "normal"\nmean = 0.0\nstd = 9000.0\n',
     "plant.dkl"),
    ('scenario = "fig4.6"\n[grid]\n"disturbance.seed" = [1, 2]\n', "disturbance.seed"),
    ('scenario = "fig4.6"\n[set]\n"sim.ts" = 3e-4\n"sim.t_final" = 0.001\n', "sim.t_final"),
])
def test_sweep_configs_refused(capsys, tmp_path, text, needle):
    p = tmp_path / "c.toml"
    p.write_text(text)
    out = tmp_path / "out"
    err = _refused(capsys, ["sweep", str(p), "--out", str(out), "--no-progress"], written=[out])
    assert needle in err, err


def test_sizes_and_contradictions_on_the_command_line(capsys, tmp_path):
    p = tmp_path / "c.toml"
    p.write_text(SMALL)
    out = tmp_path / "out"
    assert "chunk" in _refused(capsys, ["sweep", str(p), "--out", str(out), "--chunk-size", "1000000000"],
                               written=[out])
    assert "--set" in _refused(capsys, ["simulate", "fig4.10", "--set", "plant.b=1", "--set", "plant.b=2"])
    assert "--dry-run" in _refused(capsys, ["sweep", "--merge", str(out), "--dry-run"], written=[out])
    assert "--resume" in _refused(capsys, ["sweep", str(p), "--resume", str(tmp_path / "missing"), "--dry-run"])
    assert "--devices" in _refused(capsys, ["sweep", str(p), "--out", str(out), "--devices", "64"], written=[out])
    assert "sim.substeps" in _refused(capsys, ["simulate", "fig4.10", "--set", "sim.substeps=2.5"])


def test_run_folders_are_checked(capsys, tmp_path):
    p = tmp_path / "c.toml"
    p.write_text(SMALL)
    out = tmp_path / "out"
    assert main(["sweep", str(p), "--out", str(out), "--no-progress"]) == 0
    before = (out / "results.parquet").read_bytes()
    # A garbage chunk and an empty one are re-run on resume, never trusted.
    chunks = sorted((out / "chunks").glob("*.parquet"))
    chunks[0].write_bytes(b"garbage")
    if len(chunks) > 1:
        chunks[1].write_bytes(b"")
    assert main(["sweep", "--resume", str(out), "--no-progress"]) == 0
    assert (out / "results.parquet").read_bytes() == before
    # A corrupt plan.json is refused in one line.
    (out / "plan.json").write_text("{not json")
    assert "plan.json" in _refused(capsys, ["sweep", "--resume", str(out), "--no-progress"])
    # --merge refuses another config's folder.
    (out / "plan.json").write_text('{"fingerprint": "other", "chunk_size": 256}')
    q = tmp_path / "q.toml"
    q.write_text(SMALL.replace("n_samples = 2", "n_samples = 3"))
    assert "config" in _refused(capsys, ["sweep", str(q), "--merge", str(out)])


def test_distributed_flags(capsys, tmp_path):
    p = tmp_path / "c.toml"
    p.write_text(SMALL)
    for args, needle in ((["--coordinator", "nohostport", "--num-processes", "2", "--process-id", "0"],
                          "HOST:PORT"),
                         (["--coordinator", "h:1", "--num-processes", "0", "--process-id", "0"],
                          "--num-processes")):
        err = _refused(capsys, ["sweep", str(p), "--out", str(tmp_path / "o"), *args])
        assert needle in err and "0 .. -1" not in err


def test_distributed_outside_a_cluster_is_one_line(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text(SMALL)
    env = {k: v for k, v in os.environ.items() if not k.startswith(("SLURM", "OMPI", "PMI"))}
    r = subprocess.run([sys.executable, "-m", "ehss_jax.cli", "sweep", str(p), "--out", str(tmp_path / "o"),
                        "--distributed"], capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr, r.stderr


def test_sigint_prints_one_line(tmp_path):
    import signal
    import time

    p = tmp_path / "c.toml"
    p.write_text(SMALL)
    out = tmp_path / "o"
    # Held after its first chunk by a test hook: the interrupt always lands mid-run.
    proc = subprocess.Popen([sys.executable, "-m", "ehss_jax.cli", "sweep", str(p), "--out", str(out),
                             "--no-progress"], stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, EHSS_TEST_HOLD_AT="chunk"))
    while not (out / ".held-chunk").exists():
        assert proc.poll() is None, "the sweep ended before its first chunk"
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "--resume" in err.strip().splitlines()[-1], err


def test_corrupt_tune_checkpoint_and_bench_plan_are_refused(capsys, tmp_path):
    tune_cfg = ('scenario = "fig4.10"\nn_train = 2\nn_test = 2\n[set]\n"sim.ts" = 1e-3\n"sim.t_final" = 0.01\n'
                '[tune]\nsteps = 2\n[tune.params."controller.lam_max"]\nlow = 5.0\nhigh = 50.0\n'
                '[[tune.objective]]\nmetric = "rms_error"\n')
    d = tmp_path / "t"
    d.mkdir()
    (d / "config.toml").write_text(tune_cfg)
    (d / "checkpoint.npz").write_bytes(b"not a zip")
    assert "checkpoint.npz is corrupt" in _refused(capsys, ["tune", "--resume", str(d), "--no-progress"])
    b = tmp_path / "b"
    b.mkdir()
    (b / "config.toml").write_text('controllers = ["bs_tv"]\n[[condition]]\nname = "c"\nscenario = "fig4.6"\n'
                                   '[condition.set]\n"sim.ts" = 1e-3\n"sim.t_final" = 0.01\n')
    (b / "bench-plan.json").write_text("{garbage")
    assert "bench-plan.json is corrupt" in _refused(capsys, ["bench", "--resume", str(b), "--no-progress"])


def test_control_characters_in_user_text_stay_on_one_line(capsys, tmp_path):
    """A key or value quoted back in a refusal is escaped: a newline would split the line and an
    escape sequence would rewrite the user's terminal."""
    err = _refused(capsys, ["simulate", "fig4.10", "--set", "plant.\nb\x1b[2J=1"])
    assert "\\n" in err and "\x1b" not in err, err
    p = tmp_path / "c.toml"
    p.write_text('scenario = "fig4.6"\n[set]\n"a\\nb" = 1.0\n')
    out = tmp_path / "out"
    assert "a\\nb" in _refused(capsys, ["sweep", str(p), "--out", str(out), "--no-progress"], written=[out])


def test_a_nul_byte_in_any_path_is_refused(capsys, tmp_path):
    """The OS cannot name such a file and Python raises ValueError, not OSError (found by a
    fuzz of every path flag)."""
    cfg = tmp_path / "s.toml"
    cfg.write_text(SMALL)
    for args in (["sweep", "a\x00.toml"], ["sweep", str(cfg), "--out", str(tmp_path / "o\x00")],
                 ["sweep", "--merge", "m\x00"], ["bench", str(cfg), "--resume", "r\x00"],
                 ["simulate", "fig4.10", "--set-file", "g\x00.toml"], ["simulate", "fig4.10", "--plot", "p\x00.png"],
                 ["claims", "--out", "c\x00.md"]):
        assert "NUL" in _refused(capsys, args), args
    cfg.write_text('set_file = "g\\u0000.toml"\n' + SMALL)  # a TOML string may hold U+0000
    assert "NUL" in _refused(capsys, ["sweep", str(cfg), "--dry-run"])


numbers = st.one_of(st.integers(min_value=-(2**70), max_value=2**70), st.floats(allow_nan=True, allow_infinity=True),
                    st.sampled_from([0, 1, 2, -1, 1e-300, 1e308, 0.5, 1e12, 1e13, 7.5]))


@SETTINGS
@given(st.dictionaries(st.sampled_from(["n_train", "n_test", "seed"]), numbers, max_size=2),
       st.dictionaries(st.sampled_from(["steps", "learning_rate", "clip", "fd_step", "grad_outlier",
                                        "checkpoint_every"]), numbers, max_size=3),
       st.dictionaries(st.sampled_from(["low", "high", "init"]), numbers, max_size=2),
       st.dictionaries(st.sampled_from(["weight", "alpha", "q"]), numbers, max_size=2),
       st.dictionaries(st.sampled_from(["mean", "std", "low", "high"]), numbers, max_size=4))
def test_tune_numbers_parse_or_refuse_and_valid_draws_stay_physical(top, tune, param, term, normal):
    """Every number of the tuning schema, and a normal distribution's: refused in one line, or
    parsed into draws that the sweep's checks pass (ranges, the true plant)."""
    from ehss_jax.runspec import check_draws, draw
    from ehss_jax.tune.config import TEST, TRAIN, parse

    reduce = {"alpha": "cvar", "q": "quantile"}
    red = next((reduce[k] for k in term if k in reduce), "mean")
    raw = {"scenario": "fig4.10", "n_train": 2, "n_test": 2, "set": {"sim.ts": 1e-3, "sim.t_final": 0.01},
           "sample": {"plant.mt": {"dist": "normal", "mean": 70.0, "std": 5.0, **normal}},
           "tune": {"steps": 2, "params": {"controller.lam_max": {"low": 1.0, "high": 50.0, **param}},
                    "objective": [{"metric": "rms_error", "reduce": red, **term}], **tune}, **top}
    try:
        cfg = parse(raw)
    except ConfigError as e:
        _one_line(e)
        return
    for stream, n in ((TRAIN, cfg.n_train), (TEST, cfg.n_test)):
        d = draw(cfg.sample, cfg.seed, n, stream)
        check_draws(cfg.fixed, d)  # never raises for a config that parsed
        assert (d["plant.mt"] > 0).all()


@SETTINGS
@given(st.dictionaries(st.sampled_from(["n_samples", "seed", "tolerance", "chunk_size"]), numbers, max_size=3),
       st.dictionaries(st.sampled_from(["mean", "std", "low", "high"]), numbers, max_size=4))
def test_bench_numbers_parse_or_refuse(top, normal):
    from ehss_jax.bench.config import parse
    from ehss_jax.bench.run import plans

    raw = {"controllers": ["bs_tv"], "n_samples": 2,
           "condition": [{"name": "c", "scenario": "fig4.6", "set": {"sim.ts": 1e-3, "sim.t_final": 0.01},
                          "sample": {"plant.dkl": {"dist": "normal", "mean": 0.0, "std": 1000.0, **normal}}}], **top}

    def go(r):
        plans(parse(r))

    _parse_or_refuse(go, raw)


META_VALUES = st.one_of(numbers, st.booleans(), st.none(), st.text(max_size=5), st.lists(numbers, max_size=3),
                        st.dictionaries(st.text(max_size=3), numbers, max_size=2))


@SETTINGS
@given(st.dictionaries(st.sampled_from(["step", "steps", "history", "g", "info", "J", "scale", "wall_s",
                                        "train_initial", "rollouts", "grad_rollouts", "best_J", "best_u", "best_step",
                                        "fd_first", "fd_last", "fingerprint", "code", "fpe_per_grad"]),
                       META_VALUES, max_size=3),
       st.one_of(st.none(), st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=3)))
def test_checkpoint_contents_resume_or_refuse_in_one_line(tmp_path_factory, meta, u):
    """A checkpoint whose fields hold anything: the resume check refuses it in one line or
    accepts it whole (the run then resumes from it), never another exception."""
    import io
    import json

    import numpy as np

    from ehss_jax.runspec import code_version, write_config
    from ehss_jax.tune.config import parse
    from ehss_jax.tune.run import build_optimizer, check_resume

    raw = {"scenario": "fig4.10", "n_train": 2, "n_test": 2, "set": {"sim.ts": 1e-3, "sim.t_final": 0.01},
           "tune": {"steps": 3, "params": {"controller.lam_max": {"low": 1.0, "high": 50.0}},
                    "objective": [{"metric": "rms_error"}]}}
    cfg = parse(raw)
    d = tmp_path_factory.mktemp("ckpt")
    write_config(str(d), "tune", "", cfg.seed, cfg.fingerprint(), [])
    good = {"step": 1, "steps": 3, "seed": 0, "history": [{}], "curve": [], "g": [0.1], "info": {}, "J": 0.1,
            "scale": 1.0, "wall_s": 1.0, "train_initial": 0.1, "rollouts": 2, "grad_rollouts": 2, "fd_rollouts": 0,
            "best_J": 0.1, "best_u": [0.5], "best_step": 0, "fd_first": 0.01, "fingerprint": cfg.fingerprint(),
            "code": code_version(), "fpe_per_grad": 4.0, "budget": None}
    arrays = {"u": np.full(1, 0.5) if u is None else np.asarray(u, float)}
    import jax.numpy as jnp

    for i, leaf in enumerate(__import__("jax").tree.leaves(build_optimizer(cfg).init(jnp.zeros(1)))):
        arrays[f"opt_{i}"] = np.asarray(leaf)
    arrays["meta"] = np.frombuffer(json.dumps({**good, **meta}).encode(), dtype=np.uint8)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    (d / "checkpoint.npz").write_bytes(buf.getvalue())
    try:
        check_resume(str(d), cfg)
    except ConfigError as e:
        _one_line(e)
