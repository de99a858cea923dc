"""Run folders: one writer at a time (a lock), the config copied with its provenance, the
folder's own metadata read back with every field checked, and tables written atomically."""

from __future__ import annotations

import io
import json
import os

from .._io import atomic_write_bytes, atomic_write_text, provenance, toml_table
from ..errors import ConfigError

_LOCKS: dict = {}  # out folder -> open lock file, held for the life of the process


def code_version() -> str:
    """What a run folder's results depend on besides its config: the package version and the
    metric columns (their names in order). A folder written by other code is never resumed
    into, so one results table never mixes two versions."""
    import hashlib

    from .. import __version__
    from ..metrics import ALL_METRIC_NAMES

    digest = hashlib.sha256(json.dumps(list(ALL_METRIC_NAMES)).encode()).hexdigest()[:8]
    return f"{__version__}+m{digest}"


def check_code(meta: dict, out_dir: str, flag: str, file: str) -> None:
    """Refuse a folder whose ``file`` was written by other code (or by code before this check)."""
    have, want = meta.get("code"), code_version()
    if have != want:
        raise ConfigError(f"{flag} {out_dir}: {file} was written by another version of ehss "
                          f"({have or 'unrecorded'}, this one is {want}); allowed: a folder this version wrote, "
                          "or start afresh with a new --out")


def lock(out_dir: str) -> None:
    """One writer per folder: a second ``--resume`` of a running sweep or tuning run is
    refused, so neither can delete the other's temporary files or checkpoints mid-write."""
    import fcntl

    key = os.path.abspath(out_dir)
    if key in _LOCKS:
        return
    f = open(os.path.join(out_dir, ".lock"), "w")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.close()
        raise ConfigError(f"{out_dir}: another ehss process is writing this folder; allowed: wait for it, "
                          "or use another --out") from None
    _LOCKS[key] = f


def claim(out_dir: str, resume: bool, marker: str, what: str) -> None:
    """Take a run folder: resuming, it must hold ``marker`` (what an earlier ``what`` wrote);
    afresh, it must not. Either way it exists and is locked afterwards."""
    held = os.path.exists(os.path.join(out_dir, marker))
    if resume and not held:
        raise ConfigError(f"--resume {out_dir}: no {marker} there; allowed: a folder an earlier {what} wrote")
    if not resume and held:
        raise ConfigError(f"--out {out_dir}: already holds a {what}; allowed: a new folder, or --resume")
    os.makedirs(out_dir, exist_ok=True)
    lock(out_dir)


# Every kind of run folder, and the command that resumes it.
KINDS = {"sweep": "ehss sweep --resume {out}", "tune": "ehss tune --resume {out}",
         "compare": "ehss tune --resume {out} --compare", "front": "ehss tune --resume {out}",
         "bench": "ehss bench --resume {out}", "bench-tune": "ehss bench --resume {out} --tune"}


def folder_kind(out_dir: str) -> str | None:
    """The kind of run ``out_dir`` holds (:data:`KINDS`): its ``config.toml``'s
    ``provenance.kind``, or, in a folder written before kinds were recorded, what its files
    say; ``None`` where no run is there (or its ``config.toml`` does not parse)."""
    from .._validate import read_toml

    path = os.path.join(out_dir, "config.toml")
    if not os.path.exists(path):
        return None
    try:
        prov = read_toml(path)[0].get("provenance")
    except ConfigError:
        return None
    kind = prov.get("kind") if isinstance(prov, dict) else None
    if kind is not None:
        return kind
    if os.path.exists(os.path.join(out_dir, "bench-plan.json")):
        return "bench-tune" if os.path.isdir(os.path.join(out_dir, "tuning")) else "bench"
    for marker, k in (("plan.json", "sweep"), ("compare-runs", "compare"), ("points", "front")):
        if os.path.exists(os.path.join(out_dir, marker)):
            return k
    return "tune"


def check_kind(out_dir: str, want: str, *also: str) -> None:
    """Refuse to resume ``out_dir`` as a ``want`` run (or one of ``also``) when it holds another
    kind, naming the command that resumes it."""
    have = folder_kind(out_dir)
    if have is not None and have not in (want, *also):
        how = KINDS.get(have)
        allowed = f"'{how.format(out=out_dir)}'" if how else "a new --out"
        raise ConfigError(f"--resume {out_dir}: it holds a {have} run, not a {want} run; allowed: {allowed}")


def write_config(out_dir: str, kind: str, text: str, seed: int, fingerprint: str, devices: list,
                 tables: list = ()) -> None:
    """``config.toml``: the config as given plus a ``[provenance]`` table (the run's kind,
    version, seed, fingerprint, devices) and ``tables``, ``(comment or None, name, values)``
    each: what a resume needs without the files the config named (a set file's values, gain
    files)."""
    prov = provenance(kind.split("-")[0] if kind in KINDS else kind, seed, fingerprint, devices, kind)
    for comment, name, values in tables:
        prov += "\n" + (f"# {comment}\n" if comment else "") + toml_table(name, values)
    atomic_write_text(os.path.join(out_dir, "config.toml"), text.rstrip() + prov)


def set_file_tables(set_file: dict) -> list:
    """The provenance table of a set file's values (none without one)."""
    return [(None, "provenance.set_file", set_file)] if set_file else []


def read_meta(out_dir: str, file: str, flag: str, what: str, fields: dict) -> dict:
    """A folder's JSON metadata ``file``, every field in ``fields`` (name -> type) present and
    of its type; missing, corrupt or foreign is one line naming ``what`` wrote it."""
    path = os.path.join(out_dir, file)
    if not os.path.exists(path):
        raise ConfigError(f"{flag} {out_dir}: no {file} there; allowed: a folder an earlier {what} wrote")
    try:
        with open(path) as f:
            meta = json.load(f)
        if not isinstance(meta, dict) or any(not isinstance(meta.get(k), t) or isinstance(meta.get(k), bool)
                                             for k, t in fields.items()):
            raise ValueError
    except (OSError, ValueError):
        raise ConfigError(f"{flag} {out_dir}: {file} is corrupt; allowed: a folder an earlier {what} wrote "
                          "(or start afresh with a new --out)") from None
    return meta


def read_config(path: str) -> tuple:
    """``(table, text, default name, folder)`` of a config file: its name without the suffix
    names the run unless the config does, and relative paths in it start at its folder."""
    from .._validate import read_toml

    raw, text = read_toml(path)
    return raw, text, os.path.splitext(os.path.basename(path))[0], os.path.dirname(os.path.abspath(path))


def table_bytes(table) -> bytes:
    """A pyarrow table as Parquet bytes, for an atomic write."""
    import pyarrow.parquet as pq

    buf = io.BytesIO()
    pq.write_table(table, buf)
    return buf.getvalue()


def write_table(path: str, table) -> None:
    atomic_write_bytes(path, table_bytes(table))
