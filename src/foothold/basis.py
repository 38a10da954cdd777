"""Evolved polynomial basis and its Gram least squares (paper §4.2, eqs. (6)-(13), SPEC §5).

The decision surface is P(K) = c_0 + sum_{i=1..m} c_i phi_i(K) (6), with phi_0 = 1 as the paper's
i = 0 term. Each phi_i is a product over the features, phi_i = prod_j f_ij(K_j) (10), and each
factor is one of the three families

    POWER (11): (K - a)^round(b)      SIN (12): sin(b K - a)      EXP (13): exp(-b (K - a))

A *gene* is one phi_i: per feature (type, a, b). A genome is ``Genes(kind, a, b)``, arrays of
shape (m, d). Features enter the basis normalised to [-1, 1] by the feature bounds seen in
learning (``FeatureBounds``): this is the paper's "bounds of a from the K ranges" expressed once
for all features (K1, K2 are metres of order 0.01-0.1, K3 radians of order 1), so the same bounds
on a and b make sense for every feature.

The coefficients c solve the Gram system G c = V^T r (7)-(9) in float64, never through an
explicit inverse: columns are scaled to unit norm, non-finite rows never reach LAPACK (it can hang
on inf), and a ridge is added, recorded and warned about when the scaled Gram matrix is
ill-conditioned; then a Cholesky solve. The same ``solve_normal_equations`` runs for one
problem (``least_squares``) and, batched, for a whole EA population (``population_fitness``).
MJX cannot run with jax_enable_x64, so float64 is scoped with ``jax.enable_x64(True)`` around
the calls into this module instead of being switched on globally.

The EA's fitness over these pieces is ``foothold.fitness``; on the pf grid V is never formed
there: G, h and V c come from the per-feature factors (``grid_gram``, ``grid_values``).
"""

from __future__ import annotations

import dataclasses
import functools
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

TYPES = ("power", "sin", "exp")  # paper eqs. (11), (12), (13)
POWER, SIN, EXP = 0, 1, 2
DEFAULT_MAX_CONDITION = 1e12  # of the column-scaled Gram matrix; float64 keeps ~4 digits there
CONDITION_BOUND_MARGIN = 4.0  # round-off headroom before the cheap condition bound is trusted
EXACT_CONDITION_SUBSET = 8  # flagged matrices of a batch whose eigenvalues are computed alone


class BasisError(ValueError):
    """Genes, features or a least-squares problem are malformed (shapes, types, no finite rows)."""


class IllConditionedWarning(UserWarning):
    """The scaled Gram matrix exceeded the allowed condition number; a ridge was added."""


class Genes(NamedTuple):
    """One genome: ``m`` genes x ``d`` features. ``kind`` in {POWER, SIN, EXP}; ``a``, ``b`` in
    normalised feature units (see module docstring). Leading batch axes are allowed."""

    kind: jax.Array  # (..., m, d) int32
    a: jax.Array  # (..., m, d) float
    b: jax.Array  # (..., m, d) float, >= 0


def normalise(K, low, high):
    """Features K (..., d) mapped from [low, high] to [-1, 1] per feature (any array type)."""
    return 2.0 * (K - low) / (high - low) - 1.0


def within_bounds(K, low, high, tolerance: float = 0.0):
    """True where every feature of K (..., d) lies in [low, high] widened by ``tolerance`` of
    the range on each side. Pure jnp: jittable, in the dtype of its inputs."""
    span = high - low
    return jnp.all((K >= low - tolerance * span) & (K <= high + tolerance * span), axis=-1)


class FeatureBounds(NamedTuple):
    """Per-feature range seen in learning (K1, K2 in m; K3 in rad); maps K to [-1, 1]."""

    low: np.ndarray  # (d,)
    high: np.ndarray  # (d,)

    @classmethod
    def from_data(cls, K: np.ndarray, quantile: float = 0.0) -> "FeatureBounds":
        """The range of the samples per feature; with ``quantile`` q > 0 the [q, 1 - q] quantile
        range instead (the few most extreme samples then lie outside: unknown terrain)."""
        K = np.asarray(K, dtype=np.float64)
        if K.ndim != 2 or not np.isfinite(K).all():
            raise BasisError(f"feature bounds need finite (N, d) features, got shape {K.shape}")
        if not 0.0 <= quantile < 0.5:
            raise BasisError(f"bounds quantile must be in [0, 0.5), got {quantile}")
        low, high = np.quantile(K, quantile, axis=0), np.quantile(K, 1.0 - quantile, axis=0)
        pad = np.where(high > low, 0.0, 0.5)  # a constant feature still gets a non-zero range
        return cls(low=low - pad, high=high + pad)

    def normalise(self, K):
        return normalise(K, jnp.asarray(self.low, dtype=K.dtype), jnp.asarray(self.high, dtype=K.dtype))

    def contains(self, K, *, tolerance: float = 0.0):
        """True where every feature of K lies inside the learned bounds (K: (..., d))."""
        return within_bounds(K, jnp.asarray(self.low, dtype=K.dtype),
                             jnp.asarray(self.high, dtype=K.dtype), tolerance)


