"""Tuning configuration: the TOML schema and its validation.

It reuses the sweep schema where it can (``scenario``, ``seed``, ``[set]``,
``[sample."KEY"]`` with the sweep's distributions) and adds ``controller`` (one
law a run), ``n_train``/``n_test``, the ``[tune]`` table, ``[tune.params."KEY"]``
and ``[[tune.objective]]``. Every refusal is a :class:`ConfigError`: one line,
naming the key and what is allowed, before any compute.
"""

from __future__ import annotations

import dataclasses
import math

from .. import runspec as R
from . import defaults as D
from .._validate import sizes
from ..closed_loop import metric_names
from ..errors import ConfigError
from ..metrics import ALL_METRIC_NAMES
from ..runspec import number
from ..scenarios import (
    CONTROLLERS,
    STRUCTURAL,
    STRUCTURAL_NUMERIC,
    check_range,
    get_spec,
    getter,
    known_keys,
    structure,
    validate,
)

# The draw streams of the training and the held-out batches (``ehss_jax.runspec.draw``).
TRAIN, TEST = "train/", "test/"
# The tuning config's fields, (meaning, default): the parser's allowed keys and the reference's rows.
TOP_KEYS = R.fields(
    "name", "scenario",
    controller=("the one law tuned: bs_const, bs_tv, smc, smcd, adaptive, adaptive_contact", "the scenario's law"),
    seed=R.SHARED, set=R.SHARED, set_file=R.SHARED,
    sample=("the uncertainty the gains must hold against: `[sample.\"KEY\"]` distributions of numeric keys, "
            "drawn for the training and (another stream of the seed) the held-out draws", "{}"),
    n_train=("training draws, fixed for the whole run", "32"),
    n_test=("held-out draws, judged after the run only", "64"),
    tune=("the `[tune]` table (below)", "required"),
    hardware=R.SHARED, provenance=R.SHARED)
# The [tune] table's fields.
TUNE_KEYS = {
    "steps": ("the descent's steps when no budget is named", "50"),
    "optimizer": ("optax optimiser (adam adamw adabelief amsgrad lion nadam radam rmsprop sgd yogi lamb), bfgs or "
                  "trust_region", "derived: trust_region with a budget, else adam"),
    "learning_rate": ("step size, a fraction of the normalised box (the trust region: its initial radius), > 0",
                      "derived: the trust region's half spacing of the starts (0.05 to 0.5), else 0.05"),
    "schedule": ("learning-rate schedule: cosine or constant", "cosine"),
    "clip": ("global gradient-norm clip, > 0", "1.0"),
    "gradient": ("forward, reverse or auto (forward up to 4 gains)", "auto"),
    "phi_train": ("the surrogate's boundary layers [start, end], shrunk geometrically; or a table per phi key",
                  "none (the deployed law)"),
    "curriculum": ("increasing training horizons [s], equal shares of the steps, ending at sim.t_final", "[]"),
    "checkpoint_every": ("steps between checkpoints", "5"),
    "baseline": ("the gradient-free baseline run on the same budget: cmaes, random or none", "cmaes (random for cmaes)"),
    "fd_step": ("central-difference step of the gradient checks, a fraction of the box in (0, 0.5)", "1e-3"),
    "grad_outlier": ("drop a rollout's gradient above this multiple of the median nonzero one, >= 1", "100"),
    "params": ('`[tune.params."KEY"]`: the gains tuned, any numeric controller.* or observer.* key (fields below)',
               "required"),
    "objective": ("`[[tune.objective]]` terms: J = sum of weight x reduce(metric) over the draws (fields below)",
                  "required"),
    "method": ("auto (a race of the trust region and CMA-ES), gradient, guided_es, alpha "
               "(gradient-informed), cmaes or random (gradient-free)", "auto"),
    "budget": ("cost of the run in forward-pass equivalents (fpe) for every method, at most 1e8", "none (steps)"),
    "fpe_per_grad_rollout": ("pin a gradient rollout's cost in fpe, 1 to 1000", "measured in the run"),
    "zo_pairs": ("antithetic pairs of the zeroth-order estimates, 1 to 256", "derived: max(4, gains)"),
    "sigma": ("their perturbation, a fraction of the box in (0, 0.5] (the trust region: its radius's floor)",
              "derived: 0.01 for the trust region, else 0.05"),
    "chaos": ("measure the gradient's growth with the horizon at the initial gains: true or false", "true"),
    "starts": ("Sobol points of the box the gradient-informed methods start from the best of, 0 to 4096",
               "derived: what 20 % of the budget pays for (4 to 256), none without a budget"),
    "screen": ("rank the starts on this many training draws first (successive halving), 0 for none",
               "derived: a quarter of the training draws from 8 on"),
    "constraint": ("`[[tune.constraint]]` blocks: reduce(metric) <= max on the law as deployed (fields below)",
                   "none"),
    "front": ("`[tune.front]`: one constrained problem per limit, and the unconstrained one (fields below)", "none"),
    "penalty": ("the exact penalty's weight on a constraint's excess, in (0, 1e6]", "100"),
    "max_saturation": ("shorthand for a constraint mean(saturation_fraction) <= s, s in (0, 1]", "none"),
}
# A [tune.params."KEY"] table's fields.
PARAM_KEYS = {
    "low": ("lower bound, > 0 on a log scale", "required"),
    "high": ("upper bound, > low; bounds within +-1e30", "required"),
    "scale": ("log or linear: how the bounds map onto the normalised box", "log"),
    "init": ("starting value, inside [low, high]", "the scenario's value"),
}
# The fields of an objective term, a constraint and a front: a reduction of a metric.
REDUCTION_KEYS = {
    "metric": ("a metric with a gradient, measured on this scenario", "required"),
    "reduce": ("mean, max, quantile (q) or cvar (alpha) over the draws", "mean"),
    "alpha": ("cvar's worst fraction, 0 < alpha <= 1", "0.1"),
    "q": ("quantile's level, 0 <= q <= 1", "0.95"),
}
OBJECTIVE_KEYS = {**REDUCTION_KEYS, "weight": ("the term's weight, 0 < weight <= 1e12", "1.0")}
CONSTRAINT_KEYS = {**REDUCTION_KEYS, "max": ("the reduction's largest value, in the metric's unit, 1e-100 to 1e30", "required")}
FRONT_TUNE_KEYS = {**REDUCTION_KEYS, "limits": ("1 to 64 increasing limits, each 1e-100 to 1e30, in the metric's unit",
                                                "required")}
