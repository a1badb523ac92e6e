"""The Sample's camera images from OpenScene sensor blobs (`sensor_blobs/<split>/<log>/CAM_*/<token>.jpg`).

Each JPEG (1920x1080 in OpenScene) is centre-cropped to the target aspect ratio and resized to
RenderConfig.width x height, so the images keep their geometry instead of being stretched.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from data_prep.navsim_logs import CAMERAS, Frame
from pipeline.config import RenderConfig
from pipeline.errors import DataError


def load_image(path: Path, field: str, width: int, height: int) -> np.ndarray:
    """(height, width, 3) uint8. A missing or undecodable file raises DataError naming it and the log field."""
    if not path.is_file():
        raise DataError(path, field, "an existing camera JPEG", reason="navsim: missing camera image")
    try:
        with Image.open(path) as img:
            img.draft("RGB", (width, height))  # JPEG DCT scaling: decode at >= the target size, much faster
            img = img.convert("RGB")
            w, h = img.size
            scale = min(w / width, h / height)
            cw, ch = width * scale, height * scale
            box = ((w - cw) / 2, (h - ch) / 2, (w + cw) / 2, (h + ch) / 2)
            return np.asarray(img.resize((width, height), Image.Resampling.BILINEAR, box=box, reducing_gap=2.0))
    except (OSError, UnidentifiedImageError, ValueError) as e:
        raise DataError(path, field, f"a decodable JPEG ({e})", reason="navsim: unreadable camera image") from None


def load_cameras(blobs: Path, frames: list[Frame], render: RenderConfig) -> np.ndarray:
    """(len(frames), 3, H, W, 3) uint8: per frame, CAM_L0, CAM_F0, CAM_R0 (left-front, front, right-front)."""
    return np.stack([
        np.stack([load_image(blobs / f.cameras[cam], f"frames[{f.index}].cams.{cam}.data_path", render.width,
                             render.height) for cam in CAMERAS])
        for f in frames
    ])
