"""Evolution of the polynomial basis of the decision surface (paper §4.2, SPEC §5).

The EA searches the genes of P(K) = c_0 + sum_i c_i phi_i(K) (see ``foothold.basis``); for each
candidate genome the coefficients c come from the float64 Gram least squares on the training pf
points, and the fitness is the paper's sum of distances sum |P(pf) - r| over them
(``foothold.fitness``). A whole
population is scored in one ``vmap``; generations run in jitted ``lax.scan`` chunks, all in one
``jax.enable_x64`` scope (MJX elsewhere in the process stays float32).

Strategies, by name (all with evosax's ask/tell interface):
- ``"paper"``: the paper's GA. A gene (one phi_i) is the unit: mutation redraws all its a, b and
  types; two-point crossover over the gene sequence; tournament selection with elitism; a and b
  drawn inside bounds (a from the normalised K range, b small and positive).
- ``"cma_es"``, ``"simple_ga"``, ``"open_es"``: stock evosax strategies on a relaxed continuous
  encoding, x in [0, 1]^(m d 3) -> type floor(3 x), a and b scaled into their bounds.

Beyond the paper (SPEC §5): the number of genes m is chosen among candidates by held-out error
(or AIC); train and held-out errors are reported side by side; an optax refinement of a and b
(types and power exponents fixed) is kept only when it lowers the held-out error. The EA state is
checkpointed atomically after every chunk, so an interrupted fit resumes where it stopped.
"""

from __future__ import annotations

import dataclasses
import functools
import json
from pathlib import Path
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from foothold import basis, interrupts, runs
from foothold.basis import EXP, DecisionSurface, FeatureBounds, Genes
from foothold.bounds import check_float, check_int, check_ints, check_memory, field_error
from foothold.cells import PfPoints, cell_means
from foothold.fitness import FitData, genome_errors, make_fit_data, population_fitness

STRATEGIES = ("paper", "cma_es", "simple_ga", "open_es")
CELL_WEIGHTS = ("uniform", "count", "sqrt_count")
MAX_GENES = 256  # structural cap on m; check_fit_size holds m to what the pf points determine
MAX_BINS = 1024  # per feature; check_fit_size holds bins**d to memory
MAX_POPULATION = 65_536


