r"""Library backends: vmapped per-pixel ``optimistix.LevenbergMarquardt`` and
``jaxopt.LevenbergMarquardt``.

Both solve the same weighted least-squares problem as the fused solver, in the unknowns
$x = (p, q, \log s)$ for eq. (16) (so $I_{\max} = e^{x_3} > 0$) or $x = (p, q)$ for eq. (17).
They are exact and general but slow on images (a vmapped ``while_loop`` runs every pixel to
the slowest one; see PERFORMANCE-NOTES), and serve as references and benchmark baselines.
jaxopt is optional (``pip install 'jaxps[jaxopt]'``) and imported lazily, with its warning
that it is no longer maintained silenced (`import_jaxopt`).
"""

from __future__ import annotations

import warnings

import equinox as eqx
import jax
import jax.numpy as jnp

from ._problem import model

#: What `import_jaxopt` says when jaxopt is not installed.
JAXOPT_MISSING = (
    "solve: backend='jaxopt' needs the jaxopt package, which is not installed: "
    "pip install 'jaxps[jaxopt]' (or use backend='optimistix', the maintained library backend)"
)


def import_jaxopt():
    """Import jaxopt quietly (it warns on import that it is no longer maintained).

    **Raises** ``ImportError`` with the install command when it is not installed."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            import jaxopt
    except ImportError:
        raise ImportError(JAXOPT_MISSING, name="jaxopt") from None
    return jaxopt


def _residual_log(x, args):
    rmap, lights, images, sw, imax, view = args
    g = x[:2]
    s = jnp.exp(x[2]) if imax is None else imax
    return sw * (s * model(rmap, lights, g, view) - images)


def _to_log(x0, s0, imax):
    if imax is None:
        return jnp.concatenate([x0, jnp.log(jnp.maximum(s0, 1e-12))[None]])
    return x0


def optimistix_solve(rmap, lights, images, sw, imax, g0, s0, *, max_steps, rtol, atol,
                     views=None):
    """Per-pixel ``optimistix.least_squares`` with ``LevenbergMarquardt``, vmapped;
    ``views (N, 3)`` per-pixel view vectors or ``None``.

    Returns ``(g (N,2), s (N,), converged (N,), steps (N,))``.
    """
    import optimistix as optx

    solver = optx.LevenbergMarquardt(rtol=rtol, atol=atol)

    def one(im, w, im_max, g_init, s_init, view):
        x0 = _to_log(g_init, s_init, im_max)
        sol = optx.least_squares(
            _residual_log,
            solver,
            x0,
            args=(rmap, lights, im, w, im_max, view),
            max_steps=max_steps,
            throw=False,
        )
        x = sol.value
        s = jnp.exp(x[2]) if im_max is None else im_max
        return x[:2], s, sol.result == optx.RESULTS.successful, sol.stats["num_steps"]

    # optimistix warns that LM's normal-equation solve materialises the (tiny) Jacobian.
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*requires materialization.*")
        if imax is None:
            return jax.vmap(lambda im, w, g, s, v: one(im, w, None, g, s, v))(
                images, sw, g0, s0, views)
        return jax.vmap(one)(images, sw, imax, g0, s0, views)


def jaxopt_solve(rmap, lights, images, sw, imax, g0, s0, *, max_steps, tol, views=None):
    """Per-pixel ``jaxopt.LevenbergMarquardt`` (Cholesky solve), vmapped.

    jaxopt's default stopping rule (gradient norm < 1e-6) is unreachable in float32 for many
    pixels, so ``tol`` defaults to a looser, float32-aware value in [`jaxps.solve`][].
    """
    jaxopt = import_jaxopt()

    def one(im, w, im_max, g_init, s_init, view):
        x0 = _to_log(g_init, s_init, im_max)
        lm = jaxopt.LevenbergMarquardt(
            residual_fun=lambda x: _residual_log(x, (rmap, lights, im, w, im_max, view)),
            maxiter=max_steps,
            tol=tol,
            solver="cholesky",
            implicit_diff=False,
        )
        res = lm.run(x0)
        x = res.params
        s = jnp.exp(x[2]) if im_max is None else im_max
        converged = res.state.iter_num < max_steps
        return x[:2], s, converged, res.state.iter_num

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if imax is None:
            return jax.vmap(lambda im, w, g, s, v: one(im, w, None, g, s, v))(
                images, sw, g0, s0, views)
        return jax.vmap(one)(images, sw, imax, g0, s0, views)


def library_pass(problem, p0, q0, opts, max_steps):
    """One vmapped library solve (``opts.backend`` ``"optimistix"`` or ``"jaxopt"``) of the
    batched `Problem` from ``p0, q0 (N,)``: an `LMState` (``lam`` 0), its cost evaluated by
    the batched solver's own [`evaluate`][jaxps.solver._evaluate.evaluate]."""
    from ._evaluate import evaluate
    from ._lm import LMState
    from ._problem import model

    n = problem.n_pixels
    lights = problem.real_lights
    images = problem.rows().T  # rows are pixels
    sw = problem.rows(problem.sw).T
    imax = problem.imax
    views = None if problem.views is None else problem.views.T  # (N, 3)
    g0 = jnp.stack([p0, q0], axis=1)
    s0 = jnp.ones(n, images.dtype)
    if imax is None:  # the variable-projection start for I_max
        r0 = jax.vmap(lambda g, v: model(problem.rmap, lights, g, v))(g0, views) * sw
        rr = jnp.sum(r0 * r0, axis=1)
        s0 = jnp.where(rr > 0, jnp.sum(r0 * images * sw, axis=1) / jnp.where(rr > 0, rr, 1.0), 1.0)
        s0 = jnp.maximum(s0, 1e-6)
    if opts.backend == "optimistix":
        g, s, conv, steps = optimistix_solve(
            problem.rmap, lights, images, sw, imax, g0, s0,
            max_steps=max_steps, rtol=opts.library_rtol, atol=opts.library_atol, views=views,
        )
    else:
        g, s, conv, steps = jaxopt_solve(
            problem.rmap, lights, images, sw, imax, g0, s0, max_steps=max_steps,
            tol=opts.library_tol, views=views,
        )
    p, q = g[:, 0], g[:, 1]
    s, cost, sums = evaluate(problem, p, q, s)  # the cost and sums at the solution: one pass
    st = LMState.start(problem, p, q, s, cost, sums)
    return eqx.tree_at(lambda x: (x.done, x.iters), st, (conv, steps.astype(jnp.int32)))
