"""The sam3 segmenter: a text prompt ("box", "sloth") -> the object's mask per view.

Optional: ``pip install -e '.[sam3]'``. What the sam3 package (0.1.4) needs, as it is
today: it builds its model only on CUDA (tensors are created with ``device="cuda"``),
``import sam3`` needs triton, and its wheel does not ship the BPE tokenizer file
(``bpe_simple_vocab_16e6.txt.gz``), which must be given with ``--tokenizer``. The
checkpoint is loaded only from the local path given with ``--weights``; nothing is
ever downloaded (``load_from_HF=False``).

Contract (shared with every segmenter, :class:`more.real.segment.Segmenter`): per
view, the processor's detections with a score of at least ``threshold`` are the
candidates; none in any view is :class:`NoObject`, more than one in a view is
:class:`SeveralObjects`.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from more.core.errors import MoreError
from more.real.segment import NoObject, SeveralObjects, View

TOKENIZER_NAME = "bpe_simple_vocab_16e6.txt.gz"


def load_processor(weights: Path | None, tokenizer: Path | None) -> Any:
    """Build ``Sam3Processor`` from local files only; one line for whatever is missing."""
    if weights is None or not Path(weights).is_file():
        raise MoreError(
            f"sam3 checkpoint {weights or '(none given)'} not found: download sam3.pt from the "
            "SAM 3 release yourself and pass its path with --weights (it is never downloaded)"
        )
    if tokenizer is None or not Path(tokenizer).is_file():
        raise MoreError(
            f"sam3 tokenizer {tokenizer or '(none given)'} not found: the sam3 wheel does not "
            f"ship {TOKENIZER_NAME}; take it from the SAM 3 source tree and pass --tokenizer PATH"
        )
    try:
        from sam3.model.sam3_image_processor import Sam3Processor
        from sam3.model_builder import build_sam3_image_model
    except ImportError as exc:
        raise MoreError(
            f"the sam3 segmenter needs its extra: pip install -e '.[sam3]' (a CUDA GPU and "
            f"triton too) ({exc})"
        ) from None
    model = build_sam3_image_model(
        checkpoint_path=str(weights), load_from_HF=False, bpe_path=str(tokenizer)
    )
    return Sam3Processor(model)


class Sam3Segmenter:
    """Text-prompted masks per view through a ``Sam3Processor`` (or any object with its
    ``set_image(image) -> state`` and ``set_text_prompt(state=, prompt=) -> {"masks",
    "scores"}`` methods)."""

    name = "sam3"

    def __init__(
        self,
        prompt: str | None = None,
        weights: Path | None = None,
        tokenizer: Path | None = None,
        processor: Any = None,
        threshold: float = 0.5,
    ) -> None:
        if not prompt or not prompt.strip():
            raise MoreError('the sam3 segmenter needs a text prompt (--prompt "box")')
        if not 0 < threshold < 1:
            raise MoreError(f"threshold {threshold} must be between 0 and 1")
        self.prompt, self.threshold = prompt.strip(), threshold
        self.processor = processor if processor is not None else load_processor(weights, tokenizer)

    def view_mask(self, serial: str, view: View) -> np.ndarray:
        from PIL import Image

        state = self.processor.set_image(Image.fromarray(view.colour))
        out = self.processor.set_text_prompt(state=state, prompt=self.prompt)
        masks = np.asarray(_numpy(out["masks"]))
        scores = np.asarray(_numpy(out["scores"]), dtype=np.float64).reshape(-1)
        h, w = view.depth.shape
        masks = masks.reshape(-1, *masks.shape[-2:]) if masks.size else np.zeros((0, h, w))
        if masks.shape[0] != scores.shape[0] or masks.shape[1:] != (h, w):
            raise MoreError(
                f"camera {serial}: sam3 returned masks {masks.shape} and scores "
                f"{scores.shape} for a {w}x{h} view"
            )
        good = np.nonzero(scores >= self.threshold)[0]
        if len(good) > 1:
            raise SeveralObjects(
                f"camera {serial}: {len(good)} objects match {self.prompt!r} (scores "
                f"{', '.join(f'{scores[i]:.2f}' for i in good)}); use a more specific prompt"
            )
        if not len(good):
            return np.zeros((h, w), bool)
        return masks[good[0]].astype(bool)

    def masks(self, views: Mapping[str, View]) -> dict[str, np.ndarray]:
        out = {s: self.view_mask(s, v) for s, v in views.items()}
        if not any(m.any() for m in out.values()):
            raise NoObject(f"no object matches {self.prompt!r} in any of {len(out)} view(s)")
        return out


def _numpy(x: Any) -> Any:
    """A torch tensor (possibly on CUDA) or an array, as numpy."""
    if hasattr(x, "detach"):
        return x.detach().float().cpu().numpy()
    return x
