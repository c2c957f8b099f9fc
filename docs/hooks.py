"""MkDocs hooks of the jaxps site (``hooks:`` in ``mkdocs.yml``).

- The notebooks of ``notebooks/`` become the pages ``notebooks/<name>.ipynb`` (rendered by
  mkdocs-jupyter, not executed), so the examples are the notebooks the tests execute, not
  copies of them.
- The ``<!-- jaxps-cli-help -->`` marker of ``cli.md`` is replaced by the ``--help`` page of
  ``jaxps`` and of each of its subcommands, generated from ``jaxps.cli.build_parser()`` at
  build time, so the page cannot go stale.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from mkdocs.plugins import event_priority
from mkdocs.structure.files import File

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = ROOT / "notebooks"
CLI_MARKER = "<!-- jaxps-cli-help -->"
HELP_COLUMNS = "100"  # argparse wraps to $COLUMNS: fixed, so the page does not depend on a tty


def on_config(config):
    # The CLI help of this checkout (first on the path, before any installed jaxps), as
    # mkdocstrings documents this checkout (paths: [.]).
    sys.path[:] = [str(ROOT)] + [p for p in sys.path if p != str(ROOT)]
    return config


@event_priority(100)  # before mkdocs-jupyter's on_files, which claims the .ipynb pages
def on_files(files, config):
    # A real File with its src_dir at the repository root (not File.generated: mkdocs-jupyter's
    # wrapper loses a generated file's abs_src_path), so the pages are notebooks/<name>.
    for nb in sorted(NOTEBOOKS.glob("*.ipynb")):
        files.append(File(f"{NOTEBOOKS.name}/{nb.name}", src_dir=str(ROOT),
                          dest_dir=config.site_dir, use_directory_urls=config.use_directory_urls))
    return files


def on_page_markdown(markdown, page, config, files):
    if CLI_MARKER in markdown:
        markdown = markdown.replace(CLI_MARKER, cli_help_markdown())
    return markdown


def _subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:  # argparse has no public accessor for subparsers
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def cli_help_markdown() -> str:
    """The ``--help`` text of ``jaxps`` and of every subcommand, as Markdown sections."""
    from jaxps.cli import build_parser

    old = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = HELP_COLUMNS
    try:
        parser = build_parser()
        pages = [("jaxps", parser.format_help())]
        pages += [(f"jaxps {name}", sub.format_help())
                  for name, sub in _subcommands(parser).items()]
    finally:
        if old is None:
            del os.environ["COLUMNS"]
        else:
            os.environ["COLUMNS"] = old
    return "\n".join(f"## `{title}`\n\n```text\n{text.rstrip()}\n```\n" for title, text in pages)
