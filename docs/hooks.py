"""MkDocs hooks: the pages that are rendered, not typed.

A page whose front matter says ``render: true`` (and every page under ``results/``) is a Jinja
template, rendered at build time with:

* ``r``: every ``benchmarks/results/*.json`` by file stem (``r.policy``, ``r.gps_bias``, ...) and
  ``r.archive``, the JSON kept in ``docs/results/archive/`` (earlier results that the pages compare
  against, each extracted from the commit its page names);
* ``code``: what the package itself says: the tracks schema (``TRACK_COLUMNS``), the signal
  timeline's columns (``SIGNAL_COLUMNS``), the error rules (``errors.RULES``), the command line
  (``cli.build_parser``) and the embedded corpus's ``meta.json``;
* the table and number helpers below (``num``, ``signed``, ``pct``, ``ci``, ``scenario_table``, ...),
  and ``const("tlprob.module.NAME")``, a constant of the source read without importing it.

So a results page cannot disagree with its JSON and the schema page cannot drift from the code:
``make bench`` rewrites the JSON and the next ``make docs`` shows it. Undefined names fail the build
(``StrictUndefined``). ``tests/test_docs.py`` renders the results pages with every JSON number
perturbed to prove that no number of theirs is typed by hand.
"""

from __future__ import annotations

import json
import math
import re
from functools import lru_cache
from pathlib import Path
from typing import Any

import jinja2

DOCS = Path(__file__).resolve().parent
ROOT = DOCS.parent
RESULTS = ROOT / "benchmarks" / "results"
ARCHIVE = DOCS / "results" / "archive"
SCENARIOS = ("G", "R", "GY", "YR", "RG", "GYR")
VARIANTS = ("All", "NoFV", "NoTL", "NoFVTL")
MINUS = "\u2212"

#: The results pages: page, the JSON files it renders (stems), and the command that writes them.
RESULT_PAGES: tuple[tuple[str, tuple[str, ...], str], ...] = (
    ("results/policy.md", ("policy",), "python benchmarks/bench_policy.py"),
    (
        "results/policy-seeds.md",
        ("policy_seeds", "policy_seeds_calibration"),
        "python benchmarks/bench_policy_seeds.py",
    ),
    ("results/forecast.md", ("forecast",), "python benchmarks/bench_forecast.py"),
    ("results/threads.md", ("threads",), "python benchmarks/bench_threads.py"),
    ("results/tracking.md", ("tracking",), "python benchmarks/bench_tracking.py"),
    ("results/gps-bias.md", ("gps_bias",), "python benchmarks/bench_gps_bias.py"),
    ("results/passstop.md", ("passstop",), "python benchmarks/bench_passstop.py"),
    (
        "results/streaming.md",
        ("streaming",),
        "python benchmarks/bench_streaming.py --before <models of 164b11c>",
    ),
    ("results/coverage-crossfit.md", ("coverage_crossfit",), "python benchmarks/bench_coverage_crossfit.py"),
    ("results/speed-bound.md", ("speed_bound",), "python benchmarks/bench_speed_bound.py"),
    ("results/realism.md", ("realism",), "python benchmarks/bench_realism.py"),
    ("results/transfer.md", ("transfer",), "python benchmarks/bench_transfer.py"),
    ("results/data.md", ("data",), "python benchmarks/bench_data.py"),
    ("results/loaders.md", ("loaders",), "python benchmarks/bench_loaders.py"),
    (
        "results/distributed.md",
        ("distributed", "cores"),
        "python benchmarks/bench_distributed.py && python benchmarks/bench_cores.py",
    ),
    ("results/calibration.md", ("calibration",), "python benchmarks/bench_calibration.py"),
    ("results/shift.md", ("shift",), "python benchmarks/bench_shift.py"),
    ("results/finetune.md", ("finetune",), "python benchmarks/bench_finetune.py"),
)


# --------------------------------------------------------------------------- the data
class Data(dict):
    """A JSON object whose keys read as attributes too (``r.policy.windows.YR``); a missing key fails."""

    def __getattr__(self, name: str) -> Any:
        try:
            return self[name]
        except KeyError:
            raise AttributeError(name) from None


