"""Sampled-data closed loop (MODEL.md section 6) and the batch API.

At ``t_k = k Ts`` the controller reads the state and returns ``u_k``, held
(zero-order hold) while a diffrax solver integrates the plant over
``[t_k, t_k + Ts]``. A ``lax.scan`` runs over the periods; metrics accumulate
in its carry, and a decimated trajectory is kept only when asked for.

Output feedback (thesis chapters 5, 6): with an ``observer`` the controller runs on
its estimate; the observer sees only ``y = x3 + n_k`` (``sensor``), and its state is
integrated together with the plant (and with any continuous controller state, the
adaptive laws' estimates) as one ODE ``(x, z, c)`` over each interval.

The hardware between the law and the plant, unknown to every law (issue 33): the
``sensor`` under state feedback (quantized, noisy, differentiated velocity:
:mod:`ehss_jax.sensors`), a loop ``delay`` of whole sample periods (the current computed from
the sample at ``t_k`` acts over ``[t_{k+n}, t_{k+n+1})``, 0 before), and the ``valve``'s spool
dynamics (:mod:`ehss_jax.valve`), integrated exactly beside the plant.

Compiled structure: the controller, reference, disturbance, observer and valve *types*,
whether a contact model or a state-feedback sensor is present, the sensor's velocity
source, the solver, ``n_steps``, ``substeps``, ``delay`` and ``save_every``. Everything else is a
numeric leaf, so a batch of :class:`Scenario` with stacked leaves is one
compiled, vmapped call, and new values never recompile.
"""

from __future__ import annotations

from typing import NamedTuple

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from . import metrics as _metrics
from ._memory import free_after_compiles, note_compile
from .controllers import AbstractController
from .disturbances import AbstractDisturbance
from .observers import AbstractObserver
from .plant import Contact, PlantParams, f64, project_pressure, saturate, vector_field
from .references import AbstractReference, derivatives
from .sensors import Sensor
from .solvers import DEFAULT_SOLVER, RK4, get_solver
from .valve import AbstractValve, StaticValve


# Periods per block: the unit of the metric reduction and of jax.checkpoint (reverse mode keeps
# one carry per block). The block's samples (a few columns x block x rollouts) should stay in
# cache: on the 2-core CPU, blocks of 25, 50 and 100 ran alike and 200 and 500 at 0.70x and
# 0.62x of that speed (512 rollouts, one interleaved run; benchmarks/throughput.py --block N).
DEFAULT_BLOCK = 100
# Substeps up to this many are unrolled (fastest); more run in a loop (compile time).
_UNROLL_SUBSTEPS = 4
MAX_DELAY = 100  # sample periods


class SimParams(eqx.Module):
    """Numeric simulation settings: sample period ``ts`` [s], steady-state window
    fraction ``ss_fraction`` (last 30 % by default) and settling band [m]."""

    ts: jnp.ndarray = eqx.field(converter=f64, default=1e-5)
    ss_fraction: jnp.ndarray = eqx.field(converter=f64, default=0.3)
    settle_band: jnp.ndarray = eqx.field(converter=f64, default=1e-3)


class Scenario(eqx.Module):
    """Everything one rollout needs. ``t_final = n_steps * sim.ts``.

    An ``observer`` (``None``: state feedback) needs a ``sensor`` (its position sensor);
    under state feedback a ``sensor`` (``None``: the exact state) is what the law reads.
    ``contact`` (``None``: the linear load of (4.1)) is the case-2 ground contact. ``valve``
    is the spool model (static: the thesis's), ``delay`` the loop delay in sample periods.
    """

    plant: PlantParams
    controller: AbstractController
    reference: AbstractReference
    disturbance: AbstractDisturbance
    sim: SimParams
    x0: jnp.ndarray = eqx.field(converter=f64, default=(0.0, 0.0, 0.0))
    n_steps: int = eqx.field(static=True, default=1_000_000)
    solver: str = eqx.field(static=True, default=DEFAULT_SOLVER)
    substeps: int = eqx.field(static=True, default=1)
    observer: AbstractObserver | None = None
    sensor: Sensor | None = None
    contact: Contact | None = None
    valve: AbstractValve = StaticValve()
    delay: int = eqx.field(static=True, default=0)

    def __check_init__(self):
        if self.observer is not None and self.sensor is None:
            raise ValueError("Scenario: an observer needs a sensor")
        if self.observer is not None and self.sensor.velocity != "true":
            raise ValueError("Scenario: under output feedback the observer estimates the velocity; "
                             "allowed: sensor.velocity = 'true'")
        if not 0 <= self.delay <= MAX_DELAY:
            raise ValueError(f"Scenario: delay = {self.delay}; allowed: an integer from 0 to {MAX_DELAY} sample periods")
        if self.n_steps < 1:
            raise ValueError(f"Scenario: n_steps = {self.n_steps}; allowed: at least 1 sample period")
        if self.substeps < 1:
            raise ValueError(f"Scenario: substeps = {self.substeps}; allowed: at least 1 solver step per period")

    @property
    def t_final(self):
        return self.n_steps * self.sim.ts


