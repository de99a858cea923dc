"""Every resumable file validated whole (hostile input, round three): a real folder of each
kind (a trust-region tune, a ``--compare``, a front, a ``bench --tune``), each of its files
corrupted one field at a time; the resume must refuse in one line with exit 2 and change
nothing. Folders resume only as their own kind; budgets below a method's minimum and the
bench's front tables are refused before any compute."""

import copy
import hashlib
import io
import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ehss_jax.cli import main

# Real runs killed and resumed, and 300-example property tests over their files: the slow tier.
pytestmark = pytest.mark.slow

TUNE = """
name = "rf"
scenario = "fig4.10"
controller = "bs_tv"
seed = 3
n_train = 3
n_test = 3
[set]
"sim.ts" = 1e-3
"sim.t_final" = 0.05
[sample."plant.dkl"]
dist = "uniform"
low = -2500.0
high = 2500.0
[tune]
{tune}
learning_rate = 0.1
checkpoint_every = 1
baseline = "none"
chaos = false
fpe_per_grad_rollout = 3.0
[tune.params."controller.lam_max"]
low = 5.0
high = 200.0
[tune.params."controller.eps1"]
low = 0.1
high = 10.0
[[tune.objective]]
metric = "rms_error"
"""
FRONT = """
[tune.front]
metric = "chattering_valve"
reduce = "max"
limits = [30.0]
"""
# The bench's name holds a law's name: tuning/<law>.json's conditions must not be parsed from it.
BENCH = """
name = "smc-bench"
controllers = ["smc"]
n_samples = 2
seed = 9
chunk_size = 2
[tune]
method = "random"
budget = 60
n_train = 2
[tune.params.smc."controller.W"]
low = 1e5
high = 1e9
[[tune.objective]]
metric = "rms_error"
[[condition]]
name = "step"
scenario = "fig4.16-tv"
[condition.set]
"sim.ts" = 1e-3
"sim.t_final" = 0.05
[[condition]]
name = "sine"
scenario = "fig4.10"
[condition.set]
"sim.ts" = 1e-3
"sim.t_final" = 0.05
"""
SWEEP = 'name = "sw"\nscenario = "fig4.10"\nn_samples = 2\n[set]\n"sim.t_final" = 0.01\n"sim.ts" = 1e-3\n'


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    """``kind -> (folder, resume argv)`` of finished runs: what a resume reads is all there."""
    d = tmp_path_factory.mktemp("resumable")
    specs = {"tune": (TUNE.format(tune='method = "gradient"\nsteps = 3\noptimizer = "trust_region"'), []),
             "compare": (TUNE.format(tune="budget = 60"), ["--compare"]),
             "front": (TUNE.format(tune='method = "cmaes"\nbudget = 36') + FRONT, [])}
    out = {}
    for kind, (text, flags) in specs.items():
        p = d / f"{kind}.toml"
        p.write_text(text)
        assert main(["tune", str(p), "--out", str(d / kind), "--no-progress", *flags]) == 0, kind
        out[kind] = (d / kind, ["tune", "--resume", str(d / kind), "--no-progress", *flags])
    p = d / "bench.toml"
    p.write_text(BENCH)
    assert main(["bench", str(p), "--tune", "--out", str(d / "bench"), "--no-progress"]) == 0
    out["bench"] = (d / "bench", ["bench", "--resume", str(d / "bench"), "--tune", "--no-progress"])
    p = d / "sweep.toml"
    p.write_text(SWEEP)
    assert main(["sweep", str(p), "--out", str(d / "sweep"), "--no-progress"]) == 0
    out["sweep"] = (d / "sweep", ["sweep", "--resume", str(d / "sweep"), "--no-progress"])
    return out


def _snapshot(folder) -> dict:
    h = {}
    for root, _, files in os.walk(folder):
        for f in files:
            if f != ".lock":
                path = os.path.join(root, f)
                h[os.path.relpath(path, folder)] = hashlib.sha256(open(path, "rb").read()).hexdigest()
    return h


