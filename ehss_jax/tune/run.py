"""Run a tuning config: the configured method on the law as deployed, checks, a
gradient-free baseline at the same cost in forward-pass equivalents, held-out
evaluation, outputs.

Phases, in order:

1. the cost of a gradient rollout in forward rollouts, measured (unless pinned), and
   the gradient's growth with the horizon at the initial gains (``chaos``);
2. the method (:mod:`~ehss_jax.tune.methods`): for the descents, line-searched steps,
   each on the fixed training draws with the step's boundary layers ``phi_train`` and
   horizon; every ``checkpoint_every`` steps the state goes to ``checkpoint.npz``
   (atomically); central finite differences of the surrogate at the first and the
   last point;
3. the baseline (CMA-ES from evosax, or random search) on the deployed law, with the
   budget, or what the method spent;
4. the held-out draws: initial, tuned, last and baseline gains, the law as deployed.

Every phase but the cost measurement is deterministic, and a checkpoint keeps the
measured cost, so ``--resume`` reaches the gains of an uninterrupted run.
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from .. import records as V
from .. import runspec as R
from .._io import atomic_write_bytes
from .._memory import free_if_crowded
from ..errors import ConfigError
from ..runspec import paired, scores, test_hook, wins
from ..scenarios import getter
from . import objective as O
from .config import TEST, TRAIN, TuneConfig
from .methods import STEP_CAP, GradientState, fpe, norm
from .portfolio import METHODS
from .problem import Problem, make_grad_fn, make_objective_many

CHECKPOINT = "checkpoint.npz"


def build_optimizer(cfg: TuneConfig, steps: int | None = None):
    """The descent's optax transform over ``steps`` steps (default ``cfg.steps``)."""
    import optax

    steps = steps or cfg.steps
    lr = (optax.cosine_decay_schedule(cfg.learning_rate, steps) if cfg.schedule == "cosine"
          else cfg.learning_rate)
    if cfg.optimizer == "trust_region":
        from .trust_region import trust_region

        # Not a gradient transform: the descent steps through the model (methods.py); this is
        # its state, the initial radius the learning rate's fraction of the box.
        return trust_region(cfg.learning_rate)
    if cfg.optimizer == "bfgs":
        from .quasi_newton import bfgs

        # Clipping the gradient would falsify the secant pairs; the step is capped instead.
        inner = bfgs(cfg.learning_rate)
    else:
        inner = optax.chain(optax.clip_by_global_norm(cfg.clip), getattr(optax, cfg.optimizer)(lr))
    # The line search follows only trusted gradients; this guard keeps the moments clean
    # should a non-finite one ever reach the optimiser.
    return optax.apply_if_finite(inner, max_consecutive_errors=steps + 1)


# ------------------------------------------------------------------ checkpoints

def _save_checkpoint(out: str, cfg: TuneConfig, state: GradientState, fpe_per_grad: float,
                     cost_probe: dict | None = None) -> None:
    leaves = jax.tree.leaves(state.opt_state)
    arrays = {"u": np.asarray(state.u)}
    arrays.update({f"opt_{i}": np.asarray(x) for i, x in enumerate(leaves)})
    meta = {**state.meta(), "fingerprint": cfg.fingerprint(), "code": R.code_version(),
            "fpe_per_grad": fpe_per_grad, "cost_probe": cost_probe}
    # Python's JSON writes inf and NaN as Infinity and NaN and reads them back exactly; the
    # outputs' null (``dumps``) would lose a non-finite gradient check and break the resume.
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(os.path.join(out, CHECKPOINT), buf.getvalue())


PROBE_KEYS = ("forward_s", "gradient_s", "ratio", "rollouts", "grad_rollouts")  # the cost measurement's record


def _info_ok(P: int):
    """A step's gradient-estimate record (methods.Gradient._info and what each method adds)."""
    fields = {"objective": V.real, "grad_norm": V.real, "grad_snr": V.real, "n_masked": V.count(),
              "n_grad_dropped": V.count(), "g1": V.list_of(V.real, P), "trusted": lambda v: isinstance(v, bool),
              "var1": V.num(0, inf=True), "lazy": V.count(), "lazy_run": V.count(), "alpha": V.num(0, 1),
              "bias_guard": lambda v: isinstance(v, bool), "fallback": V.text({"zeroth-order", "previous"})}

    always = ("objective", "grad_norm", "grad_snr", "n_masked", "n_grad_dropped")  # _info and _blank_info

    def ok(info) -> bool:
        return isinstance(info, dict) and all(k in info for k in always) and all(
            fields[k](v) if k in fields else (k.startswith("term_") and k[5:].isdigit() and V.real(v))
            for k, v in info.items())
    return ok


def _row_ok(row, i: int) -> bool:
    """A history row: its step's index, and only numbers, flags and lists of numbers."""
    def field(v) -> bool:
        return v is None or isinstance(v, bool) or V.real(v) or (isinstance(v, list) and all(map(V.real, v)))
    return (isinstance(row, dict) and row.get("step") == i and V.num(0)(row.get("fpe"))
            and V.count()(row.get("rollouts")) and isinstance(row.get("skipped"), bool)
            and all(isinstance(k, str) and field(v) for k, v in row.items()))


