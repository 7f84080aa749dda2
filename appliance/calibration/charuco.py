"""ChArUco corner detection (OpenCV ``cv2.aruco.CharucoDetector``).

A detection is the board's chessboard corners found in one image: their ChArUco ids (index
into :meth:`appliance.calibration.board.BoardSpec.corners`) and sub-pixel positions in OpenCV
pixels (pixel (u, v) centre at (u, v)). OpenCV locates each corner from the markers around it
and refines it on the image gradient (``cornerSubPix``); in a view foreshortened by more than
about 45 degrees the corners are refined again with a window of a quarter of the corner
spacing (``refine_oblique``). A view keeps at least ``min_corners`` corners.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from appliance.calibration.board import BoardSpec

#: Fewest corners for a view to be used (a pose from fewer is unreliable).
MIN_CORNERS = 8
#: A corner whose shorter neighbour spacing is below this fraction of the longer one (a view
#: more than ~45 degrees oblique) is re-refined with a smaller window.
OPEN_RATIO = 0.7
#: A re-refined corner that moved farther than this (pixels) keeps OpenCV's position.
MAX_SHIFT_PX = 2.0


@dataclass
class Detection:
    """Corners of one board view: ``frame`` index, ``ids`` (n,) int, ``uv`` (n, 2) float64 pixels."""

    frame: int
    ids: np.ndarray
    uv: np.ndarray


class CharucoFinder:
    """Finds the board's corners in grey or colour images (uint8)."""

    def __init__(self, board: BoardSpec, min_corners: int = MIN_CORNERS, refine_oblique: bool = True):
        import cv2

        self.board = board
        self.min_corners = int(min_corners)
        self.refine_oblique = bool(refine_oblique)
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        self._detector = cv2.aruco.CharucoDetector(board.cv_board(), cv2.aruco.CharucoParameters(), params)

    def find(self, image: np.ndarray, frame: int = 0) -> Detection | None:
        """The corners in ``image`` or None when fewer than ``min_corners`` are found."""
        import cv2

        if image.ndim == 3:
            image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        corners, ids, _, _ = self._detector.detectBoard(image)
        if ids is None or len(ids) < self.min_corners:
            return None
        ids = ids.ravel().astype(np.int64)
        uv = corners.reshape(-1, 2).astype(np.float64)
        order = np.argsort(ids)
        ids, uv = ids[order], uv[order]
        if self.refine_oblique:
            uv = self._refine_oblique(image, ids, uv)
        return Detection(frame=int(frame), ids=ids, uv=uv)

    def _refine_oblique(self, image: np.ndarray, ids: np.ndarray, uv: np.ndarray) -> np.ndarray:
        """Re-refine the corners of a foreshortened view with a window of a quarter of the
        shorter corner spacing: OpenCV's window then reaches the neighbouring corners and pulls
        the corner off (0.36 -> 0.23 px RMS at 60-70 degrees on the rendered board). Views
        foreshortened less than OPEN_RATIO keep OpenCV's corners (its larger window is better there)."""
        import cv2

        n = self.board.squares_x - 1
        pos = {int(i): k for k, i in enumerate(ids)}
        out = uv.copy()
        for k, i in enumerate(ids):
            ex = [(uv[pos[j]] - uv[k]) * sgn for j, sgn in ((i + 1, 1), (i - 1, -1)) if j in pos and j // n == i // n]
            ey = [(uv[pos[j]] - uv[k]) * sgn for j, sgn in ((i + n, 1), (i - n, -1)) if j in pos]
            if not ex or not ey:
                continue
            # the local image of one board square: its singular values are the corner spacings
            # along the least and the most foreshortened directions (pixels)
            sv = np.linalg.svd(np.stack([np.mean(ex, axis=0), np.mean(ey, axis=0)], axis=1), compute_uv=False)
            if sv[1] >= OPEN_RATIO * sv[0]:
                continue
            spacing = min(min(np.linalg.norm(e) for e in ex), min(np.linalg.norm(e) for e in ey))
            win = int(np.clip(np.floor(0.25 * spacing), 2, 10))
            c = np.array(uv[k], np.float32).reshape(1, 1, 2)
            new = cv2.cornerSubPix(image, c, (win, win), (-1, -1),
                                   (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-5)).reshape(2)
            if np.linalg.norm(new - uv[k]) < MAX_SHIFT_PX:  # else it ran off to another edge
                out[k] = new
        return out


def coverage_grid(detections: list[Detection], width: int, height: int, cells: int = 8) -> np.ndarray:
    """(cells, cells) counts of detected corners per image cell (rows = image y)."""
    grid = np.zeros((cells, cells), dtype=np.int64)
    for d in detections:
        cx = np.clip((d.uv[:, 0] / width * cells).astype(int), 0, cells - 1)
        cy = np.clip((d.uv[:, 1] / height * cells).astype(int), 0, cells - 1)
        np.add.at(grid, (cy, cx), 1)
    return grid
