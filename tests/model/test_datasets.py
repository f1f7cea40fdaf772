"""Dataset readers on real files laid out as the public datasets are (symlinks into ../shared/data)."""

import json

import numpy as np
import pytest

from model.data.datasets import JsonPairs, KittiOdometryPairs, ThreeDMatchPairs, parse_gt_log, read_kitti_calib
from model.geometry.metrics import rotation_error_deg, translation_error_m
from model.geometry.transforms import compose, invert_transform, make_transform, random_rotation

from ..conftest import SHARED_DATA


def fmt(T):
    return "\n".join(" ".join(f"{v:.9f}" for v in row) for row in T)


def test_parse_gt_log():
    T = np.arange(16, dtype=float).reshape(4, 4)
    entries = parse_gt_log(f"0 1 3\n{fmt(T)}\n2 5 3\n{fmt(np.eye(4))}\n")
    assert [(i, j) for i, j, _ in entries] == [(0, 1), (2, 5)]
    np.testing.assert_allclose(entries[0][2], T)
    with pytest.raises(ValueError, match="multiple of 5"):
        parse_gt_log("0 1 3\n1 0 0 0\n")


def test_3dmatch_layout(real_pairs, tmp_path):
    scene = tmp_path / "7-scenes-redkitchen"
    scene.mkdir()
    for k in (0, 1, 4):
        (scene / f"cloud_bin_{k}.ply").symlink_to(SHARED_DATA / "3dmatch-redkitchen" / f"cloud_bin_{k}.ply")
    indoor = [p for p in real_pairs if p["profile"] == "indoor"]
    log = ""
    for p in indoor:
        j = int(p["source"].split("_")[-1].split(".")[0])
        i = int(p["target"].split("_")[-1].split(".")[0])
        log += f"{i} {j} 3\n{fmt(p['T'])}\n"
    (scene / "gt.log").write_text(log)
    ds = ThreeDMatchPairs(tmp_path)
    assert len(ds) == 3
    for s, p in zip(ds, indoor):
        assert s.source_path.name == p["source"].split("/")[-1] and s.target_path.name == p["target"].split("/")[-1]
        np.testing.assert_allclose(s.T_target_source, p["T"], atol=1e-8)
        assert s.profile == "indoor"
    src, tgt = ds[0].load()
    assert src.shape[1] == 3 and len(src) > 200_000


def test_3dmatch_missing_layout(tmp_path):
    with pytest.raises(FileNotFoundError, match="gt.log"):
        ThreeDMatchPairs(tmp_path)


def test_kitti_layout(real_pairs, tmp_path):
    seq = tmp_path / "sequences" / "00"
    (seq / "velodyne").mkdir(parents=True)
    (tmp_path / "poses").mkdir()
    for f in (0, 1, 5):
        (seq / "velodyne" / f"{f:06d}.bin").symlink_to(SHARED_DATA / "kitti-00" / f"{f:06d}.bin")
    rng = np.random.default_rng(3)
    Tr = make_transform(random_rotation(rng), [0.1, -0.2, 0.3])  # any rigid calibration
    (seq / "calib.txt").write_text(
        "P0: " + " ".join(["0"] * 12) + "\nTr: " + " ".join(f"{v:.12f}" for v in Tr[:3].ravel()) + "\n"
    )
    np.testing.assert_allclose(read_kitti_calib(seq / "calib.txt"), Tr, atol=1e-11)
    gt = {p["id"]: p["T"] for p in real_pairs}
    # camera poses consistent with the ground truth: P_j = Tr T(j->0) Tr^-1
    P = {0: np.eye(4)}
    P[1] = Tr @ gt["outdoor-1-0"] @ invert_transform(Tr)
    P[5] = Tr @ gt["outdoor-5-0"] @ invert_transform(Tr)
    lines = []
    for f in range(6):
        Pf = P.get(f, P[1] if f < 5 else P[5])
        lines.append(" ".join(f"{v:.12f}" for v in Pf[:3].ravel()))
    (tmp_path / "poses" / "00.txt").write_text("\n".join(lines) + "\n")

    ds = KittiOdometryPairs(tmp_path, ["00"], min_distance=0.5, refine=None)
    ids = [s.id for s in ds]
    assert ids == ["00/000001-000000", "00/000005-000001"]
    np.testing.assert_allclose(ds[0].T_target_source, gt["outdoor-1-0"], atol=1e-8)
    # 5 -> 1 composes through the poses: T(5->1) = T(1->0)^-1 T(5->0)
    np.testing.assert_allclose(
        ds[1].T_target_source, compose(invert_transform(gt["outdoor-1-0"]), gt["outdoor-5-0"]), atol=1e-6
    )

    far = KittiOdometryPairs(tmp_path, ["00"], min_distance=3.0, refine=None)
    assert [s.id for s in far] == ["00/000005-000000"]

    # ICP refinement from a pose off by 40 cm lands back on the GICP ground truth
    off = make_transform(np.eye(3), [0.4, 0.0, 0.0])
    P[5] = Tr @ gt["outdoor-5-0"] @ off @ invert_transform(Tr)
    lines[5] = " ".join(f"{v:.12f}" for v in P[5][:3].ravel())
    (tmp_path / "poses" / "00.txt").write_text("\n".join(lines) + "\n")
    cache = tmp_path / "refined.json"
    ref = KittiOdometryPairs(tmp_path, ["00"], min_distance=3.0, refine="icp", cache_file=cache)
    T = ref[0].T_target_source
    assert translation_error_m(T, gt["outdoor-5-0"]) < 0.05 and rotation_error_deg(T, gt["outdoor-5-0"]) < 0.2
    assert json.loads(cache.read_text()).keys() == {"00/000005-000000"}


def test_json_pairs(real_pairs):
    ds = JsonPairs(SHARED_DATA / "pairs.json")
    assert len(ds) == 7
    assert len(JsonPairs(SHARED_DATA / "pairs.json", profiles=["outdoor"])) == 4
    np.testing.assert_allclose(ds[0].T_target_source, real_pairs[0]["T"])
