"""A small, independent BVH reader: hierarchy, channels, motion, and world joint positions."""

from __future__ import annotations

import numpy as np


def _rot(axis: str, deg: float) -> np.ndarray:
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    return {"X": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
            "Y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
            "Z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])}[axis]


def read_bvh(text: str):
    """(names, parents, offsets (J, 3), channels per joint, frames (T, C), frame_time)."""
    tok = text.split()
    i = 0
    names, parents, offsets, channels, stack = [], [], [], [], []
    while tok[i] != "MOTION":
        t = tok[i]
        if t in ("ROOT", "JOINT"):
            names.append(tok[i + 1])
            parents.append(stack[-1] if stack else -1)
            i += 2
        elif t == "End":
            i += 2
            assert tok[i] == "{"
            depth = 1
            i += 1
            while depth:
                depth += {"{": 1, "}": -1}.get(tok[i], 0)
                i += 1
            continue
        elif t == "{":
            stack.append(len(names) - 1)
            i += 1
        elif t == "}":
            stack.pop()
            i += 1
        elif t == "OFFSET":
            offsets.append([float(v) for v in tok[i + 1:i + 4]])
            i += 4
        elif t == "CHANNELS":
            n = int(tok[i + 1])
            channels.append(tok[i + 2:i + 2 + n])
            i += 2 + n
        else:
            i += 1
    assert tok[i + 1] == "Frames:" and tok[i + 3] == "Frame" and tok[i + 4] == "Time:"
    T, dt = int(tok[i + 2]), float(tok[i + 5])
    data = np.array(tok[i + 6:], dtype=np.float64).reshape(T, -1)
    return names, parents, np.array(offsets), channels, data, dt


def world_positions(names, parents, offsets, channels, data) -> np.ndarray:
    """(T, J, 3) joint positions in the file's axes and units."""
    T, J = len(data), len(names)
    out = np.zeros((T, J, 3))
    for t in range(T):
        col, W = 0, [None] * J
        for j in range(J):
            pos, R = offsets[j].copy(), np.eye(3)
            for ch in channels[j]:
                v = data[t, col]
                col += 1
                if ch.endswith("position"):
                    pos["XYZ".index(ch[0])] = v
                else:
                    R = R @ _rot(ch[0], v)
            p = parents[j]
            if p < 0:
                out[t, j], W[j] = pos, R
            else:
                out[t, j] = out[t, p] + W[p] @ pos
                W[j] = W[p] @ R
    return out