class Trajectory(NamedTuple):
    """Decimated samples: ``t`` [s], state ``x`` (x1, x2, x3), reference ``r`` [m] and
    ``u`` [A], the law's current held over the period that ends at ``t``; with an observer
    ``x_hat``, its estimate of ``x``; with adaptation ``theta``, the estimates; with a valve
    that has dynamics or a delay, ``i`` [A], the valve's current at ``t`` (the spool's, or
    with a static valve the delayed command applied over the period that ends at ``t``)."""

    t: jnp.ndarray
    x: jnp.ndarray
    r: jnp.ndarray
    u: jnp.ndarray
    x_hat: jnp.ndarray | None = None
    theta: jnp.ndarray | None = None
    i: jnp.ndarray | None = None


class _Layout(NamedTuple):
    """Where each part sits in the flat ODE state ``X = (x, z, c)``: the plant state
    (3), the observer's state (``nz``) and a continuous controller state (``nc``).
    One flat vector keeps the carry and the solver's stage arithmetic to one leaf."""

    nz: int
    nc: int
    unravel_c: object  # flat -> the controller's state pytree

    def split(self, X):
        x, z, c = X[:3], X[3:3 + self.nz], X[3 + self.nz:]
        return x, (z if self.nz else ()), (self.unravel_c(c) if self.nc else None)

    def law_state(self, X, cd):
        """The law's state: its continuous part in ``X``, or else the discrete ``cd``."""
        c = self.split(X)[2]
        return cd if c is None else c

    def thetas(self, scn: "Scenario", X, cd):
        """Every parameter estimate (the law's, then the observer's), or ``None``."""
        return _thetas(scn.controller, scn.observer, self.law_state(X, cd), self.split(X)[1])


def layout(scn: Scenario) -> _Layout:
    """Where the plant, observer and controller states sit in the flat ODE state."""
    nz = 0 if scn.observer is None else scn.observer.state_size
    if type(scn.controller).continuous:
        flat, unravel = ravel_pytree(scn.controller.init(scn.plant))
        return _Layout(nz, flat.size, unravel)
    return _Layout(nz, 0, None)


def _pack(x, z, c):
    parts = [x] + ([z] if len(z) else []) + ([ravel_pytree(c)[0]] if c is not None else [])
    return parts[0] if len(parts) == 1 else jnp.concatenate(parts)


class _Carry(NamedTuple):
    X: jnp.ndarray      # flat ODE state (x, z, c), see _Layout
    cd: object          # a discrete controller state (() for every law today)
    solver_state: object
    cause: jnp.ndarray  # int32 divergence code, metrics.ALIVE while the rollout lives
    iv: jnp.ndarray     # the valve spool's current [A] (metrics.valve_step)
    vs: object = None   # the valve's spool state (ehss_jax.valve), when it has dynamics
    ubuf: object = None  # the last ``delay`` commands [A], a ring indexed by k mod delay
    filt: object = None  # the differentiated velocity's filter state (ehss_jax.sensors)
    i_last: object = None  # the valve's current at the end of the last period [A]


def _thetas(ctrl, obs, c, z):
    parts = [a for a in (ctrl.thetas(c), None if obs is None else obs.thetas(z)) if a is not None]
    return jnp.concatenate(parts) if parts else None


def metric_names(scn: Scenario) -> tuple[str, ...]:
    """The metrics a rollout of this structure reports (``ehss simulate --json`` keys)."""
    names = _metrics.METRIC_NAMES
    if scn.observer is not None:
        names += _metrics.OBSERVER_METRIC_NAMES
    c0 = scn.controller.init(scn.plant)
    z0 = () if scn.observer is None else scn.observer.init(scn.x0[2], scn.plant)
    if _thetas(scn.controller, scn.observer, c0, z0) is not None:
        names += _metrics.ADAPTIVE_METRIC_NAMES
    return names


