"""One rule for where the network runs: ``--device auto|cpu|cuda|cuda:N``.

Training, evaluation, MPC (``more run``) and the benches all resolve their ``--device``
here, so one spelling means one thing everywhere:

- ``auto``: the first CUDA device when one is visible (under torchrun, the rank's
  local one), else the CPU;
- ``cpu``;
- ``cuda``: the first CUDA device (under torchrun, the rank's local one);
- ``cuda:N``: device N.

Anything else, or a CUDA device that is not there, is refused with one line.

Inference precision, ``--precision fp32|bf16``, is resolved here too. ``bf16`` runs
the network's matrix products (linear layers, attention, the feature propagation)
under ``torch.autocast`` in bfloat16, and everything geometric in float32: grouping,
the statistics, the motion prior and each expert's last step (the rigid expert's
rotation stays exactly rigid). It is for planning and evaluation, where a CPU with
AVX512-BF16 multiplies bfloat16 matrices about 5x faster than float32 ones
(docs/model.md gives the measured effect on speed and on the predictions). Training
keeps its own ``--amp``.
"""

from __future__ import annotations

import contextlib
import re
from typing import Any

import torch

from more.core.errors import MoreError

DEVICE_HELP = "auto (CUDA when present), cpu, cuda or cuda:N"
_SPEC = re.compile(r"^(auto|cpu|cuda)$|^cuda:(\d+)$")


def check_device(spec: str) -> str:
    """``spec`` if it is spelt as a device (see the module docstring); else one MoreError line.

    A config calls this in ``__post_init__``: whether the device exists is asked only
    when the run starts (:func:`resolve_device`), so a config stays valid to write down
    on a machine without it.
    """
    if not isinstance(spec, str) or not _SPEC.match(spec):
        raise MoreError(f"--device {spec!r}: choose {DEVICE_HELP}")
    return spec


def resolve_device(spec: str, local_rank: int = 0) -> torch.device:
    """The ``torch.device`` that ``spec`` names on this machine (see the module docstring)."""
    m = _SPEC.match(check_device(spec))
    assert m is not None
    if spec == "cpu" or (spec == "auto" and not torch.cuda.is_available()):
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise MoreError(f"--device {spec}: no CUDA device is visible (torch {torch.__version__})")
    index = int(m.group(2)) if m.group(2) is not None else local_rank
    count = torch.cuda.device_count()
    if index >= count:
        raise MoreError(f"--device {spec}: {count} CUDA device(s) visible (0..{count - 1})")
    return torch.device("cuda", index)


PRECISION_DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16}
"""Each inference precision's dtype (the benches time a dense matmul in it)."""
PRECISIONS = tuple(PRECISION_DTYPES)
PRECISION_HELP = "fp32, or bf16 (the network's matrix products in bfloat16; geometry stays float32)"


def check_precision(spec: str) -> str:
    """``spec`` if it names an inference precision; else one MoreError line."""
    if spec not in PRECISIONS:
        raise MoreError(f"--precision {spec!r}: choose {PRECISION_HELP}")
    return spec


def network_precision(precision: str, device_type: str) -> contextlib.AbstractContextManager[Any]:
    """The context the network's layers run in: bfloat16 autocast for ``bf16``.

    ``fp32`` gives a null context, not a disabled autocast, so an autocast that a
    caller opened (training's ``--amp``) still holds inside it.
    """
    if check_precision(precision) == "fp32":
        return contextlib.nullcontext()
    return torch.autocast(device_type, dtype=PRECISION_DTYPES[precision])


def full_precision(device_type: str) -> contextlib.AbstractContextManager[Any]:
    """Autocast off: for geometry inside a region that may run under autocast (a rigid
    motion's rotation and its product with the cloud stay float32)."""
    return torch.autocast(device_type, enabled=False)
