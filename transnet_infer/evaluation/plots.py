"""Accuracy-vs-threshold plots of a pose report (matplotlib, the ``plots`` extra, imported when called)."""

from __future__ import annotations

from pathlib import Path

from ..errors import MissingDependencyError

CURVES = (  # (curve key in the report, threshold array name, x label, file name)
    ("rotation", "rotation_deg", "rotation error threshold (degrees)", "accuracy_rotation.png"),
    ("translation", "translation_cm", "translation error threshold (cm)", "accuracy_translation.png"),
    ("iou", "iou", "3D IoU threshold (exact)", "accuracy_iou.png"),
    ("iou_nocs", "iou", "3D IoU threshold (NOCS-compatible)", "accuracy_iou_nocs.png"),
)


def write_plots(report, folder: Path) -> list[Path]:
    """Accuracy-vs-threshold curves, per category and mean, one PNG per error kind."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:
        raise MissingDependencyError("matplotlib", "plots", "eval --plots") from exc
    folder.mkdir(parents=True, exist_ok=True)
    curves = report.curves
    written = []
    for key, thresholds, xlabel, name in CURVES:
        x = getattr(curves, thresholds)
        fig, ax = plt.subplots(figsize=(5, 3.6), dpi=120)
        for category, values in curves.per_category.items():
            ax.plot(x, 100 * values[key], label=category, linewidth=1)
        ax.plot(x, 100 * curves.mean[key], label="mean", color="black", linewidth=2)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("instances within threshold (%)")
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        fig.tight_layout()
        path = folder / name
        fig.savefig(path)
        plt.close(fig)
        written.append(path)
    return written
