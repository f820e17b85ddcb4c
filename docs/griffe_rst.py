"""A Griffe extension: the reStructuredText bits of tlprob's docstrings, in the Markdown that mkdocstrings renders.

tlprob's docstrings are Google style (``Args:``, ``Returns:``, ``Raises:``) with a little RST inside:
Sphinx roles (``:class:`Forecaster```), simple tables (``====  ====`` rules) and doctest lines (``>>>``)
outside an ``Examples:`` section. Rendered as Markdown, a role shows its ``:class:`` prefix, a table
runs into one paragraph and ``>>>`` opens three nested quotes. This extension rewrites each docstring
before it is parsed: a role becomes inline code of its target (``~a.b.C`` shows ``C``; ``Text <target>``
shows ``Text``), a simple table a Markdown table, a run of doctest lines a ``pycon`` code block, and
an attribute pair ``a, b: ...`` stays one name (Griffe would read ``b`` as the type of ``a``).
The docstrings themselves stay as they are, readable in ``help()`` and in the source.
"""

from __future__ import annotations

import re
from typing import Any

from griffe import Extension, Object

ROLE = re.compile(r":(?:py:)?(?:class|func|meth|data|attr|mod|exc|obj|const):`([^`]+)`")
RULE = re.compile(r"^(\s*)(=+)((?:\s+=+)+)\s*$")


def _role(match: re.Match) -> str:
    text = match[1]
    if "<" in text and text.endswith(">"):  # `Text <target>`
        return f"`{text[: text.index('<')].strip()}`"
    if text.startswith("~"):
        return f"`{text[1:].rsplit('.', 1)[-1]}`"
    return f"`{text}`"


def _cell(text: str) -> str:
    """A table cell's text: ``|`` escaped, and ``<`` outside code so that ``<q>_true`` is not an HTML tag."""
    parts = re.split(r"(``[^`]*``|`[^`]*`)", text.strip())
    text = "".join(p if p.startswith("`") else p.replace("<", "&lt;").replace(">", "&gt;") for p in parts)
    return text.replace("|", "\\|")


def _bounds(line: str, spans: list[tuple[int, int]]) -> list[int]:
    """Where each column of ``line`` starts: at its rule, or, where the text of the column before runs
    past the rule (an overflow RST itself would refuse), after the next run of two or more spaces."""
    bounds = [0]
    for start, _ in spans[1:]:
        start = max(start, bounds[-1])
        if 0 < start < len(line) and line[start - 1] != " " and line[start] != " ":
            gap = re.compile(r"\s{2,}").search(line, start)
            start = gap.end() if gap else len(line)
        bounds.append(min(start, len(line)))
    return bounds


def _table(lines: list[str], indent: str) -> list[str]:
    """An RST simple table (rule, header, rule, rows, rule) as a Markdown table."""
    rule = lines[0][len(indent) :]
    spans = [(m.start(), m.end()) for m in re.finditer(r"=+", rule)]
    body = [ln[len(indent) :] if ln.startswith(indent) else ln.lstrip() for ln in lines[1:-1]]
    rows: list[list[str]] = []
    header: list[str] | None = None
    for ln in body:
        if RULE.match(ln):
            header, rows = (rows[0] if rows else []), []
            continue
        cells = [ln[a:b].strip() for a, b in zip(_bounds(ln, spans), _bounds(ln, spans)[1:] + [None])]
        if rows and not cells[0]:  # a continuation line: the first column is empty
            rows[-1] = [f"{a} {b}".strip() for a, b in zip(rows[-1], cells)]
        else:
            rows.append(cells)
    if header is None:
        header, rows = rows[0], rows[1:]
    out = [indent + "| " + " | ".join(_cell(c) for c in header) + " |", indent + "|" + " --- |" * len(header)]
    out += [indent + "| " + " | ".join(_cell(c) for c in row) + " |" for row in rows]
    return out


def rst_to_markdown(text: str) -> str:
    """``text`` with its roles, simple tables and loose doctest lines in Markdown."""
    text = ROLE.sub(_role, text)
    lines = text.split("\n")
    out: list[str] = []
    attributes: int | None = None  # the indent of the ``Attributes:`` section we are in
    example: int | None = None  # the indent of the ``Examples:`` section we are in: griffe reads its doctests
    i = 0
    while i < len(lines):
        line = lines[i]
        stripped = line.lstrip()
        depth = len(line) - len(stripped)
        if example is not None and stripped and depth <= example:
            example = None
        if attributes is not None and stripped and depth <= attributes:
            attributes = None
        if stripped.strip() == "Attributes:":
            attributes = depth
        elif attributes is not None:  # "a, b: ..." documents two attributes: keep the pair one name
            line = re.sub(r"^(\s+)(\w+(?:, \w+)+):", lambda m: m[1] + m[2].replace(", ", ",\u00a0") + ":", line)
        if stripped.strip() == "Examples:":  # griffe parses doctests there itself; "Example:" is an admonition
            example = depth
        rule = RULE.match(line)
        if rule:
            indent = rule[1]
            rules = [i]
            j = i + 1
            while j < len(lines) and len(rules) < 3:
                if RULE.match(lines[j]):
                    rules.append(j)
                elif not lines[j].strip():
                    break
                j += 1
            if len(rules) == 3:
                if out and out[-1].strip():
                    out.append("")
                out += _table(lines[i : rules[2] + 1], indent)
                out.append("")
                i = rules[2] + 1
                continue
        if stripped.startswith(">>>") and example is None:
            indent = line[:depth]
            block = []
            while i < len(lines) and lines[i].strip() and lines[i].startswith(indent):
                block.append(lines[i][len(indent) :])
                i += 1
            # under a Google section's title ("Example:") its content follows at once
            heading = out and re.fullmatch(r"\s*[A-Z][A-Za-z ]*:", out[-1])
            if out and out[-1].strip() and not heading:
                out.append("")
            out += [indent + "```pycon", *(indent + b for b in block), indent + "```"]
            continue
        out.append(line)
        i += 1
    return "\n".join(out)


class RstToMarkdown(Extension):
    """Rewrite every docstring with :func:`rst_to_markdown` as its object is loaded."""

    def on_instance(self, *, obj: Object, **kwargs: Any) -> None:
        if obj.docstring is not None:
            obj.docstring.value = rst_to_markdown(obj.docstring.value)