def _meta_schema(cfg: TuneConfig):
    """What a checkpoint's meta holds (GradientState.meta plus the file's provenance)."""
    P = len(cfg.params)
    box = V.list_of(V.num(0, 1), P)
    objective = V.num(inf=True)  # +inf where every rollout diverged; never NaN or -inf
    return V.record({
        "step": V.count(1), "steps": V.count(1), "seed": V.count(), "budget": lambda v: v is None or V.real(v),
        "g": V.list_of(V.real, P), "info": _info_ok(P), "J": objective, "scale": lambda v: V.num(0, 1e3)(v) and v > 0,
        "history": lambda v: isinstance(v, list) and all(_row_ok(r, i) for i, r in enumerate(v)),
        "curve": V.list_of(V.record({"fpe": V.num(0), "best_train": objective, "best_u": box}, exact_keys=True,
                                    optional={"rollouts": V.count()})),
        "wall_s": V.num(0), "train_initial": objective, "rollouts": V.count(), "grad_rollouts": V.count(),
        "fd_rollouts": V.count(), "best_J": objective, "best_u": box, "best_step": V.count(),
        "fd_first": V.real, "fd_last": V.real, "stall": V.count(), "restarts": V.count(),
        "queue": V.list_of(lambda q: isinstance(q, list) and len(q) == 2 and box(q[0])
                           and (q[1] is None or objective(q[1]))),
        "fingerprint": V.text(), "code": V.text(), "fpe_per_grad": V.num(1, 1e3),
        "cost_probe": lambda v: v is None or V.record({k: V.num(0) for k in PROBE_KEYS}, exact_keys=True)(v)})


def _opt_leaf_ok(path: str, a, like, cfg: TuneConfig) -> bool:
    """One leaf of the optimiser's state: its shape and kind, finite (the trust region's empty
    ring slots hold +inf), counts non-negative, the radius positive and within the box's scale,
    a Hessian symmetric, second moments non-negative, points inside the box."""
    like = np.asarray(like)
    if np.shape(a) != like.shape or a.dtype.kind != like.dtype.kind:
        return False
    if a.dtype.kind == "b":
        return True
    if a.dtype.kind in "iu":
        return bool(np.all(a >= 0))
    if a.dtype.kind != "f":
        return False
    name = path.rsplit(".", 1)[-1]
    if name == "F":
        return not np.any(np.isnan(a) | (a == -np.inf))
    if not np.all(np.isfinite(a)):
        return False
    from .trust_region import MAX_RADIUS

    if name == "delta":
        return bool(0 < a <= max(MAX_RADIUS, cfg.learning_rate))
    if name == "H":
        return bool(np.allclose(a, a.T, rtol=1e-9, atol=1e-12 * max(1.0, float(np.abs(a).max()))))
    if name == "nu":
        return bool(np.all(a >= 0))
    if name in ("X", "params"):
        return bool(np.all((a >= 0) & (a <= 1)))
    return True


def _read_checkpoint(out: str, cfg: TuneConfig) -> tuple[dict, dict] | None:
    """``(meta, arrays)`` of the checkpoint in ``out`` (``None`` if there is none), checked
    whole: every field of its type and range (:func:`_meta_schema`), the gains inside the
    box, every leaf of the optimiser's state (:func:`_opt_leaf_ok`), the config and the code
    that wrote it. Anything else is refused in one line."""
    path = os.path.join(out, CHECKPOINT)
    if not os.path.exists(path):
        return None
    corrupt = ConfigError(f"--resume {out}: {CHECKPOINT} is corrupt; allowed: a folder an earlier 'ehss tune' "
                          "wrote (or start afresh with a new --out)")
    try:
        with np.load(path) as z:
            arrays = {k: z[k] for k in z.files}
        meta = json.loads(bytes(arrays.pop("meta")).decode())
        u = arrays["u"]
    except Exception:  # noqa: BLE001  (zip, key and JSON errors alike)
        raise corrupt from None
    if not isinstance(meta, dict):
        raise corrupt
    if meta.get("fingerprint") != cfg.fingerprint():
        raise ConfigError(f"--resume {out}: its checkpoint is of another config; allowed: the same config")
    R.check_code(meta, out, "--resume", CHECKPOINT)
    P = len(cfg.params)
    meta.setdefault("fd_last", math.nan)  # written after the last step only
    try:
        good = (_meta_schema(cfg)(meta) and meta["step"] <= STEP_CAP * meta["steps"]
                and len(meta["history"]) == meta["step"] and meta["best_step"] <= meta["step"]
                and (cfg.budget is not None or meta["steps"] == cfg.steps)
                and u.shape == (P,) and u.dtype.kind == "f" and bool(np.all((u >= 0) & (u <= 1))))
    except (TypeError, ValueError, OverflowError):
        good = False
    if not good:
        raise corrupt
    like = build_optimizer(cfg, meta["steps"]).init(jnp.zeros(P))
    named = [(jax.tree_util.keystr(p), leaf) for p, leaf in jax.tree_util.tree_flatten_with_path(like)[0]]
    try:
        opt = [arrays[f"opt_{i}"] for i in range(len(named))]
    except KeyError:
        raise corrupt from None
    if len(arrays) != 1 + len(named) or not all(_opt_leaf_ok(p, a, b, cfg) for (p, b), a in zip(named, opt)):
        raise corrupt
    return meta, arrays


def run_kind(cfg: TuneConfig, compare: bool = False) -> str:
    """The kind of folder (``runspec.KINDS``) a tuning run of ``cfg`` writes."""
    return "front" if cfg.front is not None else "compare" if compare else "tune"


def check_resume(out: str, cfg: TuneConfig, compare: bool = False) -> None:
    """Refuse, before anything runs, a folder this config cannot resume: one of another kind
    (a plain run, a ``--compare`` or a front), its ``config.toml`` of another config (even
    before its first checkpoint), or a checkpoint that is corrupt, foreign or written by
    other code. (A comparison's runs and a front's points: their own ``check_resume``.)"""
    from .._validate import read_toml

    R.check_kind(out, run_kind(cfg, compare))
    if _read_checkpoint(out, cfg) is not None:
        return  # the checkpoint's own fingerprint binds the folder to its config
    prov = (read_toml(os.path.join(out, "config.toml"), "--resume ")[0].get("provenance") or {})
    if prov.get("fingerprint") != cfg.fingerprint():
        raise ConfigError(f"--resume {out}: its config.toml is of another config; allowed: the same config "
                          f"('ehss tune --resume {out}' alone resumes the folder's own)")


