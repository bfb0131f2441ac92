"""The constants of the planner's features and targets, with their units, in one frozen config.

Values are NAVSIM's TransFuser config (navsim/agents/transfuser/transfuser_config.py, main @ 0a380a9) and
WoTE's (navsim/agents/WoTE/configs/default.py: 8 BEV classes with the ego box, future frame 4 s ahead, target
seed); see shared/spec/models.md sections 1.7, 3.1, 3.4 and 3.5.
"""
from __future__ import annotations

from dataclasses import dataclass

from pipelines.core.errors import ConfigError

CAMERA_MODES = ("auto", "on", "off")
CAMERA_FORMATS = ("raw", "jpeg")


@dataclass(frozen=True)
class FeatureConfig:
    """Feature and target constants (metres, seconds, pixels) and how the store keeps them.

    LiDAR histogram: x, y in [lidar_min_m, lidar_max_m] at lidar_pixels_per_m, points with
    lidar_split_height_m < z < lidar_max_height_m, counts clipped at hist_max_per_pixel (stored as counts).
    BEV maps: bev_shape (rows along x from 0 m, columns along y), bev_pixel_m per pixel, map objects
    within bev_radius_m; centerlines drawn centerline_thickness_px thick; ego box ego_length_m x ego_width_m
    centred on the rear axle (WoTE). Agents: up to num_agents vehicles with |x|, |y| <= agent_range_m.
    Future map: future_horizon_s ahead; the ego box at that time of one vocabulary entry drawn with a
    generator seeded by (future_seed, token). Cameras: "auto" (on where every log has CAM_F0 images, off
    with a logged notice where none has), "on" or "off"; camera_format "raw" (uint8, exact) or "jpeg"
    (re-encoded at camera_jpeg_quality, lossy, 8x smaller). compression: per-tensor codec of the shards.
    """

    lidar_min_m: float = -32.0
    lidar_max_m: float = 32.0
    lidar_pixels_per_m: float = 4.0
    lidar_max_height_m: float = 100.0
    lidar_split_height_m: float = 0.2
    hist_max_per_pixel: int = 5
    bev_shape: tuple[int, int] = (128, 256)
    bev_pixel_m: float = 0.25
    bev_radius_m: float = 32.0
    centerline_thickness_px: int = 2
    ego_length_m: float = 4.0
    ego_width_m: float = 2.0
    num_agents: int = 30
    agent_range_m: float = 32.0
    num_poses: int = 8
    future_horizon_s: float = 4.0
    future_seed: int = 222
    cameras: str = "auto"
    camera_format: str = "raw"
    camera_jpeg_quality: int = 95
    compression: str = "zstd"

    def __post_init__(self) -> None:
        if self.cameras not in CAMERA_MODES:
            raise ConfigError(f"cameras = {self.cameras!r}", expected=f"one of {CAMERA_MODES}",
                              fix="pass --cameras auto, on or off")
        if self.camera_format not in CAMERA_FORMATS:
            raise ConfigError(f"camera_format = {self.camera_format!r}", expected=f"one of {CAMERA_FORMATS}")
        if self.compression not in ("zstd", "lz4", "none"):
            raise ConfigError(f"compression = {self.compression!r}", expected="zstd, lz4 or none")
        if self.centerline_thickness_px != 2:
            raise ConfigError(f"centerline_thickness_px = {self.centerline_thickness_px}",
                              expected="2 (NAVSIM's; the rasteriser reproduces OpenCV's thickness-2 rule only)")
        if not (0 < self.num_poses and 0 < self.future_horizon_s):
            raise ConfigError("num_poses and future_horizon_s must be positive")

    @property
    def lidar_bins(self) -> int:
        return int(round((self.lidar_max_m - self.lidar_min_m) * int(self.lidar_pixels_per_m)))

    def future_frame_offset(self, frame_interval_s: float = 0.5) -> int:
        """Frames between the current frame and the future map's frame (8 for 4 s at 2 Hz: WoTE's index 11)."""
        k = self.future_horizon_s / frame_interval_s
        if abs(k - round(k)) > 1e-9:
            raise ConfigError(f"future_horizon_s = {self.future_horizon_s}",
                              expected=f"a multiple of the {frame_interval_s} s frame interval")
        return int(round(k))