class EvolveError(ValueError):
    """A fit cannot run as configured (unknown strategy, bad sizes, stale checkpoint, ...)."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class EvolveConfig:
    strategy: str = "paper"
    population: int = 256
    generations: int = 300  # rounded up to a whole number of chunks
    chunk: int = 25  # generations per jitted scan (and per checkpoint)
    n_genes: tuple[int, ...] = (4, 6, 8, 10, 12)  # candidates for m
    selection: str = "heldout"  # "heldout" (mean |error| on held-out pf) or "aic"
    # pf point weights: "uniform" (the paper), "count", "sqrt_count". sqrt_count by default: the
    # cells of a sweep hold 3 to thousands of samples, and with equal weights the fit traded
    # the dense flat cells (P = -0.04 there, below any slippage) for sparse corner cells
    # (docs/design/learning.md, "Weights and grid")
    cell_weights: str = "sqrt_count"
    holdout: float = 0.2  # share of pf points held out
    a_bound: float = 1.5  # |a| <= a_bound, in normalised feature units (K range = [-1, 1])
    b_max: float = 3.49  # 0 <= b <= b_max: power exponents round(b) in 0..3
    mutation_rate: float = 0.1  # per gene, paper GA
    crossover_rate: float = 0.9  # per child, paper GA
    tournament: int = 3
    elite: int = 2
    relaxed_std: float = 0.15  # initial/mutation std of the stock strategies on [0, 1]
    refine_steps: int = 300  # optax Adam steps on a, b; 0 switches the refinement off
    refine_lr: float = 0.01
    max_condition: float = basis.DEFAULT_MAX_CONDITION
    bins: int | tuple[int, ...] = 12  # cell-means grid per feature (paper Fig. 6)
    min_count: int = 3
    # weight of the slippage P predicts below 0 on the support cells (cells.SUPPORT_BINS of a pf
    # point) in the fitness and in the choice of m; 0 is the paper's fitness (docs/design/learning.md)
    negative_weight: float = 10.0
    # the grid spans each feature's [q, 1 - q] sample quantiles (0: the full sample range); the
    # 0.5 % most extreme samples per side stretched the grid over cells holding next to nothing
    bounds_quantile: float = 0.005
    seed: int = 0

    def __post_init__(self) -> None:
        err = EvolveError
        if self.strategy not in STRATEGIES:
            raise field_error(err, "strategy", f"must be one of {STRATEGIES}, got {self.strategy!r}")
        if self.cell_weights not in CELL_WEIGHTS:
            raise field_error(err, "cell_weights", f"must be one of {CELL_WEIGHTS}, got {self.cell_weights!r}")
        if self.selection not in ("heldout", "aic"):
            raise field_error(err, "selection", f"must be 'heldout' or 'aic', got {self.selection!r}")
        check_int(self.population, "population", error=err, low=4, high=MAX_POPULATION)
        if self.population % 2:
            raise field_error(err, "population", f"must be even, got {self.population}")
        check_int(self.generations, "generations", error=err, low=1, high=1_000_000)
        check_int(self.chunk, "chunk", error=err, low=1, high=100_000)
        check_ints(self.n_genes, "n_genes", (1, 64), error=err, low=1, high=MAX_GENES)
        check_float(self.holdout, "holdout", error=err, low=0.0, high=1.0)
        if self.holdout == 1.0:
            raise field_error(err, "holdout", "must be below 1: some pf points must train the fit")
        check_float(self.negative_weight, "negative_weight", error=err, low=0.0, high=1e6)
        check_float(self.bounds_quantile, "bounds_quantile", error=err, low=0.0, high=0.5)
        if self.bounds_quantile == 0.5:
            raise field_error(err, "bounds_quantile", "must be below 0.5: the grid needs a range")
        if self.selection == "heldout" and self.holdout == 0:
            raise field_error(err, "holdout", "must be > 0 for selection 'heldout'")
        check_float(self.a_bound, "a_bound", error=err, low=0.0, high=100.0, low_open=True)
        check_float(self.b_max, "b_max", error=err, low=0.0, high=10.0, low_open=True)
        check_float(self.mutation_rate, "mutation_rate", error=err, low=0.0, high=1.0)
        check_float(self.crossover_rate, "crossover_rate", error=err, low=0.0, high=1.0)
        check_int(self.tournament, "tournament", error=err, low=1, high=self.population)
        check_int(self.elite, "elite", error=err, low=0, high=self.population - 1)
        check_float(self.relaxed_std, "relaxed_std", error=err, low=0.0, high=1.0, low_open=True)
        check_int(self.refine_steps, "refine_steps", error=err, low=0, high=1_000_000)
        check_float(self.refine_lr, "refine_lr", error=err, low=0.0, high=1.0, low_open=True)
        check_float(self.max_condition, "max_condition", error=err, low=1.0, high=1e300, low_open=True)
        if isinstance(self.bins, (tuple, list)):
            check_ints(self.bins, "bins", (1, 3), error=err, low=1, high=MAX_BINS)
        else:
            check_int(self.bins, "bins", error=err, low=1, high=MAX_BINS)
        check_int(self.min_count, "min_count", error=err, low=1, high=1_000_000_000)
        check_int(self.seed, "seed", error=err, low=0, high=2**32 - 1)


# A small EA for the quick presets of `foothold run` and `foothold reproduce` (a 2-core CPU)
QUICK_EVOLVE = EvolveConfig(population=64, generations=50, chunk=25, n_genes=(4, 6), refine_steps=100,
                            bins=8, min_count=2)


def check_fit_size(pf: PfPoints, config: EvolveConfig) -> None:
    """Refuses, before anything is compiled, candidate gene counts m that the pf points cannot
    determine (m + 1 coefficients need at least m + 2 training points, one degree of freedom
    left, else the fit interpolates the points: train error 0, nothing learned) and sizes whose
    fitness arrays would not fit in memory (``foothold.bounds.memory_budget``)."""
    k, d = len(pf.mean), len(pf.edges)
    n_held = int(round(config.holdout * k)) if config.holdout > 0 else 0
    n_train = k - n_held
    m = max(config.n_genes)
    if m + 2 > n_train:
        raise field_error(EvolveError, "n_genes", (
            f"m = {m} needs at least {m + 2} training pf points (m + 1 coefficients and one left "
            f"over); the data give {n_train} ({k} pf points, {n_held} held out, bins {config.bins}, "
            f"min_count {config.min_count}): choose m <= {max(n_train - 2, 0)}, or give the fit more pf "
            f"points (more samples, fewer bins, a smaller min_count)"))
    levels = max(len(e) - 1 for e in pf.edges)
    grid, genes = fit_memory_bytes(d, levels, config.population, m)
    check_memory(grid + genes, "bins" if grid > genes else "n_genes",
                 f"the fitness of {config.population} genomes of m = {m} on a {levels}^{d} cell grid",
                 error=EvolveError)


def fit_memory_bytes(d: int, levels: int, population: int, m: int) -> tuple[float, float]:
    """Bytes the EA's fitness (``foothold.fitness.genome_errors``) holds at its peak for a
    population of genomes of m genes on a levels**d grid, float64 with XLA's intermediates
    counted twice, as (per-cell part: the pf grid and the errors on it, per-gene part: the pair
    products and their grid contraction of ``basis.grid_gram``, the Gram systems)."""
    n = m + 1
    pairs = n * (n + 1) / 2
    cells = float(levels) ** d
    per_cell = 3 * cells + 3 * population * cells
    per_gene = population * pairs * (d * levels + 2 * float(levels) ** (d - 1) + levels) + 4 * population * n * n
    return 2 * 8 * per_cell, 2 * 8 * per_gene


# --- the paper's GA on the ask/tell interface ----------------------------------------------


@struct.dataclass
class PaperGAState:
    population: Genes
    fitness: jax.Array
    best_solution: Genes
    best_fitness: jax.Array
    generation_counter: jax.Array


@struct.dataclass
class PaperGAParams:
    mutation_rate: float
    crossover_rate: float
    a_bound: float
    b_max: float


class PaperGA:
    """Belter's GA: genes are the units of crossover (two-point) and mutation (full redraw)."""

    def __init__(self, population_size: int, n_genes: int, n_features: int, *, tournament: int = 3, elite: int = 2):
        self.population_size, self.n_genes, self.n_features = population_size, n_genes, n_features
        self.tournament, self.elite = tournament, elite

    def random_genes(self, key, shape, params: PaperGAParams) -> Genes:
        k_kind, k_a, k_b = jax.random.split(key, 3)
        full = (*shape, self.n_features)
        return Genes(
            jax.random.randint(k_kind, full, 0, EXP + 1).astype(jnp.int32),
            jax.random.uniform(k_a, full, minval=-params.a_bound, maxval=params.a_bound),
            jax.random.uniform(k_b, full, minval=0.0, maxval=params.b_max),
        )

    def init(self, key, population: Genes, fitness, params: PaperGAParams) -> PaperGAState:
        best = jnp.argmin(fitness)
        return PaperGAState(
            population=population,
            fitness=fitness,
            best_solution=jax.tree.map(lambda x: x[best], population),
            best_fitness=fitness[best],
            generation_counter=jnp.asarray(0),
        )

    def ask(self, key, state: PaperGAState, params: PaperGAParams) -> tuple[Genes, PaperGAState]:
        P, M = self.population_size, self.n_genes
        k_sel, k_cut, k_cross, k_mut, k_new = jax.random.split(key, 5)
        entrants = jax.random.randint(k_sel, (P, 2, self.tournament), 0, P)
        winners = jnp.take_along_axis(
            entrants, jnp.argmin(state.fitness[entrants], axis=-1)[..., None], axis=-1
        )[..., 0]
        mother = jax.tree.map(lambda x: x[winners[:, 0]], state.population)
        father = jax.tree.map(lambda x: x[winners[:, 1]], state.population)
        # Two-point crossover: genes [lo, hi) come from the second parent.
        cuts = jnp.sort(jax.random.randint(k_cut, (P, 2), 0, M + 1), axis=1)
        pos = jnp.arange(M)[None]
        from_father = (pos >= cuts[:, :1]) & (pos < cuts[:, 1:]) & (
            jax.random.uniform(k_cross, (P, 1)) < params.crossover_rate
        )
        child = jax.tree.map(lambda m, f: jnp.where(from_father[..., None], f, m), mother, father)
        # Mutation redraws every a, b and type of a gene.
        mutate = jax.random.uniform(k_mut, (P, M)) < params.mutation_rate
        fresh = self.random_genes(k_new, (P, M), params)
        child = jax.tree.map(lambda c, n: jnp.where(mutate[..., None], n, c), child, fresh)
        # Elitism: the best genomes so far pass unchanged.
        elite_idx = jnp.argsort(state.fitness)[: self.elite]
        child = jax.tree.map(lambda c, p: c.at[: self.elite].set(p[elite_idx]), child, state.population)
        return child, state

    def tell(self, key, population: Genes, fitness, state: PaperGAState, params: PaperGAParams):
        best = jnp.argmin(fitness)
        better = fitness[best] < state.best_fitness
        state = state.replace(
            population=population,
            fitness=fitness,
            best_solution=jax.tree.map(
                lambda new, old: jnp.where(better, new[best], old), population, state.best_solution
            ),
            best_fitness=jnp.where(better, fitness[best], state.best_fitness),
            generation_counter=state.generation_counter + 1,
        )
        return state, {"best_fitness": state.best_fitness}


