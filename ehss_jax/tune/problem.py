"""The tuning problem: fixed draws, the normalised parameter box, and the compiled
objective, its gradient and its many-candidate evaluation.

The optimiser works in ``u in [0, 1]^P``: ``z = z_lo + u (z_hi - z_lo)`` with
``z = log(value)`` on a log scale and ``z = value`` on a linear one. A learning
rate is then a fraction of the box for every gain alike (``W`` spans 1e6-1e8,
``eps1`` 0.1-10), and the projection onto the bounds is a clip of ``u``.

The training draws are fixed (sample average approximation) and shared by every
step; the held-out draws come from another stream of the same seed. Both batches
are padded to a multiple of the device count; padding rollouts carry
``real = False`` and count nowhere.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .. import gradients
from .. import runspec as R
from ..closed_loop import Scenario, rollout
from ..metrics import failure_values
from ..scenarios import getter
from . import objective as O
from .config import TRAIN, TuneConfig


class Box:
    """The map between the normalised box ``u`` and parameter values."""

    def __init__(self, cfg: TuneConfig):
        self.log = np.array([p.scale == "log" for p in cfg.params])
        lo = np.array([p.low for p in cfg.params], float)
        hi = np.array([p.high for p in cfg.params], float)
        self.z_lo = np.where(self.log, np.log(lo), lo)
        self.z_hi = np.where(self.log, np.log(hi), hi)
        self.lo, self.hi = lo, hi

    def encode(self, values):
        v = np.asarray(values, float)
        z = np.where(self.log, np.log(np.where(self.log, v, 1.0)), v)
        return np.clip((z - self.z_lo) / (self.z_hi - self.z_lo), 0.0, 1.0)

    def decode(self, u, xp=jnp):
        """Values of ``u``; ``xp=np`` on the host. The host values are the ones reported,
        written to ``gains.toml`` and evaluated: under the pure sign a last-bit change of a
        gain changes a rollout's metrics in the third digit."""
        z = self.z_lo + u * (self.z_hi - self.z_lo)
        # exp of a linear entry is never used: 0 there, so a linear gain of 1e7 does not overflow it.
        v = xp.where(self.log, xp.exp(xp.where(self.log, z, 0.0)), z)
        # exp(log(x)) need not be x to the last bit: keep the bounds exact.
        return xp.clip(v, self.lo, self.hi)


def draws(cfg: TuneConfig, stream: str, n: int) -> dict[str, np.ndarray]:
    """The ``n`` draws of a stream (:data:`TRAIN` or :data:`TEST`), checked like a sweep's."""
    d = R.draw(cfg.sample, cfg.seed, n, stream)
    R.check_draws(cfg.fixed, d)
    return d


