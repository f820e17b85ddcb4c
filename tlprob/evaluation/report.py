"""The evaluation report: one self-contained HTML file (tables, matplotlib figures embedded as PNG)
and a JSON file with the data behind every figure and table."""

from __future__ import annotations

import base64
import html
import io
import json
from pathlib import Path

import numpy as np
import pandas as pd

from tlprob.data.io import atomic_write
from tlprob.data.windows import SCENARIOS
from tlprob.evaluation.evaluate import (
    PASSSTOP_COLUMNS,
    Evaluation,
    evaluated_splits,
    format_passstop_counts,
    ood_warning,
    passstop_counts,
    passstop_scores,
    pooled_coverage,
    worst_coverage_deviation,
)
from tlprob.evaluation.metrics import reliability
from tlprob.inference.calibration import LEVELS
from tlprob.policy.features import VARIANTS

PAPER_MODELS = VARIANTS


def _png(fig) -> str:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode()


def _table(frame: pd.DataFrame, caption: str, best_min: bool = False, digits: int = 3) -> str:
    f = frame.copy()
    body = f.round(digits).astype(object)
    if best_min:
        for idx in f.index:
            row = f.loc[idx]
            for metric in row.index.get_level_values(0).unique() if isinstance(row.index, pd.MultiIndex) else [None]:
                part = row[metric] if metric is not None else row
                best = part.astype(float).idxmin()
                key = (metric, best) if metric is not None else best
                body.loc[idx, key] = f"<b>{f.loc[idx, key]:.{digits}f}</b>"
    return (
        f"<figure><figcaption>{html.escape(caption)}</figcaption>"
        + body.to_html(escape=False, na_rep="–")
        + "</figure>"
    )


