"""Shelf-layout skeleton files (``gt.txt``, ``skel.txt``): per frame, people with 4 x J matrices.

Layout: header ``J F``; per frame the number of people P, then for each person an
integer id and a 4 x J matrix (rows x, y, z, 4th value; columns joints), metres, world.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from appliance.errors import DataFormatError

#: One frame: person id -> (J, 4) array (x, y, z in metres, 4th value).
SkeletonFrame = dict[int, np.ndarray]


def read_skeleton_file(path: str | Path) -> tuple[int, list[SkeletonFrame]]:
    """Read a Shelf-layout skeleton file; returns (joints per skeleton, frames)."""
    path = Path(path)
    try:
        vals = np.array(path.read_bytes().split(), dtype=np.float64)
    except OSError as exc:
        raise DataFormatError(f"{path}: cannot read ({exc.strerror})") from exc
    except ValueError:
        raise DataFormatError(f"{path}: contains a non-numeric token") from None
    pos = 0

    def take(n: int, what: str) -> np.ndarray:
        nonlocal pos
        if pos + n > vals.size:
            raise DataFormatError(f"{path}: truncated while reading {what}")
        out = vals[pos : pos + n]
        pos += n
        return out

    J, F = (int(v) for v in take(2, "header"))
    if J <= 0 or F < 0:
        raise DataFormatError(f"{path}: bad header {J} {F}")
    frames: list[SkeletonFrame] = []
    for f in range(F):
        people: SkeletonFrame = {}
        P = int(take(1, f"people count of frame {f}")[0])
        if P < 0 or P > 1000:
            raise DataFormatError(f"{path}: frame {f}: bad people count {P}")
        for _ in range(P):
            pid = int(take(1, f"person id in frame {f}")[0])
            people[pid] = take(4 * J, f"person {pid} in frame {f}").reshape(4, J).T.copy()
        frames.append(people)
    return J, frames


def write_skeleton_file(path: str | Path, num_joints: int, frames: list[SkeletonFrame]) -> None:
    """Write frames in the Shelf layout (inverse of :func:`read_skeleton_file`)."""
    lines = [f"{num_joints} {len(frames)}"]
    for people in frames:
        lines.append(str(len(people)))
        for pid in sorted(people):
            m = np.asarray(people[pid], dtype=np.float64)
            if m.shape != (num_joints, 4):
                raise ValueError(f"person {pid}: shape {m.shape}, expected {(num_joints, 4)}")
            lines.append(str(pid))
            for row in m.T:
                lines.append(" ".join(f"{v:.6f}" for v in row))
    Path(path).write_text("\n".join(lines) + "\n")