# ------------------------------------------------------------------ stages
# Each stage is a pure function of the scenario and a few arrays; ``rollout`` is
# their composition inside a scan over the sample periods.


def measure(scn: Scenario, k, x, filt):
    """What the sensors read at ``t_k`` (:mod:`ehss_jax.sensors`): ``(y, err, x_m, filt)``.

    ``y`` is the position measurement [m] and ``err`` its error, held over the period: under
    output feedback ``y - x3(t_k)`` (the observer sees ``x3(t) + err``), under state feedback
    ``x_m - x(t_k)`` (an adaptive law's continuous state sees ``x(t) + err``); ``x_m`` the
    measured state the law reads under state feedback (``None`` under output feedback), and
    ``filt`` the velocity filter's next state. Without a sensor the state is read exactly."""
    sensor = scn.sensor
    if sensor is None:
        return x[2], jnp.zeros(()), x, filt
    if scn.observer is not None:
        y, err = sensor.position(x[2], k)
        return y, err, None, filt
    xm, filt = sensor.state(x, k, scn.sim.ts, filt)
    return xm[2], xm - x, xm, filt


def control(scn: Scenario, lay: _Layout, t, y, xm, X, cd, rd):
    """The observer's and the law's discrete steps at ``t_k``; ``xm`` is the measured state
    under state feedback (:func:`measure`).

    Returns ``(u_cmd, u, x_hat, X, cd)``: the commanded and the saturated current [A] (the
    law's output, clipped to ``u_max`` before the valve), the state (estimate) the law used,
    and the ODE state with the observer's and the law's states as their steps left them."""
    x, z, c = lay.split(X)
    obs, ctrl, p = scn.observer, scn.controller, scn.plant
    xh = x if xm is None else xm
    if obs is not None:
        xh, z = obs.step(t, y, z, rd, p)
    u_cmd, state = ctrl.step(t, xh, lay.law_state(X, cd), rd, p)
    if c is None:
        cd = state
    else:
        c = state
    return u_cmd, saturate(u_cmd, p), xh, _pack(x, z, c), cd


def delay(scn: Scenario, k, u, ubuf):
    """``(u_applied, ubuf)``: the command that acts over period ``k``, the one computed
    ``delay`` periods before (0 before the first arrives), and the ring of the last
    ``delay`` commands with ``u`` in the slot it is read back from at ``k + delay``."""
    if scn.delay == 0:
        return u, ubuf
    j = k % scn.delay
    return ubuf[j], ubuf.at[j].set(u)


def integrate(scn: Scenario, lay: _Layout, solver, term, t, X, u, noise, solver_state, u_app=None, vs=None,
              vcoef=None):
    """Integrate ``X`` over ``[t, t + Ts]`` with the law's current ``u``, the valve's input
    ``u_app`` (``u`` delayed; ``u`` by default) and the measurement error held
    (``substeps`` solver steps), then project: ``|x1| <= Pd`` and each estimate into its
    box. The valve's state ``vs`` advances exactly over each substep (its transition
    ``vcoef``, computed here unless given) and the plant holds its mean current there
    (:mod:`ehss_jax.valve`). Returns ``(X, vs, solver_state)``."""
    h = scn.sim.ts / scn.substeps
    u_app = u if u_app is None else u_app
    vcoef = scn.valve.coefficients(h, scn.plant) if vcoef is None else vcoef

    def sub(i, carry):
        X, vs, solver_state = carry
        vs, i_mean = scn.valve.step(vs, u_app, vcoef)
        args = (u, noise, i_mean)
        if isinstance(solver, RK4):
            return solver.advance(term, t + i * h, h, X, args), vs, solver_state
        X, _, _, solver_state, _ = solver.step(term, t + i * h, t + (i + 1) * h, X, args, solver_state, True)
        return X, vs, solver_state

    if scn.substeps <= _UNROLL_SUBSTEPS:
        for i in range(scn.substeps):
            X, vs, solver_state = sub(i, (X, vs, solver_state))
    else:
        # Unrolled, 100 substeps of RK4 compile for minutes; a loop compiles one.
        X, vs, solver_state = jax.lax.fori_loop(0, scn.substeps, sub, (X, vs, solver_state))
    x, z, c = lay.split(X)
    x = project_pressure(x, scn.plant)
    if scn.observer is not None:
        z = scn.observer.project(z, scn.plant)
    if c is not None:
        c = scn.controller.project(c, scn.plant)
    return _pack(x, z, c), vs, solver_state


