"""Calibration file formats: read and write a :class:`CameraGroup` in the layouts peers use.

=============  ==========================================  ========================================
format         files                                       notes
=============  ==========================================  ========================================
``4da``        ``calibration.json``                        4D Association: per camera name ``K``
                                                           (9), ``RT`` (12, world to camera),
                                                           ``imgSize``, ``distCoeff`` (5); metres
``easymocap``  ``intri.yml`` + ``extri.yml`` (a folder,    OpenCV YAML: ``names``; ``K_<n>``,
               or either file)                             ``dist_<n>`` (1 x 5), ``H_<n>``/``W_<n>``;
                                                           ``R_<n>`` (Rodrigues 3 x 1), ``Rot_<n>``
                                                           (3 x 3), ``T_<n>`` (3 x 1); metres
``toml``       ``*.toml``                                  Anipose / Pose2Sim / FreeMoCap: per
                                                           ``[cam_*]`` table ``name``, ``size``
                                                           (w, h), ``matrix``, ``distortions``,
                                                           ``rotation`` (Rodrigues), ``translation``;
                                                           metres (Pose2Sim) or millimetres
                                                           (FreeMoCap, Anipose with a mm board)
=============  ==========================================  ========================================

Every format holds the same model: pinhole ``K``, OpenCV ``k1 k2 p1 p2 k3``, ``x_cam = R X +
t``. Numbers are written with 17 significant digits, so a written and re-read rig equals the
original to 1e-12. A malformed file raises :class:`DataFormatError` naming the file and the field.

Units of a TOML file: ``units="m"`` or ``"mm"``; on reading, None guesses: millimetres when the
median camera distance from the origin exceeds 50 (no studio is 50 m across; every millimetre
rig is).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from appliance.errors import DataFormatError
from appliance.geometry.camera import Camera, CameraGroup

FORMATS = ("4da", "easymocap", "toml")
#: Median camera distance (file units) above which a TOML file is taken to be in millimetres.
MM_GUESS_THRESHOLD = 50.0


def detect_format(path: str | Path) -> str:
    """The format of ``path`` from its name: ``.json`` 4da, ``.toml`` toml, ``.yml``/``.yaml`` or
    a folder easymocap."""
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix == ".json":
        return "4da"
    if suffix == ".toml":
        return "toml"
    if suffix in (".yml", ".yaml") or p.is_dir() or suffix == "":
        return "easymocap"
    raise DataFormatError(f"{p}: unknown calibration format (use .json, .toml, a folder or intri.yml/extri.yml)")


def load_calibration(path: str | Path, fmt: str | None = None, units: str | None = None) -> CameraGroup:
    """Read a rig in any supported format (see the module docstring)."""
    fmt = fmt or detect_format(path)
    if fmt == "4da":
        return CameraGroup.load(path)
    if fmt == "easymocap":
        return _load_easymocap(Path(path))
    if fmt == "toml":
        return _load_toml(Path(path), units)
    raise DataFormatError(f"{path}: unknown calibration format {fmt!r} (known: {', '.join(FORMATS)})")


def save_calibration(cameras: CameraGroup, path: str | Path, fmt: str | None = None, units: str = "m") -> list[Path]:
    """Write a rig; returns the files written. ``units`` ("m" or "mm") applies to TOML only."""
    fmt = fmt or detect_format(path)
    path = Path(path)
    if fmt == "4da":
        path.parent.mkdir(parents=True, exist_ok=True)
        _save_4da(cameras, path)
        return [path]
    if fmt == "easymocap":
        return _save_easymocap(cameras, path)
    if fmt == "toml":
        path.parent.mkdir(parents=True, exist_ok=True)
        _save_toml(cameras, path, units)
        return [path]
    raise DataFormatError(f"{path}: unknown calibration format {fmt!r} (known: {', '.join(FORMATS)})")


# -- helpers ---------------------------------------------------------------------------------

def _num(v: float) -> str:
    """A float with 17 significant digits (exact round trip), as TOML/YAML accept."""
    v = float(v)
    if not math.isfinite(v):
        raise ValueError(f"cannot write non-finite number {v}")
    return repr(v)


def _rodrigues(R: np.ndarray) -> np.ndarray:
    from appliance.calibration.bundle import rotation_log

    return rotation_log(R)


def _rotation(r: np.ndarray) -> np.ndarray:
    from appliance.calibration.bundle import rotation_exp

    return rotation_exp(r)


def _check_rotation(where: str, R: np.ndarray) -> None:
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or abs(np.linalg.det(R) - 1.0) > 1e-6:
        raise DataFormatError(f"{where}: rotation is not orthonormal (det {np.linalg.det(R):.6f})")


def _save_4da(cameras: CameraGroup, path: Path) -> None:
    import json

    data = {}
    for c in cameras:
        entry = c.to_4da()
        entry["distCoeff"] = [float(v) for v in c.dist]
        data[c.name] = entry
    path.write_text(json.dumps(data, indent=1) + "\n")


# -- EasyMocap (OpenCV YAML) -----------------------------------------------------------------

def _easymocap_paths(path: Path) -> tuple[Path, Path]:
    if path.suffix.lower() in (".yml", ".yaml"):
        return path.with_name("intri" + path.suffix), path.with_name("extri" + path.suffix)
    return path / "intri.yml", path / "extri.yml"


def _yaml_matrix(name: str, M: np.ndarray) -> str:
    M = np.atleast_2d(np.asarray(M, dtype=np.float64))
    data = ", ".join(_num(v) for v in M.ravel())
    return f"{name}: !!opencv-matrix\n   rows: {M.shape[0]}\n   cols: {M.shape[1]}\n   dt: d\n   data: [ {data} ]\n"


def _save_easymocap(cameras: CameraGroup, path: Path) -> list[Path]:
    intri, extri = _easymocap_paths(path)
    intri.parent.mkdir(parents=True, exist_ok=True)
    names = "names:\n" + "".join(f'   - "{c.name}"\n' for c in cameras)
    a = ["%YAML:1.0\n---\n", names]
    b = ["%YAML:1.0\n---\n", names]
    for c in cameras:
        a.append(_yaml_matrix(f"K_{c.name}", c.K))
        a.append(_yaml_matrix(f"dist_{c.name}", c.dist[None]))
        a.append(f"H_{c.name}: {c.height}\nW_{c.name}: {c.width}\n")
        b.append(_yaml_matrix(f"R_{c.name}", _rodrigues(c.R)[:, None]))
        b.append(_yaml_matrix(f"Rot_{c.name}", c.R))
        b.append(_yaml_matrix(f"T_{c.name}", c.t[:, None]))
    intri.write_text("".join(a))
    extri.write_text("".join(b))
    return [intri, extri]


def _open_yaml(path: Path):
    import cv2

    if not path.is_file():
        raise DataFormatError(f"{path}: calibration file not found")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as exc:  # OpenCV's parser error surfaces as either
        cause = exc.__cause__ or exc.__context__ or exc
        text = str(cause).strip()
        msg = text.splitlines()[-1] if text else "parse error"
        raise DataFormatError(f"{path}: not OpenCV YAML ({msg})") from None
    if not fs.isOpened():
        raise DataFormatError(f"{path}: not OpenCV YAML (cannot be parsed)")
    return fs


def _yaml_names(path: Path, fs) -> list[str]:
    node = fs.getNode("names")
    if node.empty() or not node.isSeq():
        raise DataFormatError(f"{path}: missing 'names' (the list of camera names)")
    names = []
    for i in range(node.size()):
        item = node.at(i)
        if item.isString():
            names.append(item.string())
        elif item.isInt() or item.isReal():
            names.append(str(int(item.real())))
        else:
            raise DataFormatError(f"{path}: 'names' item {i} is not a name")
    if not names:
        raise DataFormatError(f"{path}: 'names' is empty")
    return names


def _yaml_mat(path: Path, fs, key: str, sizes: tuple[int, ...], required: bool = True):
    node = fs.getNode(key)
    if node.empty():
        if required:
            raise DataFormatError(f"{path}: missing {key!r}")
        return None
    M = node.mat()
    if M is None:
        raise DataFormatError(f"{path}: {key!r} is not an OpenCV matrix")
    M = np.asarray(M, dtype=np.float64)
    if M.size not in sizes:
        raise DataFormatError(f"{path}: {key!r} has {M.size} numbers, expected {' or '.join(map(str, sizes))}")
    if not np.all(np.isfinite(M)):
        raise DataFormatError(f"{path}: {key!r} contains non-finite values")
    return M.ravel()


def _yaml_int(path: Path, fs, key: str):
    node = fs.getNode(key)
    if node.empty():
        return None
    if not (node.isInt() or node.isReal()) or node.real() <= 0:
        raise DataFormatError(f"{path}: {key!r} must be a positive image size in pixels")
    return int(node.real())


def _load_easymocap(path: Path) -> CameraGroup:
    ipath, epath = _easymocap_paths(path)
    fi, fe = _open_yaml(ipath), _open_yaml(epath)
    try:
        names = _yaml_names(ipath, fi)
        cams = []
        for n in names:
            K = _yaml_mat(ipath, fi, f"K_{n}", (9,)).reshape(3, 3)
            dist = _yaml_mat(ipath, fi, f"dist_{n}", (4, 5, 8), required=False)
            dist = np.zeros(5) if dist is None else dist[:5]
            H, W = _yaml_int(ipath, fi, f"H_{n}"), _yaml_int(ipath, fi, f"W_{n}")
            # EasyMocap files often hold no image size: the principal point is near the centre
            W = W or int(round(2 * K[0, 2] + 1))
            H = H or int(round(2 * K[1, 2] + 1))
            Rot = _yaml_mat(epath, fe, f"Rot_{n}", (9,), required=False)
            if Rot is None:
                r = _yaml_mat(epath, fe, f"R_{n}", (3, 9))
                Rot = _rotation(r) if r.size == 3 else r.reshape(3, 3)
            R = Rot.reshape(3, 3)
            _check_rotation(f"{epath}: 'Rot_{n}'", R)
            T = _yaml_mat(epath, fe, f"T_{n}", (3,))
            cams.append(Camera(name=n, K=K, R=R, t=T, width=W, height=H, dist=dist))
    finally:
        fi.release()
        fe.release()
    return CameraGroup(cams)


# -- TOML (Anipose, Pose2Sim, FreeMoCap) -------------------------------------------------------

def _save_toml(cameras: CameraGroup, path: Path, units: str) -> None:
    scale = _unit_scale(path, units)
    out = []
    for i, c in enumerate(cameras):
        rows = ", ".join("[ " + ", ".join(_num(v) for v in row) + " ]" for row in c.K)
        out.append(f"[cam_{i}]\n"
                   f"name = \"{c.name}\"\n"
                   f"size = [ {c.width}, {c.height} ]\n"
                   f"matrix = [ {rows} ]\n"
                   f"distortions = [ {', '.join(_num(v) for v in c.dist)} ]\n"
                   f"rotation = [ {', '.join(_num(v) for v in _rodrigues(c.R))} ]\n"
                   f"translation = [ {', '.join(_num(v * scale) for v in c.t)} ]\n"
                   f"fisheye = false\n\n")
    out.append(f"[metadata]\nadjusted = false\nerror = 0.0\nunits = \"{units}\"\n")
    path.write_text("".join(out))


def _unit_scale(path: Path, units: str | None) -> float:
    if units not in ("m", "mm"):
        raise DataFormatError(f"{path}: units must be 'm' or 'mm', got {units!r}")
    return 1000.0 if units == "mm" else 1.0


def _load_toml(path: Path, units: str | None) -> CameraGroup:
    import tomllib

    try:
        data = tomllib.loads(path.read_text())
    except OSError as exc:
        raise DataFormatError(f"{path}: cannot read calibration ({exc.strerror})") from exc
    except tomllib.TOMLDecodeError as exc:
        raise DataFormatError(f"{path}: not valid TOML ({exc})") from exc
    tables = [(k, v) for k, v in data.items() if k != "metadata" and isinstance(v, dict)]
    if not tables:
        raise DataFormatError(f"{path}: no camera tables (expected [cam_0], [cam_1], ...)")

    def field(key: str, table: dict, name: str, shape: tuple[int, ...]) -> np.ndarray:
        where = f"{path}: [{key}]"
        if name not in table:
            raise DataFormatError(f"{where}: missing {name!r}")
        try:
            arr = np.asarray(table[name], dtype=np.float64)
        except (TypeError, ValueError):
            raise DataFormatError(f"{where}: {name!r} is not a list of numbers") from None
        if arr.shape != shape and arr.size != int(np.prod(shape)):
            raise DataFormatError(f"{where}: {name!r} has shape {arr.shape}, expected {shape}")
        if not np.all(np.isfinite(arr)):
            raise DataFormatError(f"{where}: {name!r} contains non-finite values")
        return arr.reshape(shape)

    raw = []
    for key, t in tables:
        K = field(key, t, "matrix", (3, 3))
        size = field(key, t, "size", (2,))
        if np.any(size <= 0):
            raise DataFormatError(f"{path}: [{key}]: 'size' must be positive (width, height in pixels)")
        d = np.asarray(t.get("distortions", [0.0] * 5), dtype=np.float64).ravel() if "distortions" in t else np.zeros(5)
        if d.size not in (4, 5, 8) or not np.all(np.isfinite(d)):
            raise DataFormatError(f"{path}: [{key}]: 'distortions' must hold 4, 5 or 8 numbers")
        if bool(t.get("fisheye", False)):
            raise DataFormatError(f"{path}: [{key}]: fisheye cameras are not supported (pinhole + radial-tangential)")
        r = field(key, t, "rotation", (3,)) if np.asarray(t.get("rotation", [])).size == 3 else \
            field(key, t, "rotation", (3, 3))
        R = _rotation(r) if r.shape == (3,) else r
        _check_rotation(f"{path}: [{key}]: 'rotation'", R)
        T = field(key, t, "translation", (3,))
        name = str(t.get("name", key))
        raw.append((name, K, R, T, int(size[0]), int(size[1]), d[:5]))
    if units is None:
        centres = [np.linalg.norm(-R.T @ T) for _, _, R, T, _, _, _ in raw]
        units = "mm" if np.median(centres) > MM_GUESS_THRESHOLD else "m"
    scale = 1.0 / _unit_scale(path, units)
    return CameraGroup([Camera(name=n, K=K, R=R, t=T * scale, width=w, height=h, dist=d)
                        for n, K, R, T, w, h, d in raw])


def rigs_equal(a: CameraGroup, b: CameraGroup, tol: float = 1e-9) -> float:
    """Largest absolute difference between two rigs' K, dist, R, t (inf if names or sizes differ)."""
    if a.names != b.names:
        return float("inf")
    worst = 0.0
    for x, y in zip(a, b):
        if (x.width, x.height) != (y.width, y.height):
            return float("inf")
        for u, v in ((x.K, y.K), (x.dist, y.dist), (x.R, y.R), (x.t, y.t)):
            worst = max(worst, float(np.max(np.abs(u - v))))
    return worst
