"""Tuning methods as strategies with one interface, each with a typed state (after evosax's
``init``/``ask``/``tell`` and optax's typed states):

    state = method.init(oracle, budget, seed)  # the state at the initial gains
    state = method.step(oracle, state, clock)  # one iteration: a line-searched step, one generation
    method.done(oracle, state)                 # spent its steps or its budget
    method.best(state)                         # (u, training objective) of the law as deployed

A method sees the problem only through an *oracle* (:class:`ehss_jax.tune.run.Tuner`, or a
synthetic one in the tests), in the normalised box ``u in [0, 1]^P``:

- ``oracle.deployed(us, n=None)``: the training objective of the law as deployed at each row
  of ``us``; costs ``len(us) * oracle.n`` rollouts (with ``n``, on the first ``n`` training
  draws only, ``len(us) * n``: the screen of :func:`explore_ranked`);
- ``oracle.surrogate(u, step, steps)``: a :class:`~ehss_jax.tune.problem.GradEval` of the
  surrogate (the training boundary layers and horizon of that step); costs ``oracle.n``
  gradient rollouts;
- ``oracle.fd_check(u, g, step, steps)``: ``(relative error, rollouts)`` of ``g`` against
  central differences;
- ``oracle.fpe_per_grad``: what a gradient rollout costs in forward rollouts, measured;
- ``oracle.cfg`` (the :class:`~ehss_jax.tune.config.TuneConfig`), ``oracle.n``, ``oracle.u0``.

Every state counts what its method evaluated: ``rollouts`` of the deployed law and
``grad_rollouts`` of the surrogate, so that ``fpe = rollouts + fpe_per_grad * grad_rollouts``
(forward-pass equivalents) is the cost every comparison is matched on; finite-difference
checks are counted apart (``fd_rollouts``). Every state's ``curve`` holds, per iteration,
the fpe spent and the best deployed training objective so far with its gains.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from . import trust_region as TR

# Halvings of the step a line search tries before it moves anyway (to the last finite trial).
MAX_TRIES = 4
# The bias guard of the alpha-order estimator: the first-order gradient is rejected when it
# lies this many standard errors from the zeroth-order one (Suh et al. 2022, section 4).
BIAS_GUARD = 3.0
# Estimates the alpha-order method takes without the first-order gradient after one where it
# weighed under ALPHA_LAZY (or the bias guard rejected it), before it computes it again.
LAZY = 3
ALPHA_LAZY = 0.1
# A descent restarts from its next explored start after STALL steps in a row that did not lower
# the best deployed training objective by a relative STALL_RTOL.
STALL = 3
STALL_RTOL = 1e-6
# The line search's scale below which a descent stops halving: it restarts (or, with no start
# left, takes full steps again) rather than repeat its point.
MIN_SCALE = 2.0**-10
# The most steps a budgeted descent without a decaying schedule takes, in its planned steps.
STEP_CAP = 4
# Trials (each with its geometry point) a trust-region step makes before it moves to the best of
# them, improved or not.
TR_TRIES = 6


def norm(g) -> float:
    """Euclidean norm without overflow (contributions reach 1e200), inf if not finite."""
    g = np.asarray(g, float)
    if not np.all(np.isfinite(g)):
        return math.inf
    s = np.max(np.abs(g)) if g.size else 0.0
    return float(s * np.linalg.norm(g / s)) if s > 0 else 0.0


def fpe(oracle, state) -> float:
    """Forward-pass equivalents a state has spent."""
    return state.rollouts + oracle.fpe_per_grad * state.grad_rollouts


def minimum_budget(name: str, cfg, n: int) -> float:
    """The fewest fpe method ``name`` spends on ``n`` training draws before it can stop, a
    lower bound: a gradient-informed method's start (the initial gains and the explored
    starts, :func:`explore_ranked`, then its first direction or model) and one step; a
    population's one generation. A gradient
    rollout costs the config's ``fpe_per_grad_rollout``, else its floor of 1 (the run
    measures it)."""
    if name == "auto":
        name = "cmaes"  # the race runs CMA-ES at the least (ehss_jax.tune.portfolio)
    r = cfg.fpe_per_grad_rollout or 1.0
    s, m = cfg.starts, (cfg.screen if cfg.starts else 0)
    explore_cost = s * m + (math.ceil(s * m / n) + 1) * n if m else (s + 1) * n
    if name in ("gradient", "alpha"):
        if cfg.optimizer == "trust_region":
            return explore_cost + len(cfg.params) * n + n  # the first model, one trial
        return explore_cost + n * r + n * (1 + r)  # the first direction, one step
    pop = METHODS[name].population(len(cfg.params), cfg)
    if name == "guided_es":
        return (explore_cost if s else 0) + n * (pop + r)
    return pop * n


def default_budget(oracle) -> float:
    """The budget [fpe] when a config names none: what ``steps`` unbacktracked gradient steps cost."""
    return oracle.n + oracle.cfg.steps * oracle.n * (1 + oracle.fpe_per_grad)


def trusted(oracle, ev) -> bool:
    """A surrogate gradient a step may follow: finite, from at least half the training rollouts."""
    return bool(np.all(np.isfinite(np.asarray(ev.g))) and int(ev.n_used) >= oracle.n / 2)


def directions(pairs: int, P: int, rng) -> np.ndarray:
    """``pairs`` perturbation directions ``(pairs, P)``, each block of ``P`` the rows of a
    uniformly random rotation scaled by ``sqrt(P)`` (orthogonal ES: Choromanski et al., ICML
    2018). Like Gaussian ones they satisfy ``E[e e^T] = I``, so the antithetic estimate is
    unbiased for the smoothed gradient; with a full block it is the central difference in a
    rotated frame, exact for a quadratic, where ``P`` Gaussian pairs miss directions."""
    blocks = []
    for _ in range(-(-pairs // P)):
        Q, R = np.linalg.qr(rng.standard_normal((P, P)))
        blocks.append(math.sqrt(P) * (Q * np.sign(np.diag(R))).T)  # Haar-distributed (Mezzadri 2007)
    return np.concatenate(blocks)[:pairs]


def zeroth_order(oracle, u, pairs: int, sigma: float, rng) -> tuple[np.ndarray, np.ndarray, int]:
    """Antithetic zeroth-order estimate of the deployed objective's gradient at ``u``:
    ``(mean estimate, the per-pair estimates (pairs, P), rollouts spent)``. Each pair
    ``x+- = clip(u +- sigma e)`` gives ``(J(x+) - J(x-)) d / (2 sigma^2)`` with the half
    displacement ``d = (x+ - x-) / 2`` (``sigma e`` inside the box): the gradient of the
    Gaussian-smoothed objective, defined where the loop is not smooth. A pair with a
    non-finite objective counts zero."""
    P = np.asarray(u).shape[0]
    e = directions(pairs, P, rng)
    up = np.clip(u[None] + sigma * e, 0.0, 1.0)
    dn = np.clip(u[None] - sigma * e, 0.0, 1.0)
    J = np.asarray(oracle.deployed(np.concatenate([up, dn])), float)
    dJ = J[:pairs] - J[pairs:]
    dJ = np.where(np.isfinite(dJ), dJ, 0.0)
    G = dJ[:, None] * (up - dn) / 2 / (2 * sigma**2)
    return G.mean(axis=0), G, 2 * pairs * oracle.n


def start_points(u0, starts: int, seed: int) -> list:
    """The initial gains ``u0`` and ``starts`` scrambled Sobol points of the normalised box."""
    us = [np.asarray(u0, float)]
    if starts > 0:
        from scipy.stats import qmc

        sob = qmc.Sobol(d=us[0].size, scramble=True, seed=np.random.default_rng([seed, 2]))
        with warnings.catch_warnings():
            # Sobol is balanced at powers of two; any count is still a low-discrepancy prefix.
            warnings.simplefilter("ignore", UserWarning)
            us += list(sob.random(starts))
    return us


def explore_ranked(oracle, starts: int, seed: int) -> tuple[list, float, int]:
    """The start of a gradient-informed method: the initial gains and ``starts`` scrambled
    Sobol points of the normalised box, each evaluated on the law as deployed and the
    training draws; ``(ranked, J0, rollouts)``: the points as ``(u, J)``, best first (the
    initial gains alone if none is finite), the initial gains' ``J0`` and the rollouts spent.
    A local method started at the thesis's gains finds the basin nearest them; the optima of
    the shipped configs lie elsewhere (README, "Tuning methods at equal cost"). With
    ``starts = 0`` it is the initial gains.

    Without a screen every point costs ``n`` rollouts. With ``cfg.screen = m`` (successive
    halving: Jamieson and Talwalkar, AISTATS 2016) the Sobol points are ranked on the first
    ``m`` training draws, and the best ``ceil(starts m / n)`` of them, with the initial gains,
    on all ``n`` (each rung about the same rollouts); the others follow them in the ranking with
    ``J = None``, to be evaluated on all draws when a restart takes one
    (``starts m + (ceil(starts m / n) + 1) n`` rollouts)."""
    u0 = np.asarray(oracle.u0, float)
    us = start_points(u0, starts, seed)
    m, n = (getattr(oracle.cfg, "screen", 0) if starts > 0 else 0), oracle.n
    rest, rollouts = [], 0
    if m:
        Jm = np.asarray(oracle.deployed(np.asarray(us[1:]), m), float)
        screened = [1 + int(i) for i in np.argsort(np.where(np.isfinite(Jm), Jm, np.inf), kind="stable")
                    if np.isfinite(Jm[i])]
        k = math.ceil(starts * m / n)
        full = [0] + screened[:k]
        rest = [(np.asarray(us[i], float), None) for i in screened[k:]]
        rollouts = starts * m
    else:
        full = list(range(len(us)))
    J = np.asarray(oracle.deployed(np.asarray([us[i] for i in full])), float)
    order = [int(i) for i in np.argsort(np.where(np.isfinite(J), J, np.inf), kind="stable") if np.isfinite(J[i])]
    ranked = [(np.asarray(us[full[i]], float), float(J[i])) for i in order] or [(u0, float(J[0]))]
    return ranked + rest, float(J[0]), rollouts + len(full) * n


def explore(oracle, starts: int, seed: int) -> tuple[np.ndarray, float, float, int]:
    """:func:`explore_ranked`'s best point: ``(u, J, J0, rollouts)``."""
    ranked, J0, r = explore_ranked(oracle, starts, seed)
    return ranked[0][0], ranked[0][1], J0, r