def guard(scn: Scenario, X_before, X_after, cause):
    """Divergence: a non-finite state (observer and estimates included) or
    ``|x3| > stroke``. The first cause is kept, and a diverged rollout is frozen at
    its last finite state, so nothing downstream sees a NaN."""
    new = jnp.where(~jnp.all(jnp.isfinite(X_after)), _metrics.NONFINITE,
                    jnp.where(jnp.abs(X_after[2]) > scn.plant.stroke, _metrics.STROKE, _metrics.ALIVE))
    cause = jnp.where(cause == _metrics.ALIVE, new, cause)
    return jnp.where(cause == _metrics.ALIVE, X_after, X_before), cause


def record(scn: Scenario, lay: _Layout, x, xh, rd, u_cmd, u, X, cd, live) -> _metrics.Sample:
    """The period's :class:`~ehss_jax.metrics.Sample`: error, current, saturation,
    pressure ratio, liveness, and the estimation errors and estimate magnitude where
    those exist."""
    p = scn.plant
    theta = lay.thetas(scn, X, cd)
    return _metrics.Sample(
        x[2] - rd[0], u, jnp.abs(u_cmd) > p.u_max, jnp.abs(x[0]) / p.Pd, live,
        None if scn.observer is None else x - xh, None if theta is None else jnp.max(jnp.abs(theta)))


def ode_term(scn: Scenario, lay: _Layout, dist):
    """The ``diffrax.ODETerm`` of the flat state: plant (4.1), observer and continuous law
    state, with ``(u, err, i)`` held over the substep as its ``args``: the law's current
    (what the observer and the adaptation read), the position measurement's error and the
    valve's current (what the plant reads)."""
    p, ctrl, obs, ref = scn.plant, scn.controller, scn.observer, scn.reference

    def vf(t, X, args):
        u, noise, i = args
        x, z, c = lay.split(X)
        dx = vector_field(t, x, i, dist(t), p, scn.contact)
        xh, dz = x, ()
        if obs is not None:
            dz, xh = obs.flow(t, z, x[2] + noise, u, x, p), obs.estimate(z)
        elif scn.sensor is not None:
            xh = x + noise  # a continuous law state reads the sensors too: their error, held
        dc = None if c is None else ctrl.flow(t, xh, c, derivatives(ref, t), u, p)
        return _pack(dx, dz, dc)

    return diffrax.ODETerm(vf)


def _block_sizes(n_steps: int, block: int):
    block = max(1, min(block, n_steps))
    return n_steps // block, block, n_steps % block


