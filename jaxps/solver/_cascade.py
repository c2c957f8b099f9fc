r"""The passes of the solve, in compacted blocks, with one compiled LM loop.

A vmapped ``while_loop`` runs every pixel until the slowest one converges. Here the pixels
are solved in blocks of ``S`` (an eighth of the chunk, at most `MAX_BLOCK`; `block_size`), in
phases:

0. every active pixel, from its start, until at most an eighth of its block is still
   iterating (``n_iter`` iterations at most);
1. the pixels still iterating, *compacted* into full blocks, until they converge (within
   ``n_iter + refine_steps`` iterations per pixel in all);
2. the safeguard's second starts of the selected pixels
   ([`jaxps.solver._multistart`]), stopping like phase 0 when every pixel is selected, else
   running to convergence;
3. the second starts still iterating, as phase 1;
4. the second solutions of *thin* pixels (`_consensus.THIN_SPARE`; solved on more
   observations than the first ones) evaluated on the first run's observations, so that
   [`compare`][jaxps.solver._multistart.compare] weighs both on the same data: a fresh start
   at the solution and no iteration, the LM loop's own evaluation of a start (a separate
   evaluation of the map and its sums doubled the kernels XLA compiles for it: ~9 % of
   the chunk's code, K = 8).

The work is then about proportional to the pixels still iterating, while the blocks stay
large enough to amortise the fixed cost of an iteration. All phases run through the *same*
traced LM loop (a ``fori_loop`` over the phases around the loop over blocks): compile time
does not grow with the number of passes. Compaction uses
[`compact_indices`][jaxps._xla.compact_indices]; a block whose pixels are consecutive (every
block of phase 0 when the chunk has no inactive pixel) is sliced instead of gathered and
scattered (measured: K = 8, 65 536 px, 8 blocks of 8192: the scatters of the state took
~4.4 ms of a ~60 ms solve).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from .._xla import compact_indices, count_true
from ._backends import library_pass
from ._lm import LMState, levenberg_marquardt
from ._options import SolverOptions
from ._problem import Problem

#: The largest block of the passes. The compacted passes of the stragglers and of the second
#: starts run full blocks for a handful of pixels, so the block bounds their cost: with 1 %
#: noise a few pixels take 20–48 iterations. Measured (eq. 12, 65 536 px, best of 7, blocks
#: of 8192 → 2048): K = 8 136 → 90–96 ms with 1 % noise, 70 → 70–77 ms noise-free; K = 96
#: 463 → 390 ms with 1 % noise, 415 → 441 ms noise-free. Smaller blocks lose to the fixed
#: cost of an iteration's ~170 kernels (K = 96, 16 384 px: 1024 px +5 %, 512 px +34 %).
MAX_BLOCK = 2048


def block_size(npx: int) -> int:
    """Pixels per block of the passes: an eighth of the chunk, a multiple of 8, at least 64
    (the whole chunk when it has fewer than 64 pixels) and at most `MAX_BLOCK`."""
    return min(max(64, -(-(npx // 8) // 8) * 8), MAX_BLOCK) if npx > 64 else npx


def run_pass(problem: Problem, state: LMState, opts: SolverOptions, n_iter, stop_at=None,
             trials=None, n_trials=0, settle=None):
    """One solver pass from ``state`` (its point, scale, cost and sums, or a fresh start;
    the damping restarts), with optional forced trials (candidate starts, see
    `levenberg_marquardt`): the fused LM, or a vmapped library solver (which ignores
    ``n_iter``, ``stop_at`` and the trials, and starts from the state's point)."""
    if not opts.fused:
        return library_pass(problem, state.p, state.q, opts, opts.library_max_steps)
    start = LMState.start(problem, state.p, state.q, state.s, state.cost, state.sums)
    return levenberg_marquardt(
        problem, start, n_iter=n_iter, max_rotation=opts.max_rotation, xtol=opts.xtol,
        stol=opts.xtol_std, stop_at=stop_at, trials=trials, n_trials=n_trials, settle=settle,
    )


def for_blocks(sel, size: int, carry, fn):
    """Run ``carry = fn(carry, idx, valid, gi)`` on the pixels where ``sel (N,)``, compacted
    into blocks of ``size`` (as many blocks as needed: the work is proportional to the
    number of selected pixels and no pixel is left out). ``idx`` are the block's indices
    (padded with ``N``), ``valid`` marks the real ones, ``gi`` is ``idx`` clipped for
    gathers."""
    npx = sel.shape[0]
    idx_all = compact_indices(sel, npx + size)
    n_blocks = (count_true(sel) + size - 1) // size

    def body(bk, c):
        idx = jax.lax.dynamic_slice(idx_all, (bk * size,), (size,))
        valid = idx < npx
        return fn(c, idx, valid, jnp.minimum(idx, npx - 1))

    return jax.lax.fori_loop(0, n_blocks, body, carry)


def _gather_columns(states, which, gi):
    """``states[which, :, gi]`` as ``(F, S)`` (see `_scatter_columns`)."""
    at = jnp.stack([jnp.full(gi.shape, which, gi.dtype), gi], axis=1)  # (S, 2)
    dims = jax.lax.GatherDimensionNumbers(
        offset_dims=(0,), collapsed_slice_dims=(0, 2), start_index_map=(0, 2))
    return jax.lax.gather(states, at, dims, (1, states.shape[1], 1), indices_are_sorted=True,
                          mode=jax.lax.GatherScatterMode.PROMISE_IN_BOUNDS)


def _scatter_columns(states, which, idx, cols):
    """``states (2, F, N)`` with ``states[which, :, idx] = cols (F, S)`` (indices ``N`` are
    dropped), written without transposing ``cols``: numpy-style indexing would scatter an
    ``(S, F)`` update, and the transposes it needs (with the gather's) were the two most
    expensive kernels of a block (~0.14 ms of ~0.6 ms, K = 8, 2048 px, profiled)."""
    at = jnp.stack([jnp.full(idx.shape, which, idx.dtype), idx], axis=1)  # (S, 2)
    dims = jax.lax.ScatterDimensionNumbers(
        update_window_dims=(0,), inserted_window_dims=(0, 2),
        scatter_dims_to_operand_dims=(0, 2))
    return jax.lax.scatter(states, at, cols, dims, indices_are_sorted=True,
                           unique_indices=True, mode=jax.lax.GatherScatterMode.FILL_OR_DROP)


def empty_state(like: LMState) -> LMState:
    """A state of the same shape with no solution (infinite cost)."""
    return LMState.empty(like.p.shape[0], like.p.dtype)


def solve_phases(problem: Problem, start: LMState, active, opts: SolverOptions, n_iter,
                 refine_steps, start_trials=None, second=None, whole: bool = False,
                 settle=None, second_problem: Problem | None = None):
    """Phases 0–4 of the module docs: ``(main, alt, sel2, sigma2, s_second)``; ``alt``'s
    scale, cost and sums are those on ``problem``, ``s_second (N,)`` its scale as solved
    (on `second_weights`; the consensus judges the second solution with it; where phase 4
    did not evaluate it, ``alt.s``).

    ``start``: the (fresh) starting state of every pixel; ``start_trials``: ``None`` or
    ``(tp, tq)``, ``(M, N)`` other candidate starts (the LM starts from the cheapest);
    ``second``: ``None`` (no safeguard) or ``second(main) -> (sel2, sigma2)``, the pixels
    that get a second start (from the best of
    `jaxps.solver._multistart.alternative_trials`) and a per-pixel value handed back with
    them (the selection's noise scale; zeros without ``second``);
    ``whole``: whether all active pixels get one (then phase 2 stops early and phase 3
    runs); ``settle``: ``None`` or a bool scalar (may be traced), `levenberg_marquardt`'s:
    a restart from solutions (fresh starts already converged stop at their evaluation, and
    ``start_trials`` are not tried); the second starts (phases 2 and 3) are solved on
    [`second_weights`][jaxps.solver._consensus.second_weights] of the block and of
    ``second_problem`` (the same images with every usable observation; ``None``:
    ``problem``), formed per block."""
    from ._consensus import second_weights, thin_observations
    from ._multistart import N_TRIALS, alternative_trials, few_observations

    npx = problem.n_pixels
    second_problem = problem if second_problem is None else second_problem
    size = block_size(npx)
    refine = opts.fused and opts.refine
    early = size // 8 if refine else 0
    budget = n_iter + refine_steps
    none = jnp.zeros(npx, bool)
    m0 = 0 if start_trials is None else start_trials[0].shape[0]
    n_rows = max(m0, N_TRIALS if second is not None else 0)

    def trials_of(phase, get, src):
        """The block's candidate starts: the start's (phase 0) or the second start's
        (phase 2, which also replaces the state by a fresh one at the first candidate);
        ``get(x)`` the block's columns of a per-pixel array. The second start's candidates
        are computed in phase 2 only (a conditional: computed in every block and then
        discarded, they made the safeguard cost ~25 % of a K = 8 solve with no pixel
        selected)."""
        if n_rows == 0:
            return src, None, 0

        def first():
            nan = jnp.full((n_rows, size), jnp.nan, problem.dtype)
            tp = tq = nan
            if m0:
                tp = nan.at[:m0].set(get(start_trials[0]))
                tq = nan.at[:m0].set(get(start_trials[1]))
            on = phase == 0 if settle is None else (phase == 0) & ~settle
            return src, (tp, tq), jnp.where(on, m0, 0).astype(jnp.int32)

        if second is None:
            return first()

        def second_start():
            ap, aq, alt_p, alt_q = alternative_trials(
                src, opts.restart_min_angle_deg,
                few_observations(get(second_problem.n_obs), problem.normalized))
            return (LMState.start(problem, ap, aq, src.s), (alt_p, alt_q),
                    jnp.asarray(N_TRIALS, jnp.int32))

        return jax.lax.cond(phase == 2, second_start, first)

    def block(phase):
        def fn(carry, idx, valid, gi):
            # (2, F, N): the packed main and alt states; (sel2, sigma2); s_second (N,)
            states, sel2, s_second = carry
            # A block of consecutive pixels (phase 0 of a chunk without inactive pixels) is
            # sliced instead of gathered and scattered (the scatter of a block's 17 state
            # rows took ~0.55 ms, K = 8, 8192 px); both ways give the same block.
            run = (idx[-1] - idx[0] == size - 1) & valid[-1]
            lo = jnp.where(run, idx[0], 0).astype(jnp.int32)
            zero = jnp.zeros((), jnp.int32)

            def get(x):  # the block's columns of x (..., N)
                return jax.lax.cond(
                    run, lambda: jax.lax.dynamic_slice_in_dim(x, lo, size, x.ndim - 1),
                    lambda: x[..., gi])

            def get_state(which):  # state `which` of the block (no copy of the whole state)
                f = states.shape[1]
                return jax.lax.cond(
                    run, lambda: jax.lax.dynamic_slice(states, (which, zero, lo), (1, f, size))[0],
                    lambda: _gather_columns(states, which, gi))

            src = get_state(((phase == 3) | (phase == 4)).astype(jnp.int32))
            src, trials, n_trials = trials_of(phase, get, LMState.unpack(src))
            # Phase 4: a fresh start at the second solution, evaluated and not iterated.
            evaluating = phase == 4
            kept = src
            # (A fresh start is one with an unknown cost; only its point and scale are used.)
            src = eqx.tree_at(lambda st: (st.cost, st.done), src,
                              (jnp.where(evaluating, jnp.inf, src.cost), src.done & ~evaluating))
            # The second solutions' scale as solved, kept (the consensus judges them with
            # it). Not read from the states between the phases: a read of the carried
            # states outside the block loop made XLA copy them every phase (K = 8, 65 536
            # px: +12 % of the solve).
            s_second = jax.lax.cond(evaluating,
                                    lambda: s_second.at[idx].set(kept.s, mode="drop"),
                                    lambda: s_second)
            # Padding lanes (weight 0) start converged: cost 0, at the float floor.
            src = eqx.tree_at(lambda st: st.cost, src, jnp.where(valid, src.cost, 0.0))
            first = phase % 2 == 0
            spent = jnp.max(jnp.where(valid, src.iters, 0))
            steps = jnp.where(first, n_iter, jnp.maximum(budget - spent, 0))
            steps = jnp.where(evaluating, 0, steps)
            stop = jnp.where(first & ((phase == 0) | whole), early, 0)
            def block_problem(pr):
                return jax.lax.cond(run, lambda: pr.window(lo, size),
                                    lambda: pr.take(gi, valid))

            prob = block_problem(problem)
            if second is not None:
                prob = jax.lax.cond(
                    (phase == 2) | (phase == 3),
                    lambda: second_weights(prob, block_problem(second_problem)),
                    lambda: prob)
            new = run_pass(prob, src, opts, steps, stop, trials, n_trials, settle)
            new = eqx.tree_at(lambda st: (st.done, st.iters), new,
                              (jnp.where(evaluating, kept.done, new.done),
                               jnp.where(evaluating, kept.iters, new.iters + src.iters))).pack()
            # A continuation starts where the previous pass stopped and LM never increases
            # the cost, so its result is taken (a cost comparison would hinge on rounding).
            take = valid & jnp.isfinite(new[3])

            # Written into main (phases 0, 1) or alt (2, 3): one gather and one scatter.
            which = (phase >= 2).astype(jnp.int32)
            new = jnp.where(take, new, get_state(which))
            states = jax.lax.cond(
                run, lambda: jax.lax.dynamic_update_slice(states, new[None], (which, zero, lo)),
                lambda: _scatter_columns(states, which, idx, new))
            return states, sel2, s_second

        return fn

    def phase_body(phase, carry):
        states, sel2, s_second = carry
        if second is not None:
            sel2 = jax.lax.cond(phase == 2, lambda: second(LMState.unpack(states[0])),
                                lambda: sel2)
        done_main, done_alt = states[0, 5] > 0.5, states[-1, 5] > 0.5
        sel = jnp.select(
            [phase == 0, phase == 1, phase == 2, phase == 3],
            [active, active & ~done_main & refine, sel2[0],
             sel2[0] & ~done_alt & (refine and whole)],
            sel2[0] & thin2 & jnp.isfinite(states[-1, 3]),
        )
        return for_blocks(sel, size, (states, sel2, s_second), block(phase))

    n_phases = 5 if second is not None else 2
    thin2 = thin_observations(second_problem.n_obs, problem.normalized)
    if second is None:  # no alt state to carry
        states = start.pack()[None]
    else:
        states = jnp.stack([start.pack(), empty_state(start).pack()])
    zero = jnp.zeros(npx, problem.dtype)
    states, (sel2, sigma2), s_second = jax.lax.fori_loop(
        0, n_phases, phase_body, (states, (none, zero), jnp.full(npx, jnp.nan, problem.dtype)))
    alt = LMState.unpack(states[1]) if second is not None else empty_state(start)
    s_second = jnp.where(jnp.isnan(s_second), alt.s, s_second)
    return LMState.unpack(states[0]), alt, sel2, sigma2, s_second