def validate_genes(genes: Genes, d: int | None = None) -> Genes:
    """Host-side check of a genome before anything is compiled; returns numpy arrays."""
    kind = np.asarray(genes.kind)
    a = np.asarray(genes.a, dtype=np.float64)
    b = np.asarray(genes.b, dtype=np.float64)
    if kind.ndim < 2 or kind.shape != a.shape or kind.shape != b.shape:
        raise BasisError(f"genes need equal (m, d) shapes, got {kind.shape}, {a.shape}, {b.shape}")
    if d is not None and kind.shape[-1] != d:
        raise BasisError(f"genes are for {kind.shape[-1]} features, data has {d}")
    if not np.isin(kind, (POWER, SIN, EXP)).all():
        raise BasisError(f"gene types must be in {{0, 1, 2}} = {TYPES}")
    if not (np.isfinite(a).all() and np.isfinite(b).all()):
        raise BasisError("gene parameters a, b must be finite")
    if (b < 0).any():
        raise BasisError("gene parameter b must be >= 0 (paper: small and positive)")
    return Genes(kind.astype(np.int32), a, b)


def factor(kind, a, b, x):
    """f(x) of one gene and feature, eqs. (11)-(13); ``x`` normalised, broadcasts."""
    power = jnp.power(x - a, jnp.round(b))  # integral exponent: fine for negative bases
    sine = jnp.sin(b * x - a)
    expo = jnp.exp(-b * (x - a))
    return jnp.where(kind == POWER, power, jnp.where(kind == SIN, sine, expo))


def design_matrix(genes: Genes, Kn):
    """V (9) with the constant column first: (N, m + 1) for normalised features Kn (N, d)."""
    f = factor(genes.kind[None], genes.a[None], genes.b[None], Kn[:, None, :])  # (N, m, d)
    phi = jnp.prod(f, axis=-1)
    return jnp.concatenate([jnp.ones_like(phi[:, :1]), phi], axis=1)


def grid_factors(genes: Genes, levels):
    """Every factor f_ij on the L levels of its feature, constant column first:
    (d, L, *batch, m + 1) for genes (*batch, m, d) and normalised levels (d, L).

    Cell means pf sit on a regular grid and phi_i is a product over features, so V on the grid
    is fixed by these L * d * m values: few transcendentals, no gather.
    """
    def per_feature(x):  # (*batch, m, d) -> (d, 1, *batch, m)
        return jnp.moveaxis(x, -1, 0)[:, None]

    x = levels.reshape(levels.shape + (1,) * (genes.kind.ndim - 1))
    f = factor(per_feature(genes.kind), per_feature(genes.a), per_feature(genes.b), x)
    return jnp.concatenate([jnp.ones_like(f[..., :1]), f], axis=-1)


def design_matrix_grid(genes: Genes, levels):
    """V (9) on the full grid of ``levels`` (d, L): (L**d, m + 1), cells in C order, an outer
    product of ``grid_factors``. Cells without a pf point get weight 0 in the fit (see
    ``FitData``); the EA's fitness never forms V (``grid_gram``, ``grid_values``)."""
    return _grid_rows(grid_factors(genes, levels), first=0)


def _grid_rows(F, first=1):
    """prod_{j >= first} F_j on the grid of features first..d-1: (L**(d-first), *rest), C order;
    ``first=1`` leaves feature 1 to be summed by the caller."""
    rows = jnp.ones((1,) + F.shape[2:], F.dtype)
    for j in range(first, F.shape[0]):
        rows = (rows[:, None] * F[j][None]).reshape((-1,) + F.shape[2:])
    return rows


