"""Benchmark of one image solved by a job of P local processes (`jaxps.distributed`).

For each P a job of P processes runs on this machine (a localhost coordinator, gloo CPU
collectives); each process loads the same image (a noisy eq. 12 hemisphere under a ring of
K lights, rendered once and saved), solves it with ``solve(distributed=True)`` twice and
reports the first call (compilation included), the best warm call and the time of the
final all-gather alone. P = 1 is the plain single-process solve. Every job's normals are
compared with P = 1's (bit-identical expected). On a machine of C cores, P processes share
them: ``XLA_FLAGS``/threads are left at their defaults, so P = 1 already uses the cores
XLA:CPU parallelises over; the numbers say what splitting by chunks adds on top.

    python benchmarks/bench_distributed.py                   # 512², K = 8, P = 1 2
    python benchmarks/bench_distributed.py --size 1024 --procs 1 2 4
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path

_PROCESS = textwrap.dedent(
    """
    import json, sys, time
    import numpy as np
    import jaxps
    from jaxps.solver import _multihost

    pid, n, port, data, chunk, out = sys.argv[1:7]
    pid, n, chunk = int(pid), int(n), int(chunk)
    if n > 1:
        jaxps.distributed.initialize(f"localhost:{port}", n, pid)
    d = np.load(data)
    rmap = jaxps.reflectance.tagare_eq12()
    gathers = []
    real = _multihost.gather

    def timed(*a, **k):
        t = time.perf_counter()
        r = real(*a, **k)
        gathers.append(time.perf_counter() - t)
        return r

    _multihost.gather = timed
    times = []
    for _ in range(3):
        t = time.perf_counter()
        res = jaxps.solve(d["images"], d["lights"], rmap, chunk_size=chunk, distributed=n > 1)
        res.normals.block_until_ready()
        times.append(time.perf_counter() - t)
    if pid == 0:
        np.save(out + ".npy", np.asarray(res.normals))
        json.dump(dict(first=times[0], warm=min(times[1:]),
                       gather=min(gathers[1:]) if gathers else 0.0), open(out + ".json", "w"))
    """
)


def _port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--lights", type=int, default=8)
    ap.add_argument("--chunk", type=int, default=16384)
    ap.add_argument("--procs", type=int, nargs="+", default=[1, 2])
    a = ap.parse_args()
    import numpy as np

    import jaxps

    tmp = Path(tempfile.mkdtemp(prefix="jaxps-bench-dist-"))
    s = jaxps.surfaces.sphere(a.size)
    lights = np.asarray(jaxps.lights.ring(a.lights, 40.0))
    images = np.asarray(jaxps.render(s.normals, lights, jaxps.reflectance.tagare_eq12(), 0.8,
                                     mask=s.mask))
    images = np.clip(images + np.random.default_rng(0).normal(0, 0.004, images.shape), 0, 1)
    np.savez(tmp / "data.npz", images=images.astype(np.float32), lights=lights)
    env = dict(os.environ, JAXPS_NO_COMPILATION_CACHE="1", JAX_PLATFORMS="cpu")
    ref = None
    print(f"{a.size}², K = {a.lights}, chunk {a.chunk}: {a.size ** 2} px")
    print("| P | first call | warm | of which gather | same normals as P = 1 |")
    print("|---|---|---|---|---|")
    for n in a.procs:
        port, out = _port(), str(tmp / f"p{n}")
        procs = [subprocess.Popen([sys.executable, "-c", _PROCESS, str(i), str(n), str(port),
                                   str(tmp / "data.npz"), str(a.chunk), out], env=env)
                 for i in range(n)]
        if any(p.wait() for p in procs):
            sys.exit(f"the job of {n} failed")
        r = json.load(open(out + ".json"))
        normals = np.load(out + ".npy")
        ref = normals if ref is None else ref
        same = "yes" if np.array_equal(normals, ref) else \
            f"no (max {np.abs(normals - ref).max():.1e})"
        print(f"| {n} | {r['first']:.2f} s | {r['warm'] * 1e3:.0f} ms | "
              f"{r['gather'] * 1e3:.0f} ms | {same} |")


if __name__ == "__main__":
    main()
