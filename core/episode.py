"""The episode schema and its HDF5 shards.

An :class:`Episode` is one interaction: the object's point cloud and the tool's
points over ``T`` control steps, plus what produced it (regime, action, object,
tool, physical parameters, seed, simulator). Episodes live in HDF5 shard files:

    /                      attrs: format_version (int), created (ISO 8601),
                                  shard_info (JSON string, writer's shard-level record)
    /episodes/000000       attrs: regime, action_kind, object_id, tool_id, seed,
                                  simulator, simulator_version, dt,
                                  params (JSON string), info (JSON string)
        object_points      float32 (T, N, 3)
        tool_points        float32 (T, M, 3)
        tool_poses         float32 (T, 4, 4), optional

Nothing is pickled. Datasets are contiguous and uncompressed so that a lazy
read can memory-map them. A shard is written to a temporary sibling and renamed
when complete (:func:`more.core.io.atomic_path`), so a crash never leaves a half
shard under a real name.

A dataset is a folder of shards ``shard-00000.h5 ...`` with a ``manifest.json``
beside them (:func:`write_manifest`, :func:`rebuild_manifest`). Every read
problem raises :class:`~more.core.errors.MoreError` with one line that names the
file, the episode and the fault.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import math
import os
import re
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from more.core.errors import MoreError
from more.core.io import atomic_path, is_temporary, write_json_atomic

FORMAT_VERSION = 1
REGIMES = ("rigid_np", "deform_np", "deform_p")
ACTION_KINDS = ("push", "reach", "grasp")

MANIFEST_NAME = "manifest.json"
_LOCK_NAME = ".manifest.lock"
_SHARD_RE = re.compile(r"^shard-(\d+)\.h5$")
_EPISODES = "episodes"
_STR_ATTRS = ("regime", "action_kind", "object_id", "tool_id", "simulator", "simulator_version")
# Errors h5py / numpy raise on a damaged file; turned into one-line MoreErrors.
_READ_ERRORS = (OSError, KeyError, ValueError, TypeError, RuntimeError, AttributeError)


# --------------------------------------------------------------------------- schema


@dataclass(eq=False)
class Episode:
    """One interaction episode.

    Point i of ``object_points`` is the same material point at every step.
    """

    object_points: np.ndarray  # float32 (T, N, 3), metres, world frame
    tool_points: np.ndarray  # float32 (T, M, 3)
    regime: str  # one of REGIMES
    action_kind: str  # one of ACTION_KINDS
    object_id: str
    tool_id: str
    params: dict[str, float]  # physical parameters: mass, friction, youngs_modulus, ...
    seed: int
    simulator: str  # "pybullet" | "sapien"
    simulator_version: str
    dt: float  # control period, seconds (frames are dt apart)
    tool_poses: np.ndarray | None = None  # float32 (T, 4, 4) T_world_tool
    info: dict[str, Any] = field(default_factory=dict)  # JSON-serialisable extras

    @property
    def num_frames(self) -> int:
        return int(self.object_points.shape[0])

    @property
    def num_object_points(self) -> int:
        return int(self.object_points.shape[1])

    @property
    def num_tool_points(self) -> int:
        return int(self.tool_points.shape[1])

    def validate(self, where: str, *, check_finite: bool = True) -> None:
        """Raise ``MoreError(f"{where}: {fault}")`` for the first fault found.

        ``check_finite=False`` skips the NaN/inf scan (which reads every value);
        lazy reads use it so that nothing is paged in.
        """
        fault = self._fault(check_finite)
        if fault is not None:
            raise MoreError(f"{where}: {fault}")

    def _fault(self, check_finite: bool) -> str | None:
        arrays: list[tuple[str, Any, tuple[int | None, ...]]] = [
            ("object_points", self.object_points, (None, None, 3)),
            ("tool_points", self.tool_points, (None, None, 3)),
        ]
        if self.tool_poses is not None:
            arrays.append(("tool_poses", self.tool_poses, (None, 4, 4)))
        for name, arr, want in arrays:
            fault = _array_fault(name, arr, want)
            if fault is not None:
                return fault
        T = self.object_points.shape[0]
        if T < 2:
            return f"object_points: {T} frame(s), an episode needs at least 2"
        if self.object_points.shape[1] < 1:
            return "object_points: no points"
        if self.tool_points.shape[1] < 1:
            return "tool_points: no points"
        for name, arr, _ in arrays[1:]:
            if arr.shape[0] != T:
                return f"{name}: {arr.shape[0]} frames, object_points has {T}"
        if check_finite:
            for name, arr, _ in arrays:
                bad = int(arr.size - np.count_nonzero(np.isfinite(arr)))
                if bad:
                    return f"{name}: {bad} NaN/inf value(s)"
        if self.regime not in REGIMES:
            return f"regime {self.regime!r} is not one of {', '.join(REGIMES)}"
        if self.action_kind not in ACTION_KINDS:
            return f"action_kind {self.action_kind!r} is not one of {', '.join(ACTION_KINDS)}"
        for name in ("object_id", "tool_id", "simulator"):
            value = getattr(self, name)
            if not isinstance(value, str) or not value:
                return f"{name}: expected a non-empty string, got {value!r}"
        if not isinstance(self.simulator_version, str):
            return f"simulator_version: expected a string, got {self.simulator_version!r}"
        if not _is_int(self.seed):
            return f"seed: expected an integer, got {self.seed!r}"
        if not _is_real(self.dt) or not math.isfinite(self.dt) or self.dt <= 0:
            return f"dt: expected a positive finite number of seconds, got {self.dt!r}"
        if not isinstance(self.params, dict):
            return f"params: expected a dict of floats, got {type(self.params).__name__}"
        for key, value in self.params.items():
            if not isinstance(key, str):
                return f"params: key {key!r} is not a string"
            if not _is_real(value) or not math.isfinite(float(value)):
                return f"params[{key!r}]: expected a finite number, got {value!r}"
        if not isinstance(self.info, dict):
            return f"info: expected a dict, got {type(self.info).__name__}"
        try:
            _dumps(self.info)
        except (TypeError, ValueError) as exc:
            return f"info: not JSON-serialisable ({exc})"
        return None

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Episode):
            return NotImplemented
        if (self.tool_poses is None) != (other.tool_poses is None):
            return False
        arrays_equal = (
            np.array_equal(self.object_points, other.object_points)
            and np.array_equal(self.tool_points, other.tool_points)
            and (
                self.tool_poses is None or np.array_equal(self.tool_poses, other.tool_poses)  # type: ignore[arg-type]
            )
        )
        return (
            arrays_equal
            and all(
                getattr(self, name) == getattr(other, name)
                for name in (*_STR_ATTRS, "params", "seed", "dt")
            )
            # info compares as stored: numpy values equal their JSON (list) form
            and json.loads(_dumps(self.info)) == json.loads(_dumps(other.info))
        )

    __hash__ = None  # type: ignore[assignment]


def _array_fault(name: str, arr: Any, want: tuple[int | None, ...]) -> str | None:
    shape_text = "(" + ", ".join("?" if w is None else str(w) for w in want) + ")"
    if not isinstance(arr, np.ndarray):
        return f"{name}: expected a float32 array {shape_text}, got {type(arr).__name__}"
    if arr.dtype != np.float32:
        return f"{name}: dtype {arr.dtype}, expected float32"
    if arr.ndim != len(want) or any(
        w is not None and s != w for s, w in zip(arr.shape, want, strict=True)
    ):
        return f"{name}: shape {tuple(arr.shape)}, expected {shape_text}"
    return None


def _is_int(x: Any) -> bool:
    return isinstance(x, int | np.integer) and not isinstance(x, bool | np.bool_)


def _is_real(x: Any) -> bool:
    return isinstance(x, int | float | np.integer | np.floating) and not isinstance(
        x, bool | np.bool_
    )


def _json_default(obj: Any) -> Any:
    """Let numpy scalars and arrays through as plain JSON values."""
    if isinstance(obj, np.ndarray | np.generic):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON-serialisable")


def _dumps(obj: Any) -> str:
    return json.dumps(obj, default=_json_default, allow_nan=False)


def _show(value: Any) -> str:
    """repr without numpy's wrapper: ``99`` rather than ``np.int64(99)``."""
    return repr(value.item() if isinstance(value, np.generic) else value)


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text or type(exc).__name__


