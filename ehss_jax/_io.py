"""Atomic file writes: a temporary file in the same folder, then ``os.replace``."""

from __future__ import annotations

import json
import math
import os
import tempfile

# (command, output folder) of the run in progress, for the CLI's interrupt message. Here,
# not in cli.py: under ``python -m ehss_jax.cli`` that module is ``__main__``.
RUN = [None]


def _file_mode() -> int:
    """The mode an ordinary ``open(path, "w")`` would give: 0666 under the user's umask."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def atomic_write_bytes(path: str, data: bytes) -> None:
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=d, prefix=".tmp-", suffix=os.path.basename(path))
    try:
        # mkstemp creates 0600; a run's files are for colleagues too, as the umask says.
        os.fchmod(fd, _file_mode())
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def jsonable(value):
    """Plain JSON values: arrays to lists, non-finite floats to ``null``."""
    if isinstance(value, dict):
        return {k: jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if hasattr(value, "tolist"):
        return jsonable(value.tolist())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def dumps(value, **kw) -> str:
    return json.dumps(jsonable(value), allow_nan=False, **kw)


def toml_value(v) -> str:
    """A number or string as a TOML value (``inf`` and ``nan`` spelled TOML's way)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        f = float(v)
        if math.isnan(f):
            return "nan"
        if math.isinf(f):
            return "inf" if f > 0 else "-inf"
        return repr(v)
    return json.dumps(str(v))


def toml_table(name: str, values: dict) -> str:
    return f"[{name}]\n" + "".join(f"{json.dumps(k)} = {toml_value(v)}\n" for k, v in values.items())


def provenance(tool: str, seed: int, fingerprint: str, devices: list, kind: str | None = None) -> str:
    """The ``[provenance]`` table a run appends to its copy of the config; ``kind``: the
    run's kind (default ``tool``), which alone may resume the folder."""
    import jax

    from . import __version__

    return (f"\n\n# --- provenance, added by ehss {tool} ---\n[provenance]\nkind = \"{kind or tool}\"\n"
            f"version = \"{__version__}\"\n"
            f"seed = {seed}\nfingerprint = \"{fingerprint}\"\n"
            f"devices = {json.dumps([str(d) for d in devices])}\nplatform = \"{jax.default_backend()}\"\n")
