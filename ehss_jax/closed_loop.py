"""Sampled-data closed loop (MODEL.md section 6) and the batch API.

At ``t_k = k Ts`` the controller reads the state and returns ``u_k``, held
(zero-order hold) while a diffrax solver integrates the plant over
``[t_k, t_k + Ts]``. A ``lax.scan`` runs over the periods; metrics accumulate
in its carry, and a decimated trajectory is kept only when asked for.

Output feedback (thesis chapters 5, 6): with an ``observer`` the controller runs on
its estimate; the observer sees only ``y = x3 + n_k`` (``sensor``), and its state is
integrated together with the plant (and with any continuous controller state, the
adaptive laws' estimates) as one ODE ``(x, z, c)`` over each interval.

Compiled structure: the controller, reference, disturbance and observer *types*,
whether a contact model is present, the solver, ``n_steps``, ``substeps`` and
``save_every``. Everything else is a
numeric leaf, so a batch of :class:`Scenario` with stacked leaves is one
compiled, vmapped call, and new values never recompile.
"""

from __future__ import annotations

from typing import NamedTuple

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp

from . import metrics as _metrics
from .controllers import AbstractController
from .disturbances import AbstractDisturbance
from .observers import AbstractObserver, Sensor
from .plant import Contact, PlantParams, _f, project_pressure, saturate, vector_field
from .references import AbstractReference, derivatives
from .solvers import DEFAULT_SOLVER, get_solver


class SimParams(eqx.Module):
    """Numeric simulation settings: sample period ``ts`` [s], steady-state window
    fraction ``ss_fraction`` (last 30 % by default) and settling band [m]."""

    ts: jnp.ndarray = eqx.field(converter=_f, default=1e-5)
    ss_fraction: jnp.ndarray = eqx.field(converter=_f, default=0.3)
    settle_band: jnp.ndarray = eqx.field(converter=_f, default=1e-3)


class Scenario(eqx.Module):
    """Everything one rollout needs. ``t_final = n_steps * sim.ts``.

    ``observer`` (``None``: state feedback) and ``sensor`` go together; ``contact``
    (``None``: the linear load of (4.1)) is the case-2 ground contact.
    """

    plant: PlantParams
    controller: AbstractController
    reference: AbstractReference
    disturbance: AbstractDisturbance
    sim: SimParams
    x0: jnp.ndarray = eqx.field(converter=_f, default=(0.0, 0.0, 0.0))
    n_steps: int = eqx.field(static=True, default=1_000_000)
    solver: str = eqx.field(static=True, default=DEFAULT_SOLVER)
    substeps: int = eqx.field(static=True, default=1)
    observer: AbstractObserver | None = None
    sensor: Sensor | None = None
    contact: Contact | None = None

    @property
    def t_final(self):
        return self.n_steps * self.sim.ts


class Trajectory(NamedTuple):
    """Decimated samples: ``t`` [s], state ``x`` (x1, x2, x3), reference ``r`` [m] and
    ``u`` [A], the current held over the period that ends at ``t``; with an observer
    ``x_hat``, its estimate of ``x``; with adaptation ``theta``, the estimates."""

    t: jnp.ndarray
    x: jnp.ndarray
    r: jnp.ndarray
    u: jnp.ndarray
    x_hat: jnp.ndarray | None = None
    theta: jnp.ndarray | None = None


class _Carry(NamedTuple):
    k: jnp.ndarray
    x: jnp.ndarray
    z: object      # observer state, () without one
    ctrl: object
    solver_state: object
    acc: _metrics.Accumulator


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


# Incremented each time the rollout is traced; tests read it to prove that a
# second call with new values does not recompile.
TRACE_COUNT = 0


def _block_sizes(n_steps: int, block: int):
    block = max(1, min(block, n_steps))
    return n_steps // block, block, n_steps % block


