"""Output folders that know what they hold, so no command writes into another's folder.

Every command that writes a folder claims it first with :func:`claim_folder`,
which leaves a small marker, ``.more-folder.json`` (``{"kind": KIND}``), in it.
A later command that wants a folder of another kind is refused with one line
naming both kinds, before it writes anything. Folders written before markers
existed are recognised by their contents (:data:`LEGACY_SIGNS`), so they are
protected too, and claimed with a marker the next time their own kind writes.
"""

from __future__ import annotations

from pathlib import Path

from more.core.errors import MoreError
from more.core.io import read_json, write_json_atomic

MARKER_NAME = ".more-folder.json"

KINDS: dict[str, str] = {
    "dataset": "an episode dataset (more sim generate)",
    "run": "a training run (more train)",
    "trials": "MPC trials (more run)",
    "capture": "a camera capture (more sim render-rig, more real record)",
    "rig-report": "a calibration report (more calib rig)",
    "recordings": "RealSense SDK recordings (more real record --virtual)",
}
"""Each kind and what writes it, as the refusal line shows it."""

LEGACY_SIGNS: tuple[tuple[str, str], ...] = (
    ("manifest.json", "dataset"),
    ("checkpoints", "run"),
    ("metrics.csv", "run"),
    ("cameras.json", "capture"),
    ("mpc.json", "trials"),
    ("coverage.png", "rig-report"),
)
"""A file or folder that only one kind writes, checked in this order, for unmarked folders."""


def folder_kind(folder: Path) -> str | None:
    """The kind ``folder`` holds: its marker's, else what its contents show, else None."""
    folder = Path(folder)
    marker = folder / MARKER_NAME
    if marker.is_file():
        data = read_json(marker, "a folder marker")
        kind = data.get("kind") if isinstance(data, dict) else None
        if kind not in KINDS:
            raise MoreError(f"{marker}: unknown folder kind {kind!r} (known: {', '.join(KINDS)})")
        return str(kind)
    if folder.is_dir():
        for name, kind in LEGACY_SIGNS:
            if (folder / name).exists():
                return kind
    return None


def describe_kind(kind: str) -> str:
    """A folder kind in words ("a dataset", "a training run", ...)."""
    return KINDS.get(kind, kind)


def check_folder(folder: Path, kind: str, *, allow_unmarked: bool = False) -> None:
    """Refuse ``folder`` unless it is absent, empty, or already holds ``kind``.

    A non-empty folder with no marker and nothing recognisable in it is refused too,
    unless ``allow_unmarked`` (a parent folder that also holds other things): its
    files are someone's, and nothing already written is overwritten.
    Writes nothing, so a command can call it before it validates the rest.
    """
    if kind not in KINDS:
        raise ValueError(f"unknown folder kind {kind!r}")
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise MoreError(f"{folder} is a file, not a folder for {describe_kind(kind)}")
    found = folder_kind(folder)
    if found is not None and found != kind:
        raise MoreError(
            f"{folder} holds {describe_kind(found)}, not {describe_kind(kind)}; "
            "choose another --out"
        )
    if found is None and not allow_unmarked and folder.is_dir() and any(folder.iterdir()):
        raise MoreError(
            f"{folder} is not empty and holds no more output; choose an empty or new folder "
            f"for {describe_kind(kind)}"
        )


def claim_folder(folder: Path, kind: str, *, allow_unmarked: bool = False) -> Path:
    """:func:`check_folder`, then create ``folder`` and mark it as ``kind``. Returns it.

    Call it only after every input is validated, so a refused start leaves nothing.
    """
    check_folder(folder, kind, allow_unmarked=allow_unmarked)
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:  # a file on the way, no permission, a read-only mount
        raise MoreError(f"{folder}: cannot create it ({exc.strerror or exc})") from None
    marker = folder / MARKER_NAME
    if not marker.is_file():
        write_json_atomic(marker, {"kind": kind})
    return folder


def require_kind(folder: Path, kind: str, flag: str) -> None:
    """For an input folder: refuse one that holds another kind (``flag`` names the option)."""
    found = folder_kind(folder)
    if found is not None and found != kind:
        raise MoreError(f"{flag} {folder} holds {describe_kind(found)}, not {describe_kind(kind)}")