# --------------------------------------------------------------------------- shards


def write_shard(
    path: Path | str, episodes: Iterable[Episode], shard_info: dict[str, Any] | None = None
) -> None:
    """Write ``episodes`` to the shard ``path`` atomically (temp name, close, fsync, rename).

    Every episode is validated first; ``shard_info`` (JSON-serialisable, numpy
    values allowed) is stored as the root attr ``shard_info``.
    """
    path = Path(path)
    episodes = list(episodes)
    for i, ep in enumerate(episodes):
        ep.validate(f"{path}: episode {i:06d}")
    try:
        info_text = _dumps(shard_info or {})
    except (TypeError, ValueError) as exc:
        raise MoreError(f"{path}: shard_info is not JSON-serialisable ({exc})") from exc
    with atomic_path(path) as tmp, h5py.File(tmp, "w", locking=False) as f:
        f.attrs["format_version"] = FORMAT_VERSION
        f.attrs["created"] = datetime.now(UTC).isoformat(timespec="seconds")
        f.attrs["shard_info"] = info_text
        group = f.create_group(_EPISODES)
        for i, ep in enumerate(episodes):
            g = group.create_group(f"{i:06d}")
            g.create_dataset("object_points", data=ep.object_points)
            g.create_dataset("tool_points", data=ep.tool_points)
            if ep.tool_poses is not None:
                g.create_dataset("tool_poses", data=ep.tool_poses)
            for name in _STR_ATTRS:
                g.attrs[name] = getattr(ep, name)
            g.attrs["seed"] = np.int64(ep.seed)
            g.attrs["dt"] = np.float64(ep.dt)
            g.attrs["params"] = _dumps({k: float(v) for k, v in ep.params.items()})
            g.attrs["info"] = _dumps(ep.info)


