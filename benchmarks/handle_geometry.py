"""Can geometry find the handle of tableware? Against the Estimator's x axis, on a dataset with ground truth.

    python benchmarks/handle_geometry.py ROOT [--models DIR] [--inputs estimated|ground_truth]
        [--tolerance 0.004] [--threads 2] [--json OUT]

For every visible tableware instance of ROOT (a ClearPose-layout root, set or scene) the
Estimator runs as ``predict`` does (with ``--inputs ground_truth``, on the true depth and
normals, as in Table 6's GT/GT). The instance's patch pixels inside its mask are back-projected
with the depth stage 2 saw (stage 1's completed depth, or the true depth) and projected onto the
plane perpendicular to the estimate's z (the support plane's normal where one was found). A
circle fitted by RANSAC to that projection stands for the body (a body of revolution); points
outside it by more than ``MARGIN_M`` are the handle, and its direction from the circle's centre
is a candidate x axis. Printed: the azimuth error about the estimated z of the Estimator's x
(stage 2's, or the handle graph's where the model folder has one: docs/SPEC.md §2.8) and of the
handle's direction, against the true x; and, with estimated inputs, how far stage 1's
points lie from the true ones along the view and across it (each instance's mean offset removed).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

CATEGORY = "tableware"
# Body radii a tableware mesh may have (export/synth/shapes.py draws about 0.03-0.056 m), with room.
MIN_RADIUS_M, MAX_RADIUS_M = 0.015, 0.09
MARGIN_M = 0.006
MIN_HANDLE_SHARE = 0.03
ITERATIONS = 300


def plane_axes(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors that complete unit ``z`` to a right-handed orthonormal frame."""
    a = np.cross(z, [1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    return a, np.cross(z, a)


def circle_through(p: np.ndarray) -> tuple[np.ndarray, float] | None:
    """Centre and radius of the circle through three 2-D points; None when they are collinear."""
    (x1, y1), (x2, y2), (x3, y3) = p
    d = 2.0 * (x1 * (y2 - y3) + x2 * (y3 - y1) + x3 * (y1 - y2))
    if abs(d) < 1e-12:
        return None
    s1, s2, s3 = x1 * x1 + y1 * y1, x2 * x2 + y2 * y2, x3 * x3 + y3 * y3
    c = np.array([s1 * (y2 - y3) + s2 * (y3 - y1) + s3 * (y1 - y2),
                  s1 * (x3 - x2) + s2 * (x1 - x3) + s3 * (x2 - x1)]) / d
    return c, float(np.hypot(x1 - c[0], y1 - c[1]))


def handle_azimuth(q: np.ndarray, tolerance: float, seed: int = 0) -> float | None:
    """Azimuth (radians, in q's frame) of the points outside the body circle, seen from its centre.

    The body is the circle (radius in [MIN_RADIUS_M, MAX_RADIUS_M]) that most points lie on
    within ``tolerance``, penalised for leaving more than a quarter of the points outside it.
    None when no circle qualifies or fewer than MIN_HANDLE_SHARE of the points lie outside.
    """
    rng = np.random.default_rng(seed)
    best = None
    for _ in range(ITERATIONS):
        fit = circle_through(q[rng.choice(len(q), 3, replace=False)])
        if fit is None or not MIN_RADIUS_M < fit[1] < MAX_RADIUS_M:
            continue
        d = np.linalg.norm(q - fit[0], axis=1)
        score = np.sum(np.abs(d - fit[1]) < tolerance) - 2 * max(np.sum(d > fit[1] + MARGIN_M) - len(q) / 4, 0)
        if best is None or score > best[0]:
            best = (score, *fit)
    if best is None:
        return None
    centre, radius = best[1], best[2]
    outside = q[np.linalg.norm(q - centre, axis=1) > radius + MARGIN_M] - centre
    if len(outside) < MIN_HANDLE_SHARE * len(q):
        return None
    v = (outside / np.linalg.norm(outside, axis=1, keepdims=True)).mean(axis=0)
    return float(np.arctan2(v[1], v[0]))


def azimuth(x: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    return float(np.arctan2(x @ b, x @ a))


def angle_between(p: float, q: float) -> float:
    """|p - q| in degrees, wrapped to [0, 180]."""
    return float(np.degrees(abs((p - q + np.pi) % (2 * np.pi) - np.pi)))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("root", type=Path)
    p.add_argument("--models", type=Path, help="model folder (default: the shipped models)")
    p.add_argument("--inputs", choices=("estimated", "ground_truth"), default="estimated")
    p.add_argument("--tolerance", type=float, default=0.004, help="circle inlier distance, metres")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--json", type=Path)
    args = p.parse_args(argv)

    import cv2

    from transnet_infer import Estimator
    from transnet_infer.io import ClearPoseDataset
    from transnet_infer.pipeline.camera import backproject
    from transnet_infer.pipeline.crop import crop_patch

    truth = args.inputs == "ground_truth"
    est = Estimator(args.models, threads=args.threads, seed=0)
    ds = ClearPoseDataset(args.root, load_true=True)
    rows, along, across = [], [], []
    for ref in ds.refs():
        f = ds.load(ref)
        visible = set(np.unique(f.label).tolist())
        # Each instance is estimated on its own (its crop, its points, its seed): the others are not run.
        cats = {i.object_id: i.category for i in f.instances if i.object_id in visible and i.category == CATEGORY}
        if not cats:
            continue
        given = dict(completed_depth=f.depth_true, normals=f.normals) if truth else {}
        estimates = {e.object_id: e for e in est.estimate(f.rgb, f.depth, f.K, f.label, cats, **given).instances}
        patches, _ = est.stage1(f.rgb, f.depth, f.label, cats)
        gt = {i.object_id: i for i in f.instances}
        for patch in patches:
            if patch.object_id not in estimates:
                continue
            u, v = patch.box.patch_pixel_centres()
            true_depth = crop_patch(f.depth_true, patch.box, cv2.INTER_NEAREST)
            inside = patch.mask & (true_depth > 0) & (patch.completed_depth > 0)
            if inside.sum() < 20:
                continue
            p_true = backproject(f.K, u[inside], v[inside], true_depth[inside])
            p_used = p_true if truth else backproject(f.K, u[inside], v[inside], patch.completed_depth[inside])
            e = estimates[patch.object_id]
            z = np.asarray(e.R)[:, 2]
            a, b = plane_axes(z)
            pts = p_used - p_used.mean(axis=0)
            handle = handle_azimuth(np.stack([pts @ a, pts @ b], axis=1), args.tolerance)
            x_true = azimuth(np.asarray(gt[patch.object_id].R)[:, 0], a, b)
            rows.append({
                "frame": f.key, "object_id": patch.object_id,
                "network": angle_between(azimuth(np.asarray(e.R)[:, 0], a, b), x_true),
                "handle": None if handle is None else angle_between(handle, x_true),
            })
            if not truth:
                view = np.asarray(e.t) / np.linalg.norm(e.t)
                d = p_used - p_true
                d -= d.mean(axis=0)
                along.append(float(np.abs(d @ view).mean()))
                across.append(float(np.linalg.norm(d - np.outer(d @ view, view), axis=1).mean()))
    if not rows:
        raise SystemExit(f"error: {args.root}: no visible {CATEGORY} instance")
    net = np.array([r["network"] for r in rows])
    found = np.array([r["handle"] for r in rows if r["handle"] is not None])
    summary = {
        "root": str(args.root), "inputs": args.inputs, "instances": len(rows),
        "network_median_deg": float(np.median(net)), "network_within_10": float(100 * np.mean(net <= 10)),
        "handle_found": float(100 * len(found) / len(rows)),
        "handle_median_deg": float(np.median(found)) if len(found) else None,
        "handle_within_10": float(100 * np.sum(found <= 10) / len(rows)),
    }
    if along:
        summary["point_error_along_view_m"] = float(np.mean(along))
        summary["point_error_across_view_m"] = float(np.mean(across))
    print(f"{CATEGORY} x azimuth about the estimated z, {len(rows)} instances of {args.root} ({args.inputs} inputs)")
    print("| x from | found | median error | within 10 deg (of all) |")
    print("|---|---:|---:|---:|")
    source = "handle graph" if est.manifest.handle is not None else "stage 2"
    print(f"| Estimator ({source}) | 100% | {summary['network_median_deg']:.1f} deg | "
          f"{summary['network_within_10']:.1f}% |")
    med = "-" if summary["handle_median_deg"] is None else f"{summary['handle_median_deg']:.1f} deg"
    print(f"| handle geometry | {summary['handle_found']:.0f}% | {med} | {summary['handle_within_10']:.1f}% |")
    if along:
        print(f"stage 1's points against the true ones (mean offset removed): "
              f"{1000 * summary['point_error_along_view_m']:.1f} mm along the view, "
              f"{1000 * summary['point_error_across_view_m']:.1f} mm across it")
    if args.json:
        args.json.write_text(json.dumps({"summary": summary, "instances": rows}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
