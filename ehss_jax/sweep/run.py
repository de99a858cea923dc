"""Execute a plan: sharded compiled chunks, atomic chunk files, resume, merge.

A chunk is one call of :func:`~ehss_jax.closed_loop.simulate_batch`, padded to
the chunk size (a multiple of the local device count) so every chunk of a
structure hits the same compiled program. Finished chunks are Parquet files
in ``DIR/chunks``, each written atomically; a killed sweep loses at most the
chunk in flight, and ``--resume`` skips what is on disk.
"""

from __future__ import annotations

import glob
import json
import os
import time

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from .. import runspec as R
from .._io import atomic_write_text
from .._memory import free_if_crowded
from ..errors import ConfigError
from ..metrics import to_columns
from ..scenarios import split_overrides
from .plan import Chunk, Plan


def calibrate(runner: "Runner", chunk: Chunk | None = None) -> tuple[float, float]:
    """``(rollout-steps/s, compile s)`` of a short run of ``chunk``'s structure (default the
    runner's first chunk). A dry run calibrates every structure, each a program of its own:
    a crowded process frees them after (:mod:`ehss_jax._memory`)."""
    import dataclasses

    import jax

    from ..closed_loop import simulate_batch

    chunk = runner.plan.chunks[0] if chunk is None else chunk
    n_cal = min(2000, runner.plan.n_steps[chunk.structural])
    # The calibration program has its own (short) length; its compile time stands in for each structure's.
    scn = dataclasses.replace(runner.batch_for(chunk), n_steps=n_cal)
    b = runner.place_batch(scn)
    t0 = time.perf_counter()
    jax.block_until_ready(simulate_batch(b, warn=False))
    t_compile = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(simulate_batch(b, warn=False))
    rate = runner.width * n_cal / (time.perf_counter() - t0)
    free_if_crowded()
    return rate, t_compile


def structure_of(plan: Plan, chunk: Chunk) -> tuple:
    """The compiled program a chunk runs: its scenario, the structural keys fixed and its own, its law."""
    fixed = tuple(sorted(split_overrides(plan.cfg.fixed)[0].items()))
    return (plan.cfg.scenario, fixed, chunk.controller, chunk.structural)


def structures(plan: Plan) -> set:
    """The compiled programs a plan needs: one per scenario structure and law."""
    return {structure_of(plan, c) for c in plan.chunks}


def padded_steps(plan: Plan, width: int) -> int:
    """Rollout-steps as run: every chunk padded to the runner's ``width``."""
    return sum(width * plan.n_steps[c.structural] for c in plan.chunks)


def chunk_path(out_dir: str, chunk: Chunk) -> str:
    return os.path.join(out_dir, "chunks", f"{chunk.id}.parquet")


def _digest_path(out_dir: str, chunk: Chunk) -> str:
    return os.path.join(out_dir, "chunks", f"{chunk.id}.sha256")


def write_chunk(out_dir: str, chunk: Chunk, table) -> None:
    """A chunk's Parquet file and, first, the SHA-256 of its bytes (both atomic): a resume
    trusts a chunk only where the two agree, so an edited value is run again, not merged."""
    import hashlib

    data = R.table_bytes(table)
    atomic_write_text(_digest_path(out_dir, chunk), hashlib.sha256(data).hexdigest())
    from .._io import atomic_write_bytes

    atomic_write_bytes(chunk_path(out_dir, chunk), data)


def row_keys(plan: Plan) -> list[str]:
    """The keys each rollout of a plan sets itself (a ``hardware`` profile is its group's)."""
    cfg = plan.cfg
    return [k for k in cfg.grid if k != "hardware"] + list(cfg.sample) + ["disturbance.seed"]


def group_batch(plan: Plan, controller: str, structural: tuple, rows, width: int):
    """The batch of ``rows`` of one structure group under ``controller``: the config's ``[set]``
    over the group's hardware profile (:func:`~ehss_jax.sweep.config.group_overrides`), then
    the group's structure, then each row's own values."""
    from .config import group_overrides

    fixed, st = group_overrides(plan.cfg, dict(structural))
    return R.make_batch(plan.cfg.scenario, fixed, {**st, "controller.kind": controller}, plan.columns, rows,
                        width, row_keys(plan), skip_missing=True)


def swept_columns(plan: Plan) -> list[str]:
    cols = plan.cfg.swept_keys
    if plan.uses_random_disturbance() or plan.uses_sensor():
        cols = cols + ["disturbance.seed"]
    return cols