def alpha_weight(g1, C, G0) -> tuple[float, bool]:
    """``(alpha, biased)`` of the alpha-order estimator (Suh, Simchowitz, Zhang and Tedrake,
    ICML 2022): the weight of the first-order gradient ``g1 = sum_i c_i`` (rows of ``C``, one
    per training draw) against the zeroth-order one (mean of the rows of ``G0``), by inverse
    variance, ``alpha = var0 / (var0 + var1)`` with ``var1 = n tr Cov(c)`` and ``var0 = tr
    Cov(G0) / M``; and 0 when the two differ by more than :data:`BIAS_GUARD` standard errors
    ``sqrt(var0 + var1)`` (the first-order one is biased: a discontinuity, or a tangent that
    chaos blew up)."""
    g1 = np.asarray(g1, float)
    if not np.all(np.isfinite(g1)):
        return 0.0, True
    G0 = np.asarray(G0, float)
    M = G0.shape[0]
    with np.errstate(over="ignore", invalid="ignore"):  # an overflowing spread: mix_weight reads it as infinite
        S0 = np.cov(G0, rowvar=False).reshape(g1.size, g1.size) if M > 1 else np.zeros((g1.size, g1.size))
    return mix_weight(g1, first_order_variance(C), G0.mean(axis=0), float(np.trace(S0)) / M)


def first_order_variance(C) -> float:
    """``n tr Cov(c)``: the variance of the first-order gradient ``sum_i c_i`` from the spread
    of its per-draw contributions (rows of ``C``; masked rows, all zero, left out)."""
    rows = np.asarray(C, float)
    rows = rows[np.any(rows != 0, axis=1)]
    n = rows.shape[0]
    if n <= 1:
        return 0.0
    # Tangents that chaos blew up overflow the spread (inf or nan): mix_weight reads it as infinite.
    with np.errstate(over="ignore", invalid="ignore"):
        return float(np.trace(np.cov(rows, rowvar=False).reshape(rows.shape[1], rows.shape[1]) * n))


def mix_weight(g1, var1: float, g0, var0: float) -> tuple[float, bool]:
    """``(alpha, biased)`` of :func:`alpha_weight` from the two estimates and their variances;
    a variance that is not finite (a spread that overflowed) is infinite: that estimate weighs
    nothing, the first-order one where both are."""
    var0, var1 = (math.inf if not math.isfinite(v) else v for v in (var0, var1))
    if math.isinf(var1):
        return 0.0, False
    if math.isinf(var0):
        return 1.0, False
    if norm(np.asarray(g1, float) - np.asarray(g0, float)) > BIAS_GUARD * math.sqrt(var0 + var1):
        return 0.0, True
    return (1.0 if var0 + var1 == 0 else float(var0 / (var0 + var1))), False


# ------------------------------------------------------------------ line-searched descent

