"""Camera images (OpenScene `<log>/CAM_*/<token>.jpg`): JPEG encode and atomic write (the feature stage
reads them back as NAVSIM does).

nuPlan's cameras are 1920 x 1080 RGB JPEGs (navsim-data.md 1.3); NAVSIM loads them with
`Image.open(path)` into an (H, W, 3) uint8 array. Pillow (a runtime dependency) does the coding.
"""
from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from pipelines.core.atomic import write_bytes_atomic
from pipelines.core.errors import DataFormatError


def encode_jpeg(image, quality: int = 85) -> bytes:
    """JPEG bytes (4:2:0 chroma subsampling, baseline) of an RGB image.

    Args:
        image: a PIL RGB image or an (H, W, 3) uint8 array.
        quality: libjpeg quality, 1..95.
    """
    from PIL import Image

    if isinstance(image, np.ndarray):
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise DataFormatError(f"image array of shape {image.shape} and dtype {image.dtype}",
                                  expected="(H, W, 3) uint8 RGB")
        image = Image.fromarray(image)
    buf = io.BytesIO()
    image.save(buf, format="JPEG", quality=int(quality), subsampling=2)
    return buf.getvalue()


def write_jpeg(path: str | Path, image, quality: int = 85, *, fsync: bool = True) -> Path:
    """Encode `image` (see `encode_jpeg`) and write it atomically to `path` (`fsync`: see
    `pipelines.core.atomic.atomic_path`)."""
    return write_bytes_atomic(path, encode_jpeg(image, quality), fsync=fsync)