def rollout(scn: Scenario, save_every: int = 0, block: int = 1000, unroll: int = 1):
    """Simulate one scenario. Returns ``Metrics`` (and a ``Trajectory`` every
    ``save_every`` periods when ``save_every > 0``).

    The scan is nested in blocks of ``block`` periods with ``jax.checkpoint`` on
    each block, so reverse-mode gradients store one carry per block, not per period.
    """
    global TRACE_COUNT
    TRACE_COUNT += 1
    p = scn.plant
    ctrl = scn.controller
    obs = scn.observer
    ref = scn.reference
    dist = scn.disturbance.realize()
    contact = scn.contact
    cont = type(ctrl).continuous
    ts = scn.sim.ts
    t_final = scn.n_steps * ts
    t_ss = (1.0 - scn.sim.ss_fraction) * t_final
    band = scn.sim.settle_band
    solver = get_solver(scn.solver)
    h = ts / scn.substeps

    # The ODE state holds only the parts that exist: exactly ``x`` in state feedback,
    # so chapter 4 compiles to the program it always did.
    def pack(x, z, c):
        X = {"x": x}
        if obs is not None:
            X["z"] = z
        if cont:
            X["c"] = c
        return X

    def vf(t, X, args):
        u, noise = args
        x = X["x"]
        dX = {"x": vector_field(t, x, u, dist(t), p, contact)}
        xh = x
        if obs is not None:
            dX["z"], xh = obs.flow(t, X["z"], x[2] + noise, u, x, p), obs.estimate(X["z"])
        if cont:
            dX["c"] = ctrl.flow(t, xh, X["c"], derivatives(ref, t), u, p)
        return dX

    term = diffrax.ODETerm(vf)

    def step(c: _Carry, _):
        t = c.k * ts
        rd = derivatives(ref, t)
        if obs is None:
            noise, xh, z = jnp.zeros(()), c.x, c.z
        else:
            noise = scn.sensor.noise(c.k)
            xh, z = obs.step(t, c.x[2] + noise, c.z, rd, p)
        u_cmd, ctrl_state = ctrl.step(t, xh, c.ctrl, rd, p)
        u = saturate(u_cmd, p)
        X, sstate = pack(c.x, z, ctrl_state), c.solver_state
        for i in range(scn.substeps):
            X, _, _, sstate, _ = solver.step(term, t + i * h, t + (i + 1) * h, X, (u, noise), sstate, True)
        xn = project_pressure(X["x"], p)
        zn = obs.project(X["z"], p) if obs is not None else z
        cn = ctrl.project(X["c"], p) if cont else ctrl_state
        acc = _metrics.update(
            c.acc, t, ts, c.x[2] - rd[0], u, jnp.abs(u_cmd) > p.u_max,
            jnp.abs(c.x[0]) / p.Pd, t_ss, band,
            est_err=None if obs is None else c.x - xh,
            theta=_thetas(ctrl, obs, ctrl_state, z),
        )
        new = (xn, zn, cn)
        bad = ~jnp.all(jnp.stack([jnp.all(jnp.isfinite(a)) for a in jax.tree.leaves(new)]))
        bad = bad | (jnp.abs(xn[2]) > p.stroke)
        acc = _metrics.mark_diverged(acc, bad, t + ts)
        # A diverged rollout is frozen at its last finite state, so nothing downstream sees NaN.
        xn, zn, cn = jax.tree.map(lambda a, b: jnp.where(acc.diverged, a, b), (c.x, z, ctrl_state), new)
        return _Carry(c.k + 1, xn, zn, cn, sstate, acc), None

    def run(c, n):
        if n == 0:
            return c
        return jax.lax.scan(step, c, None, length=n, unroll=min(unroll, n))[0]

    x0 = scn.x0
    z0 = () if obs is None else obs.init(x0[2], p)
    c0 = ctrl.init(p)
    carry = _Carry(
        jnp.zeros((), jnp.int64), x0, z0, c0,
        solver.init(term, 0.0, h, pack(x0, z0, c0), (jnp.zeros(()), jnp.zeros(()))),
        _metrics.init(observer=obs is not None, adaptive=_thetas(ctrl, obs, c0, z0) is not None),
    )
    if save_every > 0:
        n_out, blk, rem = _block_sizes(scn.n_steps, save_every)
    else:
        n_out, blk, rem = _block_sizes(scn.n_steps, block)

    def sample(c):
        t = c.k * ts
        xh = None if obs is None else obs.estimate(c.z)
        return Trajectory(t, c.x, ref(t), c.acc.u_prev, xh, _thetas(ctrl, obs, c.ctrl, c.z))

    @jax.checkpoint
    def outer(c, _):
        c = run(c, blk)
        if save_every <= 0:
            return c, None
        return c, sample(c)

    first = sample(carry)
    carry, traj = jax.lax.scan(outer, carry, None, length=n_out)
    carry = run(carry, rem)
    m = _metrics.finalize(carry.acc, ts, t_final, _thetas(ctrl, obs, carry.ctrl, carry.z))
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


@eqx.filter_jit
def _batch(scenarios, save_every, block, unroll):
    return jax.vmap(lambda s: rollout(s, save_every, block, unroll))(scenarios)


@eqx.filter_jit
def _single(scn, save_every, block, unroll):
    return rollout(scn, save_every, block, unroll)


def simulate_batch(scenarios: Scenario, save_every: int = 0, block: int = 1000, unroll: int = 1):
    """Batch API: a :class:`Scenario` whose leaves carry a leading batch axis in,
    batched ``Metrics`` (and ``Trajectory``) out. One compiled program per
    structure; shard the leaves over devices and the computation follows."""
    return _batch(canonical(scenarios), save_every, block, unroll)


def simulate(scn: Scenario, save_every: int = 0, block: int = 1000, unroll: int = 1):
    """One rollout, compiled: ``Metrics`` (and ``Trajectory`` if ``save_every > 0``)."""
    return _single(canonical(scn), save_every, block, unroll)


def stack(scenarios) -> Scenario:
    """Stack scenarios of one structure into a batch (leading axis)."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *scenarios)


def broadcast(scn: Scenario, n: int) -> Scenario:
    """A batch of ``n`` copies of ``scn``, ready for :func:`eqx.tree_at` per-rollout values."""
    return jax.tree.map(lambda a: jnp.broadcast_to(a, (n,) + jnp.shape(a)), scn)
