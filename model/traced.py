"""Fixed-route inference steps run as TorchScript traces: the same kernels as
``WorldModel.forward``, without Python between them.

A planner rolls the candidates out under the route its probes chose
(``routing="label"``, every label the same, no logits). One such ``tiny`` step is
thousands of small ATen calls (the rounds of farthest point sampling, linear layers
over 12 288 points of width 64, autocast's casts), and on a CPU the Python around
each call costs about as much as the call: the forward's dispatch, not its
arithmetic, set the ``tiny`` replan's time. :func:`torch.jit.trace` records the
calls one forward makes and replays them from C++ with the GIL released, so the
planner's two chunk threads no longer take turns in the interpreter. The replayed
calls are the same calls on the same inputs, so the predictions are the same bits
(``tests/model/test_traced.py``, both precisions, the shipped weights).

A trace holds whatever Python decided while it was recorded, so a trace is kept per
everything that decides it: the input shapes (the attention's slices and the
batch-shared static encoding depend on them), whether the history is one
observation expanded over the batch (``WorldModel.forward``'s ``shared``), the route
(the routed expert), the precision and the dtype. Helpers that call NumPy
(:func:`~more.core.geometry.argmin_last`, :func:`~more.core.geometry.smallest_k`)
use torch's kernels while a trace records, since a trace would keep NumPy's results
as constants. A key is traced on its second call (a shape seen once runs eagerly: recording
costs about two ``tiny`` replans, and the first in a process about 1.5 s more, for
torch's imports), at most :data:`MAX_TRACES` per model, and only on a CPU, where it
was measured; anything else (another routing, mixed labels, gradients, training, a
GPU) runs the model itself.
"""

from __future__ import annotations

import threading
import warnings
import weakref
from collections.abc import Hashable
from typing import Any

import torch
from torch import Tensor, nn

from more.model.world_model import Prediction, Routing, WorldModel


class _Step(nn.Module):
    """One fixed-route step as a module to trace: its parameters are the model's."""

    def __init__(self, model: WorldModel) -> None:
        super().__init__()
        self.model = model

    def forward(self, obj_hist: Tensor, tool_hist: Tensor, labels: Tensor) -> Tensor:
        return self.model(obj_hist, tool_hist, "label", labels, False).next


class _Traces:
    """One model's traces by key, with the calls seen of keys not traced yet."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.done: dict[Hashable, Any] = {}
        self.seen: set[Hashable] = set()


MAX_TRACES = 32
"""Traces kept per model; calls of further keys run the model (a planner needs a few:
one per chunk size, shared history or not, and route)."""

_TRACES: weakref.WeakKeyDictionary[WorldModel, _Traces] = weakref.WeakKeyDictionary()
"""Per model, so every planner of one model (one per trial) shares its traces."""


def _traces(model: WorldModel) -> _Traces:
    with _REGISTRY_LOCK:
        t = _TRACES.get(model)
        if t is None:
            t = _TRACES[model] = _Traces()
        return t


_REGISTRY_LOCK = threading.Lock()


class FixedRoute:
    """``model`` behind its own call signature, with fixed-route steps traced.

    A drop-in for the model in :func:`~more.model.world_model.rollout`: calls it can
    trace (see the module docstring) replay a trace, the others go to the model.
    ``Prediction.route`` is the labels and ``logits`` None, as the model gives them.
    """

    def __init__(self, model: WorldModel) -> None:
        self.model = model

    def traceable(
        self, obj_hist: Tensor, routing: Routing, labels: Tensor | None, logits: bool
    ) -> bool:
        m = self.model
        return (
            routing == "label"
            and not logits
            and labels is not None
            and obj_hist.device.type == "cpu"
            and not m.training
            and not torch.is_grad_enabled()
            and not (m.gate is not None and m.cfg.mixes_softly)
        )

    def __call__(
        self,
        obj_hist: Tensor,
        tool_hist: Tensor,
        routing: Routing = "gate",
        labels: Tensor | None = None,
        logits: bool = True,
    ) -> Prediction:
        if not self.traceable(obj_hist, routing, labels, logits):
            return self.model(obj_hist, tool_hist, routing, labels, logits)
        assert labels is not None
        route = int(labels[0])
        if not bool((labels == route).all()):
            return self.model(obj_hist, tool_hist, routing, labels, logits)
        shared = obj_hist.shape[0] > 1 and obj_hist.stride(0) == 0
        key = (
            tuple(obj_hist.shape), tuple(tool_hist.shape), shared, route,
            self.model.precision, obj_hist.dtype, tool_hist.dtype,
        )  # fmt: skip
        traced = self._trace(key, obj_hist, tool_hist, labels)
        if traced is None:
            return self.model(obj_hist, tool_hist, routing, labels, logits)
        return Prediction(traced(obj_hist, tool_hist, labels), None, labels)

    def _trace(self, key: Hashable, obj_hist: Tensor, tool_hist: Tensor, labels: Tensor) -> Any:
        """The key's trace; None where the caller should run the model (the key's first
        call, or another thread is recording it)."""
        t = _traces(self.model)
        found = t.done.get(key)
        if found is not None:
            return found
        if key not in t.seen or len(t.done) >= MAX_TRACES:
            t.seen.add(key)
            return None
        if not t.lock.acquire(blocking=False):
            return None
        try:
            if key not in t.done:
                with warnings.catch_warnings():
                    # The tracer warns of every Python decision it records; the key
                    # holds all of them (module docstring).
                    warnings.simplefilter("ignore")
                    t.done[key] = torch.jit.trace(
                        _Step(self.model), (obj_hist, tool_hist, labels), check_trace=False
                    )
            return t.done[key]
        finally:
            t.lock.release()