# --- strategies behind one interface --------------------------------------------------------


class _Strategy(NamedTuple):
    init: Callable  # key -> state (evaluates the initial population where the strategy needs it)
    step: Callable  # (state, key) -> (state, best fitness of the generation)
    best: Callable  # state -> (Genes, fitness)


def _decode_relaxed(x, n_genes: int, n_features: int, config: EvolveConfig) -> Genes:
    u = jnp.clip(x.reshape(*x.shape[:-1], n_genes, n_features, 3), 0.0, 1.0)
    kind = jnp.minimum(jnp.floor(3.0 * u[..., 0]), 2).astype(jnp.int32)
    return Genes(kind, config.a_bound * (2.0 * u[..., 1] - 1.0), config.b_max * u[..., 2])


@functools.lru_cache(maxsize=16)
def _strategy(config: EvolveConfig, n_genes: int, n_features: int):
    """Builds the strategy and a jitted chunk of generations; cached per config and shape."""
    import evosax.algorithms as ea
    import optax

    P = config.population
    fitness = functools.partial(population_fitness, max_condition=config.max_condition,
                                negative_weight=config.negative_weight)

    if config.strategy == "paper":
        ga = PaperGA(P, n_genes, n_features, tournament=config.tournament, elite=config.elite)
        params = PaperGAParams(config.mutation_rate, config.crossover_rate, config.a_bound, config.b_max)

        def init(key, data, n_active):
            k_pop, k_init = jax.random.split(key)
            pop = ga.random_genes(k_pop, (P, n_genes), params)
            return ga.init(k_init, pop, fitness(pop, data, n_active), params)

        def step(state, key, data, n_active):
            k_ask, k_tell = jax.random.split(key)
            pop, state = ga.ask(k_ask, state, params)
            state, _ = ga.tell(k_tell, pop, fit := fitness(pop, data, n_active), state, params)
            return state, jnp.min(fit)

        def best(state):
            return state.best_solution, state.best_fitness

    else:
        dim = n_genes * n_features * 3
        template = jnp.zeros(dim)
        decode = functools.partial(_decode_relaxed, n_genes=n_genes, n_features=n_features, config=config)
        std = optax.constant_schedule(config.relaxed_std)
        if config.strategy == "cma_es":
            algo = ea.CMA_ES(P, template)
            params = algo.default_params.replace(std_init=config.relaxed_std)
        elif config.strategy == "open_es":
            algo = ea.Open_ES(P, template, optimizer=optax.adam(0.02), std_schedule=std)
            params = algo.default_params
        else:
            algo = ea.SimpleGA(P, template, std_schedule=std)
            params = algo.default_params.replace(crossover_rate=0.5)
        population_based = config.strategy == "simple_ga"

        def init(key, data, n_active):
            k_pop, k_init = jax.random.split(key)
            x = jax.random.uniform(k_pop, (P, dim))
            if population_based:
                return algo.init(k_init, x, fitness(decode(x), data, n_active), params)
            return algo.init(k_init, x[0], params)

        def step(state, key, data, n_active):
            k_ask, k_tell = jax.random.split(key)
            x, state = algo.ask(k_ask, state, params)
            fit = fitness(decode(x), data, n_active)
            state, _ = algo.tell(k_tell, x, fit, state, params)
            return state, jnp.min(fit)

        def best(state):
            return decode(state.best_solution), state.best_fitness

    @jax.jit
    def run_chunk(state, keys, data, n_active):
        return jax.lax.scan(lambda s, k: step(s, k, data, n_active), state, keys)

    return _Strategy(jax.jit(init), run_chunk, jax.jit(best))