class Problem:
    """Batches and compiled functions of one tuning config on the given devices."""

    def __init__(self, cfg: TuneConfig, devices: list):
        self.cfg = cfg
        self.box = Box(cfg)
        self.place = R.Devices(devices)
        self.devices = self.place.devices
        self.sharding = self.place.sharding
        # The gains and the optimiser state live on every device. Placed so from the start:
        # an uncommitted first u would compile the step a second time for the sharded ones.
        self.replicated = self.place.replicated
        self.mode = gradients.resolve_mode(cfg.gradient, len(cfg.params))
        self.terms = cfg.objective
        # The constraints' structure; their limits are arguments, so every limit of a front
        # runs in the same compiled programs.
        self.cons = cfg.constraints
        self._batches = {}
        self._host = {}

    def put(self, tree, sharding):
        """Place host values; under ``jax.distributed`` each process holds the same values (the
        draws are deterministic) and contributes the shards its devices own."""
        return self.place.put(tree, sharding)

    def width(self, n: int) -> int:
        return self.place.width(n)

    def _key(self, stream: str, horizon: float | None, n: int | None = None) -> tuple:
        return stream, round(self.cfg.t_final() if horizon is None else horizon, 12), n

    def batch(self, stream: str, horizon: float | None = None, n: int | None = None):
        """``(scenario batch, real mask, draws)`` for the train or test draws at a horizon [s];
        with ``n``, the first ``n`` of the stream's draws (a screen of the training draws)."""
        cfg = self.cfg
        key = self._key(stream, horizon, n)
        horizon = cfg.t_final() if horizon is None else horizon
        if key in self._batches:
            return self._batches[key]
        full = cfg.n_train if stream == TRAIN else cfg.n_test
        d = draws(cfg, stream, full)
        if n is not None and n < full:
            d = {k: v[:n] for k, v in d.items()}
        n = full if n is None else min(n, full)
        w = self.width(n)
        b = R.make_batch(cfg.scenario, cfg.fixed, {"sim.t_final": horizon, "controller.kind": cfg.controller}, d,
                         np.arange(n), w, list(d), extra={p.key: p.init for p in cfg.params})
        # The tuned gains and boundary layers are set per rollout (reverse mode differentiates
        # a per-rollout copy), so they are per-rollout leaves whatever their values.
        b = R.split(b, list(d) + list(cfg.keys) + list(cfg.phi_train))
        real = np.arange(w) < n
        self._host[key] = b
        out = (self.place.put_batch(b), self.put(jnp.asarray(real), self.sharding), d)
        self._batches[key] = out
        return out

    def host_batch(self, stream: str, horizon: float | None = None) -> Scenario:
        """The batch of :meth:`batch` on the host, whole: its values for every process to read."""
        self.batch(stream, horizon)
        return self._host[self._key(stream, horizon)].whole()

    # ------------------------------------------------------------ pure pieces

    def _apply(self, batch, V, phis):
        """Set the tuned values ``V`` (``(P,)`` or one row per rollout) and boundary layers
        in the batch's per-rollout leaves."""
        per, w = batch.per, batch.size
        for i, key in enumerate(self.cfg.keys):
            per = eqx.tree_at(getter(key), per, jnp.broadcast_to(V[..., i], (w,)))
        for key, phi in (phis or {}).items():
            per = eqx.tree_at(getter(key), per, jnp.broadcast_to(phi, (w,)))
        return type(batch)(per, batch.shared)

    def metrics(self, V, batch, phis=None):
        return self._apply(batch, V, phis).map(rollout)

    def default_limits(self):
        """The config's own limits ``(K,)``."""
        return jnp.asarray(self.cfg.limits, jnp.float64).reshape(len(self.cons))

    def _J(self, X, diverged, real, limits, X_fail):
        limits = self.default_limits() if limits is None else limits
        return O.from_values(self.terms, X, diverged, real, self.cons, limits, self.cfg.penalty, X_fail)

    @staticmethod
    def failure_rows(batch, rows):
        """What each rollout of ``batch`` scores in ``rows``' metrics if it diverges
        (:func:`ehss_jax.metrics.failure_values`), ``(T + K, n)``; the gains do not enter."""
        def one(s):
            f = failure_values(s)
            return jnp.stack([jnp.asarray(f[t.metric], jnp.float64) for t in rows])

        return batch.map(one).T

    def value_and_grad(self, u, batch, real, phis, limits=None) -> "GradEval":
        """The surrogate's objective and gradient at ``u`` (:class:`GradEval`).

        By the chain rule ``dJ/du = sum_i c_i``, with ``c_i = (dJ/dX_i)(dX_i/du)`` the
        contribution of rollout ``i`` (``X_i``: its terms' metrics). A rollout whose
        contribution is not finite (diverged, or a tangent that blew up in a loop too
        sharp for the sample period) is left out of the sum, never multiplied by zero:
        ``0 * inf`` is NaN. Forward mode gets ``dX_i/du`` from one tangent per gain;
        reverse mode differentiates with respect to a per-rollout copy of the gains,
        whose gradient rows are the ``c_i``."""
        rows = list(self.terms) + list(self.cons)
        X_fail = self.failure_rows(batch, rows)
        if self.mode == "forward":
            def X_of(u_):
                m = self.metrics(self.box.decode(u_), batch, phis)
                return O.term_values(m, rows), m.diverged

            basis = jnp.eye(u.shape[0], dtype=u.dtype)
            X, dX, diverged = jax.vmap(lambda e: jax.jvp(X_of, (u,), (e,), has_aux=True),
                                       out_axes=(None, 0, None))(basis)

            def J_of_X(X_):
                J, vals, valid = self._J(X_, diverged, real, limits, X_fail)
                return J, (vals, valid)

            (J, (vals, valid)), dJdX = jax.value_and_grad(J_of_X, has_aux=True)(X)
            C = jnp.einsum("tn,ptn->np", dJdX, dX)
        else:
            v, dv_du = jax.jvp(self.box.decode, (u,), (jnp.ones_like(u),))  # decode is diagonal

            def J_of_rows(V):
                m = self.metrics(V, batch, phis)
                J, vals, valid = self._J(O.term_values(m, rows), m.diverged, real, limits, X_fail)
                return J, (vals, valid)

            (J, (vals, valid)), gV = jax.value_and_grad(J_of_rows, has_aux=True)(
                jnp.broadcast_to(v, (real.shape[0], v.shape[0])))
            C = gV * dv_du
        finite = valid & jnp.all(jnp.isfinite(C), axis=1)
        # A tangent that grew exponentially (the sampled loop's sensitivity, not the
        # objective's slope) shows as a contribution orders of magnitude above the rest:
        # left out, and counted, like a non-finite one.
        norms = jnp.sqrt(jnp.sum(jnp.where(finite[:, None], C, 0.0) ** 2, axis=1))  # 0 where not finite
        # Judged against the median of the nonzero contributions: a max or quantile term puts
        # its gradient on one draw (or a few), so the median of all of them is 0 and would drop
        # the very draw that carries the gradient. None nonzero: the scale is inf, none dropped.
        used = finite & (norms <= self.cfg.grad_outlier * O.quantile(norms, finite & (norms > 0), 0.5))
        Cu = jnp.where(used[:, None], C, 0.0)
        g = jnp.sum(Cu, axis=0)
        # No valid rollout or no finite contribution: no gradient, and the step is skipped.
        g = jnp.where(jnp.isfinite(J) & jnp.any(used), g, jnp.nan)
        # A valid rollout's norm, inf where its contribution was not finite; these per-rollout
        # rows are gathered onto every device, for the host to read whole in every process.
        per_draw = jnp.where(valid, jnp.where(finite, norms, jnp.inf), jnp.nan)
        Cu, per_draw = jax.lax.with_sharding_constraint((Cu, per_draw), self.replicated)
        return GradEval(J, vals, jnp.sum(valid), g, jnp.sum(used), gradient_snr(C, used), Cu, per_draw)

    def objective_many(self, V, batch, real, phis=None, limits=None):
        """``J`` of each candidate row of values ``V`` (``(C, P)``), penalised at its row of
        ``limits`` (``(C, K)``), with its per-rollout ``Metrics``."""
        rows = list(self.terms) + list(self.cons)
        X_fail = self.failure_rows(batch, rows)

        def one(v, lim):
            m = self.metrics(v, batch, phis)
            return self._J(O.term_values(m, rows), m.diverged, real, lim, X_fail)[0], m

        lims = jnp.broadcast_to(self.default_limits(), (V.shape[0], len(self.cons))) if limits is None else limits
        J, m = jax.vmap(one)(V, lims)
        # Per-rollout metrics gathered onto every device: the host reads them whole,
        # in every process of a distributed run.
        return J, jax.lax.with_sharding_constraint(m, self.replicated)


