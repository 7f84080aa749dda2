"""ONNX Runtime sessions: providers from the config, checks at start-up, timings per batch.

Providers, in the order asked for: ``tensorrt`` (fp16, engine cache on disk, one optimisation
profile covering batch 1..``max_batch``), ``cuda``, ``cpu``. ``providers = "auto"`` takes the
ones this ONNX Runtime build has, in that order; an explicit list is a demand: a provider of
the list that the build lacks stops the start-up (:class:`ProviderError`), and so does a
session whose first provider is not the first one asked for (ONNX Runtime falls back to the
CPU silently when, e.g., the CUDA libraries are missing). :attr:`Model.provider` is what a
model really runs on (``session.get_providers()[0]``), logged and put in the heartbeat.

The GPU PC needs the ``onnxruntime-gpu`` build (``pip install -e ".[gpu]"`` after removing
``onnxruntime``) plus CUDA / TensorRT libraries. Where PyTorch with CUDA is there but not
``onnxruntime-gpu``, ``torch_cuda`` runs the same ONNX files with PyTorch on the GPU (fp16 with
``fp16``; appliance.inference.torch_graph): "auto" takes it after ``tensorrt`` and ``cuda``
and before ``cpu``; ``torch_cpu`` (PyTorch on the CPU, slower than ``cpu``) only when demanded.

A model file is checked before its session is made: it must exist, match its SHA-256 (from
the models manifest, or given) and take a ``(batch, C, H, W)`` input of the expected size;
each failure raises :class:`ModelError` naming the file.
"""

from __future__ import annotations

import logging
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from appliance.errors import ApplianceError

log = logging.getLogger("appliance.inference")

PROVIDER_NAMES = {"tensorrt": "TensorrtExecutionProvider", "cuda": "CUDAExecutionProvider",
                  "cpu": "CPUExecutionProvider"}
SHORT = {v: k for k, v in PROVIDER_NAMES.items()}
#: the providers that run a model with PyTorch instead of ONNX Runtime
TORCH_PROVIDERS = ("torch_cuda", "torch_cpu")


class ModelError(ApplianceError):
    """A model file is missing, corrupt or of the wrong shape (the message names the file)."""


class ProviderError(ApplianceError):
    """The config demands an execution provider this ONNX Runtime does not have."""


@dataclass
class EngineConfig:
    """Settings shared by every session.

    providers: "auto" or a list of "tensorrt" / "cuda" / "torch_cuda" / "cpu" / "torch_cpu"
    (a demand, in order).
    threads: intra-op threads per session (0: ONNX Runtime's default, one per core).
    max_batch: largest batch (TensorRT profile max); trt_cache: engine cache folder.
    fp16: TensorRT fp16 kernels.
    spin: let ONNX Runtime's worker threads busy-wait between ops (faster on an idle machine,
    CPU burnt for nothing on a shared one; off by default).
    cuda_graphs: ``torch_cuda`` runs each batch size as a captured CUDA graph (on by default;
    appliance.inference.torch_graph); no effect on the other providers.
    gpu_crops: under ``tensorrt`` / ``cuda``, where PyTorch sees the GPU, the crops are cut on it
    (appliance.inference.torch_graph.cut_crops) and handed to ONNX Runtime in GPU memory (I/O
    binding) instead of being cut on the CPU and copied over (on by default; a failure goes
    back to the CPU crops for that model, with a warning).
    """

    providers: str | list[str] = "auto"
    threads: int = 0
    max_batch: int = 32
    trt_cache: str = ".cache/trt"
    fp16: bool = True
    spin: bool = False
    cuda_graphs: bool = True
    gpu_crops: bool = True


def available_providers() -> list[str]:
    """ONNX Runtime's providers, then the PyTorch ones (appliance.inference.torch_graph)."""
    import onnxruntime as ort

    from appliance.inference.torch_graph import torch_providers

    return [SHORT.get(p, p) for p in ort.get_available_providers()] + torch_providers()


