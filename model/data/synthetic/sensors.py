"""The registry of simulated sensor presets: the single list of sensor names.

A preset is a sensor model with its mounts, the scene types it scans, what varies from
pair to pair (fused frames, a noise scale) and the defaults its pairs are drawn with
(baselines, heading changes, tilts). Each belongs to a split: ``train`` presets make the
training pool; ``heldout`` presets are sensors the training never sees, for checking
that the network generalises (issue 14).

indoor (RGB-D fragments, hand-held)
    kinect (train): Kinect v1 structured light, 640x480, fx 585, 0.3-4 m.
    realsense-d435 (train): active stereo, fx 385 (wider field), 0.2-6 m, noisier.
    structure-sensor (train): structured light, fx 570, 0.4-3.5 m.
    tls (train, tripod): a terrestrial laser scanner, 360 x -60..+90 deg, 2 mm noise, in
    halls 10-30 m across and offices; stations 3-12 m apart.
    azure-kinect-nfov (heldout): time of flight, 640x576, fx 504, 0.5-3.9 m, noise linear
    in depth, no projector shadow, flying pixels at depth edges.

outdoor (LiDAR sweeps, car or hand-held / backpack)
    hdl64 (train, car or hand-held): Velodyne HDL-64E, KITTI's sensor.
    hdl32 (train, car): Velodyne HDL-32E, +10.67..-30.67 deg.
    os1-64 (train, car or hand-held): Ouster OS1-64, +-22.5 deg, 1024 columns.
    pandar40 (train, car): Hesai Pandar40P-like, +15..-25 deg, non-uniform.
    vlp16 (heldout, car or hand-held): Velodyne VLP-16, +-15 deg.
    ouster-os0-128-handheld (heldout): 128 beams, +-45 deg, hand-held, tilts up to 30 deg,
    scans 3-14 m and 20-170 deg apart.
    livox-rosette, livox-random (heldout, car or hand-held): Livox-like forward-looking
    70 deg circular field, a non-repetitive rosette or random pattern integrated over
    0.1-0.5 s; scans that look the same way (headings within 30 deg).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Literal

from model.data.synthetic.cameras import DepthCamera
from model.data.synthetic.lidars import (
    HDL32E_ELEVATIONS_DEG,
    HDL64E_ELEVATIONS_DEG,
    OS0_128_ELEVATIONS_DEG,
    OS1_64_ELEVATIONS_DEG,
    PANDAR40_ELEVATIONS_DEG,
    VLP16_ELEVATIONS_DEG,
    SpinningLidar,
)
from model.data.synthetic.livox import LivoxLidar
from model.data.synthetic.synthetic_pair import Profile
from model.data.synthetic.terrestrial import TerrestrialScanner

Split = Literal["train", "heldout"]
SPLITS: tuple[str, ...] = ("train", "heldout")


@dataclass(frozen=True)
class SensorPreset:
    """A named sensor on its mounts.

    Attributes:
        name, profile, split: what it is called, which profile's pairs it makes, and
            whether training may draw it.
        kind: which pair maker it feeds: ``rgbd`` (fused fragments), ``lidar`` (two
            scans from a car or a pedestrian), ``tls`` (two tripod stations).
        sensor: the sensor model (``DepthCamera``, ``SpinningLidar``, ...).
        mounts: mount names (``trajectories.MOUNTS``), drawn uniformly per pair.
        scenes: scene types (``scene_types.SCENES``) it scans, drawn uniformly per pair.
        frames: RGB-D fused frames per fragment, uniform in [lo, hi].
        noise_scale: the sensor's noise multiplied by a factor uniform in [lo, hi].
        options: defaults for the pair maker (make_pair's options override them).
    """

    name: str
    profile: Profile
    split: Split
    kind: Literal["rgbd", "lidar", "tls"]
    sensor: Any
    mounts: tuple[str, ...]
    scenes: tuple[str, ...]
    frames: tuple[int, int] = (50, 50)
    noise_scale: tuple[float, float] = (1.0, 1.0)
    options: dict[str, Any] = field(default_factory=dict)

    def scaled_sensor(self, scale: float) -> Any:
        """The sensor with its noise multiplied by ``scale``."""
        s = self.sensor
        if isinstance(s, DepthCamera):
            return dataclasses.replace(
                s, noise_a=s.noise_a * scale, noise_b=s.noise_b * scale, noise_c=s.noise_c * scale
            )
        return dataclasses.replace(s, range_noise=s.range_noise * scale)


def _lidar(elevations, n_azimuth: int, **kw: Any) -> SpinningLidar:
    return SpinningLidar(elevations_deg=tuple(float(e) for e in elevations), n_azimuth=n_azimuth, **kw)


_RGBD_SCENES = ("room", "office")
_TLS_SCENES = ("hall", "office")
_LIDAR_SCENES = ("street", "suburb", "park")

#: a forward-looking sensor: scans that look the same way, so that they overlap
_LIVOX_OPTIONS = {"look_along_path": True, "max_yaw_deg": 30.0, "min_overlap": 0.05}

_PRESETS: tuple[SensorPreset, ...] = (
    # indoor, train
    SensorPreset(
        "kinect",
        "indoor",
        "train",
        "rgbd",
        DepthCamera(),
        ("handheld",),
        _RGBD_SCENES,
        frames=(30, 80),
        noise_scale=(0.8, 1.3),
    ),
    SensorPreset(
        "realsense-d435",
        "indoor",
        "train",
        "rgbd",
        DepthCamera(
            fx=385.0,
            fy=385.0,
            cx=320.0,
            cy=240.0,
            min_depth=0.2,
            max_depth=6.0,
            baseline=0.05,
            noise_a=0.001,
            noise_b=0.003,
            noise_z0=0.0,
            dropout=0.03,
            grazing_deg=(65.0, 85.0),
        ),
        ("handheld",),
        _RGBD_SCENES,
        frames=(30, 80),
        noise_scale=(0.8, 1.3),
    ),
    SensorPreset(
        "structure-sensor",
        "indoor",
        "train",
        "rgbd",
        DepthCamera(
            fx=570.0,
            fy=570.0,
            cx=320.0,
            cy=240.0,
            min_depth=0.4,
            max_depth=3.5,
            baseline=0.065,
            noise_a=0.0015,
            noise_b=0.0025,
            dropout=0.02,
        ),
        ("handheld",),
        _RGBD_SCENES,
        frames=(30, 80),
        noise_scale=(0.8, 1.3),
    ),
    SensorPreset(
        "tls", "indoor", "train", "tls", TerrestrialScanner(), ("tripod",), _TLS_SCENES, noise_scale=(0.7, 2.0)
    ),
    # indoor, heldout
    SensorPreset(
        "azure-kinect-nfov",
        "indoor",
        "heldout",
        "rgbd",
        DepthCamera(
            width=640,
            height=576,
            fx=504.0,
            fy=504.0,
            cx=320.0,
            cy=288.0,
            min_depth=0.5,
            max_depth=3.86,
            baseline=0.0,
            noise_a=0.001,
            noise_b=0.0,
            noise_c=0.0025,
            dropout=0.02,
            grazing_deg=(75.0, 88.0),
            flying_pixels=0.15,
            flying_jump=0.1,
        ),
        ("handheld",),
        _RGBD_SCENES,
        frames=(30, 80),
        noise_scale=(0.8, 1.3),
    ),
    # outdoor, train
    SensorPreset(
        "hdl64",
        "outdoor",
        "train",
        "lidar",
        _lidar(HDL64E_ELEVATIONS_DEG, 2000),
        ("car", "handheld"),
        _LIDAR_SCENES,
        noise_scale=(0.7, 1.5),
    ),
    SensorPreset(
        "hdl32",
        "outdoor",
        "train",
        "lidar",
        _lidar(HDL32E_ELEVATIONS_DEG, 1800, max_range=80.0, range_ref=90.0),
        ("car",),
        _LIDAR_SCENES,
        noise_scale=(0.7, 1.5),
    ),
    SensorPreset(
        "os1-64",
        "outdoor",
        "train",
        "lidar",
        _lidar(OS1_64_ELEVATIONS_DEG, 1024, min_range=0.5, max_range=100.0, range_ref=90.0, range_noise=0.03),
        ("car", "handheld"),
        _LIDAR_SCENES,
        noise_scale=(0.7, 1.5),
    ),
    SensorPreset(
        "pandar40",
        "outdoor",
        "train",
        "lidar",
        _lidar(PANDAR40_ELEVATIONS_DEG, 1800, min_range=0.3, max_range=120.0, range_ref=110.0),
        ("car",),
        _LIDAR_SCENES,
        noise_scale=(0.7, 1.5),
    ),
    # outdoor, heldout
    SensorPreset(
        "vlp16",
        "outdoor",
        "heldout",
        "lidar",
        _lidar(VLP16_ELEVATIONS_DEG, 1800, min_range=0.5, max_range=100.0, range_ref=80.0, range_noise=0.03),
        ("car", "handheld"),
        _LIDAR_SCENES,
        noise_scale=(0.7, 1.5),
    ),
    SensorPreset(
        "ouster-os0-128-handheld",
        "outdoor",
        "heldout",
        "lidar",
        _lidar(
            OS0_128_ELEVATIONS_DEG,
            1024,
            min_range=0.3,
            max_range=50.0,
            range_ref=50.0,
            range_noise=0.03,
            tile_rings=16,
            tile_columns=16,
        ),
        ("handheld",),
        _LIDAR_SCENES,
        noise_scale=(0.7, 1.5),
        options={
            "min_distance": 3.0,
            "max_distance": 14.0,
            "min_yaw_deg": 20.0,
            "max_yaw_deg": 170.0,
            "max_tilt_deg": 30.0,
        },
    ),
    SensorPreset(
        "livox-rosette",
        "outdoor",
        "heldout",
        "lidar",
        LivoxLidar(pattern="rosette"),
        ("car", "handheld"),
        _LIDAR_SCENES,
        noise_scale=(0.7, 1.5),
        options=_LIVOX_OPTIONS,
    ),
    SensorPreset(
        "livox-random",
        "outdoor",
        "heldout",
        "lidar",
        LivoxLidar(pattern="random"),
        ("car", "handheld"),
        _LIDAR_SCENES,
        noise_scale=(0.7, 1.5),
        options=_LIVOX_OPTIONS,
    ),
)


def _by_name(items: tuple[SensorPreset, ...]) -> dict[str, SensorPreset]:
    out: dict[str, SensorPreset] = {}
    for p in items:
        if p.name in out:
            raise ValueError(f"duplicate sensor preset name {p.name!r}")
        out[p.name] = p
    return out


#: Every preset by name, in a fixed order (draws by seed depend on it).
SENSORS: dict[str, SensorPreset] = _by_name(_PRESETS)


def presets(profile: str, split: str | None = None) -> list[SensorPreset]:
    """The presets of ``profile`` (and ``split``, if given), in registry order."""
    return [p for p in SENSORS.values() if p.profile == profile and (split is None or p.split == split)]
