"""Synthetic board views: the printed board warped into a pinhole camera by its exact homography.

Used by the tests (known ground truth, no simulator) and by the benchmarks. The board image is rendered
by :func:`metadp_deploy.calibration.board.render_board`, then mapped with ``H = K [r1 r2 t] A⁻¹`` (``A``
maps board metres to board-image pixels), supersampled and area-averaged like a real sensor.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from metadp_deploy.calibration.board import BoardSpec, _cv2, render_board
from metadp_deploy.calibration.geometry import Mat4


class SyntheticBoardRenderer:
    """Renders one board seen by one pinhole camera (no distortion).

    Args:
        spec: the board.
        K: ``(3, 3)`` intrinsics (OpenCV convention, pixel centres at integer coordinates).
        size: ``(width, height)`` of the images, pixels.
        supersample: render at this factor and average down (anti-aliasing).
        px_per_square: resolution of the board texture.
        noise_std: grey-level noise added to the image (0..255 scale).
        seed: noise seed.
    """

    def __init__(
        self,
        spec: BoardSpec,
        K: NDArray[np.float64],
        size: tuple[int, int],
        *,
        supersample: int = 3,
        px_per_square: int = 120,
        noise_std: float = 0.0,
        seed: int = 0,
    ) -> None:
        if supersample < 1:
            raise ValueError(f"supersample: expected >= 1, got {supersample}")
        self.spec = spec
        self.K = np.asarray(K, dtype=np.float64)
        self.size = size
        self.supersample = supersample
        dpi = px_per_square / spec.square_m * 0.0254
        art = render_board(spec, dpi=dpi, caption=False)
        self._texture = art.image
        s = art.px_per_square / spec.square_m
        m = art.margin_px - 0.5
        self._A = np.array([[s, 0.0, m], [0.0, s, m], [0.0, 0.0, 1.0]])
        self.noise_std = noise_std
        self._rng = np.random.default_rng(seed)

    def render(self, T_cam_board: Mat4, background: int = 110) -> NDArray[np.uint8]:
        """``(H, W)`` uint8 image of the board at ``T_cam_board``; a constant grey background."""
        cv2 = _cv2()
        ss = self.supersample
        Kss = self.K.copy()
        Kss[0, 0] *= ss
        Kss[1, 1] *= ss
        Kss[0, 2] = ss * (self.K[0, 2] + 0.5) - 0.5
        Kss[1, 2] = ss * (self.K[1, 2] + 0.5) - 0.5
        T = np.asarray(T_cam_board, dtype=np.float64)
        H = Kss @ np.column_stack([T[:3, 0], T[:3, 1], T[:3, 3]]) @ np.linalg.inv(self._A)
        w, h = self.size
        big: Any = cv2.warpPerspective(
            self._texture,
            H,
            (w * ss, h * ss),
            flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=background,
        )
        img = cv2.resize(big, (w, h), interpolation=cv2.INTER_AREA) if ss > 1 else big
        if self.noise_std > 0.0:
            noisy = img.astype(np.float64) + self._rng.normal(0.0, self.noise_std, img.shape)
            img = np.clip(np.rint(noisy), 0, 255)
        return np.asarray(img, dtype=np.uint8)
