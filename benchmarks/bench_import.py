"""Start-up cost of a jaxps process: ``import ml_dtypes``, ``import jax`` and ``import jaxps``
timed in fresh interpreters (every ``jaxps`` command pays them before any work).

    python benchmarks/bench_import.py [--repeat 7] [--with DIR ...]

Each ``--with DIR`` is put first on ``PYTHONPATH`` for a second set of runs, e.g. a folder
with another ml_dtypes (``pip install --no-deps --target /tmp/mld07 ml_dtypes==0.7.0``);
the runs of all sets alternate, so that load on a shared machine hits them alike. Prints the
median seconds of each import (cumulative: ``jax`` includes ``ml_dtypes``) and the versions
found. Measured on this project's 2-core VM (NumPy 2.4.6, jax 0.10.2), median of 7:
``import ml_dtypes`` 0.09 s with 0.6.0 against 1.1 s with 0.7.0, ``import jaxps`` ~1 s
shorter (hence ``ml_dtypes<0.7`` in ``pyproject.toml``).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

PROBE = r"""
import json, time
t0 = time.perf_counter(); import ml_dtypes; t1 = time.perf_counter()
import jax; t2 = time.perf_counter()
import jaxps; t3 = time.perf_counter()
print(json.dumps({"ml_dtypes": t1 - t0, "jax": t2 - t0, "jaxps": t3 - t0,
                  "versions": [ml_dtypes.__version__, jax.__version__]}))
"""


def run(extra: str | None) -> dict:
    env = dict(os.environ)
    if extra:
        env["PYTHONPATH"] = extra + os.pathsep + env.get("PYTHONPATH", "")
    out = subprocess.run([sys.executable, "-c", PROBE], env=env, check=True,
                         capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--with", dest="extra", action="append", default=[],
                    help="a folder put first on PYTHONPATH for another set of runs")
    args = ap.parse_args(argv)
    sets = [None] + list(args.extra)
    runs: dict = {s: [] for s in sets}
    for _ in range(args.repeat):
        for s in sets:
            runs[s].append(run(s))
    print("| environment | ml_dtypes | jax | import ml_dtypes s | import jax s | import jaxps s |")
    print("|---|---|---|---|---|---|")
    for s in sets:
        rs = runs[s]

        def med(key, rs=rs):
            v = sorted(r[key] for r in rs)
            return v[len(v) // 2]

        mld, jx = rs[0]["versions"]
        print(f"| {s or 'installed'} | {mld} | {jx} | {med('ml_dtypes'):.3f} | {med('jax'):.3f} "
              f"| {med('jaxps'):.3f} |")


if __name__ == "__main__":
    main()
