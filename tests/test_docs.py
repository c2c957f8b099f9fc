"""The documentation site: ``mkdocs build --strict`` succeeds and documents the public API.

The site (``mkdocs.yml``, ``docs/``) is built once per module into a temporary directory, in a
subprocess. Under ``--strict`` every warning fails the build, and an unresolved cross-reference
in a docstring or a page is a warning of mkdocs-autorefs: `test_broken_reference_fails_build`
shows it on a copy of the project with one broken reference put into a docstring.

Public names: a module's ``__all__`` where it has one, else what it binds itself without a
leading underscore (definitions and ``from x import y as y`` re-exports; plain imports such as
``import jax.numpy as jnp`` are not public), for ``jaxps`` and each of its modules whose path
has no component with a leading underscore. Each must be an entry of the site's inventory
(``objects.inv``, written by mkdocstrings for every rendered object and its aliases).

Without the docs packages (the ``docs`` extra, also pulled by ``test``) the tests are skipped,
except under CI (``$CI`` set), where they fail.
"""

from __future__ import annotations

import argparse
import ast
import importlib
import importlib.util
import os
import pkgutil
import re
import shutil
import subprocess
import sys
import time
import zlib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BUILD_TIMEOUT_S = 300  # measured ~15 s on the 2-core CI machine; a hang must not stall CI
DOCS_MODULES = ("mkdocs", "material", "mkdocstrings", "mkdocstrings_handlers.python",
                "mkdocs_jupyter")


def _missing_docs_packages() -> list[str]:
    missing = []
    for name in DOCS_MODULES:
        try:
            found = importlib.util.find_spec(name) is not None
        except ModuleNotFoundError:
            found = False
        if not found:
            missing.append(name)
    return missing


@pytest.fixture(scope="module", autouse=True)
def _docs_packages():
    missing = _missing_docs_packages()
    if missing:
        msg = f"docs packages not installed ({', '.join(missing)}): pip install -e '.[docs]'"
        if os.environ.get("CI"):
            pytest.fail(msg + " -- CI installs '.[test]', which must pull them")
        pytest.skip(msg)


def _mkdocs_build(project: Path, site: Path) -> tuple[subprocess.CompletedProcess, float]:
    env = dict(os.environ, NO_MKDOCS_2_WARNING="1", JAX_PLATFORMS="cpu")
    cmd = [sys.executable, "-m", "mkdocs", "build", "--strict",
           "--config-file", str(project / "mkdocs.yml"), "--site-dir", str(site)]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=project, env=env, capture_output=True, text=True,
                          timeout=BUILD_TIMEOUT_S, stdin=subprocess.DEVNULL)
    return proc, time.perf_counter() - t0


def _warnings(proc: subprocess.CompletedProcess) -> list[str]:
    """mkdocs' own warnings (``WARNING -  ...``), the ones ``--strict`` counts."""
    return [line for line in (proc.stdout + proc.stderr).splitlines()
            if line.startswith("WARNING")]


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("site")
    proc, seconds = _mkdocs_build(ROOT, out)
    log = (proc.stdout + proc.stderr)[-6000:]
    assert proc.returncode == 0, f"mkdocs build --strict failed after {seconds:.1f} s:\n{log}"
    assert not _warnings(proc), log
    return out


def _inventory(site: Path) -> dict[str, tuple[int, str]]:
    """``objects.inv`` (Sphinx inventory v2): name -> (priority, uri); priority 1 is the
    rendered entry, 2 an alias of it (e.g. ``jaxps.solver.solve`` for ``jaxps.solve``)."""
    data = (site / "objects.inv").read_bytes()
    marker = b"compressed using zlib.\n"
    body = zlib.decompress(data[data.index(marker) + len(marker):]).decode()
    entries = {}
    for line in body.splitlines():
        m = re.match(r"(\S+)\s+(\S+:\S+)\s+(-?\d+)\s+(\S+)\s+(.*)", line)
        if m:
            name, _, prio, uri, _ = m.groups()
            entries[name] = (int(prio), uri.replace("$", name) if uri.endswith("$") else uri)
    return entries


def _public_modules() -> list[str]:
    names = ["jaxps"]
    for info in pkgutil.walk_packages([str(ROOT / "jaxps")], prefix="jaxps."):
        if not any(part.startswith("_") for part in info.name.split(".")):
            names.append(info.name)
    return sorted(names)


