r"""Joint fit: the map's parameters with unknown normals, as a bilevel problem.

Inner problem, per pixel $p$ (solved by [`jaxps.solve`][], with its restart safeguard by
default): the normal in the gradient chart $g_p$ and, for the unnormalized equation (16),
$s_p = I_{\max,p}$,

$$x_p^*(\theta) = \arg\min_{x}\ C_p(x; \theta),\qquad
C_p = \tfrac12\textstyle\sum_l w_{lp}\bigl(s_p R(i_l, n(g_p); \theta) - I_{lp}\bigr)^2 .$$

Outer problem: $\min_\theta L(\theta) = \sum_p C_p(x_p^*(\theta); \theta)$, by
Levenberg–Marquardt on the residuals $e_{lp}(\theta) = w_{lp}(s_p^* R(i_l, n_p^*; \theta)
- I_{lp})$ whose Jacobian is given by the implicit function theorem, pixel by pixel
(nothing is unrolled):

$$\frac{de}{d\theta} = \frac{\partial e}{\partial\theta} + \frac{\partial e}{\partial x}
\frac{dx^*}{d\theta},\qquad
\frac{dx^*}{d\theta} = -\Bigl(\nabla^2_{xx} C_p\Bigr)^{-1}\nabla^2_{x\theta} C_p
\approx -\bigl(J_x^\top J_x\bigr)^{-1} J_x^\top J_\theta ,$$

with the Gauss–Newton Hessians on the right ($J_x = \partial e/\partial x$,
$J_\theta = \partial e/\partial\theta$ of the pixel): the parameter Jacobian projected off the
span of the per-pixel unknowns, the variable-projection Jacobian of Golub & Pereyra (1973)
in Kaufman's (1975) form. One forward-mode Jacobian per pixel gives it. At the inner
solution ($J_x^\top e = 0$) its gradient $J^\top e = J_\theta^\top e$ is exact: it equals
``jax.grad`` of [`bilevel_loss`][jaxps.fit.bilevel_loss], which differentiates through
[`jaxps.solve`][] by the solver's own implicit adjoint.

**Gauge.** With ``imax=None`` every pixel has its own $I_{\max}$: the map's overall scale is
not identified, and (unless ``fixed`` is given) the first albedo is held at its start value;
the other albedos, $b$ and the shape parameters are then fitted relative to it. With a known
``imax`` (eq. 17) all parameters are absolute.

**Well-posedness** ([`jaxps.fit._report`]): redundancy $M - P - d\,N_{px}$ (with 3 lights and
unknown $I_{\max}$ there is none: every $\theta$ fits exactly), the condition number of the
outer Gauss–Newton Hessian with its flattest direction, the parameters' relative standard
deviations, the fraction of ``AMBIGUOUS`` pixels in the final multi-start solve (Theorem 6.1),
and a multi-start check: ``n_starts`` outer fits from different starts; equal losses with
different parameters ⇒ not unique.
"""

from __future__ import annotations

import dataclasses
import functools
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike

from ..lights import validate
from ..solver import Status, solve
from ..solver._exported import stored_call
from ..solver._observations import default_shadow_threshold
from ..solver._problem import residuals
from ._calibrate import _auto_gauge, leaf_value
from ._lm import levenberg_marquardt
from ._params import Packer, check_start_map
from ._report import FitReport, FitResult, analyse, make_params

__all__ = ["joint", "bilevel_loss", "FIT_ROBUST_OPTIONS"]