def _wrap(value: Any) -> Any:
    if isinstance(value, dict):
        return Data({k: _wrap(v) for k, v in value.items()})
    if isinstance(value, list):
        return [_wrap(v) for v in value]
    return value


def load_results(results: Path = RESULTS, archive: Path = ARCHIVE) -> Data:
    """Every results JSON by stem, plus ``archive``: the JSON of ``docs/results/archive/``."""
    data = {p.stem: json.loads(p.read_text(encoding="utf-8")) for p in sorted(results.glob("*.json"))}
    data["archive"] = {p.stem: json.loads(p.read_text(encoding="utf-8")) for p in sorted(archive.glob("*.json"))}
    return _wrap(data)


@lru_cache(maxsize=1)
def code_facts() -> Data:
    """What the package says about itself: schema, rules, command line, the embedded corpus."""
    import argparse

    from tlprob.cli import build_parser
    from tlprob.config import DEFAULT_GRID
    from tlprob.data import default_corpus_path
    from tlprob.data.schema import (
        BOUNDS,
        PHASE_CODES,
        TRACK_COLUMNS,
        TRUTH_QUANTITIES,
        UNIT_BLOCK_MIN_TRAVEL,
        UNIT_RATIO_TOLERANCE,
    )
    from tlprob.data.signals import SIGNAL_COLUMNS
    from tlprob.errors import RULES

    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    helps = {c.dest: c.help for c in sub._choices_actions}
    commands = []
    for name, command in sub.choices.items():
        usage = command.format_usage().strip()  # a subcommand adds its options when first formatted (cli._Parser)
        options = []
        for action in command._actions:
            if isinstance(action, argparse._HelpAction):
                continue
            flag = ", ".join(action.option_strings) or action.dest
            if action.choices:
                flag += " {" + ",".join(map(str, action.choices)) + "}"
            elif action.nargs != 0 and action.option_strings:
                flag += " " + (action.metavar or action.dest.upper())
            default = action.default
            if default is None or default is False or default == argparse.SUPPRESS:
                default = ""
            if isinstance(default, (list, tuple)):
                default = " ".join(map(str, default))
            # %(default)s expanded, as --help shows it
            text = command._get_formatter()._expand_help(action) if action.help else ""
            options.append({"flag": flag, "required": action.required, "default": default, "help": text})
        commands.append({"name": name, "help": helps.get(name, ""), "usage": usage, "options": options})
    meta = json.loads((default_corpus_path() / "meta.json").read_text(encoding="utf-8"))
    return _wrap(
        {
            "track_columns": [
                {"name": c.name, "kind": c.kind, "unit": c.unit, "required": c.required, "description": c.description}
                for c in TRACK_COLUMNS
            ],
            "truth_quantities": list(TRUTH_QUANTITIES),
            "signal_columns": list(SIGNAL_COLUMNS),
            "rules": dict(RULES),
            "phases": list(PHASE_CODES),
            "bounds": {k: list(v) for k, v in BOUNDS.items()},
            "unit_ratio_tolerance": UNIT_RATIO_TOLERANCE,
            "unit_block_min_travel": UNIT_BLOCK_MIN_TRAVEL,
            "grid": {
                "dt": DEFAULT_GRID.dt,
                "history_s": DEFAULT_GRID.history_s,
                "horizon_s": DEFAULT_GRID.horizon_s,
                "long_horizon_s": DEFAULT_GRID.long_horizon_s,
                "max_horizon_s": DEFAULT_GRID.max_horizon_s,
            },
            "commands": commands,
            "corpus": meta,
        }
    )


@lru_cache(maxsize=1)
def shipped_fingerprints() -> dict[str, str]:
    """:func:`tlprob.shipped_fingerprints`, hashed once per build (the corpus alone is 60 MB)."""
    from tlprob import shipped_fingerprints as fingerprints

    return fingerprints()