def _own_public_bindings(path: Path) -> list[str]:
    """Top-level definitions and redundant-alias re-exports of a module without ``__all__``."""
    names = []
    for node in ast.parse(path.read_text(encoding="utf-8")).body:
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
            names.append(node.name)
        elif isinstance(node, ast.Assign):
            names += [t.id for t in node.targets if isinstance(t, ast.Name)]
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            names.append(node.target.id)
        elif isinstance(node, ast.ImportFrom):
            names += [a.asname for a in node.names if a.asname == a.name]
    return [n for n in names if not n.startswith("_")]


def public_names() -> list[str]:
    out = []
    for modname in _public_modules():
        mod = importlib.import_module(modname)
        names = getattr(mod, "__all__", None)
        if names is None:
            names = _own_public_bindings(Path(mod.__file__))
        for name in names:
            assert hasattr(mod, name), f"{modname}.{name} is public but does not exist"
            out.append(f"{modname}.{name}")
    return out


def test_public_names_found():
    names = public_names()
    # A few from each rule, so that a broken discovery cannot pass the coverage test.
    for name in ["jaxps.solve", "jaxps.geometry", "jaxps.reflectance.MLobedMap",
                 "jaxps.integrate.bilateral", "jaxps.io.load_diligent", "jaxps.geometry.VIEW",
                 "jaxps.uniqueness.theorem61", "jaxps.fit.joint", "jaxps.cli.main"]:
        assert name in names
    assert not any(n.startswith("jaxps.reflectance.jnp") or ".eqx" in n for n in names)


def test_every_public_name_has_a_reference_entry(site):
    inv = _inventory(site)
    anchors = {uri for prio, uri in inv.values() if prio == 1}
    missing = [n for n in public_names() if n not in inv]
    assert not missing, f"public names without an entry in the API reference: {missing}"
    dangling = [n for n in public_names() if inv[n][1] not in anchors]
    assert not dangling, f"entries that point at no rendered object: {dangling}"


def test_front_page_is_the_readme(site):
    html = (site / "index.html").read_text(encoding="utf-8")
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    heading = next(line[3:] for line in readme.splitlines() if line.startswith("## "))
    assert heading in html
    assert "--8&lt;--" not in html and "--8<--" not in html


def test_examples_are_the_notebooks(site):
    notebooks = sorted((ROOT / "notebooks").glob("*.ipynb"))
    assert notebooks
    for nb in notebooks:
        page = site / "notebooks" / nb.stem / "index.html"
        assert page.is_file(), f"{nb.name} is not rendered"
        assert "jaxps" in page.read_text(encoding="utf-8")


def test_cli_help_pages_are_generated(site):
    from jaxps.cli import build_parser

    html = (site / "cli" / "index.html").read_text(encoding="utf-8")
    assert "jaxps-cli-help" not in html
    parser = build_parser()
    commands = [name for action in parser._actions
                if isinstance(action, argparse._SubParsersAction) for name in action.choices]
    assert {"demo", "solve", "uniqueness"} <= set(commands)
    assert "usage: jaxps [-h]" in html
    for name in commands:
        assert f"usage: jaxps {name}" in html, f"no --help page for jaxps {name}"


def _copy_project(dst: Path) -> Path:
    """A copy of what the site is built from (``docs/``, ``mkdocs.yml``, ``README.md``,
    ``notebooks/``, the ``jaxps`` sources)."""
    ignore = shutil.ignore_patterns("__pycache__", ".ipynb_checkpoints")
    for d in ("docs", "jaxps", "notebooks"):
        shutil.copytree(ROOT / d, dst / d, ignore=ignore)
    for f in ("mkdocs.yml", "README.md"):
        shutil.copy2(ROOT / f, dst / f)
    return dst


def test_broken_reference_fails_build(tmp_path):
    project = _copy_project(tmp_path / "project")
    geometry = project / "jaxps" / "geometry.py"
    src = geometry.read_text(encoding="utf-8")
    m = re.match(r'r?"""', src)
    assert m, "jaxps/geometry.py no longer starts with its docstring"
    broken = "[`nowhere`][jaxps.geometry.no_such_name] "
    geometry.write_text(src[: m.end()] + broken + src[m.end():], encoding="utf-8")

    proc, _ = _mkdocs_build(project, tmp_path / "site")
    warnings = _warnings(proc)
    assert proc.returncode != 0, "a broken cross-reference did not fail the strict build"
    assert len(warnings) == 1 and "jaxps.geometry.no_such_name" in warnings[0], warnings
