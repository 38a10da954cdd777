"""Basis families (11)-(13), design matrices and the float64 Gram least squares."""

import subprocess
import sys
import textwrap
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from foothold.basis import (
    EXP,
    POWER,
    SIN,
    BasisError,
    FeatureBounds,
    Genes,
    IllConditionedWarning,
    design_matrix,
    design_matrix_grid,
    factor,
    grid_factors,
    grid_gram,
    grid_values,
    least_squares,
    solve_gram,
    solve_normal_equations,
    validate_genes,
)

LSTSQ_TOLERANCE = 1e-8  # relative, on well-conditioned problems (cond(V) <= 1e3)


def _matrix_with_condition(rng, n, m, condition):
    u, _ = np.linalg.qr(rng.normal(size=(n, m)))
    v, _ = np.linalg.qr(rng.normal(size=(m, m)))
    s = np.logspace(0, -np.log10(condition), m)
    # uneven column scales, as basis columns of different families have
    return (u * s) @ v.T * np.logspace(-3, 3, m)[None, :]


@pytest.mark.parametrize("condition", [1.0, 10.0, 1e2, 1e3])
def test_matches_numpy_lstsq_conditioning_sweep(rng, condition):
    V = _matrix_with_condition(rng, 200, 8, condition)
    r = rng.normal(size=200)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no ridge, no dropped rows on these
        got = least_squares(V, r)
    ref, *_ = np.linalg.lstsq(V, r, rcond=None)
    np.testing.assert_allclose(got.coef, ref, rtol=LSTSQ_TOLERANCE, atol=0)
    assert got.ridge == 0.0 and got.dropped_rows == 0
    assert got.residual_norm == pytest.approx(np.linalg.norm(V @ ref - r), rel=1e-10)


def test_ill_conditioned_gets_ridge_warning_and_record(rng):
    V = rng.normal(size=(100, 4))
    V = np.concatenate([V, V[:, :1] * 2.0 + 1e-13 * rng.normal(size=(100, 1))], axis=1)
    r = rng.normal(size=100)
    with pytest.warns(IllConditionedWarning):
        got = least_squares(V, r)
    assert got.ridge > 0 and got.condition > 1e12
    assert np.isfinite(got.coef).all()
    ref, *_ = np.linalg.lstsq(V, r, rcond=None)
    # the ridge gives up only the near-null direction: residual within 0.1 % of the LS optimum
    best = np.linalg.norm(V @ ref - r)
    assert best * (1 - 1e-12) <= got.residual_norm <= best * (1 + 1e-3)


def test_non_finite_rows_dropped_with_warning(rng):
    V = rng.normal(size=(50, 3))
    r = V @ np.array([1.0, -2.0, 0.5])
    V_bad, r_bad = V.copy(), r.copy()
    V_bad[3, 1], V_bad[7, 0], r_bad[9] = np.inf, np.nan, -np.inf
    with pytest.warns(UserWarning, match="3 row"):
        got = least_squares(V_bad, r_bad)
    assert got.dropped_rows == 3
    np.testing.assert_allclose(got.coef, [1.0, -2.0, 0.5], rtol=1e-10)


