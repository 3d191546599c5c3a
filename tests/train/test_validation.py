"""The validation split (export/train/validation.py) and the stage-2 checkpoint chosen on it:
which shapes are held out, the scores against rotations of known error, the choice of the best
checkpoint and its exact resume, and the recipe's plumbing."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

torch = pytest.importorskip("torch", reason="needs the 'export' extra: pip install '.[export]'")

from export.train import stage2 as s2  # noqa: E402
from export.train.__main__ import _parser  # noqa: E402
from export.train.loop import Budget, read_log  # noqa: E402
from export.train.recipe import RecipeConfig, _stage2_settings  # noqa: E402
from export.train.validation import choose_val_objects, pose_scores, validate  # noqa: E402
from transnet_infer.categories import BY_NAME, CATEGORIES  # noqa: E402
from transnet_infer.errors import InputError, ModelError  # noqa: E402

TINY_STAGE2 = {"dim": 16, "blocks": 1, "heads": 2, "ffn_mult": 2, "global_dim": 16, "decoder_dim": 16}


def _rotvec(axis, angle) -> np.ndarray:
    """Rodrigues' formula, float64."""
    a = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k


def _shapes(per_category: int) -> dict[int, str]:
    return {100 * c.id + k: c.name for c in CATEGORIES for k in range(per_category)}


# ---------------------------------------------------------------- which shapes


@settings(max_examples=30, deadline=None)
@given(st.integers(2, 12), st.integers(0, 1), st.randoms(use_true_random=False))
def test_val_objects_are_k_shapes_of_every_category_whatever_the_order(n, k_less, rnd):
    shapes = _shapes(n)
    k = n - 1 - k_less if n - 1 - k_less >= 0 else 0
    chosen = choose_val_objects(shapes, k)
    for c in CATEGORIES:
        assert sum(1 for i in chosen if shapes[i] == c.name) == k
    items = list(shapes.items())
    rnd.shuffle(items)
    assert choose_val_objects(dict(items), k) == chosen  # a function of the set, not of its order
    # Holding out one more keeps the ones already held out: a bigger split extends a smaller one.
    assert choose_val_objects(shapes, max(0, k - 1)) <= chosen


def test_val_objects_refuse_a_split_that_leaves_no_training_shape():
    assert choose_val_objects(_shapes(3), 0) == frozenset()
    with pytest.raises(InputError, match="val_objects.*3 of the 3 bottle shapes"):
        choose_val_objects(_shapes(3), 3)
    for bad in (-1, True, 1.5):
        with pytest.raises(InputError, match="val_objects"):
            choose_val_objects(_shapes(3), bad)


# ---------------------------------------------------------------- scores


def test_pose_scores_count_rotations_and_translations_of_known_error():
    rng = np.random.default_rng(0)
    names = ["tableware", "container", "bottle"]  # none, two_fold, axial
    R_true, R_pred, t_true, t_pred, ids, want = [], [], [], [], [], {n: [] for n in names}
    angles = [2.0, 9.9, 10.1, 30.0, 120.0]
    shifts = [0.0, 0.049, 0.051]
    for name in names:
        for angle in angles:
            for shift in shifts:
                R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
                R *= np.sign(np.linalg.det(R))
                axis = rng.normal(size=3)
                sym = BY_NAME[name].symmetry
                if sym == "axial":  # turn z by exactly `angle`: an axis perpendicular to z
                    axis = np.cross(R[:, 2], axis)
                    P = _rotvec(axis, math.radians(angle)) @ R @ _rotvec([0, 0, 1], rng.uniform(0, 6))
                elif sym == "two_fold":  # the same error about the flipped box
                    P = _rotvec(axis, math.radians(angle)) @ R @ _rotvec([0, 0, 1], math.pi)
                else:
                    P = _rotvec(axis, math.radians(angle)) @ R
                d = rng.normal(size=3)
                t = rng.normal(size=3)
                R_true.append(R)
                R_pred.append(P)
                t_true.append(t)
                t_pred.append(t + shift * d / np.linalg.norm(d))
                ids.append(BY_NAME[name].id)
                want[name].append((angle <= 10 and shift <= 0.05, angle <= 10))
    v = pose_scores(np.array(R_true), np.array(t_true), np.array(R_pred), np.array(t_pred), ids)
    for name in names:
        a = np.array(want[name], float)
        got = v.per_category[name]
        assert got["n"] == len(angles) * len(shifts)
        assert got["10deg5cm"] == pytest.approx(100 * a[:, 0].mean())
        assert got["10deg"] == pytest.approx(100 * a[:, 1].mean())
    assert v.per_category["bottle"]["z_median"] == pytest.approx(10.1, abs=1e-6)  # z turned by the angle
    assert v.per_category["bottle"]["x_median"] is None
    json.dumps(v.to_dict(), allow_nan=False)  # it goes into val.jsonl and the manifest: strict JSON
    assert v.score == pytest.approx(np.mean([v.per_category[n]["10deg5cm"] for n in names]))
    with pytest.raises(InputError, match="validation"):
        pose_scores(np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros((0, 3)), [])