@contextlib.contextmanager
def _open_shard(path: Path) -> Iterator[h5py.File]:
    """Open a shard read-only and check its root; faults become one-line MoreErrors."""
    if not path.is_file():
        raise MoreError(f"{path}: no such shard file")
    try:
        f = h5py.File(path, "r", locking=False)
    except _READ_ERRORS as exc:
        raise MoreError(
            f"{path}: not a readable HDF5 file (truncated or corrupt?): {_one_line(exc)}"
        ) from exc
    with f:
        try:
            if "format_version" not in f.attrs:
                raise MoreError(f"{path}: no format_version attribute (not a MoRE episode shard)")
            version = f.attrs["format_version"]
            if not _is_int(version) or int(version) != FORMAT_VERSION:
                raise MoreError(
                    f"{path}: format_version {_show(version)}, this reader knows {FORMAT_VERSION}"
                )
            if _EPISODES not in f or not isinstance(f[_EPISODES], h5py.Group):
                raise MoreError(f"{path}: no '{_EPISODES}' group")
        except _READ_ERRORS as exc:
            raise MoreError(f"{path}: unreadable shard root: {_one_line(exc)}") from exc
        yield f


def _episode_names(path: Path, f: h5py.File) -> list[str]:
    names = sorted(f[_EPISODES].keys())
    for name in names:
        if not (len(name) == 6 and name.isdigit()):
            raise MoreError(f"{path}: unexpected member '{_EPISODES}/{name}'")
    return names


def _shard_info(path: Path, f: h5py.File) -> dict[str, Any]:
    raw = f.attrs.get("shard_info", "{}")
    if isinstance(raw, bytes):
        raw = raw.decode()
    try:
        info = json.loads(raw)
    except (TypeError, ValueError) as exc:
        raise MoreError(f"{path}: shard_info attribute is not JSON: {_one_line(exc)}") from exc
    if not isinstance(info, dict):
        raise MoreError(f"{path}: shard_info attribute is not a JSON object")
    return info


class _Fault(Exception):
    """A fault inside one episode group; the caller adds the file and episode name."""


def _attr(g: h5py.Group, name: str) -> Any:
    if name not in g.attrs:
        raise _Fault(f"missing attribute '{name}'")
    return g.attrs[name]


