r"""A small Levenberg–Marquardt loop over the few unconstrained parameters $u$ of a fit.

The residual vector $e(u)$ (M observations) and its Jacobian $J$ (M × P, P ≲ 20) come from a
compiled evaluation function; the loop itself runs on the host in float64 because P is tiny:

$$(J^\top J + \lambda\,\mathrm{diag}(J^\top J))\,\delta = -J^\top e,$$

accepted if the loss $\tfrac12\lVert e\rVert^2$ decreases ($\lambda \leftarrow \lambda/3$), else
rejected ($\lambda \leftarrow 5\lambda$). Each coordinate of a step is clipped to
``±max_step`` (the reparametrised coordinates are log- or logit-like, so 1.0 is a factor of
about e). Stops when the relative decrease of the loss falls below ``ftol`` or the step below
``xtol``, or (as MINPACK's ``lmder``) when the *predicted* relative decrease falls below
``ftol``: that of the Gauss–Newton step, $\tfrac12 g^\top A^{+} g$ with $A = J^\top J$,
$g = J^\top e$, before a step is tried (the quadratic model has nothing left to gain), and
that of a damped step, $-(g^\top\delta + \tfrac12\delta^\top A\delta)$, after its
rejection (when it was not clipped). A joint fit's loss is not smooth at the float level
(its inner solves stop at their own tolerance and reclassify outliers), so near the minimum
the steps are rejected one after another; before these rules such a tail took ~10 of a
fit's ~30 evaluations.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np


def levenberg_marquardt(
    evaluate: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
    u0: np.ndarray,
    *,
    max_steps: int = 50,
    ftol: float = 1e-7,
    xtol: float = 1e-7,
    lam0: float = 1e-2,
    max_step: float = 1.0,
):
    """Minimise $\\tfrac12\\lVert e(u)\\rVert^2$. ``evaluate(u) -> (e (M,), J (M, P))``.

    **Returns** ``(u, e, J, loss_history, converged, n_evaluations)``.
    """
    u = np.asarray(u0, dtype=float)
    e, jac = evaluate(u)
    loss = 0.5 * float(e @ e)
    history = [loss]
    n_eval = 1
    converged = u.size == 0
    lam = lam0
    for _ in range(max_steps if u.size else 0):
        a = jac.T @ jac
        g = jac.T @ e
        if 0.5 * float(g @ (np.linalg.pinv(a, hermitian=True) @ g)) <= ftol * loss:
            converged = True  # the Gauss-Newton model predicts no relative gain above ftol
            break
        d = np.maximum(np.diag(a), 1e-12 * max(float(np.max(np.diag(a))), 1e-300))
        accepted = False
        while lam < 1e10:
            try:
                step = np.linalg.solve(a + lam * np.diag(d), -g)
            except np.linalg.LinAlgError:
                lam *= 5.0
                continue
            # Clip each coordinate, not the whole vector: a parameter running into its bound
            # (u -> -inf for b -> 0) must not stall the others.
            clipped = bool(np.any(np.abs(step) > max_step))
            step = np.clip(step, -max_step, max_step)
            e2, j2 = evaluate(u + step)
            n_eval += 1
            loss2 = 0.5 * float(e2 @ e2)
            if np.isfinite(loss2) and loss2 <= loss:
                accepted = True
                break
            lam *= 5.0
            # (The model's prediction holds for an unclipped step only.)
            if not clipped and -(float(g @ step) + 0.5 * float(step @ a @ step)) <= ftol * loss:
                break  # rejected, and the next step would gain less than ftol
        if not accepted:
            converged = True  # no descent direction left at the model's resolution
            break
        rel = (loss - loss2) / max(loss, 1e-300)
        small = float(np.max(np.abs(step))) < xtol * (1.0 + float(np.max(np.abs(u))))
        u, e, jac, loss = u + step, e2, j2, loss2
        history.append(loss)
        lam = max(lam / 3.0, 1e-9)
        if rel < ftol or small:
            converged = True
            break
    return u, e, jac, np.asarray(history), converged, n_eval
