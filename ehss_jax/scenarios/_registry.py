"""The catalogue of named scenarios: the thesis's figures of chapters 4-6 (MODEL.md section 8).

Data only, with no jax: each entry names its law, reference, disturbance, observer and
horizon; :mod:`._build` turns one into a :class:`~ehss_jax.closed_loop.Scenario`.
"""

from __future__ import annotations

import dataclasses
import math

from ..errors import ConfigError


@dataclasses.dataclass(frozen=True)
class ScenarioSpec:
    name: str
    description: str
    controller: str
    controller_kwargs: dict
    reference: Component
    disturbance: Component
    t_final: float = 10.0
    ts: float = 1e-5
    observer: str = "none"
    contact: bool = False


@dataclasses.dataclass(frozen=True)
class Component:
    """A figure's reference or disturbance: its table (``"reference"`` or ``"disturbance"``),
    kind and keyword values. Calling it builds the module, so the catalogue itself needs no
    jax (``ehss list`` and ``--help`` start at once)."""

    table: str
    kind: str
    kwargs: tuple = ()

    def __call__(self):
        from ._components import make_component

        return make_component(self.table, self.kind, dict(self.kwargs))


def _ref(kind, **kw):
    return Component("reference", kind, tuple(sorted(kw.items())))


def _dist(kind, **kw):
    return Component("disturbance", kind, tuple(sorted(kw.items())))


SINE_T = 1.0 / (2.0 * math.pi)  # 1 rad/s in Hz

REGISTRY: dict[str, ScenarioSpec] = {}


def _register(name, description, controller, reference, disturbance, t_final=10.0, observer="none",
              contact=False, **kw):
    REGISTRY[name] = ScenarioSpec(name, description, controller, kw, reference, disturbance, t_final,
                                  observer=observer, contact=contact)