class Runner:
    """Runs chunks on the local devices; compiled programs are reused across chunks."""

    def __init__(self, plan: Plan, n_devices: int | None = None):
        import jax

        self.plan = plan
        self.place = R.Devices(jax.local_devices()[: n_devices or None])
        self.devices = self.place.devices
        self.width = self.place.width(plan.cfg.chunk_size)
        self.sharding = self.place.sharding

    def batch_for(self, chunk: Chunk):
        return group_batch(self.plan, chunk.controller, chunk.structural, chunk.rows, self.width)

    @property
    def keys(self) -> list[str]:
        """The keys set per rollout."""
        return row_keys(self.plan)

    def place_batch(self, batch):
        """``batch`` split (the keys set per rollout stay per-rollout) and put on the devices."""
        return self.place.put_batch(R.split(batch, self.keys))

    def run_chunk(self, chunk: Chunk) -> pa.Table:
        from ..closed_loop import simulate_batch

        batch = self.place_batch(self.batch_for(chunk))
        m = simulate_batch(batch, warn=False)  # the sweep checks once per structure and result
        n = len(chunk.rows)
        data = {"sample_id": pa.array(self.plan.columns["sample_id"][chunk.rows], pa.int64()),
                "controller": pa.array([chunk.controller] * n, pa.string())}
        for key in swept_columns(self.plan):
            v = self.plan.columns[key][chunk.rows]
            data[key] = pa.array(v.tolist(), pa.string() if v.dtype == object else None)
        for name, v in to_columns(m, n).items():
            data[name] = pa.array(v)
        return pa.table(data)


def _meta(plan: Plan) -> dict:
    return {"fingerprint": plan.cfg.fingerprint(), "chunk_size": plan.cfg.chunk_size,
            "n_chunks": len(plan.chunks), "rollouts": plan.rollouts, "code": R.code_version()}


def read_plan_meta(out_dir: str, flag: str = "--resume") -> dict:
    """``plan.json``, checked: a corrupt or foreign one is refused in one line."""
    return R.read_meta(out_dir, "plan.json", flag, "sweep", {"fingerprint": str})


def check_matches(plan: Plan, out_dir: str, flag: str) -> None:
    """``plan.json`` is this plan's, field for field (:func:`_meta`): another config, chunk
    size or code is refused as such, any other difference as a corrupt file."""
    old = read_plan_meta(out_dir, flag)
    if old.get("fingerprint") != plan.cfg.fingerprint() or old.get("chunk_size") != plan.cfg.chunk_size:
        raise ConfigError(f"{flag} {out_dir}: its config differs from this one (other values, seed or "
                          "chunk size); allowed: the same config and --chunk-size")
    R.check_code(old, out_dir, flag, "plan.json")
    want = _meta(plan)
    if set(old) != set(want) or any(type(old[k]) is not type(want[k]) or old[k] != want[k] for k in want):
        raise ConfigError(f"{flag} {out_dir}: plan.json is corrupt; allowed: a folder an earlier sweep of this config "
                          "wrote (or start afresh with a new --out)")


def prepare_dir(plan: Plan, out_dir: str, resume: bool, devices: list, owner: bool = True) -> None:
    """Create ``out_dir`` (or check it matches the plan when resuming). The owner (process
    0) locks the folder and clears the debris of a killed run; the other processes of a
    distributed run only check."""
    meta_path = os.path.join(out_dir, "plan.json")
    if resume:
        R.check_kind(out_dir, "sweep")
        check_matches(plan, out_dir, "--resume")
    elif os.path.exists(meta_path):
        raise ConfigError(f"--out {out_dir}: already holds a sweep; allowed: a new folder, or --resume")
    os.makedirs(os.path.join(out_dir, "chunks"), exist_ok=True)
    if not owner:
        return
    R.lock(out_dir)
    for tmp in glob.glob(os.path.join(out_dir, "chunks", ".tmp-*")):
        os.unlink(tmp)  # debris of a chunk that was in flight when the sweep was killed
    if not resume:
        atomic_write_text(meta_path, json.dumps(_meta(plan), indent=1))
        R.write_config(out_dir, "sweep", plan.cfg.text, plan.cfg.seed, plan.cfg.fingerprint(), devices,
                       R.set_file_tables(plan.cfg.set_file))


def execute(plan: Plan, out_dir: str, runner: Runner, process_index: int = 0, process_count: int = 1,
            progress: bool = True) -> int:
    """Run this process's unfinished chunks. Returns how many were run."""
    mine = [c for i, c in enumerate(plan.chunks) if i % process_count == process_index]
    todo = [c for c in mine if not chunk_ok(out_dir, c)]
    done_rollouts = sum(len(c.rows) for c in mine) - sum(len(c.rows) for c in todo)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=sum(len(c.rows) for c in mine), initial=done_rollouts, unit="rollout",
                   desc=f"sweep {plan.cfg.name}" + (f" [{process_index}/{process_count}]" if process_count > 1 else ""),
                   dynamic_ncols=True, smoothing=0.1)
    for i, c in enumerate(todo):
        table = runner.run_chunk(c)
        write_chunk(out_dir, c, table)
        R.test_hook("chunk", out_dir)
        if bar is not None:
            bar.update(len(c.rows))
        if i + 1 == len(todo) or structure_of(plan, todo[i + 1]) != structure_of(plan, c):
            free_if_crowded()  # a grid over a structural key can compile hundreds of programs
    if bar is not None:
        bar.close()
    return len(todo)


