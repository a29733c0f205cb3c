"""Images people look at: colourised range / disparity maps as PNG bytes."""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["colourise"]


def colourise(image: np.ndarray, *, inverse: bool = True, upscale_rows: int = 1) -> bytes:
    """PNG bytes of a range (or disparity) image; invalid (0) pixels are black.

    Args:
        inverse: colour by 1 / value (near is bright), the way disparity looks.
        upscale_rows: repeat rows so a 64-row panorama is readable.
    """
    img = np.asarray(image, dtype=np.float32)
    valid = img > 0
    vals = np.zeros_like(img)
    if valid.any():
        v = 1.0 / img[valid] if inverse else img[valid]
        lo, hi = np.percentile(v, [2, 98])
        vals[valid] = np.clip((v - lo) / max(hi - lo, 1e-9), 0, 1)
    bgr = cv2.applyColorMap((vals * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    bgr[~valid] = 0
    if upscale_rows > 1:
        bgr = np.repeat(bgr, upscale_rows, axis=0)
    ok, buf = cv2.imencode(".png", bgr)
    if not ok:  # pragma: no cover - cv2 only fails on impossible shapes
        raise ValueError("PNG encoding failed")
    return buf.tobytes()
