"""Sample images at sub-pixel positions (bilinear), the way a 3D point takes the value of the pixel it falls in.

Pixels follow the OpenCV convention: the centre of the top-left pixel is (0, 0), so ``image[v, u]`` is the value at
``(u, v)``; positions between -0.5 and 0 (or the last half pixel) take the border pixels' value.
"""

from __future__ import annotations

import numpy as np


def sample_bilinear(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear interpolation of ``image`` (H, W) or (H, W, C) at ``uv`` (M, 2) -> (M,) or (M, C) float32.

    Positions are clamped to the pixel-centre grid (border pixels extend half a pixel outwards).
    """
    img = np.asarray(image)
    H, W = img.shape[:2]
    uv = np.asarray(uv, dtype=np.float32).reshape(-1, 2)
    u = np.clip(uv[:, 0], 0.0, W - 1.0)
    v = np.clip(uv[:, 1], 0.0, H - 1.0)
    u0 = np.minimum(np.floor(u).astype(np.intp), W - 2) if W > 1 else np.zeros(len(u), np.intp)
    v0 = np.minimum(np.floor(v).astype(np.intp), H - 2) if H > 1 else np.zeros(len(v), np.intp)
    du = (u - u0).astype(np.float32)
    dv = (v - v0).astype(np.float32)
    u1 = np.minimum(u0 + 1, W - 1)
    v1 = np.minimum(v0 + 1, H - 1)
    f = img.astype(np.float32, copy=False)
    if f.ndim == 3:
        du = du[:, None]
        dv = dv[:, None]
    top = f[v0, u0] * (1 - du) + f[v0, u1] * du
    bottom = f[v1, u0] * (1 - du) + f[v1, u1] * du
    return top * (1 - dv) + bottom * dv