# --- one EA run with checkpoints -------------------------------------------------------------


class EvolveResult(NamedTuple):
    genes: Genes  # numpy (n_genes_max, d); only the first n_active genes count
    fitness: float  # best training sum |P - r|
    history: np.ndarray  # best fitness of each generation
    generations: int


def _save_checkpoint(path: Path, state, chunk: int, history: np.ndarray, tag: str) -> None:
    leaves = jax.tree_util.tree_leaves(state)
    runs.atomic_write_npz(
        path, meta=np.array(json.dumps({"chunk": chunk, "tag": tag, "n_leaves": len(leaves)})),
        history=history, **{f"leaf_{i}": np.asarray(x) for i, x in enumerate(leaves)},
    )


def _load_checkpoint(path: Path, template, tag: str):
    try:
        with np.load(path, allow_pickle=False) as f:
            meta = json.loads(str(f["meta"]))
            leaves_t, treedef = jax.tree_util.tree_flatten(template)
            if meta.get("tag") != tag or meta.get("n_leaves") != len(leaves_t):
                raise EvolveError(f"checkpoint {path} belongs to another fit; delete it or choose a new --out")
            leaves = [np.asarray(f[f"leaf_{i}"]) for i in range(len(leaves_t))]
            history = np.asarray(f["history"])
    except (OSError, KeyError, ValueError) as exc:
        if isinstance(exc, EvolveError):
            raise
        raise EvolveError(f"checkpoint {path} is unreadable ({exc}); delete it to start afresh") from exc
    for got, want in zip(leaves, leaves_t):
        if got.shape != want.shape or got.dtype != want.dtype:
            raise EvolveError(f"checkpoint {path} has arrays of other shapes; delete it to start afresh")
    return jax.tree_util.tree_unflatten(treedef, [jnp.asarray(x) for x in leaves]), int(meta["chunk"]), history