def grid_gram(F, weight, weighted_r):
    """G = V^T W V (7) and h = V^T W r on the full grid without forming V (paper (7), (9)).

    ``F`` (d, L, *batch, n) from ``grid_factors``; ``weight`` and ``weighted_r`` = weight * r
    (L**d,) per cell in C order. With A_j[l, p, q] = F_j[l, p] F_j[l, q],
    G_pq = sum_l w[l_1, .., l_d] prod_j A_j[l_j, p, q]: the products of features 2..d for the
    upper-triangle pairs (p, q) of the whole batch meet the weight grid in ONE matrix product
    (L, L**(d-1)) @ (L**(d-1), batch * pairs), then feature 1 is summed over its L levels.
    Any inf/NaN in F or r (even in a cell of weight 0) makes G or h non-finite; returns
    (G (*batch, n, n), h (*batch, n), ok (*batch,)).
    """
    L, n, batch = F.shape[1], F.shape[-1], F.shape[2:-1]
    # Pairs p <= q as row slices of the gene axis: a gather here ran several times slower on
    # XLA:CPU (it puts the pair axis major; docs/design/learning.md, "Fitness on the grid").
    # Row 0 comes first: the pairs (0, q) are the columns of V.
    A = jnp.concatenate([F[..., p:p + 1] * F[..., p:] for p in range(n)], axis=-1)
    first, second = np.triu_indices(n)  # the same order
    to_full = np.zeros((len(first), n * n), F.dtype)  # 0/1: pair k -> entries (p, q) and (q, p)
    to_full[np.arange(len(first)), first * n + second] = to_full[np.arange(len(first)), second * n + first] = 1

    def sum_feature_one(M, F1):  # sum_l F1[l] M[l] over the L levels of feature 1, unrolled:
        total = F1[0] * M[0]  # XLA:CPU sums over a leading axis several times slower (same note)
        for level in range(1, L):
            total = total + F1[level] * M[level]
        return total

    rows = _grid_rows(A)  # (L**(d-1), *batch, pairs)
    M = (weight.reshape(L, -1) @ rows.reshape(rows.shape[0], -1)).reshape((L,) + A.shape[2:])
    G = (sum_feature_one(M, A[0]) @ to_full).reshape(batch + (n, n))  # exact: 0/1 weights
    V_rows = _grid_rows(F)  # V on features 2..d (shared with grid_values by CSE)
    Mh = (weighted_r.reshape(L, -1) @ V_rows.reshape(V_rows.shape[0], -1)).reshape(F.shape[1:])
    h = sum_feature_one(Mh, F[0])
    return G, h, jnp.all(jnp.isfinite(G), axis=(-2, -1)) & jnp.all(jnp.isfinite(h), axis=-1)


def grid_values(F, coef):
    """V c on the full grid (L**d values per genome, C order) without forming V: the L x n
    feature-1 factors times c meet the products of the other features, per genome."""
    rows = _grid_rows(F)  # (L**(d-1), *batch, n)
    values = jnp.einsum("a...q,b...q->...ab", coef * F[0], rows)
    return values.reshape(values.shape[:-2] + (-1,))


class GramSolution(NamedTuple):
    coef: jax.Array  # (m + 1,) for the unscaled columns of V
    ridge: jax.Array  # ridge added to the unit-diagonal scaled Gram matrix (0 when not needed)
    condition: jax.Array  # condition number of the scaled Gram matrix before the ridge
    ok: jax.Array  # False when a weighted row of V was non-finite or G overflowed


def gram_system(V, r, weight):
    """G = V^T W V (7) and h = V^T W r for row weights ``weight`` >= 0 (0 drops a row).

    No per-element masking of V: on XLA:CPU a select in front of the product triples its cost.
    Any inf/NaN in V or r (even in a row of weight 0) makes G or h non-finite, which
    ``solve_normal_equations`` detects and replaces before LAPACK, returning ``ok = False``;
    ``least_squares`` drops such rows on the host first.
    """
    G = jnp.einsum("ni,nk->ik", V * weight[:, None], V)
    h = jnp.sum(V * (weight * r)[:, None], axis=0)
    return G, h, jnp.all(jnp.isfinite(G)) & jnp.all(jnp.isfinite(h))


