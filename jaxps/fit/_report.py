r"""Fit results, parameter uncertainties and the well-posedness verdict.

**Uncertainty** (Gauss–Newton / delta method). With the weighted residual vector $e(u)$ of
$M$ observations at the optimum $\hat u$ and its Jacobian $J = \partial e/\partial u$
($M \times P$, through the solver's implicit function theorem for the joint fit),

$$\mathrm{Cov}(\hat u) \approx \hat\sigma^2 (J^\top J)^{-1},\qquad
\hat\sigma^2 = \frac{\lVert e\rVert^2}{M - d},\qquad
\mathrm{std}(x_i) = \left|\frac{dx_i}{du_i}\right| \sqrt{\mathrm{Cov}(\hat u)_{ii}},$$

where $d$ counts every fitted unknown (the $P$ parameters plus the per-pixel normals and
$I_{\max}$ of the joint fit) and $x_i = T_i(u_i)$ are the parameters in their natural range
([`jaxps.fit._params`]).

**Conditioning.** The Gauss–Newton Hessian $A = J^\top J$ is scaled to unit diagonal,
$\tilde A = D^{-1/2} A D^{-1/2}$, $D = \mathrm{diag}(A)$ (invariant to the parameters' units
and to the reparametrisation). Its condition number $\kappa = \lambda_{\max}/\lambda_{\min}$
measures how flat the loss is along the worst direction; the eigenvector of $\lambda_{\min}$,
mapped back to the parameters, names the flat combination (e.g. $I_{\max}$ against the
albedos). A parameter with no effect on the loss makes a zero column: $\kappa = \infty$.

**Verdict.** The fit is *well posed* unless one of these holds (each adds to ``message``):

1. no redundancy: $M - d \le 0$ (as many unknowns as equations);
2. $\kappa >$ ``cond_tol``;
3. a parameter's relative standard deviation $\mathrm{std}(x)/\max(|x|, 0.05)$ exceeds
   ``rel_std_tol``;
4. (joint fit) more than ``ambiguous_tol`` of the pixels are ``Status.AMBIGUOUS`` in the final
   multi-start solve (Theorem 6.1's per-pixel non-uniqueness);
5. (joint fit) two starts reach losses within 1 % (or both at the noise floor) with parameters
   further apart than their uncertainties (the multi-start check).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np


@dataclasses.dataclass(frozen=True)
class ParamEstimate:
    """One fitted (or fixed) scalar parameter."""

    value: float
    """Estimate, in the parameter's natural units and range."""
    std: float
    """Gauss–Newton (delta-method) standard deviation; 0 for a fixed parameter."""
    fixed: bool = False
    """Held at its start value (by ``fixed=`` or by the scale gauge)."""
    at_bound: bool = False
    """The estimate sits at the edge of its range (e.g. $b \\to 0$): the data prefer a value
    outside it and ``std`` is not meaningful."""


@dataclasses.dataclass(frozen=True)
class FitReport:
    """Diagnostics of a fit. ``str(report)`` prints a readable summary."""

    loss_history: np.ndarray
    """$\\tfrac12\\lVert e\\rVert^2$ after each accepted outer iteration (first: the start)."""
    params: dict[str, ParamEstimate]
    """Estimates by parameter name (see [`jaxps.fit._params`])."""
    well_posed: bool
    """The verdict (module docs)."""
    condition_number: float
    """$\\kappa$ of the unit-diagonal Gauss–Newton Hessian."""
    flat_direction: dict[str, float]
    """Eigenvector of the smallest eigenvalue of the scaled Hessian, by parameter name."""
    message: str
    """Why the verdict is what it is, and the gauge used."""
    rms_residual: float
    """$\\sqrt{\\lVert e\\rVert^2 / M}$ in image intensity units."""
    n_obs: int
    """$M$, the number of observations used."""
    n_unknowns: int
    """$d$, all fitted unknowns (parameters, plus per-pixel ones in the joint fit)."""
    gauge: str = ""
    """How the $I_{\\max}\\cdot$albedo scale degeneracy was fixed."""
    extra: dict[str, Any] = dataclasses.field(default_factory=dict)
    """Fit-specific details (e.g. the multi-start results, status counts, timings)."""

    def __str__(self) -> str:
        lines = [
            f"well posed: {self.well_posed}   condition number: {self.condition_number:.3g}   "
            f"rms residual: {self.rms_residual:.4g}   loss: {self.loss_history[0]:.4g} -> "
            f"{self.loss_history[-1]:.4g} ({len(self.loss_history) - 1} steps)",
        ]
        if self.gauge:
            lines.append(f"gauge: {self.gauge}")
        lines.append(f"{'parameter':<28} {'value':>11} {'std':>10}")
        for name, p in self.params.items():
            tag = " (fixed)" if p.fixed else (" (at bound)" if p.at_bound else "")
            lines.append(f"{name:<28} {p.value:>11.5g} {p.std:>10.3g}{tag}")
        if self.flat_direction:
            items = self.flat_direction.items()
            flat = " ".join(f"{v:+.2f}·{k}" for k, v in items if abs(v) > 0.1)
            lines.append(f"flattest direction: {flat}")
        lines.append(self.message)
        return "\n".join(lines)