def _load_checkpoint(out: str, cfg: TuneConfig) -> tuple[GradientState, float, dict | None] | None:
    """``(state, fpe_per_grad, its measurement)`` of the checkpoint in ``out``, or ``None``."""
    read = _read_checkpoint(out, cfg)
    if read is None:
        return None
    meta, arrays = read
    meta["budget"] = cfg.budget  # the config's (its fingerprint binds the checkpoint), not the file's
    treedef = jax.tree.structure(build_optimizer(cfg, meta["steps"]).init(jnp.zeros(len(cfg.params))))
    leaves = [jnp.asarray(arrays[f"opt_{i}"]) for i in range(treedef.num_leaves)]
    return (GradientState.from_meta(meta, jnp.asarray(arrays["u"]), jax.tree.unflatten(treedef, leaves)),
            float(meta["fpe_per_grad"]), _probe(meta.get("cost_probe")))


def _probe(p) -> dict | None:
    """A checkpoint's record of the cost measurement, if it is whole."""
    return {k: p[k] for k in PROBE_KEYS} if isinstance(p, dict) else None


def run_devices(n_devices: int | None = None) -> list:
    """The devices of one optimisation: under jax.distributed every process's, else the local ones."""
    return jax.devices() if jax.process_count() > 1 else jax.local_devices()[: n_devices or None]


def prepare_dir(cfg: TuneConfig, out: str, resume: bool, devices: list, compare: bool = False) -> None:
    """Create (or, resuming, check) the run folder and lock it: one writer at a time."""
    R.claim(out, resume, "config.toml", "tuning run")
    if not resume:
        R.write_config(out, run_kind(cfg, compare), cfg.text, cfg.seed, cfg.fingerprint(), devices, R.set_file_tables(cfg.set_file))


# ------------------------------------------------------------------ the run

