"""``appliance bench inference``: the networks' cost per role and batch, and per frame set.

Per role, the median time of one run against the batch size (random inputs of the role's
input size, on the providers this onnxruntime has); then the time of all inference for one
frame set: a rendered studio frame set (``--data DIR`` of ``appliance sim --images``, else 2
frames of the studio -- 2 people, 6 views, 1024x1024 -- rendered into a temporary folder),
body crops from the skeletons, faces from the body crops, hand RoIs of both hands of both
people, refinement pass included: what the inference service runs per frame set. Wall-clock
and process CPU time are both reported (the CPU time says what an unloaded machine would
take when the machine is shared). ``--json`` keys: ``providers``, ``frame_set_ms_median``,
``frame_set_cpu_ms_median``, ``crops`` (per role, per frame set), ``frame_set_where`` (per
role: crops, wall and CPU ms of its network runs per frame set; ``pre_post_processing``: the
rest, i.e. cropping, decoding and grouping in Python), ``frame_sets_per_s`` (1000 / the
median: the issue's GPU figure, one frame set after the other), ``roles`` {role: {batch: ms}},
``device``, ``threads``, ``load_average`` (1, 5, 15 min: figures taken on a loaded machine
are not the machine's own); under ``torch_cuda`` also ``cuda_graphs`` {role: {on, captured
batch sizes, failures}} (``--cuda-graphs off``: node by node); ``crops_cut_on`` {role: "opencv"
or "torch:<device>"} (``--gpu-crops off``: OpenCV under tensorrt / cuda too).
"""

from __future__ import annotations

import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np


def register(sub, groups) -> None:
    p = groups["bench"].add_parser("inference", help="per-role batch timings and one 2-person 6-view frame set",
                                   description=__doc__)
    p.add_argument("--data", default=None, help="dataset with images (default: render 2 studio frames)")
    p.add_argument("--repeat", type=int, default=5, help="frame sets timed (default 5)")
    p.add_argument("--batches", default="1,2,4,8,12,24", help="batch sizes per role (default 1,2,4,8,12,24)")
    p.add_argument("--providers", default="auto", help="auto or a comma list of tensorrt,cuda,torch_cuda,cpu,torch_cpu")
    p.add_argument("--threads", type=int, default=0, help="intra-op threads (0: ONNX Runtime default)")
    p.add_argument("--cuda-graphs", choices=("on", "off"), default="on",
                   help="torch_cuda: run each batch size as a captured CUDA graph (default on)")
    p.add_argument("--gpu-crops", choices=("on", "off"), default="on",
                   help="tensorrt / cuda: cut the crops on the GPU with PyTorch (default on)")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="an inference setting for this run (repeatable; names and defaults: the inference "
                        "service's settings, e.g. hand_keypoint_views=2)")
    p.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    p.set_defaults(func=run)


def _device() -> str:
    try:
        import onnxruntime as ort

        dev = ort.get_device()
    except Exception:  # noqa: BLE001
        dev = "?"
    return f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, onnxruntime device {dev}"


