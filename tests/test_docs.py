"""The documentation cannot rot: the examples of the README and of every page of the docs site run
here, the site builds strict, its results pages take every number from the benchmark JSON, and the
dilemma-zone notebook runs.

Code blocks of a page (``README.md``, ``docs/**/*.md``): a block preceded by ``<!-- file: NAME -->``
is written to ``NAME`` in a scratch directory (with a copy of ``examples/``); then, in order, every
``python`` block runs in one namespace per page and every ``tlprob`` line of a ``bash`` block runs
through the installed console script. ``make`` lines are the set-up commands that CI itself runs and
``.venv/bin/pip`` lines install extras; ``text`` blocks are shown, not run (diagrams). Any other
block or shell line fails the test, so a new kind of example must be taught here rather than
silently skipped.
"""

from __future__ import annotations

import importlib.util
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import matplotlib
import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
BIN = Path(sys.executable).parent
BLOCK = re.compile(r"(?:<!-- file: (?P<file>\S+) -->\n)?```(?P<lang>\w+)\n(?P<body>.*?)```", re.S)
PAGES = [ROOT / "README.md", *sorted(DOCS.rglob("*.md"))]
SHELL_COMMANDS = ("tlprob", "make", ".venv/bin/pip")


def name(page: Path) -> str:
    return page.relative_to(ROOT).as_posix()


def blocks(page: Path) -> list[tuple[str, str | None, str]]:
    """``(language, file name or None, body)`` of every fenced block of a page, in order."""
    return [(m["lang"], m["file"], m["body"]) for m in BLOCK.finditer(page.read_text(encoding="utf-8"))]


def shell_lines(body: str) -> list[list[str]]:
    """The commands of a ``bash`` block, comments dropped, each split as the shell would."""
    return [shlex.split(line) for line in filter(None, (ln.split("#")[0].strip() for ln in body.splitlines()))]


def runs_something(page: Path) -> bool:
    return any(
        (lang == "python" and file is None)
        or (lang == "bash" and any(argv[0] == "tlprob" for argv in shell_lines(body)))
        for lang, file, body in blocks(page)
    )


RUNNABLE = [page for page in PAGES if runs_something(page)]


def run_examples(page: Path, tmp_path: Path, monkeypatch) -> dict:
    """Run a page's examples in ``tmp_path`` (see the module docstring); the namespace of its python blocks."""
    matplotlib.use("Agg")
    shutil.copytree(ROOT / "examples", tmp_path / "examples")
    monkeypatch.chdir(tmp_path)
    namespace: dict = {"__name__": "__docs__"}
    page_blocks = blocks(page)
    for _, file, body in page_blocks:
        if file is not None:
            (tmp_path / file).write_text(body)
    for lang, file, body in page_blocks:
        if file is not None:
            continue
        if lang == "python":
            exec(compile(body, name(page), "exec"), namespace)
        elif lang == "bash":
            for argv in shell_lines(body):
                if argv[0] != "tlprob":
                    continue
                done = subprocess.run([str(BIN / "tlprob"), *argv[1:]], capture_output=True, text=True)
                assert done.returncode == 0, f"{name(page)}: {shlex.join(argv)}\n{done.stdout}\n{done.stderr}"
    return namespace


def first_forecast(tmp_path: Path, ns: dict) -> None:
    assert (tmp_path / "fan.png").stat().st_size > 10_000
    assert 0.2 < ns["modes"].p_stop[0] < 0.8  # the worked example is a real dilemma


def forecasting(tmp_path: Path, ns: dict) -> None:
    first_forecast(tmp_path, ns)
    assert (tmp_path / "out" / "trip.nc").exists() and (tmp_path / "out" / "trip.png").exists()
    assert (tmp_path / "out" / "trip_notl.parquet").exists()
    assert ns["best"].n_particles == 1


def conditioning(tmp_path: Path, ns: dict) -> None:
    assert ns["updated"].modes().p_stop[0] > ns["modes"].p_stop[0] + 0.05  # the driver was seen braking
    assert 0 < ns["ess"][0] <= 1000


def loading(tmp_path: Path, ns: dict) -> None:
    assert len(ns["tracks"]) == 3 and ns["report"].rows_kept == 3
    assert len(ns["signals"].state_at(0, "main", [20.0, 26.0, 40.0])[0]) == 3


def tracking(tmp_path: Path, ns: dict) -> None:
    assert {"d_est", "v_est", "d_filt"} <= set(ns["tracked"].columns)
    assert abs(ns["ego_mean"][0] - ns["tracks"].d.iloc[29]) < 3 and ns["ego_sd"][0] < 1.0


#: What each page's examples promise they produce, beyond running.
PROMISES = {
    "README.md": first_forecast,
    "docs/getting-started.md": first_forecast,
    "docs/guide/forecasting.md": forecasting,
    "docs/guide/conditioning.md": conditioning,
    "docs/guide/data.md": loading,
    "docs/guide/tracking.md": tracking,
}


