r"""Designing rigs: a differentiable uniqueness margin and a gradient-based optimiser.

**Margin.** On a grid of visible normals $n_i$ with solid-angle weights $w_i$, let
$x_i = \sigma\,\hat J(n_i)$ for three lights ($\hat J = \tilde J/\lVert R\rVert^3$, the
$I_{\max}$-free Jacobian of eq. 44, and $\sigma = \pm 1$ its dominant sign on $A$, held
constant under differentiation) or $x_i = s(n_i)$ (the normalised smallest singular value of
$[R, \partial_\theta R, \partial_\phi R]$) for any number of lights. The margin is the soft
minimum over the lit region $A$

$$m = -\tau \log \frac{\sum_{i \in A} w_i e^{-x_i/\tau}}{\sum_{i\in A} w_i},$$

which tends to $\min_A x$ as $\tau \to 0$; $m > 0$ with $x = \sigma\hat J$ means $J$ keeps
one sign on $A$ (Theorem 6.1). **Coverage** (the completeness of §VII for the lit region)
is the soft solid-angle fraction of the visible hemisphere lit by every light,
$c = \sum_i w_i \prod_l \operatorname{sigmoid}(i_l^\top n_i/\varepsilon) / \sum_i w_i$.

**Objective** (minimised over the light zeniths and azimuths with optax Adam):

$$\mathcal L = \lambda\,\tau\operatorname{softplus}\bigl((m_0 - m)/\tau\bigr) - c,$$

a soft hinge that demands a margin $m_0$ and, once it is met, trades nothing more for margin
and grows the lit region instead. Zeniths are kept in
``[min_zenith_deg, max_zenith_deg]`` by a sigmoid reparametrisation. The result is
*certified* by [`jaxps.uniqueness.theorem61`][] at full resolution: the optimiser proposes,
the theorem decides.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike

from ..geometry import unit_from_angles
from ..lights import from_angles, to_angles
from ..reflectance import AbstractReflectanceMap
from ._common import as_rig, hemisphere_grid, lit_margin
from ._jacobian import local_quantities
from ._theorem61 import Theorem61Report, theorem61


def _margin_and_coverage(rmap, lights, normals, weights, temperature, softness, measure):
    jt, jh, s = jax.vmap(lambda n: local_quantities(rmap, lights, n))(normals)
    lit = lit_margin(lights, normals) > 0
    if measure == "J":
        sign = jax.lax.stop_gradient(jnp.sign(jnp.sum(jnp.where(lit, jh * weights, 0.0))))
        x = sign * jh
    else:
        x = s
    x = jnp.where(lit, x, 0.0)
    logw = jnp.where(lit, jnp.log(weights), -jnp.inf)
    m = -temperature * (
        jax.nn.logsumexp(-x / temperature + logw) - jax.nn.logsumexp(logw)
    )
    soft_lit = jnp.prod(jax.nn.sigmoid((normals @ lights.T) / softness), axis=-1)
    coverage = jnp.sum(weights * soft_lit) / jnp.sum(weights)
    return m, coverage


_margin_jit = eqx.filter_jit(_margin_and_coverage)


def _measure(measure, k):
    if measure == "auto":
        return "J" if k == 3 else "sigma"
    if measure not in ("J", "sigma"):
        raise ValueError(f"measure must be 'auto', 'J' or 'sigma', got {measure!r}")
    if measure == "J" and k != 3:
        raise ValueError("measure='J' needs three lights; use 'sigma' for K lights")
    return measure


def uniqueness_margin(
    rmap: AbstractReflectanceMap,
    lights: ArrayLike,
    *,
    resolution: int = 30,
    temperature: float = 0.01,
    measure: str = "auto",
) -> Array:
    r"""The differentiable soft-minimum margin $m$ of the module docstring (a scalar).

    **Arguments:** ``rmap``; ``lights`` ``(K, 3)``, $K \ge 3$ (differentiable: pass a traced
    array to ``jax.grad``); ``resolution`` the zenith samples of the grid; ``temperature``
    $\tau$; ``measure``: ``"J"`` ($\sigma\hat J$, three lights), ``"sigma"`` ($s$, any $K$)
    or ``"auto"`` (``"J"`` for three lights).

    **Returns:** $m$; $m > 0$ for ``"J"`` means $J$ one-signed on the sampled $A$ (up to the
    soft-min's bias, at most $\tau\log(1/w_{\min})$ below the true minimum).
    """
    lights = jnp.asarray(lights)
    k = lights.shape[0]
    grid = hemisphere_grid(resolution, lights.dtype)
    m, _ = _margin_jit(
        rmap, lights, grid.normals.reshape(-1, 3), grid.weights.reshape(-1), temperature, 0.02,
        _measure(measure, k),
    )
    return m


@dataclass(frozen=True)
class OptimizedRig:
    r"""Result of [`optimize_rig`][jaxps.uniqueness.optimize_rig].

    ``lights`` ``(K, 3)``; ``zenith_deg``, ``azimuth_deg`` its angles; ``report`` the
    certifying [`Theorem61Report`][jaxps.uniqueness.Theorem61Report]; ``margin`` and
    ``coverage`` at the end (optimiser grid); ``history`` the loss per step; ``seconds`` the
    wall time of the optimisation (compile included) and ``certify_seconds`` of the
    certificate.
    """

    lights: np.ndarray
    zenith_deg: np.ndarray
    azimuth_deg: np.ndarray
    report: Theorem61Report
    margin: float
    coverage: float
    history: np.ndarray
    seconds: float
    certify_seconds: float

    @property
    def unique(self) -> bool:
        return self.report.unique

    def __str__(self) -> str:
        angles = ", ".join(
            f"({z:.2f}°, {a:.2f}°)" for z, a in zip(self.zenith_deg, self.azimuth_deg)
        )
        return (
            f"optimised rig of {len(self.lights)} lights (zenith, azimuth): {angles}\n"
            f"  margin {self.margin:.4g}, coverage of A {100 * self.coverage:.1f}%, "
            f"{self.seconds:.1f} s\n" + "\n".join("  " + ln for ln in str(self.report).split("\n"))
        )


@eqx.filter_jit
def _run(rmap, params0, normals, weights, lo, hi, steps, lr, temperature, softness, target,
         hinge_weight, measure):
    import optax

    opt = optax.adam(lr)

    def lights_of(p):
        zen = lo + (hi - lo) * jax.nn.sigmoid(p[0])
        return unit_from_angles(zen, p[1])

    def loss(p):
        m, c = _margin_and_coverage(
            rmap, lights_of(p), normals, weights, temperature, softness, measure
        )
        hinge = temperature * jax.nn.softplus((target - m) / temperature)
        return hinge_weight * hinge - c, (m, c)

    def step(carry, _):
        p, state = carry
        (val, aux), g = jax.value_and_grad(loss, has_aux=True)(p)
        upd, state = opt.update(g, state, p)
        return (optax.apply_updates(p, upd), state), (val, aux[0], aux[1])

    (p, _), (hist, ms, cs) = jax.lax.scan(step, (params0, opt.init(params0)), None, steps)
    _, (m, c) = loss(p)
    return lights_of(p), hist, m, c


def optimize_rig(
    rmap: AbstractReflectanceMap,
    lights_init: ArrayLike,
    *,
    steps: int = 300,
    learning_rate: float = 0.03,
    resolution: int = 24,
    temperature: float = 0.01,
    target_margin: float | None = None,
    hinge_weight: float = 20.0,
    min_zenith_deg: float = 2.0,
    max_zenith_deg: float = 80.0,
    measure: str = "auto",
    certify_resolution: int = 90,
) -> OptimizedRig:
    r"""Optimise the zeniths and azimuths of a rig for uniqueness of $(I_{\max}, n)$ and a
    large lit region (module docstring), then certify it with
    [`theorem61`][jaxps.uniqueness.theorem61].

    **Arguments:**

    - ``rmap``: the map (its parameters are held fixed); ``lights_init``: ``(K, 3)``
      starting rig, $K \ge 3$ (the number of lights does not change; see
      [`minimal_unique_rig`][jaxps.uniqueness.minimal_unique_rig]).
    - ``steps``, ``learning_rate``: Adam settings (angles in radians internally).
    - ``resolution``, ``temperature``: the optimiser's grid and soft-min $\tau$.
    - ``target_margin``: $m_0$ (default $3\tau$); ``hinge_weight``: $\lambda$.
    - ``min_zenith_deg``, ``max_zenith_deg``: bounds on the light zeniths (degrees).
    - ``measure``: as in [`uniqueness_margin`][jaxps.uniqueness.uniqueness_margin].
    - ``certify_resolution``: grid of the final certificate.

    **Returns:** an [`OptimizedRig`][jaxps.uniqueness.OptimizedRig]; ``.unique`` is the
    certificate's verdict.
    """
    lights0 = as_rig(lights_init, min_lights=3)
    k = lights0.shape[0]
    meas = _measure(measure, k)
    dtype = lights0.dtype
    lo = np.deg2rad(min_zenith_deg)
    hi = np.deg2rad(max_zenith_deg)
    zen0, azi0 = (np.deg2rad(np.asarray(x, dtype=np.float64)) for x in to_angles(lights0))
    frac = np.clip((zen0 - lo) / (hi - lo), 1e-3, 1 - 1e-3)
    params0 = jnp.asarray(np.stack([np.log(frac / (1 - frac)), azi0]), dtype)
    grid = hemisphere_grid(resolution, dtype)
    target = 3.0 * temperature if target_margin is None else float(target_margin)
    t0 = time.perf_counter()
    lights, hist, m, c = _run(
        rmap, params0, grid.normals.reshape(-1, 3), grid.weights.reshape(-1),
        jnp.asarray(lo, dtype), jnp.asarray(hi, dtype), int(steps), float(learning_rate),
        float(temperature), 0.02, float(target), float(hinge_weight), meas,
    )
    lights = np.asarray(jax.block_until_ready(lights), dtype=np.float64)
    seconds = time.perf_counter() - t0
    lights = lights / np.linalg.norm(lights, axis=1, keepdims=True)
    t1 = time.perf_counter()
    report = theorem61(rmap, jnp.asarray(lights, dtype), resolution=certify_resolution)
    certify_seconds = time.perf_counter() - t1
    zen, azi = (np.asarray(x, dtype=np.float64) for x in to_angles(jnp.asarray(lights)))
    return OptimizedRig(
        lights=lights, zenith_deg=zen, azimuth_deg=azi, report=report, margin=float(m),
        coverage=float(c), history=np.asarray(hist), seconds=seconds,
        certify_seconds=certify_seconds,
    )


def minimal_unique_rig(
    rmap: AbstractReflectanceMap,
    lights_init: ArrayLike,
    *,
    max_lights: int = 6,
    **kwargs,
) -> OptimizedRig:
    r"""The fewest lights for which [`optimize_rig`][jaxps.uniqueness.optimize_rig] finds a
    rig that [`theorem61`][jaxps.uniqueness.theorem61] certifies unique.

    Tries $K = \max(3, K_0), \dots,$ ``max_lights``: the first from ``lights_init``
    ($K_0$ lights), the next from a uniform ring at the initial mean zenith. Keyword
    arguments go to ``optimize_rig``. Returns the first unique result, or the last one tried
    (``.unique`` False) if none is.
    """
    lights0 = np.asarray(as_rig(lights_init), dtype=np.float64)
    zen0, _ = to_angles(jnp.asarray(lights0))
    zmean = float(np.mean(np.asarray(zen0)))
    result = None
    for k in range(max(3, len(lights0)), int(max_lights) + 1):
        init = lights0 if k == len(lights0) else from_angles(
            zmean, 360.0 * np.arange(k) / k
        )
        result = optimize_rig(rmap, init, **kwargs)
        if result.unique:
            return result
    return result
