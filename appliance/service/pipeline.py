"""The offline replay pipeline: the same multi-process services as live, lossless.

    router -> replay_source -> association -> recorder (JSON lines) [+ rerun_logger (.rrd)]

With ``feedback``: association -> fitting (body only) -> feedback_renderer -> association,
the association waiting in every frame for the masks of the frame before (the same output
every run).

:func:`replay_config` builds the config (a fresh loopback port per run, ``mode = "replay"``);
:func:`run_replay` writes it next to the output and runs it under the supervisor.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from appliance.bus.session import free_local_port
from appliance.errors import ApplianceError
from appliance.service.supervisor import Supervisor


@dataclass
class ReplayResult:
    exit_code: int
    wall_s: float
    out: Path
    rrd: Path | None
    frames_written: int
    #: the recorder's figures: frames, fps (first to last frame), latency_ms_mean / _max, and
    #: ``association``: the association's (frames, step_ms_mean, feedback counts)
    stats: dict


#: Replay with feedback: frames the association may hold waiting for masks before it solves
#: without them, and seconds without any masks after the detections ended before it does;
#: large, so that only a renderer that stopped answering lets it go on (a loaded machine can
#: take seconds to fit and render a frame).
FEEDBACK_REPLAY_WAIT = 100000
FEEDBACK_REPLAY_GRACE_S = 60.0


def expected_frames(dataset: str | Path, max_frames: int = 0) -> int | None:
    """Frame count from the header of the dataset's first detection file (None if unreadable)."""
    files = sorted((Path(dataset) / "detection").glob("*.txt"))
    try:
        with files[0].open() as f:
            n = int(f.readline().split()[1])
    except (IndexError, ValueError, OSError):
        return None
    return min(n, max_frames) if max_frames else n


def replay_config(
    dataset: str | Path,
    out: str | Path,
    rrd: str | Path | None = None,
    max_frames: int = 0,
    base: dict | None = None,
    rig: str = "replay",
    log_level: str = "WARNING",
    feedback: bool = False,
) -> dict:
    """Config of a replay run. ``base`` (e.g. configs/replay.toml) may add an ``[association]``
    table and extra settings for ``[services.association]`` (module override etc.).

    ``feedback``: also run the fitting service (body only: hands and faces off) and the
    feedback renderer; the association uses the rendered masks and, in replay, waits for
    the previous frame's masks before every frame (``feedback_replay_wait`` =
    :data:`FEEDBACK_REPLAY_WAIT`), so the output does not depend on timing."""
    base = base or {}
    base_services = base.get("services", {})
    wait_for = ["association", "recorder"] + (["rerun_logger"] if rrd else [])
    if feedback:
        wait_for += ["fitting", "feedback_renderer"]
    services = {
        "router": {"module": "router"},
        "replay_source": {"dataset": str(dataset), "max_frames": int(max_frames), "wait_for": wait_for},
        "association": dict(base_services.get("association", {})),
        "recorder": {"out": str(out), "eos_from": ["association"], "sink": True},
    }
    if feedback:
        services["association"].update({"feedback": "rendered", "feedback_replay_wait": FEEDBACK_REPLAY_WAIT,
                                        "feedback_replay_grace_s": FEEDBACK_REPLAY_GRACE_S})
        services["fitting"] = {**base_services.get("fitting", {}), "hands": False, "faces": False}
        services["feedback_renderer"] = dict(base_services.get("feedback_renderer", {}))
    if rrd:
        services["rerun_logger"] = {"rrd": str(rrd), "eos_from": ["replay_source", "association"], "sink": True}
    for sec in services.values():
        sec.setdefault("log_level", log_level)
    cfg = {
        "mode": "replay",
        "bus": {"rig": rig, "endpoint": f"tcp/127.0.0.1:{free_local_port()}", "shm": True},
        "supervisor": {"status": False},
        "services": services,
    }
    for key, value in base.items():
        if key not in ("mode", "bus", "supervisor", "services"):
            cfg[key] = value
    return cfg


def run_replay(
    dataset: str | Path,
    out: str | Path,
    rrd: str | Path | None = None,
    max_frames: int = 0,
    base: dict | None = None,
    timeout_s: float = 600.0,
    log_level: str = "WARNING",
    feedback: bool = False,
) -> ReplayResult:
    """Run the replay pipeline (``feedback``: see :func:`replay_config`); the services'
    messages (``log_level`` and up) go to stderr."""
    t0 = time.perf_counter()
    out = Path(out)
    if out.is_dir():
        raise ApplianceError(f"{out}: is a folder; give the output file's path (e.g. {out / 'skeletons.jsonl'})")
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.exists():
        out.unlink()
    cfg = replay_config(dataset, out, rrd, max_frames, base, log_level=log_level, feedback=feedback)
    cfg_path = out.with_name(out.name + ".replay-config.json")
    stats_path = out.with_name(out.name + ".replay-stats.json")
    assoc_stats_path = out.with_name(out.name + ".association-stats.json")
    cfg["services"]["recorder"]["stats_out"] = str(stats_path)
    cfg["services"]["association"].setdefault("stats_out", str(assoc_stats_path))
    cfg_path.write_text(json.dumps(cfg, indent=2))
    stats: dict = {}
    try:
        code = Supervisor(cfg, cfg_path, replay=True).run_replay(timeout_s)
        if stats_path.exists():
            stats = json.loads(stats_path.read_text())
        if assoc_stats_path.exists():
            stats["association"] = json.loads(assoc_stats_path.read_text())
    finally:
        cfg_path.unlink(missing_ok=True)
        stats_path.unlink(missing_ok=True)
        assoc_stats_path.unlink(missing_ok=True)
    frames = 0
    if code == 0 and out.exists():
        expected = expected_frames(dataset, max_frames)
        with out.open() as f:
            frames = max(0, sum(1 for _ in f) - 1)
        if expected is not None and frames != expected:
            print(f"replay: only {frames} of {expected} frames came out (see the errors above)", file=sys.stderr)
            code = 1
    elif out.exists():
        with out.open() as f:
            frames = max(0, sum(1 for _ in f) - 1)
    return ReplayResult(code, time.perf_counter() - t0, out, Path(rrd) if rrd else None, frames, stats)
