"""The result object of [`jaxps.solve`][] and its assembly from the per-pixel outputs."""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from ..geometry import angular_error_deg
from ._status import Status, status_counts

__all__ = ["SolveResult", "OUTPUT_FIELDS", "assemble"]


class SolveResult(eqx.Module):
    """Per-pixel solution of [`jaxps.solve`][] (pixel shape ``S``, e.g. ``(H, W)``)."""

    normals: Float[Array, "*S 3"]
    """Unit normals in the SPEC §1 frame; the zero vector where nothing was solved
    (``MASKED``, ``TOO_FEW_LIGHTS``, ``SATURATED``, ``INVALID_INPUT``)."""
    imax: Float[Array, "*S"]
    """$I_{\\max}$: estimated (eq. 16) or the given value (eq. 17); 0 where not solved."""
    ok: Bool[Array, "*S"]
    """True where ``status == CONVERGED``: the solution is trustworthy."""
    status: Int[Array, "*S"]
    """[`Status`][jaxps.Status] codes (int8)."""
    residual: Float[Array, "*S"]
    """RMS residual over the used observations, in image intensity units."""
    n_used: Int[Array, "*S"]
    """Number of usable observations (lit, unsaturated, valid)."""
    iterations: Int[Array, "*S"]
    """LM iterations until convergence (of the kept start)."""
    normal_std_deg: Float[Array, "*S"]
    """Gauss–Newton angular standard deviation of the normal, degrees."""
    imax_std: Float[Array, "*S"]
    """Gauss–Newton standard deviation of $I_{\\max}$ (0 for eq. 17)."""
    identifiability: Float[Array, "*S"]
    """Normalised Gram determinant of the local Jacobian, in [0, 1]; near 0 = locally
    ambiguous (Theorem 6.1's $J \\approx 0$)."""
    restarted: Bool[Array, "*S"]
    """True where the multi-start safeguard found a better solution than the first run."""
    n_inliers: Int[Array, "*S"] | None = None
    """Observations the solution was fitted to: ``n_used``, less the outliers with
    ``robust=True``."""
    inliers: Bool[Array, "K *S"] | None = None
    """With ``robust=True``: which observations were kept as inliers (``False``: unusable,
    or rejected as an outlier: a cast shadow, a highlight the map does not explain);
    ``None`` otherwise."""
    model: Int[Array, "*S"] | None = None
    """With [`jaxps.solve_models`][]: the index of the map each pixel was solved with
    (int8); ``None`` otherwise."""
    backend: str = eqx.field(static=True, default="fused")
    normalized: bool = eqx.field(static=True, default=False)

    def summary(self) -> dict[str, int]:
        """Pixel counts per status, e.g. ``{"CONVERGED": 4000, "MASKED": 96}``."""
        return status_counts(self.status)

    def outlier_fraction(self) -> Array:
        """Per pixel, the fraction of the usable observations rejected as outliers
        (``1 - n_inliers / n_used``; 0 where nothing was used)."""
        n = jnp.maximum(self.n_used, 1)
        nin = self.n_used if self.n_inliers is None else self.n_inliers
        return jnp.where(self.n_used > 0, 1.0 - nin / n, 0.0)

    def angular_error_deg(self, normals_true: ArrayLike) -> Array:
        """Angle in degrees between the solution and ``normals_true`` (NaN where not ok)."""
        err = angular_error_deg(self.normals, jnp.asarray(normals_true, self.normals.dtype))
        return jnp.where(self.ok, err, jnp.nan)


#: The per-pixel outputs of the core: name → (trailing shape, dtype kind), in the order of
#: `SolveResult`.
OUTPUT_FIELDS = {
    "normals": ((3,), "float"),
    "imax": ((), "float"),
    "status": ((), "int8"),
    "residual": ((), "float"),
    "n_used": ((), "int32"),
    "iterations": ((), "int32"),
    "normal_std_deg": ((), "float"),
    "imax_std": ((), "float"),
    "identifiability": ((), "float"),
    "restarted": ((), "bool"),
    "n_inliers": ((), "int32"),
}