def evolve(
    key, data: FitData, n_active: int, config: EvolveConfig, *,
    n_genes: int | None = None, checkpoint: str | Path | None = None,
    on_chunk: Callable[[int], None] | None = None, progress: bool = True,
) -> EvolveResult:
    """Runs the EA for genomes of ``n_active`` genes (padded to ``n_genes``) on ``data``.

    With ``checkpoint`` the state is written atomically after every chunk and a matching
    checkpoint found there is resumed; chunk keys are ``fold_in(key, chunk)``, so a resumed run
    ends where an uninterrupted one would. ``on_chunk(chunk)`` is called after each save.
    """
    from tqdm.auto import tqdm

    n_genes = n_active if n_genes is None else n_genes
    d = data.levels.shape[0]
    n_chunks = -(-config.generations // config.chunk)
    strategy = _strategy(config, n_genes, d)
    tag = runs.config_hash({"config": config, "n_genes": n_genes, "n_active": n_active,
                            "data": [np.asarray(x).tolist() for x in data]})
    path = Path(checkpoint) if checkpoint is not None else None
    with jax.enable_x64(True):
        jdata = FitData(*(jnp.asarray(x) for x in data))
        k_init, k_run = jax.random.split(key)
        state = strategy.init(k_init, jdata, n_active)
        start, history = 0, np.zeros(0)
        if path is not None and path.exists():
            state, start, history = _load_checkpoint(path, state, tag)
        bar = tqdm(total=n_chunks * config.chunk, initial=start * config.chunk, disable=not progress,
                   desc=f"EA {config.strategy} m={n_active}", leave=False)
        for chunk in range(start, n_chunks):
            interrupts.check()
            keys = jax.random.split(jax.random.fold_in(k_run, chunk), config.chunk)
            state, best_per_gen = strategy.step(state, keys, jdata, n_active)
            history = np.concatenate([history, np.asarray(best_per_gen)])
            if path is not None:
                _save_checkpoint(path, state, chunk + 1, history, tag)
            bar.update(config.chunk)
            bar.set_postfix(best=float(history.min()))
            if on_chunk is not None:
                on_chunk(chunk + 1)
        bar.close()
        genes, fitness = strategy.best(state)
        genes = Genes(np.asarray(genes.kind), np.asarray(genes.a, np.float64), np.asarray(genes.b, np.float64))
        return EvolveResult(genes, float(fitness), history, n_chunks * config.chunk)


# --- model selection, refinement, the fitted surface -----------------------------------------


class CandidateFit(NamedTuple):
    n_genes: int
    genes: Genes  # numpy (n_genes, d)
    train_mae: float  # mean |P - r| over training pf points
    heldout_mae: float
    aic: float  # n ln(SSE / n) + 2 (m + 1) on the training points
    negative: float  # mean max(0, -P) over the support cells

    def score(self, config: "EvolveConfig") -> float:
        """What chooses m: held-out error or AIC, plus the weighted negative slippage."""
        base = self.heldout_mae if config.selection == "heldout" else self.aic
        return base + config.negative_weight * self.negative


@functools.partial(jax.jit, static_argnames=("max_condition",))
def _errors_jit(genes, data, n_active, max_condition):
    return genome_errors(genes, data, n_active, max_condition)


def _candidate(genes: Genes, data: FitData, n_active: int, config: EvolveConfig) -> CandidateFit:
    with jax.enable_x64(True):
        e = _errors_jit(Genes(*(jnp.asarray(x) for x in genes)), FitData(*map(jnp.asarray, data)),
                        n_active, config.max_condition)
        train_l1, held_l1, sse = float(e.train_l1), float(e.heldout_l1), float(e.train_sse)
        negative = float(e.negative)
    n_train, n_held = float(data.train.sum()), float(data.heldout.sum())
    aic = n_train * np.log(max(sse, 1e-300) / n_train) + 2.0 * (n_active + 1)
    genes = Genes(*(np.asarray(x)[:n_active] for x in genes))
    return CandidateFit(n_active, genes, train_l1 / n_train,
                        held_l1 / n_held if n_held else float("nan"), float(aic),
                        negative / max(float(data.support.sum()), 1.0))


def refine(genes: Genes, data: FitData, config: EvolveConfig) -> Genes:
    """Adam on a and b with types fixed (power exponents round(b) stay fixed: round has zero
    gradient); c is re-solved inside the loss (variable projection), loss = training SSE."""
    import optax

    n_active = genes.kind.shape[0]
    kind = jnp.asarray(genes.kind)
    opt = optax.adam(config.refine_lr)

    def loss(ab, data):
        g = Genes(kind, ab[0], ab[1])
        e = genome_errors(g, data, n_active, config.max_condition)
        return (e.train_sse / jnp.sum(data.train)
                + config.negative_weight * e.negative / jnp.maximum(jnp.sum(data.support), 1.0))

    @jax.jit
    def run(ab, data):
        def step(carry, _):
            ab, state = carry
            grads = jax.grad(loss)(ab, data)
            grads = jax.tree.map(lambda g: jnp.where(jnp.isfinite(g), g, 0.0), grads)
            updates, state = opt.update(grads, state, ab)
            a, b = optax.apply_updates(ab, updates)
            ab = (jnp.clip(a, -config.a_bound, config.a_bound), jnp.clip(b, 0.0, config.b_max))
            return (ab, state), None

        (ab, _), _ = jax.lax.scan(step, (ab, opt.init(ab)), None, length=config.refine_steps)
        return ab

    with jax.enable_x64(True):
        a, b = run((jnp.asarray(genes.a), jnp.asarray(genes.b)), FitData(*map(jnp.asarray, data)))
        return Genes(np.asarray(genes.kind), np.asarray(a, np.float64), np.asarray(b, np.float64))


def fit_pf(
    pf: PfPoints, bounds: FeatureBounds, config: EvolveConfig = EvolveConfig(), *,
    key=None, checkpoint_dir: str | Path | None = None, progress: bool = True,
) -> DecisionSurface:
    """EA over the basis for every candidate m, selection by held-out error or AIC, optional
    optax refinement, final float64 least squares on the training cells."""
    if len(pf.edges) != len(bounds.low):
        raise EvolveError(f"pf has {len(pf.edges)} features, bounds {len(bounds.low)}")
    check_fit_size(pf, config)
    key = jax.random.key(config.seed) if key is None else key
    data = make_fit_data(pf, bounds, holdout=config.holdout, seed=config.seed,
                         cell_weights=config.cell_weights)
    n_max = max(config.n_genes)
    folder = Path(checkpoint_dir) if checkpoint_dir is not None else None
    candidates = []
    for n_active in sorted(set(config.n_genes)):
        ckpt = folder / f"ea_{config.strategy}_m{n_active}.npz" if folder is not None else None
        result = evolve(jax.random.fold_in(key, n_active), data, n_active, config, n_genes=n_max,
                        checkpoint=ckpt, progress=progress)
        candidates.append((_candidate(result.genes, data, n_active, config), result))
    chosen, result = min(candidates, key=lambda cr: cr[0].score(config))
    refined = None
    if config.refine_steps > 0:
        tuned = _candidate(refine(chosen.genes, data, config), data, chosen.n_genes, config)
        refined = {"before": {"train_mae": chosen.train_mae, "heldout_mae": chosen.heldout_mae},
                   "after": {"train_mae": tuned.train_mae, "heldout_mae": tuned.heldout_mae},
                   "kept": bool(tuned.score(config) < chosen.score(config))}
        if refined["kept"]:
            chosen = tuned
    # Final coefficients in float64 through the host solver (ridge warning and record there).
    train = data.train > 0
    with jax.enable_x64(True):
        V = np.asarray(jax.jit(basis.design_matrix_grid)(
            Genes(*map(jnp.asarray, chosen.genes)), jnp.asarray(data.levels)))
    sqrt_w = np.sqrt(data.train[train])  # weighted least squares as in the EA's fitness
    solution = basis.least_squares(V[train] * sqrt_w[:, None], data.r[train] * sqrt_w,
                                   max_condition=config.max_condition)
    metadata = {
        "strategy": config.strategy,
        "selection": config.selection,
        "cell_weights": config.cell_weights,
        "n_genes": chosen.n_genes,
        "train_mae": chosen.train_mae,
        "heldout_mae": chosen.heldout_mae,
        "n_pf_points": int(len(pf.mean)),
        "n_train": int(train.sum()),
        "n_heldout": int(data.heldout.sum()),
        "candidates": [
            {"n_genes": c.n_genes, "train_mae": c.train_mae, "heldout_mae": c.heldout_mae,
             "aic": c.aic, "negative": c.negative, "ea_fitness": r.fitness, "generations": r.generations}
            for c, r in candidates
        ],
        "refinement": refined,
        "least_squares": {"ridge": solution.ridge, "condition": solution.condition,
                          "dropped_rows": solution.dropped_rows},
        "config": runs.to_jsonable(config),
    }
    return DecisionSurface(chosen.genes, solution.coef, bounds, metadata)


def prepare_pf(K, r, config: EvolveConfig = EvolveConfig()) -> tuple[PfPoints, FeatureBounds]:
    """Cell means pf of a sample cloud (K (N, d), slippage r (N,)) and the feature bounds seen
    in learning (the finite sample range, used by the scorer's exclusions)."""
    K = np.asarray(K, dtype=np.float64)
    r = np.asarray(r, dtype=np.float64)
    if K.ndim != 2 or r.shape != (K.shape[0],):
        raise EvolveError(f"K must be (N, d) and r (N,), got {K.shape} and {r.shape}")
    finite = np.isfinite(K).all(axis=1) & np.isfinite(r)
    if finite.sum() < 2:
        raise EvolveError("fewer than two samples with finite features and slippage")
    bounds = FeatureBounds.from_data(K[finite], config.bounds_quantile)
    pf = cell_means(K[finite], r[finite], bins=config.bins, min_count=config.min_count,
                    ranges=list(zip(bounds.low, bounds.high)))
    return pf, bounds


def fit_decision_surface(
    K, r, config: EvolveConfig = EvolveConfig(), *, key=None,
    checkpoint_dir: str | Path | None = None, progress: bool = True,
) -> DecisionSurface:
    """Learns P(K) from samples (paper §4.2): cell means pf of the cloud, then ``fit_pf``."""
    pf, bounds = prepare_pf(K, r, config)
    surface = fit_pf(pf, bounds, config, key=key, checkpoint_dir=checkpoint_dir, progress=progress)
    surface.metadata["n_samples"] = int(pf.count.sum())
    return surface
