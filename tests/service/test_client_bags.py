"""ROS bags as scan sources (service/client_bags.py, client_scans.py): PointCloud2 decoding,
bags the tests write themselves (rosbag2 mcap and sqlite3, ROS 1), and ``equigspr odometry`` /
``equigspr batch`` reading them through the stub service."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from model.geometry.transforms import make_transform, quaternion_to_matrix, yaw_rotation
from service import client_cli
from service.client_bags import (
    BagRef,
    bag_pointcloud_topics,
    extract_messages,
    is_bag,
    pointcloud2_xyz,
    read_bag_scans,
    write_bag,
)
from service.client_trajectory import read_tum_poses
from tests.service.test_client import LoopbackServer, StubState, centroid_transform, make_stub_app
from tests.service.test_client_cli import lines

T0 = 1_700_000_000.25  # a stamp in 2023, as a recording would carry


@pytest.fixture(scope="module")
def stub():
    """The stub service of test_client.py (answers the centroid transform), on loopback."""
    state = StubState()
    server = LoopbackServer(make_stub_app(state)).start()
    yield server, state
    server.stop()


def world_and_scans(n_scans: int = 5, seed: int = 21) -> tuple[list[np.ndarray], np.ndarray]:
    """Scans of one world seen from moving positions (pure translation), and the positions."""
    rng = np.random.default_rng(seed)
    world = rng.uniform(-20, 20, size=(3000, 3)).astype(np.float32)
    t = np.array([[1.1 * k, 0.2 * k * k, 0.0] for k in range(n_scans)])
    return [world - tk.astype(np.float32) for tk in t], t


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_a_written_bag_reads_back_with_stamps_range_and_stride(tmp_path: Path, storage: str) -> None:
    scans, _ = world_and_scans(6)
    stamps = [T0 + 0.1 * k for k in range(6)]
    bag = write_bag(tmp_path / "run", scans, stamps, topic="/velodyne_points", storage=storage)
    assert is_bag(bag) and bag_pointcloud_topics(bag) == {"/velodyne_points": 6}
    got = list(read_bag_scans(bag))
    assert [s.index for s in got] == list(range(6))
    np.testing.assert_allclose([s.stamp for s in got], stamps, atol=1e-6)
    assert all(np.array_equal(s.points, c) for s, c in zip(got, scans))
    # seconds from the bag's start, both ends included; then every 2nd message
    assert [s.index for s in read_bag_scans(bag, "/velodyne_points", start=0.15, end=0.45)] == [2, 3, 4]
    assert [s.index for s in read_bag_scans(bag, stride=2)] == [0, 2, 4]
    # the storage file alone (no metadata.yaml next to it) is a bag too
    single = next(p for p in bag.iterdir() if p.suffix in (".mcap", ".db3"))
    assert is_bag(single) and len(list(read_bag_scans(single))) == 6


def test_a_ros1_bag_reads_back_and_drives_odometry(stub, tmp_path: Path, capsys) -> None:
    """ROS 1 .bag files (the docs and --help name them) are read by the same code."""
    server, state = stub
    state.reset()
    scans, t = world_and_scans(4)
    stamps = [T0 + 0.1 * k for k in range(4)]
    bag = write_bag(tmp_path / "drive.bag", scans, stamps, topic="/velodyne_points", storage="ros1")
    assert bag.is_file() and is_bag(bag) and bag_pointcloud_topics(bag) == {"/velodyne_points": 4}
    got = list(read_bag_scans(bag, start=0.05, stride=2))
    assert [s.index for s in got] == [1, 3] and all(np.array_equal(s.points, scans[s.index]) for s in got)
    np.testing.assert_allclose([s.stamp for s in got], [stamps[1], stamps[3]], atol=1e-6)
    out = tmp_path / "poses.txt"
    assert client_cli.main(["odometry", str(bag), "--url", server.url, "--out", str(out), "--no-progress"]) == 0
    tum_stamps, tum_poses = read_tum_poses(out.with_suffix(".tum"))
    np.testing.assert_allclose(tum_stamps, stamps, atol=1e-6)
    np.testing.assert_allclose(tum_poses[:, :3, 3], t - t[0], atol=1e-4)
    assert "stamps from message header stamps" in capsys.readouterr().out


def test_bad_topics_say_what_the_bag_holds(tmp_path: Path) -> None:
    scans, _ = world_and_scans(2)
    bag = write_bag(tmp_path / "b", scans, [T0, T0 + 0.1], topic="/points")
    with pytest.raises(ValueError, match=r"topic '/nope': no such topic; PointCloud2 topics: /points"):
        list(read_bag_scans(bag, "/nope"))
    with pytest.raises(ValueError, match="not a readable ROS bag"):
        (tmp_path / "junk").mkdir()
        (tmp_path / "junk" / "metadata.yaml").write_text("not: a bag\n")
        list(read_bag_scans(tmp_path / "junk"))


def _cloud_msg(
    rec: np.ndarray, fields: list[tuple[str, int, int]], height: int, width: int, row_step: int, big: bool = False
) -> SimpleNamespace:
    data = np.zeros(height * row_step, np.uint8)
    raw = rec.tobytes()
    step = rec.dtype.itemsize
    for r in range(height):
        data[r * row_step : r * row_step + width * step] = np.frombuffer(
            raw[r * width * step : (r + 1) * width * step], np.uint8
        )
    return SimpleNamespace(
        fields=[SimpleNamespace(name=n, offset=o, datatype=d, count=1) for n, o, d in fields],
        height=height,
        width=width,
        point_step=step,
        row_step=row_step,
        is_bigendian=big,
        data=data,
    )


def test_pointcloud2_layouts_float64_padding_rows_and_byte_order() -> None:
    rng = np.random.default_rng(5)
    xyz = rng.normal(size=(6, 3)) * 100
    # Ouster-like: intensity first, float64 x y z, 4 bytes of padding, 2 rows padded by 8 bytes
    dt = np.dtype(
        {
            "names": ["i", "x", "y", "z"],
            "formats": ["<f4", "<f8", "<f8", "<f8"],
            "offsets": [0, 4, 12, 20],
            "itemsize": 32,
        }
    )
    rec = np.zeros(6, dt)
    rec["x"], rec["y"], rec["z"], rec["i"] = xyz[:, 0], xyz[:, 1], xyz[:, 2], 7
    msg = _cloud_msg(rec, [("intensity", 0, 7), ("x", 4, 8), ("y", 12, 8), ("z", 20, 8)], 2, 3, 3 * 32 + 8)
    np.testing.assert_allclose(pointcloud2_xyz(msg), xyz.astype(np.float32))
    # big-endian float32 with NaN returns kept (preprocessing drops them)
    be = np.dtype({"names": ["x", "y", "z"], "formats": [">f4"] * 3, "offsets": [0, 4, 8], "itemsize": 16})
    rec = np.zeros(6, be)
    rec["x"], rec["y"], rec["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    rec["x"][2] = np.nan
    out = pointcloud2_xyz(_cloud_msg(rec, [("x", 0, 7), ("y", 4, 7), ("z", 8, 7)], 1, 6, 96, big=True))
    assert np.isnan(out[2, 0]) and np.allclose(np.delete(out, 2, 0), np.delete(xyz, 2, 0).astype(np.float32))
    with pytest.raises(ValueError, match="no field z"):
        pointcloud2_xyz(_cloud_msg(rec, [("x", 0, 7), ("y", 4, 7)], 1, 6, 96))
    with pytest.raises(ValueError, match="datatype 4"):
        pointcloud2_xyz(_cloud_msg(rec, [("x", 0, 4), ("y", 4, 7), ("z", 8, 7)], 1, 6, 96))
    short = _cloud_msg(rec, [("x", 0, 7), ("y", 4, 7), ("z", 8, 7)], 1, 6, 96)
    short.data = short.data[:50]
    with pytest.raises(ValueError, match="too few"):
        pointcloud2_xyz(short)


def test_bag_references_parse_and_extract(tmp_path: Path) -> None:
    scans, _ = world_and_scans(4)
    bag = write_bag(tmp_path / "run", scans, [T0 + k for k in range(4)])
    assert BagRef.parse("run:/points@2") == BagRef("run", "/points", index=2)
    assert BagRef.parse(f"run:/points@t{T0 + 1}") == BagRef("run", "/points", stamp=T0 + 1)
    assert BagRef.parse("scans/000001.bin") is None and BagRef.parse("C:/data/a.ply") is None
    refs = [
        BagRef(str(bag), "/points", index=3),
        BagRef(str(bag), "/points", stamp=T0 + 1.0004),
        BagRef(str(bag), "/points", index=9),
        BagRef(str(tmp_path / "missing"), "/points", index=0),
    ]
    got = extract_messages(refs, tmp_path)
    assert np.array_equal(np.load(got[refs[0]]), scans[3]) and np.array_equal(np.load(got[refs[1]]), scans[1])
    assert isinstance(got[refs[2]], ValueError) and "index past the last message" in str(got[refs[2]])
    assert isinstance(got[refs[3]], FileNotFoundError)


def test_odometry_reads_a_bag_and_writes_tum_with_the_message_stamps(stub, tmp_path: Path, capsys) -> None:
    server, state = stub
    state.reset()
    scans, t = world_and_scans(6)
    stamps = [T0 + 0.1 * k for k in range(6)]
    bag = write_bag(tmp_path / "drive", scans, stamps, topic="/lidar")
    out = tmp_path / "poses.txt"
    rc = client_cli.main(
        [
            "odometry",
            str(bag),
            "--topic",
            "/lidar",
            "--start",
            "0.05",
            "--stride",
            "2",
            "--url",
            server.url,
            "--out",
            str(out),
            "--no-progress",
        ]
    )
    assert rc == 0
    kept = [1, 3, 5]  # from 0.05 s on, every 2nd message
    kitti = np.loadtxt(out)
    np.testing.assert_allclose(kitti[:, [3, 7, 11]], t[kept] - t[kept[0]], atol=1e-4)
    tum_stamps, tum_poses = read_tum_poses(out.with_suffix(".tum"))
    np.testing.assert_allclose(tum_stamps, [stamps[k] for k in kept], atol=1e-6)
    np.testing.assert_allclose(tum_poses[:, :3, 3], t[kept] - t[kept[0]], atol=1e-4)
    assert len(state.registered) == 2
    text = capsys.readouterr().out
    assert "stamps from message header stamps" in text and "TUM format" in text


def test_odometry_tum_rotation_matches_kitti(tmp_path: Path) -> None:
    """TUM's quaternion (x y z w order) and KITTI's 3x4 describe the same poses."""
    from service.client_trajectory import chain_poses, write_tum_poses

    poses = chain_poses([make_transform(yaw_rotation(0.3 * k), [1.0, 0.5, 0.1]) for k in range(4)])
    write_tum_poses(tmp_path / "p.tum", [T0 + k for k in range(5)], poses)
    first = np.loadtxt(tmp_path / "p.tum")[2]
    R = quaternion_to_matrix(np.array([first[7], first[4], first[5], first[6]]))
    np.testing.assert_allclose(R, poses[2][:3, :3], atol=1e-9)
    _, back = read_tum_poses(tmp_path / "p.tum")
    np.testing.assert_allclose(back, poses, atol=1e-8)


def test_batch_reads_bag_messages_named_in_the_manifest(stub, tmp_path: Path, capsys) -> None:
    server, state = stub
    state.reset()
    scans, _ = world_and_scans(4)
    write_bag(tmp_path / "bags" / "run1", scans, [T0 + k for k in range(4)], topic="/points")
    manifest = tmp_path / "loops.jsonl"
    rows = [
        {"source": "bags/run1:/points@3", "target": "bags/run1:/points@0", "id": "loop-3-0", "profile": "outdoor"},
        {"source": f"bags/run1:/points@t{T0 + 2}", "target": "bags/run1:/points@1", "id": "2-1"},
        {"source": "bags/run1:/points@7", "target": "bags/run1:/points@0", "id": "no-such-message"},
    ]
    manifest.write_text("".join(json.dumps(r) + "\n" for r in rows))
    out = tmp_path / "r.jsonl"
    rc = client_cli.main(["batch", str(manifest), "--url", server.url, "--out", str(out), "--no-progress"])
    assert rc == 1  # one pair names a message the bag does not have
    recs = {r["id"]: r for r in lines(out)}
    assert recs["loop-3-0"]["ok"] and recs["loop-3-0"]["source"] == "bags/run1:/points@3"
    assert recs["loop-3-0"]["result"]["T_target_source"] == centroid_transform(scans[3], scans[0]).tolist()
    assert recs["2-1"]["result"]["T_target_source"] == centroid_transform(scans[2], scans[1]).tolist()
    bad = recs["no-such-message"]
    assert not bad["ok"] and bad["error"]["code"] == "invalid_file" and "no such message" in bad["error"]["message"]
    assert len(state.registered) == 2


def test_batch_on_a_bag_pairs_its_messages_in_a_range_and_stride(stub, tmp_path: Path) -> None:
    """``equigspr batch BAG``: the messages odometry would read (--start/--end/--stride),
    each against the one --gap before it, ids naming both messages; a rerun resumes."""
    server, state = stub
    state.reset()
    scans, _ = world_and_scans(6)
    bag = write_bag(tmp_path / "run", scans, [T0 + k for k in range(6)], topic="/points")
    out = tmp_path / "r.jsonl"
    args = [
        "batch",
        str(bag),
        "--url",
        server.url,
        "--out",
        str(out),
        "--no-progress",
        "--start",
        "1",
        "--end",
        "5",
        "--stride",
        "2",
        "--profile",
        "outdoor",
    ]
    assert client_cli.main(args) == 0
    recs = {r["id"]: r for r in lines(out)}
    # messages 1..5, every 2nd: 1, 3, 5 -> pairs 3|1 and 5|3
    assert sorted(recs) == sorted([f"{bag}:/points@3|{bag}:/points@1", f"{bag}:/points@5|{bag}:/points@3"])
    rec = recs[f"{bag}:/points@5|{bag}:/points@3"]
    assert rec["ok"] and rec["result"]["T_target_source"] == centroid_transform(scans[5], scans[3]).tolist()
    assert len(state.registered) == 2
    assert client_cli.main(args) == 0 and len(state.registered) == 2  # resumed: nothing left to do
    gap = ["batch", str(bag), "--url", server.url, "--out", str(tmp_path / "g.jsonl"), "--no-progress", "--gap", "5"]
    assert client_cli.main(gap) == 0 and len(lines(tmp_path / "g.jsonl")) == 1  # 5 against 0 only
    too_far = [
        "batch",
        str(bag),
        "--url",
        server.url,
        "--out",
        str(tmp_path / "x.jsonl"),
        "--no-progress",
        "--gap",
        "6",
    ]
    assert client_cli.main(too_far) == 2  # six messages cannot make a pair six apart
