"""``more calib board``: a thin wrapper over more.calib.board.

more calib board --out board.pdf                    # the default 7x5 board; board.yaml beside it
more calib board --spec board.yaml --out board.pdf  # your own spec
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import tyro

from more.calib.board import BoardSpec, load_spec, save_spec, write_pdf
from more.core.errors import MoreError


@dataclass
class BoardConfig:
    """Print a ChArUco board at true scale as a one-page PDF."""

    out: Path
    """the PDF to write"""
    spec: Path | None = None
    """board spec (YAML); without it the default board is used and its spec is written
    beside the PDF (OUT with .yaml), unless that file already exists"""


def board_cmd(argv: list[str]) -> int:
    cfg = tyro.cli(BoardConfig, args=argv, prog="more calib board")
    if cfg.out.suffix.lower() != ".pdf":
        raise MoreError(f"--out {cfg.out}: the board is written as a .pdf")
    if cfg.spec is not None:
        spec = load_spec(cfg.spec)
    else:
        spec = BoardSpec()
        yaml_path = cfg.out.with_suffix(".yaml")
        if yaml_path.exists():
            existing = load_spec(yaml_path)
            if existing != spec:
                raise MoreError(f"{yaml_path} holds another board; pass it with --spec")
        else:
            save_spec(spec, yaml_path)
            print(f"wrote the board spec {yaml_path}")
    write_pdf(spec, cfg.out)
    print(f"wrote {cfg.out}: {spec.describe()}; print at 100 % scale")
    return 0
