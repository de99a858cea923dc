"""Named scenarios (the thesis's figures) and the ``--set KEY=VALUE`` override mapping that
``ehss simulate``, the sweep, tune and bench configs and :func:`build_batch` share.

One topic per private module, re-exported here:
- ``_registry``: the figure catalogue (data only, no jax);
- ``_components``: the law, observer, disturbance and reference types by name;
- ``_keys``: every key's range, the structural keys, parsing, the true plant's cross-field
  rules, :func:`validate`;
- ``_meta``: each key's unit, meaning and source;
- ``_build``: :func:`structure`, :func:`set_leaves`, :func:`build`, :func:`build_batch`
  (the numerical warnings are :func:`ehss_jax.checks.numerical_warnings`).

Names load on first use, so that ``ehss list`` and ``ehss --help`` import no jax.
"""

from __future__ import annotations

from .._lazy import exports
from ..errors import ConfigError, one_line

_EXPORTS = {
    "_registry": ("REGISTRY", "SINE_T", "Component", "ScenarioSpec", "get_spec"),
    "_components": ("CONTROLLERS", "OBSERVERS", "DISTURBANCES", "REFERENCES", "kind_name", "numeric_fields",
                    "make_disturbance", "make_component"),
    "_keys": ("RANGES", "REAL", "POSITIVE", "NON_NEGATIVE", "STRUCTURAL", "STRUCTURAL_NUMERIC", "MAX_STEPS",
              "INTEGER_KEYS", "PLANT_RULES", "PlantRule", "PlantViolation", "range_text", "observer_kind",
              "section_keys", "known_keys", "all_keys", "implied_structure", "ORACLE_KEYS", "ORACLE", "is_oracle", "OBSERVER_SENSOR_KEYS",
              "STATE_SENSOR_KEYS", "SIM_KEYS", "parse_value", "check_range", "split_overrides",
              "validate", "plant_violation", "getter"),
    "_meta": ("META",),
    "_build": ("structure", "set_leaves", "build", "build_batch", "leaves_set_by"),
}
_WHERE = {name: mod for mod, names in _EXPORTS.items() for name in names}

__all__ = ["ConfigError", "one_line", *_WHERE]
__getattr__, __dir__ = exports(__name__, _WHERE)