def _exact_factor(Gs, max_condition):
    """Condition number of the unit-diagonal Gs from its eigenvalues, the smallest ridge that
    brings it down to max_condition, and the Cholesky factor of Gs + ridge I."""
    # The condition number only chooses the ridge: no gradient flows through the eigenvalues
    # (they are degenerate for masked columns, where eigh's derivative is undefined).
    eig = jnp.linalg.eigvalsh(jax.lax.stop_gradient(Gs))
    eig_min, eig_max = jnp.maximum(eig[..., 0], 0.0), eig[..., -1]
    condition = eig_max / jnp.maximum(eig_min, jnp.finfo(Gs.dtype).tiny)
    ridge = jnp.where(condition > max_condition, jnp.maximum(
        (eig_max - max_condition * eig_min) / (max_condition - 1.0), 0.0), 0.0)
    return condition, ridge, jnp.linalg.cholesky(Gs + ridge[..., None, None] * jnp.eye(Gs.shape[-1], dtype=Gs.dtype))


def _screened_factor(Gs, max_condition):
    """``_exact_factor`` for a batch (B, n, n), with eigenvalues only where a cheap bound cannot
    rule out a ridge: cond <= max_i sum_j |Gs_ij| * trace(Gs^-1) (Gershgorin bounds the largest
    eigenvalue, trace(Gs^-1) >= 1 / the smallest), from the Cholesky factor the solve needs
    anyway. The ridge and the factor are exactly ``_exact_factor``'s; ``condition`` is exact
    where the bound exceeds max_condition / CONDITION_BOUND_MARGIN, else that upper bound."""
    chol = jnp.linalg.cholesky(Gs)  # NaN where Gs is not numerically positive definite
    eye = jnp.broadcast_to(jnp.eye(Gs.shape[-1], dtype=Gs.dtype), Gs.shape)
    inverse = jax.scipy.linalg.solve_triangular(chol, eye, lower=True)  # chol^-1
    bound = jax.lax.stop_gradient(
        jnp.max(jnp.sum(jnp.abs(Gs), axis=-1), axis=-1) * jnp.sum(inverse**2, axis=(-2, -1)))
    flagged = ~(bound <= max_condition / CONDITION_BOUND_MARGIN)  # NaN bound: flagged
    n_few, no_ridge = min(EXACT_CONDITION_SUBSET, len(Gs)), jnp.zeros(len(Gs), Gs.dtype)

    def few():  # eigenvalues of the (at most n_few) flagged matrices alone
        _, index = jax.lax.top_k(flagged.astype(Gs.dtype), n_few)
        condition, ridge, factor_ = _exact_factor(Gs[index], max_condition)
        pick = flagged[index]
        return (bound.at[index].set(jnp.where(pick, condition, bound[index])),
                no_ridge.at[index].set(jnp.where(pick, ridge, 0.0)),
                chol.at[index].set(jnp.where(pick[:, None, None], factor_, chol[index])))

    n_flagged = jnp.sum(flagged)
    branch = (n_flagged > 0).astype(jnp.int32) + (n_flagged > n_few).astype(jnp.int32)
    return jax.lax.switch(branch, (lambda: (bound, no_ridge, chol), few,
                                   lambda: _exact_factor(Gs, max_condition)))


