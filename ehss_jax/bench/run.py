"""Run a bench on the sweep machinery: one sweep per condition and gain set, each
with its chunks, atomic chunk files and resume, then one merged table.

``DIR/sweeps/<condition>/<sweep id>/`` is an ordinary sweep folder
(``ehss sweep --merge`` reads it); ``DIR/results.parquet`` stacks their rows with
``condition`` and ``gains`` columns.
"""

from __future__ import annotations

import json
import os

import numpy as np
import pyarrow as pa

from .. import runspec as R
from .._io import atomic_write_text
from ..errors import ConfigError
from ..sweep import run as sweep_run
from ..sweep.plan import make_plan
from .config import BenchConfig


def sub_dir(out: str, cond, sweep_id: str) -> str:
    return os.path.join(out, "sweeps", cond.name, sweep_id)


def plans(cfg: BenchConfig) -> list:
    """``(condition, gain set, sweep id, Plan)`` for every sweep of the bench."""
    return [(cond, g, sid, make_plan(sc)) for cond in cfg.conditions for g, sid, sc in cfg.sweeps(cond)]


def prepare_dir(cfg: BenchConfig, out: str, resume: bool, devices: list, ps: list = (), tuned: bool = False) -> None:
    """Create (or, resuming, check) the bench folder and lock it. Resuming, every sweep folder
    already there (``ps``: the :func:`plans`) is checked too, before anything runs; ``tuned``:
    a bench under ``--tune``, a kind of its own (``runspec.KINDS``)."""
    kind = "bench-tune" if tuned else "bench"  # the CLI checks a resumed folder's kind first
    R.claim(out, resume, "bench-plan.json", "bench")
    if resume:
        meta = R.read_meta(out, "bench-plan.json", "--resume", "bench", {"fingerprint": str})
        if meta["fingerprint"] != cfg.fingerprint():
            raise ConfigError(f"--resume {out}: its config differs from this one; allowed: the same config")
        R.check_code(meta, out, "--resume", "bench-plan.json")
        if set(meta) != {"fingerprint", "code"}:
            raise ConfigError(f"--resume {out}: bench-plan.json is corrupt; allowed: a folder an earlier bench of "
                              "this config wrote (or start afresh with a new --out)")
        for cond, _, sid, plan in ps:
            d = sub_dir(out, cond, sid)
            if os.path.exists(os.path.join(d, "plan.json")):
                sweep_run.check_matches(plan, d, "--resume")
        return
    atomic_write_text(os.path.join(out, "bench-plan.json"),
                      json.dumps({"fingerprint": cfg.fingerprint(), "code": R.code_version()}))
    R.write_config(out, kind, cfg.text, cfg.seed, cfg.fingerprint(), devices,
                   [(path, f"provenance.gains.{law}.{json.dumps(g)}", cfg.gains[law][g])
                    for law, sets in cfg.gain_files.items() for g, path in sets.items()]
                   + [(None, f"provenance.fronts.{law}.{json.dumps(name)}",
                       {**{k: f[k] for k in ("metric", "reduce", "level", "label")},
                        **{f"limit.{s[len(name) + 1:]}": lim for s, lim in f["points"].items()}})
                      for law, fr in cfg.fronts.items() for name, f in fr.items()])


def execute(cfg: BenchConfig, out: str, n_devices=None, process_index=0, process_count=1, progress=True,
            ps: list | None = None):
    """Run every unfinished chunk of this process; process 0 then merges. Returns the
    merged table (process 0) or ``None``. ``ps``: the :func:`plans`, if already made."""
    ps = plans(cfg) if ps is None else ps
    bar = None
    if progress and process_index == 0:
        from tqdm import tqdm

        bar = tqdm(total=sum(p.rollouts for *_, p in ps), unit="rollout", desc=f"bench {cfg.name}",
                   dynamic_ncols=True, smoothing=0.1)
    for cond, g, sid, plan in ps:
        d = sub_dir(out, cond, sid)
        if process_index == 0:
            sweep_run.prepare_dir(plan, d, os.path.exists(os.path.join(d, "plan.json")), [])
        else:
            from .._runcli import wait_for

            wait_for(os.path.join(d, "plan.json"))
        # Compiled programs are cached by structure and width, so sweeps of one
        # structure (a law's thesis and tuned gains) share them.
        sweep_run.execute(plan, d, sweep_run.Runner(plan, n_devices), process_index, process_count, progress=False)
        if bar is not None:
            bar.update(plan.rollouts)
    if bar is not None:
        bar.close()
    if process_index != 0:
        return None
    tables = []
    for cond, g, sid, plan in ps:
        d = sub_dir(out, cond, sid)
        sweep_run.wait_for_chunks(plan, d)
        t = sweep_run.merge(plan, d)
        n = t.num_rows
        t = t.append_column("condition", pa.array([cond.name] * n, pa.string()))
        t = t.append_column("gains", pa.array([g] * n, pa.string()))
        tables.append(t)
    table = pa.concat_tables(tables, promote_options="default")
    # Table order: conditions as configured, laws as listed, thesis first, then samples.
    cond_rank = {c.name: i for i, c in enumerate(cfg.conditions)}
    entry_rank = {e: i for i, e in enumerate(cfg.entries)}
    c = np.array([cond_rank[x] for x in table.column("condition").to_pylist()])
    e = np.array([entry_rank[(a, b)] for a, b in zip(table.column("controller").to_pylist(),
                                                       table.column("gains").to_pylist())])
    idx = np.lexsort((table.column("sample_id").to_numpy(), e, c))
    table = table.take(pa.array(idx))
    R.write_table(os.path.join(out, "results.parquet"), table)
    return table
