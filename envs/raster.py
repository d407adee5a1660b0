"""A small numpy rasteriser for the 2-D environments (PushT, TwoRoom).

Shapes are drawn straight from world coordinates into an ``(H, W, 3)`` uint8 image at the
requested resolution, with analytic antialiasing: each pixel's coverage is estimated from the
signed distance of its centre to the shape (``coverage = clip(0.5 - sdf / pixel_size, 0, 1)``),
or, for axis-aligned rectangles, computed exactly as the product of the 1-D overlaps. Only the
pixels inside a shape's bounding box are touched, so the cost of a frame is a copy of a cached
static background plus a few small crops, whatever the resolution.

Coordinates: world ``x`` grows along image columns and world ``y`` along image rows (y down, as
pygame and both reference environments draw). A :class:`Canvas` maps pixel ``j`` of an
``R``-pixel axis to world coordinate ``origin + (j + 0.5) * world_size / R`` (its centre).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

Array = np.ndarray
Color = Sequence[int]
Rect = tuple[float, float, float, float]
"""An axis-aligned rectangle ``(x0, y0, x1, y1)`` with ``x0 < x1`` and ``y0 < y1``."""


class Canvas:
    """Pixel grid of a square world of side ``world_size`` rendered at ``resolution`` pixels.

    Args:
        resolution: image side in pixels.
        world_size: world side in world units (px of the reference environment).
        origin: world coordinate of the left/top edge of the image. ``0`` means pixel ``j`` covers
            ``[j, j + 1) * world_size / resolution``; ``-0.5`` puts the centre of pixel ``j`` at
            world ``j`` when ``resolution == world_size`` (the convention of the TwoRoom
            reference, which indexes pixels by integer world coordinates).
    """

    def __init__(self, resolution: int, world_size: float, origin: float = 0.0):
        self.resolution = int(resolution)
        self.world_size = float(world_size)
        self.origin = float(origin)
        self.px = self.world_size / self.resolution
        """World units per pixel."""
        # World coordinate of each pixel centre along an axis (same for rows and columns).
        self.centers = self.origin + (np.arange(self.resolution) + 0.5) * self.px  # (R,)

    # --- images -------------------------------------------------------------------------------
    def blank(self, color: Color) -> Array:
        """A new image filled with ``color``: uint8 (R, R, 3)."""
        img = np.empty((self.resolution, self.resolution, 3), np.uint8)
        img[:] = np.asarray(color, np.uint8)
        return img

    # --- helpers ------------------------------------------------------------------------------
    def _span(self, lo: float, hi: float) -> slice:
        """Pixel indices whose centres can be within one pixel of ``[lo, hi]`` (world)."""
        j0 = int(np.floor((lo - self.origin) / self.px - 1.0))
        j1 = int(np.ceil((hi - self.origin) / self.px + 1.0))
        return slice(max(j0, 0), min(j1, self.resolution))

    @staticmethod
    def _blend(img: Array, rows: slice, cols: slice, cov: Array, color: Color) -> None:
        """Alpha-blend ``color`` into ``img[rows, cols]`` with per-pixel coverage ``cov``."""
        if cov.size == 0:
            return
        crop = img[rows, cols].astype(np.float32)  # (h, w, 3)
        a = cov[..., None].astype(np.float32)  # (h, w, 1)
        out = crop + a * (np.asarray(color, np.float32) - crop)
        img[rows, cols] = (out + 0.5).astype(np.uint8)

    def _coverage_from_sdf(self, sdf: Array) -> Array:
        return np.clip(0.5 - sdf / self.px, 0.0, 1.0)

    # --- shapes -------------------------------------------------------------------------------
    def fill_rect(self, img: Array, rect: Rect, color: Color) -> None:
        """Axis-aligned rectangle ``(x0, y0, x1, y1)`` with exact per-pixel area coverage."""
        x0, y0, x1, y1 = rect
        rows, cols = self._span(y0, y1), self._span(x0, x1)
        half = 0.5 * self.px
        cx, cy = self.centers[cols], self.centers[rows]  # (w,), (h,)
        # Overlap of each pixel's extent [c - half, c + half] with the interval, in pixels.
        ox = np.clip(np.minimum(cx + half, x1) - np.maximum(cx - half, x0), 0, None) / self.px
        oy = np.clip(np.minimum(cy + half, y1) - np.maximum(cy - half, y0), 0, None) / self.px
        self._blend(img, rows, cols, oy[:, None] * ox[None, :], color)

    def fill_disc(self, img: Array, cx: float, cy: float, radius: float, color: Color) -> None:
        """Disc of ``radius`` centred at world ``(cx, cy)``."""
        rows = self._span(cy - radius, cy + radius)
        cols = self._span(cx - radius, cx + radius)
        dx = self.centers[cols][None, :] - cx  # (1, w)
        dy = self.centers[rows][:, None] - cy  # (h, 1)
        sdf = np.sqrt(dx * dx + dy * dy) - radius  # (h, w)
        self._blend(img, rows, cols, self._coverage_from_sdf(sdf), color)

    def fill_rotated_rects(
        self,
        img: Array,
        rects: Sequence[Rect],
        x: float,
        y: float,
        angle: float,
        color: Color,
    ) -> None:
        """Union of rectangles given in a body frame posed at world ``(x, y)``, rotated by ``angle``.

        A body-frame point ``(u, v)`` lies at world ``(x + c u - s v, y + s u + c v)`` with
        ``c, s = cos(angle), sin(angle)`` (pymunk's ``Body.local_to_world``).
        """
        c, s = float(np.cos(angle)), float(np.sin(angle))
        corners = np.array(
            [(u, v) for (x0, y0, x1, y1) in rects for u in (x0, x1) for v in (y0, y1)]
        )
        wx = x + c * corners[:, 0] - s * corners[:, 1]  # (4 * n_rects,)
        wy = y + s * corners[:, 0] + c * corners[:, 1]
        rows, cols = self._span(wy.min(), wy.max()), self._span(wx.min(), wx.max())
        dx = self.centers[cols][None, :] - x  # (1, w)
        dy = self.centers[rows][:, None] - y  # (h, 1)
        u = c * dx + s * dy  # (h, w) body-frame coordinates of the pixel centres
        v = -s * dx + c * dy
        sdf = None
        for x0, y0, x1, y1 in rects:
            qx = np.abs(u - 0.5 * (x0 + x1)) - 0.5 * (x1 - x0)  # (h, w)
            qy = np.abs(v - 0.5 * (y0 + y1)) - 0.5 * (y1 - y0)
            outside = np.hypot(np.maximum(qx, 0.0), np.maximum(qy, 0.0))
            d = outside + np.minimum(np.maximum(qx, qy), 0.0)
            sdf = d if sdf is None else np.minimum(sdf, d)
        self._blend(img, rows, cols, self._coverage_from_sdf(sdf), color)

    def stroke_segment(
        self,
        img: Array,
        a: tuple[float, float],
        b: tuple[float, float],
        radius: float,
        color: Color,
    ) -> None:
        """A capsule: all points within ``radius`` of the segment ``a``-``b`` (a pymunk Segment)."""
        ax, ay = a
        bx, by = b
        rows = self._span(min(ay, by) - radius, max(ay, by) + radius)
        cols = self._span(min(ax, bx) - radius, max(ax, bx) + radius)
        px = self.centers[cols][None, :] - ax  # (1, w)
        py = self.centers[rows][:, None] - ay  # (h, 1)
        ex, ey = bx - ax, by - ay
        t = np.clip((px * ex + py * ey) / max(ex * ex + ey * ey, 1e-12), 0.0, 1.0)  # (h, w)
        sdf = np.hypot(px - t * ex, py - t * ey) - radius
        self._blend(img, rows, cols, self._coverage_from_sdf(sdf), color)