class Tuner:
    """A tuning config's problem on its devices, and the oracle every method sees
    (:mod:`ehss_jax.tune.methods`): the deployed law's training objective, the surrogate's
    gradient, finite-difference checks, and what a gradient rollout costs."""

    CHAOS_HORIZONS = (0.1, 0.25, 0.5, 1.0, 2.0)  # [s], those within sim.t_final, then the full one

    def __init__(self, cfg: TuneConfig, n_devices: int | None = None):
        self.cfg = cfg
        # One optimisation: under jax.distributed every process runs it on one mesh of
        # all devices, and process 0 writes.
        self.devices = run_devices(n_devices)
        self.writer = jax.process_index() == 0
        self.problem = Problem(cfg, self.devices)
        self.grad_fn = make_grad_fn(self.problem)
        self.many = make_objective_many(self.problem)
        self.u0 = np.asarray(self.problem.box.encode([p.init for p in cfg.params]))
        self.init_u = self.u0  # where the configured initial values lie; u0 is where the methods start
        self.n = cfg.n_train
        self.fpe_per_grad = cfg.fpe_per_grad_rollout
        self.cost_probe = None  # what measuring fpe_per_grad found, when it was measured
        self._opts = {}
        self.limits = np.array(cfg.limits, float)

    def for_config(self, cfg: TuneConfig, start=None) -> "Tuner":
        """This tuner for a config that differs only in its constraints' limits (a front's
        point): the same problem and compiled programs, the limits as their arguments; its
        methods start at ``start`` (a point of the normalised box; default the initial gains)."""
        if [(c.metric, c.reduce, c.level) for c in cfg.constraints] != \
                [(c.metric, c.reduce, c.level) for c in self.cfg.constraints]:
            raise ValueError("for_config: the constraints' structure differs")
        t = object.__new__(Tuner)
        t.__dict__.update(self.__dict__)
        t.cfg, t.limits = cfg, np.array(cfg.limits, float)
        if start is not None:
            t.u0 = np.clip(np.asarray(start, float), 0.0, 1.0)
        return t

    def with_options(self, cfg: TuneConfig) -> "Tuner":
        """This tuner for a config that differs only in its method's settings (a member of the
        race, ``ehss_jax.tune.portfolio``): the same problem, draws and compiled programs; its
        own optimiser."""
        t = object.__new__(Tuner)
        t.__dict__.update(self.__dict__)
        t.cfg, t._opts = cfg, {}
        return t

    def _limits(self, rows: int | None = None):
        lim = jnp.asarray(self.limits, jnp.float64)
        return lim if rows is None else jnp.broadcast_to(lim, (rows, lim.shape[0]))

    def place(self, tree):
        return self.problem.put(tree, self.problem.replicated)

    def opt(self, steps: int):
        if steps not in self._opts:
            o = build_optimizer(self.cfg, steps)
            self._opts[steps] = (o, jax.jit(o.update))
        return self._opts[steps][0]

    def update(self, steps: int):
        """The optimiser's compiled ``update`` for a descent of ``steps`` steps."""
        self.opt(steps)
        return self._opts[steps][1]

    def values(self, u) -> np.ndarray:
        """The gains at ``u``, computed on the host (see ``Box.decode``); at the start,
        the configured initial values themselves, not their round trip through the box."""
        u = np.asarray(u, float)
        if np.array_equal(u, self.init_u):
            return np.array([p.init for p in self.cfg.params], float)
        return self.problem.box.decode(u, np)

    def evaluate(self, us, batch, real, phis=None):
        """``(J, Metrics)`` of the gains at each ``u`` (rows)."""
        return self.many(jnp.asarray(np.stack([self.values(u) for u in us])), batch, real, phis,
                         self._limits(len(us)))

    def phis(self, step: int, steps: int | None = None):
        return {k: jnp.asarray(v, jnp.float64) for k, v in self.cfg.phi_at(step, steps).items()}

    # ------------------------------------------------------------ the oracle

    def deployed(self, us, n: int | None = None) -> np.ndarray:
        """The deployed law's training objective at each row of ``us``; with ``n``, on the
        first ``n`` training draws only (``len(us) * n`` rollouts)."""
        b, real, _ = self.problem.batch(TRAIN, None, n)
        return np.asarray(self.evaluate(list(us), b, real)[0], float)

    def failures(self, stream: str) -> np.ndarray:
        """What each draw of ``stream`` scores in the objective's terms and then the
        constraints' metrics if it diverges (:func:`ehss_jax.metrics.failure_values`),
        ``(T + K, n)``, padding left out."""
        from ..metrics import failure_values

        n = self.cfg.n_test if stream == TEST else self.n
        f = failure_values(self.problem.host_batch(stream))

        def col(v):
            v = np.asarray(v, float)
            return np.broadcast_to(v, (n,)) if v.ndim == 0 else v[:n]

        return np.stack([col(f[t.metric]) for t in list(self.problem.terms) + list(self.problem.cons)])

    def deployed_train(self, u) -> float:
        return float(self.deployed([u])[0])

    def surrogate(self, u, step: int, steps: int | None = None):
        """The surrogate's :class:`~ehss_jax.tune.problem.GradEval` at ``u`` at a step."""
        b, real, _ = self.problem.batch(TRAIN, self.cfg.horizon_at(step, steps))
        return self.grad_fn(self.place(jnp.asarray(np.asarray(u, float))), b, real, self.phis(step, steps),
                            self._limits())

    def central_differences(self, u, horizon: float | None = None, phis=None) -> np.ndarray:
        """Central differences at ``fd_step`` of the surrogate's training objective at ``u``
        (over ``horizon`` [s], default the full one; boundary layers ``phis``), one-sided
        near a bound: the box is where the objective is defined."""
        P = len(self.cfg.params)
        b, real, _ = self.problem.batch(TRAIN, horizon)
        h = self.cfg.fd_step
        E = np.eye(P)
        up = np.minimum(np.asarray(u)[None] + h * E, 1.0)
        dn = np.maximum(np.asarray(u)[None] - h * E, 0.0)
        J, m = self.evaluate(np.concatenate([up, dn]), b, real, phis)
        # A point whose every rollout diverged has only failure values: no slope to check.
        # The metrics are gathered onto every process (``real`` may span other processes'
        # devices); the padding comes after the n real draws.
        alive = np.any(~np.asarray(m.diverged, bool)[:, : self.n], axis=1)
        J = np.where(alive, np.asarray(J, float), np.nan)
        return (J[:P] - J[P:]) / (up - dn).diagonal()

    def fd_check(self, u, g, step: int, steps: int | None = None) -> tuple[float, int]:
        """``(relative error, rollouts)``: ``|g - g_fd| / |g_fd|`` of the gradient a step
        followed, against central differences of the same surrogate (boundary layers,
        horizon)."""
        rollouts = 2 * len(self.cfg.params) * self.n
        g_fd = self.central_differences(u, self.cfg.horizon_at(step, steps), self.phis(step, steps))
        g = np.asarray(g)
        if not (np.all(np.isfinite(g_fd)) and np.all(np.isfinite(g))):
            return math.inf, rollouts
        return norm(g - g_fd) / max(norm(g_fd), 1e-300), rollouts

    def measure_cost(self, repeats: int = 3) -> None:
        """``fpe_per_grad``: the surrogate's gradient call against the deployed law's forward
        call on the training batch, after compile, the best of ``repeats`` each; rounded up
        to a quarter, so that a rerun's split of a budget rarely changes with the machine's
        noise. A config's ``fpe_per_grad_rollout`` pins it instead."""
        if self.fpe_per_grad is not None:
            return
        if not self.cfg.uses_gradient:
            # Nothing in this run evaluates a gradient: no gradient program to compile and time.
            self.fpe_per_grad = 1.0
            return
        u = self.u0
        best = {}
        for name, f in (("forward", lambda: self.deployed([u])), ("gradient", lambda: self.surrogate(u, 0).g)):
            jax.block_until_ready(f())
            ts = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                jax.block_until_ready(f())
                ts.append(time.perf_counter() - t0)
            best[name] = min(ts)
        raw = best["gradient"] / best["forward"]
        if jax.process_count() > 1:
            # Every process must plan the same steps and generations: process 0's measurement.
            from jax.experimental import multihost_utils

            raw = float(multihost_utils.broadcast_one_to_all(np.float64(raw)))
        self.fpe_per_grad = max(1.0, math.ceil(4 * raw) / 4)
        self.cost_probe = {"forward_s": best["forward"], "gradient_s": best["gradient"], "ratio": raw,
                           "rollouts": (repeats + 1) * self.n, "grad_rollouts": (repeats + 1) * self.n}

    # ------------------------------------------------------------ phases


    def baseline(self, budget: float) -> dict:
        """The gradient-free baseline on the deployed law and the training draws, within
        ``budget`` fpe: generations of one population each, a vmapped batch."""
        if self.cfg.baseline == "none":
            return {"method": "none", "rollouts": 0, "u": None, "curve": []}
        st = run_method(self, METHODS[self.cfg.baseline](), None, False, budget=budget)
        return {"method": self.cfg.baseline, "rollouts": st.rollouts, "u": st.best_u, "train_final": st.best_J,
                "curve": list(st.curve), "population": st.population, "generations": st.generations,
                "fpe": fpe(self, st)}

    def held_out(self, us: list) -> tuple[np.ndarray, dict]:
        """Objective and per-rollout metrics of each ``u`` on the held-out draws, deployed."""
        b, real, d = self.problem.batch(TEST)
        # One gain set per call, the program ``deployed_train`` uses: a batch of
        # candidates compiles to other arithmetic, and under the pure sign the loop
        # turns last-bit differences into percent ones. So these numbers are the ones
        # ``ehss simulate --set-file gains.toml`` gives, to the bit.
        n = self.cfg.n_test
        out = [self.evaluate([u], b, real) for u in us]
        J = np.array([float(o[0][0]) for o in out])
        m = jax.tree.map(lambda *a: np.concatenate([np.asarray(x)[:, :n] for x in a]), *[o[1] for o in out])
        return J, m

    def held_out_many(self, us: list) -> np.ndarray:
        """Held-out objective of many gain sets (a method's curve), each by the one-set program
        of :meth:`held_out`, so that a curve's last point is the run's final number to the bit."""
        return np.array([self.held_out([u])[0][0] for u in us], float)

    def chaos(self, horizons=None) -> dict:
        """How the surrogate's per-draw gradient grows with the horizon at the initial gains:
        per horizon [s] (those within ``sim.t_final``), the median and largest norm of the
        per-draw contributions ``|c_i|`` and how many were not finite; and the growth rate
        [1/s] of the median norm, a least-squares fit of its log against the horizon."""
        T = self.cfg.t_final()
        hs = [h for h in (horizons or self.CHAOS_HORIZONS) if h < T - 1e-12] + [T]
        rows = []
        for h in hs:
            b, real, _ = self.problem.batch(TRAIN, h)
            ev = self.grad_fn(self.place(jnp.asarray(self.u0)), b, real, self.phis(0), self._limits())
            v = np.asarray(ev.norms, float)[: self.n]
            fin = v[np.isfinite(v)]
            rows.append({"horizon_s": h, "median": float(np.median(fin)) if fin.size else None,
                         "max": float(fin.max()) if fin.size else None, "not_finite": int(np.sum(~np.isfinite(v)))})
        pts = [(r["horizon_s"], math.log(r["median"])) for r in rows if r["median"] and r["median"] > 0]
        rate = float(np.polyfit(*zip(*pts), 1)[0]) if len(pts) >= 2 else None
        growth = None if rate is None else rate * T
        blind = any(r["not_finite"] > self.n / 2 for r in rows) or (growth is not None and growth > math.log(1e6))
        return {"horizons": rows, "growth_rate_per_s": rate, "e_folds_over_horizon": growth,
                "horizon_exceeds_gradient": bool(blind), "grad_rollouts": len(hs) * self.n,
                "horizon_s": T}