@dataclasses.dataclass(frozen=True)
class GradientState:
    """A descent method's state after ``step`` of its ``steps`` steps: the accepted gains
    ``u`` with their deployed training objective ``J`` and the direction estimate ``g`` there
    (with ``info``, what the estimate saw), the optimiser's state, the step scale of the line
    search, the history (one row per step), the best deployed training objective over all
    accepted points and its gains, the costs, and the gradient checks at the first and last
    step."""

    step: int
    steps: int
    budget: float | None
    seed: int
    u: object
    g: tuple
    info: dict
    opt_state: object
    J: float
    scale: float
    history: tuple
    curve: tuple
    wall_s: float
    train_initial: float
    rollouts: int
    grad_rollouts: int
    fd_rollouts: int
    best_J: float
    best_u: tuple
    best_step: int
    fd_first: float = math.nan
    fd_last: float = math.nan
    queue: tuple = ()  # the other explored starts, best first: ((u, J), ...)
    stall: int = 0  # steps in a row that did not improve the best deployed objective
    restarts: int = 0

    ARRAYS = ("u", "opt_state")  # what a checkpoint stores as arrays; the rest is its JSON meta

    def meta(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name not in self.ARRAYS}
        return {**d, "history": list(self.history), "curve": list(self.curve), "best_u": list(self.best_u),
                "g": list(self.g), "queue": [[list(u), J] for u, J in self.queue]}

    @classmethod
    def from_meta(cls, meta: dict, u, opt_state) -> "GradientState":
        names = {f.name for f in dataclasses.fields(cls)} - set(cls.ARRAYS)
        kw = {k: v for k, v in meta.items() if k in names}
        return cls(u=u, opt_state=opt_state, **{**kw, "history": tuple(kw["history"]), "curve": tuple(kw["curve"]),
                                                "best_u": tuple(kw["best_u"]), "g": tuple(kw["g"]),
                                                "queue": tuple((tuple(u), J) for u, J in kw.get("queue", ()))})