def run(args) -> int:
    from appliance.bootstrap.rois import hand_rois_for_view
    from appliance.commands._common import inference_settings, print_figures
    from appliance.inference.engine import EngineConfig, where_models_run
    from appliance.inference.frameset import FrameSetInference, load_role_models
    from appliance.sim.export import load_sim_dataset

    cfg = EngineConfig(providers="auto" if args.providers == "auto" else args.providers.split(","), threads=args.threads,
                       cuda_graphs=args.cuda_graphs == "on", gpu_crops=args.gpu_crops == "on")
    models = load_role_models(cfg)
    roles = {}
    for role, m in models.items():
        c, h, w = m.input_chw
        roles[role] = {}
        for b in (int(x) for x in args.batches.split(",")):
            x = np.random.default_rng(0).uniform(0, 1, (b, c, h, w)).astype(np.float32)
            m.run(x)
            ts = []
            for _ in range(3):
                t0 = time.perf_counter()
                m.run(x)
                ts.append(1e3 * (time.perf_counter() - t0))
            roles[role][str(b)] = round(float(np.median(ts)), 2)
    tmp = None
    if args.data is None:
        from appliance.commands.sim import generate

        tmp = tempfile.TemporaryDirectory(prefix="appliance-bench-inference-")
        generate("studio", tmp.name, frames=2, seed=0, images=True)
        data_dir = Path(tmp.name)
    else:
        data_dir = Path(args.data)
    from appliance.errors import ApplianceError
    from appliance.sim.playback import frame_images, rendered_images

    data = load_sim_dataset(data_dir)
    images_dir = rendered_images(data_dir)
    if images_dir is None:
        raise ApplianceError(f"{data_dir / 'images'}: no rendered images of this dataset (make it with "
                             "`appliance sim ... --images`)")
    cams = list(data.cameras)
    gt = data.groundtruth
    t = 1
    images = frame_images(images_dir, cams, t)
    present = np.asarray(gt["present"][t], bool)
    ids = np.asarray(gt["person_ids"])[present]
    j_prev = np.asarray(gt["joints_body25"][t - 1], float)[present]
    j_now = np.asarray(gt["joints_body25"][t], float)[present]
    infer = FrameSetInference(models, inference_settings(args.set))
    rois = [hand_rois_for_view(c, j_now, ids) for c in cams]
    wall, cpu, crops = [], [], {}
    spent = {role: {"wall": [], "cpu": []} for role in models}
    for k in range(args.repeat + 1):
        infer.set_skeletons(j_prev, ids)
        for m in models.values():
            m.times.ms.clear()
            m.spent.update(wall_s=0.0, cpu_s=0.0, crops=0)
        t0, c0 = time.perf_counter(), time.process_time()
        bodies = infer.body(images, cams)
        infer.faces(images, bodies)
        infer.hands(images, rois, bodies, data.cameras)
        if k:                                    # the first one warms up
            wall.append(1e3 * (time.perf_counter() - t0))
            cpu.append(1e3 * (time.process_time() - c0))
            for role, m in models.items():
                spent[role]["wall"].append(1e3 * m.spent["wall_s"])
                spent[role]["cpu"].append(1e3 * m.spent["cpu_s"])
        crops = {role: int(m.spent["crops"]) for role, m in models.items()}
    # where the time of a frame set goes: each role's network runs, and the rest (crops,
    # decoding, regressors, grouping: the Python around the networks)
    where = {role: {"crops": crops[role], "wall_ms": round(float(np.median(v["wall"])), 1),
                    "cpu_ms": round(float(np.median(v["cpu"])), 1)} for role, v in spent.items()}
    nets_wall = np.sum([v["wall"] for v in spent.values()], axis=0)
    nets_cpu = np.sum([v["cpu"] for v in spent.values()], axis=0)
    where["pre_post_processing"] = {"wall_ms": round(float(np.median(np.asarray(wall) - nets_wall)), 1),
                                    "cpu_ms": round(float(np.median(np.asarray(cpu) - nets_cpu)), 1)}
    if tmp is not None:
        tmp.cleanup()
    res = {"providers": sorted({m.provider for m in models.values()}),
           "frame_set_ms_median": round(float(np.median(wall)), 1),
           "frame_set_cpu_ms_median": round(float(np.median(cpu)), 1),
           "frame_sets_per_s": round(1e3 / float(np.median(wall)), 2),
           "frame_set": {"people": int(present.sum()), "views": len(cams),
                         "image": f"{cams[0].width}x{cams[0].height}"},
           "crops": crops, "frame_set_where": where, "roles": roles, "device": _device(),
           "threads": args.threads, "load_average": [round(x, 2) for x in os.getloadavg()]}
    res.update(where_models_run(models))
    print_figures(res, args.json, title=None if args.json else "bench inference")
    return 0