def run_method(tuner: Tuner, method, out: str | None, progress: bool = True, state=None, budget: float | None = None,
               seed: int | None = None):
    """Run a method (:mod:`~ehss_jax.tune.methods`) to its end from ``state`` (a resumed
    checkpoint's) or its start; a checkpointed method's state goes to ``out`` whenever it is
    due, atomically, so a killed run resumes to the uninterrupted result."""
    cfg = tuner.cfg
    state = method.init(tuner, budget, seed) if state is None else state
    if isinstance(state, GradientState):
        state = dataclasses.replace(state, u=tuner.place(state.u), opt_state=tuner.place(state.opt_state))
    t_start = time.perf_counter() - getattr(state, "wall_s", 0.0)
    bar = None
    if progress and tuner.writer:
        from tqdm import tqdm

        total, done = ((state.steps, state.step) if isinstance(state, GradientState)
                       else (state.generations, state.generation))
        bar = tqdm(total=total, initial=done, unit="step", desc=f"tune {cfg.name} ({method.name})",
                   dynamic_ncols=True)
    while not method.done(tuner, state):
        state = method.step(tuner, state, lambda: time.perf_counter() - t_start)
        if bar is not None:
            bar.set_postfix_str(method.progress(state))
            bar.update(1)
        if method.checkpointed and method.checkpoint_due(tuner, state) and tuner.writer and out is not None:
            _save_checkpoint(out, cfg, state, tuner.fpe_per_grad, tuner.cost_probe)
            test_hook("checkpoint", out)
    if bar is not None:
        bar.close()
    return state


def _stats(m, i: int) -> dict:
    """Median and p95 of every scalar metric over the non-diverged rollouts, with the diverged count."""
    out = {}
    div = np.asarray(m.diverged[i], bool)
    for name, v in m.as_dict().items():
        v = np.asarray(v[i])
        if v.ndim != 1 or name in ("diverged", "diverged_time", "diverged_cause"):
            continue
        ok = ~div & np.isfinite(v)
        out[name] = ({"median": float(np.median(v[ok])), "p95": float(np.quantile(v[ok], 0.95))}
                     if ok.any() else {"median": None, "p95": None})
    out["diverged"] = int(div.sum())
    return out


def _snr_summary(history: list) -> dict:
    snr = np.array([r.get("grad_snr", np.nan) for r in history], dtype=float)
    ok = np.isfinite(snr)
    return {"median": float(np.median(snr[ok])) if ok.any() else None,
            "min": float(snr[ok].min()) if ok.any() else None,
            "steps_below_1": int(np.sum(snr[ok] < 1.0)), "steps_with_value": int(ok.sum())}


def baseline_overfit(objective: dict, baseline: dict, versus: dict | None = None) -> bool:
    """The baseline beat the tuner on the training draws and lost to it on the held-out ones,
    by more than chance: with ``versus`` (``P(baseline beats tuner)`` per held-out draw and its
    bootstrap interval), only where that interval lies below one half."""
    b_train, b_test = baseline.get("train_final"), baseline.get("test_final")
    lost = versus is None or versus["high"] < 0.5
    return (b_train is not None and b_test is not None and b_train < objective["train_final"]
            and b_test > objective["test_final"] and lost)


def difference_word(pw: dict) -> str:
    """``better``, ``worse`` or ``no difference``: where the bootstrap interval of ``P(A beats
    B)`` lies, above, below or around one half."""
    return "better" if pw["low"] > 0.5 else "worse" if pw["high"] < 0.5 else "no difference"