class _TruthCarrier(torch.nn.Module):
    """A stage 2 that reads the truth off its inputs: point 0 carries t - t0, z, x and a
    perturbation angle; it answers those (z turned by the angle), confidences 0.9."""

    def forward(self, points, xyz, category):
        p = points[:, 0].double()
        t_res, z, x, angle = p[:, 0:3], p[:, 3:6], p[:, 6:9], p[:, 9]
        # turn z and x together about the object's y: the rotation error is the angle
        c, s = torch.cos(angle)[:, None], torch.sin(angle)[:, None]
        z2, x2 = c * z + s * x, c * x - s * z
        conf = torch.full((len(p), 1), 0.9, dtype=torch.float64)
        return t_res.float(), z2.float(), conf.float(), x2.float(), conf.float(), torch.zeros(len(p), 3)


class _Samples:
    """``validate``'s view of a PointCloudDataset, with the truth in point 0's features."""

    def __init__(self, angles_deg, categories):
        rng = np.random.default_rng(1)
        self.items = []
        for angle, name in zip(angles_deg, categories, strict=True):
            R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
            R *= np.sign(np.linalg.det(R))
            t, t0 = rng.normal(size=3), rng.normal(size=3)
            points = np.zeros((8, 10), np.float32)
            points[0] = [*(t - t0), *R[:, 2], *R[:, 0], math.radians(angle)]
            self.items.append({"points": points, "xyz": np.zeros((8, 3), np.float32), "t0": t0, "R": R, "t": t,
                               "category_id": BY_NAME[name].id})

    def __len__(self):
        return len(self.items)

    def sample(self, epoch, item):
        assert epoch == 0  # the fixed draw
        return self.items[item]

    def collate(self, samples):
        onehot = torch.eye(len(CATEGORIES))[[s["category_id"] - 1 for s in samples]]
        return (torch.from_numpy(np.stack([s["points"] for s in samples])),
                torch.from_numpy(np.stack([s["xyz"] for s in samples])), onehot), None


def test_validate_recovers_the_pose_from_the_network_outputs_as_the_estimator_does():
    angles = [0.0, 5.0, 9.0, 11.0, 40.0, 0.0, 12.0, 3.0]
    cats = ["tableware", "tableware", "container", "container", "tableware", "bowl", "bowl", "bowl"]
    module = _TruthCarrier().train()
    v = validate(module, _Samples(angles, cats), batch_size=3)
    assert module.training  # restored
    assert v.per_category["tableware"]["10deg5cm"] == pytest.approx(200 / 3)
    assert v.per_category["container"]["10deg5cm"] == pytest.approx(50.0)
    assert v.per_category["bowl"]["10deg"] == pytest.approx(200 / 3)
    # The turned axes stay orthogonal, so the confidences cannot change them: the errors are the angles.
    assert v.per_category["tableware"]["z_median"] == pytest.approx(5.0, abs=1e-3)
    assert v.per_category["bowl"]["z_median"] == pytest.approx(3.0, abs=1e-3)