def _prepare(images, lights, imax, mask, shadow_threshold):
    images = jnp.asarray(images)
    if not jnp.issubdtype(images.dtype, jnp.floating):
        images = images.astype(jnp.result_type(float))
    k = images.shape[0]
    shape = tuple(images.shape[1:])
    lights = validate(lights, min_lights=3).astype(images.dtype)
    if lights.shape[0] != k:
        raise ValueError(f"joint: {k} images for {lights.shape[0]} lights")
    flat = images.reshape(k, -1)
    finite = jnp.isfinite(flat)
    clean = jnp.where(finite, flat, 0.0)
    thr = float(default_shadow_threshold(flat) if shadow_threshold is None else shadow_threshold)
    m = jnp.ones(flat.shape[1], bool) if mask is None else jnp.asarray(mask, bool).reshape(-1)
    imax_flat = None
    if imax is not None:
        imax_flat = jnp.broadcast_to(jnp.asarray(imax, images.dtype), shape).reshape(-1)
    return clean, lights, m, imax_flat, thr, shape


def _solved(st):
    """Pixels the solver worked on (converged, poorly fitted — the pixels the map has still
    to learn to explain —, out of steps, or ambiguous)."""
    return ((st == int(Status.CONVERGED)) | (st == int(Status.MAX_STEPS))
            | (st == int(Status.AMBIGUOUS)) | (st == int(Status.POOR_FIT)))


def _x_of(normals, s, imax_given):
    nz = jnp.maximum(normals[:, 2], 1e-6)
    g = jnp.stack([-normals[:, 0] / nz, -normals[:, 1] / nz], axis=1)
    return g if imax_given else jnp.concatenate([g, s[:, None]], axis=1)


def _pixel_jacobian(x, u, build, lights, images, sw, imax_p, view=None):
    r"""Total Jacobian ``(K, P)`` of one pixel's residuals by the implicit function theorem
    with Gauss–Newton Hessians: one forward-mode Jacobian $[J_x\ J_u]$ of the residuals,
    then $J = J_u - J_x (J_x^\top J_x)^{-1} J_x^\top J_u$, the projection of $J_u$ off the
    span of the pixel's unknowns (the variable-projection Jacobian of Kaufman 1975). At the
    inner solution ($J_x^\top e = 0$) $J^\top e = J_u^\top e$ is the exact gradient of
    the outer loss whatever Hessian is used. Measured against the exact Hessians (second
    derivatives of the map; K = 96, 1000 px): compile 5.2 → 2.4 s, 34 → 19 ms per
    evaluation, and ~10 % more outer evaluations (126 against 112 for the three
    ``auto_map`` families at ftol 1e-7): a net gain."""
    d = x.shape[0]

    def e_fn(z):
        return residuals(z[:d], build(z[d:]), lights, images, sw, imax_p, view)

    jz = jax.jacfwd(e_fn)(jnp.concatenate([x, u]))
    jx, ju = jz[:, :d], jz[:, d:]
    h = jx.T @ jx
    b = jx.T @ ju
    scale = jnp.trace(h) / d
    good = jnp.isfinite(scale) & (scale > 0)
    eye = jnp.eye(d, dtype=h.dtype)
    h_safe = jnp.where(good, h, eye) + 1e-10 * jnp.where(good, scale, 1.0) * eye
    dxdu = -jnp.linalg.solve(h_safe, b)
    jtot = ju + jx @ dxdu
    ok = good & jnp.all(jnp.isfinite(jtot))
    return jnp.where(ok, jtot, 0.0), ok


def _outer_body(build, u, normals, s_px, active, used, clean, lights, imax_flat, views,
                imax_given: bool):
    """The outer part of an evaluation (traced): the residuals of the solved pixels and
    their implicit-function-theorem Jacobian (`_pixel_jacobian`), ``(e, J, n_used, n_px)``;
    ``build(u)`` is the map at the parameters ``u``."""
    sw = (used & active[:, None]).astype(clean.dtype)  # (N, K)
    x = jax.lax.stop_gradient(_x_of(normals, s_px, imax_given))
    npx = clean.shape[1]
    im_p = imax_flat if imax_given else jnp.zeros(npx, clean.dtype)
    v_p = views if views is not None else jnp.zeros((npx, 3), clean.dtype)

    def one(xx, im, w, s, v):
        s = s if imax_given else None
        v = v if views is not None else None
        return (_pixel_jacobian(xx, u, build, lights, im, w, s, v),
                residuals(xx, build(u), lights, im, w, s, v))

    (jt, ok), e = jax.vmap(one)(x, clean.T, sw, im_p, v_p)
    keep = ok & active
    e = jnp.where(keep[:, None], e, 0.0)
    jt = jnp.where(keep[:, None, None], jt, 0.0)
    n_used = jnp.sum(sw * keep[:, None])
    return e.ravel(), jt.reshape(-1, u.shape[0]), n_used, jnp.sum(keep)


