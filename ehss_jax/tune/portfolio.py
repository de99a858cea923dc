"""``method = "auto"``: a race of tuning methods within one budget, and the registry of every method.

A new problem gives no hint of which method suits it (issue 36: CMA-ES 20x better than the
gradient descent on one unseen config, the descent better on others). ``auto`` races a
portfolio by successive halving (Jamieson and Talwalkar, AISTATS 2016) on the best-so-far
training objective of the law as deployed: every member runs until it has spent the first
rung's cap (:func:`plan`: :data:`FIRST_RUNG` of the budget, or :data:`MIN_GENERATIONS` of
CMA-ES's generations where that is more); the worse half stops (another member beats CMA-ES
only by :data:`CHALLENGER_MARGIN`), the others run on to twice that, and so on; the last one
left spends what is left of the budget. Where the race would take more than
:data:`RACE_SHARE` of the budget, CMA-ES runs alone.

The members (:data:`MEMBERS`) are the trust region (the descent with ``optimizer =
"trust_region"`` and its settings derived for what it may spend while racing,
:func:`ehss_jax.tune.defaults.member_settings`) and CMA-ES from the initial gains: with the
same seed CMA-ES makes, generation for generation, the run it makes alone, so the race can only
cut its budget short, never lead it astray (CMA-ES started from the best of the trust region's
Sobol starts, as first built, stalled there: 2.7x above CMA-ES alone on one problem of the
suite's seed 2027). Random search was a member while the race was developed (on the suite's
seed 1): at the first rung's few generations it ranked above CMA-ES by chance, took its place
in 4 of 18 runs and never gave better final gains, so it left. Members compare at equal spend;
each continues from its own state, none restarts. The final gains are the best deployed
training objective any member evaluated. Every evaluation of every member counts in the
budget, the trust region's finite-difference check included; a member whose first step the
first rung cannot pay for is left out. The state (:class:`AutoState`) says how the budget was
split, which member stopped at which rung, and which member found the final gains.
"""

from __future__ import annotations

import copy
import dataclasses
import math

import numpy as np

from . import methods as M
from .defaults import member_settings

# The first rung's cap on a member's spend, a share of the budget (the winner of a two-member
# race ends on 0.9 of it).
FIRST_RUNG = 0.1
# The portfolio, in the order its members start.
MEMBERS = ("trust_region", "cmaes")
# The order a tie at a rung's end is broken in.
TIES = ("cmaes", "trust_region")
# The fewest CMA-ES generations a rung gives each member, and the most of the budget the race
# may spend before its winner runs on.
MIN_GENERATIONS = 3
RACE_SHARE = 0.5
# How much better than CMA-ES, relatively, another member must be at a rung's end to stop it
# (1.0: half of CMA-ES's objective). A first rung's lead says little of the end: on the
# suite's development seeds 1 and 2027, of 11 runs where the trust region led CMA-ES at the
# first rung, 5 ended better held out than CMA-ES given the rest, 6 worse, one by 2.3x after a
# 6 % lead; leads of 2x or more ended twice better and twice worse, by at most 1.26x.
CHALLENGER_MARGIN = 1.0


def plan(budget: float, generation_cost: float, members: tuple = None) -> tuple[tuple, tuple]:
    """``(members, caps)``: who races and each rung's cap [fpe] on a member's total spend, for
    a ``budget`` and a CMA-ES generation's cost [fpe]: caps doubling from the first
    (:data:`FIRST_RUNG` of the budget, at least :data:`MIN_GENERATIONS` generations) while more
    than one member is left; the last members of :data:`MEMBERS` but CMA-ES leave first where
    the race would cost more than :data:`RACE_SHARE` of the budget, CMA-ES alone last."""
    members = MEMBERS if members is None else members
    c0 = max(FIRST_RUNG * budget, MIN_GENERATIONS * generation_cost)
    while len(members) > 1:
        caps, alive, cost, prev = [], len(members), 0.0, 0.0
        while alive > 1:
            cap = c0 * 2 ** len(caps)
            cost += alive * (cap - prev)
            caps.append(cap)
            prev, alive = cap, math.ceil(alive / 2)
        if cost <= RACE_SHARE * budget:
            return tuple(members), tuple(caps)
        drop = [m for m in members if m != "cmaes"][-1]
        members = tuple(m for m in members if m != drop)
    return ("cmaes",), ()


def race_plan(cfg, budget: float, n: int) -> tuple[tuple, tuple, dict]:
    """``(members, caps, {member: its config})`` of the race on ``n`` training draws within
    ``budget`` [fpe]: :func:`plan`'s members and rung caps, each member's config for what it
    may spend while racing (the last rung's cap, or the whole budget where CMA-ES runs alone)."""
    pop = M.METHODS["cmaes"].population(len(cfg.params), cfg)
    members, caps = plan(budget, pop * n)
    race = caps[-1] if caps else budget
    return members, caps, {m: member_config(cfg, m, race) for m in members}


