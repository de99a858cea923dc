"""The run path that ``ehss sweep``, ``ehss tune`` and ``ehss bench`` share:

config schema (``_schema``) -> draws, checked (``_draws``) -> structure groups and batches
padded and placed on the devices (``_batch``) -> run folders with lock, fingerprint and
provenance (``_folder``) -> one paired-comparison rule (``_compare``). The sweep's chunked
execution (:mod:`ehss_jax.sweep.run`) runs on these pieces, and the bench runs sweeps.
"""

from ._batch import Devices, make_batch, pad_rows, split
from ._compare import N_BOOT, paired, scores, wilson, wins
from ._draws import check_draws, draw, stream_key
from ._hooks import test_hook
from ._folder import KINDS, check_code, check_kind, claim, folder_kind, code_version, lock, read_config, read_meta, set_file_tables, table_bytes, write_config, write_table
from ._schema import (
    COMMON_FIELDS,
    DIST_DOCS,
    DIST_FIELDS,
    DISTRIBUTIONS,
    SEED_KEYS,
    SHARED,
    Header,
    check_top_keys,
    fields,
    fingerprint,
    hardware_profile,
    header,
    merged_set,
    number,
    sample_spec,
    samples,
    scenario_name,
    tables,
    value,
    with_hardware,
)

__all__ = ["Devices", "make_batch", "pad_rows", "split", "N_BOOT", "paired", "scores", "wins", "check_draws", "draw", "stream_key", "KINDS", "check_code", "check_kind", "folder_kind", "claim", "code_version", "lock", "test_hook", "read_config",
           "read_meta", "set_file_tables", "table_bytes", "write_config", "write_table", "COMMON_FIELDS", "DIST_DOCS", "DIST_FIELDS", "DISTRIBUTIONS", "SHARED", "fields",
           "SEED_KEYS", "Header", "check_top_keys", "fingerprint", "header", "merged_set", "number",
           "sample_spec", "samples", "scenario_name", "tables", "value", "with_hardware", "hardware_profile"]