def build_figures(ev: Evaluation) -> dict:
    """Every figure as (title, PNG base64, data) -- the data is what the JSON holds."""
    import matplotlib.pyplot as plt

    figs = {}
    err = ev.point_errors
    # ADN box plots (the paper's Fig. 7) with the IDM baseline
    adn = err[(err.variable == "position") & (err.metric == "ADN")]
    scen = [s for s in SCENARIOS if s in adn.scenario.unique()]
    models = [m for m in (*PAPER_MODELS, "mdn_All", "mdn_NoFV", "IDM") if m in adn.model.unique()]
    fig, axes = plt.subplots(1, len(scen), figsize=(3.0 * len(scen), 3.4))
    data = {}
    for ax, s in zip(np.atleast_1d(axes), scen):
        vals = [adn[(adn.scenario == s) & (adn.model == m)]["value"].to_numpy() for m in models]
        ax.boxplot(vals, showfliers=True, flierprops={"markersize": 2})
        ax.set_xticks(range(1, len(models) + 1), models, rotation=45, fontsize=7)
        ax.set_title(f"{s} ({'15' if s == 'GYR' else '5'} s)")
        ax.set_yscale("symlog", linthresh=1)
        data[s] = {m: np.quantile(v, [0.25, 0.5, 0.75]).round(3).tolist() for m, v in zip(models, vals)}
    np.atleast_1d(axes)[0].set_ylabel("position ADN, m")
    fig.suptitle("Absolute deviation at the end of the horizon (test split)")
    figs["adn_boxplots"] = (
        "Position ADN per scenario (the paper's Fig. 7), with the IDM baseline",
        _png(fig),
        {"quartiles_m": data},
    )

    # coverage against horizon, raw vs recalibrated
    pooled = pooled_coverage(ev.coverage)
    fig, axes = plt.subplots(2, 2, figsize=(10, 6), sharey=True)
    cov_data = {}
    for row, horizon in enumerate(("5 s", "15 s")):
        for col, var in enumerate(("d", "v")):
            ax = axes[row, col]
            for level, color in zip(LEVELS, ("tab:blue", "tab:orange", "tab:green", "tab:red")):
                for stage, style in (("raw", ":"), ("calibrated", "--"), ("recalibrated", "-")):
                    key = (horizon, stage, var, level)
                    if key in pooled.index:
                        y = pooled.loc[key].dropna()
                        ax.plot(
                            0.2 * y.index.to_numpy(),
                            y.to_numpy(),
                            style,
                            color=color,
                            label=f"{int(level * 100)}% {stage}",
                        )
                        cov_data[" / ".join(map(str, key))] = y.round(4).tolist()
                ax.axhline(level, color=color, lw=0.6, alpha=0.5)
            ax.set_title(f"{'distance' if var == 'd' else 'speed'}, {horizon} horizon")
            ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=6, ncol=2)
    axes[1, 0].set_xlabel("time after t0, s")
    axes[1, 1].set_xlabel("time after t0, s")
    axes[0, 0].set_ylabel("coverage")
    fig.suptitle("Coverage of central intervals by horizon step (mdn_All, test split)")
    figs["coverage"] = (
        "Interval coverage against the horizon: raw (dotted), with the models' own calibration (dashed, where "
        "they have one) and recalibrated on this evaluation's fit split (solid)",
        _png(fig),
        cov_data,
    )

    # PIT ECDFs with simultaneous bands (ArviZ)
    import arviz as az

    fig, axes = plt.subplots(1, 3, figsize=(11, 3.2))
    pit_data = {}
    short = [s for s in SCENARIOS if s != "GYR"]
    for ax, step in zip(axes, (4, 14, 24)):
        for stage in ("raw", "calibrated", "recalibrated"):
            if not any(f"All/{s}/{stage}/d" in ev.figures["pit"] for s in short):
                continue  # no calibration among the models
            values = np.concatenate(
                [
                    ev.figures["pit"][f"All/{s}/{stage}/d"][:, step]
                    for s in short
                    if f"All/{s}/{stage}/d" in ev.figures["pit"]
                ]
            )
            # a PIT is uniform on [0, 1] under calibration: its ECDF is checked on 101 points, the band
            # simulated from that uniform (seeded, so that the report is reproducible)
            az.plot_ecdf(
                values,
                eval_points=np.linspace(0.0, 1.0, 101),
                cdf=lambda x: np.clip(x, 0, 1),
                difference=True,
                confidence_bands=stage == "recalibrated",
                rvs=lambda n, random_state=None: random_state.uniform(size=n),
                random_state=np.random.default_rng(0),
                ax=ax,
                plot_kwargs={"label": stage, "ls": {"raw": ":", "calibrated": "--"}.get(stage, "-")},
            )
            pit_data[f"step {step + 1} {stage}"] = np.histogram(values, bins=10, range=(0, 1))[0].tolist()
        ax.set_title(f"PIT of d at {0.2 * (step + 1):.1f} s")
        ax.legend(fontsize=7)
    fig.suptitle("PIT ECDF minus uniform, 95% simultaneous band (mdn_All, 5 s scenarios)")
    figs["pit"] = (
        "Probability integral transform of the distance (ArviZ ECDF difference plot)",
        _png(fig),
        {"histograms_10_bins": pit_data},
    )

    # pass/stop reliability, per scored split
    splits = evaluated_splits(ev)
    fig, axes = plt.subplots(1, len(splits), figsize=(4.5 * len(splits), 4.2), squeeze=False)
    rel_data = {}
    for ax, split in zip(axes[0], splits):
        ps = ev.passstop[ev.passstop.split == split]
        for (col, label), marker in zip(PASSSTOP_COLUMNS.items(), "xosd^"):
            ok = ps[col].notna().to_numpy()
            if not ok.any():  # Platt scaling refused: nothing recalibrated to show
                continue
            r = reliability(ps[col].to_numpy()[ok], ps["stop"].to_numpy()[ok])
            ax.plot(r[:, 0], r[:, 1], marker + "-", label=label, ms=4)
            rel_data[f"{split} / {label}"] = r.round(4).tolist()
        ax.plot([0, 1], [0, 1], "k--", lw=0.8)
        ax.set(
            xlabel="predicted P(stop)",
            ylabel="observed stop frequency",
            title=f"Pass/stop at yellow onset ({split}, {len(ps)} events)",
        )
        ax.legend(fontsize=7)
    figs["reliability"] = ("Reliability of P(stop) at yellow onset", _png(fig), {"bins_mean_pred_freq_count": rel_data})

    # examples (the paper's Fig. 6)
    for scenario, ex in ev.examples.items():
        fig, axes = plt.subplots(2, 1, figsize=(6, 5), sharex=True)
        t = ex["particles"].times
        q = {var: np.quantile(getattr(ex["particles"], var)[0], [0.05, 0.5, 0.95], axis=0) for var in ("d", "v")}
        ex_data = {
            "time_s": t.round(2).tolist(),
            "truth_d": ex["truth_d"].round(3).tolist(),
            "truth_v": ex["truth_v"].round(3).tolist(),
        }
        for ax, var in zip(axes, ("d", "v")):
            ax.fill_between(t, q[var][0], q[var][2], color="tab:blue", alpha=0.2, label="mdn_All 90%")
            ax.plot(t, ex["truth_d"] if var == "d" else ex["truth_v"], "k-", lw=2, label="truth")
            for name, fc in ex["forecasts"].items():
                y = getattr(fc, var)[0, 0]
                ax.plot(t, y, "--", lw=1.3, label=name)
                ex_data[f"{name}_{var}"] = y.round(3).tolist()
            ax.set_ylabel(f"{var}, {'m' if var == 'd' else 'm/s'}")
            ax.grid(alpha=0.3)
        axes[0].legend(fontsize=7)
        axes[1].set_xlabel("time after t0, s")
        fig.suptitle(f"A median {scenario} case (test split)")
        figs[f"example_{scenario}"] = (f"Forecasts of a median {scenario} window", _png(fig), ex_data)
    return figs


