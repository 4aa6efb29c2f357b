"""Plots of a trade-off study (:mod:`newton_vbd.apps.tradeoff`): metric against iterations and against
wall time, log–log, one line per configuration (the form of the paper's Fig. 17)."""

from __future__ import annotations

import io
import math

import matplotlib

matplotlib.use("Agg")  # headless: files only
import matplotlib.pyplot as plt  # noqa: E402

from .files import series, write_atomic  # noqa: E402

METRICS = (
    ("relative_loss", "relative loss (G − G*)/(G₀ − G*)"),
    ("relative_residual", "relative residual ‖∇G‖/‖∇G₀‖"),
    ("error", "position error ‖x − x*‖_M / ‖x₀ − x*‖_M"),
)
"""Plotted metrics: the float64 objective's (solvers that minimize our G), then the headline error."""

SOLVER_COLORS = {"newton_vbd": "tab:blue", "newton.vbd": "tab:orange", "newton.xpbd": "tab:green"}


def _positive(value) -> bool:
    return isinstance(value, float) and math.isfinite(value) and value > 0.0


def _unconverged(row: dict) -> bool:
    """An error measured against an own result that did not converge (not plotted)."""
    return "not converged" in str(row.get("error_basis", ""))


def plot_tradeoff(rows: list[dict], path: str, title: str = "") -> None:
    """Write the PNG of ``rows`` to ``path`` (atomically): a row of panels per metric that has
    data, against iterations (left) and ms per step (right). Dashed lines: error measured
    against the solver's own converged result, not the float64 reference; a solver without a
    converged result has no error line."""
    groups = series(rows)
    metrics = [(key, label) for key, label in METRICS if any(_positive(r.get(key)) for r in rows)]
    metrics = metrics or [METRICS[-1]]
    fig, axes = plt.subplots(len(metrics), 2, figsize=(13, 3.6 * len(metrics) + 0.8), squeeze=False)
    ours = [key for key in groups if key[0] == "newton_vbd"]
    markers = "osD^vP*Xh<>"
    for (solver, settings), group in groups.items():
        style = "-" if group[0].get("energy") == "reference" else "--"
        marker = markers[ours.index((solver, settings)) % len(markers)] if solver == "newton_vbd" else "o"
        for (key, _), (ax_it, ax_ms) in zip(metrics, axes):
            points = [
                (r["iterations"] * r["substeps"], r.get("ms_per_step"), r[key])
                for r in group
                if _positive(r.get(key)) and not (key == "error" and _unconverged(r))
            ]
            if not points:
                continue
            its, ms, values = zip(*points)
            kwargs = dict(
                linestyle=style,
                marker=marker,
                markersize=4,
                color=SOLVER_COLORS.get(solver),
                label=f"{solver} {settings}",
                alpha=0.9 if solver != "newton_vbd" else 0.75,
            )
            if solver == "newton_vbd":
                kwargs["color"] = plt.cm.Blues(0.45 + 0.55 * (ours.index((solver, settings)) + 1) / (len(ours) + 1))
            ax_it.plot(its, values, **kwargs)
            ax_ms.plot(ms, values, **kwargs)
    for (key, label), (ax_it, ax_ms) in zip(metrics, axes):
        for ax, xlabel in ((ax_it, "iterations per step (× substeps)"), (ax_ms, "ms per step")):
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_xlabel(xlabel)
            ax.set_ylabel(label)
            ax.grid(True, which="both", alpha=0.3)
    handles, labels = axes[-1][0].get_legend_handles_labels()
    if not handles:
        handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=3, fontsize=7, frameon=False)
    missing = [f"{solver} {settings}" for (solver, settings), group in groups.items() if all(map(_unconverged, group))]
    note = f"\nno converged result, no error line: {'; '.join(missing)}" if missing else ""
    fig.suptitle(
        (title + "\n" if title else "") + "solid: vs float64 reference; dashed: vs the solver's own "
        "converged result" + note,
        fontsize=9,
    )
    fig.tight_layout(rect=(0, 0.04 + 0.012 * math.ceil(len(groups) / 3), 1, 1))
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110)
    plt.close(fig)
    write_atomic(path, buffer.getvalue())


def tolerance_plot(path: str, title: str, rows: list[dict]) -> None:
    """Worst step error against trajectory wall time, one curve per mode (fixed counts in order of
    count, tolerances from loose to tight), each point labelled with its count or tolerance and
    its total sweeps; ``rows`` as in the CSV of :mod:`newton_vbd.apps.tolerance`."""
    fig, ax = plt.subplots(figsize=(7, 4.6))
    for kind, color, marker in (("fixed", "tab:orange", "s"), ("tolerance", "tab:blue", "o")):
        group = [r for r in rows if r["mode"] == kind and _positive(float(r["worst_error_m"]))]
        if kind == "fixed":
            group.sort(key=lambda r: int(r["iterations"]))
        else:
            group.sort(key=lambda r: -float(r["tolerance"]))
        if not group:
            continue
        seconds = [float(r["seconds"]) for r in group]
        errors = [float(r["worst_error_m"]) for r in group]
        ax.plot(seconds, errors, marker=marker, color=color, label=kind)
        for r, x, y in zip(group, seconds, errors):
            text = f"{r['iterations']} it" if kind == "fixed" else f"tol {r['tolerance']}"
            ax.annotate(
                f"{text}\n{r['total_iterations']} sw", (x, y), fontsize=6, xytext=(3, 3), textcoords="offset points"
            )
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("trajectory wall time [s]")
    ax.set_ylabel("worst step position error vs float64 [m]")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110)
    plt.close(fig)
    write_atomic(path, buffer.getvalue())