@dataclasses.dataclass(frozen=True)
class FitResult:
    """Result of [`calibrate`][jaxps.fit.calibrate], [`joint`][jaxps.fit.joint] and
    [`calibrate_lights`][jaxps.fit.calibrate_lights]."""

    rmap: Any
    """The fitted reflectance map (a map like any other: pass it to ``jaxps.solve``)."""
    imax: Any
    """$I_{\\max}$: a scalar (calibration: given or the fitted global value) or the
    per-pixel ``(H, W)`` map of the final solve (joint fit, eq. 16)."""
    report: FitReport
    """Loss history, uncertainties and the well-posedness verdict."""
    normals: Any = None
    """Joint fit: ``(H, W, 3)`` normals solved with the fitted map; else the given normals."""
    solve_result: Any = None
    """Joint fit: the final [`SolveResult`][jaxps.SolveResult] (multi-start, statuses)."""
    lights: Any = None
    """Light calibration: the refined ``(K, 3)`` unit light directions."""
    intensities: Any = None
    """Light calibration: ``(K,)`` relative light intensities (the first is 1)."""

    def __str__(self) -> str:
        return f"{type(self.rmap).__name__} fit\n{self.report}"


def analyse(
    e: np.ndarray,
    jac: np.ndarray,
    names: list[str],
    values: np.ndarray,
    dxdu: np.ndarray,
    *,
    n_extra_unknowns: int = 0,
    cond_tol: float = 1e6,
    rel_std_tol: float = 0.25,
    bound_tol: float = 1e-2,
) -> dict[str, Any]:
    r"""Uncertainty and conditioning from the weighted residuals ``e (M,)`` and their Jacobian
    ``jac (M, P)`` with respect to the unconstrained parameters.

    **Returns** a dict: ``std`` (P,), ``at_bound`` (P,) bool, ``condition_number``,
    ``flat_direction`` ({name: weight}), ``redundancy`` ($M - d$), ``sigma2`` and
    ``problems`` (list of strings; empty means well posed).
    """
    e = np.asarray(e, dtype=float)
    jac = np.asarray(jac, dtype=float)
    m = int(e.size)
    p = len(names)
    redundancy = m - p - int(n_extra_unknowns)
    problems = []
    if redundancy <= 0:
        problems.append(
            f"no redundancy: {m} observations for {p + n_extra_unknowns} unknowns, so every "
            "parameter value explains the data exactly (not identifiable)"
        )
    sigma2 = float(e @ e) / max(redundancy, 1)
    if p == 0:
        return dict(std=np.zeros(0), at_bound=np.zeros(0, bool), condition_number=1.0,
                    flat_direction={}, redundancy=redundancy, sigma2=sigma2, problems=problems)
    a = jac.T @ jac
    d = np.diag(a).copy()
    dead = ~(d > 1e-30 * max(float(np.max(d)), 1e-300))
    dsq = np.sqrt(np.where(dead, 1.0, d))
    an = a / dsq[:, None] / dsq[None, :]
    an[dead, :] = 0.0
    an[:, dead] = 0.0
    lam, vec = np.linalg.eigh(an)
    lmax = max(float(lam[-1]), 1e-300)
    lmin = float(lam[0])
    cond = float("inf") if (lmin <= 1e-15 * lmax or np.any(dead)) else lmax / lmin
    v = vec[:, 0]
    # Express the flat direction in the parameters' natural units (relative steps).
    vx = v / dsq * dxdu
    scale = np.maximum(np.abs(values), 0.05)
    vx = vx / scale
    if np.any(dead):
        vx = dead.astype(float)
    vx = vx / max(float(np.max(np.abs(vx))), 1e-300)
    flat = {n: float(w) for n, w in zip(names, vx)}
    cov_u = sigma2 * np.linalg.pinv(a, rcond=1e-14)
    std = np.sqrt(np.maximum(np.diag(cov_u), 0.0)) * np.abs(dxdu)
    std = np.where(dead, np.inf, std)
    if redundancy <= 0:
        std = np.full_like(std, np.nan)  # no residual left to estimate the noise from
    at_bound = np.abs(dxdu) < bound_tol
    if cond > cond_tol:
        combo = " ".join(f"{w:+.2f}·{n}" for n, w in flat.items() if abs(w) > 0.1)
        problems.append(
            f"flat direction: condition number {cond:.3g} > {cond_tol:.3g}; the loss barely "
            f"changes along {combo}"
        )
    rel = std / np.maximum(np.abs(values), 0.05)
    bad = [(n, r) for n, r, b in zip(names, rel, at_bound) if (r > rel_std_tol and not b)
           and redundancy > 0]
    if bad:
        problems.append(
            "poorly determined: "
            + ", ".join(f"{n} (relative std {r:.3g})" for n, r in bad)
            + f" > {rel_std_tol}"
        )
    return dict(std=std, at_bound=at_bound, condition_number=cond, flat_direction=flat,
                redundancy=redundancy, sigma2=sigma2, problems=problems)


def make_params(packer, u, std, at_bound, tree) -> dict[str, ParamEstimate]:
    """Estimates for the fitted scalars, then the fixed leaves (value, std 0)."""
    import jax

    out = {}
    vals = packer.values(u)
    for n, v, s, b in zip(packer.names, vals, std, at_bound):
        out[n] = ParamEstimate(float(v), float(s), False, bool(b))
    leaves, _ = jax.tree_util.tree_flatten_with_path(tree)
    from ._params import _path_name

    for path, leaf in leaves:
        name = _path_name(path)
        if name in packer.fixed_names:
            arr = np.asarray(leaf, dtype=float)
            if arr.shape == () or arr.size > 16:  # a fixed map (e.g. an I_max image): its mean
                out[name] = ParamEstimate(float(np.mean(arr)), 0.0, True, False)
            else:
                for j, x in enumerate(arr.ravel()):
                    out[f"{name}[{j}]"] = ParamEstimate(float(x), 0.0, True, False)
    return out
