"""Fixed-route inference steps run as TorchScript traces: the same kernels as
``WorldModel.forward``, without Python between them.

A planner rolls the candidates out under the route its probes chose
(``routing="label"``, every label the same, no logits). One such ``tiny`` step is
thousands of small ATen calls (the rounds of farthest point sampling, linear layers
over 12 288 points of width 64, autocast's casts), and on a CPU the interpreter around
each call holds the GIL, so the planner's two chunk threads took turns in it.
:func:`torch.jit.trace` records the calls one forward makes and replays them from
C++, with the GIL released except in the two NumPy kernels below (which release it
inside NumPy). The replayed calls are the same calls on the same inputs, so the
predictions are the same bits (``tests/model/test_traced.py``, both precisions, the
shipped weights).

A trace holds whatever Python decided while it was recorded, so a trace is kept per
everything that decides it: the input shapes (the attention's slices and the
batch-shared static encoding depend on them), whether the history is one
observation expanded over the batch (``WorldModel.forward``'s ``shared``), the route
(the routed expert), the precision, the dtype and where float32 linear layers run
(:func:`~more.model.encoders.onednn_linear_on`); the model's parameters, buffers and
config are checked on every call, and a change drops its traces. The NumPy kernels
(:func:`~more.core.geometry.argmin_last`, :func:`~more.core.geometry.smallest_k`) are
registered ops, which a trace records and replays on its inputs (a plain NumPy call
would be kept as a constant). A key is traced on its second call (a shape seen once
runs eagerly: recording costs about two ``tiny`` replans, and the first in a process
about 1.5 s more, for torch's imports), at most :data:`MAX_TRACES` per model, and only
on a CPU, where it was measured. Anything else runs the model itself: another routing,
mixed labels, logits, gradients, training, a GPU, a caller's autocast (its regions
that turn autocast off are not in a trace), and a key whose recording failed.

torch 2.13 marks :func:`torch.jit.trace` deprecated in favour of ``torch.compile`` and
``torch.export``. Neither serves here: ``torch.compile`` took 67 s to compile one
``tiny`` step on this project's 2-core CPU, ran it no faster than the model (40 against
40-43 ms, the trace 32 ms, batch 24, one thread) and not in the same bits, and an
exported program runs its calls one by one from Python again. A torch without
``torch.jit.trace`` fails every recording, so the model runs everything, untraced.
"""

from __future__ import annotations

import sys
import threading
import warnings
import weakref
from collections.abc import Hashable
from typing import Any

import torch
from torch import Tensor, nn

from more.model import encoders
from more.model.world_model import Prediction, Routing, WorldModel, shares_history


class _Step(nn.Module):
    """One fixed-route step as a module to trace: its parameters are the model's."""

    def __init__(self, model: WorldModel) -> None:
        super().__init__()
        self.model = model

    def forward(self, obj_hist: Tensor, tool_hist: Tensor, labels: Tensor) -> Tensor:
        return self.model(obj_hist, tool_hist, "label", labels, False).next


class _Traces:
    """One model's traces by key, with the keys seen once and those whose recording
    failed, for the parameters and config of ``fingerprint``."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.done: dict[Hashable, Any] = {}
        self.seen: set[Hashable] = set()
        self.failed: set[Hashable] = set()
        self.fingerprint: tuple[object, ...] = ()


def _fingerprint(model: WorldModel) -> tuple[object, ...]:
    """What a trace holds of the model besides its inputs: its tensors (replaced, not
    updated in place: a trace sees in-place updates) and its config."""
    tensors = (*model.parameters(), *model.buffers())
    return (id(model.cfg), *((id(x), x.data_ptr()) for x in tensors))


warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)
"""The tracer warns of every Python decision it records; the key holds them all."""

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
    ``Prediction.route`` is the labels (None for a model without a gate) and ``logits``
    None, as the model gives them.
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
            and not torch.is_autocast_enabled("cpu")
            and not m.mixes
            and labels.numel() > 0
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
        key = (
            tuple(obj_hist.shape), tuple(tool_hist.shape), shares_history(obj_hist), route,
            self.model.precision, obj_hist.dtype, tool_hist.dtype, encoders.onednn_linear_on(),
        )  # fmt: skip
        traced = self._trace(key, obj_hist, tool_hist, labels)
        if traced is None:
            return self.model(obj_hist, tool_hist, routing, labels, logits)
        # The model reports no route where it has no gate.
        route_out = labels if self.model.gate is not None else None
        return Prediction(traced(obj_hist, tool_hist, labels), None, route_out)

    def _trace(self, key: Hashable, obj_hist: Tensor, tool_hist: Tensor, labels: Tensor) -> Any:
        """The key's trace; None where the caller should run the model (the key's first
        call, the cap reached, another thread recording, or a failed recording)."""
        t = _traces(self.model)
        mark = _fingerprint(self.model)
        if mark != t.fingerprint:
            with t.lock:
                t.done, t.seen, t.failed, t.fingerprint = {}, set(), set(), mark
        found = t.done.get(key)
        if found is not None:
            return found
        if key not in t.seen:
            if len(t.seen) >= _MAX_SEEN:  # shapes that keep changing: start over
                t.seen.clear()
            t.seen.add(key)
            return None
        if key in t.failed or not t.lock.acquire(blocking=False):
            return None
        try:
            if key not in t.done and len(t.done) < MAX_TRACES:
                try:
                    t.done[key] = torch.jit.trace(
                        _Step(self.model), (obj_hist, tool_hist, labels),
                        check_trace=False, _store_inputs=False,
                    )  # fmt: skip
                except Exception as exc:  # any fault of the tracer: the model still serves
                    t.failed.add(key)
                    msg = f"more: tracing a fixed-route step failed ({exc}); it runs untraced"
                    print(msg, file=sys.stderr)
            return t.done.get(key)
        finally:
            t.lock.release()


_MAX_SEEN = 1024
"""Keys remembered as seen once, before the set starts over."""