def _axis_label(value) -> str:
    if value is None:
        return "none"
    return f"{value:g}" if isinstance(value, float) else str(value)


def _finite_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def sweep_plots(rows: list[dict], axes: list[str], metrics, out_dir, title: str = "") -> list:
    """One PNG per metric (``<out_dir>/<metric>.png``, atomically): a panel per axis of the sweep,
    the metric against the axis value, one line per combination of the other axes' values. Rows of
    status ``ok`` or ``not_finite`` with a finite value are plotted; a metric with one value for
    all of them is not. Returns the paths written."""
    from pathlib import Path

    out_dir = Path(out_dir)
    measured = [r for r in rows if r.get("status") in ("ok", "not_finite")]
    axes = list(axes) or ["run"]
    written = []
    for metric in metrics:
        points = [r for r in measured if _finite_number(r.get(metric))]
        if len({r[metric] for r in points}) < 2:
            continue  # nothing to see: no value, or the same for every run
        fig, panels = plt.subplots(1, len(axes), figsize=(4.2 * len(axes) + 0.6, 3.6), squeeze=False)
        for axis, ax in zip(axes, panels[0]):
            values = sorted({json_key(r.get(axis)) for r in points})
            numeric = all(_finite_number(r.get(axis)) for r in points)
            others = [a for a in axes if a != axis]
            groups: dict[str, list[dict]] = {}
            for r in points:
                label = ", ".join(f"{_short(a)}={_axis_label(r.get(a))}" for a in others)
                groups.setdefault(label, []).append(r)
            for label, group in groups.items():
                if numeric:
                    group.sort(key=lambda r: r[axis])
                    xs = [r[axis] for r in group]
                else:
                    group.sort(key=lambda r: values.index(json_key(r.get(axis))))
                    xs = [values.index(json_key(r.get(axis))) for r in group]
                ax.plot(xs, [r[metric] for r in group], marker="o", markersize=4, label=label or None)
            if numeric:
                xs = [r[axis] for r in points]
                if min(xs) > 0 and max(xs) >= 10 * min(xs):
                    ax.set_xscale("log")
            else:
                ax.set_xticks(range(len(values)))
                ax.set_xticklabels([_axis_label(json_value(v)) for v in values], fontsize=7)
            ys = [r[metric] for r in points]
            if min(ys) > 0 and max(ys) >= 100 * min(ys):
                ax.set_yscale("log")
            ax.set_xlabel(_short(axis))
            ax.set_ylabel(metric)
            ax.grid(True, which="both", alpha=0.3)
            if 1 < len(groups) <= 8:
                ax.legend(fontsize=6)
        fig.suptitle(f"{title}: {metric}" if title else metric, fontsize=9)
        fig.tight_layout()
        buffer = io.BytesIO()
        fig.savefig(buffer, format="png", dpi=90)
        plt.close(fig)
        path = out_dir / f"{metric}.png"
        write_atomic(path, buffer.getvalue())
        written.append(path)
    return written


def _short(axis: str) -> str:
    """A USD attribute axis by its prim's name and attribute (``Beam.physics:youngsModulus``)."""
    return axis.rsplit("/", 1)[-1] if axis.startswith("/") else axis


def json_key(value) -> str:
    import json

    return json.dumps(value, sort_keys=True)


def json_value(text: str):
    import json

    return json.loads(text)


def plot_optimization(
    rows: list[dict], params: list[str], path, truth=None, ylabel="parameter", log_params=False, title=""
):
    """Write the PNG of an optimization history to ``path`` (atomically): the loss against the
    iteration (left, log scale) and each of ``params`` against it (right), a dashed line at its
    value in ``truth`` where given. ``rows``: one dict per iteration (0 = the start) with
    ``iteration``, ``loss`` and the ``params`` keys."""
    truth = truth or {}
    its = [r["iteration"] for r in rows]
    fig, (ax_loss, ax_p) = plt.subplots(1, 2, figsize=(10, 3.6))
    ax_loss.semilogy(its, [max(r["loss"], 1e-30) for r in rows], marker="o", markersize=3, color="k")
    ax_loss.set_xlabel("iteration")
    ax_loss.set_ylabel("loss")
    for i, key in enumerate(params):
        color = f"C{i}"
        ax_p.plot(its, [r[key] for r in rows], marker="o", markersize=3, color=color, label=key)
        if key in truth:
            ax_p.axhline(truth[key], color=color, linestyle="--", linewidth=1)
    if log_params:
        ax_p.set_yscale("log")
    ax_p.set_xlabel("iteration")
    ax_p.set_ylabel(ylabel)
    ax_p.legend(fontsize=8)
    for ax in (ax_loss, ax_p):
        ax.grid(True, which="both", alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=90)
    plt.close(fig)
    write_atomic(path, buffer.getvalue())
