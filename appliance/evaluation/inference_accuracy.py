"""How well the real networks see rendered studio frames: 2D errors against the ground truth.

Runs :class:`appliance.inference.frameset.FrameSetInference` over consecutive frames of a
simulated dataset with images (``appliance sim --images``), the way the service runs it:
body crops from the tracked skeletons of the previous frame (here the previous frame's
ground-truth 3D joints stand in for the tracker's output; the first frame uses the person
detector), hand RoIs from the current frame's skeletons (ground truth), faces from the body
crops; hands and faces tracked from frame to frame.

Scored only where the depth buffer saw the point (``visibility.npz``), in full-resolution
pixels: body joints (BODY25, the landmark set of the crop of that person), hand keypoints
(the first kept hand of the person's RoI of that side; a RoI without a hand counts as missed
with infinite error), face landmarks (68). Sizes: person = diagonal of the box of its
projected joints, hand = diagonal of the box of its 21 projected keypoints, face = the same
for the 68 landmarks.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


@dataclass
class AccuracyReport:
    body_err: list = field(default_factory=list)       # px per visible joint
    body_rel: list = field(default_factory=list)       # / person size
    body_joint: list = field(default_factory=list)     # joint index
    hand_err: list = field(default_factory=list)
    hand_rel: list = field(default_factory=list)
    face_err: list = field(default_factory=list)
    face_rel: list = field(default_factory=list)
    ms: list = field(default_factory=list)
    person_px: list = field(default_factory=list)
    hand_px: list = field(default_factory=list)
    frames: int = 0
    body_samples: list = field(default_factory=list)   # (points, axes, scale, targets, valid) per person-view
    hand_samples: list = field(default_factory=list)

    def fitted_mapping(self):
        """(body, hand) PointRegressors fitted on the scored samples (appliance.inference.regressor)."""
        from appliance.inference import body, hands
        from appliance.inference.regressor import fit_point_regressor

        return (fit_point_regressor(self.body_samples, body.BODY25_SOURCES, defaults=body.BODY25_MAPPING),
                fit_point_regressor(self.hand_samples, hands.HAND_OUTPUT_SOURCES, fit_x_offset=False,
                                    ridge=hands.HAND_FIT_RIDGE, defaults=hands.HAND_OUTPUT_MAPPING))

    def summary(self) -> dict:
        def pct(a, t):
            a = np.asarray(a, float)
            return round(100.0 * float((a < t).mean()), 1) if a.size else None

        def med(a):
            a = np.asarray(a, float)
            return round(float(np.median(a)), 4) if a.size else None

        return {
            "frames": self.frames,
            "body": {"joints": len(self.body_err), "within_10px_pct": pct(self.body_err, 10),
                     "within_15px_pct": pct(self.body_err, 15), "median_px": med(self.body_err),
                     "median_rel_person": med(self.body_rel), "person_px_median": med(self.person_px)},
            "hands": {"keypoints": len(self.hand_err), "within_5px_pct": pct(self.hand_err, 5),
                      "within_10px_pct": pct(self.hand_err, 10), "median_px": med(self.hand_err),
                      "median_rel_hand": med(self.hand_rel), "hand_px_median": med(self.hand_px)},
            "face": {"landmarks": len(self.face_err), "within_5px_pct": pct(self.face_err, 5),
                     "median_px": med(self.face_err), "median_rel_face": med(self.face_rel)},
            "frame_set_ms_median": med(self.ms),
        }


def _diag(uv: np.ndarray) -> float:
    uv = uv[np.isfinite(uv).all(axis=1)]
    return float(np.linalg.norm(uv.max(axis=0) - uv.min(axis=0))) if len(uv) else np.nan


def evaluate(data, images_dir: Path, frames: list[int], infer, pictures: Path | None = None,
             rep: AccuracyReport | None = None, hand_crops: str = "inference") -> AccuracyReport:
    """Score ``infer`` (a FrameSetInference) on ``frames`` (consecutive) of a SimDataset; the
    scores are added to ``rep`` when given (several datasets in one report).

    ``hand_crops``: ``"inference"`` (what the service does: crops from this frame's body
    landmarks, located and re-cropped) or ``"ground-truth"``: one ``hand_keypoints`` pass on
    each visible hand's crop made from its ground-truth keypoints (``crop_from_keypoints`` at
    the service's ``hand_crop_scale``), an upper bound for crop placement; the frame set time
    then counts that pass instead of the service's hands."""
    if hand_crops not in ("inference", "ground-truth"):
        raise ValueError(f"hand_crops: 'inference' or 'ground-truth', got {hand_crops!r}")
    from appliance.bootstrap.rois import hand_rois_for_view
    from appliance.sim.playback import frame_images

    gt, vis = data.groundtruth, data.visibility
    ids = np.asarray(gt["person_ids"])
    rep = AccuracyReport() if rep is None else rep
    cams = list(data.cameras)
    for n, t in enumerate(frames):
        images = frame_images(images_dir, cams, t)
        present = np.asarray(gt["present"][t], bool)
        j3 = np.asarray(gt["joints_body25"][t], float)
        prev = frames[n - 1] if n else None
        if prev is not None:
            pp = np.asarray(gt["present"][prev], bool)
            infer.set_skeletons(np.asarray(gt["joints_body25"][prev], float)[pp], ids[pp])
        t0 = time.perf_counter()
        bodies = infer.body(images, cams)
        faces = infer.faces(images, bodies)
        if hand_crops == "ground-truth":
            hands = _hands_on_truth_crops(infer, images, cams, gt, vis, t, ids)
        else:
            rois = [hand_rois_for_view(cam, j3[present], ids[present]) for cam in cams]
            # as the service: a frame's hands are answered once its own skeletons came
            infer.set_skeletons(j3[present], ids[present])
            hands = infer.hands(images, rois, bodies, data.cameras)
        rep.ms.append(1e3 * (time.perf_counter() - t0))
        rep.frames += 1
        for v, cam in enumerate(cams):
            for p in np.flatnonzero(present):
                uv = cam.project(j3[p])
                vb = vis["body"][t, v, p]
                size = _diag(uv)
                if vb.any():
                    rep.person_px.append(size)
                    best, best_lm = None, None
                    for lm in bodies[v].landmarks:
                        e = np.linalg.norm(lm.body25[:, :2] - uv, axis=1)[vb]
                        if best is None or np.median(e) < np.median(best):
                            best, best_lm = e, lm
                    e = best if best is not None else np.full(vb.sum(), np.inf)
                    if best_lm is not None and np.median(best) < 0.1 * size:
                        from appliance.inference.body import crop_axes

                        rep.body_samples.append((best_lm.points, crop_axes(best_lm.crop), best_lm.crop.size, uv, vb))
                    rep.body_err.extend(e.tolist())
                    rep.body_rel.extend((e / size).tolist())
                    rep.body_joint.extend(np.flatnonzero(vb).tolist())
                for side in (0, 1):
                    vh = vis["hands"][t, v, p, side]
                    if not vh.any():
                        continue
                    huv = cam.project(np.asarray(gt["hands"][t, p, side], float))
                    hs = _diag(huv)
                    rep.hand_px.append(hs)
                    res = [hs_ for roi, hs_ in hands[v] if roi.person == ids[p] and roi.side == side]
                    if res and res[0]:
                        r = min(res[0], key=lambda r: np.linalg.norm(r.keypoints[0, :2] - huv[0]))
                        e = np.linalg.norm(r.keypoints[:, :2] - huv, axis=1)[vh]
                        if np.median(e) < 0.3 * hs and r.raw is not None:
                            from appliance.inference.body import crop_axes

                            rep.hand_samples.append((r.raw, crop_axes(r.crop), max(r.side_px, 1e-6), huv, vh))
                    else:
                        e = np.full(vh.sum(), np.inf)
                    rep.hand_err.extend(e.tolist())
                    rep.hand_rel.extend((e / hs).tolist())
                vf = vis["face"][t, v, p]
                if vf.sum() >= 10:
                    fuv = cam.project(np.asarray(gt["face68"][t, p], float))
                    fs = _diag(fuv)
                    cand = [np.linalg.norm(f.landmarks[:, :2] - fuv, axis=1)[vf] for f in faces[v]]
                    e = min(cand, key=np.median) if cand else np.full(vf.sum(), np.inf)
                    rep.face_err.extend(e.tolist())
                    rep.face_rel.extend((e / fs).tolist())
        if pictures is not None and n in (0, len(frames) - 1):
            _picture(pictures / f"frame{t:06d}_cam{cams[0].name}.jpg", images[0], bodies[0], hands[0], faces[0])
    return rep