def member_config(cfg, name: str, budget: float):
    """The config member ``name`` runs with; ``budget``: the most it may spend."""
    if name == "trust_region":
        return _replace(cfg, method="gradient", **member_settings(cfg, budget))
    return _replace(cfg, method=name)


def _replace(cfg, **kw):
    """``dataclasses.replace`` of a :class:`~ehss_jax.tune.config.TuneConfig`, or of any
    namespace a synthetic oracle's config is."""
    if dataclasses.is_dataclass(cfg):
        return dataclasses.replace(cfg, **kw)
    c = copy.copy(cfg)
    c.__dict__.update(kw)
    return c


def member_oracle(oracle, cfg):
    """``oracle`` for a member's config: the same problem and compiled programs
    (:meth:`ehss_jax.tune.run.Tuner.with_options`), else a shallow copy with ``cfg``."""
    if hasattr(oracle, "with_options"):
        return oracle.with_options(cfg)
    o = copy.copy(oracle)
    o.cfg = cfg
    return o


def member_method(name: str):
    return M.METHODS["gradient" if name == "trust_region" else name]()


def spent(oracle, st) -> float:
    """What a member's state has cost [fpe], its finite-difference checks included."""
    return M.fpe(oracle, st) + getattr(st, "fd_rollouts", 0)