def _outer_traced(rmap0, u, normals, s_px, active, used, clean, lights, imax_flat, views,
                  spec, imax_given: bool):
    """`_outer_body` for the map of a packer's `static_spec` ``spec`` built on the arrays of
    ``rmap0`` (the start map): a function of its arguments only, so one compilation serves
    every fit of a map structure, and a warm process loads it stored
    ([`jaxps.solver._exported`]; measured ~0.9 s of tracing per family before)."""
    def build(uu):
        return Packer.build_from_spec(spec, uu, {"rmap": rmap0})["rmap"]

    return _outer_body(build, u, normals, s_px, active, used, clean, lights, imax_flat, views,
                       imax_given)


_outer_compiled = eqx.filter_jit(_outer_traced)


def _make_eval(packer, lights, clean, m, imax_flat, thr, solve_kw, views=None):
    """``evaluate(u, full=False)``: the inner [`jaxps.solve`][] at the parameters ``u``, then
    the outer residuals and their implicit-function-theorem Jacobian (one jitted function).
    The solve runs outside that jit, through its own compiled core (shared by every
    evaluation, and cached across calls and processes by the compilation cache); only the
    Jacobian is compiled here (measured, K = 50, 1000 pixels: the solve traced inside one
    jit with the Jacobian compiled 1.6x longer)."""
    imax_given = imax_flat is not None
    rmap0 = packer.build(jnp.asarray(packer.u0))["rmap"]
    # The Jacobian in the natural values x = T(u), times dx/du on the host: the compiled
    # function does not depend on the transforms (the three forescatter families of
    # auto_map, Trowbridge–Reitz's shape by a sigmoid, the others by a log, share one:
    # ~1 s less compilation cold).
    spec = packer.natural_spec()
    if spec is None:  # a leaf that cannot be a static argument: compiled for this fit only
        one_fit = jax.jit(functools.partial(_outer_body, lambda uu: packer.build(uu)["rmap"]),
                          static_argnames="imax_given")

    def outer(u, *args):
        if spec is None:
            return one_fit(u, *args, imax_given=imax_given)
        x = jnp.asarray(packer.values(u), clean.dtype)
        e, jac, n_used, n_px = stored_call("outer", _outer_compiled, _outer_traced, {}, rmap0,
                                           x, *args, spec, imax_given)
        return e, jac * jnp.asarray(packer.jacobian_diag(u), clean.dtype), n_used, n_px

    def evaluate(u, full=False):
        u = jnp.asarray(u, clean.dtype)
        res = solve(clean, lights, packer.build(u)["rmap"], imax=imax_flat, mask=m,
                    shadow_threshold=thr, views=views, **solve_kw)
        active = _solved(res.status)
        used = (clean.T > thr) if res.inliers is None else res.inliers.T  # robust: inliers
        e, jac, n_used, n_px = outer(u, res.normals, res.imax, active, used, clean, lights,
                                     imax_flat, views)
        if full:
            return np.asarray(e, float), np.asarray(jac, float), int(n_used), int(n_px), res
        return np.asarray(e, float), np.asarray(jac, float)

    return evaluate