def render_report(ev: Evaluation, title: str = "tlprob evaluation") -> tuple[str, dict]:
    """The report of ``ev``: the self-contained HTML page and the JSON-ready data behind its figures and tables."""
    figs = build_figures(ev)
    tables = {
        "Position errors per scenario and model, m (the paper's Table II; best in bold). All, NoFV, NoTL, NoFVTL: the "
        "deterministic policies f_d; mdn_*: per-step median of the MDN's particles; CV, CA, IDM: baselines": ev.tables[
            "position"
        ],
        "Velocity errors per scenario and model, m/s (the paper's Table III; best in bold)": ev.tables["velocity"],
    }
    splits = evaluated_splits(ev)
    scores = {split: passstop_scores(ev.passstop, split) for split in splits}
    prob = ev.probabilistic.set_index(["model", "split", "scenario", "stage"]).drop(columns="windows")
    pooled = pooled_coverage(ev.coverage)
    parts = [
        f"<h1>{html.escape(title)}</h1>",
        "<p>Forecasts from causal histories (tracker on the measurements up to t0) of the embedded corpus's "
        "test split, "
        "scored against the noise-free truth. Scenario GYR: 15 s horizon; others 5 s.</p>",
        _table(ev.counts, "Evaluation windows per scenario, and how many are out of distribution", digits=0),
    ]
    if warning := ood_warning(ev):
        parts.append(f"<p class='ood-warning'><strong>{html.escape(warning.capitalize())}.</strong></p>")
    for caption, t in tables.items():
        parts.append(_table(t, caption, best_min=True))
    parts.append(
        _table(
            prob,
            "Probabilistic scores (mean over windows and steps; NLL by KDE, nats; CRPS and energy score in m or m/s)",
        )
    )
    fitted_on = "the calibration corpus's training split" if "calibration test" in splits else "the validation split"
    for split in splits:
        where = "test split" if split == "test" else "calibration corpus, test split"
        parts.append(
            _table(
                worst_coverage_deviation(ev.coverage, split=split),
                f"Largest deviation |coverage - nominal| over horizon steps, pooled over scenarios ({where}; "
                f"recalibration fitted on {fitted_on})",
            )
        )
        parts.append(_table(scores[split], f"Pass/stop at yellow onset ({where} events): Brier, ECE (10 bins), AUC"))
        counts = html.escape(format_passstop_counts(passstop_counts(ev.passstop, split))).replace("\n", "<br>")
        parts.append(f"<p class='passstop-counts'>{counts}</p>")
    parts.append(_table(pd.DataFrame([ev.idm_params]), "IDM baseline parameters fitted on the training split"))
    for name, (caption, b64, _) in figs.items():
        parts.append(
            f'<figure id="{name}"><img alt="{html.escape(caption)}" src="data:image/png;base64,{b64}">'
            f"<figcaption>{html.escape(caption)}</figcaption></figure>"
        )
    script = (
        "<script>window.addEventListener('load',()=>{const i=[...document.images];"
        "document.body.dataset.images=i.length;document.body.dataset.imagesOk=i.every(x=>x.complete&&x.naturalWidth>0);});</script>"
    )
    style = (
        "<style>body{font-family:sans-serif;max-width:1100px;margin:auto}table{border-collapse:collapse;font-size:12px}"
        "td,th{border:1px solid #ccc;padding:2px 6px;text-align:right}figure{margin:1.5em 0}img{max-width:100%}</style>"
    )
    head = f"<meta charset='utf-8'><title>{html.escape(title)}</title>{style}"
    page = f"<!DOCTYPE html><html><head>{head}</head><body>{''.join(parts)}{script}</body></html>"
    payload = {
        "config": ev.config.to_dict(),
        "counts": ev.counts.to_dict(),
        "tables": {k: json.loads(v.to_json(orient="split")) for k, v in ev.tables.items()},
        "probabilistic": json.loads(ev.probabilistic.to_json(orient="records")),
        "coverage_pooled": json.loads(pooled.to_json(orient="split")),
        "passstop": {split: json.loads(t.to_json(orient="index")) for split, t in scores.items()},
        "passstop_counts": {split: passstop_counts(ev.passstop, split) for split in splits},
        "idm_params": ev.idm_params,
        "figures": {k: {"caption": c, "data": d} for k, (c, _, d) in figs.items()},
    }
    return page, payload


def write_report(ev: Evaluation, out_dir: str | Path, title: str = "tlprob evaluation") -> Path:
    """Write ``report.html`` and ``report.json`` (:func:`render_report`) into ``out_dir``, each atomically (a
    temporary file beside it, then a rename); returns the HTML path."""
    page, payload = render_report(ev, title)
    out = Path(out_dir)
    text = json.dumps(payload, indent=1, default=float)
    atomic_write(out / "report.html", lambda tmp: Path(tmp).write_text(page, encoding="utf-8"))
    atomic_write(out / "report.json", lambda tmp: Path(tmp).write_text(text))
    return out / "report.html"