@pytest.mark.parametrize("page", PAGES, ids=name)
def test_blocks_are_all_understood(page):
    for lang, file, body in blocks(page):
        assert file is not None or lang in ("python", "bash", "text"), (
            f"{name(page)}: a {lang} block that no test uses:\n{body}"
        )
        if lang == "bash":
            for argv in shell_lines(body):
                assert argv[0] in SHELL_COMMANDS, f"{name(page)}: a shell line that no test runs: {shlex.join(argv)}"


def test_no_page_holds_a_control_character():
    """A LaTeX macro written through a non-raw Python string (``\\text``, ``\\big``) turns into a tab or a
    backspace, which the site renders as broken math."""
    for page in PAGES:
        text = page.read_text(encoding="utf-8")
        bad = sorted({f"U+{ord(c):04X}" for c in text if ord(c) < 32 and c != "\n"})
        assert not bad, f"{name(page)} holds control characters {bad}"


def test_every_promise_is_of_a_page_that_runs():
    assert sum(lang == "python" for lang, _, _ in blocks(ROOT / "README.md")) == 1  # the README keeps one example
    assert set(PROMISES) <= {name(p) for p in RUNNABLE}


@pytest.mark.parametrize("page", RUNNABLE, ids=name)
def test_examples_run(page, tmp_path, monkeypatch):
    namespace = run_examples(page, tmp_path, monkeypatch)
    if name(page) in PROMISES:
        PROMISES[name(page)](tmp_path, namespace)


