"""Tuning settings derived from the problem, where a config does not set them.

A new problem should not need a per-problem choice of the descent's starts, screen,
perturbation, zeroth-order pairs, optimiser or trust radius (issue 36: the shipped configs'
settings were each chosen on their own draws). Each is derived here from the number of gains
``P``, the training draws ``n`` and the budget [fpe]; an explicit ``[tune]`` key always wins.
The rules are principles, not fits: they were fixed before the generated suite
(``benchmarks/tune_suite.py``) judged them, and not changed on its README seed.
"""

from __future__ import annotations

import math

# The keys this module may derive (``TuneConfig.derived`` names those it did).
DERIVED = ("optimizer", "learning_rate", "sigma", "zo_pairs", "starts", "screen")
# The share of a descent's budget its Sobol starts may spend (explore_ranked): a local method
# needs a basin first; 20 % leaves four fifths to descend in it.
EXPLORE_SHARE = 0.2
# Fewer starts than this explore nothing worth the screen's noise; more than MAX_STARTS are a
# random search, not a start.
MIN_STARTS, MAX_STARTS = 4, 256
# The trust region's initial radius: half the spacing of the explored points (a box of volume
# 1 / (starts + 1) each), within [MIN_RADIUS, 0.5] of the normalised box.
MIN_RADIUS = 0.05
# Its floor (``sigma``): the finest scale it refines to, 1 % of a gain's box; an optax
# descent's zeroth-order perturbation keeps the 5 % it always had.
TR_FLOOR = 0.01
SIGMA = 0.05


def explore_cost(starts: int, screen: int, n: int) -> int:
    """Rollouts ``explore_ranked`` spends on ``starts`` Sobol points screened on ``screen`` of
    ``n`` training draws, the initial gains included."""
    if not starts:
        return n
    if screen:
        return starts * screen + (math.ceil(starts * screen / n) + 1) * n
    return (starts + 1) * n


def screen_for(n: int) -> int:
    """The screen a derived start set is ranked on: a quarter of the ``n`` training draws, from
    8 draws on (fewer rank nothing)."""
    return n // 4 if n >= 8 else 0


def starts_and_screen(budget: float | None, n: int) -> tuple[int, int]:
    """``(starts, screen)``: with a budget, the most Sobol starts (up to :data:`MAX_STARTS`) whose
    exploration, the initial gains included, costs at most :data:`EXPLORE_SHARE` of it, screened
    on a quarter of the training draws (from 8 draws on); none without a budget or where fewer
    than :data:`MIN_STARTS` fit."""
    if budget is None:
        return 0, 0
    m = screen_for(n)
    share = EXPLORE_SHARE * budget
    s = MAX_STARTS
    while s >= MIN_STARTS and explore_cost(s, m, n) > share:
        s -= 1
    return (s, m) if s >= MIN_STARTS else (0, 0)


def trust_radius(starts: int, P: int, sigma: float) -> float:
    """The trust region's initial radius: half the explored points' spacing ``(starts + 1)^(-1/P)``,
    clamped to ``[max(MIN_RADIUS, sigma), 0.5]``."""
    r = 0.5 * (starts + 1) ** (-1.0 / P)
    return float(min(0.5, max(MIN_RADIUS, sigma, r)))


def derive(given: dict, P: int, n: int, budget: float | None, method: str = "gradient") -> dict:
    """The settings of :data:`DERIVED` a ``[tune]`` table (``given``) leaves out, for ``P`` gains,
    ``n`` training draws, ``budget`` fpe (``None``: the descent's steps set the cost) and the
    ``method`` (guided ES steps its mean with Adam whatever the optimiser, so the trust
    region's radius and floor are not its learning rate and perturbation):

    - ``optimizer``: the trust region with a budget (it steps on the deployed law's evaluations,
      whose cost a budget counts, and needs no learning rate), else Adam;
    - ``starts`` and ``screen``: :func:`starts_and_screen`;
    - ``zo_pairs``: ``max(4, P)``, at least one full rotated frame (``methods.directions``);
    - ``sigma``: the trust region's floor :data:`TR_FLOOR`, else :data:`SIGMA`;
    - ``learning_rate``: the trust region's :func:`trust_radius`, else 0.05.
    """
    out = {}
    if "optimizer" not in given:
        out["optimizer"] = "trust_region" if budget is not None else "adam"
    optimizer = given.get("optimizer", out.get("optimizer"))
    if "starts" not in given:
        s, m = starts_and_screen(budget, n)
        out["starts"] = s
        if "screen" not in given:
            out["screen"] = m
    elif "screen" not in given:
        out["screen"] = screen_for(n) if given["starts"] else 0
    if "zo_pairs" not in given:
        out["zo_pairs"] = min(256, max(4, P))
    tr = optimizer == "trust_region" and method != "guided_es"
    if "sigma" not in given:
        out["sigma"] = TR_FLOOR if tr else SIGMA
    if "learning_rate" not in given:
        sigma = given.get("sigma", out.get("sigma"))
        starts = given.get("starts", out.get("starts", 0))
        out["learning_rate"] = trust_radius(starts, P, sigma) if tr else 0.05
    return out


def member_settings(cfg, budget: float) -> dict:
    """The trust-region member's settings in the portfolio (``ehss_jax.tune.portfolio``): the
    config's explicit ones, the rest derived for the ``budget`` that member may reach."""
    derived = getattr(cfg, "derived", ())
    explicit = {k: getattr(cfg, k) for k in DERIVED if k not in derived}
    explicit.pop("optimizer", None)
    if cfg.optimizer != "trust_region" or "optimizer" in derived:
        explicit.pop("learning_rate", None)  # an optax step size is not a trust radius
    given = {**explicit, "optimizer": "trust_region"}
    d = derive(given, len(cfg.params), cfg.n_train, budget)
    out = {**given, **d}
    out["learning_rate"] = min(0.5, max(out["learning_rate"], out["sigma"]))
    if out["screen"] and out["starts"] == 0:
        out["screen"] = 0
    return out