def heldout_values(cfg: TuneConfig, m, i: int, X_fail) -> list[float]:
    """The reductions of the objective's terms and then of the constraints for gain set ``i``
    of the per-rollout metrics ``m`` (rows: gain sets; columns: draws, no padding), a diverged
    draw scoring its column of ``X_fail`` (:meth:`Tuner.failures`)."""
    mi = jax.tree.map(lambda a: jnp.asarray(np.asarray(a)[i]), m)
    real = jnp.ones(np.shape(mi.diverged)[0], bool)
    lim = jnp.asarray(cfg.limits, jnp.float64).reshape(len(cfg.constraints))
    return [float(v) for v in O.evaluate(cfg.objective, mi, real, cfg.constraints, lim, cfg.penalty,
                                         jnp.asarray(X_fail))[1]]


def constraint_rows(cfg: TuneConfig, m, labels: dict, X_fail) -> list[dict]:
    """Per constraint: its limit, its held-out value at each gain set (``labels``: name -> row of
    ``m``) and whether each meets it."""
    T = len(cfg.objective)
    vals = {name: heldout_values(cfg, m, i, X_fail)[T:] for name, i in labels.items()}
    out = []
    for k, c in enumerate(cfg.constraints):
        row = {"constraint": c.label, "max": c.max}
        for name in labels:
            v = vals[name][k]
            row[name] = v
            row[f"{name}_met"] = bool(math.isfinite(v) and v <= c.max)
        out.append(row)
    return out


def _verdict(cfg: TuneConfig, tuner: Tuner, us: list, base: dict, m, score, result: dict) -> dict:
    """Whether tuning found anything, with what certainty, and where: the paired win fraction
    of the tuned gains over the initial ones on the held-out draws with its bootstrap 95 %
    interval, the held-out change of each objective term, the pure-sign laws trained without a
    boundary layer, and whether the baseline overfit (better on the training draws, worse held
    out)."""
    n, T = cfg.n_test, len(cfg.objective)
    labels = [t.label for t in cfg.objective]
    fails = tuner.failures(TEST)
    rows = {"initial": heldout_values(cfg, m, 0, fails)[:T], "tuned": heldout_values(cfg, m, 1, fails)[:T]}
    if base["u"] is not None:
        rows["baseline"] = heldout_values(cfg, m, 3, fails)[:T]
    pw = paired(scores(score[1]), scores(score[0]), seed=cfg.seed)
    vb = paired(scores(score[3]), scores(score[1]), seed=cfg.seed) if base["u"] is not None else None
    overfit = baseline_overfit(result["objective"], result["baseline"], vb)
    tuned = {p.key for p in cfg.params}
    batch = tuner.problem.host_batch(TEST)
    pure = [k for k in ("controller.phi", "controller.phi1", "controller.phi2")
            if hasattr(batch.controller, k.split(".")[1]) and k not in cfg.phi_train and k not in tuned
            and float(np.ravel(getter(k)(batch))[0]) == 0.0]
    # The settings and results checks every run command applies, at the tuned gains as deployed.
    from .. import checks

    d = tuner.problem.batch(TEST)[2]
    scn = R.make_batch(cfg.scenario, cfg.fixed, {"controller.kind": cfg.controller}, d, np.arange(n), n, list(d),
                       extra=dict(zip(cfg.keys, tuner.values(us[1]))))
    row = {k: np.asarray(v)[1] for k, v in m.as_dict().items()}
    found = checks.numerical_warnings(scn, cfg.scenario) + checks.result_warnings(row, checks.reference_amplitude(scn))
    return {"no_better_gains": bool(np.array_equal(np.asarray(us[1]), np.asarray(us[0]))),
            "checks_at_tuned_gains": found,
            "paired_win": {"fraction": pw["p_a_beats_b"], "low": pw["low"], "high": pw["high"], "n": pw["n"]},
            "baseline_vs_tuned": None if vb is None else {"fraction": vb["p_a_beats_b"], "low": vb["low"],
                                                          "high": vb["high"], "n": vb["n"],
                                                          "verdict": difference_word(vb)},
            "terms": [{"term": lab, **{k: v[i] for k, v in rows.items()}} for i, lab in enumerate(labels)],
            "trained_on_pure_sign": pure, "baseline_overfit": bool(overfit)}


# A held-out objective above this multiple of the training one is flagged as overfit.
OVERFIT = 2.0