def const(name: str):
    """A module-level constant of tlprob's source, read without importing it: ``const("tlprob.dynamics.A_MIN")``,
    or a class attribute: ``const("tlprob.inference.live.LiveIntersection.COLUMNS")``.
    A dataclass field's default reads the same way (``const("tlprob.policy.networks.PolicyConfig.components")``)."""
    import ast

    parts = name.split(".")
    for split in range(len(parts) - 1, 0, -1):
        path = ROOT.joinpath(*parts[:split]).with_suffix(".py")
        if path.exists():
            break
    else:
        raise KeyError(f"no module for {name}")
    body, rest = ast.parse(path.read_text(encoding="utf-8")).body, parts[split:]
    while len(rest) > 1:
        body = next(n.body for n in body if isinstance(n, ast.ClassDef) and n.name == rest[0])
        rest = rest[1:]
    for node in body:
        if isinstance(node, ast.Assign):
            targets = node.targets
        elif isinstance(node, ast.AnnAssign) and node.value is not None:
            targets = [node.target]
        else:
            continue
        for target in targets:
            if isinstance(target, ast.Name) and target.id == rest[0]:
                return ast.literal_eval(node.value)
            if isinstance(target, ast.Tuple) and rest[0] in [e.id for e in target.elts if isinstance(e, ast.Name)]:
                names = [e.id for e in target.elts]
                return ast.literal_eval(node.value)[names.index(rest[0])]
    raise KeyError(f"{name} is not a constant of {path}")


# --------------------------------------------------------------------------- number formats
def num(x: float, digits: int = 4) -> str:
    """``x`` with ``digits`` decimals and a true minus sign."""
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "–"
    text = f"{x:,.{digits}f}" if abs(x) >= 10_000 else f"{x:.{digits}f}"
    return text.replace("-", MINUS)


def signed(x: float, digits: int = 4) -> str:
    """``x`` with its sign always shown: ``+0.0060``, ``−0.0041``."""
    return ("+" if x >= 0 else "") + num(x, digits)


def pct(x: float, digits: int = 1) -> str:
    """A share as a percentage number (without the % sign): 0.815 -> ``81.5``."""
    return num(100 * x, digits)


def pct_change(new: float, old: float, digits: int = 1) -> str:
    """The relative change from ``old`` to ``new`` in %, signed."""
    return signed(100 * (new - old) / old, digits)


def ci(interval, digits: int = 4, signs: bool = True) -> str:
    """An interval ``[lo, hi]``."""
    lo, hi = interval
    f = signed if signs else num
    return f"[{f(lo, digits)}, {f(hi, digits)}]"


def thousands(x: float) -> str:
    """An integer count with thousands separators: 36163 -> ``36,163``."""
    return f"{int(round(x)):,}"


def bold(text: str, on: bool = True) -> str:
    return f"**{text}**" if on else text


def table(header: list[str], rows: list[list[Any]]) -> str:
    """A Markdown table."""
    lines = ["| " + " | ".join(map(str, header)) + " |", "|" + " --- |" * len(header)]
    lines += ["| " + " | ".join(map(str, row)) + " |" for row in rows]
    return "\n".join(lines)


def scenario_table(
    values,
    columns,
    digits: int = 4,
    corner: str = "",
    names=None,
    sd=None,
    best: str | None = "min",
    scenarios=SCENARIOS,
) -> str:
    """Scenario rows by model columns of ``values[scenario][column]``, the best of each row in bold.

    ``sd``: a second mapping of the same shape, shown as ``mean ± sd``; ``names``: column headings.
    """
    rows = []
    for s in scenarios:
        row = values[s]
        pick = (min if best == "min" else max)(row[c] for c in columns) if best else None
        cells = [num(row[c], digits) + (f" ± {num(sd[s][c], digits)}" if sd is not None else "") for c in columns]
        rows.append([s] + [bold(cell, best is not None and row[c] == pick) for c, cell in zip(columns, cells)])
    return table([corner] + list(names or columns), rows)


def worst_gap(values, gaps, scenario: str) -> tuple[str, Any]:
    """The pair (TL-aware − non-TL) of a scenario's largest difference: the worst TL-aware variant
    against the best non-TL one, as ``("All-NoFVTL", {"mean": .., "ci95": [..]})``."""
    row = values[scenario]
    aware = max(("All", "NoFV"), key=lambda v: row[v])
    blind = min(("NoTL", "NoFVTL"), key=lambda v: row[v])
    return f"{aware}-{blind}", gaps[scenario][f"{aware}-{blind}"]