def allow(oracle, method, st, cap: float):
    """A member's state allowed to run on until it has spent ``cap`` fpe in all."""
    if isinstance(st, M.GradientState):
        budget = cap - getattr(st, "fd_rollouts", 0)
        more = max(0, int((budget - M.fpe(oracle, st)) // method.step_cost(oracle)))
        return dataclasses.replace(st, budget=budget, steps=max(st.steps, st.step + more))
    more = max(0, int((cap - M.fpe(oracle, st)) // method.generation_cost(oracle, st.population)))
    return dataclasses.replace(st, generations=st.generation + more)


@dataclasses.dataclass(frozen=True)
class AutoState:
    """The race after ``generation`` member steps: each member's state (``None``: not started),
    the members still running, the rung, the pooled best and its member, the costs of every
    member together, the best-so-far curve over the race's spend, and ``log``: per member, what
    it spent and reached and where it stopped."""

    budget: float
    seed: int
    caps: tuple  # each racing rung's cap [fpe] on a member's total spend (plan)
    names: tuple  # the members that entered
    states: tuple  # their states, in the order of names
    alive: tuple  # names still running
    rung: int
    best_u: object
    best_J: float
    best_member: str | None
    rollouts: int
    grad_rollouts: int
    fd_rollouts: int
    curve: tuple
    log: tuple
    generation: int = 0
    generations: int = 0  # planned member steps: a progress bar's total, not a limit
    finished: bool = False

    def member(self, name: str):
        return self.states[self.names.index(name)]


class Auto:
    """The portfolio race (module docstring) behind the methods' interface."""

    name = "auto"
    checkpointed = False

    def _setup(self, oracle, budget: float) -> tuple:
        """The members and the caps of :func:`plan`; the trust region's starts sized for what it
        may spend while racing."""
        names, caps, cfgs = race_plan(oracle.cfg, budget, oracle.n)
        self._members = {name: (member_method(name), member_oracle(oracle, cfgs[name])) for name in names}
        return caps

    def _entrants(self, oracle, caps: tuple) -> tuple:
        """The members whose start and first step the first rung can pay for; CMA-ES always."""
        first = caps[0] if caps else math.inf
        names = []
        for name, (_, mo) in self._members.items():
            cfg = _replace(mo.cfg, fpe_per_grad_rollout=oracle.fpe_per_grad)  # measured by now
            need = M.minimum_budget("gradient" if name == "trust_region" else name, cfg, oracle.n)
            if name == "trust_region":
                need += 2 * len(mo.cfg.params) * oracle.n  # its gradient check at the start
            if need <= first or name == "cmaes":
                names.append(name)
        return tuple(names)

    def init(self, oracle, budget=None, seed=None) -> AutoState:
        budget = M.default_budget(oracle) if budget is None else float(budget)
        seed = oracle.cfg.seed if seed is None else seed
        caps = self._setup(oracle, budget)
        names = self._entrants(oracle, caps)
        per = oracle.n * M.METHODS["cmaes"].population(len(oracle.cfg.params), oracle.cfg)
        return AutoState(budget=budget, seed=seed, caps=caps, names=names, states=(None,) * len(names), alive=names,
                         rung=0 if len(names) > 1 else len(caps), best_u=np.asarray(oracle.u0, float),
                         best_J=math.inf, best_member=None, rollouts=0, grad_rollouts=0, fd_rollouts=0, curve=(),
                         log=tuple({"member": n, "fpe": 0.0, "best_train": math.inf, "stopped_at_rung": None}
                                   for n in names),
                         generations=max(1, int(budget // per)))

    def _cap(self, state: AutoState, name: str, oracle) -> float:
        """What member ``name`` may have spent by the end of the current rung."""
        if state.rung < len(state.caps):
            return state.caps[state.rung]
        others = sum(spent(self._members[n][1], s) for n, s in zip(state.names, state.states)
                     if n != name and s is not None)
        return state.budget - others

    def _spent_all(self, state: AutoState) -> tuple[int, int, int]:
        r = g = f = 0
        for n, s in zip(state.names, state.states):
            if s is not None:
                r, g, f = r + s.rollouts, g + s.grad_rollouts, f + getattr(s, "fd_rollouts", 0)
        return r, g, f

    def _fpe(self, oracle, state: AutoState) -> float:
        r, g, f = self._spent_all(state)
        return r + oracle.fpe_per_grad * g + f

    def step(self, oracle, state: AutoState, clock=None) -> AutoState:
        for name in state.alive:
            method, mo = self._members[name]
            st = state.member(name)
            cap = self._cap(state, name, oracle)
            if st is None:
                st = method.init(mo, cap, state.seed)
            else:
                st = allow(mo, method, st, cap)
                if method.done(mo, st):
                    continue
                st = method.step(mo, st, clock or (lambda: 0.0))
            return self._record(oracle, state, name, st)
        return self._close_rung(oracle, state)

    def _record(self, oracle, state: AutoState, name: str, st) -> AutoState:
        i = state.names.index(name)
        states = state.states[:i] + (st,) + state.states[i + 1:]
        u, J = self._members[name][0].best(st)
        best = {}
        if J < state.best_J:
            best = dict(best_u=np.asarray(u, float), best_J=float(J), best_member=name)
        log = list(state.log)
        log[i] = {**log[i], "fpe": spent(self._members[name][1], st), "best_train": float(J)}
        new = dataclasses.replace(state, states=states, generation=state.generation + 1, log=tuple(log), **best)
        r, g, f = self._spent_all(new)
        new = dataclasses.replace(new, rollouts=r + f, grad_rollouts=g, fd_rollouts=f)
        point = {"fpe": self._fpe(oracle, new), "best_train": new.best_J, "best_u": np.asarray(new.best_u).tolist(),
                 "member": name}
        return dataclasses.replace(new, curve=new.curve + (point,))

    def _close_rung(self, oracle, state: AutoState) -> AutoState:
        """No member can step within this rung's cap: stop the worse half, or end the race."""
        if state.rung >= len(state.caps) or len(state.alive) <= 1:
            if state.rung < len(state.caps):
                return dataclasses.replace(state, rung=len(state.caps))
            return dataclasses.replace(state, finished=True)
        ranked = sorted(state.alive, key=lambda n: (self._score(state, n) * (1 if n == "cmaes" else 1 + CHALLENGER_MARGIN),
                                                     TIES.index(n)))
        keep = ranked[: math.ceil(len(ranked) / 2)]
        log = list(state.log)
        for n in state.alive:
            i = state.names.index(n)
            log[i] = {**log[i], "rung_best": [*log[i].get("rung_best", []), self._score(state, n)]}
        for n in ranked:
            if n not in keep:
                log[state.names.index(n)] = {**log[state.names.index(n)], "stopped_at_rung": state.rung}
        alive = tuple(n for n in state.alive if n in keep)
        rung = state.rung + 1 if len(alive) > 1 else len(state.caps)
        return dataclasses.replace(state, alive=alive, rung=rung, log=tuple(log))

    def _score(self, state: AutoState, name: str) -> float:
        st = state.member(name)
        if st is None:
            return math.inf
        J = self._members[name][0].best(st)[1]
        return J if math.isfinite(J) else math.inf

    def done(self, oracle, state: AutoState) -> bool:
        return state.finished

    def best(self, state: AutoState):
        return np.asarray(state.best_u, float), state.best_J

    def progress(self, state: AutoState) -> str:
        return f"best J={state.best_J:.4g} ({state.best_member}) rung {state.rung} of {', '.join(state.alive)}"

    def report(self, oracle, state: AutoState) -> dict:
        """tune.json's ``auto`` record: the split of the budget and who found the final gains."""
        return {"members": [dict(r) for r in state.log], "winner": state.alive[0] if len(state.alive) == 1 else None,
                "final_from": state.best_member, "rungs": [c / state.budget for c in state.caps], "budget_fpe": state.budget,
                "fpe": self._fpe(oracle, state)}


# Every method a config may name.
METHODS = {**M.METHODS, "auto": Auto}
# Methods whose runs differ by seed (compare runs three seeds of each).
STOCHASTIC = M.STOCHASTIC + ("auto",)
