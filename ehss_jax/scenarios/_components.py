"""The component types a scenario is built from, by name: laws, observers, disturbances
and references (the names the ``*.kind`` keys take)."""

from __future__ import annotations

import dataclasses

import jax

from ..controllers import (
    BacksteppingConstant,
    BacksteppingTimeVarying,
    ContactAdaptive,
    RobustAdaptive,
    SlidingModeClassical,
    SlidingModeDiscontinuous,
)
from ..disturbances import ConstantDisturbance, RandomDisturbance, SineDisturbance
from ..observers import (
    AdaptiveHighGainObserver,
    AdaptiveThesisObserver,
    HighGainObserver,
    ThesisObserver,
)
from ..references import Chirp, Constant, Sine, SumOfSines

CONTROLLERS = {
    "bs_const": BacksteppingConstant,
    "bs_tv": BacksteppingTimeVarying,
    "smc": SlidingModeClassical,
    "smcd": SlidingModeDiscontinuous,
    "adaptive": RobustAdaptive,
    "adaptive_contact": ContactAdaptive,
}
# "thesis" variants are oracles (they read the true state); the others are implementable.
OBSERVERS = {
    "none": None,
    "thesis": ThesisObserver,
    "high_gain": HighGainObserver,
    "adaptive_thesis": AdaptiveThesisObserver,
    "adaptive_high_gain": AdaptiveHighGainObserver,
}
DISTURBANCES = {"constant": ConstantDisturbance, "sine": SineDisturbance, "random": RandomDisturbance}
REFERENCES = {"constant": Constant, "sine": Sine, "sum_of_sines": SumOfSines, "chirp": Chirp}


def kind_name(registry: dict, component) -> str | None:
    """The name ``--set`` takes for ``component`` in ``registry`` (``smc``, ``constant``);
    None where it has none."""
    return next((k for k, cls in registry.items() if cls is type(component)), None)


def numeric_fields(module) -> list[str]:
    """The names of a component's numeric leaves (what ``--set`` may change)."""
    return [f.name for f in dataclasses.fields(module) if not f.metadata.get("static", False)
            and f.name != "key"]


def make_disturbance(kind: str, amplitude, seed=0):
    if kind == "random":
        return RandomDisturbance(key=jax.random.PRNGKey(int(seed)), amplitude=amplitude)
    return DISTURBANCES[kind](amplitude=amplitude)


def make_component(table: str, kind: str, kwargs: dict):
    """A registry entry's reference or disturbance (``table`` names which)."""
    return {"reference": REFERENCES, "disturbance": DISTURBANCES}[table][kind](**kwargs)