def gap_table(seeds) -> str:
    """Mean-of-seeds MSE per scenario and variant with the worst TL-aware − best non-TL difference."""
    rows = []
    for s in SCENARIOS:
        row = seeds.mean[s]
        pick = min(row[v] for v in VARIANTS)
        pair, gap = worst_gap(seeds.mean, seeds.tl_aware_minus_non_tl, s)
        a, b = pair.split("-")
        rows.append(
            [s]
            + [bold(num(row[v]), row[v] == pick) for v in VARIANTS]
            + [f"{a} − {b} {signed(gap['mean'])} {ci(gap['ci95'])}"]
        )
    header = ["MSE, (m/s²)², mean of seeds"] + [f"det_{v}" for v in VARIANTS] + ["worst TL-aware − best non-TL, 95 %"]
    return table(header, rows)


def flips(seeds) -> list[tuple[str, str, str, str, float, float]]:
    """Where one seed's TL-aware f_d trails a non-TL one (R..GYR): ``(seed dir, scenario, aware, blind, a, b)``."""
    out = []
    for model_dir, per in seeds.per_seed.items():
        for s in SCENARIOS[1:]:
            row = per[s]
            aware = max(("All", "NoFV"), key=lambda v: row[v])
            blind = min(("NoTL", "NoFVTL"), key=lambda v: row[v])
            if row[aware] > row[blind]:
                out.append((model_dir, s, aware, blind, row[aware], row[blind]))
    return out


def which(flags, key: str | None = None) -> list[str]:
    """The keys of ``flags`` whose value (or ``value[key]``) is true, in order."""
    return [k for k, v in flags.items() if (v if key is None else v[key])]


def per_variant(row, suffix: str = "") -> list[float]:
    """``row[variant + suffix]`` for the four variants, in order."""
    return [row[v + suffix] for v in VARIANTS]


def listing(items) -> str:
    """``a``, ``a and b``, ``a, b and c``."""
    items = [str(i) for i in items]
    if len(items) <= 1:
        return "".join(items) or "none"
    return ", ".join(items[:-1]) + " and " + items[-1]


def codes(items) -> str:
    """Names as inline code, listed: ``G``, ``Y`` and ``R``."""
    return listing(f"`{i}`" for i in items)


# --------------------------------------------------------------------------- code-derived tables
def schema_table() -> str:
    """The tracks table's columns, from ``tlprob.data.schema.TRACK_COLUMNS``."""
    facts = code_facts()
    rows = [
        [f"`{c.name}`", c.unit or "–", c.kind, "yes" if c.required else "no", c.description]
        for c in facts.track_columns
    ]
    rows += [
        [f"`{q}_true`", "as `" + q + "`", "float", "no", f"noise-free truth of `{q}` (simulated data)"]
        for q in facts.truth_quantities
    ]
    return table(["column", "unit", "type", "required", "meaning"], rows)


def rules_table() -> str:
    """Every rule a `DataError` can name, from ``tlprob.errors.RULES``."""
    return table(["rule", "meaning"], [[f"`{k}`", v] for k, v in code_facts().rules.items()])


def bounds_table() -> str:
    """The physical range of each checked column, from ``tlprob.data.schema.BOUNDS``."""
    units = {c.name: c.unit for c in code_facts().track_columns}
    return table(
        ["column", "lowest", "highest", "unit"],
        [[f"`{k}`", f"{lo:g}", f"{hi:g}", units.get(k, "")] for k, (lo, hi) in code_facts().bounds.items()],
    )


def _plain(text: str) -> str:
    """Text shown as it is in a Markdown table cell: no emphasis, tags or column breaks."""
    for char, escaped in (("\\", "\\\\"), ("|", "\\|"), ("*", "\\*"), ("_", "\\_"), ("<", "&lt;"), (">", "&gt;")):
        text = text.replace(char, escaped)
    return text


def cli_reference() -> str:
    """Every ``tlprob`` subcommand with its options, from ``tlprob.cli.build_parser``."""
    parts = []
    for c in code_facts().commands:
        rows = [
            [f"`{o.flag}`", "yes" if o.required else "", f"`{o.default}`" if o.default != "" else "", _plain(o.help)]
            for o in c.options
        ]
        parts.append(
            f"### tlprob {c.name}\n\n{c.help[:1].upper() + c.help[1:]}.\n\n"
            + table(["argument", "required", "default", "what"], rows)
        )
    return "\n\n".join(parts)


