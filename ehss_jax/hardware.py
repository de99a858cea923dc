"""Named hardware profiles: the valve, loop delay and sensors a law will meet (data only,
no jax, so that ``ehss --help`` and ``ehss show`` stay light).

``ideal`` is the thesis's loop: a static valve, no delay, exact state. ``typical`` is a
typical industrial servo-valve loop, each value from a public datasheet or textbook
(:data:`SOURCES`). A profile sets keys *under* the explicit ones: ``--set`` and ``[set]``
win. Under output feedback only the keys that apply there are set (the observer estimates
pressure and velocity from the position alone).
"""

from __future__ import annotations

from .errors import ConfigError

PROFILES: dict[str, dict[str, object]] = {
    "ideal": {},
    "typical": {
        "plant.valve_model": "second_order",
        "plant.valve_bandwidth": 100.0,
        "plant.valve_damping": 0.7,
        "sim.delay": 1,
        "sensor.position_resolution": 2e-6,
        "sensor.pressure_noise_std": 4e4,
        "sensor.velocity": "differentiated",
        "sensor.velocity_cutoff": 500.0,
    },
}

SOURCES = {
    "plant.valve_model": "Thayer 1965, Moog Technical Bulletin 103: a servo valve as a second-order lag",
    "plant.valve_bandwidth": "Moog G77x catalogue: 0-100 % step in 4 ms (G771/G772, about 130 Hz at zeta 0.7) "
                             "to 10 ms (G773, about 50 Hz); 100 Hz between them. Moog's selection guide asks for "
                             "3x the load's natural frequency (about 255 Hz here): the typical valve is slower",
    "plant.valve_damping": "Thayer 1965 (Moog TB 103): second-order fits with damping ratios about 0.5-0.9",
    "sim.delay": "one sample period of computation and output latency (Franklin, Powell and Workman, "
                 "Digital Control of Dynamic Systems, 3rd ed., 1998, sec. 4.3.4)",
    "sensor.position_resolution": "MTS Temposonics R-series SSI magnetostrictive sensor: resolution up to 2 um",
    "sensor.pressure_noise_std": "0.1 % of a 400 bar span (0.4 bar) on the load pressure: a fifth of a 0.5 % "
                                 "accuracy class (e.g. VEGABAR S 14), taken as white noise per sample (an assumption)",
    "sensor.velocity": "no velocity sensor: the velocity differentiated from the position, as usual on a cylinder",
    "sensor.velocity_cutoff": "ours: about 6x the 85 Hz hydraulic natural frequency (10 deg of phase there)",
}

# What a profile sets under output feedback: the observer reads the position only.
_OUTPUT_FEEDBACK = ("plant.valve_model", "plant.valve_bandwidth", "plant.valve_damping", "sim.delay",
                    "sensor.position_resolution")


def check(name) -> str:
    """The profile's name, or a one-line refusal naming the profiles."""
    if not isinstance(name, str) or name not in PROFILES:
        raise ConfigError(f"hardware: {name!r} is not a profile; allowed: {', '.join(PROFILES)}")
    return name


def profile(name: str, output_feedback: bool = False) -> dict:
    """The keys profile ``name`` sets (under output feedback, those that apply there)."""
    values = PROFILES[check(name)]
    if output_feedback:
        return {k: v for k, v in values.items() if k in _OUTPUT_FEEDBACK}
    return dict(values)


def expand(name: str, scenario: str, overrides: dict) -> dict:
    """``overrides`` on top of profile ``name`` for ``scenario`` (explicit keys win)."""
    from .scenarios._registry import get_spec

    check(name)
    if name == "ideal":
        return dict(overrides)
    observer = str(overrides.get("observer.kind", get_spec(scenario).observer)) != "none"
    return {**profile(name, observer), **overrides}


def beneath(name: str, scenario: str, observer=None, own=()) -> dict:
    """What profile ``name`` sets for ``scenario`` beneath a config's own keys: less ``own``
    (the keys the config sets, sweeps or draws itself), and under output feedback when
    ``observer`` (an ``observer.kind``; None: the scenario's) is an observer."""
    values = expand(name, scenario, {} if observer is None else {"observer.kind": observer})
    return {k: v for k, v in values.items() if k not in own and k != "observer.kind"}


def profile_source(key: str) -> str:
    return SOURCES.get(key, "")


# The keys of the hardware between the law and the plant: what a profile sets, and the
# observers' position noise.
LOOP_KEYS = ("plant.valve_model", "plant.valve_bandwidth", "plant.valve_damping", "sim.delay",
             "sensor.position_resolution", "sensor.pressure_noise_std", "sensor.noise_std", "sensor.velocity",
             "sensor.velocity_cutoff")


def loop_line(profile: str, fixed: dict, swept=(), scenario: str = "NAME") -> str:
    """One sentence naming the loop a run's numbers come from: the ideal one, or the profile
    and every hardware key fixed (with its unit), and the hardware keys swept or drawn. A table
    read without it would pass a typical loop's numbers for the thesis's."""
    from .scenarios._meta import META

    def value(k, v):
        unit = META.get(k, ("-",))[0]
        text = f"{v:g}" if isinstance(v, float) else str(v)
        if unit == "periods" and float(v) == 1:
            unit = "period"
        return f"`{k}` = {text}" + (f" {unit}" if unit not in ("-", "") else "")

    keys = [value(k, fixed[k]) for k in LOOP_KEYS if k in fixed]
    moved = [k for k in swept if k == "hardware" or k in LOOP_KEYS]
    if not keys and not moved and profile == "ideal":
        return "Loop: the thesis's ideal one (a static valve, no delay, exact sensors)."
    named = [f"`{k}`" + (" (a profile per grid point)" if k == "hardware" else "") for k in moved]
    parts = ([", ".join(keys)] if keys else []) + (["swept or drawn: " + ", ".join(named)] if moved else [])
    line = (f"Loop: the `{profile}` hardware profile" + (": " if parts else "") if profile != "ideal" else "Loop: ")
    line += "; ".join(parts)
    if profile != "ideal":
        line += f" (`ehss show {scenario} --hardware {profile}` gives each value's source)"
    return line + "."
