"""ResNet-34 (He et al. 2016, BasicBlock, depths 3-4-6-3) in plain torch, for TransFuser's two branches.

Module names are torchvision's / timm's (`conv1`, `bn1`, `layer1.0.conv1`, `layer2.0.downsample.0`, ...), so an
ImageNet state dict saved by either library loads by name (`load_imagenet_weights`, the `--image-weights`
flag); no download ever happens. Width and depths are configurable for the small CPU preset
(`width` 64 and depths (3, 4, 6, 3) are ResNet-34).

Shapes: input (B, C_in, H, W) -> stage outputs (B, w, H/4, W/4), (B, 2w, H/8, W/8), (B, 4w, H/16, W/16),
(B, 8w, H/32, W/32) with w = width.
"""
from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from ..core.errors import DataFormatError, MissingDataError


class BasicBlock(nn.Module):
    def __init__(self, c_in: int, c_out: int, stride: int):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(c_out)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = None
        if stride != 1 or c_in != c_out:
            self.downsample = nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), nn.BatchNorm2d(c_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class ResNet(nn.Module):
    """A BasicBlock ResNet split into a stem and 4 stages (TransFuser fuses after every stage)."""

    def __init__(self, in_channels: int = 3, width: int = 64, layers: tuple[int, ...] = (3, 4, 6, 3)):
        super().__init__()
        self.channels = tuple(width * 2 ** i for i in range(4))
        self.conv1 = nn.Conv2d(in_channels, width, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        c_in = width
        for i, (depth, c_out) in enumerate(zip(layers, self.channels)):
            blocks = [BasicBlock(c_in if j == 0 else c_out, c_out, (1 if i == 0 else 2) if j == 0 else 1)
                      for j in range(depth)]
            setattr(self, f"layer{i + 1}", nn.Sequential(*blocks))
            c_in = c_out
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def stem(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C_in, H, W) -> (B, w, H/4, W/4)."""
        return self.maxpool(self.relu(self.bn1(self.conv1(x))))

    def stage(self, i: int, x: torch.Tensor) -> torch.Tensor:
        """Stage i in 0..3."""
        return getattr(self, f"layer{i + 1}")(x)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = self.stem(x)
        outs = []
        for i in range(4):
            x = self.stage(i, x)
            outs.append(x)
        return outs


#: prefixes that wrappers put in front of the ResNet's own names (DDP, Lightning, timm feature wrappers)
_PREFIXES = ("module.", "model.", "backbone.", "encoder.", "image_encoder.", "_model.")
#: classifier keys of an ImageNet checkpoint: not part of the backbone
_IGNORED = ("fc.", "head.", "classifier.", "num_batches_tracked")


def imagenet_key_map(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """torchvision / timm ResNet names -> this module's names (the same names, wrapper prefixes removed).

    Args:
        state: a state dict as torchvision (`resnet34().state_dict()`) or timm (`resnet34` / `resnet34.a1_in1k`)
            save it, optionally under one wrapper prefix (`module.`, `model.`, ...).
    Returns:
        The backbone entries by our names, classifier (`fc.*`) and BN step counters dropped.
    """
    out = {}
    for key, value in state.items():
        name = key
        for prefix in _PREFIXES:
            if name.startswith(prefix):
                name = name[len(prefix):]
                break
        if any(name.startswith(p) or name.endswith(p) for p in _IGNORED):
            continue
        out[name] = value
    return out


def load_imagenet_weights(resnet: ResNet, path: str | Path) -> list[str]:
    """Load an ImageNet ResNet state dict (torchvision or timm names) into `resnet`.

    Returns:
        The names that were loaded (every backbone parameter and buffer).
    Raises:
        MissingDataError: no such file. DataFormatError: not a state dict, or names/shapes that do not fit
            (e.g. a ResNet-50 file, or a width other than the model's).
    """
    path = Path(path)
    if not path.is_file():
        raise MissingDataError(f"image weights {path} do not exist",
                               fix="save torchvision's or timm's resnet34 state_dict() to a file and pass it")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unpickling problem is a format problem
        raise DataFormatError(f"image weights {path} cannot be read by torch.load: {exc}",
                              expected="a state dict saved with torch.save(model.state_dict(), path)") from exc
    if isinstance(state, dict) and "state_dict" in state and isinstance(state["state_dict"], dict):
        state = state["state_dict"]
    if not isinstance(state, dict):
        raise DataFormatError(f"image weights {path} hold a {type(state).__name__}", expected="a state dict")
    mapped = imagenet_key_map(state)
    own = {k: v for k, v in resnet.state_dict().items() if not k.endswith("num_batches_tracked")}
    missing = sorted(set(own) - set(mapped))
    unexpected = sorted(set(mapped) - set(own))
    bad_shape = [f"{k}: file {tuple(mapped[k].shape)} vs model {tuple(v.shape)}"
                 for k, v in own.items() if k in mapped and tuple(mapped[k].shape) != tuple(v.shape)]
    if missing or unexpected or bad_shape:
        raise DataFormatError(
            f"image weights {path} do not fit the image ResNet: {len(missing)} missing "
            f"({missing[:3]}), {len(unexpected)} unexpected ({unexpected[:3]}), shape mismatches {bad_shape[:3]}",
            expected=f"an ImageNet ResNet with stage widths {resnet.channels} (torchvision or timm names)",
            fix="pass a resnet34 state dict, or set model.resnet_width/resnet_layers to the file's architecture")
    resnet.load_state_dict({k: mapped[k] for k in own}, strict=False)
    return sorted(own)