def warnings(cfg: TuneConfig, r: dict) -> list[str]:
    """What a user must know before trusting the tuned gains, one line each."""
    w = []
    v = r.get("verdict", {})
    w += [f"at the tuned gains: {c}" for c in v.get("checks_at_tuned_gains", [])]
    if v.get("no_better_gains"):
        w.append("no better gains were found: no evaluated point improved the deployed training objective, so the "
                 "tuned gains are the initial ones")
    for key in v.get("trained_on_pure_sign", []):
        w.append(f"{key} = 0 (the pure sign) was trained on as deployed: its gradient sees no switching; continue a "
                 f"boundary layer with tune.phi_train, or tune {key} itself")
    vb = v.get("baseline_vs_tuned")
    share = "" if not vb else (f"P(baseline beats tuner) = {vb['fraction']:.2f} [{vb['low']:.2f}, {vb['high']:.2f}] "
                               f"per held-out draw")
    if v.get("baseline_overfit"):
        o, b = r["objective"], r["baseline"]
        w.append(f"the baseline ({b['method']}) overfit the training draws: {b['train_final']:.4g} there against the "
                 f"tuner's {o['train_final']:.4g}, but {b['test_final']:.4g} held out against {o['test_final']:.4g}"
                 + (f" ({share})" if share else ""))
    gc = r["gradient_check"]
    for when in ("first", "last"):
        e = gc[f"rel_error_{when}"]
        if not math.isnan(e) and not e < 0.1:  # NaN: no check (a population method)
            w.append(f"the gradient at the {when} step disagrees with central differences (relative error "
                     f"{'not finite' if not math.isfinite(e) else f'{e:.2g}'})")
    if r["skipped_steps"]:
        w.append(f"{r['skipped_steps']} of {r['steps']} steps did not move: no trial of their line search had a "
                 "finite deployed objective and a trusted gradient")
    ch = r.get("chaos")
    if ch and ch["horizon_exceeds_gradient"]:
        rate = ch["growth_rate_per_s"]
        w.append(f"the horizon ({ch['horizon_s']:g} s) exceeds what the gradient can see: at the initial gains the "
                 "per-draw gradient grows " + (f"e-fold every {1 / rate:.2g} s" if rate and rate > 0 else "past finite")
                 + " (chaos.horizons in tune.json); trust gradient-free or guided methods more than the plain gradient")
    if r["steps_on_few_rollouts"]:
        w.append(f"{r['steps_on_few_rollouts']} of {r['steps']} steps took their gradient from under half the "
                 "training rollouts (the rest diverged or their tangents blew up)")
    snr = r["gradient_snr"]
    if snr["steps_with_value"] and snr["steps_below_1"] > snr["steps_with_value"] / 2:
        w.append(f"the training draws disagree on the gradient: its signal-to-noise ratio across them was below 1 "
                 f"on {snr['steps_below_1']} of {snr['steps_with_value']} steps (median {snr['median']:.2g}), so a "
                 "few draws set its direction; trust the baseline's answer as much as the gradient's")
    if cfg.constraints and cfg.method in ("gradient", "alpha"):
        w.append(f"{cfg.method} with a constraint: a line-searched descent slides poorly along an active constraint "
                 "(each step across the exact penalty's kink is rejected) and can stop on the boundary short of the "
                 "constrained optimum; method = \"cmaes\" or \"guided_es\" does not (tests/test_front.py)")
    for c in r.get("constraints", []):
        if not c["tuned_met"]:
            w.append(f"the constraint {c['constraint']} <= {c['max']:g} is not met on the held-out draws at the tuned "
                     f"gains ({c['tuned']:.4g}); the objective above is penalised for it")
    o = r["objective"]
    if not o["test_final"] < o["test_initial"]:
        w.append("tuning did not improve the held-out objective")
    tm = r.get("test_metrics", {})
    n_div = (tm.get("final") or {}).get("diverged", 0)
    if n_div:
        w.append(f"the tuned gains diverge on {n_div} of {r['n_test']} held-out draws (initial gains: "
                 f"{(tm.get('initial') or {}).get('diverged', 0)}); each scores the failure values in the objective "
                 "and is left out of the medians")
    if o["train_final"] > 0 and o["test_final"] > OVERFIT * o["train_final"]:
        w.append(f"the held-out objective ({o['test_final']:.4g}) is {o['test_final'] / o['train_final']:.3g}x the "
                 f"training one ({o['train_final']:.4g}): the gains fit the {r['n_train']} training draws, not the "
                 "distribution; raise n_train")
    b = r["baseline"]
    if b["test_final"] is not None and b["test_final"] < o["test_final"] and (not vb or vb["low"] > 0.5):
        w.append(f"the gradient-free baseline ({b['method']}) beat the tuner ({r['method']}) on the held-out draws "
                 f"at equal cost in forward-pass equivalents ({b['test_final']:.4g} against {o['test_final']:.4g}"
                 + (f"; {share}" if share else "") + "); its gains are in gains-baseline.toml (apply with --set-file)")
    for key, p in r["params"].items():
        if np.isclose(p["final"], p["low"]) or np.isclose(p["final"], p["high"]):
            w.append(f"{key} ended on a bound ({p['final']:.4g}): widen [low, high] to see beyond it")
    w += saturation_warnings(r.get("test_metrics", {}))
    if cfg.method in ("gradient", "alpha") and any(c.metric == "saturation_fraction" for c in cfg.constraints):
        w.append("a constraint on saturation_fraction under a gradient method: the share of saturated periods is "
                 "piecewise constant in the gains (its gradient is zero), so only the penalty's value steers "
                 "away from it; method = \"cmaes\" or \"random\" reads it as it is")
    return w


def saturation_warnings(test_metrics: dict, share: float | None = None) -> list[str]:
    """A warning when the tuned gains saturate the valve on more than ``share`` of the sample
    periods (median over the held-out draws) and more than the initial gains do."""
    from ..checks import SATURATED_SHARE

    share = SATURATED_SHARE if share is None else share
    get = lambda k: ((test_metrics.get(k) or {}).get("saturation_fraction") or {}).get("median")  # noqa: E731
    si, st = get("initial"), get("final")
    if st is None or not st > share or (si is not None and not st > si):
        return []
    return [f"the tuned gains saturate the valve in {100 * st:.0f} % of sample periods (median over the held-out "
            f"draws) against {'-' if si is None else f'{100 * si:.0f}'} % at the initial gains: above "
            f"{100 * share:g} %, a bang-bang result whatever the law's equation; bound it with [tune] "
            "max_saturation"]


def _cost(tuner: Tuner, state, wall_s: float) -> dict:
    return {"fpe": fpe(tuner, state), "rollouts": int(state.rollouts), "grad_rollouts": int(state.grad_rollouts),
            "wall_s": wall_s, "fpe_per_grad_rollout": tuner.fpe_per_grad}