def rollout(scn: Scenario, save_every: int = 0, block: int = DEFAULT_BLOCK, unroll: int = 1):
    """Simulate one scenario. Returns ``Metrics`` (and a ``Trajectory`` every
    ``save_every`` periods when ``save_every > 0``).

    An outer scan runs over blocks of ``block`` periods (``save_every`` when a
    trajectory is kept), each an inner scan of the stages measure, control,
    integrate, guard and record that emits one sample row per period; the block's
    rows are then reduced into the metrics at once. ``jax.checkpoint`` on each block
    keeps reverse-mode memory at one carry per block, not per period.
    """
    p, ctrl, obs, ref = scn.plant, scn.controller, scn.observer, scn.reference
    lay = layout(scn)
    ts = scn.sim.ts
    t_final = scn.n_steps * ts
    t_ss = (1.0 - scn.sim.ss_fraction) * t_final
    band = scn.sim.settle_band
    valve_a = jnp.exp(-2.0 * jnp.pi * p.valve_bandwidth * ts)  # the valve lag per period, once per rollout
    # The spool's exact transition over a substep, once per rollout: a loop invariant.
    vcoef = scn.valve.coefficients(ts / scn.substeps, p)
    solver = get_solver(scn.solver)
    term = ode_term(scn, lay, scn.disturbance.realize())

    spool = scn.valve.state_size > 0

    def period(c: _Carry, k):
        t = k * ts
        rd = derivatives(ref, t)
        x = c.X[:3]
        y, noise, xm, filt = measure(scn, k, x, c.filt)
        u_cmd, u, xh, X, cd = control(scn, lay, t, y, xm, c.X, c.cd, rd)
        u_app, ubuf = delay(scn, k, u, c.ubuf)
        Xn, vs, sstate = integrate(scn, lay, solver, term, t, X, u, noise, c.solver_state, u_app, c.vs, vcoef)
        Xn, cause = guard(scn, X, Xn, c.cause)
        live = c.cause == _metrics.ALIVE
        row = record(scn, lay, x, xh, rd, u_cmd, u, X, cd, live)
        if spool:
            # A diverged rollout's spool stays where it was, as its plant state does.
            vs = jnp.where(cause == _metrics.ALIVE, vs, c.vs)
            i_last = scn.valve.current(vs)
            iv, dv = c.iv, jnp.where(live, jnp.abs(i_last - c.i_last), 0.0)
        else:
            i_last = None if c.i_last is None else u_app
            iv, dv = _metrics.valve_step(c.iv, u, row.live, k, valve_a)
        return _Carry(Xn, cd, sstate, cause, iv, vs, ubuf, filt, i_last), row._replace(dv=dv)

    def run(c, acc, k0, n):
        ks = k0 + jnp.arange(n, dtype=jnp.int64)
        c, rows = jax.lax.scan(period, c, ks, unroll=min(unroll, n))
        return c, _metrics.reduce_block(acc, rows, k0, ts, t_ss, band)

    x0 = scn.x0
    z0 = () if obs is None else obs.init(x0[2], p)
    c0 = ctrl.init(p)
    X0 = _pack(x0, z0, c0 if lay.nc else None)
    hardware = spool or scn.delay > 0
    carry = _Carry(X0, () if lay.nc else c0, solver.init(term, 0.0, ts / scn.substeps, X0, (jnp.zeros(()),) * 3),
                   jnp.asarray(_metrics.ALIVE, jnp.int32), jnp.zeros(()),
                   scn.valve.init() if spool else None, jnp.zeros(scn.delay) if scn.delay else None,
                   None if scn.sensor is None or obs is not None else scn.sensor.init(),
                   jnp.zeros(()) if hardware else None)
    acc = _metrics.init(observer=obs is not None, adaptive=_thetas(ctrl, obs, c0, z0) is not None)
    n_out, blk, rem = _block_sizes(scn.n_steps, save_every if save_every > 0 else block)

    def sample(c, acc, k):
        t = k * ts
        x, z, _ = lay.split(c.X)
        return Trajectory(t, x, ref(t), acc.u_prev, None if obs is None else obs.estimate(z), lay.thetas(scn, c.X, c.cd),
                          c.i_last)

    @jax.checkpoint
    def outer(ca, k0):
        c, acc = run(*ca, k0, blk)
        return (c, acc), (sample(c, acc, k0 + blk) if save_every > 0 else None)

    first = sample(carry, acc, jnp.zeros((), jnp.int64))
    (carry, acc), traj = jax.lax.scan(outer, (carry, acc), jnp.arange(n_out, dtype=jnp.int64) * blk)
    if rem:
        carry, acc = run(carry, acc, jnp.asarray(n_out * blk, jnp.int64), rem)
    m = _metrics.finalize(acc, carry.cause, ts, t_final, lay.thetas(scn, carry.X, carry.cd))
    if save_every <= 0:
        return m
    traj = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), first, traj)
    return m, traj


def canonical(tree):
    """Float leaves as strong float64, so that a weakly-typed value (``jnp.full(4, 30.0)``)
    does not change the compiled signature and force a retrace."""

    def fix(x):
        if eqx.is_array(x) and jnp.issubdtype(x.dtype, jnp.floating) and x.weak_type:
            return jnp.asarray(x, jnp.float64)
        return x

    return jax.tree.map(fix, tree)


def leaf_keys(scn: Scenario) -> Scenario:
    """The same pytree with each numeric leaf replaced by its key (``"plant.dkl"``,
    ``"controller.lam_max"``, ``"disturbance.key"``, ``"x0"``)."""

    def key(path, _):
        return ".".join(str(getattr(p, "name", p)) for p in path[:2])

    return jax.tree_util.tree_map_with_path(key, scn)


def _varies(a) -> bool:
    if isinstance(a, jax.core.Tracer):
        return True
    a = np.asarray(a)
    return a.ndim > 0 and a.shape[0] > 1 and not bool(np.all(a == a[:1]))


class SplitBatch(eqx.Module):
    """A batch as :func:`split_batch` leaves it: ``per`` holds the leaves that differ across
    the rollouts (leading axis; ``None`` elsewhere), ``shared`` those every rollout shares
    (one value, no batch axis; ``None`` elsewhere)."""

    per: Scenario
    shared: Scenario

    @property
    def size(self) -> int:
        return jax.tree.leaves(self.per)[0].shape[0]

    def whole(self) -> Scenario:
        """One :class:`Scenario` whose leaves are per-rollout arrays or shared values."""
        return eqx.combine(self.per, self.shared)

    def map(self, fn):
        """``fn`` (of one :class:`Scenario`) vmapped over the rollouts."""
        return jax.vmap(lambda s: fn(eqx.combine(s, self.shared)))(self.per)