def test_inf_never_reaches_lapack_returns_quickly():
    # LAPACK's SVD never returns on a matrix with inf on XLA:CPU; a regression must fail here,
    # not hang the suite, so the call runs in a child process with a timeout.
    code = textwrap.dedent(
        """
        import warnings, numpy as np
        from foothold.basis import least_squares, solve_gram
        import jax, jax.numpy as jnp
        V = np.ones((30, 3)); V[:, 1] = np.arange(30.0); V[:, 2] = np.arange(30.0) ** 2
        V[5, 2] = np.inf; V[6, 0] = -np.inf; V[7, 1] = np.nan
        warnings.simplefilter("ignore")
        print(least_squares(V, np.arange(30.0)).dropped_rows)
        with jax.enable_x64(True):
            sol = solve_gram(jnp.asarray(V), jnp.arange(30.0), jnp.ones(30))
            print(bool(sol.ok), bool(np.isfinite(np.asarray(sol.coef)).all()))
        """
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["3", "False", "True"]


def test_all_rows_bad_or_bad_shapes_raise():
    with pytest.raises(BasisError):
        least_squares(np.full((4, 2), np.nan), np.zeros(4))
    with pytest.raises(BasisError):
        least_squares(np.zeros((4, 2)), np.zeros(3))
    with pytest.raises(BasisError):
        least_squares(np.zeros(4), np.zeros(4))


def test_solve_gram_weights_and_masked_columns(rng):
    V = rng.normal(size=(60, 4))
    r = V @ np.array([0.5, 1.0, 0.0, -1.0]) + 0.01 * rng.normal(size=60)
    weight = (np.arange(60) % 3 != 0).astype(float)
    active = np.array([True, True, False, True])
    with jax.enable_x64(True):
        sol = solve_gram(jnp.asarray(V), jnp.asarray(r), jnp.asarray(weight), jnp.asarray(active))
        coef = np.asarray(sol.coef)
    keep = weight > 0
    ref, *_ = np.linalg.lstsq(V[keep][:, active], r[keep], rcond=None)
    assert coef[2] == 0.0
    np.testing.assert_allclose(coef[active], ref, rtol=1e-9)


def test_factor_families():
    x = jnp.array([-0.5, 0.0, 0.7])
    np.testing.assert_allclose(factor(POWER, 0.2, 2.6, x), (np.asarray(x) - 0.2) ** 3, rtol=1e-6)
    np.testing.assert_allclose(factor(SIN, 0.3, 1.5, x), np.sin(1.5 * np.asarray(x) - 0.3), rtol=1e-6)
    np.testing.assert_allclose(factor(EXP, 0.1, 0.8, x), np.exp(-0.8 * (np.asarray(x) - 0.1)), rtol=1e-6)
    # b = 0 makes every family a constant: how the EA switches an element off
    for kind in (POWER, EXP):
        np.testing.assert_allclose(factor(kind, 0.4, 0.0, x), 1.0)


def test_grid_design_matrix_equals_direct(rng):
    m, d = 5, 3
    genes = Genes(
        kind=jnp.asarray(rng.integers(0, 3, (m, d)), jnp.int32),
        a=jnp.asarray(rng.uniform(-1, 1, (m, d)), jnp.float32),
        b=jnp.asarray(rng.uniform(0, 3, (m, d)), jnp.float32),
    )
    levels = np.stack([np.linspace(-1, 1, 4), np.linspace(-0.5, 1, 4), np.linspace(-1, 0.3, 4)])
    cells = np.stack(np.unravel_index(np.arange(4**d), (4,) * d), axis=1)  # C order
    Kn = np.stack([levels[j, cells[:, j]] for j in range(d)], axis=1)
    direct = design_matrix(genes, jnp.asarray(Kn, jnp.float32))
    on_grid = design_matrix_grid(genes, jnp.asarray(levels, jnp.float32))
    assert direct.shape == on_grid.shape == (4**d, m + 1)
    np.testing.assert_allclose(on_grid, direct, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(direct[:, 0], 1.0)


@pytest.mark.parametrize("d", [2, 3])
def test_grid_gram_and_values_equal_the_design_matrix_products(rng, d):
    P, m, L = 4, 5, 4
    weight = rng.uniform(0, 2, L**d) * (rng.uniform(size=L**d) > 0.3)  # empty cells weigh 0
    r = rng.normal(size=L**d)
    coef = rng.normal(size=(P, m + 1))
    with jax.enable_x64(True):
        genes = Genes(jnp.asarray(rng.integers(0, 3, (P, m, d)), jnp.int32),
                      jnp.asarray(rng.uniform(-1, 1, (P, m, d))), jnp.asarray(rng.uniform(0, 3, (P, m, d))))
        levels = jnp.asarray(np.sort(rng.uniform(-1, 1, (d, L)), axis=1))
        F = grid_factors(genes, levels)
        G, h, ok = grid_gram(F, jnp.asarray(weight), jnp.asarray(weight * r))
        values = np.asarray(grid_values(F, jnp.asarray(coef)))
        for p in range(P):
            V = np.asarray(design_matrix_grid(jax.tree.map(lambda x: x[p], genes), levels))
            np.testing.assert_allclose(G[p], V.T @ (weight[:, None] * V), rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(h[p], V.T @ (weight * r), rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(values[p], V @ coef[p], rtol=1e-12, atol=1e-12)
        assert np.asarray(ok).all()
        # inf in a cell of weight 0 still marks the genome (no inf/NaN may reach LAPACK)
        _, _, ok = grid_gram(F.at[0, 1, 2, 3].set(jnp.inf), jnp.asarray(weight), jnp.asarray(weight * r))
    assert np.asarray(ok).tolist() == [True, True, False, True]


@pytest.mark.parametrize("n_singular", [0, 3, 12])  # none / few / more than EXACT_CONDITION_SUBSET
def test_screened_condition_gives_the_exact_ridge_and_coefficients(rng, n_singular):
    V = rng.normal(size=(20, 50, 6)) * np.logspace(-2, 2, 6)
    V[:n_singular, :, 5] = 3.0 * V[:n_singular, :, 2]  # collinear columns: these need the ridge
    G = np.einsum("bni,bnk->bik", V, V)
    h = np.einsum("bni,bn->bi", V, rng.normal(size=(20, 50)))
    with jax.enable_x64(True):
        exact = solve_normal_equations(jnp.asarray(G), jnp.asarray(h))
        screened = solve_normal_equations(jnp.asarray(G), jnp.asarray(h), exact_condition=False)
    ridged = np.asarray(exact.ridge) > 0
    assert ridged.sum() == n_singular
    np.testing.assert_array_equal(screened.ridge, exact.ridge)
    np.testing.assert_allclose(screened.coef, exact.coef, rtol=1e-12)
    np.testing.assert_array_equal(screened.condition[ridged], exact.condition[ridged])
    assert np.all(np.asarray(screened.condition) >= np.asarray(exact.condition) * (1 - 1e-9))


def test_feature_bounds_normalise_and_contain():
    bounds = FeatureBounds.from_data(np.array([[0.0, 1.0], [2.0, 1.0]]))
    Kn = np.asarray(bounds.normalise(jnp.array([[0.0, 1.0], [2.0, 1.0], [1.0, 1.0]])))
    np.testing.assert_allclose(Kn[:, 0], [-1.0, 1.0, 0.0])
    np.testing.assert_allclose(Kn[:, 1], 0.0)
    inside = np.asarray(bounds.contains(jnp.array([[1.0, 1.0], [2.5, 1.0]])))
    assert inside.tolist() == [True, False]


def test_validate_genes_rejects_bad():
    ok = Genes(np.zeros((2, 3), int), np.zeros((2, 3)), np.ones((2, 3)))
    validate_genes(ok, 3)
    with pytest.raises(BasisError):
        validate_genes(ok, 2)
    with pytest.raises(BasisError):
        validate_genes(Genes(np.full((2, 3), 4), ok.a, ok.b))
    with pytest.raises(BasisError):
        validate_genes(Genes(ok.kind, ok.a, -ok.b))
    with pytest.raises(BasisError):
        validate_genes(Genes(ok.kind, np.full((2, 3), np.nan), ok.b))