# optax optimisers that take a learning rate as their first argument; BFGS (quasi_newton.py); and
# the model-based trust region (trust_region.py), whose initial radius the learning rate is.
OPTIMIZERS = ("adam", "adamw", "adabelief", "amsgrad", "lion", "nadam", "radam", "rmsprop", "sgd", "yogi", "lamb", "bfgs",
              "trust_region")
REDUCES = ("mean", "max", "quantile", "cvar")
BASELINES = ("cmaes", "random", "none")
# The tuner's methods (``ehss_jax.tune.methods``): gradient-informed on the law as deployed, and the
# gradient-free searches a run may also use as its method (the best at equal cost on several shipped
# configs: README, "Tuning methods at equal cost").
TUNERS = ("auto", "gradient", "guided_es", "alpha", "cmaes", "random")
GRADIENTS = ("forward", "reverse", "auto")
SCHEDULES = ("constant", "cosine")
# Metrics with no useful gradient: settling_time is a last-crossing time (piecewise
# constant in the gains); the divergence flags are masks, not objectives.
NO_GRADIENT = ("settling_time", "diverged", "diverged_time", "diverged_cause", "theta_final")
# Keys a run may tune: the law's and the observer's numbers (gains, bounds, adaptation
# rates, bandwidths). The plant, reference and disturbance are what the gains must hold
# against, not design choices.
# The methods that evaluate the surrogate's gradient (and so need its cost measured).
GRADIENT_METHODS = ("gradient", "alpha", "guided_es", "auto")
TUNABLE_SECTIONS = ("controller", "observer")
# User numbers that reach the objective, its tables and figures: bounded, so that no run ends
# in an overflow after its compute (a weight of 1e308 made the objective infinite).
MAX_WEIGHT = 1e12
MAX_BOUND = 1e30
# The smallest limit a constraint or front may set: below it the relative violation overflows
# the objective (5e-324 made every objective infinite), and no measured metric is that small
# without being exactly zero.
MIN_LIMIT = 1e-100
# The largest budget [fpe]: the rollouts a run may plan (``ehss_jax._validate.MAX_ROLLOUTS``),
# weeks of this 2-core machine at the shipped configs' rate.
MAX_BUDGET = 100_000_000


@dataclasses.dataclass(frozen=True)
class Param:
    key: str
    low: float
    high: float
    scale: str  # "log" | "linear"
    init: float


@dataclasses.dataclass(frozen=True)
class Term:
    metric: str
    reduce: str
    level: float  # alpha for cvar, q for quantile, unused otherwise
    weight: float

    @property
    def label(self) -> str:
        if self.reduce == "cvar":
            return f"cvar{self.level:g}({self.metric})"
        if self.reduce == "quantile":
            return f"q{self.level:g}({self.metric})"
        return f"{self.reduce}({self.metric})"


def objective_unit(terms) -> str:
    """The objective's SI unit: the terms' shared unit, or each weighted term's where they
    differ (``m + 10 x A^2 s``: a sum a reader must weigh as the config did)."""
    from ..metrics import UNITS

    units = [UNITS.get(t.metric, "-") or "-" for t in terms]
    if len(set(units)) == 1:
        return units[0]
    return " + ".join(f"{t.weight:g} x {u}" if t.weight != 1 else u for t, u in zip(terms, units))