def tune(cfg: TuneConfig, out: str, resume: bool = False, n_devices: int | None = None,
         progress: bool = True, fmt: str = "png", prepared: bool = False) -> dict:
    """Run (or resume) a tuning config into ``out``; returns ``tune.json``'s content.
    ``prepared``: the caller has taken the folder already (:func:`prepare_dir`)."""
    t_start = time.perf_counter()
    tuner = Tuner(cfg, n_devices)
    if tuner.writer and not prepared:
        prepare_dir(cfg, out, resume, tuner.devices)
    loaded = _load_checkpoint(out, cfg) if resume else None
    state = None
    if loaded is not None:
        state, tuner.fpe_per_grad, tuner.cost_probe = loaded
    tuner.measure_cost()
    chaos = tuner.chaos() if cfg.chaos else None
    method = METHODS[cfg.method]()
    t_method = time.perf_counter()
    state = run_method(tuner, method, out, progress, state, budget=cfg.budget)
    history = list(getattr(state, "history", ()))
    descent = isinstance(state, GradientState)
    u_final, J_train_final = method.best(state)
    u_last = np.asarray(state.u) if descent else np.asarray(u_final)
    method_wall = state.wall_s if descent else time.perf_counter() - t_method
    t0 = time.perf_counter()
    test_hook("baseline", out)
    # Every method gets the same budget in forward-pass equivalents: the configured one, or
    # what the tuner spent.
    base = tuner.baseline(cfg.budget if cfg.budget is not None else fpe(tuner, state))
    base_wall = time.perf_counter() - t0
    test_hook("held_out", out)
    us = [np.asarray(tuner.u0), np.asarray(u_final), u_last] + ([base["u"]] if base["u"] is not None else [])
    J_test, m = tuner.held_out(us)
    score = np.asarray(O.per_sample_score(cfg.objective, m))
    # One rule for every paired table: a diverged rollout scores worst, a tie counts one half.
    won = wins(scores(score[1]), scores(score[0]))
    cfg_vals = {"initial": [p.init for p in cfg.params], "final": tuner.values(u_final).tolist()}
    train_initial = state.train_initial if descent else tuner.deployed_train(tuner.u0)
    probe = tuner.cost_probe or {}
    result = {
        "name": cfg.name, "scenario": cfg.scenario, "controller": cfg.controller, "method": cfg.method,
        "params": {p.key: {"initial": cfg_vals["initial"][i], "final": cfg_vals["final"][i], "low": p.low,
                           "high": p.high, "scale": p.scale} for i, p in enumerate(cfg.params)},
        "objective": {"terms": [t.label + (f" x {t.weight:g}" if t.weight != 1 else "") for t in cfg.objective],
                      "train_initial": train_initial, "train_final": J_train_final,
                      "train_surrogate_final": history[-1]["objective"] if history else None,
                      "test_initial": float(J_test[0]), "test_final": float(J_test[1])},
        "selected_step": state.best_step if descent else None,
        "last_iterate": {"params": dict(zip(cfg.keys, tuner.values(u_last).tolist())),
                         "train": state.J if descent else J_train_final, "test": float(J_test[2])},
        "test_metrics": {"initial": _stats(m, 0), "final": _stats(m, 1)},
        "paired_win_fraction": float(won.mean()),
        "gradient_check": {"rel_error_first": state.fd_first if descent else math.nan,
                           "rel_error_last": state.fd_last if descent else math.nan, "fd_step": cfg.fd_step,
                           "rollouts": state.fd_rollouts if descent else 0},
        "gradient_mode": tuner.problem.mode,
        "cost": {cfg.method: _cost(tuner, state, method_wall),
                 **({base["method"]: {"fpe": base["fpe"], "rollouts": base["rollouts"], "grad_rollouts": 0,
                                      "wall_s": base_wall, "fpe_per_grad_rollout": tuner.fpe_per_grad}}
                    if base["u"] is not None else {}),
                 "budget_fpe": cfg.budget,
                 "measured": {**probe, "pinned": cfg.fpe_per_grad_rollout is not None}},
        "curve": list(state.curve),
        "chaos": chaos,
        "baseline": {"method": base["method"], "rollouts": base["rollouts"], "fpe": base.get("fpe"),
                     "train_final": base.get("train_final"),
                     "test_final": float(J_test[3]) if base["u"] is not None else None,
                     "params": dict(zip(cfg.keys, tuner.values(base["u"]).tolist())) if base["u"] is not None else None,
                     "population": base.get("population"), "generations": base.get("generations")},
        "masked_rollouts": int(sum(r["n_masked"] for r in history)),
        "gradient_dropped_rollouts": int(sum(r["n_grad_dropped"] for r in history)),
        "steps_on_few_rollouts": int(sum(r["n_grad_dropped"] + r["n_masked"] > cfg.n_train / 2 for r in history)),
        "skipped_steps": int(sum(r["skipped"] for r in history)),
        "backtracked_steps": int(sum(r["tries"] > 1 for r in history)),
        "gradient_snr": _snr_summary(history),
        "rollouts": int(state.rollouts), "grad_rollouts": int(state.grad_rollouts),
        # Taken, not planned: a budget plans a descent's steps at full cost, and cheaper steps
        # (lazy estimates, short line searches) let it take more.
        "steps": state.step if descent else state.generation,
        "n_train": cfg.n_train, "n_test": cfg.n_test,
        "phi_deployed": {k: float(np.ravel(getter(k)(tuner.problem.host_batch(TEST)))[0]) for k in cfg.phi_train},
        "wall_s": method_wall + (time.perf_counter() - t0),
        "devices": len(tuner.devices),
    }
    if hasattr(method, "report"):
        result["auto"] = method.report(tuner, state)
    result["constraints"] = constraint_rows(cfg, m, {"initial": 0, "tuned": 1, **({"baseline": 3} if base["u"] is not None
                                                                                else {})}, tuner.failures(TEST))
    result["verdict"] = _verdict(cfg, tuner, us, base, m, score, result)
    result["warnings"] = warnings(cfg, result)
    t_out = time.perf_counter()
    split = {"setup_cost_probe_and_chaos": t_method - t_start, "method": t0 - t_method, "baseline": base_wall,
             "held_out_and_checks": t_out - t0 - base_wall}

    def stamp(result):
        """This invocation's wall time from start to now, compiles and the outputs written so
        far included (a resumed run's earlier invocations are not in it), and where it went."""
        end = time.perf_counter()
        result["wall_total_s"] = end - t_start
        result["wall_split_s"] = {**split, "outputs": end - t_out}

    from .report import write_outputs

    if tuner.writer:
        test_hook("outputs", out)
        write_outputs(cfg, out, result, history, base["curve"], tuner, m, us, fmt, stamp=stamp)
    else:
        stamp(result)
    free_if_crowded()  # a run compiles its own programs: a bench's or a notebook's many runs add up
    return result