def results_index(data) -> str:
    """The results pages, the JSON each renders, the command that writes it and whether it was measured on
    the corpus and models the package ships (:func:`provenance`)."""
    shipped = shipped_fingerprints()
    rows = []
    for page, stems, command in RESULT_PAGES:
        title = page.rsplit("/", 1)[-1][:-3]
        files = ", ".join(f"`benchmarks/results/{s}.json`" for s in stems)
        unrecorded, other = provenance(stems, data, shipped)
        current = "not recorded" if unrecorded else ("no" if other else "yes")
        rows.append([f"[{title}]({title}.md)", files, f"`{command}`", current])
    return table(["page", "rendered from", "written by", "on the shipped corpus and models"], rows)


# --------------------------------------------------------------------------- rendering
HELPERS = {
    f.__name__: f
    for f in (
        num,
        signed,
        pct,
        pct_change,
        ci,
        thousands,
        bold,
        table,
        scenario_table,
        worst_gap,
        gap_table,
        flips,
        which,
        per_variant,
        listing,
        codes,
        const,
        schema_table,
        rules_table,
        bounds_table,
        cli_reference,
        results_index,
    )
}


def environment() -> jinja2.Environment:
    env = jinja2.Environment(undefined=jinja2.StrictUndefined, keep_trailing_newline=True, autoescape=False)
    env.globals.update(HELPERS)
    env.filters.update({k: HELPERS[k] for k in ("num", "signed", "pct", "thousands", "ci")})
    return env


def render(markdown: str, data: Data | None = None) -> str:
    """Render one page's Markdown with the results ``data`` (default: the files) and the code facts."""
    context = {
        "r": load_results() if data is None else data,
        "code": code_facts(),
        "SCENARIOS": SCENARIOS,
        "VARIANTS": VARIANTS,
    }
    return environment().from_string(markdown).render(**context)


def needs_render(src_uri: str, meta: dict) -> bool:
    return src_uri.startswith("results/") or bool(meta.get("render"))


def on_config(config):
    code_facts.cache_clear()  # `mkdocs serve` rebuilds in one process: read the code again
    shipped_fingerprints.cache_clear()
    return config


def provenance(stems: tuple[str, ...], data: Data, shipped: dict[str, str]) -> tuple[bool, list[str]]:
    """Whether a JSON of ``stems`` lacks its ``shipped`` record, and the fingerprints recorded that are not
    the ``shipped`` ones (:func:`tlprob.shipped_fingerprints`), as ``the <part> `<recorded>` (now `<shipped>`)``."""
    records = [data[stem].get("shipped") for stem in stems]
    other = [
        f"the {part} `{fp}` (now `{shipped[part]}`)"
        for recorded in records
        if recorded
        for part, fp in recorded.items()
        if fp != shipped[part]
    ]
    return None in records, other


def provenance_note(stems: tuple[str, ...], command: str, data: Data, shipped: dict[str, str]) -> str:
    """A warning for a results page whose JSON (``stems``) was measured on a corpus or models other than
    the ``shipped`` ones, or does not say which (:func:`provenance`): empty where every JSON records the
    fingerprints the package ships now."""
    unrecorded, other = provenance(stems, data, shipped)
    files = ", ".join(f"`benchmarks/results/{s}.json`" for s in stems)
    if unrecorded:
        return (
            '!!! warning "Measured on an unrecorded corpus and models"\n'
            f"    {files} does not record the corpus and models its numbers were measured on: they may\n"
            f"    predate those the package ships now. `{command}` measures them again.\n"
        )
    if other:
        return (
            '!!! warning "Measured on another corpus or other models"\n'
            f"    These numbers were measured on {' and '.join(other)}. `{command}` measures them again.\n"
        )
    return ""


def on_page_markdown(markdown: str, page, config, files) -> str:
    if not needs_render(page.file.src_uri, page.meta):
        return markdown
    data = load_results()
    markdown = render(markdown, data)
    for src, stems, command in RESULT_PAGES:
        note = provenance_note(stems, command, data, shipped_fingerprints()) if page.file.src_uri == src else ""
        if note:  # under the page's title
            title = re.search(r"^# .*$", markdown, re.M)
            at = title.end() if title else 0
            markdown = f"{markdown[:at]}\n\n{note}\n{markdown[at:]}"
    return markdown
