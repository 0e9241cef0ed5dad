"""One rule for where the network runs: ``--device auto|cpu|cuda|cuda:N``.

Training, evaluation, MPC (``more run``) and the benches all resolve their ``--device``
here, so one spelling means one thing everywhere:

- ``auto``: the first CUDA device when one is visible (under torchrun, the rank's
  local one), else the CPU;
- ``cpu``;
- ``cuda``: the first CUDA device (under torchrun, the rank's local one);
- ``cuda:N``: device N.

Anything else, or a CUDA device that is not there, is refused with one line.
"""

from __future__ import annotations

import re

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