def _register_thesis_figures():
    """Register figures 4.2-6.21 (MODEL.md section 8). A function, so that its loop
    variables stay out of the module."""
    d01 = _dist("constant", amplitude=0.1)
    r02 = _ref("constant", amplitude=0.2)
    r03 = _ref("constant", amplitude=0.3)
    rsin = _ref("sine", amplitude=0.05, frequency=SINE_T)
    rsum = _ref("sum_of_sines", amplitude=0.05)

    _register("fig4.2", "constant-gain backstepping (lam 20), r = 0.2 m, d = 0.1", "bs_const", r02, d01, lam=20.0)
    _register("fig4.3", "constant-gain backstepping, r = 0.2 m, d = 0.1 sin t", "bs_const", r02,
              _dist("sine", amplitude=0.1), lam=20.0)
    _register("fig4.4", "constant-gain backstepping, r = 0.05 sin t, d = 0.1", "bs_const", rsin, d01, lam=20.0)
    _register("fig4.5", "constant-gain backstepping, r = 0.05(sin t + sin 2t + sin 3t), d = 0.1", "bs_const",
              rsum, d01, lam=20.0)
    _register("fig4.6", "time-varying backstepping, r = 0.2 m, d = 0.1", "bs_tv", r02, d01)
    _register("fig4.7", "time-varying backstepping, r = 0.3 m, d = 0.1", "bs_tv", r03, d01)
    _register("fig4.8", "time-varying backstepping, r = 0.05 sin t, d = 0.1", "bs_tv", rsin, d01)
    _register("fig4.9", "time-varying backstepping, r = 0.05(sin t + sin 2t + sin 3t), d = 0.1", "bs_tv", rsum, d01)
    for fig, f_hz in (("4.10", 5.0), ("4.11", 10.0), ("4.12", 15.0), ("4.13", 17.0)):
        _register(f"fig{fig}", f"time-varying backstepping (eps1 3), r = 0.05 sin(2 pi {f_hz:g} t), d = 0.1, 2 s",
                  "bs_tv", _ref("sine", amplitude=0.05, frequency=f_hz), d01, t_final=2.0, eps1=3.0)
    smc_label = {"smc": "classical-surface SMC", "smcd": "discontinuous-surface SMC",
                  "tv": "time-varying backstepping (lam_max 35, eps1 0.9)"}
    kind = {"smc": "smc", "smcd": "smcd", "tv": "bs_tv"}
    for fig, refn, dist, rtxt, dtxt, variants in (
        ("4.14", r02, d01, "0.2 m", "0.1", ("smc", "smcd")),
        ("4.15", r02, d01, "0.2 m", "0.1", ("tv", "smc", "smcd")),
        ("4.16", r03, d01, "0.3 m", "0.1", ("tv", "smc", "smcd")),
        ("4.17", r03, _dist("sine", amplitude=0.3), "0.3 m", "0.3 sin t", ("tv", "smc", "smcd")),
    ):
        for v in variants:
            _register(f"fig{fig}-{v}", f"{smc_label[v]}, r = {rtxt}, d = {dtxt}", kind[v], refn, dist)

    # Chapters 5 and 6. Where the thesis's observer gain is an oracle (it reads the true
    # state), the plain name reproduces the figure and "-hg" runs the implementable
    # high-gain observer instead. Figures that show the same run twice (behaviour, then
    # errors) get one name each, so every figure number is runnable.
    r01sin = _ref("sine", amplitude=0.1, frequency=SINE_T)
    refs = {"0.2": (r02, "r = 0.2 m"), "0.3": (r03, "r = 0.3 m"), "sin": (r01sin, "r = 0.1 sin t"),
             "sum": (rsum, "r = 0.05(sin t + sin 2t + sin 3t)")}
    obs_label = {"thesis": "oracle backstepping observer (5.16)", "high_gain": "high-gain observer",
                  "adaptive_thesis": "oracle adaptive observer (6.37)",
                  "adaptive_high_gain": "implementable adaptive high-gain observer"}
    for figs, rk, dist, dtxt in ((("5.2",), "0.2", d01, "0.1"),
                                     (("5.3",), "0.2", _dist("sine", amplitude=0.3), "0.3 sin t"),
                                     (("5.4", "5.5"), "sin", d01, "0.1"), (("5.6", "5.7"), "sum", d01, "0.1")):
        for fig in figs:
            for sfx, obs in (("", "thesis"), ("-hg", "high_gain")):
                _register(f"fig{fig}{sfx}", f"constant-gain backstepping on the {obs_label[obs]}, "
                          f"{refs[rk][1]}, d = {dtxt}", "bs_const", refs[rk][0], dist, lam=20.0, observer=obs)
    for figs, rk in ((("6.2", "6.3"), "0.3"), (("6.4", "6.5"), "sin"), (("6.6", "6.7"), "sum")):
        for fig in figs:
            _register(f"fig{fig}", f"robust adaptive backstepping (5.6), {refs[rk][1]}, d = 0.1",
                      "adaptive", refs[rk][0], d01)
    for figs, rk in ((("6.9", "6.10"), "0.3"), (("6.11", "6.12", "6.13"), "sin"), (("6.14", "6.15", "6.16"), "sum")):
        for fig in figs:
            for sfx, obs in (("", "adaptive_thesis"), ("-hg", "adaptive_high_gain")):
                _register(f"fig{fig}{sfx}", f"robust adaptive backstepping on the {obs_label[obs]}, "
                          f"{refs[rk][1]}, d = 0.1", "adaptive", refs[rk][0], d01, observer=obs)
    # Fig. 6.21 (a)-(c) shows the three references of 6.18-6.20 again.
    for fig, rk in (("6.18", "0.3"), ("6.19", "sin"), ("6.20", "sum"), ("6.21a", "0.3"), ("6.21b", "sin"),
                      ("6.21c", "sum")):
        _register(f"fig{fig}", f"adaptive backstepping for nonlinear ground contact (5.7), {refs[rk][1]}, "
                  "d = 0.1", "adaptive_contact", refs[rk][0], d01, contact=True)


_register_thesis_figures()


def get_spec(name: str) -> ScenarioSpec:
    try:
        return REGISTRY[name]
    except KeyError:
        raise ConfigError(f"unknown scenario {name!r}; allowed: {', '.join(REGISTRY)} (see 'ehss list')") from None
