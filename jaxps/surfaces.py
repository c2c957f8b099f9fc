r"""Synthetic test surfaces: an analytic hemisphere and the random spectral surfaces of the
thesis (§3.4: fractal, Mulvanney, Ogilvy, sand ripple), plus its roughness measures (§3.1.1).

Conventions (SPEC §1): arrays are indexed ``[row, col]``; $x$ grows with the column, $y$ grows
**up** (against the row index), $z$ (the height/depth) points to the camera. Pixel centres are
at $x = (c - (W-1)/2)\,\Delta$, $y = ((H-1)/2 - r)\,\Delta$ with $\Delta$ = ``pixel_size``.
Gradients are $p = \partial z/\partial x$ and $q = \partial z/\partial y$ (so
$q = -\partial z/\partial r\,/\Delta$), normals $n = (-p, -q, 1)/\sqrt{1+p^2+q^2}$.

Spectral surfaces. Frequencies are in **cycles per pixel**: $u$ along $x$, $v$ along $y$ (up),
both in $[-1/2, 1/2)$, $\omega = \sqrt{u^2+v^2}$. A surface of power spectrum $S(u, v)$ is
synthesised with random phase: its DFT is

$$Z_{kl} = \sqrt{H W\,S(u_l, v_k)}\;e^{i\varphi_{kl}},$$

$\varphi$ the phase of the DFT of white Gaussian noise drawn from the given ``jax.random`` key
(uniform and Hermitian-symmetric, so the height is real). With this normalisation the
periodogram $|\mathrm{DFT}(z)|^2/(HW)$ *equals* $S$ on every bin, and the variance is the
Riemann sum $\frac{1}{HW}\sum S$. ``random_amplitude=True`` multiplies by the noise DFT
instead (Rayleigh amplitudes, $\mathbb E|Z|^2 = HWS$: a Gaussian random field). The DC bin is
set to 0 (zero mean) and, for even sizes, the Nyquist row/column too, so that the sampled
height is a real trigonometric polynomial whose gradients $p, q$ are computed *exactly* in the
Fourier domain ($P = 2\pi i u Z/\Delta$, $Q = 2\pi i v Z/\Delta$). The surfaces are periodic.
A spectrum that is not symmetric under $(u, v) \to (-u, -v)$ (the sand ripple) cannot belong
to a real surface; it is symmetrised as $\tfrac12[S(u, v) + S(-u, -v)]$.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, PRNGKeyArray

from .geometry import normal_from_gradient

__all__ = [
    "Surface",
    "Roughness",
    "pixel_grid",
    "sphere",
    "from_spectrum",
    "fractal",
    "mulvanney",
    "ogilvy",
    "sand_ripple",
    "roughness",
]


class Surface(NamedTuple):
    """A height field with its exact gradients and normals (a pytree; works through jit).

    - `depth`: ``(H, W)`` height $z$ towards the camera (alias: the ``height`` property).
    - `normals`: ``(H, W, 3)`` unit normals $(-p, -q, 1)/\\sqrt{1+p^2+q^2}$.
    - `p`, `q`: ``(H, W)`` gradients $\\partial z/\\partial x$, $\\partial z/\\partial y$ ($y$ up).
    - `mask`: ``(H, W)`` bool, where the surface is defined.

    Outside the mask depth, ``p`` and ``q`` are 0 and the normal is the zero vector.
    """

    depth: Float[Array, "H W"]
    normals: Float[Array, "H W 3"]
    p: Float[Array, "H W"]
    q: Float[Array, "H W"]
    mask: Bool[Array, "H W"]

    @property
    def height(self) -> Float[Array, "H W"]:
        """Alias of ``depth``."""
        return self.depth


class Roughness(NamedTuple):
    """Roughness measures of thesis §3.1.1 (eqs. 3.1–3.4); see [`jaxps.surfaces.roughness`][]."""

    sigma_s: Float[Array, ""]
    r_cla: Float[Array, ""]
    p_rms: Float[Array, ""]
    q_rms: Float[Array, ""]


# ---------------------------------------------------------------------------------------------
# validation helpers


def _parse_size(size, name: str) -> tuple[int, int]:
    if isinstance(size, (int, np.integer)) and not isinstance(size, bool):
        shape = (int(size), int(size))
    elif (
        isinstance(size, (tuple, list))
        and len(size) == 2
        and all(isinstance(s, (int, np.integer)) and not isinstance(s, bool) for s in size)
    ):
        shape = (int(size[0]), int(size[1]))
    else:
        raise ValueError(f"{name}: size must be an int or a pair (H, W) of ints, got {size!r}")
    if min(shape) < 2:
        raise ValueError(f"{name}: size must be at least 2 along each axis, got {shape}")
    return shape


def _float_dtype(dtype) -> np.dtype:
    dt = jnp.dtype(jnp.float64 if dtype is None else dtype)
    if not jnp.issubdtype(dt, jnp.floating):
        raise ValueError(f"dtype must be a floating dtype, got {dtype!r}")
    return jax.dtypes.canonicalize_dtype(dt)


def _concrete(x):
    """``float(x)`` if ``x`` is a concrete real scalar, else None (a tracer)."""
    try:
        a = np.asarray(x, dtype=float)
    except Exception:
        return None
    if a.shape != ():
        raise ValueError(f"expected a scalar, got shape {a.shape}")
    return float(a)


def _check_positive(name: str, **values) -> None:
    for label, v in values.items():
        c = _concrete(v)
        if c is not None and not (np.isfinite(c) and c > 0):
            raise ValueError(f"{name}: {label} must be a positive finite number, got {v!r}")


def _check_finite(name: str, **values) -> None:
    for label, v in values.items():
        c = _concrete(v)
        if c is not None and not np.isfinite(c):
            raise ValueError(f"{name}: {label} must be finite, got {v!r}")


# ---------------------------------------------------------------------------------------------
# grids and the sphere


def pixel_grid(
    size: int | tuple[int, int], *, pixel_size: float = 1.0, dtype=None
) -> tuple[Float[Array, "H W"], Float[Array, "H W"]]:
    r"""Pixel-centre coordinates $x = (c - (W-1)/2)\Delta$, $y = ((H-1)/2 - r)\Delta$.

    **Returns:** ``(x, y)``, each of shape ``(H, W)``; $y$ decreases down the rows.
    """
    h, w = _parse_size(size, "pixel_grid")
    dt = _float_dtype(dtype)
    x = (jnp.arange(w, dtype=dt) - (w - 1) / 2) * pixel_size
    y = ((h - 1) / 2 - jnp.arange(h, dtype=dt)) * pixel_size
    return jnp.broadcast_to(x[None, :], (h, w)), jnp.broadcast_to(y[:, None], (h, w))


@functools.partial(jax.jit, static_argnames=("shape", "dtype"))
def _sphere(radius, pixel_size, *, shape, dtype):
    x, y = pixel_grid(shape, pixel_size=pixel_size, dtype=dtype)
    r2 = radius * radius
    rho2 = x * x + y * y
    inside = rho2 < r2
    z = jnp.sqrt(jnp.where(inside, r2 - rho2, 1.0))  # double-where: finite gradients outside
    depth = jnp.where(inside, z, 0.0)
    p = jnp.where(inside, -x / z, 0.0)
    q = jnp.where(inside, -y / z, 0.0)
    normals = jnp.where(inside[..., None], jnp.stack([x, y, z], axis=-1) / radius, 0.0)
    return Surface(depth, normals, p, q, inside)


def sphere(
    size: int | tuple[int, int],
    radius: float | None = None,
    *,
    pixel_size: float = 1.0,
    dtype=None,
) -> Surface:
    r"""Hemisphere $z = \sqrt{R^2 - x^2 - y^2}$ centred in the image, seen from above.

    Analytic normals $n = (x, y, z)/R$ and gradients $p = -x/z$, $q = -y/z$ (SPEC §1 frame).
    The mask is the open disc $x^2 + y^2 < R^2$ (strictly inside the rim); outside it
    everything is 0 (normals the zero vector). Near the rim the slopes grow without bound
    ($n_z \to 0$): integrators and renderers may want to erode the mask or weight by $n_z$.

    **Arguments:**

    - `size`: ``N`` (square) or ``(H, W)``, each >= 2.
    - `radius`: $R$ in the units of ``pixel_size``. Default
      $\max(\min(H,W)/2 - 1,\ \min(H,W)/4)\cdot$``pixel_size``: the rim lies one pixel inside
      the image border, i.e. half a pixel inside the outermost pixel centres.
    - `pixel_size`: $\Delta$, the spacing of pixel centres.
    - `dtype`: float dtype (default: JAX's default float, float32 unless x64 is on).

    **Returns:** a [`jaxps.surfaces.Surface`][].
    """
    shape = _parse_size(size, "sphere")
    _check_positive("sphere", pixel_size=pixel_size)
    if radius is None:
        radius = max(min(shape) / 2 - 1, min(shape) / 4) * pixel_size
    _check_positive("sphere", radius=radius)
    dt = _float_dtype(dtype)
    return _sphere(jnp.asarray(radius, dt), jnp.asarray(pixel_size, dt), shape=shape, dtype=dt)


# ---------------------------------------------------------------------------------------------
# spectral synthesis


def _frequencies(shape, dtype):
    """(u, v) in cycles per pixel on the DFT grid; v along y (up), i.e. minus the row
    frequency."""
    h, w = shape
    u = jnp.asarray(np.fft.fftfreq(w), dtype)[None, :]
    v = -jnp.asarray(np.fft.fftfreq(h), dtype)[:, None]
    return jnp.broadcast_to(u, shape), jnp.broadcast_to(v, shape)


def _dropped_bins(shape) -> np.ndarray:
    """DC and (even sizes) Nyquist row/column: bins set to zero."""
    h, w = shape
    drop = np.zeros(shape, bool)
    drop[0, 0] = True
    if h % 2 == 0:
        drop[h // 2, :] = True
    if w % 2 == 0:
        drop[:, w // 2] = True
    return drop


@functools.partial(jax.jit, static_argnames=("random_amplitude", "has_rms"))
def _synthesise(key, psd, rms, pixel_size, *, random_amplitude, has_rms):
    h, w = psd.shape
    dt = psd.dtype
    u, v = _frequencies((h, w), dt)
    psd = jnp.where(jnp.asarray(_dropped_bins((h, w))) | ~jnp.isfinite(psd), 0.0, psd)
    noise = jnp.fft.fft2(jax.random.normal(key, (h, w), dt))
    if random_amplitude:
        spec = jnp.sqrt(psd) * noise
    else:
        mag = jnp.abs(noise)
        phase = noise / jnp.where(mag > 0, mag, 1.0)
        spec = jnp.sqrt(psd * (h * w)) * phase
    z = jnp.real(jnp.fft.ifft2(spec))
    twopi_i = 2j * np.pi
    p = jnp.real(jnp.fft.ifft2(twopi_i * u * spec)) / pixel_size
    q = jnp.real(jnp.fft.ifft2(twopi_i * v * spec)) / pixel_size
    if has_rms:
        cur = jnp.sqrt(jnp.mean(z * z))
        s = rms / jnp.where(cur > 0, cur, 1.0)
        z, p, q = z * s, p * s, q * s
    z, p, q = z.astype(dt), p.astype(dt), q.astype(dt)
    return Surface(z, normal_from_gradient(p, q), p, q, jnp.ones((h, w), bool))


def from_spectrum(
    key: PRNGKeyArray,
    size: int | tuple[int, int],
    psd_fn: Callable[[Array, Array], Array],
    *,
    rms: float | None = None,
    pixel_size: float = 1.0,
    dtype=None,
    random_amplitude: bool = False,
) -> Surface:
    r"""Random-phase periodic surface of power spectrum ``psd_fn(u, v)`` (module docstring).

    **Arguments:**

    - `key`: a ``jax.random`` key; the same key gives the same surface.
    - `size`: ``N`` or ``(H, W)``, each >= 2.
    - `psd_fn`: ``S(u, v)`` on arrays of frequencies in cycles per pixel, $u$ along $x$
      (columns), $v$ along $y$ (up). It is symmetrised as $\tfrac12[S(u,v) + S(-u,-v)]$;
      non-finite values (singularities) are set to 0, as are DC and the Nyquist bins.
    - `rms`: if given, the height is rescaled to this rms (= $\sigma_s$, the mean being 0) and
      ``p, q`` with it; the scale factor of ``psd_fn`` then cancels.
    - `pixel_size`: spacing $\Delta$ of the pixels, the unit of $x, y$ in ``p = dz/dx``.
    - `dtype`: float dtype (default: JAX's default float).
    - `random_amplitude`: Rayleigh amplitudes (Gaussian field) instead of exact
      $\sqrt{HWS}$.

    **Returns:** a [`jaxps.surfaces.Surface`][] with an all-True mask; zero-mean, periodic
    height and its exact spectral gradients and normals.
    """
    shape = _parse_size(size, "from_spectrum")
    _check_positive("from_spectrum", pixel_size=pixel_size)
    if rms is not None:
        _check_positive("from_spectrum", rms=rms)
    dt = _float_dtype(dtype)
    u, v = _frequencies(shape, dt)
    psd = 0.5 * (jnp.asarray(psd_fn(u, v), dt) + jnp.asarray(psd_fn(-u, -v), dt))
    if psd.shape != shape:
        raise ValueError(f"from_spectrum: psd_fn returned shape {psd.shape}, expected {shape}")
    return _synthesise(
        key, psd, jnp.asarray(1.0 if rms is None else rms, dt), jnp.asarray(pixel_size, dt),
        random_amplitude=bool(random_amplitude), has_rms=rms is not None,
    )


def _min_spacing(u, v):
    """Smallest frequency-bin spacing, used to clamp point singularities."""
    h, w = u.shape
    return min(1.0 / h, 1.0 / w)


def fractal(
    key: PRNGKeyArray,
    size: int | tuple[int, int],
    *,
    k: float = 1.0,
    rms: float | None = None,
    pixel_size: float = 1.0,
    dtype=None,
    random_amplitude: bool = False,
) -> Surface:
    r"""Fractal ("rock") surface, $S(\omega) = k/\omega^3$ (thesis eq. 3.21, Pentland 1988).

    Isotropic; $\omega$ in cycles per pixel; the $\omega = 0$ singularity is the DC bin, which
    is set to 0. Other arguments as in [`jaxps.surfaces.from_spectrum`][].
    """
    _check_positive("fractal", k=k)

    def psd(u, v):
        om = jnp.maximum(jnp.sqrt(u * u + v * v), _min_spacing(u, v))
        return k / om**3

    return from_spectrum(key, size, psd, rms=rms, pixel_size=pixel_size, dtype=dtype,
                         random_amplitude=random_amplitude)


def mulvanney(
    key: PRNGKeyArray,
    size: int | tuple[int, int],
    *,
    k: float = 1.0,
    omega_c: float = 0.05,
    rms: float | None = None,
    pixel_size: float = 1.0,
    dtype=None,
    random_amplitude: bool = False,
) -> Surface:
    r"""Mulvanney ("malv") surface, $S(\omega) = k\,(\omega^2/\omega_c^2 + 1)^{-3/2}$
    (thesis eq. 3.22).

    Isotropic, flat below the cut-off ``omega_c`` and $\propto\omega^{-3}$ above it;
    ``omega_c`` in cycles per pixel (default 0.05, a 20-pixel wavelength).
    """
    _check_positive("mulvanney", k=k, omega_c=omega_c)

    def psd(u, v):
        return k * ((u * u + v * v) / omega_c**2 + 1.0) ** -1.5

    return from_spectrum(key, size, psd, rms=rms, pixel_size=pixel_size, dtype=dtype,
                         random_amplitude=random_amplitude)


def ogilvy(
    key: PRNGKeyArray,
    size: int | tuple[int, int],
    *,
    k: float = 1.0,
    u_c: float = 0.02,
    v_c: float = 0.1,
    rms: float | None = None,
    pixel_size: float = 1.0,
    dtype=None,
    random_amplitude: bool = False,
) -> Surface:
    r"""Ogilvy ("ogil") surface, $S(u, v) = k/((u_c^2 + u^2)(v_c^2 + v^2))$ (thesis eq. 3.23,
    spelled "Ogilvey" there).

    Directional: cut-offs ``u_c`` along $x$ and ``v_c`` along $y$ in cycles per pixel
    (defaults 0.02 and 0.1: power concentrated at low $u$, so features are elongated along
    $x$).
    """
    _check_positive("ogilvy", k=k, u_c=u_c, v_c=v_c)

    def psd(u, v):
        return k / ((u_c**2 + u * u) * (v_c**2 + v * v))

    return from_spectrum(key, size, psd, rms=rms, pixel_size=pixel_size, dtype=dtype,
                         random_amplitude=random_amplitude)


def sand_ripple(
    key: PRNGKeyArray,
    size: int | tuple[int, int],
    *,
    k: float = 1.0,
    omega_c: float = 0.05,
    omega_d: float = 0.0,
    rms: float | None = None,
    pixel_size: float = 1.0,
    dtype=None,
    random_amplitude: bool = False,
) -> Surface:
    r"""Sand-ripple ("sand") surface, $S(u, v) = k/((u-\omega_c)^2 + (v-\omega_d)^2)^{3/2}$
    (thesis eq. 3.24).

    The spectrum peaks at the ripple frequency $(\omega_c, \omega_d)$ (cycles per pixel along
    $x$ and $y$; defaults 0.05 and 0: crests along $y$, 20-pixel wavelength). Being a real
    surface its spectrum is symmetrised, $\tfrac12[S(u,v) + S(-u,-v)]$, i.e. half the power
    sits at $-(\omega_c, \omega_d)$. The point singularity is clamped: the distance to the peak
    is floored at one frequency bin, $\min(1/H, 1/W)$, so a peak bin gets the value of its
    nearest neighbours. ``omega_c`` and ``omega_d`` must lie in $[-1/2, 1/2]$, not both 0.
    """
    _check_positive("sand_ripple", k=k)
    _check_finite("sand_ripple", omega_c=omega_c, omega_d=omega_d)
    oc, od = _concrete(omega_c), _concrete(omega_d)
    if oc is not None and od is not None:
        if abs(oc) > 0.5 or abs(od) > 0.5:
            raise ValueError(
                f"sand_ripple: omega_c and omega_d are in cycles per pixel and must lie in "
                f"[-0.5, 0.5], got ({oc}, {od})"
            )
        if oc == 0 and od == 0:
            raise ValueError("sand_ripple: omega_c and omega_d are both 0 (that is fractal())")

    def psd(u, v):
        d = jnp.sqrt((u - omega_c) ** 2 + (v - omega_d) ** 2)
        return k / jnp.maximum(d, _min_spacing(u, v)) ** 3

    return from_spectrum(key, size, psd, rms=rms, pixel_size=pixel_size, dtype=dtype,
                         random_amplitude=random_amplitude)


# ---------------------------------------------------------------------------------------------
# roughness


@jax.jit
def _central_gradients(s, dx, dy):
    g_row, g_col = jnp.gradient(s)
    return g_col / dx, -g_row / dy


def roughness(
    surface_or_height: Surface | Float[ArrayLike, "H W"],
    *,
    mask: Bool[ArrayLike, "H W"] | None = None,
    dx: float = 1.0,
    dy: float = 1.0,
) -> Roughness:
    r"""Roughness measures of thesis §3.1.1, averaged over the (masked) pixels.

    With $n$ pixels, $\bar s$ the mean height and bars the means of the slopes:

    $$\sigma_s = \sqrt{\tfrac1n\sum (s - \bar s)^2},\quad
    R_{cla} = \tfrac1n\sum |s - \bar s|,\quad
    p_{rms} = \sqrt{\tfrac1n\sum (p - \bar p)^2},\quad
    q_{rms} = \sqrt{\tfrac1n\sum (q - \bar q)^2}.$$

    Reading of eq. (3.2), $R_{cla} = \frac1n\sum|s(x)|$: the centre-line average is measured
    from the centre (mean) line, so the mean is removed first; for the zero-mean spectral
    surfaces both readings coincide.

    **Arguments:**

    - `surface_or_height`: a [`jaxps.surfaces.Surface`][] (its exact ``p``, ``q`` and mask are
      used; `dx`/`dy` are ignored) or an ``(H, W)`` height array, whose slopes are then taken by
      central differences (one-sided at the border) with spacing `dx`, `dy` and $q$ pointing
      up: $q = -\partial s/\partial r / \Delta y$.
    - `mask`: optional extra mask (combined with the surface's).

    **Returns:** a [`jaxps.surfaces.Roughness`][] ``(sigma_s, r_cla, p_rms, q_rms)``.
    """
    if isinstance(surface_or_height, Surface):
        s = jnp.asarray(surface_or_height.depth)
        p = jnp.asarray(surface_or_height.p)
        q = jnp.asarray(surface_or_height.q)
        m = jnp.asarray(surface_or_height.mask, bool)
    else:
        s = jnp.asarray(surface_or_height)
        if s.ndim != 2 or min(s.shape) < 2:
            raise ValueError(f"roughness: height must be a 2-D array, at least 2×2, got {s.shape}")
        _check_positive("roughness", dx=dx, dy=dy)
        s = s.astype(jnp.result_type(s.dtype, jnp.float32))
        p, q = _central_gradients(s, dx, dy)
        m = jnp.ones(s.shape, bool)
    if mask is not None:
        mask = jnp.asarray(mask, bool)
        if mask.shape != s.shape:
            raise ValueError(f"roughness: mask shape {mask.shape} != height shape {s.shape}")
        m = m & mask
    return _roughness(s, p, q, m)


@jax.jit
def _roughness(s, p, q, m):
    n = jnp.maximum(jnp.sum(m), 1)

    def mean(a):
        return jnp.sum(jnp.where(m, a, 0.0)) / n

    ds = s - mean(s)
    dp = p - mean(p)
    dq = q - mean(q)
    return Roughness(
        sigma_s=jnp.sqrt(mean(ds * ds)),
        r_cla=mean(jnp.abs(ds)),
        p_rms=jnp.sqrt(mean(dp * dp)),
        q_rms=jnp.sqrt(mean(dq * dq)),
    )
