"""A griffe extension: ``#:`` comments above an attribute are its docstring.

jaxps documents module constants the Sphinx way (``#: The view vector ...`` on the lines
above ``VIEW = ...``); griffe reads only string docstrings, so without this the constants
would be rendered bare (or, in a module's member list, not at all).
"""

from __future__ import annotations

import griffe


class HashColonComments(griffe.Extension):
    def on_attribute_instance(self, *, node, attr: griffe.Attribute, agent, **kwargs) -> None:
        if attr.docstring is not None or not attr.lineno:
            return
        try:
            lines = attr.lines_collection[attr.filepath]
        except (KeyError, TypeError):
            return
        i = attr.lineno - 2  # the line above the assignment, 0-based
        comment: list[str] = []
        while i >= 0 and lines[i].lstrip().startswith("#:"):
            comment.insert(0, lines[i].lstrip()[2:].strip())
            i -= 1
        if comment:
            attr.docstring = griffe.Docstring(
                "\n".join(comment), lineno=i + 2, endlineno=attr.lineno - 1, parent=attr
            )
