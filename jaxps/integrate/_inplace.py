r"""[`masked_poisson`][jaxps.integrate.masked_poisson] for normal maps larger than memory:
the same functional and solver, in NumPy/SciPy, in place, in float32.

The JAX solver keeps some twenty image-sized arrays alive inside one compiled call
(measured: ~120 bytes per pixel, 3 GB at 5000²). This one computes the same thing —
unit edge weights, the DCT-preconditioned conjugate gradients of ``_pcg`` (same start,
stopping rule, residual recomputation every 10 steps, zero-mean gauge over the linked
pixels) — with seven float32 arrays and three boolean ones (~32 bytes per pixel): the
gradients are formed band by band from a row reader and never held whole, the operator is
applied by row blocks, and the Neumann preconditioner is SciPy's DCT-II/III pair (the
Makhoul transform of ``_dct`` computes the same DCT).

Results equal the JAX solver's to the CG tolerance (float32: relative residual ``1e-5``),
not bit for bit (other summation orders; ``tests/test_outofcore.py``).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

__all__ = ["masked_poisson_inplace"]

_BLOCK = 256  # rows per block of the element-wise passes


def _blocks(h: int):
    for i in range(0, h, _BLOCK):
        yield i, min(h, i + _BLOCK)


def _axpy(y: np.ndarray, a: float, x: np.ndarray) -> None:
    """``y += a x`` in place by row blocks (no image-sized temporary)."""
    a = np.float32(a)
    for i, j in _blocks(y.shape[0]):
        y[i:j] += a * x[i:j]


def _dot(a: np.ndarray, b: np.ndarray) -> float:
    """``sum(a * b)`` accumulated in float64 by row blocks."""
    return float(sum(np.dot(a[i:j].ravel().astype(np.float64), b[i:j].ravel())
                     for i, j in _blocks(a.shape[0])))


class _Operator:
    """The weighted graph Laplacian $D^\\top W D$ with unit weights on the edges whose two
    pixels are valid, and its DCT preconditioner restricted to the linked pixels."""

    def __init__(self, valid: np.ndarray, dx: float, dy: float):
        h, w = valid.shape
        self.wx = valid[:, 1:] & valid[:, :-1]
        self.wy = valid[1:] & valid[:-1]
        deg = np.zeros((h, w), np.uint8)
        deg[:, 1:] += self.wx
        deg[:, :-1] += self.wx
        deg[1:] += self.wy
        deg[:-1] += self.wy
        self.linked = deg > 0
        del deg
        self.idx2 = np.float32(1.0 / dx**2)
        self.idy2 = np.float32(1.0 / dy**2)
        lam_r = (2.0 - 2.0 * np.cos(np.pi * np.arange(h) / h)) / dy**2
        lam_c = (2.0 - 2.0 * np.cos(np.pi * np.arange(w) / w)) / dx**2
        self.lam_r, self.lam_c = lam_r.astype(np.float32), lam_c.astype(np.float32)

    def apply(self, z: np.ndarray, out: np.ndarray) -> np.ndarray:
        """``out = A z`` (`_dx_t(wx _dx_op(z))/dx² + _dy_t(wy _dy_op(z))/dy²`)."""
        h = z.shape[0]
        out[...] = 0.0
        for i, j in _blocks(h):
            e = (z[i:j, 1:] - z[i:j, :-1]) * self.wx[i:j]
            e *= self.idx2
            out[i:j, :-1] -= e
            out[i:j, 1:] += e
        for i, j in _blocks(h - 1):
            e = (z[i:j] - z[i + 1:j + 1]) * self.wy[i:j]
            e *= self.idy2
            out[i:j] += e
            out[i + 1:j + 1] -= e
        return out

    def precond(self, r: np.ndarray, out: np.ndarray) -> np.ndarray:
        """``out = lf · N⁻¹(lf · r)``, N the Neumann Laplacian of the rectangle (zero mean)."""
        import scipy.fft

        np.multiply(r, self.linked, out=out)
        c = scipy.fft.dctn(out, type=2, workers=-1, overwrite_x=True)
        for i, j in _blocks(c.shape[0]):
            den = self.lam_r[i:j, None] + self.lam_c[None, :]
            if i == 0:
                den[0, 0] = 1.0
            c[i:j] /= den
        c[0, 0] = 0.0
        z = scipy.fft.idctn(c, type=2, workers=-1, overwrite_x=True)
        np.multiply(z, self.linked, out=out)
        return out


def masked_poisson_inplace(
    gradient_rows: Callable[[int, int], tuple[np.ndarray, np.ndarray, np.ndarray]],
    shape: tuple[int, int],
    *,
    dx: float = 1.0,
    dy: float = 1.0,
    tol: float = 1e-5,
    max_steps: int = 2000,
    fill_value: float = 0.0,
    band_rows: int = 256,
) -> tuple[np.ndarray, dict]:
    r"""Depth over a mask from gradients read by rows: `masked_poisson` with unit weights
    (module docs).

    **Arguments:**

    - ``gradient_rows(r0, r1)``: ``(p, q, valid)`` of rows ``r0:r1`` (``p``, ``q`` float,
      ``valid`` bool: inside the mask with finite gradients — the ``valid`` of
      `masked_poisson`); called once per band of ``band_rows`` (+ 1 overlapping) rows.
    - ``shape``: ``(H, W)``; ``dx``, ``dy``, ``tol``, ``max_steps``, ``fill_value`` as for
      `masked_poisson` (``tol`` default: its float32 value).

    **Returns:** ``(depth (H, W) float32, info)``, ``info`` with ``num_steps`` and
    ``rel_residual`` (recomputed) like `MaskedInfo`.
    """
    h, w = shape
    f32 = np.float32
    valid = np.zeros((h, w), bool)
    b = np.zeros((h, w), f32)  # D^T W g, band by band (one row of overlap for the q edges)
    q_prev = v_prev = None
    for r0 in range(0, h, band_rows):
        r1 = min(h, r0 + band_rows)
        p, q, v = gradient_rows(r0, r1)
        p = np.where(v, p, 0.0).astype(f32)
        q = np.where(v, q, 0.0).astype(f32)
        valid[r0:r1] = v
        ex = (v[:, 1:] & v[:, :-1]) * (f32(0.5) * (p[:, :-1] + p[:, 1:])) / f32(dx)
        b[r0:r1, 1:] += ex
        b[r0:r1, :-1] -= ex
        if q_prev is not None:  # the vertical edge between the previous band and this one
            qq, vv = np.concatenate([q_prev, q]), np.concatenate([v_prev, v])
            lo = r0 - 1
        else:
            qq, vv, lo = q, v, r0
        ey = (vv[:-1] & vv[1:]) * (f32(0.5) * (qq[:-1] + qq[1:])) / f32(dy)
        b[lo:lo + len(ey)] += ey
        b[lo + 1:lo + 1 + len(ey)] -= ey
        q_prev, v_prev = q[-1:], v[-1:]
    op = _Operator(valid, dx, dy)

    x = np.empty((h, w), f32)
    r = np.empty((h, w), f32)
    z = np.empty((h, w), f32)
    ad = np.empty((h, w), f32)
    bnorm = np.sqrt(_dot(b, b))
    safe = bnorm if bnorm > 0 else 1.0
    op.precond(b, x)
    np.subtract(b, op.apply(x, ad), out=r)
    op.precond(r, z)
    d = z.copy()
    gamma = _dot(r, z)
    thresh = tol * safe
    k = 0
    while np.sqrt(_dot(r, r)) > thresh and k < max_steps and gamma > 0:
        op.apply(d, ad)
        dad = _dot(d, ad)
        alpha = gamma / dad if dad > 0 else 0.0
        _axpy(x, alpha, d)
        k += 1
        if k % 10 == 0:
            np.subtract(b, op.apply(x, ad), out=r)
        else:
            _axpy(r, -alpha, ad)
        op.precond(r, z)
        gamma_new = _dot(r, z)
        beta = gamma_new / gamma if gamma > 0 else 0.0
        if dad <= 0:
            gamma_new = 0.0
        d *= f32(beta)
        d += z
        gamma = gamma_new
    del d, z
    np.subtract(b, op.apply(x, ad), out=r)
    res = np.sqrt(_dot(r, r)) / safe
    del r, ad, b
    lf = op.linked
    n = max(int(np.count_nonzero(lf)), 1)
    mean = sum(float(np.sum(x[i:j][lf[i:j]], dtype=np.float64)) for i, j in _blocks(h)) / n
    x -= f32(mean)
    x[~lf] = 0.0
    x[~valid] = f32(fill_value)
    return x, {"num_steps": k, "rel_residual": float(res), "converged": k < max_steps}
