r"""Model selection: fit several maps to the same images and compare them in one table.

For each candidate map the parameters are fitted ([`calibrate`][jaxps.fit.calibrate] when
the normals are known, else [`joint`][jaxps.fit.joint]); then the normals are solved with the
fitted map and compared with the reference normals when those are given. Columns:

- ``n_params``: fitted map parameters $k$ (plus a global $I_{\max}$ if fitted);
- ``rms``: root-mean-square intensity residual over the $M$ used observations;
- ``aic`` $= M\ln(\mathrm{RSS}/M) + 2k$, ``bic`` $= M\ln(\mathrm{RSS}/M) + k\ln M$ (Gaussian
  noise; the per-pixel unknowns of a joint fit are the same for every map and left out);
- ``mean_deg`` / ``rms_deg``: angular error of the solved normals (``NaN`` without a
  reference), over the pixels the solve reports ``ok``;
- ``well_posed``: the fit's verdict.
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike

from ..geometry import angular_error_deg
from ..solver import solve
from ._calibrate import calibrate
from ._joint import joint
from ._report import FitResult

__all__ = ["compare_models", "ModelComparison"]


@dataclasses.dataclass(frozen=True)
class ModelComparison:
    """Result of [`compare_models`][jaxps.fit.compare_models]: ``rows`` (one dict per map,
    sorted by BIC), ``fits`` ({name: FitResult}) and ``table`` (formatted text)."""

    rows: list[dict]
    fits: dict[str, FitResult]
    table: str

    def __str__(self) -> str:
        return self.table


def compare_models(
    images: ArrayLike,
    lights: ArrayLike,
    maps: dict,
    *,
    normals: ArrayLike | None = None,
    normals_true: ArrayLike | None = None,
    imax: ArrayLike | float | None = None,
    mask: ArrayLike | None = None,
    **fit_kwargs,
) -> ModelComparison:
    r"""Fit every map of ``maps`` ({name: start map}) to the same data and tabulate.

    **Arguments:**

    - ``images`` ``(K, H, W)``, ``lights`` ``(K, 3)``.
    - ``normals``: known normals ``(H, W, 3)`` → calibration fits; ``None`` → joint fits.
    - ``normals_true``: reference normals for the reconstruction error (default:
      ``normals``).
    - ``imax``: known $I_{\max}$ or ``None`` (see the fits' gauges).
    - ``mask``: pixel mask; ``fit_kwargs``: passed to the fits.

    **Returns:** a [`ModelComparison`][jaxps.fit.ModelComparison].
    """
    images = jnp.asarray(images)
    ref = normals if normals_true is None else normals_true
    if mask is None and normals is not None:
        mask = jnp.linalg.norm(jnp.asarray(normals), axis=-1) > 0.5
    rows, fits = [], {}
    for name, rmap0 in maps.items():
        if normals is not None:
            res = calibrate(images, lights, normals, rmap0, imax=imax, mask=mask, **fit_kwargs)
            sol = solve(images, lights, res.rmap, imax=res.imax if imax is not None else None,
                        mask=mask)
        else:
            res = joint(images, lights, rmap0, imax=imax, mask=mask, **fit_kwargs)
            sol = res.solve_result
        rep = res.report
        k = sum(1 for p in rep.params.values() if not p.fixed)
        m = max(rep.n_obs, 1)
        rss = max(rep.rms_residual**2 * m, 1e-300)
        if ref is not None:
            err = np.asarray(angular_error_deg(sol.normals, jnp.asarray(ref, sol.normals.dtype)))
            sel = np.asarray(sol.ok)
            if mask is not None:
                sel = sel & np.asarray(mask, bool)
            mean_deg = float(np.mean(err[sel])) if sel.any() else math.nan
            rms_deg = float(np.sqrt(np.mean(err[sel] ** 2))) if sel.any() else math.nan
        else:
            mean_deg = rms_deg = math.nan
        rows.append(dict(
            name=name, n_params=k, rms=rep.rms_residual,
            aic=m * math.log(rss / m) + 2 * k, bic=m * math.log(rss / m) + k * math.log(m),
            mean_deg=mean_deg, rms_deg=rms_deg, well_posed=rep.well_posed,
        ))
        fits[name] = res
    rows.sort(key=lambda r: r["bic"])
    head = (f"{'map':<22} {'k':>3} {'rms':>10} {'AIC':>12} {'BIC':>12} {'mean°':>8} "
            f"{'rms°':>8}  well posed")
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(
            f"{r['name']:<22} {r['n_params']:>3} {r['rms']:>10.4g} {r['aic']:>12.1f} "
            f"{r['bic']:>12.1f} {r['mean_deg']:>8.3f} {r['rms_deg']:>8.3f}  {r['well_posed']}"
        )
    return ModelComparison(rows=rows, fits=fits, table="\n".join(lines))