def _attr_str(g: h5py.Group, name: str) -> str:
    value = _attr(g, name)
    if isinstance(value, bytes):
        value = value.decode()
    if not isinstance(value, str):
        raise _Fault(f"attribute '{name}' is {_show(value)}, expected a string")
    return value


def _attr_json(g: h5py.Group, name: str) -> dict[str, Any]:
    text = _attr_str(g, name)
    try:
        value = json.loads(text)
    except ValueError as exc:
        raise _Fault(f"attribute '{name}' is not JSON: {_one_line(exc)}") from exc
    if not isinstance(value, dict):
        raise _Fault(f"attribute '{name}' is not a JSON object")
    return value


def _dataset(
    g: h5py.Group, name: str, whole: np.memmap | None, *, optional: bool = False
) -> np.ndarray | None:
    if name not in g:
        if optional:
            return None
        raise _Fault(f"missing dataset '{name}'")
    ds = g[name]
    if not isinstance(ds, h5py.Dataset):
        raise _Fault(f"'{name}' is not a dataset")
    if ds.dtype != np.float32:
        raise _Fault(f"{name}: dtype {ds.dtype}, expected float32")
    if whole is not None:
        offset = ds.id.get_offset()
        nbytes = int(np.prod(ds.shape, dtype=np.int64)) * 4
        if offset is not None and ds.size > 0:
            if offset + nbytes > whole.size:
                raise _Fault(f"{name}: data runs past the end of the file (truncated)")
            view = whole[offset : offset + nbytes].view(np.float32).reshape(ds.shape)
            return view
    return np.asarray(ds[()])


def _read_group(path: Path, name: str, g: h5py.Group, whole: np.memmap | None) -> Episode:
    where = f"{path}: episode {name}"
    try:
        object_points = _dataset(g, "object_points", whole)
        tool_points = _dataset(g, "tool_points", whole)
        tool_poses = _dataset(g, "tool_poses", whole, optional=True)
        strings = {n: _attr_str(g, n) for n in _STR_ATTRS}
        seed = _attr(g, "seed")
        if not _is_int(seed):
            raise _Fault(f"attribute 'seed' is {_show(seed)}, expected an integer")
        dt = _attr(g, "dt")
        if not _is_real(dt):
            raise _Fault(f"attribute 'dt' is {_show(dt)}, expected a number")
        params = _attr_json(g, "params")
        info = _attr_json(g, "info")
    except _Fault as exc:
        raise MoreError(f"{where}: {exc}") from None
    except _READ_ERRORS as exc:
        raise MoreError(f"{where}: unreadable ({_one_line(exc)})") from exc
    for key, value in params.items():
        if not _is_real(value):
            raise MoreError(f"{where}: params[{key!r}] is {value!r}, expected a number")
    ep = Episode(
        object_points=object_points,  # type: ignore[arg-type]
        tool_points=tool_points,  # type: ignore[arg-type]
        tool_poses=tool_poses,
        params={k: float(v) for k, v in params.items()},
        seed=int(seed),
        dt=float(dt),
        info=info,
        **strings,
    )
    ep.validate(where, check_finite=whole is None)
    return ep


def _iter_shard(path: Path, lazy: bool, only: int | None = None) -> Iterator[Episode]:
    with _open_shard(path) as f:
        names = _episode_names(path, f)
        if only is not None:
            if not 0 <= only < len(names):
                raise MoreError(f"{path}: episode {only} out of range ({len(names)} episodes)")
            names = [names[only]]
        whole = None
        if lazy:
            try:
                whole = np.memmap(path, dtype=np.uint8, mode="r")
            except (OSError, ValueError) as exc:
                raise MoreError(f"{path}: cannot memory-map: {_one_line(exc)}") from exc
        for name in names:
            try:
                group = f[_EPISODES][name]
            except _READ_ERRORS as exc:
                raise MoreError(f"{path}: episode {name}: unreadable ({_one_line(exc)})") from exc
            yield _read_group(path, name, group, whole)


