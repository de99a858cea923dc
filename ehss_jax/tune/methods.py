"""Tuning methods as strategies with one interface, each with a typed state (after evosax's
``init``/``ask``/``tell`` and optax's typed states):

    state = method.init(tuner, budget)        # the state at the initial gains
    state = method.step(tuner, state, clock)  # one iteration: a gradient step, one generation
    method.done(tuner, state)                 # spent its steps or its budget
    method.best(state)                        # (u, training objective) of the law as deployed

Every state carries ``rollouts``, what the method evaluated. The loop
(:func:`ehss_jax.tune.run.run_method`) is the same for every method: it steps, checkpoints
the methods that can be checkpointed, and shows progress. A new method is one more class here.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from .config import TRAIN


def norm(g) -> float:
    """Euclidean norm without overflow (contributions reach 1e200), inf if not finite."""
    g = np.asarray(g, float)
    if not np.all(np.isfinite(g)):
        return math.inf
    s = np.max(np.abs(g)) if g.size else 0.0
    return float(s * np.linalg.norm(g / s)) if s > 0 else 0.0


@dataclasses.dataclass(frozen=True)
class GradientState:
    """The gradient tuner's state after ``step`` steps: the normalised gains ``u`` and the
    optimiser's state, the history (one row per step), the best deployed training objective
    met at a checkpoint and its gains, and the gradient checks at the first and last step."""

    step: int
    u: object
    opt_state: object
    history: tuple
    wall_s: float
    train_initial: float
    rollouts: int
    best_J: float
    best_u: tuple
    best_step: int
    fd_first: float = math.nan
    fd_last: float = math.nan

    ARRAYS = ("u", "opt_state")  # what a checkpoint stores as arrays; the rest is its JSON meta

    def meta(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name not in self.ARRAYS}
        return {**d, "history": list(self.history), "best_u": list(self.best_u)}

    @classmethod
    def from_meta(cls, meta: dict, u, opt_state) -> "GradientState":
        names = {f.name for f in dataclasses.fields(cls)} - set(cls.ARRAYS)
        kw = {k: v for k, v in meta.items() if k in names}
        return cls(u=u, opt_state=opt_state, **{**kw, "history": tuple(kw["history"]), "best_u": tuple(kw["best_u"])})


class Gradient:
    """Projected optax steps on the surrogate (the training boundary layers, the curriculum's
    horizon), on the fixed training draws; every ``checkpoint_every`` steps the deployed law's
    training objective, and the best gains seen there are the result."""

    name = "gradient"
    checkpointed = True

    def init(self, tuner, budget=None) -> GradientState:
        J0 = tuner.deployed_train(tuner.u0)
        return GradientState(step=0, u=tuner.u0, opt_state=tuner.place(tuner.opt.init(tuner.u0)), history=(),
                             wall_s=0.0, train_initial=J0, rollouts=0, best_J=J0,
                             best_u=tuple(np.asarray(tuner.u0).tolist()), best_step=0)

    def done(self, tuner, state: GradientState) -> bool:
        return state.step >= tuner.cfg.steps

    def checkpoint_due(self, tuner, state: GradientState) -> bool:
        return state.step % tuner.cfg.checkpoint_every == 0 or state.step == tuner.cfg.steps

    def best(self, state: GradientState):
        return np.asarray(state.best_u), state.best_J

    def progress(self, state: GradientState) -> str:
        row = state.history[-1]
        return f"J={row['objective']:.4g} |g|={row['grad_norm']:.3g}"

    def step(self, tuner, state: GradientState, clock) -> GradientState:
        cfg, k = tuner.cfg, state.step
        b, real, _ = tuner.problem.batch(TRAIN, cfg.horizon_at(k))
        phis = tuner.phis(k)
        u = state.u
        u_new, opt_state, J, vals, n_valid, n_used, g, snr = tuner.step_fn(u, state.opt_state, b, real, phis)
        g = np.asarray(g)
        row = {"step": k, "objective": float(J), **{f"term_{i}": float(v) for i, v in enumerate(vals)},
               "grad_norm": norm(g), "grad_snr": float(snr),
               "skipped": bool(not np.all(np.isfinite(g))), "n_masked": int(cfg.n_train - int(n_valid)),
               "n_grad_dropped": int(int(n_valid) - int(n_used)),
               "horizon": cfg.horizon_at(k),
               **{f"param:{key}": float(v) for key, v in zip(cfg.keys, tuner.values(u))},
               **{f"phi_train:{key}": float(v) for key, v in phis.items()},
               "grad": g.tolist()}
        checks = {}
        if k == 0:
            checks["fd_first"] = tuner.gradient_check(u, g, 0)
        if k == cfg.steps - 1:
            checks["fd_last"] = tuner.gradient_check(u, g, k)
        rollouts = state.rollouts + cfg.n_train
        row["rollouts"] = rollouts
        best = {}
        if (k + 1) % cfg.checkpoint_every == 0 or k + 1 == cfg.steps:
            row["train_deployed_after"] = Jd = tuner.deployed_train(u_new)
            # The deployed law's objective is not the surrogate's: keep the best gains seen
            # on the training draws (never the held-out ones).
            if Jd < state.best_J:
                best = dict(best_J=Jd, best_u=tuple(np.asarray(u_new).tolist()), best_step=k + 1)
        row["wall_s"] = clock()
        return dataclasses.replace(state, step=k + 1, u=u_new, opt_state=opt_state, history=state.history + (row,),
                                   wall_s=row["wall_s"], rollouts=rollouts, **checks, **best)


@dataclasses.dataclass(frozen=True)
class SearchState:
    """A population method's state after ``generation`` generations: its PRNG key, the
    strategy's own state (CMA-ES's mean and covariance; none for random search), the best
    deployed training objective and its gains, and the best-so-far curve."""

    generation: int
    generations: int
    population: int
    key: object
    es_state: object
    best_u: object
    best_J: float
    rollouts: int
    curve: tuple


class _Population:
    """Generations of one population each (a vmapped batch of rollouts) on the law as
    deployed and the training draws, within a budget of rollouts; candidates are repaired
    onto the box, the bounds the gradient tuner has too."""

    checkpointed = False

    def init(self, tuner, budget: int) -> SearchState:
        cfg, P = tuner.cfg, len(tuner.cfg.params)
        pop = 4 + int(3 * math.log(P))  # CMA-ES's default population size
        gens = max(1, budget // (pop * cfg.n_train))
        key = jax.random.PRNGKey(cfg.seed)
        key, es_state = self._init(tuner, key, pop, P)
        return SearchState(0, gens, pop, key, es_state, np.asarray(tuner.u0), math.inf, 0, ())

    def done(self, tuner, state: SearchState) -> bool:
        return state.generation >= state.generations

    def best(self, state: SearchState):
        return state.best_u, state.best_J

    def progress(self, state: SearchState) -> str:
        return f"best J={state.best_J:.4g}"

    def step(self, tuner, state: SearchState, clock=None) -> SearchState:
        b, real, _ = tuner.problem.batch(TRAIN)
        key, ka, kt = jax.random.split(state.key, 3)
        x, es_state = self._ask(ka, state, len(tuner.cfg.params))
        x = jnp.clip(x, 0.0, 1.0)
        J, _ = tuner.evaluate(np.asarray(x), b, real)
        J = np.asarray(J)
        fit = np.where(np.isfinite(J), J, 1e300)
        es_state = self._tell(kt, x, fit, es_state)
        spent = state.rollouts + state.population * tuner.cfg.n_train
        i = int(np.argmin(fit))
        best_u, best_J = state.best_u, state.best_J
        # 1e300 ranks a candidate whose objective is not finite for the strategy; it is never a best.
        if np.isfinite(J[i]) and fit[i] < best_J:
            best_J, best_u = float(fit[i]), np.asarray(x[i])
        return dataclasses.replace(state, generation=state.generation + 1, key=key, es_state=es_state,
                                   best_u=best_u, best_J=best_J, rollouts=spent,
                                   curve=state.curve + ({"rollouts": spent, "best_train": best_J},))


class CMAES(_Population):
    """CMA-ES from evosax, started at the initial gains with a quarter of the box as its step."""

    name = "cmaes"

    def _init(self, tuner, key, pop, P):
        from evosax.algorithms import CMA_ES

        self._es = CMA_ES(population_size=pop, solution=jnp.zeros(P))
        self._params = self._es.default_params.replace(std_init=0.25)  # a quarter of the box
        key, k0 = jax.random.split(key)
        return key, self._es.init(k0, jnp.asarray(np.asarray(tuner.u0)), self._params)

    def _ask(self, key, state, P):
        return self._es.ask(key, state.es_state, self._params)

    def _tell(self, key, x, fit, es_state):
        return self._es.tell(key, x, jnp.asarray(fit), es_state, self._params)[0]


class RandomSearch(_Population):
    """Uniform draws over the whole box."""

    name = "random"

    def _init(self, tuner, key, pop, P):
        return key, None

    def _ask(self, key, state, P):
        return jax.random.uniform(key, (state.population, P), jnp.float64), None

    def _tell(self, key, x, fit, es_state):
        return None


METHODS = {"gradient": Gradient, "cmaes": CMAES, "random": RandomSearch}