# ---------------------------------------------------------------- the kept checkpoint


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    """Precomputed stage-2 inputs of random patches: three shapes per category."""
    out = tmp_path_factory.mktemp("inputs") / "v00_0000000"
    out.mkdir()
    rng = np.random.default_rng(2)
    n, p = 36, 16
    ids = np.array([100 * (1 + i % 6) + i // 12 for i in range(n)])  # 3 shapes x 6 categories, 2 each
    # One rotation (up to 3 degrees) and centre for all: learnable in a few steps, so the scores
    # change along the training and the choice among checkpoints is not a tie.
    R = np.stack([_rotvec(rng.normal(size=3), math.radians(rng.uniform(0, 3))) for _ in range(n)])
    K = np.array([[60.0, 0, 8], [0, 60.0, 8], [0, 0, 1]])
    arrays = {
        "rgb": rng.uniform(0, 1, (n, p, p, 3)).astype(np.float32),
        "depth": rng.uniform(0.5, 0.7, (n, p, p)).astype(np.float32),
        "normals": np.tile(np.array([0, 0, -1], np.float32), (n, p, p, 1)),
        "mask": np.ones((n, p, p), bool), "box": np.tile([8.0, 8.0, 16.0], (n, 1)), "K": np.tile(K, (n, 1, 1)),
        "R": R, "t": np.tile([0.0, 0.0, 0.6], (n, 1)) + 0.002 * rng.normal(size=(n, 3)),
        "size": np.full((n, 3), 0.1), "category_id": 1 + np.arange(n) % 6, "object_id": ids,
        "window": np.arange(n), "valid": np.ones(n, bool),
    }
    for name, a in arrays.items():
        np.save(out / f"{name}.npy", a)
    return out.parent, {c.name: [0.1, 0.1, 0.1] for c in CATEGORIES}


def test_dataset_objects_select_or_hold_out_the_shapes(inputs):
    folder, sizes = inputs
    full = s2.PointCloudDataset(folder, sizes, 8, 0, 16)
    val = choose_val_objects({int(i): CATEGORIES[(i // 100) - 1].name for i in full.object_ids()}, 1)
    train = s2.PointCloudDataset(folder, sizes, 8, 0, 16, objects=(val, True))
    held = s2.PointCloudDataset(folder, sizes, 8, 0, 16, objects=(val, False))
    assert held.object_ids() == set(val) and not train.object_ids() & set(val)
    assert train.object_ids() | held.object_ids() == full.object_ids() and len(train) + len(held) == len(full)
    with pytest.raises(InputError, match="objects"):
        s2.PointCloudDataset(folder, sizes, 8, 0, 16, objects=({999}, False))


def _val_settings(**kw) -> s2.Stage2Settings:
    return s2.Stage2Settings(**{"epochs": 4, "batch_size": 4, "lr": 3e-3, "num_points": 8, "net": TINY_STAGE2,
                                "checkpoint_every": 3, "val_objects": 1, **kw})


def test_stage2_keeps_the_best_checkpoint_and_resumes_to_the_same_choice(inputs, tmp_path):
    folder, sizes = inputs
    full = s2.PointCloudDataset(folder, sizes, 8, 0, 16)
    val_ids = choose_val_objects({int(i): CATEGORIES[(i // 100) - 1].name for i in full.object_ids()}, 1)
    train = s2.PointCloudDataset(folder, sizes, 8, 0, 16, objects=(val_ids, True))
    val = s2.PointCloudDataset(folder, sizes, 8, 7, 16, objects=(val_ids, False))
    settings = _val_settings()
    args = (train, settings, Budget(None), {"test": 1}, {"data": "random"})
    assert s2.train_stage2(tmp_path / "a", *args, validation=val).finished
    records = read_log(tmp_path / "a" / s2.VAL_LOG)
    per_epoch = len(train) // 4
    total = 4 * per_epoch
    want_steps = sorted({0, *range(3, total + 1, 3), *range(per_epoch, total + 1, per_epoch), total})
    assert [r["step"] for r in records] == want_steps
    best = max(records, key=lambda r: (r["score"], -r["step"]))
    assert 0 < best["step"] and len({r["score"] for r in records}) > 2, records  # a real choice
    net, provenance = s2.load_checkpoint(tmp_path / "a" / s2.CHECKPOINT_FILE, "stage2")
    assert provenance["validation"]["selected_step"] == provenance["validation"]["step"] == best["step"]
    assert provenance["validation"]["last_step"] == total
    last, last_provenance = s2.load_checkpoint(tmp_path / "a" / s2.LAST_FILE, "stage2")
    assert last_provenance["validation"]["step"] == total
    assert any(not torch.equal(last.state_dict()[k], v) for k, v in net.state_dict().items())
    assert provenance["validation"]["objects"] == sorted(val_ids)
    # Independent of the log: the kept net, scored afresh, scores what its step scored.
    model = s2.build_model(s2.Stage2Settings(**{**settings.__dict__, "val_objects": 0}))
    model.net.load_state_dict(net.state_dict())
    assert validate(model, val).score == pytest.approx(best["score"])
    # Killed while scoring a checkpoint (its line lost), then stopped between checkpoints, then
    # resumed: the same log, the same net.
    assert not s2.train_stage2(tmp_path / "b", *args, validation=val, max_steps=3).finished
    lines = (tmp_path / "b" / s2.VAL_LOG).read_text().splitlines()
    assert json.loads(lines[-1])["step"] == 3
    (tmp_path / "b" / s2.VAL_LOG).write_text("\n".join(lines[:-1]) + "\n")
    assert not s2.train_stage2(tmp_path / "b", *args, validation=val, max_steps=4).finished
    assert s2.train_stage2(tmp_path / "b", *args, validation=val).finished
    assert read_log(tmp_path / "b" / s2.VAL_LOG) == records
    again, _ = s2.load_checkpoint(tmp_path / "b" / s2.CHECKPOINT_FILE, "stage2")
    for k, v in net.state_dict().items():
        assert torch.equal(again.state_dict()[k], v), k


def test_a_validation_split_needs_its_dataset_and_the_best_file_its_step(inputs, tmp_path):
    folder, sizes = inputs
    ds = s2.PointCloudDataset(folder, sizes, 8, 0, 16)
    with pytest.raises(InputError, match="validation"):
        s2.train_stage2(tmp_path / "a", ds, _val_settings(), Budget(None), {}, {})
    with pytest.raises(InputError, match="validation"):
        s2.train_stage2(tmp_path / "a", ds, _val_settings(val_objects=0), Budget(None), {}, {}, validation=ds)
    with pytest.raises(InputError, match="val_objects"):
        _val_settings(val_objects=-1)
    assert "val_objects" not in s2.Stage2Settings().to_dict()  # older runs' fingerprints still match
    keeper = s2.BestCheckpoint(tmp_path, s2.build_model(_val_settings()), ds)
    keeper.checkpoint(0)
    keeper.records[0]["step"] = 5  # a log that disagrees with best.pt
    with pytest.raises(ModelError, match="best.pt"):
        keeper.best_state()


def test_the_recipe_passes_the_split_to_stage_2_and_the_fingerprint():
    args = _parser().parse_args(["stage2", "--val-objects", "6"])
    assert args.val_objects == 6
    assert _stage2_settings(RecipeConfig(val_objects=6)).val_objects == 6
    assert json.loads(json.dumps(RecipeConfig(val_objects=6).to_dict()))["val_objects"] == 6