def gradient_snr(C, used):
    """How far the training draws agree on the gradient: ``|mean c| / se(mean c)`` over the
    per-rollout contributions ``c_i`` (rows of ``C``) that were used, with the standard error
    ``sqrt(trace Cov(c) / n)``.

    The training draws are fixed, so the gradient itself is exact; this says whether it would
    survive other draws (TUNING.md 1, after Metz et al. 2021). Well above 1: the draws pull the
    same way. Near or below 1: a few draws set the direction (a ``max`` term gives about 1 by
    construction: one draw carries the whole gradient). NaN with fewer than two rollouts."""
    n = jnp.sum(used)
    mean = jnp.sum(jnp.where(used[:, None], C, 0.0), axis=0) / jnp.maximum(n, 1)
    var = jnp.sum(jnp.where(used[:, None], (C - mean) ** 2, 0.0), axis=0) / jnp.maximum(n - 1, 1)
    se = jnp.sqrt(jnp.sum(var) / jnp.maximum(n, 1))
    snr = jnp.sqrt(jnp.sum(mean**2)) / se
    return jnp.where(n >= 2, snr, jnp.nan)


class GradEval(eqx.Module):
    """One surrogate gradient evaluation on a batch: the (penalised) objective ``J``, the
    reductions of its terms and then of its constraints, the valid rollouts' count, ``g = dJ/du`` (NaN when no rollout gave a finite
    contribution), the count of rollouts the gradient used, its SNR across them
    (:func:`gradient_snr`), the used per-rollout contributions ``C`` (``(n, P)``, zero rows
    for the rest) and every valid rollout's contribution norm (inf when not finite, NaN
    when the rollout is not valid)."""

    J: jax.Array
    vals: jax.Array
    n_valid: jax.Array
    g: jax.Array
    n_used: jax.Array
    snr: jax.Array
    C: jax.Array
    norms: jax.Array


def make_grad_fn(problem: Problem):
    """``(u, batch, real, phis, limits) -> GradEval``, compiled once per batch shape."""
    return eqx.filter_jit(problem.value_and_grad)


def make_objective_many(problem: Problem):
    return eqx.filter_jit(problem.objective_many)
