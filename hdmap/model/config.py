"""Model configuration: the network's input camera, widths, and the ablation switches.

The paper's ablation rows (baseline, +MLP, +correlation, +cycle, +feature selection,
+multi-scale, +deep supervision) are switches of the same network, not copies of it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hdmap.config import config_path, from_dict, read_toml
from hdmap.errors import ConfigError
from hdmap.geometry.camera import PinholeCamera
from hdmap.geometry.se3 import SE3

# A level camera looking along the ego's x axis: its x is the ego's -y (right), its y the
# ego's -z (down), its z the ego's x (forward); columns are the camera axes in the ego.
LEVEL_EGO_R_CAM = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def level_rotation(ego_R_cam: np.ndarray) -> np.ndarray:  # noqa: N803
    """The level camera (no pitch, no roll) looking in the heading of `ego_R_cam`'s optical
    axis: `LEVEL_EGO_R_CAM` turned about the ego's z axis by that heading."""
    axis = np.asarray(ego_R_cam)[:, 2]
    yaw = float(np.arctan2(axis[1], axis[0]))
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ LEVEL_EGO_R_CAM


@dataclass(frozen=True)
class InputConfig:
    """The virtual pinhole camera the network sees: every frame is resampled into it.

    The intrinsics are fixed here. The position stays that of the frame's camera (a
    translation cannot be undone from one image). The orientation stays the frame's too,
    unless `rectify`: then the input camera looks level (no pitch or roll) in the frame
    camera's own heading (a side camera's input looks sideways: the ring cameras share one
    network), and the resampling is the rotation's homography. A rotation is exact for
    every scene point, so a camera mounted a few degrees off gives the network the image a
    level one would have taken: far ground (25 m ahead, a degree of pitch moves it by 6-11
    m) means the same range in every log.
    """

    width_px: int = 256
    height_px: int = 256
    focal_px: float = 293.0
    cx_px: float = 128.0
    cy_px: float = 85.0
    rectify: bool = False

    def camera(self, ego_SE3_cam: SE3, name: str = "network_input") -> PinholeCamera:  # noqa: N803
        if self.rectify:
            ego_SE3_cam = SE3(level_rotation(ego_SE3_cam.rotation), ego_SE3_cam.translation)
        return PinholeCamera(name=name, fx_px=self.focal_px, fy_px=self.focal_px, cx_px=self.cx_px,
                             cy_px=self.cy_px, width_px=self.width_px, height_px=self.height_px,
                             ego_SE3_cam=ego_SE3_cam)


@dataclass(frozen=True)
class ModelConfig:
    """Attributes:
        name: config name, stored in checkpoints.
        classes: class set of hdmap.data.groundtruth ("default" or "argoverse").
        input: the network's input camera.
        encoder_width: channels of the ResNet-18 stem (64 in the paper); stages double it.
        bottleneck_size: top-view side of the deepest FTVP output; five x2 blocks decode it
            to 32x that side (8 -> 256, the BevGrid).
        decoder_channels: output channels of the five decoder blocks.
        mlp .. deep_supervision: the ablation switches of the paper's Table.
        cycle_weight: lambda of the cycle loss.
        thin_classes: classes that add a soft Dice term to their loss (thin structures:
            lane lines); empty, the default, trains with the weighted BCE alone.
        dice_weight: weight of that Dice term.
        thin_branch_blocks: the thin classes are decoded by a branch of their own, copies
            of the decoder's last this many blocks and its head (`TopViewDecoder`); 0, the
            default, decodes all classes together. At most 3 with multi_scale (the blocks
            after the last skip).
    """

    name: str = "cpu_default"
    classes: str = "default"
    input: InputConfig = field(default_factory=InputConfig)
    encoder_width: int = 32
    bottleneck_size: int = 8
    decoder_channels: tuple[int, ...] = (128, 64, 32, 16, 8)
    mlp: bool = True
    correlation: bool = True
    cycle: bool = True
    feature_selection: bool = True
    multi_scale: bool = True
    deep_supervision: bool = True
    cycle_weight: float = 0.001
    thin_classes: tuple[str, ...] = ()
    dice_weight: float = 1.0
    thin_branch_blocks: int = 0

    def __post_init__(self) -> None:
        if len(self.decoder_channels) != 5:
            raise ConfigError(f"{self.name}: decoder_channels needs 5 entries (one per x2 block)")
        if self.feature_selection and not self.correlation:
            raise ConfigError(f"{self.name}: feature_selection needs correlation (it uses its argmax)")
        if self.correlation and not self.mlp:
            raise ConfigError(f"{self.name}: correlation needs mlp (it correlates X' with X)")
        if self.cycle and not self.mlp:
            raise ConfigError(f"{self.name}: cycle needs mlp (it projects X' back)")
        if self.dice_weight < 0:
            raise ConfigError(f"{self.name}: dice_weight = {self.dice_weight}; expected >= 0")
        blocks = 3 if self.multi_scale else 5
        if not 0 <= self.thin_branch_blocks <= blocks:
            raise ConfigError(f"{self.name}: thin_branch_blocks = {self.thin_branch_blocks}; expected 0..{blocks} "
                              "(the decoder blocks after its last skip input)")
        if self.thin_branch_blocks and not self.thin_classes:
            raise ConfigError(f"{self.name}: thin_branch_blocks needs thin_classes (the classes the branch decodes)")
        strides = (8, 16, 32)
        for stride, scale in zip(strides, (4, 2, 1), strict=True):
            front = (self.input.height_px // stride, self.input.width_px // stride)
            if min(front) < self.bottleneck_size * scale:
                raise ConfigError(f"{self.name}: input {self.input.width_px}x{self.input.height_px} gives "
                                  f"{front} features at stride {stride}, fewer than the "
                                  f"{self.bottleneck_size * scale} top-view cells they project to")

    @property
    def output_size(self) -> int:
        return self.bottleneck_size * 2 ** 5


def load_model_config(name_or_path: str | Path) -> ModelConfig:
    """A packaged config by name ("cpu_default", "ftvp_paper") or a TOML file path."""
    path = config_path(name_or_path)
    data = read_toml(path)
    unknown = sorted(set(data) - {"model", "train"})
    if unknown or "model" not in data:
        raise ConfigError(f"{path}: expected a [model] table (and optionally [train]); found {sorted(data)}")
    return from_dict(ModelConfig, data["model"], str(path))