def read_shard(path: Path | str, lazy: bool = False) -> list[Episode]:
    """Read and validate every episode of a shard.

    ``lazy=True`` memory-maps the arrays (read-only, paged in on use) and checks
    shapes and dtypes but not finiteness; ``more data check`` does the full scan.
    """
    return list(_iter_shard(Path(path), lazy))


def read_episode(path: Path | str, index: int, lazy: bool = False) -> Episode:
    """Read the ``index``-th episode (0-based, in name order) of a shard."""
    return next(_iter_shard(Path(path), lazy, only=index))


def read_shard_info(path: Path | str) -> tuple[int, dict[str, Any]]:
    """``(number of episodes, shard_info)`` of a shard, without reading any array."""
    path = Path(path)
    with _open_shard(path) as f:
        return len(_episode_names(path, f)), _shard_info(path, f)


def iter_episodes(paths: Iterable[Path | str], lazy: bool = False) -> Iterator[Episode]:
    """Episodes of the given shards in order; a folder stands for its shards (:func:`list_shards`).

    Only one shard is open at a time.
    """
    for p in paths:
        p = Path(p)
        for shard in list_shards(p) if p.is_dir() else [p]:
            yield from _iter_shard(shard, lazy)


# --------------------------------------------------------------------------- dataset folders


def shard_name(i: int) -> str:
    """``shard_name(12) == "shard-00012.h5"``."""
    return f"shard-{i:05d}.h5"


def _shard_key(p: Path) -> tuple[int, str]:
    m = _SHARD_RE.match(p.name)
    return (int(m.group(1)) if m else -1, p.name)


def list_shards(folder: Path | str) -> list[Path]:
    """Complete shard files of a folder, in index order; temporaries are skipped."""
    folder = Path(folder)
    if not folder.is_dir():
        raise MoreError(f"{folder}: not a folder")
    shards = [
        p
        for p in folder.iterdir()
        if _SHARD_RE.match(p.name) and not is_temporary(p) and p.is_file()
    ]
    return sorted(shards, key=_shard_key)


def find_datasets(root: Path | str) -> list[Path]:
    """Every folder under ``root`` (``root`` included) that holds a manifest.json, sorted.

    Symbolic links to folders are followed (``Path.rglob`` skips them before Python
    3.13), so a dataset assembled from links to other datasets' folders reads whole;
    each real folder is visited once, which also stops a link loop.
    """
    root = Path(root)
    if not root.is_dir():
        raise MoreError(f"{root}: not a folder")
    found, seen = set(), set()
    for folder, subdirs, files in os.walk(root, followlinks=True):
        real = os.path.realpath(folder)
        if real in seen:
            subdirs.clear()
            continue
        seen.add(real)
        if MANIFEST_NAME in files and (Path(folder) / MANIFEST_NAME).is_file():
            found.add(Path(folder))
    return sorted(found)


def _dataset_folders(root: Path) -> list[Path]:
    """Datasets under ``root``; a root with shards but no manifest counts as one."""
    folders = find_datasets(root)
    if not folders and list_shards(root):
        folders = [root]
    if not folders:
        raise MoreError(f"{root}: no dataset here (no {MANIFEST_NAME} and no shard files)")
    return folders


def dataset_shards(root: Path | str) -> list[Path]:
    """All shards of all datasets under ``root``, datasets sorted by path, shards by index."""
    return [s for folder in _dataset_folders(Path(root)) for s in list_shards(folder)]


def episode_at(root: Path | str, k: int) -> Episode:
    """The ``k``-th episode (0-based) counting across the shards of :func:`dataset_shards`."""
    root = Path(root)
    total = 0
    if k >= 0:
        for shard in dataset_shards(root):
            n, _ = read_shard_info(shard)
            if k < total + n:
                return read_episode(shard, k - total)
            total += n
    else:
        total = sum(read_shard_info(s)[0] for s in dataset_shards(root))
    raise MoreError(f"{root}: episode {k} out of range (the dataset has {total} episodes)")


def _normalise_shard_entry(entry: dict[str, Any]) -> dict[str, Any]:
    out = dict(entry)
    out["file"] = str(entry["file"])
    out["episodes"] = int(entry["episodes"])
    out["discarded"] = list(entry.get("discarded", []))
    return out


