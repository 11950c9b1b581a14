"""Edges of a camera image at sub-pixel precision (edgels), for aligning the image with the scan's edges.

Canny's first steps without the hysteresis: Gaussian smoothing, Sobel gradients, non-maximum suppression across the
edge, a threshold at :data:`NOISE_MULTIPLE` times the gradient noise measured in the image itself (robustly, from
the median gradient magnitude: most pixels are not on edges), and a parabola through the gradient magnitudes across
the edge for the sub-pixel position. Thermal images are used as raw counts (16-bit or 8-bit), never stretched: the
weak edges of a thermal scene are a few tens of counts over a noise of a few counts, and any 8-bit conversion would
quantise them. Pixels follow OpenCV (the centre of the top-left pixel is (0, 0)).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

NOISE_MULTIPLE = 5.0
"""Edgels must be this many times the gradient noise (a false edgel per ~10^5 pixels of pure noise)."""
RAYLEIGH_MEDIAN = 1.1774
"""Median of a Rayleigh distribution of unit scale: the gradient magnitude of pure noise."""
BORDER_PX = 3
"""Edgels this close to the image border are dropped (the smoothing runs off the image there)."""


@dataclass(frozen=True, eq=False)
class Edgels:
    """uv : (K, 2) float64 sub-pixel positions; normal : (K, 2) unit gradient directions; strength : (K,) gradient
    magnitude over its noise; noise : the gradient noise (image units per pixel); shape : (H, W)."""

    uv: np.ndarray
    normal: np.ndarray
    strength: np.ndarray
    noise: float
    shape: tuple[int, int]

    @property
    def n(self) -> int:
        return len(self.uv)

    def mask(self) -> np.ndarray:
        """(H, W) uint8 image with 1 at every edgel's nearest pixel."""
        m = np.zeros(self.shape, dtype=np.uint8)
        if self.n:
            c = np.clip(np.rint(self.uv[:, 0]).astype(int), 0, self.shape[1] - 1)
            r = np.clip(np.rint(self.uv[:, 1]).astype(int), 0, self.shape[0] - 1)
            m[r, c] = 1
        return m


def image_edgels(image: np.ndarray, smooth_sigma_px: float = 1.0, noise_multiple: float = NOISE_MULTIPLE
                 ) -> Edgels:
    """The edgels of a single-channel image (any numeric type; colour images: convert to grey first)."""
    img = np.asarray(image)
    if img.ndim != 2:
        raise ValueError(f"{img.shape=} but expected (H, W)")
    f = img.astype(np.float32)
    if smooth_sigma_px > 0:
        f = cv2.GaussianBlur(f, (0, 0), smooth_sigma_px, borderType=cv2.BORDER_REFLECT)
    gx = cv2.Sobel(f, cv2.CV_32F, 1, 0, ksize=3, borderType=cv2.BORDER_REFLECT) / 8.0
    gy = cv2.Sobel(f, cv2.CV_32F, 0, 1, ksize=3, borderType=cv2.BORDER_REFLECT) / 8.0
    mag = np.hypot(gx, gy)
    H, W = mag.shape
    noise = float(np.median(mag)) / RAYLEIGH_MEDIAN
    threshold = max(noise_multiple * noise, 1e-12)
    # non-maximum suppression along the gradient direction quantised to 0, 45, 90, 135 deg
    angle = np.mod(np.degrees(np.arctan2(gy, gx)), 180.0)
    sector = (np.floor((angle + 22.5) / 45.0).astype(np.int8)) % 4
    steps = {0: (1, 0), 1: (1, 1), 2: (0, 1), 3: (-1, 1)}
    pad = np.pad(mag, 1, mode="constant")
    keep = np.zeros((H, W), dtype=bool)
    before = np.zeros((H, W), dtype=np.float32)
    after = np.zeros((H, W), dtype=np.float32)
    for s, (dx, dy) in steps.items():
        sel = sector == s
        m_minus = pad[1 - dy:1 - dy + H, 1 - dx:1 - dx + W]
        m_plus = pad[1 + dy:1 + dy + H, 1 + dx:1 + dx + W]
        k = sel & (mag > threshold) & (mag >= m_minus) & (mag > m_plus)
        keep |= k
        before[k] = m_minus[k]
        after[k] = m_plus[k]
    keep[:BORDER_PX] = keep[-BORDER_PX:] = False
    keep[:, :BORDER_PX] = keep[:, -BORDER_PX:] = False
    v, u = np.nonzero(keep)
    m0, mm, mp = mag[v, u], before[v, u], after[v, u]
    denom = mm - 2 * m0 + mp
    with np.errstate(divide="ignore", invalid="ignore"):
        offset = np.where(denom < 0, 0.5 * (mm - mp) / denom, 0.0)
    offset = np.clip(offset, -0.5, 0.5)
    dxy = np.array([steps[int(s)] for s in range(4)], dtype=np.float64)[sector[v, u]]
    uv = np.column_stack([u, v]).astype(np.float64) + offset[:, None] * dxy
    g = np.column_stack([gx[v, u], gy[v, u]]).astype(np.float64)
    normal = g / np.linalg.norm(g, axis=1, keepdims=True)
    return Edgels(uv=uv, normal=normal, strength=(m0 / noise).astype(np.float64) if noise > 0 else m0,
                  noise=noise, shape=(H, W))
