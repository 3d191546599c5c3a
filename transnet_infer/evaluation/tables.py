"""Markdown tables of pose reports and pixel metrics."""

from __future__ import annotations

from collections.abc import Iterable, Mapping

from ..errors import InputError
from .pixels import DepthMetrics, NormalMetrics
from .report import METRIC_KEYS, PoseReport


def markdown_table(header: list[str], rows: list[list[str]]) -> str:
    """A Markdown table, the first column left-aligned and the others right-aligned."""
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]

    def line(cells: list[str]) -> str:
        return "| " + " | ".join(c.ljust(w) if i == 0 else c.rjust(w)
                                 for i, (c, w) in enumerate(zip(cells, widths, strict=True))) + " |"

    sep = "|" + "|".join(("-" * (w + 2)) if i == 0 else ("-" * (w + 1) + ":") for i, w in enumerate(widths)) + "|"
    return "\n".join([line(header), sep, *(line(r) for r in rows)])


def format_pose_report(report: PoseReport, keys: Iterable[str] = METRIC_KEYS, digits: int = 1) -> str:
    """Markdown table: one row per category and a mean row, one column per metric (percent)."""
    keys = list(keys)
    unknown = [k for k in keys if k not in METRIC_KEYS]
    if unknown:
        raise InputError("keys", f"unknown metric(s) {unknown}; known: {list(METRIC_KEYS)}")
    header = ["category", "n", "matched", *keys]
    rows = [
        [c, str(report.counts[c]), str(report.matched[c]), *(f"{d[k]:.{digits}f}" for k in keys)]
        for c, d in report.per_category.items()
    ]
    rows.append(["mean", str(sum(report.counts.values())), str(sum(report.matched.values())),
                 *(f"{report.mean[k]:.{digits}f}" for k in keys)])
    return markdown_table(header, rows)


def format_pixel_metrics(
    depth: DepthMetrics | Mapping[str, DepthMetrics] | None = None,
    normals: NormalMetrics | Mapping[str, NormalMetrics] | None = None,
) -> str:
    """Markdown tables of the depth and/or normal metrics (whichever is given).

    Each argument is one result (an unlabelled row) or a mapping ``{row label: result}``.
    """
    def rows(given):
        return given.items() if isinstance(given, Mapping) else [("", given)]

    parts = []
    if depth is not None:
        parts.append(markdown_table(
            ["depth", "pixels", "RMSE (m)", "REL", "MAE (m)", "d1.05 %", "d1.10 %", "d1.25 %"],
            [[label, str(d.n_pixels), f"{d.rmse_m:.4f}", f"{d.rel:.4f}", f"{d.mae_m:.4f}",
              f"{d.delta_105:.2f}", f"{d.delta_110:.2f}", f"{d.delta_125:.2f}"] for label, d in rows(depth)],
        ))
    if normals is not None:
        parts.append(markdown_table(
            ["normals", "pixels", "RMSE (rad)", "MAE (rad)", "<11.25 %", "<22.5 %", "<30 %"],
            [[label, str(n.n_pixels), f"{n.rmse_rad:.4f}", f"{n.mae_rad:.4f}",
              f"{n.under_11_25:.2f}", f"{n.under_22_5:.2f}", f"{n.under_30:.2f}"] for label, n in rows(normals)],
        ))
    if not parts:
        raise InputError("depth/normals", "give at least one of them")
    return "\n\n".join(parts)
