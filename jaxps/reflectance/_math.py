"""Numerically safe scalar functions used by the lobes (finite values and gradients everywhere)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike


# Degree-8 least-squares (Chebyshev) fit of h(u) = asin(sqrt(u))/sqrt(u) on [0, 1/2]:
# |relative error| < 7e-9, below float32 resolution. Used by the float32 path.
_H_COEFFS = (
    1.0000000050292353,
    0.16666578747077299,
    0.07503731118511607,
    0.043977270669110745,
    0.03650156608141869,
    -0.009285539821563325,
    0.11148437703609798,
    -0.13961783087986512,
    0.12518103690771276,
)


def _h_and_slope(u: Array) -> tuple[Array, Array]:
    """$P(u)$ and $P'(u)$ by Horner's rule (the degree-8 fit of $h$)."""
    h = jnp.asarray(_H_COEFFS[-1], u.dtype)
    dh = jnp.zeros_like(u)
    for c in _H_COEFFS[-2::-1]:
        dh = dh * u + h
        h = h * u + c
    return h, dh


@jax.custom_jvp
def _arccos_squared_f32(x: Array) -> Array:
    return _arccos_squared_f32_jvp((x,), (jnp.zeros_like(x),))[0]


@_arccos_squared_f32.defjvp
def _arccos_squared_f32_jvp(primals, tangents):
    # A hand-written derivative: differentiating the x < 0 branch automatically puts a
    # division by sqrt(u) on every element (both branches of the select are evaluated),
    # which doubled the cost of a solver iteration.
    (x,), (dx,) = primals, tangents
    neg = x < 0
    # u = (1 - |x|)/2 in [0, 1/2]; slightly negative just above x = 1, where the polynomial
    # continues the function analytically (value and slope continuous through x = 1).
    u = jnp.maximum(0.5 * (1.0 - jnp.abs(x)), -1e-3)
    h, dh = _h_and_slope(u)
    pos_sq = 4.0 * u * h * h  # arccos(|x|)^2 for x >= 0
    pos_slope = -2.0 * (h * h + 2.0 * u * h * dh)  # d/dx (4 u h^2), du/dx = -1/2
    a = 2.0 * jnp.sqrt(jnp.maximum(u, 0.0)) * h  # arccos(|x|) = arccos(-x) for x < 0
    # x < 0: arccos(x) = pi - a and d arccos(x)/dx = -1/sqrt(1 - x^2), 1 - x^2 = 4u(1 - u).
    neg_slope = -2.0 * (jnp.pi - a) * jax.lax.rsqrt(jnp.maximum(4.0 * u * (1.0 - u), 1e-30))
    value = jnp.where(neg, (jnp.pi - a) ** 2, pos_sq)
    return value, jnp.where(neg, neg_slope, pos_slope) * dx


def arccos_squared(x: ArrayLike) -> Array:
    r"""$\arccos(x)^2$ with a finite derivative at $x = 1$.

    $\arccos$ itself has an infinite slope at 1, but its square is smooth there:
    with $u = (1 - x)/2$, $\arccos(x) = 2\arcsin\sqrt{u}$, so
    $\arccos(x)^2 = 4u\,h(u)^2$ with $h(u) = \arcsin(\sqrt u)/\sqrt u$ analytic in $u$.
    For $u < 10^{-3}$ the Taylor series $h = 1 + u/6 + 3u^2/40 + 5u^3/112 + 35u^4/1152$ is used
    (truncation error < 1e-16), elsewhere the closed form. The derivative at $x = 1$ is $-2$.

    $u$ is clipped to $[-10^{-3}, 1]$, i.e. $x \in [-1, 1.002]$: slightly above 1 (where
    rounding puts $n_s^\top n$ for $n \approx n_s$) the series continues the function
    analytically ($-\operatorname{arccosh}(x)^2$), so value and slope stay continuous
    through $x = 1$; a clip at exactly $x = 1$ would halve the derivative there and zero it
    just above.

    In float32 (and narrower) a branch-free polynomial is used instead, because XLA:CPU
    lowers ``arcsin``/``arccos`` to ``atan2`` (~30× an ``exp``): for $x \ge 0$,
    $4u\,P(u)^2$ with $P$ a degree-8 fit of $h$ on $[0, 1/2]$ (relative error < 7e-9), and
    for $x < 0$, $(\pi - 2\sqrt{u'}P(u'))^2$ with $u' = (1 + x)/2$, with a hand-written
    derivative ($-2\arccos(x)/\sqrt{1-x^2}$, the $x \ge 0$ branch by Horner's rule on
    $P$ and $P'$) so that no division is evaluated. It agrees with the float64 path to
    float32 rounding, values and slopes (tested in tests/test_solver.py).
    """
    x = jnp.asarray(x)
    if x.dtype in (jnp.float32, jnp.float16, jnp.bfloat16):
        return _arccos_squared_f32(x)
    u = jnp.clip(0.5 * (1.0 - x), -1e-3, 1.0)
    small = u < 1e-3
    u_big = jnp.where(small, 0.25, u)
    s = jnp.sqrt(u_big)
    h_big = jnp.arcsin(s) / s
    h_small = 1.0 + u * (1.0 / 6.0 + u * (3.0 / 40.0 + u * (5.0 / 112.0 + u * (35.0 / 1152.0))))
    h = jnp.where(small, h_small, h_big)
    return 4.0 * u * h * h


def positive_power(x: ArrayLike, c: ArrayLike) -> Array:
    r"""$\max(x, 0)^c$ with finite gradients (0 where $x \le 0$), for $c > 0$."""
    x = jnp.asarray(x)
    pos = x > 0
    xs = jnp.where(pos, x, 1.0)
    return jnp.where(pos, jnp.exp(c * jnp.log(xs)), 0.0)


def as_float(x: ArrayLike) -> Array:
    """Convert a parameter to a floating JAX array (float32 by default, float64 under x64)."""
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    return x
