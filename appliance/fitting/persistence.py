"""A fitter's tracks as plain arrays, so that a restarted fitting process goes on with them.

What a track learnt over its first frames -- its shape (estimated from the bone lengths of the
first ``shape_frames`` frames, then held), its detector offsets (``offset_frames``) and its
last pose (the next frame's warm start and temporal term) -- would otherwise be estimated
again after every restart from other frames: the avatar's proportions change (anny phenotype
up to 0.15 apart, joints 2-6 mm mean and up to 12 mm for good on the studio recording) and
its first two frames jump (mean 12 mm, up to 44 mm). :func:`tracks_state` gives every track
as arrays with a leading track axis (T); :func:`restore_tracks` rebuilds them in another
:class:`appliance.fitting.fitter.TotalFitter` of the same body model and layout, bit for bit
(the shape is rebuilt from its parameters by the same model call that made it).

Arrays (T tracks; S shape parameters, N pose parameters, K landmarks, P bone-length pairs):
``ids`` (T,) int64 track ids; ``shape`` (T, S) the shape parameters (anny: phenotype) without
offsets; ``shape_final``, ``offsets_final`` (T,) bool; ``frames`` (T,) frames fitted;
``last_frame`` (T,) int64 the frame (trigger count) last fitted; ``x`` (T, N) the last
parameters; ``offsets`` (T, K, 3) rest-frame landmark offsets (metres); ``lengths`` (T, L, P)
bone lengths of the first frames (metres, NaN-padded, ``n_lengths`` (T,) rows each);
``offset_samples`` (T, M, 25, 3) the offset samples (NaN-padded, ``n_offset_samples`` (T,)).
"""

from __future__ import annotations

import numpy as np

from appliance.errors import DataFormatError
from appliance.fitting.shape import BONE_PAIRS

#: the arrays :func:`tracks_state` writes (and :func:`restore_tracks` needs)
FIELDS = ("ids", "shape", "shape_final", "offsets_final", "frames", "last_frame", "x", "offsets",
          "lengths", "n_lengths", "offset_samples", "n_offset_samples")


def _padded(rows: list[list[np.ndarray]], tail: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Per track a list of equal-shaped arrays -> (T, max count, *tail) NaN-padded + counts."""
    counts = np.array([len(r) for r in rows], dtype=np.int64)
    out = np.full((len(rows), int(counts.max(initial=0)), *tail), np.nan)
    for i, r in enumerate(rows):
        if r:
            out[i, :len(r)] = np.stack(r)
    return out, counts


def tracks_state(fitter) -> dict[str, np.ndarray]:
    """Every track of ``fitter`` (a TotalFitter) as arrays (module docstring)."""
    items = sorted(fitter.tracks.items())
    sts = [st for _, st in items]
    S, N = fitter.shapes.dim, fitter.layout.size
    lengths, n_lengths = _padded([list(st.lengths) for st in sts], (len(BONE_PAIRS),))
    samples, n_samples = _padded([list(st.offset_samples) for st in sts], (25, 3))
    return {
        "ids": np.array([k for k, _ in items], dtype=np.int64),
        "shape": np.array([st.shape_base.shape for st in sts], dtype=np.float64).reshape(len(sts), S),
        "shape_final": np.array([st.shape_final for st in sts], dtype=bool),
        "offsets_final": np.array([st.offsets_final for st in sts], dtype=bool),
        "frames": np.array([st.frames for st in sts], dtype=np.int64),
        "last_frame": np.array([st.last_frame for st in sts], dtype=np.int64),
        "x": np.array([st.x for st in sts], dtype=np.float64).reshape(len(sts), N),
        "offsets": np.array([st.offsets for st in sts], dtype=np.float64).reshape(len(sts), -1, 3),
        "lengths": lengths, "n_lengths": n_lengths,
        "offset_samples": samples, "n_offset_samples": n_samples,
    }


def restore_tracks(fitter, arrays: dict[str, np.ndarray]) -> int:
    """Put the tracks of :func:`tracks_state` into ``fitter`` (replacing any of the same id);
    returns how many. Arrays of another body model or layout (shape parameters, pose
    parameters or landmarks of another size) raise DataFormatError saying which."""
    from appliance.fitting.fitter import NUM_LANDMARKS, TrackState

    missing = [f for f in FIELDS if f not in arrays]
    if missing:
        raise DataFormatError(f"fitting state: missing {', '.join(missing)}")
    ids = np.asarray(arrays["ids"]).reshape(-1)
    T = len(ids)
    want = {"shape": (T, fitter.shapes.dim), "x": (T, fitter.layout.size), "offsets": (T, NUM_LANDMARKS, 3)}
    for name, shape in want.items():
        if np.shape(arrays[name]) != shape:
            raise DataFormatError(f"fitting state: {name} is {np.shape(arrays[name])}, this body model and "
                                  f"layout need {shape}")
    for name in ("shape_final", "offsets_final", "frames", "last_frame", "n_lengths", "n_offset_samples"):
        if np.shape(arrays[name]) != (T,):
            raise DataFormatError(f"fitting state: {name} is {np.shape(arrays[name])}, not ({T},)")
    for i, tid in enumerate(ids):
        rest = fitter.shapes.rest(arrays["shape"][i], keep=False)
        base = fitter.kin.body_shape(rest)
        offsets = np.array(arrays["offsets"][i], dtype=np.float64)
        st = TrackState(fitter.kin.with_offsets(base, offsets), fitter.kin_out.body_shape(rest),
                        np.array(arrays["x"][i], dtype=np.float64), int(arrays["last_frame"][i]),
                        frames=int(arrays["frames"][i]), shape_final=bool(arrays["shape_final"][i]),
                        lengths=list(np.array(arrays["lengths"][i, :int(arrays["n_lengths"][i])])),
                        shape_base=base, offsets=offsets,
                        offset_samples=list(np.array(arrays["offset_samples"][i, :int(arrays["n_offset_samples"][i])])),
                        offsets_final=bool(arrays["offsets_final"][i]))
        fitter.tracks[int(tid)] = st
    return T
