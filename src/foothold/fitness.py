"""The EA's fitness on the pf grid (paper §4.2, SPEC §5): the paper's sum of distances
sum |P(pf) - r| over the training pf points, with the coefficients c of each genome from the
float64 Gram least squares (7)-(9) on the training cells.

The pf points sit on the full cell grid (``FitData``, fixed shapes), so every m and every data set
of a grid run on one compiled shape; genes past ``n_active`` are masked out. V is never formed:
G, h and V c come from the per-feature factors (``foothold.basis.grid_gram``, ``grid_values``),
with one matrix product for a whole population (``population_fitness``), which ``foothold.evolve``
scores in one batch per generation.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from foothold.basis import (
    BasisError, FeatureBounds, Genes, grid_factors, grid_gram, grid_values, normalise,
    solve_normal_equations,
)
from foothold.cells import SUPPORT_BINS, PfPoints, bin_distance

INVALID_FITNESS = 1e30  # finite, so rank-based fitness shaping stays well defined


class FitData(NamedTuple):
    """pf points on the full cell grid (fixed shapes): ``levels[j]`` are the normalised bin
    centres of feature j (padded to a common L); ``r``, ``train``, ``heldout`` are per cell of the
    L**d grid in C order; cells without a pf point (or padding) have weight 0 in both.
    ``support`` marks the cells within one bin of a pf point, where the scorer trusts P
    (``foothold.cells.SUPPORT_BINS``): P must not predict a negative slippage there."""

    levels: np.ndarray  # (d, L) float64
    r: np.ndarray  # (L**d,) mean slippage per cell
    train: np.ndarray  # (L**d,) 0/1
    heldout: np.ndarray  # (L**d,) 0/1
    support: np.ndarray  # (L**d,) 0/1


def make_fit_data(pf: PfPoints, bounds: FeatureBounds, *, holdout: float, seed: int,
                  cell_weights: str = "uniform") -> FitData:
    """Normalises the grid of pf points and splits its cells train / held-out at random.

    Every pf point weighs 1 in the paper; ``cell_weights`` "count" / "sqrt_count" weigh it by
    (the square root of) its sample count instead, normalised to a mean weight of 1, so that
    sparsely sampled cells at the rim of the K range do not pull the surface as hard."""
    d = len(pf.edges)
    n_levels = max(len(e) - 1 for e in pf.edges)
    levels = np.stack([
        np.pad(normalise(lv, bounds.low[j], bounds.high[j]),
               (0, n_levels - len(lv)), mode="edge")
        for j, lv in enumerate(pf.levels)
    ])
    k = len(pf.mean)
    n_held = int(round(holdout * k)) if holdout > 0 else 0
    if holdout > 0 and (n_held < 1 or k - n_held < 2):
        raise BasisError(f"{k} pf points are too few for a {holdout:.0%} held-out split")
    held = np.zeros(k, bool)
    held[np.random.default_rng(seed).permutation(k)[:n_held]] = True
    cells = np.ravel_multi_index(pf.index.T, (n_levels,) * d)
    r, train, heldout = (np.zeros(n_levels**d) for _ in range(3))
    weight = {"uniform": np.ones(k), "count": pf.count.astype(np.float64),
              "sqrt_count": np.sqrt(pf.count.astype(np.float64))}[cell_weights]
    weight = weight / weight.mean()
    r[cells], train[cells], heldout[cells] = pf.mean, weight * ~held, weight * held
    shape = tuple(len(e) - 1 for e in pf.edges)
    near = np.zeros((n_levels,) * d, np.float64)  # padding bins stay outside the support
    near[tuple(slice(0, n) for n in shape)] = bin_distance(shape, pf.index) <= SUPPORT_BINS
    return FitData(levels, r, train, heldout, near.ravel())


class GenomeErrors(NamedTuple):
    train_l1: jax.Array  # sum |P - r| over training pf points (the paper's fitness)
    heldout_l1: jax.Array
    train_sse: jax.Array  # sum (P - r)^2 over training points (for AIC)
    negative: jax.Array  # sum of max(0, -P) over the support cells: predicted slippage below 0
    coef: jax.Array
    ok: jax.Array


def genome_errors(genes: Genes, data: FitData, n_active, max_condition: float) -> GenomeErrors:
    """Coefficients by Gram least squares on the training cells, then errors, for one genome
    (m, d) or a batch (*batch, m, d) at once (one matrix product for the whole batch, see
    ``grid_gram``). Genes past ``n_active`` are masked out, so every m runs on one compiled shape."""
    F = grid_factors(genes, data.levels)
    active = jnp.arange(F.shape[-1]) <= n_active  # column 0 is the constant
    G, h, ok = grid_gram(F, data.train, data.train * data.r)
    sol = solve_normal_equations(G, h, active, max_condition=max_condition, ok=ok, exact_condition=False)
    used = (data.train + data.heldout) > 0
    p = grid_values(F, sol.coef)
    err = jnp.where(used, p - data.r, 0.0)
    ok = sol.ok & jnp.all(jnp.isfinite(err), axis=-1)
    def total(per_cell):  # over the grid cells of each genome
        return jnp.where(ok, jnp.sum(per_cell, axis=-1), INVALID_FITNESS)

    l1 = jnp.abs(err)
    below = jnp.where(data.support > 0, jnp.maximum(-p, 0.0), 0.0)
    return GenomeErrors(total(data.train * l1), total(data.heldout * l1), total(data.train * err**2),
                        total(below), sol.coef, ok)


def population_fitness(genes: Genes, data: FitData, n_active, max_condition: float,
                       negative_weight: float = 0.0):
    """Fitness of a population (P, m, d) of genomes, all in one batch: the paper's sum of
    distances, plus ``negative_weight`` times the negative slippage P predicts on the support."""
    e = genome_errors(genes, data, n_active, max_condition)
    return e.train_l1 + negative_weight * e.negative
