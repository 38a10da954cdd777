"""EA over the basis (paper §4.2): operators, strategies, checkpoints, fits."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from foothold import evolve, fitness
from foothold.basis import DecisionSurface
from foothold.evolve import EvolveConfig, EvolveError, PaperGA, PaperGAParams

# Small, fixed shapes so that every test of this module reuses the same compiled programs.
SMALL = EvolveConfig(population=32, generations=20, chunk=10, n_genes=(3, 5), bins=6,
                     refine_steps=20, min_count=2)


def _planted(K):
    """A smooth function of (K1, K2) in metres, slippage-like values."""
    return 0.2 + 3.0 * K[:, 0] + 20.0 * K[:, 0] ** 2 - 0.5 * K[:, 1]


@pytest.fixture(scope="module")
def small_problem():
    rng = np.random.default_rng(1)
    K = rng.uniform([-0.05, 0.0], [0.05, 0.2], size=(3000, 2))
    r = _planted(K) + 0.01 * rng.normal(size=len(K))
    pf, bounds = evolve.prepare_pf(K, r, SMALL)
    return K, r, pf, bounds, fitness.make_fit_data(pf, bounds, holdout=0.2, seed=0)


def _random_genes(key, shape, d, config=SMALL):
    ga = PaperGA(config.population, shape[-1], d)
    return ga.random_genes(key, shape, PaperGAParams(0.1, 0.9, config.a_bound, config.b_max))


def test_paper_ga_operators_respect_bounds_crossover_and_elitism():
    P, M, d = 16, 6, 3
    params = PaperGAParams(mutation_rate=0.0, crossover_rate=1.0, a_bound=1.5, b_max=3.49)
    ga = PaperGA(P, M, d, tournament=2, elite=1)
    with jax.enable_x64(True):
        pop = ga.random_genes(jax.random.key(0), (P, M), params)
        fitness = jnp.arange(P, dtype=jnp.float64)[::-1]  # genome P-1 is the best
        state = ga.init(jax.random.key(1), pop, fitness, params)
        children, _ = ga.ask(jax.random.key(2), state, params)
        assert float(state.best_fitness) == 0.0
        # elitism: the best genome passes unchanged
        np.testing.assert_array_equal(children.a[0], pop.a[P - 1])
        # without mutation every gene of a child is a gene of some parent at the same position
        pa = np.asarray(pop.a)
        for c in range(1, P):
            for g in range(M):
                assert any(np.array_equal(children.a[c, g], pa[p, g]) for p in range(P))
        # mutation always on: every gene redrawn, all inside the bounds
        mutated, _ = ga.ask(jax.random.key(3), state, params.replace(mutation_rate=1.0))
        a, b, kind = map(np.asarray, (mutated.a, mutated.b, mutated.kind))
        assert np.all(np.abs(a) <= 1.5) and np.all((b >= 0) & (b <= 3.49))
        assert set(np.unique(kind)) <= {0, 1, 2}
        assert not np.array_equal(a[1:], np.asarray(children.a[1:]))


@pytest.mark.parametrize("strategy", ["paper", "cma_es", "simple_ga", "open_es"])
def test_every_strategy_improves_on_its_first_generation(small_problem, strategy):
    *_, data = small_problem
    config = EvolveConfig(**{**SMALL.__dict__, "strategy": strategy})
    result = evolve.evolve(jax.random.key(0), data, 3, config, n_genes=5, progress=False)
    assert result.history.shape == (20,)
    assert result.fitness <= result.history[0]
    assert result.fitness < fitness.INVALID_FITNESS
    assert result.genes.kind.shape == (5, 2)


def test_interrupted_run_resumes_to_the_same_result(small_problem, tmp_path):
    *_, data = small_problem
    config = EvolveConfig(**{**SMALL.__dict__, "generations": 30})
    straight = evolve.evolve(jax.random.key(4), data, 3, config, n_genes=5, progress=False)

    class Interrupt(Exception):
        pass

    def stop_after_first(chunk):
        if chunk == 1:
            raise Interrupt

    ckpt = tmp_path / "ea.npz"
    with pytest.raises(Interrupt):
        evolve.evolve(jax.random.key(4), data, 3, config, n_genes=5, checkpoint=ckpt,
                      on_chunk=stop_after_first, progress=False)
    seen = []
    resumed = evolve.evolve(jax.random.key(4), data, 3, config, n_genes=5, checkpoint=ckpt,
                            on_chunk=seen.append, progress=False)
    assert seen == [2, 3]  # chunk 1 was not run again
    assert resumed.fitness == straight.fitness
    np.testing.assert_array_equal(resumed.history, straight.history)
    np.testing.assert_array_equal(resumed.genes.a, straight.genes.a)
    # a checkpoint of another fit is refused, not silently mixed in
    other = EvolveConfig(**{**config.__dict__, "mutation_rate": 0.3})
    with pytest.raises(EvolveError, match="another fit"):
        evolve.evolve(jax.random.key(4), data, 3, other, n_genes=5, checkpoint=ckpt, progress=False)
    ckpt.write_bytes(b"not a checkpoint")
    with pytest.raises(EvolveError):
        evolve.evolve(jax.random.key(4), data, 3, config, n_genes=5, checkpoint=ckpt, progress=False)


def test_fit_small_problem_end_to_end(small_problem):
    K, r, pf, bounds, _ = small_problem
    surface = evolve.fit_decision_surface(K, r, SMALL, progress=False)
    assert isinstance(surface, DecisionSurface)
    meta = surface.metadata
    assert meta["n_genes"] in (3, 5)
    assert {c["n_genes"] for c in meta["candidates"]} == {3, 5}
    assert np.isfinite(meta["train_mae"]) and np.isfinite(meta["heldout_mae"])
    assert meta["refinement"] is not None and "kept" in meta["refinement"]
    rng = np.random.default_rng(5)
    K_test = rng.uniform([-0.05, 0.0], [0.05, 0.2], size=(500, 2))
    truth = _planted(K_test)
    pred = surface.predict(K_test)
    assert pred.shape == (500,)
    r2 = 1 - np.sum((pred - truth) ** 2) / np.sum((truth - truth.mean()) ** 2)
    assert r2 > 0.8
    again = DecisionSurface.from_dict(surface.to_dict())
    np.testing.assert_allclose(again.predict(K_test), pred, rtol=1e-12)


def test_count_weights_normalised_and_used(small_problem):
    _, _, pf, bounds, uniform = small_problem
    weighted = fitness.make_fit_data(pf, bounds, holdout=0.2, seed=0, cell_weights="count")
    used = (uniform.train + uniform.heldout) > 0
    total = weighted.train + weighted.heldout
    assert total[used].mean() == pytest.approx(1.0)
    np.testing.assert_array_equal(weighted.train > 0, uniform.train > 0)  # same split
    cells = np.ravel_multi_index(pf.index.T, (uniform.levels.shape[1],) * len(pf.edges))
    np.testing.assert_allclose(total[cells], pf.count / pf.count.mean())
    config = EvolveConfig(**{**SMALL.__dict__, "cell_weights": "count", "refine_steps": 0, "n_genes": (3,)})
    surface = evolve.fit_pf(pf, bounds, config, progress=False)
    assert surface.metadata["cell_weights"] == "count"


def test_aic_selection_picks_the_lowest_aic(small_problem):
    _, _, pf, bounds, _ = small_problem
    config = EvolveConfig(**{**SMALL.__dict__, "selection": "aic", "refine_steps": 0})
    surface = evolve.fit_pf(pf, bounds, config, progress=False)
    candidates = surface.metadata["candidates"]
    best = min(candidates, key=lambda c: c["aic"])
    assert surface.metadata["n_genes"] == best["n_genes"]
    assert surface.metadata["refinement"] is None


@pytest.mark.parametrize(
    "change",
    [{"strategy": "nope"}, {"population": 7}, {"cell_weights": "heavy"}, {"selection": "bic"}, {"holdout": 1.0},
     {"n_genes": ()}, {"selection": "heldout", "holdout": 0.0}],
)
def test_bad_config_raises_before_compiling(change):
    with pytest.raises(EvolveError):
        EvolveConfig(**{**SMALL.__dict__, **change})


def test_bad_samples_raise():
    with pytest.raises(EvolveError):
        evolve.fit_decision_surface(np.zeros((10, 2)), np.zeros(9), SMALL, progress=False)
    with pytest.raises(EvolveError):
        evolve.fit_decision_surface(np.full((10, 2), np.nan), np.zeros(10), SMALL, progress=False)


def _planted3(K):
    """Smooth, non-polynomial planted surface of (K1, K2, K3) (m, m, rad)."""
    return (0.3 + 4.0 * K[:, 0] + 0.8 * np.tanh(30 * K[:, 0]) * K[:, 1] * 5
            + 0.15 * np.cos(K[:, 2]) + 2.0 * (K[:, 1] - 0.15) ** 2)


@pytest.mark.slow
@pytest.mark.parametrize("strategy", ["paper", "cma_es"])
def test_planted_surface_heldout_r2(strategy):
    rng = np.random.default_rng(7)
    lo, hi = [-0.08, 0.0, 0.8], [0.08, 0.3, 3.0]
    K = rng.uniform(lo, hi, size=(30000, 3))
    r = _planted3(K) + 0.05 * rng.normal(size=len(K))
    # the planted function is not a slippage (it goes below zero): no non-negativity penalty
    config = EvolveConfig(strategy=strategy, population=256, generations=200, chunk=25,
                          n_genes=(6, 10), bins=10, negative_weight=0.0)
    surface = evolve.fit_decision_surface(K, r, config, progress=False)
    K_test = rng.uniform(lo, hi, size=(5000, 3))
    truth = _planted3(K_test)
    pred = surface.predict(K_test)
    r2 = 1 - np.sum((pred - truth) ** 2) / np.sum((truth - truth.mean()) ** 2)
    assert r2 >= 0.95, surface.metadata