# --------------------------------------------------------------------------- the site
def hooks():
    """``docs/hooks.py``, the module that renders the generated pages."""
    spec = importlib.util.spec_from_file_location("docs_hooks", DOCS / "hooks.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def nav_pages(nav) -> list[str]:
    out = []
    for item in nav:
        value = next(iter(item.values())) if isinstance(item, dict) else item
        out += nav_pages(value) if isinstance(value, list) else [value]
    return out


def text_of(html: str) -> str:
    html = re.sub(r"<(script|style)[^>]*>.*?</\1>", " ", html, flags=re.S)
    return re.sub(r"&minus;|−", "-", re.sub(r"<[^>]+>", " ", html))


def test_site_builds_strict(tmp_path):
    """``mkdocs build --strict`` (what ``make docs`` runs): no warning, every nav page built, and the
    generated pages rendered (no template left, every number of a results page on the built page)."""
    site = tmp_path / "site"
    env = dict(os.environ, NO_MKDOCS_2_WARNING="1")
    done = subprocess.run(
        [str(BIN / "mkdocs"), "build", "--strict", "--site-dir", str(site)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
    )
    log = done.stdout + done.stderr
    assert done.returncode == 0, log
    assert not [ln for ln in log.splitlines() if ln.startswith("WARNING")], log
    import yaml

    config = yaml.load((ROOT / "mkdocs.yml").read_text(), Loader=yaml.BaseLoader)
    pages = nav_pages(config["nav"])
    assert {p.relative_to(DOCS).as_posix() for p in DOCS.rglob("*.md")} == set(pages), "every page in the nav, once"
    built = sorted(site.rglob("index.html"))
    assert len(built) == len(pages)
    h = hooks()
    for page, _, _ in h.RESULT_PAGES:
        html = (site / page.removesuffix(".md") / "index.html").read_text(encoding="utf-8")
        assert "{{" not in html and "{%" not in html, page
        shown = set(NUMBER.findall(text_of(html)))
        rendered = set(NUMBER.findall(h.render((DOCS / page).read_text(encoding="utf-8"))))
        assert rendered <= shown, f"{page} shows other numbers than its JSON gives: {sorted(rendered - shown)[:10]}"
    if shutil.which("chromium"):  # the equations typeset offline, from the vendored MathJax
        model = site / "design" / "model" / "index.html"
        shown = subprocess.run(
            [
                "chromium",
                "--headless",
                "--no-sandbox",
                "--disable-gpu",
                "--disable-background-networking",
                "--no-first-run",
                f"--user-data-dir={tmp_path / 'profile'}",
                "--virtual-time-budget=8000",
                "--dump-dom",
                model.as_uri(),
            ],
            capture_output=True,
            text=True,
            timeout=120,
        ).stdout
        equations = model.read_text(encoding="utf-8").count('class="arithmatex"')
        assert equations >= 5 and shown.count("<mjx-container") == equations


def test_every_result_has_a_page():
    h = hooks()
    stems = {p.stem for p in (ROOT / "benchmarks" / "results").glob("*.json")}
    claimed = [stem for _, page_stems, _ in h.RESULT_PAGES for stem in page_stems]
    assert sorted(claimed) == sorted(stems), "each benchmarks/results/*.json rendered by exactly one results page"
    for page, page_stems, command in h.RESULT_PAGES:
        source = (DOCS / page).read_text(encoding="utf-8")
        for stem in page_stems:
            assert f"r.{stem}" in source, f"{page} does not read {stem}.json"
        assert (ROOT / command.split()[1]).exists(), command


def test_a_results_page_says_when_its_numbers_are_not_of_the_shipped_corpus_and_models():
    h = hooks()
    shipped = {"corpus": "c1", "models": "m1"}
    data = h._wrap(
        {
            "current": {"shipped": dict(shipped)},
            "corpus_only": {"shipped": {"corpus": "c1"}},
            "unrecorded": {"n": 1},
            "old_models": {"shipped": {"corpus": "c1", "models": "m0"}},
        }
    )
    assert h.provenance_note(("current", "corpus_only"), "cmd", data, shipped) == ""
    assert "unrecorded corpus and models" in h.provenance_note(("current", "unrecorded"), "cmd", data, shipped)
    note = h.provenance_note(("old_models",), "python benchmarks/bench_x.py", data, shipped)
    assert "the models `m0` (now `m1`)" in note and "corpus `" not in note and "bench_x.py" in note


def test_a_results_page_warns_under_its_title_when_measured_on_other_models(monkeypatch):
    from types import SimpleNamespace

    h = hooks()
    data = json.loads(json.dumps(h.load_results()))
    data["forecast"]["shipped"] = {"corpus": "c0", "models": "m0"}
    monkeypatch.setattr(h, "load_results", lambda: h._wrap(data))
    page = SimpleNamespace(file=SimpleNamespace(src_uri="results/forecast.md"), meta={})
    out = h.on_page_markdown((DOCS / "results" / "forecast.md").read_text(encoding="utf-8"), page, None, None)
    warning = out.index('!!! warning "Measured on another corpus or other models"')
    assert out.index("# Forecast speed") < warning < out.index("`benchmarks/bench_forecast.py` times")
    assert "the corpus `c0`" in out and "the models `m0`" in out


def _perturbed(value, scale: float, shift: float, step: int):
    """Every number of a JSON value moved (booleans, strings and keys kept)."""
    if isinstance(value, dict):
        return {k: _perturbed(v, scale, shift, step) for k, v in value.items()}
    if isinstance(value, list):
        return [_perturbed(v, scale, shift, step) for v in value]
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return value
    if isinstance(value, int):
        return value + step
    return value * scale + shift


def _leaves(value, out):
    if isinstance(value, dict):
        for k, v in value.items():
            out["text"].append(str(k))
            _leaves(v, out)
    elif isinstance(value, list):
        for v in value:
            _leaves(v, out)
    elif isinstance(value, str):
        out["text"].append(value)
    elif not isinstance(value, bool) and isinstance(value, (int, float)):
        out["numbers"].append(float(value))
    return out


NUMBER = re.compile(r"\d[\d,]*(?:\.\d+)?")


def _significant(token: str) -> int:
    digits = token.replace(",", "")
    digits = digits.replace(".", "").lstrip("0") if "." in digits else digits.strip("0")
    return len(digits)


@pytest.mark.parametrize("page", [p for p, _, _ in hooks().RESULT_PAGES])
def test_results_pages_take_every_number_from_their_json(page):
    """A results page cannot disagree with its JSON: rendered again with every JSON number moved, a number
    that stays put is typed in the page; none of those may be a number of the JSON (at 3 significant
    digits or more, as a value, a percentage or a thousands count)."""
    h = hooks()
    data = h.load_results()
    source = (DOCS / page).read_text(encoding="utf-8")
    plain = json.loads(json.dumps(data))
    real = NUMBER.findall(h.render(source, data))
    # the page rendered again under three different moves of every JSON number: a number that stays put
    # (at its place where the page keeps its shape, anywhere where a condition changed it) is typed in the page
    moves = ((1.0731, 0.0123, 7), (0.9137, 0.0071, 3), (1.2113, 0.0317, 11))
    moved = [NUMBER.findall(h.render(source, h._wrap(_perturbed(plain, *move)))) for move in moves]
    stays = [all(m[i] == token if len(m) == len(real) else token in m for m in moved) for i, token in enumerate(real)]
    from_json = [t for t, stay in zip(real, stays) if not stay]
    assert len(from_json) >= 5, f"{page} renders hardly anything from its JSON"
    leaves = _leaves(plain, {"numbers": [], "text": []})
    in_strings = set(NUMBER.findall(" ".join(leaves["text"])))
    forms = {f"{scale * x:.{n}f}".lstrip("-") for x in leaves["numbers"] for scale in (1, 100) for n in range(5)}
    typed = sorted(
        {
            t
            for t, stay in zip(real, stays)
            if stay and t not in in_strings and _significant(t) >= 3 and t.replace(",", "") in forms
        }
    )
    assert not typed, f"{page} types numbers of the JSON by hand: {typed}"


# --------------------------------------------------------------------------- the notebook
def test_dilemma_zone_notebook_runs_headless(tmp_path):
    """The notebook runs top to bottom; a failing cell fails the suite (CellExecutionError)."""
    import nbformat
    from nbclient import NotebookClient

    notebook = nbformat.read(ROOT / "notebooks" / "dilemma_zone.ipynb", as_version=4)
    client = NotebookClient(
        notebook, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}
    )
    client.execute()
    outputs = [o for cell in notebook.cells if cell.cell_type == "code" for o in cell.get("outputs", [])]
    figures = [
        o for o in outputs if o.output_type in ("display_data", "execute_result") and "image/png" in o.get("data", {})
    ]
    assert len(figures) >= 4
    assert not [o for o in outputs if o.output_type == "error"]