#: The robust options of a fit's inner solves: the looser cut of
#: ``robust_scale_from="usable"`` (the MAD over every usable observation) with two
#: reclassifications, so that a fit keeps in the observations a better map may come to
#: explain. With the solver's default (the MAD of the current inliers, up to 8 passes) a
#: fitted lobe lost its highlights' shoulders. Measured: `auto_map` on a 96-light 16-bit
#: sphere with a broad lobe, the three families' fits solved at 0.28 / 0.60 / 0.23° instead
#: of 0.17 / 1.18 / 0.17° (Torrance–Sparrow / Trowbridge–Reitz / Phong). ``jaxps solve
#: --map auto`` solves with the fitted map under the same options, as before, so that where
#: the fit's chunk covers the image (the 128² benchmark scenes) its compiled solver serves
#: the image too (other options there compiled it a second time: +12 s cold).
FIT_ROBUST_OPTIONS = {"robust_scale_from": "usable", "robust_passes": 2}


def inner_solve_kwargs(robust: bool, multistart: bool) -> dict:
    """The options of a fit's inner solves (shared by `joint` and `auto_map`'s material
    check, so that both run one compiled solver): robust ones with `FIT_ROBUST_OPTIONS`."""
    kw = {"multistart": bool(multistart), "robust": bool(robust)}
    if robust:
        kw.update(FIT_ROBUST_OPTIONS)
    return kw


def fit_chunk_size(n_pixels: int) -> int | None:
    """The ``chunk_size`` of a fit's inner solves on images of ``n_pixels`` pixels (the
    mask's count does not matter: a fit of the same images on other pixels compiles
    nothing new): one chunk of their own size (a power of two; the solver's default buckets
    start at 16 384 pixels, 32x the work of a 500-pixel subsample), or ``None`` (the
    default) from 65 536 pixels on."""
    n = max(int(n_pixels), 1)
    return 1 << (n - 1).bit_length() if n < 65536 else None


def _default_starts(u0, n_starts):
    starts = [np.asarray(u0, float)]
    for k in range(1, n_starts):
        sign = np.where(np.arange(u0.size) % 2 == 0, 1.0, -1.0) * (1 if k % 2 else -1)
        starts.append(u0 + 0.5 * k * sign)
    return starts


