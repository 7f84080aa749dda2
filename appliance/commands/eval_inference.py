"""``appliance eval inference``: the real networks on rendered studio frames vs the ground truth.

Needs a dataset with images (``appliance sim --scene studio --images --out DIR``) and the
installed models (``appliance models install``). Runs the inference service's frame set code
over consecutive frames (see appliance.evaluation.inference_accuracy for the protocol) and
prints: body joints within 10 / 15 px, hand keypoints within 5 / 10 px, face landmarks
within 5 px, median errors in px and relative to the person / hand / face size, and the
median time per frame set. ``--pictures DIR`` writes annotated frames. ``--json`` keys:
``frames``, ``body``, ``hands``, ``face``, ``frame_set_ms_median``, ``providers``,
``crops_per_frame_set`` (per role, the mean number of crops its network ran on). ``--set
NAME=VALUE`` changes an inference setting for the run (the service's names).
``--hand-crops ground-truth`` scores the hand network on crops made from the ground-truth
hand keypoints instead (one pass, no locate): how far better crop placement could go.
"""

from __future__ import annotations

from pathlib import Path


def register(sub, groups) -> None:
    p = groups["eval"].add_parser("inference", help="real models on rendered frames: 2D errors vs ground truth",
                                  description=__doc__)
    p.add_argument("--data", required=True, nargs="+",
                   help="dataset folder(s) written by appliance sim --images (several: one report over all)")
    p.add_argument("--frames", type=int, default=30, help="consecutive frames from the first (default 30)")
    p.add_argument("--start", type=int, default=0, help="first frame (default 0)")
    p.add_argument("--providers", default="auto", help="auto or a comma list of tensorrt,cuda,torch_cuda,cpu,torch_cpu")
    p.add_argument("--threads", type=int, default=0, help="intra-op threads (0: ONNX Runtime default)")
    p.add_argument("--pictures", default=None, help="write annotated first/last frames of camera 0 here")
    p.add_argument("--hand-crops", choices=("inference", "ground-truth"), default="inference",
                   help="inference (default: the service's crops) or ground-truth: one hand_keypoints pass on crops "
                        "made from the ground-truth keypoints, the bound that better crop placement could reach")
    p.add_argument("--hand-crop-scale", type=float, default=None,
                   help="hand crop side / keypoint box side (default: the inference service's hand_crop_scale, 1.6)")
    p.add_argument("--fit-mapping", action="store_true",
                   help="also print the BODY25 / hand regressor tables fitted on these datasets (fit on other seeds "
                        "than the scored one)")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="an inference setting for this run (repeatable; names and defaults: the inference "
                        "service's settings, e.g. hand_keypoint_views=2)")
    p.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    p.set_defaults(func=run)


def run(args) -> int:
    from appliance.commands._common import inference_settings, print_figures
    from appliance.errors import ApplianceError
    from appliance.evaluation.inference_accuracy import evaluate
    from appliance.inference.engine import EngineConfig
    from appliance.inference.frameset import FrameSetInference, InferenceSettings, load_role_models
    from appliance.sim.export import load_sim_dataset
    from appliance.sim.playback import rendered_images

    sets = []
    for folder in args.data:
        data = load_sim_dataset(folder)
        images = rendered_images(folder)
        if images is None:
            raise ApplianceError(f"{Path(folder) / 'images'}: no rendered images of this dataset (make it with "
                                 "`appliance sim ... --images`)")
        sets.append((data, images))
    cfg = EngineConfig(providers="auto" if args.providers == "auto" else args.providers.split(","), threads=args.threads)
    models = load_role_models(cfg)
    settings = inference_settings(args.set)
    if args.hand_crop_scale is not None:
        if not args.hand_crop_scale > 0:
            raise ApplianceError(f"--hand-crop-scale must be > 0, got {args.hand_crop_scale}")
        settings.hand_crop_scale = args.hand_crop_scale
    rep = None
    for m in models.values():
        m.spent.update(crops=0)
    for k, (data, images) in enumerate(sets):
        frames = list(range(args.start, min(data.num_frames, args.start + args.frames)))
        # a fresh tracking state per dataset (their people and cameras differ)
        rep = evaluate(data, images, frames, FrameSetInference(models, settings),
                       Path(args.pictures) if args.pictures and k == 0 else None, rep, args.hand_crops)
    res = rep.summary()
    res["providers"] = {role: m.provider for role, m in models.items()}
    # crops each role's network ran on, per frame set (the cost side of the settings)
    res["crops_per_frame_set"] = {role: round(m.spent["crops"] / max(res["frames"], 1), 2) for role, m in models.items()}
    if args.fit_mapping:
        from appliance.skeletons import body25, hand21

        body_reg, hand_reg = rep.fitted_mapping()
        res["mapping"] = {"body": {"weights": body_reg.weights, "offsets": body_reg.offsets.round(4).tolist()},
                          "hands": {"weights": hand_reg.weights, "offsets": hand_reg.offsets.round(4).tolist()}}
        if not args.json:
            print("BODY25 regressor (sources, weights, offsets):\n" + body_reg.table(body25.JOINT_NAMES))
            print("hand regressor (sources, weights, offsets):\n" + hand_reg.table(hand21.JOINT_NAMES))
    if args.json:
        print_figures(res, True)
        return 0
    b, h, f = res["body"], res["hands"], res["face"]
    print(f"{res['frames']} frames x {len(sets[0][0].cameras)} views, providers {sorted(set(res['providers'].values()))}")
    print(f"body  {b['joints']:6d} visible joints: {b['within_10px_pct']} % within 10 px, {b['within_15px_pct']} % "
          f"within 15 px, median {b['median_px']} px = {b['median_rel_person']} of the person ({b['person_px_median']} px)")
    print(f"hands {h['keypoints']:6d} visible keypoints: {h['within_5px_pct']} % within 5 px, {h['within_10px_pct']} % "
          f"within 10 px, median {h['median_px']} px = {h['median_rel_hand']} of the hand ({h['hand_px_median']} px)")
    print(f"face  {f['landmarks']:6d} visible landmarks: {f['within_5px_pct']} % within 5 px, median {f['median_px']} px "
          f"= {f['median_rel_face']} of the face")
    print(f"time  {res['frame_set_ms_median']} ms per frame set (median)")
    return 0