def _refused(capsys, argv, folder) -> str:
    before = _snapshot(folder)
    capsys.readouterr()
    rc = main(argv)
    err = capsys.readouterr().err
    assert rc == 2, err[-2000:]
    assert err.startswith("ehss: error: ") and err.count("\n") == 1 and "Traceback" not in err, err
    assert _snapshot(folder) == before, "a refused resume changed the folder"
    return err


def _json_files(kind: str, folder) -> list:
    sub = {"compare": "compare-runs", "front": "points", "bench": "tuning"}.get(kind)
    if sub is None:
        return []
    return sorted(os.path.join(sub, f) for f in os.listdir(folder / sub) if f.endswith(".json"))


def fields(v, pre=()):
    """Every field of a JSON value, nested ones included (the root too)."""
    yield pre
    if isinstance(v, dict):
        for k, x in v.items():
            yield from fields(x, pre + (k,))
    elif isinstance(v, list):
        for i, x in enumerate(v):
            yield from fields(x, pre + (i,))


def replaced(v, path, new):
    if not path:
        return new
    v = copy.deepcopy(v)
    cur = v
    for k in path[:-1]:
        cur = cur[k]
    cur[path[-1]] = new
    return v


# Values no field of any resumable file may hold: a string where a number, list or table
# belongs (the name fields must name their own run), a foreign table, a list of strings, and
# integers too large for a float.
CORRUPT = ["x", {"x": 1}, [["x"]], 10**400, -(10**400)]


def _checkpoint(folder):
    with np.load(folder / "checkpoint.npz") as z:
        arrays = {k: z[k] for k in z.files}
    return arrays, json.loads(bytes(arrays.pop("meta")).decode())


def _write_checkpoint(folder, arrays, meta) -> None:
    buf = io.BytesIO()
    np.savez(buf, **arrays, meta=np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8))
    (folder / "checkpoint.npz").write_bytes(buf.getvalue())