def chunk_ok(out_dir: str, chunk: Chunk) -> bool:
    """A finished chunk: a readable Parquet file with its rows, whose bytes have the digest
    written beside it (:func:`write_chunk`). Anything else (garbage, an empty file, a
    truncated or edited one, one without its digest) is removed, to be run again: the rerun
    gives the bytes an uninterrupted run writes."""
    import hashlib

    path, digest = chunk_path(out_dir, chunk), _digest_path(out_dir, chunk)
    if not os.path.exists(path):
        return False
    try:
        with open(path, "rb") as f:
            data = f.read()
        with open(digest) as f:
            ok = f.read().strip() == hashlib.sha256(data).hexdigest()
        ok = ok and pq.ParquetFile(path).metadata.num_rows == len(chunk.rows)
    except Exception:  # noqa: BLE001  (a missing digest, and pyarrow's several kinds on a bad file)
        ok = False
    if not ok:
        os.unlink(path)
    return ok


def wait_for_chunks(plan: Plan, out_dir: str, timeout_s: float = 3600.0, poll_s: float = 0.5) -> None:
    t0 = time.time()
    while True:
        missing = [c for c in plan.chunks if not os.path.exists(chunk_path(out_dir, c))]
        if not missing:
            return
        if time.time() - t0 > timeout_s:
            raise RuntimeError(f"{len(missing)} chunks still missing after {timeout_s:.0f} s (e.g. {missing[0].id})")
        time.sleep(poll_s)


def merge(plan: Plan, out_dir: str) -> pa.Table:
    """Assemble every chunk into ``results.parquet`` (atomically), ordered by controller then sample."""
    missing = [c.id for c in plan.chunks if not os.path.exists(chunk_path(out_dir, c))]
    if missing:
        raise ConfigError(f"--merge {out_dir}: {len(missing)} chunks are not finished (e.g. {missing[0]}); "
                          "allowed: a sweep whose chunks are all done (run it with --resume first)")
    tables = [pq.read_table(chunk_path(out_dir, c)) for c in plan.chunks]
    # Structures differ in their metrics (an observer adds est_rms_*): missing cells are null.
    table = pa.concat_tables(tables, promote_options="default")
    order = {c: i for i, c in enumerate(plan.cfg.controllers)}
    ctrl_rank = np.array([order[c] for c in table.column("controller").to_pylist()])
    idx = np.lexsort((table.column("sample_id").to_numpy(), ctrl_rank))
    table = table.take(pa.array(idx))
    R.write_table(os.path.join(out_dir, "results.parquet"), table)
    return table


def sweep_warnings(plan: Plan) -> list[str]:
    """The settings checks (:func:`ehss_jax.checks.numerical_warnings`) of every structure of
    the plan over all its rows (a grid over ``eps1`` is checked at its smallest), each once."""
    from ..checks import numerical_warnings

    cfg, out = plan.cfg, []
    groups: dict = {}
    for c in plan.chunks:
        groups.setdefault((c.controller, c.structural), []).append(c.rows)
    swept = [k for k in row_keys(plan) if k != "disturbance.seed"]
    for (ctrl, st), rows in groups.items():
        rows = np.concatenate(rows)
        # The checks read extremes (the smallest eps1, the largest ts, any phi = 0): the rows at
        # each swept number's least and greatest value stand for all of them.
        pick = {int(rows[0])}
        for k in swept:
            v = plan.columns[k][rows]
            if v.dtype != object:
                pick |= {int(rows[np.argmin(v)]), int(rows[np.argmax(v)])}
        rows = np.asarray(sorted(pick))
        scn = group_batch(plan, ctrl, st, rows, len(rows))
        for w in numerical_warnings(scn, cfg.scenario):
            w = f"{ctrl}: {w}"
            if w not in out:
                out.append(w)
    return out


def result_warnings(plan: Plan, table: pa.Table) -> list[str]:
    """The results checks (:func:`ehss_jax.checks.result_warnings`: stuck equilibria) per law."""
    from ..checks import reference_amplitude, result_warnings as check
    from ..scenarios import structure

    cfg, out = plan.cfg, []
    cols = table.to_pydict()
    fixed_struct, numeric = split_overrides(cfg.fixed)
    step = reference_amplitude(structure(cfg.scenario, fixed_struct))  # NaN unless a constant reference
    amp = cols.get("reference.amplitude", numeric.get("reference.amplitude", step))
    amp = np.where(np.isnan(step), np.nan, np.abs(np.asarray(amp, float)))
    ctrl = np.asarray(cols["controller"])
    for c in cfg.controllers:
        sel = ctrl == c
        m = {k: np.asarray(cols[k], dtype=object)[sel] for k in ("rms_error", "saturation_fraction", "diverged")}
        a = np.broadcast_to(np.asarray(amp, float), ctrl.shape)[sel]
        out += [f"{c}: {w}" for w in check(m, a)]
    return out
