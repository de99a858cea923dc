"""What an ``ehss tune`` run will cost, before it runs (``--dry-run``).

A tuning run's wall time on a CPU is, in this order of size: its compiles (one per program:
every batch shape of the deployed law's forward call, every horizon of the surrogate's
gradient, an evolution strategy's ask and tell, and about a hundred and fifty small programs
of the host-side driver), its rollouts, and the process's start. Compiling and running are
calibrated separately on the config's own draws, each program's compile once:

- the deployed forward at the full horizon, for one gain set (a descent's evaluation, the
  held-out evaluations) and for a population's batch (one generation), timed after their
  compile;
- the surrogate's gradient on a short horizon, scaled to the full one;
- an evolution strategy's ask and tell, compiled;
- a small host-side program, compiled (the driver's many small ones cost about that each).

Counted, not timed: every run the command makes (the method and its baseline; under
``--compare`` every method and seed; under ``[tune.front]`` one run per point), each at its
budget in forward-pass equivalents; the distinct forward shapes each method evaluates
(:func:`forward_shapes`), the gradient's horizons, the held-out evaluations, the cost probe,
the chaos measurement, the central differences; and the process's start (measured: this
dry run's own). Programs are compiled once per process, so a front's points and a
comparison's seeds share them.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import time

# The host-side driver's small programs (elementwise ops, slices, PRNG splits on new shapes),
# counted with jax_log_compiles on the shipped configs: 140-170 per run, 150 taken.
SMALL_PROGRAMS = 150
# The figures and files of a run's report [s], measured on the shipped configs (tune.md,
# plots/*.png, history.parquet): about 2 s, and 0.2 s per front point or compared run.
REPORT_S, REPORT_PER_RUN_S = 2.0, 0.2
# Distinct best points along a compared run's curve, each evaluated held out: 5.6 on average
# over the 13 runs of `ehss tune sweeps/tune-bs-tv.toml --compare` (at most CURVE_POINTS).
CURVE_HELD_OUT = 6


def process_age_s() -> float:
    """Seconds since this process started (its interpreter, imports and JAX's start): what
    every ``ehss`` command pays before it computes. 0 where ``/proc`` is absent."""
    try:
        with open("/proc/self/stat") as f:
            start_ticks = float(f.read().rsplit(")", 1)[1].split()[19])
        with open("/proc/uptime") as f:
            uptime = float(f.read().split()[0])
        return max(0.0, uptime - start_ticks / os.sysconf("SC_CLK_TCK"))
    except (OSError, ValueError, IndexError):
        return 0.0


def forward_shapes(cfg, method: str, n: int, pad=lambda k: k) -> set:
    """``(gain sets, draws)`` of every forward batch ``method`` evaluates on ``n`` training
    draws, each draw count as ``pad`` rounds it up to the devices' multiple: each is a
    program of its own (``ehss_jax.tune.methods``)."""
    from .portfolio import METHODS

    return {(k, pad(m)) for k, m in _shapes(cfg, method, n, METHODS)}


def _shapes(cfg, method: str, n: int, METHODS) -> set:
    if method == "auto":
        from .portfolio import race_plan

        members, _, cfgs = race_plan(cfg, cfg.budget or 0, n)
        return set().union(*(_shapes(cfgs[m], "gradient" if m == "trust_region" else m, n, METHODS)
                             for m in members))
    P = len(cfg.params)
    out = {(1, n)}
    cls = METHODS[method]
    if hasattr(cls, "population"):
        out.add((cls.population(P, cfg), n))
    explores = method in ("gradient", "alpha") or (method == "guided_es" and cfg.starts)
    if explores and cfg.starts:
        m = cfg.screen
        out |= {(cfg.starts, m), (math.ceil(cfg.starts * m / n) + 1, n)} if m else {(cfg.starts + 1, n)}
    if method in ("gradient", "alpha"):
        out.add((2 * P, n))  # the central differences at the first and last step
        if cfg.optimizer == "trust_region":
            out.add((P, n))  # the trust region's first model
        elif method == "alpha" or cfg.zo_pairs:
            out.add((2 * cfg.zo_pairs, n))  # a zeroth-order estimate's pairs
    return out


def gradient_horizons(cfg, methods, chaos: bool) -> set:
    """The horizons [s] the surrogate's gradient is compiled at: the full one (the cost probe)
    and the curriculum's; with ``chaos`` measured, each shorter chaos horizon too."""
    from .run import Tuner

    T = cfg.t_final()
    hs = {T} | set(cfg.curriculum)
    if chaos:
        hs |= {h for h in Tuner.CHAOS_HORIZONS if h < T - 1e-12}
    return hs if cfg.uses_gradient or set(methods) & {"gradient", "alpha", "guided_es"} else set()


def estimate(cfg, n_devices, compare: bool = False) -> dict:
    """The plan and its estimate [s], with the parts it adds up (``ehss tune --dry-run``)."""
    import jax
    import jax.numpy as jnp

    from .compare import planned
    from .config import TEST, TRAIN
    from .front import sample_period
    from .portfolio import METHODS
    from .run import Tuner

    startup = process_age_s()
    t_setup0 = time.perf_counter()
    spec_tf = cfg.t_final()
    ts = sample_period(cfg)
    h_cal = min(spec_tf, 2000 * ts)
    tuner = Tuner(dataclasses.replace(cfg, curriculum=()), n_devices)
    n = tuner.n
    bf, realf, _ = tuner.problem.batch(TRAIN)
    bt, realt, _ = tuner.problem.batch(TEST)
    setup = time.perf_counter() - t_setup0  # the tuner and its draws, as the run builds them

    def timed(f, factor=1.0, repeats=3):
        """``(compile [s], run [s] x factor)``: the first call less a run, then the best of
        ``repeats`` calls (a single call after the compile still pays one-time costs)."""
        t0 = time.perf_counter()
        jax.block_until_ready(f())
        t_first = time.perf_counter() - t0
        runs = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(f())
            runs.append(time.perf_counter() - t0)
        return max(0.0, t_first - min(runs)), min(runs) * factor

    if cfg.front is not None:
        runs = [cfg.method] * (len(cfg.front.limits) + 1)
        held_out = 2 * len(runs)
    elif compare:
        runs = [name for name, _ in planned()]
        # A run's curve is evaluated held out at each distinct best point, at most CURVE_POINTS:
        # 1 to 16 on the shipped configs, 5.6 on average; then its final point.
        held_out = (CURVE_HELD_OUT + 1) * len(runs) + 1
    else:
        runs = [cfg.method] + ([cfg.baseline] if cfg.baseline != "none" else [])
        held_out = 4
    methods = sorted(set(runs))
    # Only a plain run measures the chaos (a front's points and a comparison's runs do not).
    grads = gradient_horizons(cfg, methods, cfg.chaos and not compare and cfg.front is None)
    c_fwd, t_fwd = timed(lambda: tuner.evaluate([tuner.u0], bf, realf)[0])
    t_roll = t_fwd / n  # one fpe [s], one gain set per call
    c_grad, t_grad = 0.0, 0.0
    if grads:
        b, real, _ = tuner.problem.batch(TRAIN, h_cal)
        u = tuner.place(jnp.asarray(tuner.u0))
        c_grad, t_grad = timed(lambda: tuner.grad_fn(u, b, real, tuner.phis(0)).g, spec_tf / h_cal)
    # The race (auto) evaluates mostly CMA-ES's and random search's populations.
    pop_of = {r: METHODS["cmaes" if r == "auto" else r] for r in methods}
    pops = {r: c.population(len(cfg.params), cfg) for r, c in pop_of.items() if hasattr(c, "population")}
    t_pop = {}
    for r, k in pops.items():
        _, t = timed(lambda k=k: tuner.evaluate([tuner.u0] * k, bf, realf)[0])
        t_pop[r] = t / (k * n)  # one fpe inside a generation
    es = [r for r in methods if r in ("cmaes", "guided_es", "auto")]
    c_es = _strategy_compile_s(len(cfg.params), pops) if es else 0.0
    c_small = _small_compile_s()
    fpe_per_grad = cfg.fpe_per_grad_rollout or (max(1.0, math.ceil(4 * t_grad / t_fwd) / 4) if grads else 1.0)
    budget = cfg.budget if cfg.budget is not None else cfg.steps * n * (fpe_per_grad + 1.5)
    pad = functools.lru_cache(lambda k: tuner.problem.batch(TRAIN, None, k)[0].size)
    shapes = (set().union(*(forward_shapes(cfg, r, n, pad) for r in methods))
              | {(1, bt.size)})
    compiles = {"forward_programs": len(shapes), "gradient_programs": len(grads), "strategies": len(es),
                "small_programs": SMALL_PROGRAMS}
    t_compile = len(shapes) * c_fwd + len(grads) * c_grad + len(es) * c_es + SMALL_PROGRAMS * c_small
    chaos = sum(h / spec_tf for h in grads if h < spec_tf) * t_grad
    probe = 3 * (t_fwd + t_grad) if grads else 0.0
    checks = 2 * 2 * len(cfg.params) * t_fwd * sum(r in ("gradient", "alpha", "auto") for r in runs)
    t_runs = sum(budget * (t_pop[r] if r in t_pop else t_roll) for r in runs)
    _, t_test = timed(lambda: tuner.evaluate([tuner.u0], bt, realt)[0])  # one held-out evaluation
    t_held = held_out * t_test
    report = REPORT_S + REPORT_PER_RUN_S * (len(runs) if (compare or cfg.front is not None) else 0)
    parts = {"startup": startup, "setup": setup, "compiles": t_compile, "runs": t_runs,
             "held_out": t_held, "probe_chaos_checks": probe + chaos + checks, "report": report}
    steps = cfg.steps if cfg.budget is None else None
    out = {"controller": cfg.controller, "scenario": cfg.scenario, "method": cfg.method, "optimizer": cfg.optimizer,
            "params": cfg.keys, "gradient_mode": tuner.problem.mode, "steps": steps, "budget_fpe": cfg.budget,
            "n_train": cfg.n_train, "n_test": cfg.n_test, "starts": cfg.starts, "screen": cfg.screen,
            "sample_periods": int(round(spec_tf / ts)), "baseline": cfg.baseline, "devices": len(tuner.devices),
            "runs": len(runs), "compiles": compiles,
            "calibration_s_per_forward": t_fwd, "calibration_s_per_gradient": t_grad,
            "calibration_compile_s": {"forward": c_fwd, "gradient": c_grad, "strategy": c_es, "small": c_small},
            "estimated_parts_s": parts, "estimated_s": sum(parts.values())}
    if cfg.method == "auto":
        # What each member runs with: the trust region's settings are derived for what it may
        # spend while racing, not the whole budget the top-level starts and screen are for.
        from .portfolio import race_plan

        members, caps, cfgs = race_plan(cfg, cfg.budget or 0, n)
        tr = cfgs.get("trust_region")
        out["race"] = {"members": list(members), "rung_caps_fpe": list(caps),
                       "trust_region": None if tr is None else {k: getattr(tr, k) for k in
                                                                ("starts", "screen", "learning_rate", "sigma", "zo_pairs")}}
    return out


def _strategy_compile_s(P: int, pops: dict) -> float:
    """An evolution strategy's ask and tell, compiled once (CMA-ES's, at the first population)."""
    import jax
    import jax.numpy as jnp

    from .methods import cmaes_strategy

    es, params = cmaes_strategy(next(iter(pops.values())), P)
    t0 = time.perf_counter()
    st = es.init(jax.random.PRNGKey(0), jnp.zeros(P), params)
    x, st = es.ask(jax.random.PRNGKey(1), st, params)
    jax.block_until_ready(es.tell(jax.random.PRNGKey(2), x, jnp.zeros(x.shape[0]), st, params)[0])
    return time.perf_counter() - t0


def _small_compile_s() -> float:
    """One small host-side program's trace and compile [s]: the least of five fresh
    elementwise functions (the first pays for warming JAX's tracing machinery)."""
    import jax
    import jax.numpy as jnp

    best = math.inf
    for k in range(5):
        f = jax.jit(lambda a, b, k=k: jnp.where(a > b, a * b + k, a - b))
        t0 = time.perf_counter()
        jax.block_until_ready(f(jnp.ones(7 + k), jnp.zeros(7 + k)))
        best = min(best, time.perf_counter() - t0)
    return best
