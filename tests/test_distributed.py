"""One image solved by a ``jax.distributed`` job of two local processes (`jaxps.distributed`,
`jaxps.solver._multihost`): the same bits as one process alone, from the API and the CLI.

The jobs run as subprocesses on a free localhost port (CPU collectives: gloo). A job whose
process fails or hangs is killed (its partner too) so that nothing waits for the
distributed runtime's own timeouts.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import jax
import numpy as np
import pytest

import jaxps
import jaxps.io as jio
from jaxps.solver import _multihost

#: Wall-clock limit of one two-process job (compilation included), seconds.
JOB_TIMEOUT = 240
#: Seconds the other processes get to exit after one failed (they learn of it, e.g. in
#: `jaxps.distributed.first_failure`, and exit themselves) before they are killed.
GRACE = 20


def _free_port() -> int:
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.bind(("localhost", 0))
            return s.getsockname()[1]
    except OSError as e:  # pragma: no cover - a sandbox without loopback TCP
        pytest.skip(f"no free localhost TCP port for the job's coordinator: {e}")


def _needs_collectives():
    from jax._src.lib import _jax

    if not hasattr(_jax, "make_gloo_tcp_collectives"):  # pragma: no cover - other jaxlib builds
        pytest.skip("this jaxlib has no gloo CPU collectives")


def _run_job(argvs: list[list[str]], logs: Path, env: dict, timeout: float = JOB_TIMEOUT):
    """Start one process per ``argv`` (stdout/stderr to files in ``logs``), wait for all;
    kill every process still running ``GRACE`` seconds after one failed, or when the time
    is up. **Returns** ``[(rc, out, err)]``."""
    env = dict(env, JAX_PLATFORMS="cpu")
    env.pop("XLA_FLAGS", None)  # one CPU device per process
    files, procs = [], []
    try:
        for i, argv in enumerate(argvs):
            out, err = open(logs / f"p{i}.out", "w"), open(logs / f"p{i}.err", "w")
            files += [out, err]
            procs.append(subprocess.Popen([sys.executable, *argv], stdout=out, stderr=err,
                                          env=env))
        deadline = time.monotonic() + timeout
        while any(p.poll() is None for p in procs) and time.monotonic() < deadline:
            if any(p.returncode not in (None, 0) for p in procs):  # the others: a grace
                deadline = min(deadline, time.monotonic() + GRACE)
            time.sleep(0.1)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
            p.wait()
        for f in files:
            f.close()
    return [(p.returncode, (logs / f"p{i}.out").read_text(), (logs / f"p{i}.err").read_text())
            for i, p in enumerate(procs)]


def _assert_ok(results, timeout=JOB_TIMEOUT):
    for i, (rc, out, err) in enumerate(results):
        assert rc == 0, f"process {i}: exit {rc} (killed after {timeout} s or by a partner's " \
                        f"failure if negative)\n{out[-2000:]}\n{err[-3000:]}"


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """A noisy eq. (12) sphere with a mask, K = 8, and a highlight the map does not explain
    at every 29th pixel (so that some pixels are POOR_FIT and some get a second start: the
    chunk statistics matter); in three chunks of ``CHUNK`` pixels (the last one partial).
    Saved for the job's processes, with a compilation cache they share (the jobs of this
    module compile the solver once)."""
    d = tmp_path_factory.mktemp("scene")
    rmap = jaxps.reflectance.tagare_eq12()
    s = jaxps.surfaces.sphere(48)
    lights = np.asarray(jaxps.lights.ring(8, 40.0))
    mask = np.asarray(s.mask)
    clean = np.asarray(jaxps.render(s.normals, lights, rmap, 0.8, mask=mask))
    rng = np.random.default_rng(0)
    images = clean + rng.normal(0.0, 0.004, clean.shape).astype(np.float32)
    images[0].reshape(-1)[np.flatnonzero(mask)[::29]] += 0.3
    images = np.clip(images, 0.0, 1.0) * mask
    np.savez(d / "scene.npz", images=images, lights=lights, mask=mask)
    return d, images, lights, mask


CHUNK = 640


def _job_env(scene_dir: Path) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "JAXPS_NO_COMPILATION_CACHE"}
    return dict(env, JAXPS_CACHE_DIR=str(scene_dir / "jax-cache"))


# One process of the API job: joins, is refused a solve of another image than its
# partner's, solves its share of the scene, then the whole scene alone (the same chunks).
_API_JOB = textwrap.dedent(
    """
    import dataclasses
    import sys

    import numpy as np
    import jaxps

    pid, port, scene, out = int(sys.argv[1]), sys.argv[2], sys.argv[3], sys.argv[4]
    assert jaxps.distributed.initialize(f"localhost:{port}", 2, pid, initialization_timeout=60,
                                        heartbeat_timeout_seconds=10,
                                        shutdown_timeout_seconds=10) == (pid, 2)
    jaxps.enable_compilation_cache()  # $JAXPS_CACHE_DIR
    d = np.load(scene)
    rmap = jaxps.reflectance.tagare_eq12()
    kw = dict(mask=d["mask"], chunk_size=int(sys.argv[5]))
    try:
        jaxps.solve(d["images"] * (1.0 + pid), d["lights"], rmap, distributed=True, **kw)
        raise SystemExit("different images were not refused")
    except ValueError as e:
        assert "process 1 was given other images" in str(e), e
    calls = []
    job = jaxps.solve(d["images"], d["lights"], rmap, distributed=True,
                      progress=lambda done, total: calls.append((done, total)), **kw)
    alone = jaxps.solve(d["images"], d["lights"], rmap, **kw)
    fields = [f.name for f in dataclasses.fields(job) if hasattr(getattr(job, f.name), "shape")]
    np.savez(out, progress=np.asarray(calls),
             **{"job_" + f: np.asarray(getattr(job, f)) for f in fields},
             **{"alone_" + f: np.asarray(getattr(alone, f)) for f in fields})
    """
)


def test_two_processes_solve_like_one(tmp_path, scene):
    _needs_collectives()
    port = _free_port()
    res = _run_job([["-c", _API_JOB, str(i), str(port), str(scene[0] / "scene.npz"),
                     str(tmp_path / f"p{i}.npz"), str(CHUNK)] for i in range(2)], tmp_path,
                   env=_job_env(scene[0]))
    _assert_ok(res)
    p0, p1 = (np.load(tmp_path / f"p{i}.npz") for i in range(2))
    fields = sorted(k[4:] for k in p0.files if k.startswith("job_"))
    assert {"normals", "status", "imax", "residual", "iterations", "restarted"} <= set(fields)
    for f in fields:
        for p in (p0, p1):  # every process: the whole image, the bits of one process alone
            np.testing.assert_array_equal(p["job_" + f], p["alone_" + f], err_msg=f)
            np.testing.assert_array_equal(p["job_" + f], p0["job_" + f], err_msg=f)
    # Each process solved its own share: process 0 one chunk, process 1 the other two.
    n_solve = int(scene[3].sum())
    assert n_solve > 2 * CHUNK
    assert p0["progress"].tolist() == [[CHUNK, CHUNK]]
    assert p1["progress"][-1].tolist() == [n_solve - CHUNK] * 2 and len(p1["progress"]) == 2
    counts = jaxps.solver.status_counts(p0["job_status"])
    assert counts.get("POOR_FIT", 0) > 10 and counts["CONVERGED"] > 0.8 * n_solve, counts
    assert p0["job_restarted"].any()


def test_cli_two_processes_write_once(tmp_path, scene):
    """``jaxps solve --coordinator --num-processes --process-id``: process 0 writes OUT
    (the outputs of a one-process run), process 1 prints and writes nothing; an
    existing OUT is refused by process 0 and ends both processes with exit code 4."""
    _needs_collectives()
    d, images, lights, mask = scene
    data = tmp_path / "data"
    jio.write_diligent(data, images, lights, mask=mask, bit_depth=16)
    env = _job_env(d)

    def solve(out, i=None, port=None):
        argv = ["-m", "jaxps.cli", "solve", str(data), "--map", "tagare-eq12", "--out",
                str(out), "--chunk-size", str(CHUNK), "--integrate", "none"]
        if i is not None:
            argv += ["--coordinator", f"localhost:{port}", "--num-processes", "2",
                     "--process-id", str(i)]
        return argv

    port = _free_port()
    (tmp_path / "job").mkdir()
    res = _run_job([solve(tmp_path / "out", i, port) for i in range(2)], tmp_path / "job",
                   env=env)
    _assert_ok(res)
    assert "process 0 of a job of 2" in res[0][1] and "wrote" in res[0][1], res[0]
    assert "jaxps" not in res[1][1] and "status" not in res[1][1]  # (gloo prints a line)
    (tmp_path / "alone").mkdir()
    _assert_ok(_run_job([solve(tmp_path / "ref")], tmp_path / "alone", env=env))
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == \
        sorted(p.name for p in (tmp_path / "ref").iterdir())
    for name in ("normals.npy", "status.npy", "imax.npy"):
        np.testing.assert_array_equal(np.load(tmp_path / "out" / name),
                                      np.load(tmp_path / "ref" / name), err_msg=name)
    # OUT exists now: refused by process 0 before solving; process 1 stops with it.
    port = _free_port()
    (tmp_path / "again").mkdir()
    res = _run_job([solve(tmp_path / "out", i, port) for i in range(2)], tmp_path / "again",
                   env=env)
    assert [r[0] for r in res] == [4, 4], res
    assert "exists" in res[0][2] and "process 0 of the job failed" in res[1][2], res


def test_share_pack_unpack_three_processes():
    """The split and the gather without processes: three simulated shares of a masked
    image's outputs (float, int8, bool and ``(N, K)`` fields) come back whole."""
    rng = np.random.default_rng(1)
    npx, k = 50, 4
    mask = rng.random(npx) < 0.7
    idx = np.flatnonzero(mask)
    full = {"normals": rng.normal(size=(5, 10, 3)).astype(np.float32),
            "status": rng.integers(0, 8, (5, 10)).astype(np.int8),
            "restarted": rng.random((5, 10)) < 0.5,
            "inliers": rng.random((npx, k)) < 0.5}
    size = 7
    n_chunks = -(-idx.size // size)
    shares = [_multihost.share(n_chunks, p, 3) for p in range(3)]
    assert shares[0][0] == 0 and shares[-1][1] == n_chunks
    assert all(a[1] == b[0] for a, b in zip(shares, shares[1:]))
    bounds = [(a * size, min(b * size, idx.size)) for a, b in shares]
    blank = {n: np.zeros_like(v) for n, v in full.items()}
    sent = []
    for p, (lo, hi) in enumerate(bounds):  # process p knows only its own pixels
        own = {n: v.copy() for n, v in blank.items()}
        for n in own:
            own[n].reshape(npx, -1)[idx[lo:hi]] = full[n].reshape(npx, -1)[idx[lo:hi]]
        sent.append(_multihost.pack(own, npx, idx, bounds, p))
    got = _multihost.unpack(blank, npx, idx, bounds, np.stack(sent))
    for n, v in full.items():
        expect = blank[n].copy()
        expect.reshape(npx, -1)[idx] = v.reshape(npx, -1)[idx]
        np.testing.assert_array_equal(got[n], expect, err_msg=n)


def test_distributed_argument_checks():
    images = np.ones((3, 2, 2), np.float32)
    lights = jaxps.lights.ring(3, 30.0)
    with pytest.raises(ValueError, match="distributed must be True or False"):
        jaxps.solve(images, lights, jaxps.reflectance.Lambertian(), distributed="yes")
    with pytest.raises(ValueError, match="needs concrete inputs"):
        jax.jit(lambda im: jaxps.solve(im, lights, jaxps.reflectance.Lambertian(),
                                       distributed=True).normals)(images)
    jax.devices()  # JAX has run in this process: too late to join a job
    with pytest.raises(RuntimeError, match="call it first"):
        jaxps.distributed.initialize("localhost:1", 2, 0)
    assert jaxps.distributed.is_main() and jaxps.distributed.first_failure(0) is None
    assert jaxps.distributed.first_failure(3) == (0, 3)