def resolve_providers(cfg: EngineConfig) -> list[str]:
    """The short provider names to ask for, in order (raises ProviderError on a missing demand)."""
    have = available_providers()
    if cfg.providers == "auto":
        gpu = [p for p in ("tensorrt", "cuda") if p in have]
        if gpu:
            return gpu + ["cpu"]
        return ["torch_cuda"] if "torch_cuda" in have else ["cpu"]
    asked = [cfg.providers] if isinstance(cfg.providers, str) else list(cfg.providers)
    for p in asked:
        if p not in PROVIDER_NAMES and p not in TORCH_PROVIDERS:
            raise ProviderError(f"unknown execution provider {p!r} (known: "
                                f"{sorted([*PROVIDER_NAMES, *TORCH_PROVIDERS])}, or \"auto\")")
        if p not in have:
            raise ProviderError(f"execution provider {p!r} is demanded by the config but this machine has only "
                                f"{have} (tensorrt, cuda: install the gpu extra, onnxruntime-gpu, on the GPU PC; "
                                "torch_cuda: PyTorch with CUDA and an NVIDIA driver)")
    return asked


def _provider_options(p: str, cfg: EngineConfig, input_name: str, chw: tuple[int, int, int]):
    if p == "tensorrt":
        Path(cfg.trt_cache).mkdir(parents=True, exist_ok=True)
        c, h, w = chw
        return (PROVIDER_NAMES[p], {
            "trt_fp16_enable": bool(cfg.fp16), "trt_engine_cache_enable": True,
            "trt_engine_cache_path": str(cfg.trt_cache), "trt_timing_cache_enable": True,
            "trt_profile_min_shapes": f"{input_name}:1x{c}x{h}x{w}",
            "trt_profile_opt_shapes": f"{input_name}:{max(1, cfg.max_batch // 2)}x{c}x{h}x{w}",
            "trt_profile_max_shapes": f"{input_name}:{cfg.max_batch}x{c}x{h}x{w}"})
    return PROVIDER_NAMES[p]


def where_models_run(models: dict) -> dict:
    """What the heartbeat and ``bench inference`` say of ``models`` ({role: Model}) beyond their
    providers: ``crops_cut_on`` {role: Model.crops_cut_on} and, where any model has CUDA graphs
    asked for, ``cuda_graphs`` {role: Model.cuda_graphs()}."""
    out = {}
    graphs = {role: g for role, m in models.items() if (g := m.cuda_graphs()) is not None}
    if graphs:
        out["cuda_graphs"] = graphs
    out["crops_cut_on"] = {role: m.crops_cut_on for role, m in models.items()}
    return out


def _torch_sees_cuda() -> bool:
    """PyTorch is installed and sees a CUDA device (torch imported only where a driver is)."""
    from appliance.inference.torch_graph import torch_providers

    return "torch_cuda" in torch_providers()


def check_model_file(path: str | Path, sha256: str | None) -> Path:
    """Raise ModelError unless ``path`` exists and (when given) has SHA-256 ``sha256``."""
    from appliance.inference.models import sha256_file

    p = Path(path)
    if not p.is_file():
        raise ModelError(f"{p}: model file not found (run `appliance models install`, or fix the path in the config)")
    if sha256:
        got = sha256_file(p)
        if got != sha256:
            raise ModelError(f"{p}: SHA-256 {got[:16]}... differs from the expected {sha256[:16]}... "
                             "(corrupt or replaced file; run `appliance models install --force`)")
    return p


@dataclass
class BatchTimes:
    """Run times (ms) per batch size."""

    ms: dict[int, list[float]] = field(default_factory=lambda: defaultdict(list))

    def add(self, batch: int, ms: float) -> None:
        lst = self.ms[batch]
        lst.append(ms)
        if len(lst) > 200:
            del lst[:100]

    def summary(self) -> dict[str, float]:
        """{batch: median ms} (string keys, for JSON)."""
        return {str(b): round(float(np.median(v)), 2) for b, v in sorted(self.ms.items()) if v}