class Gradient:
    """Projected optax steps along the surrogate's gradient (the training boundary layers,
    the curriculum's horizon) on the fixed training draws, each step a backtracking line
    search on the law as deployed: a trial point is accepted when its deployed training
    objective is no worse and the gradient there can be trusted (:func:`trusted`); else the
    step is halved, back from the last accepted point. When :data:`MAX_TRIES` trials along
    the surrogate's direction all fail, the same step searches along the zeroth-order
    estimate of the deployed objective instead, and its last trial is taken anyway (on the
    zeroth-order estimate there if its gradient cannot be trusted), so that no point is
    repeated for more than a step (a non-monotone search: the selected gains are the best
    deployed training objective over every accepted point). A successful first try doubles
    the scale back towards 1. After :data:`STALL` steps without a better deployed objective,
    or once the scale has halved below :data:`MIN_SCALE` (then back to full steps), the
    descent restarts from the next explored start (:func:`explore_ranked`), best first. Near
    the budget's end the last trial it can pay for is taken even if worse, and where the
    budget cannot pay for the zeroth-order estimate a trial without a trusted gradient needs,
    the step's direction is kept (:meth:`_zo_move`), so a budgeted run does not end on
    skipped steps. With ``optimizer = "trust_region"`` a step is a model-based trust-region
    step on the deployed evaluations instead (:meth:`_tr_step`), with the same restarts."""

    name = "gradient"
    checkpointed = True
    # In the trust region: whether the first-order gradient is mixed with the model's by inverse
    # variance (alpha) or followed wherever it is trusted (the descent).
    mixes_first_order = False

    # -- what the descent methods differ in: the direction estimate at a point

    def estimate(self, oracle, u, step, steps, seed, prev=None) -> tuple[np.ndarray, dict, int, int, bool]:
        """``(g, info, rollouts, grad_rollouts, ok)`` of the direction estimate at ``u``;
        ``prev``, the info of the estimate at the point the step left."""
        ev = oracle.surrogate(u, step, steps)
        return np.asarray(ev.g, float), self._info(oracle, ev), 0, oracle.n, trusted(oracle, ev)

    def step_cost(self, oracle) -> float:
        """A step's cost in fpe when its first trial is accepted."""
        if oracle.cfg.optimizer == "trust_region":
            return oracle.n  # the trial; a first-order gradient only where the budget can pay for it
        return oracle.n * (1 + oracle.fpe_per_grad)

    @staticmethod
    def _info(oracle, ev) -> dict:
        vals = [float(v) for v in np.asarray(ev.vals).ravel()]
        return {"objective": float(ev.J), **{f"term_{i}": v for i, v in enumerate(vals)},
                "grad_norm": norm(ev.g), "grad_snr": float(ev.snr),
                "n_masked": int(oracle.n - int(ev.n_valid)), "n_grad_dropped": int(int(ev.n_valid) - int(ev.n_used))}

    # -- the loop's interface

    @staticmethod
    def _blank_info(oracle) -> dict:
        """:meth:`_info`'s fields where no surrogate gradient was evaluated."""
        terms = len(oracle.cfg.objective) + len(oracle.cfg.constraints)
        return {"objective": math.nan, **{f"term_{i}": math.nan for i in range(terms)}, "grad_norm": math.nan,
                "grad_snr": math.nan, "n_masked": 0, "n_grad_dropped": 0}

    def init(self, oracle, budget=None, seed=None) -> GradientState:
        cfg = oracle.cfg
        seed = cfg.seed if seed is None else seed
        ranked, J0, r_start = explore_ranked(oracle, cfg.starts, seed)
        u0, J = ranked[0]
        steps = cfg.steps if budget is None else max(1, int((budget - r_start) // self.step_cost(oracle)))
        left = math.inf if budget is None else budget - r_start
        g, info, r, gr, opt_state = self._start(oracle, u0, J, 0, steps, seed, ranked, left)
        fd, fd_r = oracle.fd_check(u0, np.asarray(info.get("g1", g)), 0, steps)
        st = GradientState(step=0, steps=steps, budget=budget, seed=seed, u=oracle.place(jnp.asarray(u0)),
                           g=tuple(g.tolist()), info=info, opt_state=oracle.place(opt_state),
                           J=J, scale=self._scale0(oracle), history=(), curve=(), wall_s=0.0, train_initial=J0, rollouts=r_start + r,
                           grad_rollouts=gr, fd_rollouts=fd_r, best_J=J, best_u=tuple(u0.tolist()), best_step=0,
                           fd_first=fd, queue=tuple((tuple(u.tolist()), Jq) for u, Jq in ranked[1:]))
        return dataclasses.replace(st, curve=({"fpe": fpe(oracle, st), "best_train": J, "best_u": list(st.best_u)},))

    @staticmethod
    def _scale0(oracle) -> float:
        """The step scale a descent starts with: the line search's 1, the trust region's radius."""
        return oracle.cfg.learning_rate if oracle.cfg.optimizer == "trust_region" else 1.0

    def _start_cost(self, oracle, screened: bool) -> float:
        """What a restart costs in fpe before its first step: a direction estimate, or the
        trust region's first model (one evaluation per gain, and the start's own on every
        draw if it was ``screened`` only)."""
        if oracle.cfg.optimizer == "trust_region":
            return (len(oracle.u0) + screened) * oracle.n
        return self.step_cost(oracle)

    def _start(self, oracle, u, J, step, steps, seed, known=(), left=math.inf):
        """``(g, info, rollouts, grad_rollouts, opt_state)`` of a descent started at ``u``
        (deployed objective ``J``); ``known``, evaluations ``(u, J)`` on every training draw
        the trust region's model may use (``J = None``: screened only, left out); ``left``,
        the budget [fpe] it may spend."""
        if oracle.cfg.optimizer != "trust_region":
            g, info, r, gr = self._first_estimate(oracle, u, step, steps, seed)
            return g, info, r, gr, oracle.opt(steps).init(jnp.asarray(u))
        tr = oracle.opt(steps).init(jnp.asarray(u))
        known = [(np.asarray(q, float), Jq) for q, Jq in known if Jq is not None and not np.array_equal(q, u)]
        tr = TR.add(tr, [u] + [q for q, _ in known], [J] + [Jq for _, Jq in known])
        # The first model: the centre and one evaluation along each axis of a random rotated frame
        # at the initial radius (the model's linear part; its curvature comes with the steps).
        P = u.size
        pts = np.clip(u[None] + float(tr.delta) * directions(P, P, np.random.default_rng([seed, step, 4])) / math.sqrt(P),
                      0.0, 1.0)
        tr = TR.add(tr, pts, np.asarray(oracle.deployed(pts), float))
        fit = TR.fit(tr, u, J)
        info, gr = self._tr_first_order(oracle, fit, u, step, steps, {}, left - P * oracle.n)
        g, _, info = self._tr_direction(fit, info)
        return g, info, P * oracle.n, gr, tr

    def _first_estimate(self, oracle, u, step, steps, seed):
        """``(g, info, rollouts, grad_rollouts)`` at a start, where there is no earlier point
        to back off to: the zeroth-order estimate on the deployed law gives the first
        direction if the surrogate's cannot be trusted."""
        cfg = oracle.cfg
        g, info, r, gr, ok = self.estimate(oracle, u, step, steps, seed)
        if not ok:
            g, _, r0 = zeroth_order(oracle, u, cfg.zo_pairs, cfg.sigma, np.random.default_rng([seed, step, 3]))
            info, r = {**info, "fallback": "zeroth-order"}, r + r0
        return g, info, r, gr

    def _restart(self, oracle, st: GradientState) -> GradientState:
        """The descent from the next explored start (best first): after :data:`STALL` steps
        without a better deployed objective the basin is spent, and the budget is better
        used in another; the best point so far is kept."""
        (u, J), queue = st.queue[0], st.queue[1:]
        u, r0, best = np.asarray(u, float), 0, {}
        if J is None:
            # Screened only (explore_ranked): its objective on every training draw first. A
            # screen that ranked it low may have been wrong, so it can be the best so far.
            J, r0 = float(oracle.deployed([u])[0]), oracle.n
            J = J if math.isfinite(J) else math.inf
            if J < st.best_J:
                best = dict(best_J=J, best_u=tuple(u.tolist()), best_step=st.step)
        left = math.inf if st.budget is None else st.budget - fpe(oracle, st) - r0
        g, info, r, gr, opt_state = self._start(oracle, u, J, st.step, st.steps, st.seed, left=left)
        r += r0
        return dataclasses.replace(st, **best, u=oracle.place(jnp.asarray(u)), J=J, g=tuple(g.tolist()), info=info,
                                   opt_state=oracle.place(opt_state), scale=self._scale0(oracle),
                                   queue=queue, stall=0, restarts=st.restarts + 1, rollouts=st.rollouts + r,
                                   grad_rollouts=st.grad_rollouts + gr)

    def done(self, oracle, state: GradientState) -> bool:
        if state.budget is None:
            return state.step >= state.steps
        if fpe(oracle, state) + self.step_cost(oracle) > state.budget:
            return True
        # A budget plans its steps at full cost; rejected trials (and alpha's lazy estimates)
        # cost less, so a constant learning rate steps on (to a cap) until the budget is
        # spent. A cosine one has decayed to zero by then; BFGS has no schedule.
        decays = oracle.cfg.schedule == "cosine" and oracle.cfg.optimizer != "bfgs"
        return state.step >= state.steps * (1 if decays else STEP_CAP)

    def checkpoint_due(self, oracle, state: GradientState) -> bool:
        return state.step % oracle.cfg.checkpoint_every == 0 or self.done(oracle, state)

    def best(self, state: GradientState):
        return np.asarray(state.best_u), state.best_J

    def progress(self, state: GradientState) -> str:
        return f"J={state.J:.4g} best={state.best_J:.4g} scale={state.scale:.2g}"

    @staticmethod
    def _check(oracle, st, k) -> tuple[float, int]:
        """The finite-difference check of the first-order gradient at the last point; where
        the step skipped it (:data:`LAZY`), it is evaluated for the check, its cost counted
        with the check's in forward-rollout equivalents."""
        u, extra = np.asarray(st.u), 0
        if "g1" in st.info:
            g1 = st.info["g1"]
        elif "lazy" in st.info:
            g1 = oracle.surrogate(u, k, st.steps).g
            extra = math.ceil(oracle.n * oracle.fpe_per_grad)
        else:
            g1 = st.g
        fd, r = oracle.fd_check(u, np.asarray(g1), k, st.steps)
        return fd, r + extra

    # -- the model-based trust region (optimizer = "trust_region"; trust_region.py)

    def _tr_first_order(self, oracle, fit, u, step, steps, prev: dict, left: float) -> tuple[dict, int]:
        """``(info, grad_rollouts)`` at a point the trust region accepted (``fit``, the
        model there: :func:`~ehss_jax.tune.trust_region.fit`): the surrogate's gradient there
        (``g1``, with its variance ``var1``) when the method follows it and the budget
        ``left`` [fpe] can pay for it. The descent (``gradient``) takes it at every point.
        Alpha takes it once the model has residuals to weigh it against (the bias guard needs
        them); after a point where it weighed under :data:`ALPHA_LAZY` it
        skips the next ``LAZY * 2^(r-1)`` points, ``r`` such points in a row (one fit's
        inputs change by a point, so the weight changes slowly), and carries the weight on."""
        lazy, run = prev.get("lazy", 0), prev.get("lazy_run", 0)
        carry = {**self._blank_info(oracle), "alpha": prev.get("alpha", 0.0), "lazy": lazy + 1, "lazy_run": run}
        if oracle.n * oracle.fpe_per_grad > left:
            return carry, 0
        if self.mixes_first_order:
            if fit[2] is None:
                return carry, 0
            if "alpha" in prev and prev["alpha"] < ALPHA_LAZY and lazy < LAZY * 2 ** max(run - 1, 0):
                return carry, 0
        ev = oracle.surrogate(u, step, steps)
        ok = trusted(oracle, ev)
        return {**self._info(oracle, ev), "g1": np.asarray(ev.g, float).tolist(), "trusted": ok,
                "var1": first_order_variance(ev.C) if ok else math.inf, "lazy": 0, "lazy_run": run}, oracle.n

    def _tr_direction(self, fit, info: dict, first_order: bool = True) -> tuple[np.ndarray, np.ndarray, dict]:
        """``(g, H, info)``: the Hessian of the model ``fit`` (:func:`~ehss_jax.tune.trust_region.fit`)
        and the gradient a trust-region step takes at its centre: the descent's first-order gradient where it is trusted (and ``first_order``:
        not yet failed in this step), alpha's mix of it with the model's gradient by inverse
        variance with the bias guard (:func:`mix_weight`; the model's alone where it has no
        residuals or no first-order gradient is at hand), else the model's. A first weight at
        a point is recorded in ``info`` (``lazy_run`` counts the points in a row where it was
        under :data:`ALPHA_LAZY`)."""
        g0, H, cov = fit
        g1 = np.asarray(info["g1"], float) if "g1" in info else None
        if g1 is None or not info.get("trusted") or not first_order:
            return g0, H, info
        if not self.mixes_first_order:
            return g1, H, info
        if cov is None:
            return g0, H, info
        a, biased = mix_weight(g1, info["var1"], g0, float(np.trace(cov)))
        if "bias_guard" not in info:
            info = {**info, "alpha": a, "bias_guard": biased,
                    "lazy_run": info.get("lazy_run", 0) + 1 if a < ALPHA_LAZY else 0}
        return (a * g1 + (1 - a) * g0 if a > 0 else g0), H, info

    def _tr_step(self, oracle, state: GradientState, clock) -> GradientState:
        """One trust-region step: trials of the model's step until one lowers the deployed
        training objective (after each failure the radius shrinks, or a point restores the
        model's geometry first: :mod:`~ehss_jax.tune.trust_region`), at most
        :data:`TR_TRIES`. Where a trial fails at the radius's floor with the points spanning
        the region, the basin is spent at the resolution the objective allows: the descent
        restarts from its next explored start, or, in the best basin so far, looks again at
        the initial radius."""
        cfg, k, n = oracle.cfg, state.step, oracle.n
        u, J, tr, info = np.asarray(state.u, float), state.J, state.opt_state, dict(state.info)
        left = math.inf if state.budget is None else state.budget - fpe(oracle, state)
        floor = cfg.sigma
        rng = np.random.default_rng([state.seed, k, 5])
        rollouts, tries, geometry, moved, spent, first_order = 0, 0, 0, None, False, True
        tried = []  # this step's finite evaluations: (J, point)
        while tries < TR_TRIES and rollouts + n <= left:
            g, H, info = self._tr_direction(TR.fit(tr, u, J), info, first_order)
            delta = float(tr.delta)
            s = TR.subproblem(g, H, delta, u)
            if not np.any(s):
                # The model is stationary here (or its step leaves the box at a corner): probe a
                # random direction at the radius, a point that tests the model where it claims
                # there is nothing to gain, rather than a step that evaluates nothing.
                e = rng.standard_normal(u.size)
                e *= delta / np.linalg.norm(e)
                s = np.clip(u + e, 0.0, 1.0) - u
                s = s if np.any(s) else np.clip(u - e, 0.0, 1.0) - u
            trial = u + s
            Jt = float(np.asarray(oracle.deployed([trial]))[0])
            rollouts, tries = rollouts + n, tries + 1
            tr = TR.add(tr, trial, [Jt])
            tried += [(Jt, tuple(trial))] if math.isfinite(Jt) else []
            pred = -(g @ s + 0.5 * s @ H @ s)
            rho = (J - Jt) / pred if pred > 0 and math.isfinite(Jt) else -math.inf
            if math.isfinite(Jt) and Jt < J:
                moved = (trial, Jt)
            if rho < TR.SHRINK and not self.mixes_first_order:
                # The surrogate's gradient did not predict the deployed law here (a tangent of
                # the roughness, or of the training boundary layer): the rest of this step follows
                # the model's, as the line search turns to the zeroth-order estimate.
                first_order = False
            c, Jc = moved if moved is not None else (u, J)
            miss = TR.missing_direction(tr, c, rng)
            tr = tr._replace(delta=jnp.asarray(TR.radius(delta, rho, norm(s), miss is None, floor), tr.delta.dtype))
            if rho < TR.SHRINK and miss is not None and rollouts + n <= left:
                # A poor step where the points no longer span the region: the model, not the
                # radius, is at fault. One point along the direction they miss.
                r = float(tr.delta)
                y = np.clip(c + r * miss, 0.0, 1.0)
                if norm(y - c) < 0.5 * r:
                    y = np.clip(c - r * miss, 0.0, 1.0)
                if norm(y - c) >= 0.5 * r:  # on a face of the box the missing direction may lie outside it
                    Jy = float(np.asarray(oracle.deployed([y]))[0])
                    rollouts, geometry = rollouts + n, geometry + 1
                    tr = TR.add(tr, y, [Jy])
                    tried += [(Jy, tuple(y))] if math.isfinite(Jy) else []
                    if math.isfinite(Jy) and Jy < Jc:
                        moved = (y, Jy)
            if moved is not None:
                break
            if miss is None and delta <= floor:
                spent = True
                break
        if spent:
            # The basin is spent at this resolution. Where the descent stands at its best point
            # (the best basin so far), the model looks again at the initial radius from there, its
            # points kept (a soft restart: Cartis, Fiala, Marteau and Roberts, ACM TOMS 2019): on
            # a rough objective a floor reached is no proof of a minimum. A worse basin is left
            # for the next explored start; with no start left it is looked at again the same way.
            tr = tr._replace(delta=jnp.asarray(cfg.learning_rate, tr.delta.dtype))
        leave = spent and state.J > state.best_J
        forced = moved is None and bool(tried)
        if forced:
            # No trial improved (a rough objective at the radius, or a basin spent without a start
            # left): move to the best of them anyway, as the line search takes its last trial (a
            # non-monotone search; the best point is kept), rather than repeat this point.
            Jt, trial = min(tried)
            moved = (np.asarray(trial), Jt)
        grad_rollouts, new = 0, dict(opt_state=oracle.place(tr), scale=float(tr.delta))
        if moved is not None:
            trial, Jt = moved
            fit = TR.fit(tr, trial, Jt)
            info, grad_rollouts = self._tr_first_order(oracle, fit, trial, k + 1, state.steps, info, left - rollouts)
            g, _, info = self._tr_direction(fit, info)
            new.update(u=oracle.place(jnp.asarray(trial)), J=Jt, g=tuple(g.tolist()), info=info)
            if Jt < state.best_J:
                new.update(best_J=Jt, best_u=tuple(trial.tolist()), best_step=k + 1)
        else:
            new.update(info=info)
        st = dataclasses.replace(state, step=k + 1, rollouts=state.rollouts + rollouts,
                                 grad_rollouts=state.grad_rollouts + grad_rollouts, **new)
        return self._close(oracle, state, st, clock, moved is not None, leave,
                           {"tries": tries, "scale": float(tr.delta), "geometry_points": geometry,
                            "forced": forced, "zeroth_order": False,
                            # Moved on the model's gradient after the surrogate's failed in this step.
                            "zeroth_order_search": moved is not None and not first_order})

    @staticmethod
    def _zo_move(oracle, state, trial, Jt, info, seed: list, left: float):
        """``(moved, rollouts)``: a move to ``trial`` whose surrogate gradient cannot be
        trusted, on the zeroth-order estimate of the deployed objective there (its pairs
        drawn from ``seed``). At the budget's end, where ``left`` [fpe] cannot pay for that
        estimate, the direction this step came along is kept for the last forced searches,
        so that the budget's last steps neither repeat the point nor lose a better one."""
        cfg, trial = oracle.cfg, np.asarray(trial, float)
        if 2 * cfg.zo_pairs * oracle.n > left:
            return (trial, Jt, np.asarray(state.g, float), {**info, "fallback": "previous"}), 0
        g0, _, r = zeroth_order(oracle, trial, cfg.zo_pairs, cfg.sigma, np.random.default_rng(seed))
        return (trial, Jt, g0, {**info, "fallback": "zeroth-order"}), r

    def _search(self, oracle, state: GradientState, u, updates, left: float, force: bool):
        """The backtracking line search along ``updates`` from ``u``: ``(moved, improved,
        tries, scale, rollouts, grad_rollouts)``. ``moved`` is ``(trial, J, g, info)`` of the
        accepted trial (or None); ``improved``, a better trial whose gradient could not be
        trusted. ``force`` takes the last trial even if worse (a non-monotone search)."""
        k, n = state.step, oracle.n
        rollouts, grad_rollouts, scale, moved, tries, improved = 0, 0, state.scale, None, 0, None
        spent = lambda: rollouts + oracle.fpe_per_grad * grad_rollouts  # noqa: E731
        for tries in range(1, MAX_TRIES + 1):
            if spent() + self.step_cost(oracle) > left:
                break  # no budget for another trial and its estimate
            trial = np.clip(u + scale * updates, 0.0, 1.0)
            if np.array_equal(trial, u):
                break  # a step that rounds to nothing (on the box's edge, or a spent scale): not a move
            Jt = float(np.asarray(oracle.deployed([trial]))[0])
            rollouts += n
            # The last trial: the search's last halving, or the budget left after it could not
            # pay for one more trial and a whole step (its trial and estimate) beyond that: a
            # trial's margin over the loop's own check above, so the forced trial's estimate is
            # always paid for.
            last = tries == MAX_TRIES or spent() + n + self.step_cost(oracle) > left
            if math.isfinite(Jt) and (Jt <= state.J or (last and force)):
                gt, info, r, gr, ok = self.estimate(oracle, trial, k + 1, state.steps, state.seed, state.info)
                rollouts, grad_rollouts = rollouts + r, grad_rollouts + gr
                if ok:
                    moved = (trial, Jt, gt, info)
                    break
                if Jt > state.J:
                    # The forced last trial, its gradient not to be trusted either: move there on
                    # the zeroth-order estimate (at the budget's end, on this step's direction)
                    # rather than repeat this point.
                    moved, r = self._zo_move(oracle, state, trial, Jt, info, [state.seed, k + 1, 2], left - spent())
                    rollouts += r
                    break
                if Jt <= state.J:
                    # Better, but its gradient cannot be trusted: one half step back, where it
                    # may be; the second such trial ends the search.
                    if improved is not None:
                        improved = min(improved, (Jt, tuple(trial), info), key=lambda c: c[0])
                        break
                    improved = (Jt, tuple(trial), info)
            scale *= 0.5
        return moved, improved, tries, scale, rollouts, grad_rollouts

    def step(self, oracle, state: GradientState, clock) -> GradientState:
        if oracle.cfg.optimizer == "trust_region":
            return self._tr_step(oracle, state, clock)
        cfg, k, n = oracle.cfg, state.step, oracle.n
        u = np.asarray(state.u, float)
        zo_cost = 2 * cfg.zo_pairs * n
        left = math.inf if state.budget is None else state.budget - fpe(oracle, state)
        updates, opt_new = oracle.update(state.steps)(jnp.asarray(state.g), state.opt_state, jnp.asarray(u))
        # The last trial is taken even if worse only along a zeroth-order direction, or when no
        # budget is left for one after this search's own trials.
        zo_next = ("fallback" not in state.info
                   and MAX_TRIES * n + zo_cost + self.step_cost(oracle) <= left)
        moved, improved, tries, scale, rollouts, grad_rollouts = self._search(
            oracle, state, u, np.asarray(updates, float), left, force=not zo_next)
        spent = lambda: rollouts + oracle.fpe_per_grad * grad_rollouts  # noqa: E731
        zo_search = False
        if moved is None and improved is None and zo_next and spent() + zo_cost + self.step_cost(oracle) <= left:
            # Every trial along the surrogate's direction failed on the deployed law: that
            # direction does not descend here (a tangent grown with the horizon can be finite
            # and wrong; benchmarks/gradient_horizon.py). The same step searches along the
            # zeroth-order estimate of the deployed objective at this point instead.
            g0, _, r = zeroth_order(oracle, u, cfg.zo_pairs, cfg.sigma, np.random.default_rng([state.seed, k + 1, 1]))
            updates, opt_new = oracle.update(state.steps)(jnp.asarray(g0), state.opt_state, jnp.asarray(u))
            m2, improved, tries2, scale, r2, gr2 = self._search(oracle, state, u, np.asarray(updates, float),
                                                                left - spent() - r, force=True)
            rollouts, grad_rollouts, tries = rollouts + r + r2, grad_rollouts + gr2, tries + tries2
            moved, zo_search = m2, m2 is not None
        if moved is None and improved is not None:
            # The deployed law improved, but its gradient there cannot be trusted (tangents that
            # blew up, too few rollouts): move there anyway, on the zeroth-order estimate of the
            # deployed objective, rather than stand still at a wall.
            Jt, trial, info = improved
            moved, r = self._zo_move(oracle, state, trial, Jt, info, [state.seed, k + 1], left - spent())
            rollouts += r
        cost = dict(rollouts=state.rollouts + rollouts, grad_rollouts=state.grad_rollouts + grad_rollouts)
        new = {}
        if moved is not None:
            trial, Jt, gt, info = moved
            new = dict(u=oracle.place(jnp.asarray(trial)), g=tuple(gt.tolist()), info=info, opt_state=opt_new, J=Jt,
                       # A first try that held doubles the scale back towards 1; a step shortened
                       # for an untrusted gradient (not a worse objective) keeps the old one.
                       scale=(min(1.0, 2 * scale) if tries == 1 else
                              state.scale if improved is not None else scale))
            if Jt < state.best_J:
                new.update(best_J=Jt, best_u=tuple(trial.tolist()), best_step=k + 1)
        else:
            new = dict(scale=scale)
        st = dataclasses.replace(state, step=k + 1, **cost, **new)
        spent_scale = st.scale < MIN_SCALE
        if spent_scale:
            # Halved to nothing: this point's directions are spent. Restart from the next
            # start if one is left, and take full steps again (on the next estimate's direction).
            st = dataclasses.replace(st, scale=1.0)
        return self._close(oracle, state, st, clock, moved is not None, spent_scale, {
            "tries": tries, "scale": scale,
            # Moved to a point whose gradient could not be trusted, on the zeroth-order estimate.
            "zeroth_order": moved is not None and moved[3].get("fallback") == "zeroth-order",
            # Moved along the zeroth-order estimate after the surrogate's direction failed.
            "zeroth_order_search": zo_search})

    def _close(self, oracle, state: GradientState, st: GradientState, clock, moved: bool, spent: bool,
               row: dict) -> GradientState:
        """The step from ``state`` that led to ``st``, closed: the last step's gradient check,
        the stall count (``spent``: this basin is spent now), the restart it calls for, and
        its history row (``row``, the step's own fields)."""
        cfg, k = oracle.cfg, state.step
        if st.step == st.steps:
            fd, fd_r = self._check(oracle, st, k)
            st = dataclasses.replace(st, fd_last=fd, fd_rollouts=st.fd_rollouts + fd_r)
        better = st.best_J < state.best_J * (1 - STALL_RTOL)
        st = dataclasses.replace(st, stall=max(0 if better else state.stall + 1, STALL if spent else 0))
        restart = (st.stall >= STALL and bool(st.queue) and not self.done(oracle, st)
                   and (state.budget is None
                        or fpe(oracle, st) + self._start_cost(oracle, st.queue[0][1] is None)
                        + self.step_cost(oracle) <= state.budget))
        if restart:
            st = self._restart(oracle, st)
        vals = oracle.values(np.asarray(st.u))
        row = {"step": k, **state.info, "grad": list(state.g), "skipped": not moved, **row,
               "horizon": cfg.horizon_at(k, state.steps),
               **{f"param:{key}": float(v) for key, v in zip(cfg.keys, vals)},
               **{f"phi_train:{key}": float(v) for key, v in cfg.phi_at(k, state.steps).items()},
               "rollouts": st.rollouts, "grad_rollouts": st.grad_rollouts, "fpe": fpe(oracle, st),
               "train_deployed_after": st.J, "wall_s": clock(),
               # Left the basin: the next step starts from the next explored start (these params).
               "restart": restart}
        row.pop("fallback", None)
        row.pop("g1", None)
        return dataclasses.replace(st, history=state.history + (row,), wall_s=row["wall_s"],
                                   curve=state.curve + ({"fpe": row["fpe"], "best_train": st.best_J,
                                                         "best_u": list(st.best_u)},))


class Alpha(Gradient):
    """The alpha-order estimator (Suh et al., ICML 2022) in the same line-searched descent:
    at each point, the surrogate's first-order gradient and an antithetic zeroth-order
    estimate on the law as deployed, on the same training draws, mixed by inverse variance
    with the bias guard (:func:`alpha_weight`)."""

    name = "alpha"
    mixes_first_order = True

    def step_cost(self, oracle) -> float:
        if oracle.cfg.optimizer == "trust_region":
            return super().step_cost(oracle)
        return oracle.n * (1 + oracle.fpe_per_grad + 2 * oracle.cfg.zo_pairs)

    def estimate(self, oracle, u, step, steps, seed, prev=None):
        cfg = oracle.cfg
        g0, G0, r = zeroth_order(oracle, u, cfg.zo_pairs, cfg.sigma, np.random.default_rng([seed, step]))
        lazy = prev.get("lazy", 0) if prev else 0
        if prev and prev.get("alpha", 1.0) < ALPHA_LAZY and lazy < LAZY:
            # The first-order gradient weighed almost nothing at the last point (its variance,
            # or the bias guard): near there the tangents are as wrong (a chaotic loop's, Metz
            # et al. 2021), and they cost as much as the zeroth-order estimate. Skip them for
            # LAZY estimates.
            info = {**self._blank_info(oracle), "alpha": 0.0, "bias_guard": None, "lazy": lazy + 1}
            return g0, info, r, 0, bool(np.all(np.isfinite(g0)))
        ev = oracle.surrogate(u, step, steps)
        g1 = np.asarray(ev.g, float)
        a, biased = alpha_weight(g1, ev.C, G0) if trusted(oracle, ev) else (0.0, True)
        g = a * g1 + (1 - a) * g0 if a > 0 else g0
        # g1: the first-order gradient, the one the finite-difference checks judge.
        info = {**self._info(oracle, ev), "alpha": a, "bias_guard": biased, "g1": g1.tolist(), "lazy": 0}
        return g, info, r, oracle.n, bool(np.all(np.isfinite(g)))


# ------------------------------------------------------------------ populations

@dataclasses.dataclass(frozen=True)
class SearchState:
    """A population method's state after ``generation`` of its ``generations``: its PRNG
    key, the strategy's own state (CMA-ES's mean and covariance; none for random search),
    the best deployed training objective and its gains, the costs and the best-so-far
    curve."""

    generation: int
    generations: int
    population: int
    key: object
    es_state: object
    best_u: object
    best_J: float
    rollouts: int
    grad_rollouts: int
    curve: tuple


class _Population:
    """Generations of one population each (a vmapped batch of rollouts) on the law as
    deployed and the training draws, within a budget in fpe; candidates are repaired onto
    the box, the bounds the gradient tuner has too."""

    checkpointed = False

    @staticmethod
    def population(P: int, cfg) -> int:
        return 4 + int(3 * math.log(P))  # CMA-ES's default population size

    def generation_cost(self, oracle, pop: int) -> float:
        return pop * oracle.n

    def init(self, oracle, budget: float, seed=None) -> SearchState:
        cfg, P = oracle.cfg, len(oracle.cfg.params)
        pop = self.population(P, cfg)
        seed = cfg.seed if seed is None else seed
        budget = default_budget(oracle) if budget is None else budget
        u, J, r = self.start(oracle, seed)
        gens = max(1, int((budget - r) // self.generation_cost(oracle, pop)))
        key = jax.random.PRNGKey(seed)
        key, es_state = self._init(oracle, key, pop, P, u)
        curve = ({"rollouts": r, "fpe": float(r), "best_train": J, "best_u": u.tolist()},) if r else ()
        return SearchState(0, gens, pop, key, es_state, u, J, r, 0, curve)

    def start(self, oracle, seed) -> tuple[np.ndarray, float, int]:
        """``(u, J, rollouts)``: where the search starts; a baseline starts at the initial gains
        unevaluated."""
        return np.asarray(oracle.u0, float), math.inf, 0

    def done(self, oracle, state: SearchState) -> bool:
        return state.generation >= state.generations

    def best(self, state: SearchState):
        return state.best_u, state.best_J

    def progress(self, state: SearchState) -> str:
        return f"best J={state.best_J:.4g}"

    def step(self, oracle, state: SearchState, clock=None) -> SearchState:
        key, ka, kt = jax.random.split(state.key, 3)
        x, es_state, grad_rollouts = self._ask(ka, state, oracle)
        x = jnp.clip(x, 0.0, 1.0)
        J = np.asarray(oracle.deployed(np.asarray(x)), float)
        fit = np.where(np.isfinite(J), J, 1e300)
        es_state = self._tell(kt, x, fit, es_state)
        spent = state.rollouts + state.population * oracle.n
        i = int(np.argmin(fit))
        best_u, best_J = state.best_u, state.best_J
        # 1e300 ranks a candidate whose objective is not finite for the strategy; it is never a best.
        if np.isfinite(J[i]) and fit[i] < best_J:
            best_J, best_u = float(fit[i]), np.asarray(x[i])
        st = dataclasses.replace(state, generation=state.generation + 1, key=key, es_state=es_state,
                                 best_u=best_u, best_J=best_J, rollouts=spent,
                                 grad_rollouts=state.grad_rollouts + grad_rollouts)
        return dataclasses.replace(st, curve=state.curve + ({"rollouts": spent, "fpe": fpe(oracle, st),
                                                             "best_train": best_J,
                                                             "best_u": np.asarray(best_u).tolist()},))


# One strategy object per shape and setting: evosax compiles ask and tell per object, so a new
# object per run recompiled them (about 1.2 s each) for every point of a front and every seed of
# a comparison.
@functools.lru_cache(maxsize=32)
def cmaes_strategy(pop: int, P: int):
    from evosax.algorithms import CMA_ES

    es = CMA_ES(population_size=pop, solution=jnp.zeros(P))
    return es, es.default_params.replace(std_init=0.25)  # a quarter of the box


@functools.lru_cache(maxsize=32)
def guided_es_strategy(pop: int, P: int, learning_rate: float, sigma: float):
    import optax
    from evosax.algorithms import GuidedES as _GES

    es = _GES(population_size=pop, solution=jnp.zeros(P), subspace_dims=1, optimizer=optax.adam(learning_rate),
              std_schedule=optax.constant_schedule(sigma))
    return es, es.default_params


class CMAES(_Population):
    """CMA-ES from evosax, started at the initial gains with a quarter of the box as its step."""

    name = "cmaes"

    def _init(self, oracle, key, pop, P, u):
        self._es, self._params = cmaes_strategy(pop, P)
        key, k0 = jax.random.split(key)
        return key, self._es.init(k0, jnp.asarray(u), self._params)

    def _ask(self, key, state, oracle):
        return (*self._es.ask(key, state.es_state, self._params), 0)

    def _tell(self, key, x, fit, es_state):
        return self._es.tell(key, x, jnp.asarray(fit), es_state, self._params)[0]


class GuidedES(_Population):
    """Guided ES (Maheswaranathan et al., ICML 2019; evosax's ``GuidedES``): antithetic pairs
    drawn from a Gaussian stretched along the surrogate's gradient at the mean (half the
    variance in that one-dimensional subspace, half in the full space), evaluated on the law
    as deployed; the mean follows their antithetic estimate with optax's Adam at the
    config's learning rate. A gradient that is not finite leaves the subspace to the full
    space."""

    name = "guided_es"

    @staticmethod
    def population(P, cfg):
        return 2 * cfg.zo_pairs

    def generation_cost(self, oracle, pop):
        return oracle.n * (pop + oracle.fpe_per_grad)

    def start(self, oracle, seed):
        if not oracle.cfg.starts:
            return super().start(oracle, seed)
        u, J, _, r = explore(oracle, oracle.cfg.starts, seed)
        return u, J, r

    def _init(self, oracle, key, pop, P, u):
        self._es, self._params = guided_es_strategy(pop, P, float(oracle.cfg.learning_rate), float(oracle.cfg.sigma))
        key, k0 = jax.random.split(key)
        return key, self._es.init(k0, jnp.asarray(u), self._params)

    def _ask(self, key, state, oracle):
        mean = np.clip(np.asarray(state.es_state.mean, float), 0.0, 1.0)
        ev = oracle.surrogate(mean, state.generation, state.generations)
        g = np.asarray(ev.g, float)
        if not np.all(np.isfinite(g)) or not np.any(g):
            g = np.random.default_rng([int(state.generation), 1]).standard_normal(g.shape)  # no guide: any direction
        es = state.es_state.replace(mean=jnp.asarray(mean), grad=jnp.asarray(g / norm(g)))
        x, es = self._es.ask(key, es, self._params)
        return x, es, oracle.n

    def _tell(self, key, x, fit, es_state):
        return self._es.tell(key, x, jnp.asarray(fit), es_state, self._params)[0]


class RandomSearch(_Population):
    """Uniform draws over the whole box."""

    name = "random"

    def _init(self, oracle, key, pop, P, u):
        return key, None

    def _ask(self, key, state, oracle):
        return jax.random.uniform(key, (state.population, len(oracle.cfg.params)), jnp.float64), None, 0

    def _tell(self, key, x, fit, es_state):
        return None


# The single methods; ``ehss_jax.tune.portfolio.METHODS`` adds the race of them, ``auto``.
METHODS = {"gradient": Gradient, "guided_es": GuidedES, "alpha": Alpha, "cmaes": CMAES, "random": RandomSearch}
# Methods whose runs differ by seed (compare runs three seeds of each).
STOCHASTIC = ("guided_es", "alpha", "cmaes", "random")