SETTINGS = settings(max_examples=300, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


@SETTINGS
@given(st.sampled_from(["compare", "front", "bench"]), st.integers(0, 10**6), st.integers(0, 10**6),
       st.sampled_from(CORRUPT))
def test_any_field_of_a_result_file_corrupted_is_refused_whole(folders, capsys, kind, which, where, bad):
    folder, argv = folders[kind]
    files = _json_files(kind, folder)
    rel = files[which % len(files)]
    path = folder / rel
    good = path.read_text()
    value = json.loads(good)
    paths = list(fields(value))
    field = paths[where % len(paths)]
    try:
        path.write_text(json.dumps(replaced(value, field, bad)))
        err = _refused(capsys, argv, folder)
    finally:
        path.write_text(good)
    assert os.path.basename(rel) in err


@SETTINGS
@given(st.integers(0, 10**6), st.sampled_from(CORRUPT))
def test_any_field_of_a_checkpoint_corrupted_is_refused_whole(folders, capsys, where, bad):
    folder, argv = folders["tune"]
    good = (folder / "checkpoint.npz").read_bytes()
    arrays, meta = _checkpoint(folder)
    paths = [p for p in fields(meta) if p]
    field = paths[where % len(paths)]
    try:
        _write_checkpoint(folder, arrays, replaced(meta, field, bad))
        err = _refused(capsys, argv, folder)
    finally:
        (folder / "checkpoint.npz").write_bytes(good)
    assert "checkpoint.npz" in err or "another" in err


def test_every_array_of_a_trust_region_checkpoint_is_checked(folders, capsys):
    """Each array of the optimiser's state and the gains: NaN, one more element, strings, a
    negative or infinite radius, an asymmetric Hessian, a ring point outside the box, a
    negative count; each refused, the folder unchanged."""
    folder, argv = folders["tune"]
    good = (folder / "checkpoint.npz").read_bytes()
    arrays, meta = _checkpoint(folder)
    names = {"u": "u", "opt_0": "delta", "opt_1": "H", "opt_2": "X", "opt_3": "F", "opt_4": "count"}
    assert set(arrays) == set(names)
    cases = []
    for k, a in arrays.items():
        cases += [(k, np.full(a.shape, np.nan)), (k, np.append(a, 0.0)), (k, np.full(a.shape, "x"))]
    cases += [("opt_0", np.asarray(-0.1)), ("opt_0", np.asarray(0.0)), ("opt_0", np.asarray(np.inf)),
              ("opt_0", np.asarray(1e300)), ("opt_1", np.array([[1.0, 2.0], [0.0, 1.0]])),
              ("opt_2", np.full(arrays["opt_2"].shape, 2.0)), ("opt_3", np.full(arrays["opt_3"].shape, -np.inf)),
              ("opt_4", np.asarray(-1, np.int32)), ("u", np.array([1.5, 0.5]))]
    try:
        for k, a in cases:
            _write_checkpoint(folder, {**arrays, k: a}, meta)
            assert "checkpoint.npz is corrupt" in _refused(capsys, argv, folder), (names[k], a)
    finally:
        (folder / "checkpoint.npz").write_bytes(good)


@pytest.mark.parametrize("field,value", [("J", math.nan), ("best_J", -math.inf), ("scale", 0.0),
                                         ("train_initial", math.nan), ("rollouts", -1), ("best_step", 99),
                                         ("queue", [[[0.5], 0.1]]), ("queue", [[[0.5, 2.0], 0.1]]),
                                         ("history", [{"step": 0}] * 3), ("curve", [{"fpe": 1.0}]),
                                         ("info", {"objective": 0.1})])
def test_checkpoint_values_that_would_change_the_result_are_refused(folders, capsys, field, value):
    """The faults found: a NaN J or a -inf best J resumed silently into other gains; bad queue,
    history, curve or info entries crashed."""
    folder, argv = folders["tune"]
    good = (folder / "checkpoint.npz").read_bytes()
    arrays, meta = _checkpoint(folder)
    try:
        _write_checkpoint(folder, arrays, {**meta, field: value})
        assert "checkpoint.npz is corrupt" in _refused(capsys, argv, folder)
    finally:
        (folder / "checkpoint.npz").write_bytes(good)


def test_an_untouched_folder_still_resumes(folders, capsys):
    """The validators accept what the writers wrote: every folder resumes (exit 0), and a
    finished trust-region run resumed gives its gains again."""
    folder, argv = folders["tune"]
    before = json.load(open(folder / "tune.json"))["params"]
    assert main(argv) == 0
    assert json.load(open(folder / "tune.json"))["params"] == before
    for kind in ("compare", "front", "bench"):
        assert main(folders[kind][1]) == 0, kind


def test_a_folder_resumes_only_as_its_kind(folders, capsys, tmp_path):
    """A --compare folder without --compare, a plain run with --compare, a bench as a tuning
    run and back, a bench --tune without --tune, a sweep as a tuning run: each refused,
    naming the command that resumes it."""
    cmp_, tune, bench = folders["compare"][0], folders["tune"][0], folders["bench"][0]
    cases = [(["tune", "--resume", str(cmp_)], cmp_, f"'ehss tune --resume {cmp_} --compare'"),
             (["tune", "--resume", str(tune), "--compare"], tune, f"'ehss tune --resume {tune}'"),
             (["tune", "--resume", str(bench)], bench, f"'ehss bench --resume {bench} --tune'"),
             (["bench", "--resume", str(tune)], tune, f"'ehss tune --resume {tune}'"),
             (["bench", "--resume", str(bench)], bench, f"'ehss bench --resume {bench} --tune'")]
    sw = folders["sweep"][0]
    cases.append((["tune", "--resume", str(sw)], sw, f"'ehss sweep --resume {sw}'"))
    for argv, folder, how in cases:
        err = _refused(capsys, argv + ["--no-progress"], folder)
        assert "it holds a" in err and how in err, (argv, err)


def test_the_bench_names_its_tuning_conditions_exactly(folders):
    """A bench whose name holds a law's name ("smc-bench", law "smc") keeps its condition names."""
    r = json.load(open(folders["bench"][0] / "tuning" / "smc.json"))
    assert sorted(r["train_per_condition"]) == ["sine", "step"]


def test_an_all_diverged_comparison_resumes_and_claims_nothing(tmp_path):
    """Runs whose every held-out objective is infinite are written as null and read back as
    infinities; nothing "reached CMA-ES's final value" when that value is infinite."""
    from ehss_jax.tune.compare import RUNS, read_run, summarise, to_markdown
    from ehss_jax.tune.config import parse
    import tomllib

    cfg = parse(tomllib.loads(TUNE.format(tune="budget = 60")), TUNE, "rf")
    inf_run = {"method": "cmaes", "seed": cfg.seed, "fpe": 60.0, "rollouts": 60, "grad_rollouts": 0, "wall_s": 1.0,
               "train_final": None, "test_final": None, "u": [0.5, 0.5],
               "params": dict(zip(cfg.keys, [10.0, 1.0])), "curve": [{"fpe": 6.0, "test": None}], "skipped": 0,
               "steps": 5}
    (tmp_path / RUNS).mkdir()
    (tmp_path / RUNS / "cmaes-0.json").write_text(json.dumps(inf_run))
    run = read_run(str(tmp_path), cfg, "cmaes", cfg.seed)
    assert run["test_final"] == math.inf and run["curve"][0]["test"] == math.inf
    runs = {"cmaes": [run], "gradient": [{**run, "method": "gradient"}]}
    s = summarise(runs, 60.0)
    assert s["cmaes_target"] is None and all(m["fpe_to_cmaes"] is None for m in s["methods"].values())
    s.update(test_initial=0.1, versus={"a": "gradient", "b": "cmaes", "p_a_beats_b": 0.5, "low": 0.4, "high": 0.6},
             worse_than_initial=[])
    md = to_markdown(cfg, s, 3.0)
    assert "reached CMA-ES's final value after" not in md and "not finite" in md


def test_compare_closes_the_files_it_reads(folders, tmp_path):
    """No ResourceWarning on a resumed --compare (files read through context managers)."""
    import shutil

    folder = tmp_path / "compare"
    shutil.copytree(folders["compare"][0], folder)  # this process holds the original's lock
    os.unlink(folder / ".lock")
    env = {**os.environ, "PYTHONWARNINGS": "default"}
    p = subprocess.run([sys.executable, "-m", "ehss_jax.cli", "tune", "--resume", str(folder), "--compare",
                        "--no-progress"], env=env, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "ResourceWarning" not in p.stderr, p.stderr[-2000:]


@pytest.mark.parametrize("tune,flags,needle", [
    ('method = "cmaes"\nbudget = 5', [], "cmaes spends before it can stop"),
    ("budget = 13", ["--compare"], "allowed: at least"),
    ('method = "gradient"\nbudget = 10\noptimizer = "trust_region"', [], "gradient spends before it can stop"),
    ("budget = 5", [], "auto spends before it can stop"),
])
def test_a_budget_below_a_methods_minimum_is_refused(capsys, tmp_path, tune, flags, needle):
    p = tmp_path / "b.toml"
    p.write_text(TUNE.format(tune=tune))
    out = tmp_path / "out"
    capsys.readouterr()
    assert main(["tune", str(p), "--out", str(out), "--no-progress", *flags]) == 2
    err = capsys.readouterr().err
    assert needle in err and err.count("\n") == 1 and not out.exists(), err


def test_a_bench_budget_below_one_generation_over_its_conditions_is_refused(capsys, tmp_path):
    p = tmp_path / "b.toml"
    p.write_text(BENCH.replace("budget = 60", "budget = 12"))  # a generation: 4 x 2 draws x 2 conditions = 16
    capsys.readouterr()
    assert main(["bench", str(p), "--tune", "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "tune.budget (smc)" in err and "16" in err and not (tmp_path / "o").exists(), err


@pytest.mark.parametrize("edit,needle", [
    (("metric", '"nope"'), "is unknown or not measured"),
    (("reduce", '"p95"'), "reduce: 'p95'"),
    (("level", "2.0"), "alpha: 2"),
    (("level", "nan"), "level: nan; allowed: a finite number"),
    (("limit", "-inf"), "limit"),
])
def test_a_front_folders_tables_are_checked_when_a_bench_reads_them(folders, capsys, tmp_path, edit, needle):
    """The [front] table of a front folder's gain files, read by a bench: an unknown metric, a
    reduction the tuner has not, a level out of range or NaN, a limit of -inf; and a duplicate
    point name. Each refused before any sweep, in one line."""
    import re
    import shutil

    src = folders["front"][0]
    fr = tmp_path / "front"
    fr.mkdir()
    for f in os.listdir(src):
        if f.startswith("gains-"):
            shutil.copy(src / f, fr / f)
    key, value = edit
    f = sorted(fr.iterdir())[0]
    text = f.read_text()
    if key == "level":  # a level belongs to a cvar (alpha) or a quantile (q)
        text = re.sub(r'^reduce = .*$', 'reduce = "cvar"', text, flags=re.M)
    f.write_text(re.sub(rf"^{key} = .*$", f"{key} = {value}", text, flags=re.M))
    err = _bench_refused(capsys, tmp_path, fr)
    assert needle in err, err


def _bench_refused(capsys, tmp_path, fr) -> str:
    """The refusal of a bench whose one gain set is the front folder ``fr``: one line, nothing written."""
    cfg = tmp_path / "b.toml"
    cfg.write_text(BENCH[:BENCH.index("[tune]")].replace('controllers = ["smc"]', 'controllers = ["bs_tv"]')
                   + f'[gains]\nbs_tv = {{ fr = "{fr}" }}\n' + BENCH[BENCH.index("[[condition]]"):])
    capsys.readouterr()
    assert main(["bench", str(cfg), "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and not (tmp_path / "o").exists(), err
    return err


def test_a_front_folder_with_a_point_twice_is_refused(folders, capsys, tmp_path):
    import shutil

    src = folders["front"][0]
    fr = tmp_path / "front"
    fr.mkdir()
    files = sorted(f for f in os.listdir(src) if f.startswith("gains-"))
    for f in files:
        shutil.copy(src / f, fr / f)
    shutil.copy(src / files[0], fr / "gains-copy.toml")
    assert "as another file of the folder does" in _bench_refused(capsys, tmp_path, fr)


@pytest.mark.parametrize("kind,phase", [("compare", "compare_run"), ("front", "front_point"),
                                        ("bench", "bench_tuning")])
def test_kill_and_resume_gives_the_uninterrupted_result(tmp_path, kind, phase):
    """SIGKILL where the first result file was written, then --resume: every gain file and
    result the same bytes as an uninterrupted run's (timings aside)."""
    text = {"compare": TUNE.format(tune="budget = 60"), "front": TUNE.format(tune='method = "cmaes"\nbudget = 36')
            + FRONT, "bench": BENCH}[kind]
    flags = {"compare": ["--compare"], "front": [], "bench": ["--tune"]}[kind]
    cmd = "bench" if kind == "bench" else "tune"
    p = tmp_path / "c.toml"
    p.write_text(text)

    def run(out, env=None, resume=False):
        argv = [cmd, "--resume", str(out)] if resume else [cmd, str(p), "--out", str(out)]
        return subprocess.run([sys.executable, "-m", "ehss_jax.cli", *argv, "--no-progress", *flags],
                              capture_output=True, text=True, env=env, timeout=900)

    ref, out = tmp_path / "ref", tmp_path / "run"
    assert run(ref).returncode == 0
    r = run(out, env=dict(os.environ, EHSS_TEST_KILL_AT=phase))
    assert r.returncode == -9, r.stderr[-2000:]
    r = run(out, resume=True)
    assert r.returncode == 0, r.stderr[-2000:]

    def results(d):
        got = {}
        for root, _, files in os.walk(d):
            for f in files:
                rel = os.path.relpath(os.path.join(root, f), d)
                if f.endswith(".toml") and f != "config.toml" or f.endswith(".csv"):
                    got[rel] = open(os.path.join(root, f), "rb").read()
                elif f.endswith(".json") and not f.startswith("."):
                    got[rel] = json.dumps(_no_walls(json.load(open(os.path.join(root, f)))))
        return got

    a, b = results(out), results(ref)
    assert a.keys() == b.keys()
    for k in a:
        assert a[k] == b[k], k


def _no_walls(v):
    """A result without its wall times and the folder paths it names."""
    if isinstance(v, dict):
        return {k: _no_walls(x) for k, x in v.items() if "wall" not in k and k not in ("out", "path", "estimated_s")}
    if isinstance(v, list):
        return [_no_walls(x) for x in v]
    return v


@SETTINGS
@given(st.sampled_from(["sweep", "bench"]), st.integers(0, 10**6), st.sampled_from(CORRUPT))
def test_any_field_of_a_plan_corrupted_is_refused_whole(folders, capsys, tmp_path_factory, which, where, bad):
    """A sweep's plan.json and a bench's bench-plan.json, one field replaced."""
    folder, argv = folders[which]
    path = folder / ("plan.json" if which == "sweep" else "bench-plan.json")
    good = path.read_text()
    value = json.loads(good)
    paths = list(fields(value))
    try:
        path.write_text(json.dumps(replaced(value, paths[where % len(paths)], bad)))
        err = _refused(capsys, argv, folder)
    finally:
        path.write_text(good)
    assert path.name in err or "differs" in err


def test_an_edited_chunk_is_run_again_not_merged(folders, tmp_path):
    """A chunk whose value was changed (still a readable Parquet file with its rows) does not
    match its digest: the resume runs it again, and results.parquet is the uninterrupted one."""
    import shutil

    import pyarrow as pa
    import pyarrow.parquet as pq

    src = folders["sweep"][0]
    d = tmp_path / "sweep"
    shutil.copytree(src, d)
    os.unlink(d / ".lock")
    chunk = next((d / "chunks").glob("*.parquet"))
    t = pq.read_table(chunk)
    col = t.column_names.index("rms_error")
    pq.write_table(t.set_column(col, "rms_error", pa.array(np.asarray(t.column(col)) * 2)), chunk)
    os.unlink(d / "results.parquet")
    assert main(["sweep", "--resume", str(d), "--no-progress"]) == 0
    assert pq.read_table(d / "results.parquet").equals(pq.read_table(src / "results.parquet"))
    assert pq.read_table(chunk).equals(pq.read_table(src / "chunks" / chunk.name))


def test_another_points_file_or_a_tuning_without_gains_is_refused(folders, capsys):
    """The faults found: a front resumed silently from another point's file (wrong gains, or a
    point lost); bench --tune's tuning/<law>.json without "gains" ended in a traceback."""
    folder, argv = folders["front"]
    pts = folder / "points"
    good = (pts / "unconstrained.json").read_text()
    try:
        (pts / "unconstrained.json").write_text((pts / "30.json").read_text())
        assert "points/unconstrained.json is corrupt" in _refused(capsys, argv, folder)
    finally:
        (pts / "unconstrained.json").write_text(good)
    folder, argv = folders["bench"]
    path = folder / "tuning" / "smc.json"
    good = path.read_text()
    try:
        r = json.loads(good)
        del r["gains"]
        path.write_text(json.dumps(r))
        assert "tuning/smc.json is corrupt" in _refused(capsys, argv, folder)
    finally:
        path.write_text(good)
