r"""What noise explains: the noise level of a solve and the per-pixel goodness-of-fit test.

A converged pixel is ``ok`` only if its residual is one that noise explains. The test
(``POOR_FIT`` otherwise) is a $\chi^2$ test of the pixel's weighted cost $C$:

$$T = \frac{2C}{\sigma_p^2} \sim \chi^2_{\nu},\qquad \nu = n_{used} - d$$

($d$ = 3 unknowns for eq. 16, 2 for eq. 17), failed when $T > \kappa\, \chi^2_{\nu}(1 - \alpha)$
with $\alpha = 10^{-6}$ (Wilson–Hilferty quantile) and a margin $\kappa = 4$ (a residual twice
the noise's extreme). Pixels with $\nu < 1$ (exactly as many observations as unknowns) fit
any data and are not tested. The expected noise of a pixel is

$$\sigma_p^2 = \max(\hat\sigma^2 \max(1, \bar I_p / \langle \bar I \rangle)
  + (\tau \bar I_p)^2,\ (\epsilon_f I_p^{max})^2),$$

with $\hat\sigma$ the solve's noise level, a shot-noise allowance for pixels brighter than
the mean ($\bar I_p$: the RMS of the pixel's used observations), the model tolerance
$\tau$ (``model_tolerance``, default 0: see below), and a float floor
($\epsilon_f$ = `float_floor`: 10⁻⁵ in float32, 10⁻¹¹ in float64, relative to the pixel's
largest used value) for noise-free data.

**Model tolerance** $\tau$. With $\tau = 0$ the test asks that noise alone explain the
residual, so a wrong map or a wrong light makes the pixel ``POOR_FIT``. Real data are never
calibrated exactly, and with many lights the small misfit that calibration leaves is
itself far beyond the noise: rendered with the relief scene of ``bench_robust.py`` (96
lights, 0.3 % noise) and solved with light directions 0.4° off on average and intensities
known to 2 %, the generating map itself had 42 % of the pixels ok (their mean error 0.26°,
the others' 0.21°), the Lambertian robust solve 43 %; with $\tau = 0.01$ (a misfit of 1 %
of the pixel's intensity allowed per observation) 100 % and 99.4 % (worst ok pixel 0.89°
with the generating map); on the correctly calibrated render every pixel was ok with
either value. Set it to the relative accuracy of the calibration (about 0.01 for real
data). With few lights it hides more: a normal can absorb one grossly wrong light and leave
a residual within it (one light of 8 turned 60°, noise-free: ok pixels 48° wrong at
τ = 0.01; with 48 lights 0.77°). So `jaxps solve --model-tolerance` defaults to 0.01 only
from 48 lights on (`jaxps.cli.MODEL_TOLERANCE_LIGHTS`).

**Noise level** $\hat\sigma$: ``noise_std`` when given, else the smaller of two estimates
that noise bounds from below:

- from the images (``(K, H, W)`` stacks only), Immerkær's estimator (J. Immerkær, "Fast
  noise variance estimation", *Computer Vision and Image Understanding* 64(2), 1996): the
  3×3 operator $N = [[1,-2,1],[-2,4,-2],[1,-2,1]]$ cancels intensities that are locally
  quadratic, so $\hat\sigma = 1.4826\,\mathrm{median}|I * N| / 6$ over the pixels whose
  neighbourhood is inside the mask and usable (a median for robustness to edges), the
  median over the images; it does not depend on any fit, so a wrong light, a wrong
  ``imax`` or clipped images cannot raise it;
- from the fits: the lower quartile of $2C/\nu$ over the converged pixels of the chunk,
  divided by the lower quartile of $\chi^2_\nu/\nu$ at the mean $\nu$ (consistent for pure
  noise; a quartile
  rather than the median so that a misfit of most pixels does not hide itself).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .._xla import count_true, nth_smallest, scale_pow2

#: The χ² test's level α and margin κ (module docs).
ALPHA_Z = 4.753  # the standard normal quantile of 1 - 1e-6
MARGIN = 4.0
#: Quantile of the fit-based noise estimate and its normal quantile.
FIT_QUANTILE, FIT_QUANTILE_Z = 0.25, -0.6745


def float_floor(dtype) -> float:
    """The relative residual that float arithmetic alone explains (module docs)."""
    return 1e-11 if jnp.dtype(dtype) == jnp.float64 else 1e-5


def chi2_quantile_ratio(dof, z):
    r"""Wilson–Hilferty approximation of $\chi^2_\nu(p)/\nu$ for the normal quantile ``z``
    of ``p``: $(1 - 2/(9\nu) + z\sqrt{2/(9\nu)})^3$ (``dof`` an array, ≥ 1)."""
    a = 2.0 / (9.0 * dof)
    return jnp.maximum(1.0 - a + z * jnp.sqrt(a), 0.0) ** 3


def noise_rows(h: int, max_rows: int = 256) -> np.ndarray:
    """The image rows `image_noise` reads for an image of ``h`` rows: ``max_rows`` evenly
    spaced row triplets (centre ± 1), flattened (ascending, a row may repeat)."""
    centres = np.unique(np.linspace(1, h - 2, min(max_rows, h - 2)).round().astype(int))
    return (centres[:, None] + np.arange(-1, 2)[None, :]).ravel()


def image_noise(images: np.ndarray, shape, mask=None, threshold=0.0, saturation=np.inf,
                max_rows: int = 256) -> float:
    """Immerkær's noise estimate (module docs) of a ``(K, N)`` host stack whose pixels have
    the image shape ``shape`` (``(H, W)``; any other shape: ``inf``, no estimate), in the
    images' units: the median over the images of each image's estimate. At most
    ``max_rows`` row triplets per image are used (evenly spaced, `noise_rows`), so the
    cost is bounded for any image size."""
    if len(shape) != 2 or shape[0] < 3 or shape[1] < 3:
        return float("inf")
    h, w = shape
    rows = noise_rows(h, max_rows)
    m = np.ones((h, w), bool) if mask is None else np.asarray(mask).reshape(h, w)
    picked = (np.asarray(images[i]).reshape(h, w)[rows] for i in range(images.shape[0]))
    return rows_noise(picked, m[rows], threshold, saturation)


def rows_noise(picked, mask_rows, threshold=0.0, saturation=np.inf) -> float:
    """`image_noise` from the rows it reads: ``picked`` per image the ``(3T, W)`` rows
    `noise_rows` names (an iterable, or a ``(K, 3T, W)`` array), ``mask_rows (3T, W)`` the
    mask there. For sources read in bands (`jaxps.solver._stream`)."""
    w = mask_rows.shape[-1]
    m3 = np.asarray(mask_rows, bool).reshape(-1, 3, w)
    estimates = []
    for rows_i in picked:
        img = np.asarray(rows_i).reshape(-1, 3, w).astype(np.float64)
        with np.errstate(invalid="ignore"):
            good = m3 & np.isfinite(img) & (img > threshold) & (img < saturation)
        img = np.where(good, img, 0.0)
        r0, r1, r2 = img[:, 0], img[:, 1], img[:, 2]
        vert = r0 - 2.0 * r1 + r2  # second difference along the rows, (T, W)
        conv = vert[:, :-2] - 2.0 * vert[:, 1:-1] + vert[:, 2:]
        g = good.all(axis=1)
        g = g[:, :-2] & g[:, 1:-1] & g[:, 2:]
        vals = np.abs(conv[g])
        if vals.size >= 16:
            estimates.append(1.4826 * float(np.median(vals)) / 6.0)
    return float(np.median(estimates)) if estimates else float("inf")


def _lower_quantile(values, where, q):
    """The ``q``-quantile (the ``floor(q (n - 1)) + 1``-th smallest of the ``n`` selected) of
    the non-negative ``values (N,)`` where ``where`` (`jaxps._xla.nth_smallest`: no sort;
    inf when none is selected)."""
    n = count_true(where)
    rank = jnp.floor(q * jnp.maximum(n - 1, 0)).astype(jnp.int32) + 1
    return nth_smallest(values, where, rank)


def poor_fit(cost, dof, n_obs, brightness, expo, candidates, noise_img, noise_std, dtype,
             model_tolerance: float = 0.0):
    """``(poor, sigma_hat)``: which pixels fail the χ² test (module docs) and the noise
    level used (in the images' units).

    ``cost (N,)`` the pixels' costs in scaled units (images divided by ``2^expo (N,)``);
    ``dof (N,)`` their degrees of freedom; ``n_obs``, ``brightness (N,)`` the weighted count
    and sum of squares of the used (scaled) observations; ``candidates (N,)`` bool the
    converged pixels tested and used for the fit-based estimate; ``noise_img`` the image
    estimate (images' units, ``inf`` when none), ``noise_std`` the user's value or
    ``None``; ``model_tolerance`` the relative model error τ allowed (module docs).
    Everything is computed relative to the mean power-of-two scale of the tested
    pixels, so that no square of an intensity is formed (any finite scale, float32
    included)."""
    tested = candidates & (dof >= 1)
    nu = jnp.maximum(dof, 1).astype(dtype)
    # Reference: the mean exponent of the tested pixels (means rather than medians where
    # any typical value does: each exact quantile is a 32-pass loop, ~0.2 s of compilation).
    t = tested.astype(dtype)
    sums = jnp.sum(jnp.stack([t, t * expo.astype(dtype), t * nu]), axis=1)  # one reduction
    n_t = jnp.maximum(sums[0], 1.0)
    e_ref = jnp.round(sums[1] / n_t).astype(jnp.int32)
    rel = scale_pow2(jnp.ones_like(cost), jnp.clip(expo - e_ref, -120, 120))
    c_rel = cost * rel * rel  # cost in units of ref²

    def in_ref(x):
        return scale_pow2(jnp.asarray(x, dtype), -e_ref)

    if noise_std is not None:
        sigma2 = in_ref(noise_std) ** 2
    else:
        per_obs = 2.0 * c_rel / nu
        nu_med = jnp.round(sums[2] / n_t)
        q_fit = _lower_quantile(per_obs, tested, FIT_QUANTILE)
        fit = q_fit / jnp.maximum(chi2_quantile_ratio(nu_med, FIT_QUANTILE_Z), 1e-3)
        sigma2 = jnp.minimum(fit, in_ref(noise_img) ** 2)
    rms = jnp.sqrt(brightness / jnp.maximum(n_obs, 1.0)) * rel
    rms_med = jnp.sum(jnp.where(tested, rms, 0.0)) / n_t
    shot = jnp.maximum(1.0, rms / jnp.maximum(rms_med, jnp.finfo(dtype).tiny))
    floor = float_floor(dtype) * rel
    # The model's own error (calibration): a residual of `model_tolerance` times the
    # pixel's RMS intensity per observation, on top of the noise.
    expected = jnp.maximum(sigma2 * shot + (model_tolerance * rms) ** 2, floor * floor)
    limit = MARGIN * nu * chi2_quantile_ratio(nu, ALPHA_Z)
    poor = tested & (2.0 * c_rel > limit * expected)
    sigma_hat = scale_pow2(jnp.sqrt(jnp.where(jnp.isfinite(sigma2), sigma2, 0.0)), e_ref)
    return poor, sigma_hat