def split_batch(scenarios: Scenario, batched=()) -> SplitBatch:
    """The batch split into the leaves that differ across its rollouts and those every
    rollout shares (:class:`SplitBatch`).

    A shared leaf is a scalar in the compiled loop, so the algebra on it (``4 B / Vt``, ...)
    is done once per period, not once per rollout and period: a batch of 512 whose plant
    constants were per-rollout copies ran at 0.4x the speed of the same batch with them
    shared (benchmarks/throughput.py). The split is part of the compiled program's structure:
    the keys in ``batched`` are per-rollout whatever their values (a sweep names its swept
    keys, so that every chunk compiles one program). Traced leaves (under ``jit``) are
    per-rollout. At least one leaf stays per-rollout, so that the batch keeps its size."""
    if isinstance(scenarios, SplitBatch):
        return scenarios
    batched = set(batched)
    mask = jax.tree.map(lambda a, k: k in batched or _varies(a), scenarios, leaf_keys(scenarios))
    if not any(jax.tree.leaves(mask)):
        mask = eqx.tree_at(lambda s: s.sim.ts, mask, True)
    per, shared = eqx.partition(scenarios, mask)
    return SplitBatch(per, jax.tree.map(lambda a: jnp.asarray(np.asarray(a)[0]), shared))


@eqx.filter_jit
def _batch(b: SplitBatch, save_every, block, unroll):
    note_compile()  # at trace time only
    return b.map(lambda s: rollout(s, save_every, block, unroll))


@eqx.filter_jit
def _single(scn, save_every, block, unroll):
    note_compile()
    return rollout(scn, save_every, block, unroll)


def simulate_batch(scenarios: Scenario | SplitBatch, save_every: int = 0, block: int = DEFAULT_BLOCK,
                   unroll: int = 1, warn: bool = True, scenario: str | None = None):
    """Batch API: a :class:`Scenario` whose leaves carry a leading batch axis in,
    batched ``Metrics`` (and ``Trajectory``) out. One compiled program per
    structure and per split into shared and per-rollout leaves (:func:`split_batch`, done
    here unless ``scenarios`` is split already); shard the per-rollout leaves over
    devices and the computation follows.

    With ``warn`` the CLI's checks (:mod:`ehss_jax.checks`) are raised as ``EhssWarning``:
    misleading settings before the run, stuck equilibria after it; ``scenario`` (the registry
    name the batch was built from) lets a warning quote that scenario's measured tables."""
    b = split_batch(canonical(scenarios))
    return _checked(lambda: _batch(b, save_every, block, unroll), b.whole(), save_every, warn, scenario)


def simulate(scn: Scenario, save_every: int = 0, block: int = DEFAULT_BLOCK, unroll: int = 1, warn: bool = True,
             scenario: str | None = None):
    """One rollout, compiled: ``Metrics`` (and ``Trajectory`` if ``save_every > 0``); ``warn``
    and ``scenario`` as in :func:`simulate_batch`."""
    scn = canonical(scn)
    return _checked(lambda: _single(scn, save_every, block, unroll), scn, save_every, warn, scenario)


def _checked(run, scn, save_every, warn, scenario=None):
    """``run()``, with the checks of ``scn`` around it when ``warn``; a process crowded with
    compiled programs frees them after (``ehss_jax._memory.free_after_compiles``)."""
    from . import checks

    if warn:
        checks.warn(checks.numerical_warnings(scn, scenario))
    out = run()
    free_after_compiles(out)
    if warn:
        m = out[0] if save_every > 0 else out
        checks.warn(checks.result_warnings(m.as_dict(), checks.reference_amplitude(scn))
                    + checks.saturation_warnings(m.as_dict()))
    return out


def stack(scenarios) -> Scenario:
    """Stack scenarios of one structure into a batch (leading axis)."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *scenarios)


def broadcast(scn: Scenario, n: int) -> Scenario:
    """A batch of ``n`` copies of ``scn``, ready for :func:`eqx.tree_at` per-rollout values."""
    return jax.tree.map(lambda a: jnp.broadcast_to(a, (n,) + jnp.shape(a)), scn)
