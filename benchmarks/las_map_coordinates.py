"""Survey tiles in map coordinates, in-process: what float32 reading costs (a table; not a test).

The two LAZ tiles of ``tests/service/test_las_uploads.py`` (one scene at UTM coordinates,
y = 4.5e6 m, 2 m and 8 degrees apart) are registered by ``LocalRegistrar`` with the
shipped outdoor model three ways:

- ``LAZ paths``: as ``LocalRegistrar`` reads them (``client_points.load_points_exact``:
  float64, the pipeline's local frame does the rest);
- ``float32 arrays``: the same files narrowed to float32 first (``read_points``), as
  ``LocalRegistrar`` read them before it kept LAS / LAZ in float64;
- ``near the origin``: the same scene shifted by -UTM in float64, the reference.

RE is against the pose the tiles were made with; "at the scene" is the pose's error at
the scene (a point at the UTM offset), not at the map origin 4.5e6 m away.

    PYTHONPATH=. .venv/bin/python benchmarks/las_map_coordinates.py
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from model.geometry.metrics import rotation_error_deg
from model.geometry.pointio import read_points
from model.geometry.transforms import make_transform
from service.client_points import load_points64
from service.local import LocalRegistrar
from tests.service.test_las_uploads import UTM, survey_tiles


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        a, b, T_map = survey_tiles(Path(tmp))
        to_map = make_transform(np.eye(3), UTM)  # a pose between the shifted clouds, in the map frame
        with LocalRegistrar(threads=2) as reg:
            rows = {
                "LAZ paths": reg.register(a, b, profile="outdoor").T_target_source,
                "float32 arrays": reg.register(read_points(a), read_points(b), profile="outdoor").T_target_source,
                "near the origin": to_map
                @ reg.register(load_points64(a) - UTM, load_points64(b) - UTM, profile="outdoor").T_target_source
                @ np.linalg.inv(to_map),
            }
    print(f"{'input':<18} {'RE (deg)':>9} {'at the scene (cm)':>18}")
    for name, T in rows.items():
        moved = T[:3, :3] @ UTM + T[:3, 3] - (T_map[:3, :3] @ UTM + T_map[:3, 3])
        print(f"{name:<18} {rotation_error_deg(T, T_map):>9.4f} {np.linalg.norm(moved) * 100:>18.2f}")


if __name__ == "__main__":
    main()
