"""The ChArUco calibration board: its specification, corner coordinates and printable texture.

Board frame (OpenCV's, metres): origin at the top-left outer corner of the chessboard pattern
as printed, x to the right along the ``squares_x`` squares, y down along the ``squares_y``
squares, z into the board (away from a viewer who faces its printed side). Chessboard corner
``i`` (the ChArUco id) lies at ``((i % (squares_x - 1) + 1) * square, (i // (squares_x - 1) + 1)
* square, 0)``.

A board laid face up on the floor defines the world frame of a calibration
(:func:`world_from_floor_board`): origin at the centre of the pattern, x along the board's x,
z up (so world y is the board's -y).

A spec is written ``SXxSY:SQUARE:MARKER[:DICT]``, e.g. ``8x6:0.10:0.075:DICT_4X4_50``
(squares across x down, square and marker side in metres), or is a path to a JSON file with
the :class:`BoardSpec` fields.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from appliance.errors import ConfigError

#: The default board: 8 x 6 squares of 10 cm, 7.5 cm markers (80 x 60 cm pattern, an A1 print).
DEFAULT_SPEC = "8x6:0.10:0.075:DICT_4X4_50"


@dataclass(frozen=True)
class BoardSpec:
    """A ChArUco board.

    Attributes:
        squares_x, squares_y: chessboard squares along x and y (corners: (sx-1) x (sy-1)).
        square: side of a chessboard square in metres.
        marker: side of an ArUco marker in metres (< square).
        dictionary: OpenCV predefined ArUco dictionary name (``cv2.aruco.DICT_*``).
        margin: white border printed around the pattern, metres (used by the renderer only).
    """

    squares_x: int = 8
    squares_y: int = 6
    square: float = 0.10
    marker: float = 0.075
    dictionary: str = "DICT_4X4_50"
    margin: float = 0.03

    def __post_init__(self) -> None:
        if int(self.squares_x) != self.squares_x or int(self.squares_y) != self.squares_y \
                or self.squares_x < 3 or self.squares_y < 3:
            raise ConfigError(f"board: squares must be integers >= 3, got {self.squares_x}x{self.squares_y}")
        if not (np.isfinite(self.square) and self.square > 0):
            raise ConfigError(f"board: square side must be a positive number of metres, got {self.square!r}")
        if not (np.isfinite(self.marker) and 0 < self.marker < self.square):
            raise ConfigError(f"board: marker side must be in (0, square) metres, got {self.marker!r}")
        if not (np.isfinite(self.margin) and self.margin >= 0):
            raise ConfigError(f"board: margin must be >= 0 metres, got {self.margin!r}")
        import cv2

        if not hasattr(cv2.aruco, self.dictionary):
            raise ConfigError(f"board: unknown ArUco dictionary {self.dictionary!r} (e.g. DICT_4X4_50)")
        needed = (self.squares_x * self.squares_y) // 2
        size = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary)).bytesList.shape[0]
        if size < needed:
            raise ConfigError(f"board: {self.dictionary} has {size} markers, the board needs {needed}")

    # -- derived -------------------------------------------------------------------------
    @property
    def num_corners(self) -> int:
        return (self.squares_x - 1) * (self.squares_y - 1)

    @property
    def size(self) -> tuple[float, float]:
        """Pattern width and height in metres (without the margin)."""
        return self.squares_x * self.square, self.squares_y * self.square

    def corners(self) -> np.ndarray:
        """(num_corners, 3) chessboard corners in the board frame, metres, indexed by ChArUco id."""
        n = self.squares_x - 1
        i = np.arange(self.num_corners)
        return np.stack([(i % n + 1) * self.square, (i // n + 1) * self.square, np.zeros(len(i))], axis=1)

    def cv_board(self):
        """The ``cv2.aruco.CharucoBoard``."""
        import cv2

        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square, self.marker, d)

    def texture(self, px_per_square: int = 160) -> np.ndarray:
        """(squares_y * p, squares_x * p) uint8 image of the pattern (no margin); texel (r, c)
        covers board x in [c, c+1) * square / p and y in [r, r+1) * square / p."""
        p = int(px_per_square)
        return self.cv_board().generateImage((self.squares_x * p, self.squares_y * p), marginSize=0, borderBits=1)

    # -- text ------------------------------------------------------------------------------
    def to_string(self) -> str:
        return f"{self.squares_x}x{self.squares_y}:{self.square!r}:{self.marker!r}:{self.dictionary}"

    def to_dict(self) -> dict:
        return asdict(self)


def parse_board(spec: str | BoardSpec | None) -> BoardSpec:
    """A :class:`BoardSpec` from ``SXxSY:SQUARE:MARKER[:DICT]``, a JSON file path or None (default)."""
    if isinstance(spec, BoardSpec):
        return spec
    if spec is None or spec == "":
        spec = DEFAULT_SPEC
    text = str(spec)
    path = Path(text)
    if text.endswith(".json") or path.is_file():
        try:
            data = json.loads(path.read_text())
        except OSError as exc:
            raise ConfigError(f"{path}: cannot read the board file ({exc.strerror})") from exc
        except json.JSONDecodeError as exc:
            raise ConfigError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno})") from exc
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: expected an object with the board fields")
        data = data.get("board", data)
        try:
            return BoardSpec(**data)
        except TypeError as exc:
            raise ConfigError(f"{path}: {exc}") from exc
    parts = text.split(":")
    try:
        sx, sy = (int(v) for v in parts[0].lower().split("x"))
        square, marker = float(parts[1]), float(parts[2])
    except (ValueError, IndexError):
        raise ConfigError(f"board {text!r}: expected SXxSY:SQUARE:MARKER[:DICT], e.g. {DEFAULT_SPEC}") from None
    dictionary = parts[3] if len(parts) > 3 else "DICT_4X4_50"
    if not dictionary.startswith("DICT_"):
        dictionary = "DICT_" + dictionary
    return BoardSpec(sx, sy, square, marker, dictionary)


#: Board axes -> world axes of a board lying face up on the floor (x kept, y and z flipped).
FLOOR_ROTATION = np.diag([1.0, -1.0, -1.0])


def world_from_floor_board(board: BoardSpec) -> tuple[np.ndarray, np.ndarray]:
    """``(R, t)`` with ``X_world = R @ X_board + t`` for the board lying face up on the floor
    with its pattern centre at the world origin (x along the board's x, z up)."""
    w, h = board.size
    centre = np.array([w / 2, h / 2, 0.0])
    return FLOOR_ROTATION.copy(), -FLOOR_ROTATION @ centre