def joint(
    images: ArrayLike,
    lights: ArrayLike,
    rmap0,
    *,
    imax: ArrayLike | float | None = None,
    mask: ArrayLike | None = None,
    fixed=None,
    hold=(),
    transforms: dict[str, str] | None = None,
    n_starts: int = 2,
    starts: list | None = None,
    max_steps: int = 30,
    ftol: float = 1e-7,
    shadow_threshold: float | None = None,
    solve_max_steps: int | None = None,
    inner_multistart: bool = True,
    robust: bool = False,
    views: ArrayLike | None = None,
    cond_tol: float = 1e6,
    rel_std_tol: float = 0.25,
    ambiguous_tol: float = 0.05,
) -> FitResult:
    r"""Fit a reflectance map to images of unknown geometry (bilevel; module docs).

    **Arguments:**

    - ``images``: ``(K, H, W)`` (or ``(K, N)``) linear intensities; ``lights``: ``(K, 3)``.
    - ``rmap0``: the start map (its structure is kept; the paper notes that initial estimates
      are needed, §IX).
    - ``imax``: known $I_{\max}$ (scalar or ``(H, W)``: the normalized eq. 17, all parameters
      absolute), or ``None`` (eq. 16, per-pixel $I_{\max}$; the first albedo is the gauge).
    - ``mask``: boolean ``(H, W)`` pixels to use (default: all).
    - ``fixed``, ``transforms``: as in [`calibrate`][jaxps.fit.calibrate] (``fixed`` replaces
      the automatic gauge).
    - ``hold``: leaf names held at their start values *besides* the gauge (or ``fixed``),
      e.g. ``("rmap.b",)``: the constant of eq. (14) (`jaxps.fit.auto_map` holds it at 0,
      see `jaxps.fit.AUTO_HOLD`).
    - ``n_starts``: outer fits from ``rmap0`` and ``n_starts − 1`` deterministic perturbations
      of it (±0.5 in the unconstrained coordinates); or ``starts``: a list of start maps.
      The best loss is kept; disagreeing starts with equal loss make the verdict "not unique".
    - ``max_steps``: outer Levenberg–Marquardt iterations per start (each one solve);
      ``ftol``: an outer fit stops once an accepted step lowers the loss by less than this
      fraction of it.
    - ``shadow_threshold``, ``solve_max_steps``: passed to [`jaxps.solve`][].
    - ``inner_multistart``: run the solver's restart safeguard in every outer evaluation
      (default True: with a wrong start map some pixels otherwise settle in a wrong local
      minimum of the inner problem, which makes the outer loss rough; the outer Jacobian
      is computed by the implicit function theorem at whichever solution is kept).
    - ``robust``: the inner solves are outlier-aware (``solve(..., robust=True)``) and the
      outer loss sums over their inliers only: cast shadows and highlights the current map
      cannot explain do not pull the fit, and an observation comes back as soon as the map
      explains it (fit and inlier classification alternate, one outer step at a time).
    - ``views``: per-pixel unit view vectors ``(*S, 3)`` of a perspective camera
      (``camera.view_vectors((H, W))``, or its rows for a subsample); default: the
      orthographic $r = (0, 0, 1)$.
    - ``cond_tol``, ``rel_std_tol``, ``ambiguous_tol``: verdict thresholds.

    **Returns:** a [`FitResult`][jaxps.fit.FitResult] with ``.rmap``, ``.imax`` (the per-pixel
    map of the final solve, or the given one), ``.normals`` and ``.solve_result`` (the final
    multi-start [`jaxps.solve`][] with the fitted map) and ``.report``; ``report.extra`` holds
    the multi-start results (``starts``), the status counts and timings.
    """
    check_start_map("fit.joint", rmap0)
    t_start = time.perf_counter()
    clean, lights, m, imax_flat, thr, shape = _prepare(images, lights, imax, mask, shadow_threshold)
    imax_given = imax is not None
    tree0 = {"rmap": rmap0}
    names = Packer(tree0).leaf_names
    gauge = "I_max given (eq. 17): all map parameters in absolute units" if imax_given else ""
    if fixed is None:
        fixed_list = []
        if not imax_given:
            g = _auto_gauge(names)
            if g is not None:
                fixed_list = [g]
                gauge = (f"per-pixel I_max (eq. 16); {g} held at its start value "
                         f"{leaf_value(tree0, g):.4g} (only ratios to it are identified)")
    else:
        fixed_list = fixed
        gauge = gauge or f"per-pixel I_max (eq. 16); user-fixed: {fixed}"
    if hold:
        fixed_list = list(fixed_list) + [h for h in hold if h not in fixed_list]
        gauge = f"{gauge}; held at the start: {', '.join(hold)}"
    packer = Packer(tree0, fixed=fixed_list, transforms=transforms)
    solve_kw = inner_solve_kwargs(robust, inner_multistart)
    # Of the image's own size, masked pixels included: a refit of the same images on other
    # pixels (auto_map's material check) reuses the compiled inner solver.
    n_fit = fit_chunk_size(int(m.size))
    if n_fit is not None:
        solve_kw["chunk_size"] = n_fit
    if solve_max_steps is not None:
        solve_kw["max_steps"] = int(solve_max_steps)
    views_flat = None
    if views is not None:
        views_flat = jnp.asarray(views, clean.dtype)
        if tuple(views_flat.shape) != tuple(shape) + (3,):
            raise ValueError(f"joint: views must have shape {tuple(shape) + (3,)}, got "
                             f"{tuple(views_flat.shape)}")
        views_flat = views_flat.reshape(-1, 3)
    evaluate = _make_eval(packer, lights, clean, m, imax_flat, thr, solve_kw, views_flat)

    t0 = time.perf_counter()
    evaluate(packer.u0)
    t_compile = time.perf_counter() - t0
    if starts is not None:
        u_starts = [packer.to_u({"rmap": s}) for s in starts]
    else:
        u_starts = _default_starts(packer.u0, max(int(n_starts), 1))
    runs = []
    t0 = time.perf_counter()
    for us in u_starts:
        u, e, jac, hist, conv, n_eval = levenberg_marquardt(evaluate, us, max_steps=max_steps,
                                                               ftol=ftol)
        runs.append(dict(u=u, loss=float(hist[-1]), history=hist, converged=conv, n_eval=n_eval))
    t_fit = time.perf_counter() - t0
    best = min(range(len(runs)),
               key=lambda i: runs[i]["loss"] if np.isfinite(runs[i]["loss"]) else np.inf)
    u = runs[best]["u"]
    e, jac, n_used, n_px, flat_res = evaluate(u, full=True)
    d_px = 2 if imax_given else 3
    used = np.abs(jac).sum(axis=1) + np.abs(e) > 0 if jac.size else np.abs(e) > 0
    info = analyse(e[used], jac[used], packer.names, packer.values(u), packer.jacobian_diag(u),
                   n_extra_unknowns=d_px * n_px, cond_tol=cond_tol, rel_std_tol=rel_std_tol)
    # The observations counted are the used ones (shadowed or inactive ones are not data).
    problems = list(info["problems"])
    if n_used - packer.size - d_px * n_px <= 0 and not any("redundancy" in p for p in problems):
        problems.insert(0, f"no redundancy: {n_used} observations for "
                           f"{packer.size + d_px * n_px} unknowns (every parameter value fits)")
    tree = packer.build(jnp.asarray(u, clean.dtype))
    rmap = tree["rmap"]

    # The solve of the last evaluation (with the restart safeguard and its ambiguity test when
    # inner_multistart) is the final one: reshaped to the image, no second compilation.
    t0 = time.perf_counter()
    if inner_multistart:
        inl = flat_res.inliers
        final = jax.tree_util.tree_map(lambda a: a.reshape(shape + a.shape[1:]),
                                       dataclasses.replace(flat_res, inliers=None))
        if inl is not None:
            final = dataclasses.replace(final, inliers=inl.reshape(inl.shape[:1] + shape))
    else:
        final = solve(clean.reshape((clean.shape[0],) + shape), lights, rmap,
                      imax=None if imax is None else imax, mask=m.reshape(shape),
                      shadow_threshold=thr, **dict(solve_kw, multistart=True),
                      views=None if views_flat is None else views_flat.reshape(shape + (3,)))
    t_final = time.perf_counter() - t0
    counts = final.summary()
    n_solved = sum(v for k, v in counts.items()
                   if k in ("CONVERGED", "AMBIGUOUS", "MAX_STEPS", "POOR_FIT"))
    amb = counts.get("AMBIGUOUS", 0) / max(n_solved, 1)
    if amb > ambiguous_tol:
        problems.append(
            f"{100 * amb:.1f} % of the pixels are AMBIGUOUS with the fitted map (Theorem 6.1: "
            "another normal and I_max explain them as well)"
        )
    # Multi-start check.
    vals = [packer.values(r["u"]) for r in runs]
    std = info["std"]
    floor = 1e-6 * float(np.sum(clean.astype(float) ** 2)) + 1e-30
    disagree = []
    for i, r in enumerate(runs):
        if i == best:
            continue
        lb = runs[best]["loss"]
        same_loss = abs(r["loss"] - lb) <= 0.01 * max(r["loss"], lb) + floor
        tol = np.maximum(3.0 * np.where(np.isfinite(std), std, 0.0),
                         0.02 * np.maximum(np.abs(vals[best]), 0.05))
        if same_loss and np.any(np.abs(vals[i] - vals[best]) > tol):
            disagree.append(i)
    if disagree:
        problems.append(
            f"not unique: starts {best} and {disagree[0]} reached equal losses "
            f"({runs[best]['loss']:.4g}, {runs[disagree[0]]['loss']:.4g}) with different "
            f"parameters ({_fmt(packer.names, vals[best])} vs "
            f"{_fmt(packer.names, vals[disagree[0]])})"
        )
    params = make_params(packer, u, info["std"], info["at_bound"], tree)
    if not runs[best]["converged"]:
        problems.append(f"outer fit not converged in {max_steps} steps")
    msg = ("well posed: well-conditioned outer Gauss–Newton Hessian, starts agree, few ambiguous "
           "pixels") if not problems else "NOT well posed / not unique: " + "; ".join(problems)
    bounds = [n for n, b in zip(packer.names, info["at_bound"]) if b]
    if bounds:
        msg += f". At the edge of the valid range (std not meaningful): {', '.join(bounds)}"
    mobs = int(np.sum(used))
    report = FitReport(
        loss_history=runs[best]["history"],
        params=params,
        well_posed=not problems,
        condition_number=info["condition_number"],
        flat_direction=info["flat_direction"],
        message=msg,
        rms_residual=float(np.sqrt(np.sum(e ** 2) / max(n_used, 1))),
        n_obs=int(n_used),
        n_unknowns=packer.size + d_px * n_px,
        gauge=gauge,
        extra=dict(
            starts=[dict(params=dict(zip(packer.names, v.tolist())), loss=r["loss"],
                         converged=r["converged"], n_evaluations=r["n_eval"])
                    for v, r in zip(vals, runs)],
            best_start=best,
            status_counts=counts,
            ambiguous_fraction=amb,
            n_pixels=n_px,
            n_rows=mobs,
            shadow_threshold=thr,  # of the inner solves (what scores their solutions)
            time_compile_s=t_compile,
            time_fit_s=t_fit,
            time_final_solve_s=t_final,
            time_total_s=time.perf_counter() - t_start,
        ),
    )
    return FitResult(rmap=rmap, imax=final.imax if imax is None else imax, report=report,
                     normals=final.normals, solve_result=final)