def solve_normal_equations(G, h, active=None, *, max_condition: float = DEFAULT_MAX_CONDITION,
                           ok=True, exact_condition: bool = True) -> "GramSolution":
    """Solves G c = h (8) without an inverse: unit-diagonal column scaling, a ridge when the
    scaled matrix is ill-conditioned, then Cholesky. ``active`` (n,) bool masks columns out
    (their coefficient is 0). G (*batch, n, n), h (*batch, n): leading axes are a batch of
    problems. ``exact_condition=False`` computes eigenvalues only where a cheap bound cannot rule
    out the ridge (same ridge and coefficients; ``condition`` is then an upper bound where it
    is far below max_condition, see ``_screened_factor``). Jittable and vmappable; float64."""
    n_cols = G.shape[-1]
    eye = jnp.eye(n_cols, dtype=G.dtype)
    active = jnp.ones(n_cols, bool) if active is None else active
    ok = ok & jnp.all(jnp.isfinite(G), axis=(-2, -1)) & jnp.all(jnp.isfinite(h), axis=-1)
    G = jnp.where(jnp.isfinite(G), G, 0.0)
    h = jnp.where(jnp.isfinite(h), h, 0.0)
    # Column scaling to a unit diagonal; empty or masked columns become identity rows (c = 0).
    diag = jnp.diagonal(G, axis1=-2, axis2=-1)
    live = active & (diag > 0)
    scale = jnp.where(live, jnp.sqrt(jnp.where(live, diag, 1.0)), 1.0)
    Gs = G / scale[..., :, None] / scale[..., None, :]
    Gs = jnp.where(live[..., :, None] & live[..., None, :], Gs, 0.0) + eye * jnp.where(live, 0.0, 1.0)[..., None, :]
    hs = jnp.where(live, h / scale, 0.0)
    if exact_condition:
        condition, ridge, L = _exact_factor(Gs, max_condition)
    else:  # the screen runs on one flat batch axis
        condition, ridge, L = (x.reshape(Gs.shape[:-2] + x.shape[1:]) for x in
                               _screened_factor(Gs.reshape((-1, n_cols, n_cols)), max_condition))
    y = jax.scipy.linalg.solve_triangular(L, hs[..., None], lower=True)
    cs = jax.scipy.linalg.solve_triangular(L, y, lower=True, trans="T")[..., 0]
    coef = jnp.where(live, cs / scale, 0.0)
    ok = ok & jnp.all(jnp.isfinite(coef), axis=-1)
    return GramSolution(jnp.where(ok[..., None], coef, 0.0), ridge, condition, ok)


def solve_gram(V, r, weight, active=None, *, max_condition: float = DEFAULT_MAX_CONDITION):
    """Weighted least squares  min sum_n w_n (V_n c - r_n)^2  through the Gram system (7)-(8).

    ``weight`` (N,) >= 0 (0 drops a row: held-out points, padding). ``active`` (m + 1,) bool
    masks columns out (their coefficient is 0). Jittable and vmappable; run it in float64.
    Non-finite values never reach LAPACK: they make ``ok`` False and the coefficients 0.
    """
    G, h, ok = gram_system(V, r, weight)
    return solve_normal_equations(G, h, active, max_condition=max_condition, ok=ok)


class LeastSquaresResult(NamedTuple):
    coef: np.ndarray  # (n_cols,) float64
    ridge: float  # ridge on the scaled Gram matrix, 0.0 when well-conditioned
    condition: float  # condition number of the scaled Gram matrix
    dropped_rows: int  # rows left out because V or r held inf/NaN there
    residual_norm: float  # ||V c - r|| over the rows used


@functools.partial(jax.jit, static_argnames=("max_condition",))
def _solve_gram_jit(V, r, weight, max_condition):
    return solve_gram(V, r, weight, max_condition=max_condition)


def least_squares(V, r, *, max_condition: float = DEFAULT_MAX_CONDITION) -> LeastSquaresResult:
    """Solves min ||V c - r||_2 in float64 on the CPU (Gram + Cholesky, scaled columns).

    Rows holding inf/NaN are dropped on the host before anything reaches LAPACK, with a
    warning; an ill-conditioned system gets a ridge, an ``IllConditionedWarning`` and a record
    in the result. Raises ``BasisError`` when no finite row is left.
    """
    V = np.asarray(V, dtype=np.float64)
    r = np.asarray(r, dtype=np.float64)
    if V.ndim != 2 or V.shape[0] < 1 or V.shape[1] < 1:
        raise BasisError(f"V must be a non-empty (N, m) matrix, got shape {V.shape}")
    if r.shape != (V.shape[0],):
        raise BasisError(f"r must be (N,) = ({V.shape[0]},), got shape {r.shape}")
    if not max_condition > 1:
        raise BasisError(f"max_condition must be > 1, got {max_condition}")
    finite = np.isfinite(V).all(axis=1) & np.isfinite(r)
    dropped = int((~finite).sum())
    if not finite.any():
        raise BasisError("least squares: every row of V or r holds inf/NaN")
    if dropped:
        warnings.warn(f"least squares: {dropped} row(s) with inf/NaN left out", stacklevel=2)
    V_clean = np.where(finite[:, None], V, 0.0)  # no inf ever crosses into jax/LAPACK
    r_clean = np.where(finite, r, 0.0)
    with jax.enable_x64(True):
        sol = _solve_gram_jit(V_clean, r_clean, finite.astype(np.float64), float(max_condition))
        coef = np.asarray(sol.coef, dtype=np.float64)
        ridge, condition, ok = float(sol.ridge), float(sol.condition), bool(sol.ok)
    if not ok:
        raise BasisError("least squares: the Gram system overflowed (values of V too large)")
    if ridge > 0:
        warnings.warn(
            f"least squares: scaled Gram matrix condition {condition:.3g} > {max_condition:.3g}; "
            f"ridge {ridge:.3g} added",
            IllConditionedWarning,
            stacklevel=2,
        )
    residual = V_clean[finite] @ coef - r_clean[finite]
    return LeastSquaresResult(coef, ridge, condition, dropped, float(np.linalg.norm(residual)))


