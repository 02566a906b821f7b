"""Constraint penalties (flexjax.objective, paper eq. 15)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from flexjax import objective


def _reference_sign_penalty(margins, weight):
    # Literal eq. (15) with g_j = sign(margin_j), one constraint at a time.
    margins = np.asarray(margins, dtype=float)
    out = np.zeros(margins.shape[:-1])
    for index in np.ndindex(*margins.shape[:-1]):
        out[index] = weight * sum(min(0.0, float(np.sign(m))) ** 2 for m in margins[index])
    return out


def test_sign_penalty_counts_violations():
    margins = jnp.array([[0.5, -0.1, 0.0, -3.0], [1.0, 1.0, 1.0, 1.0], [-1e-12, 2.0, 2.0, 2.0]])
    penalty = objective.sign_penalty(margins, 100.0)
    np.testing.assert_array_equal(penalty, [200.0, 0.0, 100.0])
    np.testing.assert_array_equal(penalty, _reference_sign_penalty(margins, 100.0))
    assert objective.sign_penalty(margins).shape == (3,)  # default weight: paper's 100
    np.testing.assert_array_equal(objective.sign_penalty(margins), penalty)


def test_sign_penalty_batch_weight_and_nan():
    margins = jnp.array([[-1.0, -1.0], [-1.0, 1.0]])
    np.testing.assert_array_equal(objective.sign_penalty(margins, jnp.array([1.0, 10.0])), [2, 10])
    with pytest.raises(ValueError):
        objective.sign_penalty(margins, jnp.ones(3))
    assert np.isnan(float(objective.sign_penalty(jnp.array([1.0, jnp.nan]), 1.0)))
    assert not bool(objective.satisfied(jnp.array([1.0, jnp.nan])))


def test_smooth_penalty_value_and_gradient():
    margins = jnp.array([0.3, -0.2, -1.0, 0.0])
    scale = jnp.array([1.0, 0.5, 2.0, 1.0])
    expected = 7.0 * ((0.2 / 0.5) ** 2 + (1.0 / 2.0) ** 2)
    assert float(objective.smooth_penalty(margins, 7.0, scale)) == pytest.approx(expected, 1e-14)
    grad = jax.grad(lambda m: objective.smooth_penalty(m, 7.0, scale))(margins)
    np.testing.assert_allclose(grad, [0.0, 7.0 * 2 * -0.2 / 0.25, 7.0 * 2 * -1.0 / 4.0, 0.0])
    # Zero gradient inside the feasible set.
    np.testing.assert_array_equal(
        jax.grad(lambda m: objective.smooth_penalty(m, 7.0))(jnp.array([0.1, 2.0])), [0.0, 0.0]
    )


def test_smooth_penalty_batched_with_vector_scale():
    """(..., m) margins with an (m,) scale must broadcast explicitly (rank promotion raises)."""
    margins = -jnp.ones((2, 3, 4))
    scale = jnp.array([1.0, 2.0, 4.0, 0.5])
    penalty = objective.smooth_penalty(margins, 1.0, scale)
    assert penalty.shape == (2, 3)
    np.testing.assert_allclose(penalty, np.full((2, 3), 1 + 0.25 + 1 / 16 + 4))


def test_increment_margins():
    two_degrees = math.radians(2.0)
    increments = jnp.radians(jnp.array([[[1.0, -3.0], [2.0, 0.0]], [[-2.5, 0.5], [0.0, 0.0]]]))
    margins = objective.increment_margins(increments)  # default: paper's 2°
    assert margins.shape == (2, 4)
    np.testing.assert_allclose(
        margins, two_degrees - np.abs(np.reshape(np.asarray(increments), (2, 4))), atol=1e-15
    )
    np.testing.assert_array_equal(objective.sign_penalty(margins, 100.0), [100.0, 100.0])
    assert objective.PAPER_MAX_INCREMENT == pytest.approx(two_degrees)
    # Per-joint bound (n,): joint 1 allowed 5°.
    per_joint = objective.increment_margins(increments, jnp.radians(jnp.array([2.0, 5.0])))
    np.testing.assert_array_equal(objective.sign_penalty(per_joint, 1.0), [0.0, 1.0])
    np.testing.assert_array_equal(objective.satisfied(per_joint), [True, False])


def test_endpoint_margins():
    errors = jnp.array([[0.004, 0.012, 0.010], [0.0, 0.001, 0.002]])
    margins = objective.endpoint_margins(errors)  # default: paper's 10 mm
    np.testing.assert_allclose(margins, 0.010 - np.asarray(errors))
    np.testing.assert_array_equal(objective.sign_penalty(margins, 100.0), [100.0, 0.0])
    np.testing.assert_allclose(
        objective.endpoint_margins(errors, jnp.array([0.01, 0.02, 0.01])),
        [[0.006, 0.008, 0.0], [0.01, 0.019, 0.008]],
    )


def test_case_4_penalises_both_families():
    """The paper's g_2 + g_3 cancels when one holds and one fails; both sums must be paid."""
    increments = jnp.radians(jnp.array([[[1.0], [3.0]]]))  # one of two increments violated
    errors = jnp.array([0.005, 0.001])  # end-point constraint satisfied everywhere
    inc = objective.increment_margins(increments[0])
    end = objective.endpoint_margins(errors)
    combined = objective.sign_penalty(jnp.concatenate([inc, end]), 100.0)
    assert float(combined) == 100.0
    assert float(combined) == float(
        objective.sign_penalty(inc, 100.0) + objective.sign_penalty(end, 100.0)
    )
    # What the paper's sum would give for the violated point (g_2 = -1, g_3 = +1): no penalty.
    assert min(0.0, -1.0 + 1.0) ** 2 == 0.0


def test_penalties_under_jit_and_vmap():
    margins = jax.random.normal(jax.random.PRNGKey(0), (5, 6))
    for fn in (
        lambda m: objective.sign_penalty(m, 3.0),
        lambda m: objective.smooth_penalty(m, 3.0, 0.5),
    ):
        eager = fn(margins)
        np.testing.assert_allclose(jax.jit(fn)(margins), eager, rtol=1e-14)
        np.testing.assert_allclose(jax.vmap(fn)(margins), eager, rtol=1e-14)
