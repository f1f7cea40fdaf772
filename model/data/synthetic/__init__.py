"""Synthetic registration pairs: procedural scenes scanned by simulated sensors (numpy only).

Two profiles, matching the real data the network must generalise to (DESIGN.md,
``shared/data/README.md``):

- indoor (3DMatch-like RGB-D fragments): a furnished room scanned by a depth camera on a
  hand-held trajectory; two fused fragments of one trajectory at a chosen overlap.
- outdoor (KITTI-like LiDAR sweeps): a street scanned by a LiDAR on a car or carried by
  a pedestrian, from two poses 0.5-15 m apart.

``make_pair(profile, seed, split=..., sensor=..., scene=..., mount=..., exclude_scenes=...)``
draws a sensor preset (``SENSORS``: the single list of sensor names, each in the
``train`` or the ``heldout`` split), a scene type (``SCENES``) and a mount (``MOUNTS``)
by seed, unless named; ``draw_recipe`` tells what a seed draws without scanning.

One module per concept:

| module | what |
|---|---|
| ``primitives`` | analytic primitives (box, cylinder, ellipsoid, plane), rigid helpers |
| ``raycast`` | batched nearest-hit ray casting, ``Scene`` |
| ``furniture`` | indoor furniture pieces and clutter |
| ``scenes_indoor`` / ``scenes_office_hall`` | indoor scene builders (room; office, hall) |
| ``outdoor_objects`` / ``scenes_outdoor`` | outdoor objects, scene builders (street, suburb, park) |
| ``cameras`` / ``lidars`` / ``terrestrial`` / ``livox`` | simulated sensors |
| ``trajectories`` | sensor poses: hand-held camera path, vehicle pose |
| ``trajectories`` | also the mounts (``Mount``, ``MOUNTS``) |
| ``sensors`` | the sensor presets (``SensorPreset``, ``SENSORS``) |
| ``scene_types`` | the scene types (``SceneType``, ``SCENES``) |
| ``synthetic_pair`` | ``SyntheticPair``, overlap |
| ``pairs_indoor`` / ``pairs_tls`` / ``pairs_outdoor`` / ``pairs`` | pair makers, ``make_pair`` |

Ground truth: each scan is produced in the world and expressed in its sensor's frame
``P_world_sensor``; ``T_target_source = inv(P_world_target) @ P_world_source``, exact in
float64. Deterministic by seed: all randomness comes from ``numpy.random.Generator``
streams derived from the seed (``seeds.rng_stream``).
"""

from model.data.synthetic.cameras import DepthCamera
from model.data.synthetic.lidars import (
    HDL32E_ELEVATIONS_DEG,
    HDL64E_ELEVATIONS_DEG,
    OS0_128_ELEVATIONS_DEG,
    OS1_64_ELEVATIONS_DEG,
    PANDAR40_ELEVATIONS_DEG,
    VLP16_ELEVATIONS_DEG,
    LidarScan,
    SpinningLidar,
)
from model.data.synthetic.livox import LivoxLidar
from model.data.synthetic.pairs import GENERATOR_VERSION, PairRecipe, draw_recipe, make_pair, rebuild_scene
from model.data.synthetic.pairs_indoor import make_indoor_pair
from model.data.synthetic.pairs_outdoor import make_outdoor_pair
from model.data.synthetic.pairs_tls import make_tls_pair
from model.data.synthetic.primitives import Primitive, box, cylinder, ellipsoid, plane
from model.data.synthetic.raycast import Hits, RayCaster, Scene
from model.data.synthetic.scene_types import SCENES, SceneType
from model.data.synthetic.scenes_indoor import IndoorScene
from model.data.synthetic.scenes_office_hall import HallScene, OfficeScene
from model.data.synthetic.scenes_outdoor import OutdoorScene, ParkScene, SuburbScene
from model.data.synthetic.sensors import SENSORS, SPLITS, SensorPreset, presets
from model.data.synthetic.synthetic_pair import OVERLAP_DISTANCE, OVERLAP_VOXEL, SyntheticPair, overlap_ratio
from model.data.synthetic.terrestrial import TerrestrialScanner
from model.data.synthetic.trajectories import MOUNTS, Mount

__all__ = [
    "GENERATOR_VERSION",
    "OVERLAP_DISTANCE",
    "OVERLAP_VOXEL",
    "HDL64E_ELEVATIONS_DEG",
    "HDL32E_ELEVATIONS_DEG",
    "OS1_64_ELEVATIONS_DEG",
    "OS0_128_ELEVATIONS_DEG",
    "PANDAR40_ELEVATIONS_DEG",
    "VLP16_ELEVATIONS_DEG",
    "SENSORS",
    "SPLITS",
    "SensorPreset",
    "presets",
    "SCENES",
    "SceneType",
    "MOUNTS",
    "Mount",
    "PairRecipe",
    "draw_recipe",
    "Primitive",
    "Hits",
    "RayCaster",
    "Scene",
    "IndoorScene",
    "OutdoorScene",
    "DepthCamera",
    "SpinningLidar",
    "LidarScan",
    "SyntheticPair",
    "overlap_ratio",
    "make_indoor_pair",
    "make_outdoor_pair",
    "make_tls_pair",
    "OfficeScene",
    "HallScene",
    "SuburbScene",
    "ParkScene",
    "TerrestrialScanner",
    "LivoxLidar",
    "make_pair",
    "rebuild_scene",
    "box",
    "cylinder",
    "ellipsoid",
    "plane",
]