def _fmt(names, vals):
    return ", ".join(f"{n}={v:.4g}" for n, v in zip(names, vals))


def bilevel_loss(rmap, images, lights, *, imax=None, mask=None, shadow_threshold=None,
                 max_steps: int | None = None):
    r"""The joint fit's outer loss $L(\theta) = \sum_p C_p(x_p^*(\theta); \theta)$ as a
    differentiable scalar: the normals (and per-pixel $I_{\max}$ if ``imax`` is None) are
    solved by [`jaxps.solve`][] (``multistart=False``) inside, and ``jax.grad`` w.r.t. the
    map, the lights, the images or ``imax`` flows through the solver's implicit function
    theorem. Use under ``jax.grad``/``jit`` (traced inputs: one solve call for all pixels).

    **Arguments:** as in [`joint`][jaxps.fit.joint]; ``shadow_threshold`` defaults to
    $10^{-3}\max I$ (give it explicitly when the images are traced).
    """
    images = jnp.asarray(images)
    k = images.shape[0]
    flat = images.reshape(k, -1)
    clean = jnp.where(jnp.isfinite(flat), flat, 0.0)
    thr = shadow_threshold
    if thr is None:
        thr = 1e-3 * jnp.max(jax.lax.stop_gradient(clean))
    m = None if mask is None else jnp.asarray(mask, bool).reshape(-1)
    imax_flat = None
    if imax is not None:
        imax_arr = jnp.asarray(imax, clean.dtype)
        imax_flat = jnp.broadcast_to(imax_arr, images.shape[1:]).reshape(-1)
    kw = {} if max_steps is None else {"max_steps": int(max_steps)}
    res = solve(clean, lights, rmap, imax=imax_flat, mask=m, multistart=False,
                shadow_threshold=thr, **kw)
    active = _solved(res.status)
    sw = (clean > thr) & active[None, :]
    pred = rmap.image(jnp.asarray(lights, clean.dtype), res.normals) * res.imax[None, :]
    e = jnp.where(sw, pred - clean, 0.0)
    return 0.5 * jnp.sum(e * e)