def write_manifest(
    folder: Path | str,
    config: dict[str, Any],
    shards: list[dict[str, Any]],
    failed: list[dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """Write ``folder/manifest.json`` atomically and return it.

    ``shards``: ``[{"file": "shard-00000.h5", "episodes": n, "discarded": [{"episode": j,
    "reason": "..."}]}]``. Totals (``episodes``, ``discarded`` counts by reason) are derived.
    ``failed``, when not empty: the shards that could not be made (see
    :func:`rebuild_manifest`).
    """
    folder = Path(folder)
    try:
        entries = [_normalise_shard_entry(s) for s in shards]
        reasons: Counter[str] = Counter(str(d["reason"]) for s in entries for d in s["discarded"])
        manifest = {
            "format_version": FORMAT_VERSION,
            "config": json.loads(_dumps(config)),
            "shards": json.loads(_dumps(entries)),
            "episodes": sum(s["episodes"] for s in entries),
            "discarded": dict(sorted(reasons.items())),
        }
        if failed:
            manifest["failed"] = json.loads(_dumps(failed))
    except (KeyError, TypeError, ValueError) as exc:
        raise MoreError(f"{folder / MANIFEST_NAME}: cannot write manifest: {exc!r}") from exc
    write_json_atomic(folder / MANIFEST_NAME, manifest)
    return manifest


def read_manifest(folder: Path | str) -> dict[str, Any]:
    """Read and check ``folder/manifest.json``; MoreError when missing or malformed."""
    path = Path(folder) / MANIFEST_NAME
    try:
        manifest = json.loads(path.read_text())
    except FileNotFoundError:
        raise MoreError(f"{path}: no manifest") from None
    except (OSError, ValueError) as exc:
        raise MoreError(f"{path}: not valid JSON: {_one_line(exc)}") from exc
    fault = _manifest_fault(manifest)
    if fault is not None:
        raise MoreError(f"{path}: {fault}")
    return manifest


def _manifest_fault(m: Any) -> str | None:
    if not isinstance(m, dict):
        return "not a JSON object"
    for key in ("format_version", "config", "shards", "episodes", "discarded"):
        if key not in m:
            return f"missing key '{key}'"
    if m["format_version"] != FORMAT_VERSION:
        return f"format_version {m['format_version']!r}, this reader knows {FORMAT_VERSION}"
    if not isinstance(m["config"], dict):
        return "'config' is not an object"
    if not isinstance(m["shards"], list):
        return "'shards' is not a list"
    total = 0
    for i, s in enumerate(m["shards"]):
        if not isinstance(s, dict) or not isinstance(s.get("file"), str):
            return f"shards[{i}]: expected an object with a 'file' name"
        n: Any = s.get("episodes")
        if not _is_int(n) or n < 0:
            return f"shards[{i}] ({s['file']}): 'episodes' is {n!r}, expected a count"
        total += n
        discarded = s.get("discarded", [])
        if not isinstance(discarded, list) or not all(
            isinstance(d, dict) and isinstance(d.get("reason"), str) for d in discarded
        ):
            return f"shards[{i}] ({s['file']}): 'discarded' is not a list of {{episode, reason}}"
    if not _is_int(m["episodes"]) or m["episodes"] != total:
        return f"'episodes' is {m['episodes']!r} but the shards list {total}"
    if not isinstance(m["discarded"], dict) or not all(_is_int(v) for v in m["discarded"].values()):
        return "'discarded' is not an object of counts"
    return None


@contextlib.contextmanager
def _folder_lock(folder: Path) -> Iterator[None]:
    """Serialise manifest rebuilds of concurrent writers in one folder (advisory flock)."""
    folder.mkdir(parents=True, exist_ok=True)
    fd = os.open(folder / _LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # closing releases the lock


def rebuild_manifest(
    folder: Path | str, config: dict[str, Any], failed: list[dict[str, Any]] | None = None
) -> dict[str, Any]:
    """Rescan the complete shards of ``folder`` and rewrite its manifest; returns it.

    Each shard's ``shard_info["discarded"]`` gives its discarded-episode records.
    Concurrent writers (cluster slices) call this after each shard: the scan and
    the write run under a lock, so the last call sees every finished shard.

    ``failed``: shards that died on every try in this run (``{"file", "shard", "reason",
    "tries"}``), listed under the manifest's ``failed``. A record already there is kept
    while its shard has no file, so one slice's rebuild does not drop another's
    failures; a new record for the same file replaces it, and a shard made since drops it.
    """
    folder = Path(folder)
    with _folder_lock(folder):
        entries = []
        for shard in list_shards(folder):
            n, info = read_shard_info(shard)
            discarded = info.get("discarded", [])
            if not isinstance(discarded, list):
                raise MoreError(f"{shard}: shard_info 'discarded' is not a list")
            entries.append({"file": shard.name, "episodes": n, "discarded": discarded})
        made = {e["file"] for e in entries}
        fresh = {str(f["file"]): f for f in failed or []}
        before = _previous_failures(folder)
        keep = [f for f in before if f.get("file") not in made and f.get("file") not in fresh]
        still = keep + [f for name, f in fresh.items() if name not in made]
        still.sort(key=lambda f: str(f.get("file")))
        return write_manifest(folder, config, entries, still)


def _previous_failures(folder: Path) -> list[dict[str, Any]]:
    """The ``failed`` records of ``folder``'s manifest as it stands (none if it has no
    readable manifest yet: the rebuild writes one)."""
    try:
        records = read_manifest(folder).get("failed", [])
    except MoreError:
        return []
    return [f for f in records if isinstance(f, dict)] if isinstance(records, list) else []


# --------------------------------------------------------------------------- summaries


def summarise(root: Path | str) -> dict[str, Any]:
    """Counts and ranges over every dataset under ``root`` (metadata only, arrays not read).

    Keys: datasets, shards, episodes, regimes, splits ({regime: {train, val, test,
    test-tools}}, see :func:`episode_split`),
    action_kinds, objects, tools,
    simulators (name version -> count), frames / object_points / tool_points
    ({"min", "max"}), params ({name: {"min", "max", "episodes"}}), discarded
    ({reason: count}, from the manifests, else from the shards' shard_info).
    Count dicts are sorted by count, largest first.
    """
    root = Path(root)
    folders = _dataset_folders(root)
    counts: dict[str, Counter[str]] = {
        k: Counter() for k in ("regimes", "action_kinds", "objects", "tools", "simulators")
    }
    sizes: dict[str, list[int]] = {"frames": [], "object_points": [], "tool_points": []}
    params: dict[str, dict[str, float]] = {}
    discarded: Counter[str] = Counter()
    splits: dict[str, Counter[str]] = {}
    n_shards = n_episodes = 0
    for folder in folders:
        has_manifest = (folder / MANIFEST_NAME).is_file()
        if has_manifest:
            discarded.update(read_manifest(folder)["discarded"])
        for shard in list_shards(folder):
            n_shards += 1
            if not has_manifest:
                _, info = read_shard_info(shard)
                discarded.update(str(d.get("reason")) for d in info.get("discarded", []))
            for ep in _iter_shard(shard, lazy=True):
                n_episodes += 1
                counts["regimes"][ep.regime] += 1
                splits.setdefault(ep.regime, Counter())[episode_split(ep)] += 1
                counts["action_kinds"][ep.action_kind] += 1
                counts["objects"][ep.object_id] += 1
                counts["tools"][ep.tool_id] += 1
                counts["simulators"][f"{ep.simulator} {ep.simulator_version}".strip()] += 1
                sizes["frames"].append(ep.num_frames)
                sizes["object_points"].append(ep.num_object_points)
                sizes["tool_points"].append(ep.num_tool_points)
                for key, value in ep.params.items():
                    r = params.setdefault(key, {"min": value, "max": value, "episodes": 0})
                    r["min"] = min(r["min"], value)
                    r["max"] = max(r["max"], value)
                    r["episodes"] += 1
    summary: dict[str, Any] = {
        "root": str(root),
        "datasets": [str(f) for f in folders],
        "shards": n_shards,
        "episodes": n_episodes,
    }
    for key, counter in counts.items():
        summary[key] = dict(counter.most_common())
    for key, values in sizes.items():
        summary[key] = {"min": min(values), "max": max(values)} if values else None
    summary["params"] = dict(sorted(params.items()))
    summary["discarded"] = dict(discarded.most_common())
    summary["splits"] = {g: {s: c[s] for s in EPISODE_SPLITS} for g, c in sorted(splits.items())}
    return summary


SPLIT_NAMES = ("train", "val", "test")
"""Held-out splits of the asset library, for objects and for tools alike."""
EPISODE_SPLITS = (*SPLIT_NAMES, "test-tools")
"""Splits of episodes: an object's split, or ``test-tools`` for a held-out tool."""


def _split_label(ep: Episode, key: str) -> str:
    """``info[key]``: train if unset (data from before the splits), else one of
    :data:`SPLIT_NAMES`; any other value is refused, not read as train (a "Test" or a
    "heldout" episode would have been trained on)."""
    split = ep.info.get(key)
    if split is None:
        return "train"
    if split not in SPLIT_NAMES:
        raise MoreError(f"episode {ep.object_id!r} (seed {ep.seed}): {key} {split!r} is not "
                        f"one of {', '.join(SPLIT_NAMES)}")  # fmt: skip
    return str(split)


def object_split(ep: Episode) -> str:
    """The held-out split of an episode's object (``info["object_split"]``; train if unset)."""
    return _split_label(ep, "object_split")


def tool_split(ep: Episode) -> str:
    """The held-out split of an episode's tool (``info["tool_split"]``; train if unset)."""
    return _split_label(ep, "tool_split")


def episode_split(ep: Episode) -> str:
    """The split an episode belongs to: ``train`` only when its object and tool both are.

    A held-out test tool puts the episode in ``test-tools`` whatever its object, a
    validation tool in ``val``; otherwise the object's split decides. So no episode
    with a held-out object or tool is ever in ``train``.
    """
    tool = tool_split(ep)
    if tool == "test":
        return "test-tools"
    if tool == "val":
        return "val"
    return object_split(ep)


# --------------------------------------------------------------------------- checking


@dataclass
class CheckReport:
    """What :func:`check_dataset` found: faults make a dataset bad, warnings do not."""

    shards: int = 0
    episodes: int = 0
    faults: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.faults


def check_dataset(root: Path | str, progress: Callable[[int], None] | None = None) -> CheckReport:
    """Fully validate every shard under ``root`` (every array read and checked);
    ``progress(1)`` after each shard (:func:`dataset_shards` counts them).

    Faults: unreadable or invalid shards/episodes, a malformed or missing
    manifest, manifest counts that disagree with the files. Warnings: temporary
    files of unfinished or crashed writers.
    """
    root = Path(root)
    report = CheckReport()
    tick = progress or (lambda n: None)
    for folder in _dataset_folders(root):
        listed: dict[str, int] | None = None
        try:
            manifest = read_manifest(folder)
            listed = {s["file"]: s["episodes"] for s in manifest["shards"]}
        except MoreError as exc:
            report.faults.append(str(exc))
        for tmp in sorted(p for p in folder.iterdir() if is_temporary(p)):
            report.warnings.append(
                f"{tmp}: temporary file of an unfinished or crashed write "
                "(readers ignore it; the next run removes it)"
            )
        for shard in list_shards(folder):
            report.shards += 1
            n = 0
            try:
                for _ in _iter_shard(shard, lazy=False):
                    n += 1
            except MoreError as exc:
                report.faults.append(str(exc))
                continue
            finally:
                tick(1)
            report.episodes += n
            if listed is not None:
                if shard.name not in listed:
                    report.faults.append(f"{shard}: not listed in {folder / MANIFEST_NAME}")
                elif listed[shard.name] != n:
                    report.faults.append(
                        f"{shard}: holds {n} episodes, {MANIFEST_NAME} says {listed[shard.name]}"
                    )
        if listed is not None:
            for name in listed:
                if not (folder / name).is_file():
                    report.faults.append(f"{folder / name}: listed in {MANIFEST_NAME} but missing")
    return report
