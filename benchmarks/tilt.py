"""Where the z axis misses: upright and tilted instances, with the support plane and without it.

    python benchmarks/tilt.py ROOT --pred PRED [--pred-plane-off PRED_OFF] [--json OUT]

ROOT is a ClearPose-layout root, set or scene with ground truth; PRED the predictions.jsonl of
``transnet-infer predict`` (the default Estimator); PRED_OFF, optionally, the same frames
predicted with ``--upright-within 0`` (stage 2's own z). The table the objects stand on is not
in the ground truth, so its normal in each frame is taken as the true z that the most
instances share (within 2 degrees); an instance is upright when its true z is within 1 degree
of it, and its tilt is the angle between the two. Printed per category: the share upright, the
share of the upright and of the tilted (tilt under 30 degrees) whose z is within 10 degrees,
the tilted's median tilt and, with PRED_OFF, the median error of stage 2's own z on them; the
number lying (tilt over 60 degrees), how many of those have z within 10 degrees and, with
PRED_OFF, the median angle of stage 2's own z on them to the table's normal; then,
with PRED_OFF, the share of all instances whose z would be within 10 degrees if a z within TAU
degrees of the table's normal were stood upright, for a range of TAU (a z stood upright is
wrong by the instance's tilt).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

SHARED_DEG = 2.0
UPRIGHT_DEG = 1.0
TILTED_MAX_DEG = 30.0
LYING_MIN_DEG = 60.0
TAUS = (0, 5, 10, 15, 20, 25, 30, 40)


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle in degrees between two unit vectors."""
    return float(np.degrees(np.arccos(np.clip(float(a @ b), -1.0, 1.0))))


def table_normal(zs: np.ndarray) -> np.ndarray:
    """The unit vector among the rows of ``zs`` that most rows lie within SHARED_DEG of."""
    cos = np.clip(zs @ zs.T, -1.0, 1.0)
    return zs[int(np.argmax((cos > np.cos(np.radians(SHARED_DEG))).sum(axis=1)))]


def _predicted_z(path: Path) -> dict[tuple[str, int], np.ndarray]:
    from transnet_infer.evaluation.dataset import read_predictions

    return {(line["frame"], o["object_id"]): np.asarray(o["R"], dtype=np.float64)[:, 2]
            for line in read_predictions(path) for o in line.get("objects", [])}


def rows(root: Path, pred: Path, pred_off: Path | None) -> list[dict]:
    """One row per visible ground-truth instance with a prediction."""
    from transnet_infer.evaluation.dataset import ground_truth

    _, truth = ground_truth(root)
    z_pred = _predicted_z(pred)
    z_off = _predicted_z(pred_off) if pred_off else {}
    frames: dict[str, list[dict]] = {}
    for g in truth:
        frames.setdefault(g["frame"], []).append(g)
    out = []
    for frame, items in frames.items():
        zs = np.array([np.asarray(g["R"], dtype=np.float64)[:, 2] for g in items])
        n = table_normal(zs)
        for g, z in zip(items, zs, strict=True):
            key = (frame, g["object_id"])
            if key not in z_pred:
                continue
            out.append({"category": g["category"], "tilt": angle_deg(z, n), "z_err": angle_deg(z_pred[key], z),
                        "own_err": angle_deg(z_off[key], z) if key in z_off else None,
                        "own_to_table": angle_deg(z_off[key], n) if key in z_off else None})
    return out


def summary(items: list[dict]) -> dict:
    """The printed numbers of a set of rows."""
    tilt = np.array([r["tilt"] for r in items])
    err = np.array([r["z_err"] for r in items])
    up, tilted = tilt < UPRIGHT_DEG, (tilt >= UPRIGHT_DEG) & (tilt < TILTED_MAX_DEG)
    out = {"n": len(items), "upright": float(up.mean() * 100),
           "upright_z10": float((err[up] <= 10).mean() * 100) if up.any() else None,
           "tilted_z10": float((err[tilted] <= 10).mean() * 100) if tilted.any() else None,
           "tilted_tilt_median": float(np.median(tilt[tilted])) if tilted.any() else None}
    own = [r["own_err"] for r, t in zip(items, tilted, strict=True) if t and r["own_err"] is not None]
    out["tilted_own_err_median"] = float(np.median(own)) if own else None
    lying = tilt > LYING_MIN_DEG
    out["lying"] = int(lying.sum())
    out["lying_z10"] = int((err[lying] <= 10).sum())
    own_up = [r["own_to_table"] for r, ly in zip(items, lying, strict=True) if ly and r["own_to_table"] is not None]
    out["lying_own_to_table_median"] = float(np.median(own_up)) if own_up else None
    return out


def threshold_sweep(items: list[dict]) -> dict[int, float]:
    """Share (%) of instances with z within 10 degrees if stage 2's own z were stood upright
    within TAU degrees of the table's normal (rows with ``own_err`` only)."""
    usable = [r for r in items if r["own_err"] is not None]
    return {tau: float(np.mean([(r["tilt"] if r["own_to_table"] < tau else r["own_err"]) <= 10 for r in usable]) * 100)
            for tau in TAUS}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("root", type=Path)
    parser.add_argument("--pred", type=Path, required=True)
    parser.add_argument("--pred-plane-off", type=Path)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    items = rows(args.root, args.pred, args.pred_plane_off)
    categories = sorted({r["category"] for r in items})
    report = {c: summary([r for r in items if r["category"] == c]) for c in categories}
    report["all"] = summary(items)
    print(f"{'category':10s} {'n':>4s} {'upright %':>9s} {'upright z<=10':>13s} {'tilted z<=10':>12s} "
          f"{'tilt median':>11s} {'own z err (tilted)':>18s} {'lying':>5s} {'lying z<=10':>11s} "
          f"{'own z to table (lying)':>22s}")

    def f(v):
        return "-" if v is None else f"{v:.1f}"

    for c, s in report.items():
        print(f"{c:10s} {s['n']:4d} {s['upright']:9.1f} {f(s['upright_z10']):>13s} {f(s['tilted_z10']):>12s} "
              f"{f(s['tilted_tilt_median']):>11s} {f(s['tilted_own_err_median']):>18s} {s['lying']:5d} "
              f"{s['lying_z10']:11d} {f(s['lying_own_to_table_median']):>22s}")
    if args.pred_plane_off:
        sweep = threshold_sweep(items)
        report["sweep"] = sweep
        print("stood upright within TAU degrees -> z within 10 degrees: "
              + ", ".join(f"{tau}: {v:.1f} %" for tau, v in sweep.items()))
    if args.json:
        args.json.write_text(json.dumps(report, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
