"""The EA's fitness on the pf grid (paper §4.2): batched = one by one = float64 lstsq, masking."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from foothold import basis, fitness
from foothold.basis import EXP, FeatureBounds, Genes
from foothold.cells import cell_means


@pytest.fixture(scope="module")
def small_problem():
    """pf points of a smooth (K1, K2) cloud on a 6 x 6 grid and its fitness data."""
    rng = np.random.default_rng(1)
    K = rng.uniform([-0.05, 0.0], [0.05, 0.2], size=(3000, 2))
    r = 0.2 + 3.0 * K[:, 0] + 20.0 * K[:, 0] ** 2 - 0.5 * K[:, 1] + 0.01 * rng.normal(size=len(K))
    bounds = FeatureBounds.from_data(K)
    pf = cell_means(K, r, bins=6, min_count=2, ranges=list(zip(bounds.low, bounds.high)))
    return pf, bounds, fitness.make_fit_data(pf, bounds, holdout=0.2, seed=0)


def _random_genes(key, shape, d):
    """Genomes ``shape`` + (d,) with types, a in [-1.5, 1.5] and b in [0, 3.49]."""
    k_kind, k_a, k_b = jax.random.split(key, 3)
    full = (*shape, d)
    return Genes(jax.random.randint(k_kind, full, 0, EXP + 1).astype(jnp.int32),
                 jax.random.uniform(k_a, full, minval=-1.5, maxval=1.5),
                 jax.random.uniform(k_b, full, minval=0.0, maxval=3.49))


def test_population_fitness_is_the_vmapped_genome_errors_and_matches_lstsq(small_problem):
    *_, data = small_problem
    with jax.enable_x64(True):
        genes = _random_genes(jax.random.key(0), (6, 5), 2)
        jdata = fitness.FitData(*map(jnp.asarray, data))
        batched = np.asarray(fitness.population_fitness(genes, jdata, 5, 1e12))
        one_by_one = [float(fitness.genome_errors(jax.tree.map(lambda x: x[i], genes), jdata, 5, 1e12).train_l1)
                      for i in range(6)]
        V = np.asarray(basis.design_matrix_grid(jax.tree.map(lambda x: x[0], genes), jnp.asarray(data.levels)))
    np.testing.assert_allclose(batched, one_by_one, rtol=1e-9)
    train = data.train > 0
    coef, *_ = np.linalg.lstsq(V[train], data.r[train], rcond=None)
    assert batched[0] == pytest.approx(np.abs(V[train] @ coef - data.r[train]).sum(), rel=1e-6)


def test_masked_genes_do_not_count(small_problem):
    *_, data = small_problem
    with jax.enable_x64(True):
        genes = _random_genes(jax.random.key(1), (5,), 2)
        other = genes._replace(a=genes.a.at[3:].set(0.7), kind=genes.kind.at[3:].set(2))
        jdata = fitness.FitData(*map(jnp.asarray, data))
        e1 = fitness.genome_errors(genes, jdata, 3, 1e12)
        e2 = fitness.genome_errors(other, jdata, 3, 1e12)
    assert float(e1.train_l1) == pytest.approx(float(e2.train_l1), rel=1e-12)
    assert np.all(np.asarray(e1.coef)[4:] == 0)