def surface_values(genes: Genes, coef, low, high, K):
    """P(K) (6) for raw features K (..., d): normalise by the learned bounds, then V c.
    Pure jnp in the dtype of K, so a jitted caller (the gait) can use it in float32."""
    Kn = normalise(K, low, high)
    flat = Kn.reshape(-1, Kn.shape[-1])
    return (design_matrix(genes, flat) @ coef).reshape(K.shape[:-1])


_surface_values_jit = jax.jit(surface_values)


@dataclasses.dataclass(frozen=True, eq=False)
class DecisionSurface:
    """A fitted P(K1..Kd): genes (m, d), coefficients (m + 1,) with the constant first, the
    feature bounds seen in learning, and a record of how it was fitted (``metadata``)."""

    genes: Genes
    coef: np.ndarray
    bounds: FeatureBounds
    metadata: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        d = len(np.asarray(self.bounds.low))
        genes = validate_genes(self.genes, d)
        coef = np.asarray(self.coef, dtype=np.float64)
        if coef.shape != (genes.kind.shape[0] + 1,) or not np.isfinite(coef).all():
            raise BasisError(f"coef must be {genes.kind.shape[0] + 1} finite values, got {coef.shape}")
        low = np.asarray(self.bounds.low, dtype=np.float64)
        high = np.asarray(self.bounds.high, dtype=np.float64)
        if low.shape != high.shape or not (np.isfinite(low).all() and (high > low).all()):
            raise BasisError("feature bounds need finite low < high for every feature")
        object.__setattr__(self, "genes", genes)
        object.__setattr__(self, "coef", coef)
        object.__setattr__(self, "bounds", FeatureBounds(low, high))

    @property
    def n_features(self) -> int:
        return len(self.bounds.low)

    def predict(self, K) -> np.ndarray:
        """P at features K (..., d) in float64 (K1, K2 in m, K3 in rad)."""
        K = np.asarray(K, dtype=np.float64)
        if K.ndim < 1 or K.shape[-1] != self.n_features:
            raise BasisError(f"K must be (..., {self.n_features}), got shape {K.shape}")
        with jax.enable_x64(True):
            out = _surface_values_jit(
                Genes(*(jnp.asarray(x) for x in self.genes)),
                jnp.asarray(self.coef), jnp.asarray(self.bounds.low), jnp.asarray(self.bounds.high),
                jnp.asarray(K.reshape(-1, self.n_features)),
            )
            return np.asarray(out, dtype=np.float64).reshape(K.shape[:-1])

    def to_dict(self) -> dict:
        return {
            "types": [[TYPES[k] for k in row] for row in self.genes.kind.tolist()],
            "a": self.genes.a.tolist(),
            "b": self.genes.b.tolist(),
            "coef": self.coef.tolist(),
            "bounds_low": self.bounds.low.tolist(),
            "bounds_high": self.bounds.high.tolist(),
            "metadata": self.metadata,
        }

    @classmethod
    def from_dict(cls, obj: dict) -> "DecisionSurface":
        try:
            kind = np.array([[TYPES.index(t) for t in row] for row in obj["types"]], dtype=np.int32)
            genes = Genes(kind, np.asarray(obj["a"], float), np.asarray(obj["b"], float))
            bounds = FeatureBounds(np.asarray(obj["bounds_low"], float), np.asarray(obj["bounds_high"], float))
            return cls(genes, np.asarray(obj["coef"], float), bounds, dict(obj.get("metadata", {})))
        except (KeyError, TypeError, ValueError, OverflowError) as exc:  # Overflow: float(10**400)
            if isinstance(exc, BasisError):
                raise
            raise BasisError(f"malformed decision surface: {type(exc).__name__}: {exc}") from exc