def _hands_on_truth_crops(infer, images, cams, gt, vis, t: int, ids) -> list[list]:
    """Per view [(HandRoi, [HandResult])] of one ``hand_keypoints`` pass on crops made from
    the ground-truth keypoints of every visible hand (``evaluate(hand_crops="ground-truth")``)."""
    from appliance.bootstrap.rois import HandRoi
    from appliance.inference.hands import crop_from_keypoints

    present = np.flatnonzero(np.asarray(gt["present"][t], bool))
    keys, crops = [], []
    for v, cam in enumerate(cams):
        kv, cv = [], []
        for p in present:
            for side in (0, 1):
                if vis["hands"][t, v, p, side].any():
                    huv = cam.project(np.asarray(gt["hands"][t, p, side], float))
                    c = crop_from_keypoints(huv, infer.s.hand_crop_scale)
                    kv.append(HandRoi(person=int(ids[p]), side=side, center=c.center, radius=0.5 * c.size))
                    cv.append(c)
        keys.append(kv)
        crops.append(cv)
    results = infer.hands_on_crops(images, crops)
    return [[(roi, [r]) for roi, r in zip(kv, rv)] for kv, rv in zip(keys, results)]


def _picture(path: Path, image, vb, hands, faces) -> None:
    import cv2

    from appliance.skeletons import body25, hand21

    img = np.ascontiguousarray(image[..., ::-1]).copy()
    for lm in vb.landmarks:
        j = lm.body25
        for a, b in body25.PAF_PAIRS:
            cv2.line(img, tuple(int(x) for x in j[a, :2]), tuple(int(x) for x in j[b, :2]), (0, 255, 0), 2)
    for roi, hs in hands:
        x0, y0, x1, y1 = (int(v) for v in roi.box)
        cv2.rectangle(img, (x0, y0), (x1, y1), (255, 255, 0), 1)
        for r in hs[:1]:
            for a, b in hand21.EDGES:
                cv2.line(img, tuple(int(x) for x in r.keypoints[a, :2]), tuple(int(x) for x in r.keypoints[b, :2]),
                         (0, 0, 255), 1)
    for f in faces:
        for x, y in f.landmarks[:, :2]:
            cv2.circle(img, (int(x), int(y)), 1, (255, 0, 255), -1)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), img)
