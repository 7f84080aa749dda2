"""The calibration report: figures per camera, the camera graph, warnings, coverage pictures.

:func:`report_dict` gives a JSON-ready summary (pixels, metres); :func:`write_report` writes
``report.json`` and ``coverage_<camera>.png`` (the camera's image area, every corner used drawn
as a dot coloured by its reprojection error: green < 0.5 px, yellow < 1 px, red beyond; grey
grid cells saw no corner) into a folder; :func:`format_report` is the text printed by
``appliance calibrate``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from appliance.calibration.calibrate import Calibration


def report_dict(cal: Calibration) -> dict:
    cams = {}
    for n, s in cal.stats.items():
        d = s.to_dict()
        if n in cal.cameras.names:
            c = cal.cameras[cal.cameras.names.index(n)]
            d.update({"fx": float(c.K[0, 0]), "fy": float(c.K[1, 1]), "cx": float(c.K[0, 2]), "cy": float(c.K[1, 2]),
                      "dist": [float(v) for v in c.dist], "center_m": [float(v) for v in c.center]})
        cams[n] = d
    return {"world": cal.world, "rms_px": cal.rms_px, "cameras": cams,
            "graph": [{"a": a, "b": b, "shared_views": k} for (a, b), k in sorted(cal.graph.items())],
            "warnings": list(cal.warnings), "seconds": dict(cal.seconds),
            "board_poses": len(cal.board_poses),
            "bundle": [{"iterations": r.iterations, "rms_initial_px": r.rms_initial, "rms_px": r.rms,
                        "observations": int(len(r.residuals)), "seconds": round(r.seconds, 3)} for r in cal.bundle]}


def coverage_image(cal: Calibration, name: str, scale: float = 0.5) -> np.ndarray:
    """BGR picture of where camera ``name``'s corners were seen (see the module docstring)."""
    import cv2

    s = cal.stats[name]
    w, h = max(1, int(s.width * scale)), max(1, int(s.height * scale))
    img = np.full((h, w, 3), 40, np.uint8)
    if s.coverage is not None:
        cells = s.coverage.shape[0]
        for r in range(cells):
            for c in range(cells):
                if s.coverage[r, c] == 0:
                    cv2.rectangle(img, (int(c * w / cells), int(r * h / cells)),
                                  (int((c + 1) * w / cells) - 1, int((r + 1) * h / cells) - 1), (90, 90, 90), -1)
        for k in range(1, cells):
            cv2.line(img, (int(k * w / cells), 0), (int(k * w / cells), h - 1), (70, 70, 70), 1)
            cv2.line(img, (0, int(k * h / cells)), (w - 1, int(k * h / cells)), (70, 70, 70), 1)
    if s.corners_uv is not None and s.errors_px is not None:
        errs = s.errors_px
        for (u, v), e in zip(s.corners_uv * scale, errs):
            col = (80, 200, 80) if e < 0.5 else (60, 220, 230) if e < 1.0 else (60, 60, 230)
            cv2.circle(img, (int(round(u)), int(round(v))), 1, col, -1)
    rms = "-" if s.rms_px is None else f"{s.rms_px:.2f} px"
    cv2.putText(img, f"camera {name}: {s.views_used} views, {s.corners_used} corners, RMS {rms}", (8, 20),
                cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def write_report(cal: Calibration, folder: str | Path) -> list[Path]:
    """Write ``report.json`` and one ``coverage_<camera>.png`` per camera; returns the paths."""
    import cv2

    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "report.json"]
    paths[0].write_text(json.dumps(report_dict(cal), indent=1) + "\n")
    for n in cal.stats:
        if cal.stats[n].corners_uv is None:
            continue
        p = out / f"coverage_{n}.png"
        cv2.imwrite(str(p), coverage_image(cal, n))
        paths.append(p)
    return paths


def format_report(cal: Calibration) -> str:
    lines = [f"world frame: {cal.world}; reprojection RMS {cal.rms_px:.3f} px over "
             f"{sum(s.corners_used for s in cal.stats.values())} corners, {len(cal.board_poses)} board poses"]
    lines.append(f"{'camera':>8} {'views':>6} {'used':>5} {'corners':>8} {'RMS px':>7} {'cover %':>7}  connected")
    for n, s in cal.stats.items():
        d = s.to_dict()
        rms = "-" if s.rms_px is None else f"{s.rms_px:.3f}"
        cov = "-" if d["coverage_cells_pct"] is None else f"{d['coverage_cells_pct']:.0f}"
        lines.append(f"{n:>8} {s.views_detected:6d} {s.views_used:5d} {s.corners_used:8d} {rms:>7} {cov:>7}  "
                     f"{'yes' if s.connected else 'NO'}")
    lines.append("camera graph (shared board views): " +
                 (", ".join(f"{a}-{b}: {k}" for (a, b), k in sorted(cal.graph.items())) or "none"))
    for w in cal.warnings:
        lines.append(f"warning: {w}")
    return "\n".join(lines)