class Model:
    """One ONNX model in an ONNX Runtime session.

    Args:
        name: a label for logs; path: the .onnx file; sha256: expected checksum (None: unchecked).
        input_chw: expected (C, H, W) of the image input (None: any); cfg: EngineConfig.
    """

    def __init__(self, name: str, path: str | Path, sha256: str | None = None,
                 input_chw: tuple[int, int, int] | None = None, cfg: EngineConfig | None = None):
        import onnxruntime as ort

        self.name = name
        self.cfg = cfg or EngineConfig()
        self.path = check_model_file(path, sha256)
        so = ort.SessionOptions()
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.log_severity_level = 3
        if self.cfg.threads:
            so.intra_op_num_threads = int(self.cfg.threads)
        so.add_session_config_entry("session.intra_op.allow_spinning", "1" if self.cfg.spin else "0")
        asked = resolve_providers(self.cfg)
        try:
            probe = ort.InferenceSession(str(self.path), sess_options=so, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own classes
            raise ModelError(f"{self.path}: not a readable ONNX model ({exc})") from exc
        inp = probe.get_inputs()
        if len(inp) != 1 or len(inp[0].shape) != 4:
            raise ModelError(f"{self.path}: expected one (batch, C, H, W) input, got "
                             f"{[(i.name, i.shape) for i in inp]}")
        self.input_name = inp[0].name
        chw = tuple(inp[0].shape[1:])
        if not all(isinstance(d, int) for d in chw):
            raise ModelError(f"{self.path}: input {self.input_name} has a symbolic size {inp[0].shape[1:]} "
                             "(channels, height and width must be fixed)")
        if input_chw is not None and tuple(input_chw) != chw:
            raise ModelError(f"{self.path}: input {self.input_name} is {chw} (C, H, W) but the role expects "
                             f"{tuple(input_chw)}")
        self.input_chw: tuple[int, int, int] = chw  # type: ignore[assignment]
        self.fixed_batch = inp[0].shape[0] if isinstance(inp[0].shape[0], int) else None
        if asked == ["cpu"]:
            self.session = probe
        elif asked[0] in TORCH_PROVIDERS:
            from appliance.inference.torch_graph import TorchSession

            self.session = TorchSession(self.path, asked[0], self.cfg.fp16, self.cfg.cuda_graphs)
        else:
            provs = [_provider_options(p, self.cfg, self.input_name, chw) for p in asked if p not in TORCH_PROVIDERS]
            self.session = ort.InferenceSession(str(self.path), sess_options=so, providers=provs)
        got = self.session.get_providers()
        self.provider = SHORT.get(got[0], got[0])
        if self.provider != asked[0]:
            raise ProviderError(f"{self.path}: asked for {asked[0]} but ONNX Runtime runs it on {self.provider} "
                                f"(session providers {got}); check the CUDA / TensorRT installation")
        self.output_names = [o.name for o in probe.get_outputs()]
        #: where :meth:`run_crops` cuts crops for an ONNX Runtime session: a torch device ("cuda"
        #: under tensorrt / cuda with ``gpu_crops``), or None: OpenCV on the CPU
        self.crop_device: str | None = None
        if self.cfg.gpu_crops and self.provider in ("tensorrt", "cuda") and _torch_sees_cuda():
            self.crop_device = "cuda"
        #: why cutting on the device was given up ("error"), empty while it works
        self.crop_failures: list[str] = []
        self.times = BatchTimes()
        #: running totals of :meth:`run`: wall seconds, process CPU seconds (all threads), crops
        self.spent = {"wall_s": 0.0, "cpu_s": 0.0, "crops": 0}
        log.info("model %s: %s on %s, input %s", name, self.path.name, self.provider, chw)

    def cuda_graphs(self) -> dict | None:
        """Under ``torch_cuda`` with graphs asked for: ``{"on": bool, "captured": [batch sizes],
        "failures": [why they were turned off]}``; None elsewhere."""
        graph = getattr(self.session, "graph", None)
        if graph is None or not (graph.cuda_graphs or graph.graph_failures):
            return None
        return {"on": graph.cuda_graphs, "captured": sorted(graph.graphs), "failures": list(graph.graph_failures)}

    def run(self, x: np.ndarray) -> dict[str, np.ndarray]:
        """Outputs for a (B, C, H, W) float32 batch (split when the model has a fixed batch)."""
        x = np.ascontiguousarray(x, dtype=np.float32)
        if x.ndim != 4 or tuple(x.shape[1:]) != self.input_chw:
            raise ValueError(f"{self.name}: batch of shape {x.shape}, expected (B, {self.input_chw})")
        if len(x) == 0:
            return {n: np.zeros((0,)) for n in self.output_names}
        t0, c0 = time.perf_counter(), time.process_time()
        if self.fixed_batch and len(x) != self.fixed_batch:
            parts = [self.session.run(None, {self.input_name: x[i:i + 1]}) for i in range(len(x))]
            outs = [np.concatenate([p[k] for p in parts]) for k in range(len(self.output_names))]
        else:
            outs = self.session.run(None, {self.input_name: x})
        return self._spent(len(x), t0, c0, outs)

    def run_crops(self, requests: list, value_range=(0.0, 1.0)) -> dict[str, np.ndarray]:
        """Outputs for ``(image, crop)`` requests (RGB uint8 images, appliance.inference.crops.
        Crop), cut out to the model's input where :attr:`crops_cut_on` says: by the torch
        providers on their device (appliance.inference.torch_graph, each image sent there
        once); under tensorrt / cuda with ``gpu_crops`` on the GPU with PyTorch, bound to the
        ONNX Runtime session in GPU memory; else on the CPU with OpenCV
        (appliance.inference.crops.extract_many) and run as :meth:`run`. Cutting on a device
        counts as the run's time (:attr:`spent`), with OpenCV it does not."""
        from appliance.inference.crops import extract_many

        if requests and not self.fixed_batch:
            t0, c0 = time.perf_counter(), time.process_time()
            if hasattr(self.session, "run_crops"):
                return self._spent(len(requests), t0, c0, self.session.run_crops(requests, value_range))
            if self.crop_device is not None:
                try:
                    return self._spent(len(requests), t0, c0, self._run_bound(requests, value_range))
                except Exception as exc:  # noqa: BLE001 - any failure: the CPU crops from now on
                    self.crop_failures.append(f"{type(exc).__name__}: {exc}")
                    log.warning("model %s: crops on %s failed (%s: %s); cutting them on the CPU from now on",
                                self.name, self.crop_device, type(exc).__name__, exc)
                    self.crop_device = None
        return self.run(extract_many(requests, self.input_chw[1], value_range))

    @property
    def crops_cut_on(self) -> str:
        """Where :meth:`run_crops` cuts the crops: "torch:<device>" or "opencv" (the CPU)."""
        graph = getattr(self.session, "graph", None)
        if graph is not None:
            return f"torch:{graph.device.type}"
        return f"torch:{self.crop_device}" if self.crop_device else "opencv"

    def _run_bound(self, requests: list, value_range) -> list[np.ndarray]:
        """The ONNX Runtime session on crops cut on :attr:`crop_device` and bound in its memory."""
        import torch

        from appliance.inference.torch_graph import cut_crops

        x = cut_crops(requests, self.input_chw, value_range, self.crop_device)
        if x.device.type == "cuda":
            torch.cuda.current_stream(x.device).synchronize()   # ONNX Runtime reads it on its own stream
        binding = self.session.io_binding()
        binding.bind_input(self.input_name, x.device.type, x.device.index or 0, np.float32, tuple(x.shape),
                           x.data_ptr())
        for name in self.output_names:
            binding.bind_output(name)
        self.session.run_with_iobinding(binding)
        return binding.copy_outputs_to_cpu()

    def _spent(self, n: int, t0: float, c0: float, outs: list) -> dict[str, np.ndarray]:
        wall = time.perf_counter() - t0
        self.times.add(n, 1e3 * wall)
        self.spent["wall_s"] += wall
        self.spent["cpu_s"] += time.process_time() - c0
        self.spent["crops"] += n
        return dict(zip(self.output_names, outs))
