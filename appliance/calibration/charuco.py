"""ChArUco corner detection (OpenCV ``cv2.aruco.CharucoDetector``).

A detection is the board's chessboard corners found in one image: their ChArUco ids (index
into :meth:`appliance.calibration.board.BoardSpec.corners`) and sub-pixel positions in OpenCV
pixels (pixel (u, v) centre at (u, v)). OpenCV locates each corner from the markers around it
and refines it on the image gradient (``cornerSubPix``); a view keeps at least
``min_corners`` corners.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from appliance.calibration.board import BoardSpec

#: Fewest corners for a view to be used (a pose from fewer is unreliable).
MIN_CORNERS = 8


@dataclass
class Detection:
    """Corners of one board view: ``frame`` index, ``ids`` (n,) int, ``uv`` (n, 2) float64 pixels."""

    frame: int
    ids: np.ndarray
    uv: np.ndarray


class CharucoFinder:
    """Finds the board's corners in grey or colour images (uint8)."""

    def __init__(self, board: BoardSpec, min_corners: int = MIN_CORNERS):
        import cv2

        self.board = board
        self.min_corners = int(min_corners)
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
        return Detection(frame=int(frame), ids=ids[order], uv=uv[order])


def coverage_grid(detections: list[Detection], width: int, height: int, cells: int = 8) -> np.ndarray:
    """(cells, cells) counts of detected corners per image cell (rows = image y)."""
    grid = np.zeros((cells, cells), dtype=np.int64)
    for d in detections:
        cx = np.clip((d.uv[:, 0] / width * cells).astype(int), 0, cells - 1)
        cy = np.clip((d.uv[:, 1] / height * cells).astype(int), 0, cells - 1)
        np.add.at(grid, (cy, cx), 1)
    return grid