@dataclasses.dataclass(frozen=True)
class Constraint:
    """``reduce(metric) <= max`` on the law as deployed (``ehss_jax.tune.objective``)."""

    metric: str
    reduce: str
    level: float
    max: float

    label = Term.label


@dataclasses.dataclass(frozen=True)
class Front:
    """One constrained problem per limit of ``reduce(metric)``, and the unconstrained one."""

    metric: str
    reduce: str
    level: float
    limits: tuple

    label = Term.label

    def at(self, limit: float) -> Constraint:
        return Constraint(self.metric, self.reduce, self.level, float(limit))


@dataclasses.dataclass(frozen=True)
class TuneConfig:
    name: str
    scenario: str
    controller: str
    seed: int
    fixed: dict
    sample: dict
    n_train: int
    n_test: int
    steps: int
    optimizer: str
    learning_rate: float
    schedule: str  # "cosine": decays to 0 over the steps, so the last iterates settle
    clip: float
    gradient: str
    phi_train: dict  # key -> (start, end); empty: train on the deployed law
    curriculum: tuple  # horizons [s], the last the full one; empty: the full horizon throughout
    checkpoint_every: int
    baseline: str
    fd_step: float
    grad_outlier: float  # drop a rollout's gradient above this multiple of the median one's
    params: tuple  # Param, ...
    objective: tuple  # Term, ...
    text: str
    set_file: dict = dataclasses.field(default_factory=dict)  # the values a set file contributed
    method: str = "auto"  # one of TUNERS
    budget: int | None = None  # forward-pass equivalents for every method; None: the gradient's steps set it
    fpe_per_grad_rollout: float | None = None  # None: measured in the run
    zo_pairs: int = 4  # antithetic pairs of the zeroth-order estimates (alpha; guided_es's population / 2)
    sigma: float = 0.05  # their perturbation, a fraction of the normalised box
    chaos: bool = True  # measure the gradient's growth with the horizon at the initial gains
    starts: int = 0  # Sobol points of the box a gradient-informed method starts from the best of
    screen: int = 0  # training draws the starts are screened on first (0: every start on all of them)
    constraints: tuple = ()  # Constraint, ...
    front: Front | None = None
    penalty: float = 100.0  # rho of the exact penalty (ehss_jax.tune.objective)
    derived: tuple = ()  # the settings ehss_jax.tune.defaults derived (the table left them out)
    hardware: str = "ideal"  # the top-level profile, its keys in ``fixed`` (ehss_jax.hardware)

    @property
    def keys(self) -> list[str]:
        return [p.key for p in self.params]

    @property
    def uses_gradient(self) -> bool:
        """Whether the method or its baseline evaluates the surrogate's gradient."""
        return bool({self.method, self.baseline} & set(GRADIENT_METHODS))

    @property
    def limits(self) -> list[float]:
        """The constraints' maxima, in order."""
        return [c.max for c in self.constraints]

    def fingerprint(self) -> str:
        """Hash of everything that determines the result."""
        return R.fingerprint(self, ("text", "name", "checkpoint_every", "set_file", "hardware"))

    def loop_line(self) -> str:
        """The loop the run's numbers come from (:func:`ehss_jax.hardware.loop_line`)."""
        from ..hardware import loop_line

        return loop_line(self.hardware, self.fixed, list(self.sample), self.scenario)

    def t_final(self) -> float:
        return float(self.fixed.get("sim.t_final", get_spec(self.scenario).t_final))

    def horizon_at(self, step: int, steps: int | None = None) -> float:
        """The curriculum's horizon [s] at a step of ``steps`` (default ``self.steps``): equal
        shares of the steps per horizon."""
        if not self.curriculum:
            return self.t_final()
        i = min(step * len(self.curriculum) // (steps or self.steps), len(self.curriculum) - 1)
        return self.curriculum[i]

    def phi_at(self, step: int, steps: int | None = None) -> dict:
        """The training boundary layers at a step of ``steps``: geometric from start to end."""
        frac = min(step / max((steps or self.steps) - 1, 1), 1.0)
        return {k: s * (e / s) ** frac for k, (s, e) in self.phi_train.items()}


def _int(key, v, low=1):
    if isinstance(v, bool) or not isinstance(v, int) or v < low:
        raise ConfigError(f"{key}: {v!r}; allowed: an integer >= {low}")
    return v


def _choice(key, v, allowed):
    if not isinstance(v, str) or v not in allowed:
        raise ConfigError(f"{key}: {v!r} is unknown; allowed: {', '.join(allowed)}")
    return v


def load(path: str, set_file: str | None = None) -> TuneConfig:
    return parse(*R.read_config(path), set_file)


def parse(raw: dict, text: str = "", default_name: str = "tune", base_dir: str = ".",
          set_file: str | None = None) -> TuneConfig:
    R.check_top_keys(raw, TOP_KEYS)
    head = R.header(raw, default_name)
    spec = get_spec(head.scenario)
    controller = _choice("controller", raw.get("controller", spec.controller), tuple(CONTROLLERS))
    R.tables(raw, ("set", "sample", "tune"))
    n_train = _int("n_train", raw.get("n_train", 32))
    n_test = _int("n_test", raw.get("n_test", 64))
    fixed, sample, explicit, from_file = _fixed_and_sampled(raw, base_dir, set_file)
    tune = raw.get("tune")
    if not isinstance(tune, dict):
        raise ConfigError("tune: missing; add a [tune] table with steps, optimizer, learning_rate and "
                          "[tune.params.\"KEY\"] entries")
    opts = _options(tune, n_train)

    # The structure this run builds: fixed structural keys plus the law.
    struct = {k: v for k, v in fixed.items() if k in STRUCTURAL or k in STRUCTURAL_NUMERIC}
    struct["controller.kind"] = controller
    known = known_keys(spec, controller, struct.get("disturbance.kind"), struct.get("observer.kind"))
    for key in list(fixed) + list(sample):
        if key not in known:
            where = "sample" if key in sample else "set"
            raise ConfigError(f"{where}.{key}: not a key of scenario {spec.name} with controller {controller}; "
                              f"allowed: any 'ehss simulate --set' key of that structure")
    probe = dict(fixed, **{"controller.kind": controller})
    for key, s in sample.items():
        probe[key] = s["values"][0] if s["dist"] == "choice" else s.get("low", s.get("mean"))
    validate(spec.name, probe)
    scn = structure(spec.name, struct)

    params = _params(tune.get("params"), known, fixed, sample, explicit, scn, controller, spec.name)
    # The settings the table leaves out, derived from the problem (ehss_jax.tune.defaults), then
    # checked as if written.
    derived = D.derive({k: tune[k] for k in D.DERIVED if k in tune}, len(params), n_train, opts["budget"],
                       opts["method"])
    if derived:
        opts = _options({**tune, **derived}, n_train)
    phi_train = _phi_train(tune.get("phi_train"), known, params, controller)
    curriculum = _curriculum(tune.get("curriculum", []), fixed, spec)
    measured = set(metric_names(scn))
    terms = objective_terms(tune.get("objective"), measured)
    constraints = _constraints(tune.get("constraint"), measured) + _max_saturation(tune.get("max_saturation"))
    front = _front(tune.get("front"), measured)

    n_steps = opts["steps"]
    sizes(n_train + n_test, 1, (n_train + n_test) * n_steps, 0)
    # The training and held-out draws pass the sweep's checks: ranges and the true plant.
    for stream, n in ((TRAIN, n_train), (TEST, n_test)):
        R.check_draws(fixed, R.draw(sample, head.seed, n, stream))
    cfg = TuneConfig(head.name, spec.name, controller, head.seed, fixed, sample, n_train, n_test,
                     phi_train=phi_train, curriculum=curriculum, params=tuple(params), objective=tuple(terms),
                     text=text, set_file=dict(from_file), constraints=tuple(constraints), front=front,
                     derived=tuple(sorted(derived)), hardware=raw.get("hardware", "ideal"), **opts)
    check_budget(cfg, (cfg.method,))
    return cfg


def check_budget(cfg: TuneConfig, methods, n: int | None = None, label: str = "tune.budget") -> None:
    """Refuse a ``budget`` below what one of ``methods`` must spend on ``n`` training draws
    (default the config's) before it can stop (:func:`ehss_jax.tune.methods.minimum_budget`):
    it would be overspent, not honoured."""
    if cfg.budget is None:
        return
    from .methods import minimum_budget

    n = cfg.n_train if n is None else n
    need = {m: minimum_budget(m, cfg, n) for m in methods}
    worst = max(need, key=need.get)
    if cfg.budget < need[worst]:
        raise ConfigError(f"{label}: {cfg.budget} fpe is less than {worst} spends before it can stop "
                          f"({need[worst]:g} fpe: its start and one {'step' if worst in ('gradient', 'alpha') else 'generation'} "
                          f"on {n} training draws); allowed: at least {math.ceil(need[worst])}")


def _fixed_and_sampled(raw: dict, base_dir: str, set_file: str | None) -> tuple:
    """``(fixed, sample, explicit [set], set file's values)``; a sampled key wins over a set file."""
    setv, from_file = R.merged_set(raw, base_dir, set_file)
    fixed = {}
    for key, v in setv.items():
        if key == "controller.kind":
            raise ConfigError("set.controller.kind: name the law with the top-level 'controller' key")
        fixed[key] = R.value(key, v)
        if key not in STRUCTURAL:
            check_range(key, fixed[key])
    sample = R.samples(raw.get("sample"), lambda section, key: None, structural=False)
    explicit = raw.get("set") or {}
    overlap = set(explicit) & set(sample)
    if overlap:
        raise ConfigError(f"set.{sorted(overlap)[0]}: also sampled; a key is either fixed or sampled")
    fixed = {k: v for k, v in fixed.items() if k not in sample}
    return fixed, sample, explicit, from_file


def _options(tune: dict, n_train: int) -> dict:
    """The ``[tune]`` table's scalar options, each checked."""
    bad = set(tune) - set(TUNE_KEYS)
    if bad:
        raise ConfigError(f"tune.{sorted(bad)[0]}: unknown key; allowed: {', '.join(TUNE_KEYS)}")
    steps = _int("tune.steps", tune.get("steps", 50))
    optimizer = _choice("tune.optimizer", tune.get("optimizer", "adam"), OPTIMIZERS)
    lr = number("tune.learning_rate", tune.get("learning_rate", 0.05))
    if lr <= 0:
        raise ConfigError(f"tune.learning_rate: {lr:g}; allowed: > 0 (in units of the normalised box)")
    schedule = _choice("tune.schedule", tune.get("schedule", "cosine"), SCHEDULES)
    clip = number("tune.clip", tune.get("clip", 1.0))
    if clip <= 0:
        raise ConfigError(f"tune.clip: {clip:g}; allowed: > 0 (largest gradient norm)")
    gradient = _choice("tune.gradient", tune.get("gradient", "auto"), GRADIENTS)
    ckpt = _int("tune.checkpoint_every", tune.get("checkpoint_every", 5))
    fd_step = number("tune.fd_step", tune.get("fd_step", 1e-3))
    if not 0 < fd_step < 0.5:
        raise ConfigError(f"tune.fd_step: {fd_step:g}; allowed: 0 < fd_step < 0.5 (of the normalised box)")
    outlier = number("tune.grad_outlier", tune.get("grad_outlier", 100.0))
    if outlier < 1:
        raise ConfigError(f"tune.grad_outlier: {outlier:g}; allowed: >= 1 (a multiple of the median rollout's "
                          "gradient norm)")
    method = _choice("tune.method", tune.get("method", "auto"), TUNERS)
    # CMA-ES is the baseline of every other method; a CMA-ES run is compared with random search.
    baseline = _choice("tune.baseline", tune.get("baseline", "random" if method == "cmaes" else "cmaes"), BASELINES)
    budget = tune.get("budget")
    if budget is not None:
        budget = _int("tune.budget", budget)
        if budget > MAX_BUDGET:
            shown = f"{budget:.3g}" if budget < 1e20 else f"a {len(str(budget))}-digit integer of"
            raise ConfigError(f"tune.budget: {shown} fpe; allowed: at most {MAX_BUDGET:.0e} (a forward-pass "
                              "equivalent is one rollout; that many is weeks of compute here)")
    ratio = tune.get("fpe_per_grad_rollout")
    if ratio is not None:
        ratio = number("tune.fpe_per_grad_rollout", ratio)
        if not 1 <= ratio <= 1e3:
            raise ConfigError(f"tune.fpe_per_grad_rollout: {ratio:g}; allowed: 1 to 1000 (a gradient rollout's cost "
                              "in forward rollouts; omit it to measure it in the run)")
    pairs = _int("tune.zo_pairs", tune.get("zo_pairs", 4))
    if pairs > 256:
        raise ConfigError(f"tune.zo_pairs: {pairs}; allowed: 1 to 256")
    sigma = number("tune.sigma", tune.get("sigma", 0.05))
    if not 0 < sigma <= 0.5:
        raise ConfigError(f"tune.sigma: {sigma:g}; allowed: 0 < sigma <= 0.5 (of the normalised box)")
    chaos = tune.get("chaos", True)
    if not isinstance(chaos, bool):
        raise ConfigError(f"tune.chaos: {chaos!r}; allowed: true or false")
    penalty = number("tune.penalty", tune.get("penalty", 100.0))
    if not 0 < penalty <= 1e6:
        raise ConfigError(f"tune.penalty: {penalty:g}; allowed: 0 < penalty <= 1e6 (the exact penalty's weight on the "
                          "constraints' relative violation; it must exceed the objective's elasticity to the limit)")
    if optimizer == "trust_region" and not sigma <= lr <= 0.5:
        raise ConfigError(f"tune.learning_rate: {lr:g} with optimizer = \"trust_region\"; allowed: sigma = "
                          f"{sigma:g} to 0.5 (the initial trust radius, a fraction of the normalised box; "
                          "sigma is its floor)")
    if baseline == method:
        raise ConfigError(f"tune.baseline: {method} is also the method; allowed: "
                          f"{', '.join(b for b in BASELINES if b != method)}")
    starts = tune.get("starts", 0)
    if isinstance(starts, bool) or not isinstance(starts, int) or not 0 <= starts <= 4096:
        raise ConfigError(f"tune.starts: {starts!r}; allowed: an integer from 0 to 4096 (Sobol points of the box "
                          "the gradient-informed methods start from the best of)")
    screen = tune.get("screen", 0)
    if isinstance(screen, bool) or not isinstance(screen, int) or screen < 0:
        raise ConfigError(f"tune.screen: {screen!r}; allowed: 0 (no screen) or a number of training draws from 1 "
                          "to n_train - 1 to rank the starts on first")
    if screen >= n_train:
        raise ConfigError(f"tune.screen: {screen} of n_train = {n_train} training draws; allowed: 0 (no screen) "
                          f"or 1 to {n_train - 1}")
    if screen and not starts:
        raise ConfigError(f"tune.screen: {screen} without tune.starts; allowed: a screen only with starts >= 1 "
                          "(it ranks the explored starts)")
    return dict(steps=steps, optimizer=optimizer, learning_rate=lr, schedule=schedule, clip=clip, gradient=gradient,
                checkpoint_every=ckpt, baseline=baseline, fd_step=fd_step, grad_outlier=outlier, method=method,
                budget=budget, fpe_per_grad_rollout=ratio, zo_pairs=pairs, sigma=sigma, chaos=chaos, starts=starts,
                screen=screen, penalty=penalty)


def _params(params_raw, known, fixed, sample, explicit, scn, controller, scenario) -> list:
    """The tuned keys and their boxes; a set file's value for a tuned key is its init only."""
    if not isinstance(params_raw, dict) or not params_raw:
        raise ConfigError("tune.params: missing; add at least one [tune.params.\"KEY\"] table with low and high")
    params = []
    for key, p in params_raw.items():
        section = key.split(".")[0]
        if key not in known or key in STRUCTURAL or key in STRUCTURAL_NUMERIC or section not in TUNABLE_SECTIONS:
            tunable = sorted(k for k in known if k.split(".")[0] in TUNABLE_SECTIONS and k not in STRUCTURAL
                             and k != "sensor.seed")
            raise ConfigError(f"tune.params.{key}: not a numeric gain of {controller} on {scenario}; "
                              f"allowed: {', '.join(tunable)}")
        if key in sample or key in explicit:
            raise ConfigError(f"tune.params.{key}: also under [set] or [sample]; a key is tuned, fixed or sampled")
        if not isinstance(p, dict):
            raise ConfigError(f"tune.params.{key}: expected a table {{low = ..., high = ...}}")
        extra = set(p) - set(PARAM_KEYS)
        if extra:
            raise ConfigError(f"tune.params.{key}.{sorted(extra)[0]}: unknown; allowed: {', '.join(PARAM_KEYS)}")
        if "low" not in p or "high" not in p:
            raise ConfigError(f"tune.params.{key}: needs low and high")
        low, high = number(f"tune.params.{key}.low", p["low"]), number(f"tune.params.{key}.high", p["high"])
        if not low < high:
            raise ConfigError(f"tune.params.{key}: low must be below high (got {low:g}, {high:g})")
        if max(abs(low), abs(high)) > MAX_BOUND:
            raise ConfigError(f"tune.params.{key}: [{low:g}, {high:g}]; allowed: bounds within +-{MAX_BOUND:g}")
        scale = _choice(f"tune.params.{key}.scale", p.get("scale", "log"), ("log", "linear"))
        if scale == "log" and low <= 0:
            raise ConfigError(f"tune.params.{key}.low: {low:g}; allowed: > 0 on a log scale (or scale = \"linear\")")
        check_range(key, [low, high])
        default = fixed.get(key, float(getter(key)(scn)))
        init = number(f"tune.params.{key}.init", p.get("init", default))
        if not low <= init <= high:
            raise ConfigError(f"tune.params.{key}.init: {init:g} lies outside [{low:g}, {high:g}]; allowed: "
                              "an init within the bounds (the default is the scenario's value)")
        fixed.pop(key, None)
        params.append(Param(key, low, high, scale, init))
    return params


def _phi_train(pt, known, params, controller) -> dict:
    """``key -> (start, end)`` of each boundary layer trained on and continued to the end."""
    phi_train = {}
    if pt is None:
        return phi_train
    items = pt.items() if isinstance(pt, dict) else [("controller.phi", pt)]
    for key, v in items:
        label = "tune.phi_train" + (f".{key}" if isinstance(pt, dict) else "")
        if not isinstance(v, list) or len(v) != 2:
            raise ConfigError(f"{label}: {v!r}; allowed: [start, end], boundary layers > 0")
        s, e = number(label, v[0]), number(label, v[1])
        if s <= 0 or e <= 0:
            raise ConfigError(f"{label}: [{s:g}, {e:g}]; allowed: [start, end], boundary layers > 0")
        if key not in known or not key.split(".")[-1].startswith("phi"):
            phis = sorted(k for k in known if k.split(".")[-1].startswith("phi"))
            raise ConfigError(f"{label}: {key} is not a boundary layer of {controller}; allowed: "
                              f"{', '.join(phis)}")
        if key in (p.key for p in params):
            raise ConfigError(f"{label}: {key} is also tuned; a boundary layer is tuned or continued")
        phi_train[key] = (s, e)
    return phi_train


def _curriculum(curriculum, fixed, spec) -> tuple:
    """Increasing horizons [s] ending at ``sim.t_final`` (empty: the full horizon throughout)."""
    if not isinstance(curriculum, list):
        raise ConfigError("tune.curriculum: expected a list of horizons [s] ending at sim.t_final")
    curriculum = tuple(number("tune.curriculum", h) for h in curriculum)
    ts = float(fixed.get("sim.ts", spec.ts))
    tf = float(fixed.get("sim.t_final", spec.t_final))
    if curriculum:
        if any(h < ts for h in curriculum) or list(curriculum) != sorted(curriculum) or \
                not math.isclose(curriculum[-1], tf):
            raise ConfigError(f"tune.curriculum: {list(curriculum)}; allowed: increasing horizons >= sim.ts "
                              f"ending at sim.t_final = {tf:g}")
    return curriculum


def _reduction(label: str, t: dict, allowed: list, extra_keys: tuple, what: str) -> tuple[str, str, float]:
    """``(metric, reduce, level)`` of an objective term, constraint or front table."""
    if not isinstance(t, dict):
        raise ConfigError(f"{label}: expected a table with {what}")
    extra = set(t) - {*REDUCTION_KEYS, *extra_keys}
    if extra:
        raise ConfigError(f"{label}.{sorted(extra)[0]}: unknown; allowed: {', '.join([*REDUCTION_KEYS, *extra_keys])}")
    metric = t.get("metric")
    if metric not in allowed:
        why = " has no gradient" if metric in NO_GRADIENT else " is unknown or not measured here"
        raise ConfigError(f"{label}.metric: {metric!r}{why}; allowed: {', '.join(allowed)}")
    red = _choice(f"{label}.reduce", t.get("reduce", "mean"), REDUCES)
    level = 0.0
    if red == "cvar":
        level = number(f"{label}.alpha", t.get("alpha", 0.1))
        if not 0 < level <= 1:
            raise ConfigError(f"{label}.alpha: {level:g}; allowed: 0 < alpha <= 1 (the worst fraction)")
    elif red == "quantile":
        level = number(f"{label}.q", t.get("q", 0.95))
        if not 0 <= level <= 1:
            raise ConfigError(f"{label}.q: {level:g}; allowed: 0 <= q <= 1")
    for other in ("alpha", "q"):
        if other in t and not (red == "cvar" and other == "alpha" or red == "quantile" and other == "q"):
            raise ConfigError(f"{label}.{other}: only for reduce = "
                              f"\"{'cvar' if other == 'alpha' else 'quantile'}\"")
    return metric, red, level


def saved_reduction(label: str, fr: dict, measured: set | None = None) -> tuple[str, str, float]:
    """``(metric, reduce, level)`` of a front's saved ``[front]`` table (what
    :func:`ehss_jax.tune.front.point_gains_toml` writes: ``level`` is the cvar's alpha or the
    quantile's q, 0 otherwise), checked as the ``[tune.front]`` that wrote it was."""
    red = fr.get("reduce")
    if red not in REDUCES:
        raise ConfigError(f"{label}.reduce: {red!r}; allowed: {', '.join(REDUCES)}")
    level = fr.get("level")
    if red not in ("cvar", "quantile"):
        if level != 0:
            raise ConfigError(f"{label}.level: {level!r}; allowed: 0 for reduce = {red!r} (a level is a cvar's alpha "
                              "or a quantile's q)")
        table = {"metric": fr.get("metric"), "reduce": red}
    else:
        if not isinstance(level, (int, float)) or isinstance(level, bool) or not math.isfinite(level):
            raise ConfigError(f"{label}.level: {level!r}; allowed: a finite number (the "
                              f"{'cvar alpha, 0 < alpha <= 1' if red == 'cvar' else 'quantile q, 0 <= q <= 1'})")
        table = {"metric": fr.get("metric"), "reduce": red, ("alpha" if red == "cvar" else "q"): level}
    return _reduction(label, table, _allowed(set(ALL_METRIC_NAMES) if measured is None else measured), (),
                      "metric, reduce and level")


def _allowed(measured: set) -> list:
    return [m for m in ALL_METRIC_NAMES if m in measured and m not in NO_GRADIENT]


UNCONSTRAINED = "unconstrained"  # the name of a front's point without a limit


def limit_name(limit: float) -> str:
    """A front point's name in file names: ``100``, ``0.3``, ``1e05``; ``unconstrained`` for inf."""
    return UNCONSTRAINED if math.isinf(limit) else format(limit, "g").replace("+", "")


def limit_value(label: str, v) -> float:
    """A constraint's or front's limit: a finite number in ``[MIN_LIMIT, MAX_BOUND]`` (an integer
    too large for a float included, refused not crashed; a denormal limit can never be met)."""
    ok = not isinstance(v, bool) and isinstance(v, (int, float))
    if ok:
        try:
            f = float(v)
        except OverflowError:
            ok = False
    if not ok or not math.isfinite(f) or not MIN_LIMIT <= f <= MAX_BOUND:
        raise ConfigError(f"{label}: {v if not isinstance(v, int) or abs(v) < 1e20 else 'a ' + str(len(str(v))) + '-digit integer'!r}; "
                          f"allowed: a number from {MIN_LIMIT:g} to {MAX_BOUND:g} (the constrained reduction's largest "
                          "value, in the metric's unit)")
    return f


def objective_terms(obj_raw, measured: set) -> list:
    """The ``[[tune.objective]]`` terms: a metric with a gradient, its reduction and weight."""
    if not isinstance(obj_raw, list) or not obj_raw:
        raise ConfigError("tune.objective: missing; add [[tune.objective]] terms with metric, reduce and weight")
    terms = []
    for i, t in enumerate(obj_raw):
        label = f"tune.objective[{i}]"
        metric, red, level = _reduction(label, t, _allowed(measured), ("weight",), "metric, reduce and weight")
        w = number(f"{label}.weight", t.get("weight", 1.0))
        if not 0 < w <= MAX_WEIGHT:
            raise ConfigError(f"{label}.weight: {w:g}; allowed: 0 < weight <= {MAX_WEIGHT:g} (the tuner minimises; "
                              "a larger weight overflows the objective's tables and figures)")
        terms.append(Term(metric, red, level, w))
    return terms


def _constraints(raw, measured: set) -> list:
    """The ``[[tune.constraint]]`` blocks: ``reduce(metric) <= max``."""
    if raw is None:
        return []
    if not isinstance(raw, list):
        raise ConfigError("tune.constraint: expected [[tune.constraint]] blocks with metric, reduce and max")
    out = []
    for i, t in enumerate(raw):
        label = f"tune.constraint[{i}]"
        metric, red, level = _reduction(label, t, _allowed(measured), ("max",), "metric, reduce and max")
        if "max" not in t:
            raise ConfigError(f"{label}.max: missing; allowed: a number > 0 (the reduction's largest value)")
        out.append(Constraint(metric, red, level, limit_value(f"{label}.max", t["max"])))
    return out


def _max_saturation(v) -> list:
    """``[tune] max_saturation = s``: shorthand for ``[[tune.constraint]]`` with ``metric =
    "saturation_fraction"``, ``reduce = "mean"``, ``max = s`` (the mean share of sample periods
    with the valve saturated)."""
    if v is None:
        return []
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 < v <= 1:
        raise ConfigError(f"tune.max_saturation: {v!r}; allowed: a number in (0, 1] (the largest mean share of "
                          "sample periods with the valve saturated)")
    return [Constraint("saturation_fraction", "mean", 0.0, float(v))]


def _front(raw, measured: set) -> Front | None:
    """``[tune.front]``: a metric, its reduction and the increasing limits of one front."""
    if raw is None:
        return None
    metric, red, level = _reduction("tune.front", raw, _allowed(measured), ("limits",), "metric, reduce and limits")
    limits = raw.get("limits")
    if not isinstance(limits, list) or not limits or len(limits) > 64:
        raise ConfigError(f"tune.front.limits: {limits!r}; allowed: a list of 1 to 64 numbers > 0")
    vals = tuple(limit_value(f"tune.front.limits[{i}]", v) for i, v in enumerate(limits))
    if list(vals) != sorted(set(vals)):
        raise ConfigError(f"tune.front.limits: {list(vals)}; allowed: increasing, each once")
    names = [limit_name(v) for v in vals]
    dup = next((n for n in names if names.count(n) > 1), None)
    if dup is not None:
        raise ConfigError(f"tune.front.limits: two limits are both named {dup!r} in the front's files "
                          f"({', '.join(repr(v) for v, n in zip(vals, names) if n == dup)}); allowed: limits that "
                          "differ in their first six significant digits")
    return Front(metric, red, level, vals)
