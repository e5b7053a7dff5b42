"""The study report of ``kneetrack batch``: one HTML file with embedded PNG plots (matplotlib, Agg).

For each (activity, condition, method): the six joint coordinates over normalised time
(0-100 % of each trial), one curve per subject, the mean over that subject's trials +- one SD
(each trial resampled to 101 points, linear interpolation between its tracked instants). Then a
summary table per (subject, activity, condition, method) and the status of every task.
"""
from __future__ import annotations

import base64
import html
import io
from pathlib import Path

import numpy as np

from core.io.atomic import atomic_write_text
from core.runs.study import KINEMATICS_DOFS

__all__ = ["write_study_report", "normalised_curves", "N_POINTS"]

#: Samples of normalised time, 0..100 %.
N_POINTS = 101


def _groups(table: dict, keys) -> dict:
    out: dict = {}
    for i in range(len(table["task_id"])):
        out.setdefault(tuple(table[k][i] for k in keys), []).append(i)
    return out


def normalised_curves(table: dict, rows: list[int], dof: str) -> np.ndarray | None:
    """The rows' values of ``dof`` resampled on :data:`N_POINTS` of normalised time -> (N_POINTS,), or None
    where fewer than two instants are finite."""
    t = np.asarray([table["time_norm"][i] for i in rows], float)
    v = np.asarray([table[dof][i] for i in rows], float)
    ok = np.isfinite(t) & np.isfinite(v)
    if ok.sum() < 2:
        return None
    grid = np.linspace(0.0, 1.0, N_POINTS)
    order = np.argsort(t[ok])
    return np.interp(grid, t[ok][order], v[ok][order], left=np.nan, right=np.nan)


def _subject_curves(table: dict, rows: list[int]) -> dict:
    """subject -> dof -> (n_trials, N_POINTS) for the rows of one (activity, condition, method)."""
    sub = {k: [table[k][i] for i in rows] for k in table}
    out: dict = {}
    for (subject, task), idx in _groups(sub, ("subject", "task_id")).items():
        for d in KINEMATICS_DOFS:
            c = normalised_curves(sub, idx, d)
            if c is not None:
                out.setdefault(subject, {}).setdefault(d, []).append(c)
    return {s: {d: np.array(v) for d, v in by.items()} for s, by in out.items()}


def _figure(curves: dict, title: str) -> str:
    import matplotlib
    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure
    fig = Figure(figsize=(11, 6.2), dpi=90)
    axes = fig.subplots(2, 3).ravel()
    x = np.linspace(0, 100, N_POINTS)
    colours = [f"C{k % 10}" for k in range(len(curves))]
    for ax, d in zip(axes, KINEMATICS_DOFS):
        for col, (subject, by) in zip(colours, sorted(curves.items())):
            if d not in by:
                continue
            a = by[d]
            m = np.nanmean(a, axis=0)
            s = np.nanstd(a, axis=0, ddof=1) if len(a) > 1 else np.zeros_like(m)
            ax.plot(x, m, color=col, label=f"{subject} (n={len(a)})")
            ax.fill_between(x, m - s, m + s, color=col, alpha=0.2, linewidth=0)
        ax.set_title(d, fontsize=10)
        ax.set_xlabel("% of trial")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _table_html(head: list[str], rows: list[list]) -> str:
    h = "".join(f"<th>{html.escape(str(c))}</th>" for c in head)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><tr>{h}</tr>{body}</table>"


def _fmt(x: float, nd: int = 2) -> str:
    return "-" if not np.isfinite(x) else f"{x:.{nd}f}"


def write_study_report(out_dir, name: str, table: dict | None, statuses) -> Path:
    """Write ``OUT_DIR/study_report.html``; its path."""
    out_dir = Path(out_dir)
    parts = [f"<h1>Study {html.escape(name)}</h1>"]
    if table and table["task_id"]:
        for (activity, condition, method), rows in sorted(_groups(table, ("activity", "condition", "method")).items()):
            curves = _subject_curves(table, rows)
            title = f"{activity}" + (f" / {condition}" if condition else "") + f" - method {method}"
            parts.append(f"<h2>{html.escape(title)}</h2>")
            if curves:
                parts.append(f'<img alt="{html.escape(title)}" src="data:image/png;base64,{_figure(curves, title)}">')
            else:
                parts.append("<p>No kinematics (femur and tibia were not both tracked).</p>")
        summ = []
        for (subject, activity, condition, method), rows in sorted(
                _groups(table, ("subject", "activity", "condition", "method")).items()):
            n_trials = len({table["task_id"][i] for i in rows})
            row = [subject, activity, condition, method, n_trials]
            for d in KINEMATICS_DOFS:
                v = np.asarray([table[d][i] for i in rows], float)
                row.append(f"{_fmt(np.nanmean(v)) if np.isfinite(v).any() else '-'} "
                           f"[{_fmt(np.nanmin(v)) if np.isfinite(v).any() else '-'}, "
                           f"{_fmt(np.nanmax(v)) if np.isfinite(v).any() else '-'}]")
            row.append(int(np.sum([table["suspect"][i] for i in rows])))
            summ.append(row)
        parts.append("<h2>Summary: mean [min, max] over all instants</h2>")
        parts.append(_table_html(["subject", "activity", "condition", "method", "trials", *KINEMATICS_DOFS,
                                  "suspect instants"], summ))
    parts.append("<h2>Tasks</h2>")
    parts.append(_table_html(["task", "status", "seconds", "worker", "error"],
                             [[s.task_id, s.status, f"{s.wall_s:.1f}", s.worker or "", s.error or ""]
                              for s in statuses]))
    style = ("body{font-family:sans-serif;margin:1.5em}table{border-collapse:collapse;font-size:12px}"
             "td,th{border:1px solid #bbb;padding:2px 6px}img{max-width:100%}")
    doc = (f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{html.escape(name)}</title>"
           f"<style>{style}</style></head><body>{''.join(parts)}</body></html>\n")
    p = out_dir / "study_report.html"
    atomic_write_text(p, doc, overwrite=True)
    return p
