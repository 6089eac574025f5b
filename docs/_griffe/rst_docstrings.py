"""A griffe extension: the reStructuredText inside the Google-style docstrings, as Markdown.

The library's docstrings are Google style (``Args:``, ``Returns:``, ``Examples:``), which
mkdocstrings parses, but their prose uses a few Sphinx/reST constructs that Markdown does not
know. This extension rewrites them in the docstring text before mkdocstrings renders it; the
Python files are not touched.

- Roles ``:class:`~pkg.mod.Name```, ``:func:``, ``:meth:``, ``:mod:``, ``:data:``, ``:attr:``,
  ``:exc:``, ``:obj:``: an optional mkdocs-autorefs cross-reference, resolved in the scope of
  the documented object. It links when the target is rendered in the API reference and is
  plain code otherwise (an object of torch or TorchRL, a private module), never a warning.
- ``.. math::`` blocks (and the one-line form): display math for ``pymdownx.arithmatex``;
  a block with ``&`` or ``\\`` is wrapped in ``aligned``, as Sphinx does.
- A paragraph ending in ``::`` (a literal block follows): the ``::`` becomes ``:``.
- reST simple tables (``=====  =====`` rules): a Markdown table.
- ``#:`` comments above a module or class attribute (the Sphinx autodoc convention): the
  attribute's docstring, so that ``SYSTEMS``, ``DEFAULT_OPTIONS`` and the like are documented.
"""

from __future__ import annotations

import re
from functools import cache
from pathlib import Path
from typing import Any

import griffe

_ROLE = re.compile(r":(?:py:)?(class|func|meth|mod|data|attr|exc|obj):`(~?)([^`<>]+?)`")
_RULE = re.compile(r"^( *)(=+)( +=+)+ *$")


def _resolve(obj: griffe.Object, target: str) -> str:
    """The full path of ``target`` as seen from ``obj`` (``target`` itself if unknown)."""
    head, dot, rest = target.partition(".")
    try:
        return obj.resolve(head) + dot + rest
    except Exception:  # NameResolutionError, AliasResolutionError, a cyclic alias
        return target


def _roles(obj: griffe.Object, text: str) -> str:
    def link(match: re.Match) -> str:
        role, short, target = match.groups()
        target = target.strip().lstrip(".")
        shown = target.rsplit(".", 1)[-1] if short else target
        if role in ("func", "meth"):
            shown += "()"
        identifier = _resolve(obj, target)
        return f'<autoref identifier="{identifier}" optional><code>{shown}</code></autoref>'

    return _ROLE.sub(link, text)


def _math(text: str) -> str:
    lines = text.split("\n")
    out: list[str] = []
    i = 0
    while i < len(lines):
        match = re.match(r"^( *)\.\. math::(.*)$", lines[i])
        if not match:
            out.append(lines[i])
            i += 1
            continue
        indent = len(match.group(1))
        body = [match.group(2).strip()] if match.group(2).strip() else []
        i += 1
        while i < len(lines) and (
            not lines[i].strip() or len(lines[i]) - len(lines[i].lstrip()) > indent
        ):
            if lines[i].strip():  # a blank line would end the Markdown block
                body.append(lines[i].strip())
            i += 1
        tex = "\n".join(body)
        if "&" in tex or "\\\\" in tex:
            tex = "\\begin{aligned}\n" + tex + "\n\\end{aligned}"
        pad = " " * indent
        out += [f"{pad}$$", *(pad + t for t in tex.split("\n")), f"{pad}$$", ""]
    return "\n".join(out)


def _literal_blocks(text: str) -> str:
    # "text::" introducing an indented block reads "text:"; a lone "::" line goes away
    text = re.sub(r"(?m)^( *)::\n", "\n", text)
    return re.sub(r"(?m)(\S)::$", r"\1:", text)


def _cells(line: str, starts: list[int]) -> list[str]:
    """The cells of one table line, cut at the column starts."""
    stops = [*starts[1:], len(line)]
    return [line[a:b].strip() for a, b in zip(starts, stops)]


def _tables(text: str) -> str:
    lines = text.split("\n")
    out: list[str] = []
    i = 0
    while i < len(lines):
        first = _RULE.match(lines[i])
        if not first:
            out.append(lines[i])
            i += 1
            continue
        # the columns start where the top rule's runs of "=" start
        starts = [m.start() for m in re.finditer(r"=+", lines[i])]
        rules = [i]
        j = i + 1
        while j < len(lines) and len(rules) < 3 and lines[j].strip():
            if _RULE.match(lines[j]):
                rules.append(j)
            j += 1
        if len(rules) < 3:  # not a table after all
            out.append(lines[i])
            i += 1
            continue

        heads = [_cells(line, starts) for line in lines[rules[0] + 1 : rules[1]]]
        header = [" ".join(parts) for parts in zip(*heads)]
        rows: list[list[str]] = []
        for line in lines[rules[1] + 1 : rules[2]]:
            row = _cells(line, starts)
            if rows and not row[0]:  # a continuation line
                rows[-1] = [f"{a} {b}".strip() for a, b in zip(rows[-1], row)]
            else:
                rows.append(row)
        pad = first.group(1)
        esc = [[c.replace("|", "\\|") for c in r] for r in [header, *rows]]
        out.append(pad + "| " + " | ".join(esc[0]) + " |")
        out.append(pad + "|" + "---|" * len(starts))
        out += [pad + "| " + " | ".join(r) + " |" for r in esc[1:]]
        i = rules[2] + 1
    return "\n".join(out)


@cache
def _source_lines(path: str) -> list[str]:
    return Path(path).read_text(encoding="utf-8").splitlines()


def _comment_docstring(attr: griffe.Object) -> griffe.Docstring | None:
    """The ``#:`` comment lines right above ``attr``'s assignment, as a docstring."""
    if not attr.lineno or not isinstance(attr.filepath, Path):
        return None
    lines = _source_lines(str(attr.filepath))
    comment: list[str] = []
    i = attr.lineno - 2
    while i >= 0 and lines[i].strip().startswith("#:"):
        comment.insert(0, lines[i].strip()[2:].strip())
        i -= 1
    if not comment:
        return None
    parent = attr.module.docstring
    return griffe.Docstring(
        "\n".join(comment),
        lineno=i + 2,
        endlineno=attr.lineno - 1,
        parent=attr,
        parser=parent.parser if parent else "google",
        parser_options=parent.parser_options if parent else None,
    )


class RstDocstrings(griffe.Extension):
    """Rewrites the reST constructs of every docstring (see the module docstring)."""

    def on_package(self, *, pkg: griffe.Module, **kwargs: Any) -> None:
        self.on_object(obj=pkg)

    def on_object(self, *, obj: griffe.Object, **kwargs: Any) -> None:
        if obj.is_alias or obj.extra["rst_docstrings"].get("done"):
            return
        obj.extra["rst_docstrings"]["done"] = True
        if obj.docstring is None and obj.is_attribute:
            obj.docstring = _comment_docstring(obj)
        docstring = obj.docstring
        if docstring is None:
            return
        text = docstring.value
        text = _tables(text)
        text = _math(text)
        text = _literal_blocks(text)
        text = _roles(obj, text)
        docstring.value = text