def assemble(out: dict, shape, backend: str, normalized: bool) -> SolveResult:
    """A `SolveResult` from the per-pixel outputs ``out`` (each ``(N, ...)`` or already of
    the pixel shape), reshaped to ``shape``."""
    shape = tuple(shape)

    def rs(name):
        v = out[name]
        tail = OUTPUT_FIELDS[name][0]
        return v if v.shape == shape + tail else v.reshape(shape + tail)

    status = rs("status")
    ok = out["ok"].reshape(shape) if "ok" in out else status == int(Status.CONVERGED)
    inliers = out.get("inliers")
    if inliers is not None:
        inliers = jnp.moveaxis(inliers.reshape(shape + inliers.shape[-1:]), -1, 0)
    return SolveResult(
        normals=rs("normals"), imax=rs("imax"), ok=ok,
        status=status, residual=rs("residual"), n_used=rs("n_used"),
        iterations=rs("iterations"), normal_std_deg=rs("normal_std_deg"),
        imax_std=rs("imax_std"), identifiability=rs("identifiability"),
        restarted=rs("restarted"), n_inliers=rs("n_inliers"), inliers=inliers,
        backend=backend, normalized=normalized,
    )


@functools.partial(jax.jit, donate_argnums=0)
def put_outputs(outs, idx, vals, n):
    """Write the first ``n`` rows of each chunk output into ``outs`` (in place) at ``idx``
    (flat pixel indices; the rest of ``idx`` is out of range and dropped)."""
    def one(o, v):
        flat = o.reshape((-1,) + o.shape[o.ndim - v.ndim + 1:])
        keep = jnp.arange(v.shape[0]) < n
        return flat.at[jnp.where(keep, idx, flat.shape[0])].set(
            v.astype(o.dtype), mode="drop").reshape(o.shape)

    return {k: one(outs[k], vals[k]) for k in outs}


@functools.partial(jax.jit, static_argnums=(0, 1, 2))
def empty_outputs(shape, dtype, n_lights=0):
    """The outputs of an image before any chunk: zeros, status ``MASKED`` (one compiled
    call: a dozen eager array creations each compiled a small program of their own);
    with ``n_lights`` > 0 also ``inliers (*S, K)``."""
    kinds = {"float": dtype, "int8": jnp.int8, "int32": jnp.int32, "bool": bool}
    outs = {k: jnp.zeros(tuple(shape) + tail, kinds[kind])
            for k, (tail, kind) in OUTPUT_FIELDS.items()}
    if n_lights:
        outs["inliers"] = jnp.zeros(tuple(shape) + (n_lights,), bool)
    outs["status"] = jnp.full(tuple(shape), int(Status.MASKED), jnp.int8)
    return outs


#: Largest image (pixels) whose outputs a single-chunk solve assembles on the host (NumPy)
#: instead of in compiled calls (`_host_outputs`).
HOST_OUTPUTS_MAX = 1 << 20


def host_outputs(shape, dtype, n_lights, sel, res, m):
    """The outputs of an image solved in one chunk, assembled in NumPy: zeros and status
    ``MASKED``, the chunk's first ``m`` rows written at the flat pixel indices ``sel``
    (what `empty_outputs` and `put_outputs` do, without compiling them: ~0.4 s of a first
    call)."""
    npx = int(np.prod(shape))
    kinds = {"float": np.dtype(dtype), "int8": np.int8, "int32": np.int32, "bool": bool}
    fields = dict(OUTPUT_FIELDS)
    if n_lights:
        fields["inliers"] = ((n_lights,), "bool")
    outs = {}
    # ``sel`` holds increasing pixel indices (a range, or a mask's flatnonzero), so when it
    # has every pixel it is the identity: the rows are taken as they are (no zeros and no
    # scatter; K = 8, 65 536 px: 9.0 -> 2.9 ms of a ~60 ms solve).
    whole = m == npx
    for name, (tail, kind) in fields.items():
        if whole:
            a = np.asarray(res[name])[:m].astype(kinds[kind], copy=False)
        else:
            a = np.zeros((npx,) + tail, kinds[kind])
            if name == "status":
                a[:] = int(Status.MASKED)
            a[sel] = np.asarray(res[name])[:m]
        outs[name] = a.reshape(tuple(shape) + tail)
    # `ok` on the host too (an eager comparison costs ~1-3 ms), and one transfer of all the
    # arrays (one `jnp.asarray` each: 2.5 -> 1.6 ms for the twelve of 65 536 px).
    outs["ok"] = outs["status"] == int(Status.CONVERGED)
    return jax.device_put(outs)
