"""One batch per role: requests (an image crop each) from every view of a frame set.

A :class:`RoleBatch` collects requests ``(image, crop)`` of one role, runs them through the
role's model in batches of at most ``max_batch`` (one batch per frame set in the usual case)
and hands each request its own decoded result, in submission order. Batch sizes and run
times are kept on the model (:class:`appliance.inference.engine.BatchTimes`) for the
heartbeat and the benchmark.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from appliance.inference.crops import Crop, extract_many


class RoleBatch:
    """Requests of one role for one frame set.

    Args:
        model: an :class:`appliance.inference.engine.Model` (or anything with ``run`` and
            ``input_chw``); value_range: the network's input range.
        decode: callable(outputs dict, crops list, metas list) -> list of results, one per crop.
        max_batch: largest batch sent to the model.
    """

    def __init__(self, model, decode: Callable, value_range=(0.0, 1.0), max_batch: int = 32):
        self.model, self.decode, self.value_range, self.max_batch = model, decode, value_range, max(1, int(max_batch))
        self.requests: list[tuple[np.ndarray, Crop, object]] = []

    def submit(self, image: np.ndarray, crop: Crop, meta=None) -> int:
        """Queue one crop of ``image`` (RGB uint8); returns its index in :meth:`run`'s result."""
        self.requests.append((image, crop, meta))
        return len(self.requests) - 1

    def __len__(self) -> int:
        return len(self.requests)

    def run(self) -> list:
        """Results of every submitted request, in submission order; clears the queue."""
        reqs, self.requests = self.requests, []
        if not reqs:
            return []
        S = self.model.input_chw[1]
        out = []
        for i in range(0, len(reqs), self.max_batch):
            part = reqs[i:i + self.max_batch]
            pairs = [(img, c) for img, c, _ in part]
            if hasattr(self.model, "run_crops"):      # an engine Model: it cuts the crops where it runs
                outputs = self.model.run_crops(pairs, self.value_range)
            else:
                outputs = self.model.run(extract_many(pairs, S, self.value_range))
            out.extend(self.decode(outputs, [c for _, c, _ in part], [m for _, _, m in part]))
        return out
