"""``more train``: fit a world model to an episode dataset, on one CPU or under torchrun.

Loss per step: the sum over the S rollout steps of the MSE (in cm^2) between the
predicted and true clouds, plus ``gate_weight`` times the cross-entropy of the
gate against the regime label (gated methods only). The rollout is the paper's
self-rollout: each prediction is fed back into the history with its gradient
cut; ``no-self-rollout`` feeds the true clouds instead (teacher forcing).

Schedule: the first ``warmup_fraction`` of the steps route every sample to the
expert of its regime label (each expert warms up on its own regime while the
gate learns from the cross-entropy); the rest route by the gate's own hard
choice, fine-tuning everything jointly. The learning rate warms up linearly for
``lr_warmup`` steps, then follows a cosine to ``lr_final_ratio`` of its peak.

Distributed: under ``torchrun`` (WORLD_SIZE > 1) the model is wrapped in
DistributedDataParallel (gloo on CPU, NCCL on GPU); ``batch_size`` is the
global batch, split evenly over the ranks, and each rank streams its own
shards (:mod:`more.model.data`). Rank 0 writes the logs and checkpoints.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch import Tensor, nn
from tqdm import tqdm

from more.core.errors import MoreError
from more.core.folders import check_folder, claim_folder, require_kind
from more.core.io import atomic_path, read_json, remove_stale_temporaries, write_json_atomic
from more.model import checkpoint as C
from more.model.config import METHODS, ModelConfig, model_config
from more.model.data import (
    Batch,
    EmptySplit,
    MixedStream,
    ShardStream,
    batches,
    mix_sizes,
    parse_mix,
    scan,
)
from more.model.device import check_device, resolve_device
from more.model.recipes import apply_recipe, init_weights, machine, trained_seconds
from more.model.world_model import WorldModel, build_model, count_parameters, rollout

LOSS_UNIT = 0.01
"""Metres per loss unit: the MSE is reported in cm^2."""


@dataclass
class TrainConfig:
    """``more train``: train a world model (or a baseline) on a dataset folder."""

    data: Path
    """Dataset folder, or a parent of several (one per regime, say)."""
    out: Path
    """Run folder: config, checkpoints, metrics.csv, TensorBoard events."""
    mix: str | None = None
    """Mix datasets at a fixed ratio in every batch: NAME=WEIGHT,... where each NAME is a
    dataset folder inside --data (``sim=1,real=1``: the seed paper's 1:1)."""
    config: str = "tiny"
    """Model size: tiny, small, base or paper-1b."""
    recipe: str | None = None
    """A named recipe (``small-v1``: the shipped checkpoints' config, steps and batch; see
    docs/model.md). It sets those options; giving one of them another value is refused."""
    init: str | None = None
    """Start the weights from this run folder or shipped checkpoint (more-small-v1):
    fine-tuning. Its model config must be the one asked for."""
    method: str = "more"
    """more, single-expert, implicit-router, implicit-moe, no-self-rollout or heuristic."""
    resume: bool = False
    """Continue the run in --out from its newest checkpoint."""
    steps: int = 2000
    """Optimiser steps in all (a resumed run continues up to this count)."""
    batch_size: int = 16
    """Global batch (windows per optimiser step, over all ranks)."""
    lr: float = 1e-3
    """Peak learning rate (AdamW), reached after --lr-warmup steps; must be > 0."""
    weight_decay: float = 0.01
    """AdamW weight decay (>= 0)."""
    lr_warmup: int = 100
    """Steps of linear learning-rate warm-up."""
    lr_final_ratio: float = 0.05
    """The cosine decay ends at this share of --lr, in [0, 1]."""
    clip: float = 1.0
    """Gradient-norm clip (> 0)."""
    gate_weight: float = 0.1
    """lambda of the gate cross-entropy."""
    warmup_fraction: float = 0.4
    """Share of the steps in the label-routed warm-up stage (gated methods)."""
    history_noise_m: float = 0.0
    """Add noise like a camera track's to the input histories (not to the targets): each
    window draws the RMS length of its frames' smooth offset fields uniformly up to this,
    metres (so clean windows are still seen). 0 trains on the simulator's exact points.
    See :func:`tracking_noise`."""
    workers: int = 1
    """Data-loader worker processes per rank (0 reads in the training process)."""
    seed: int = 0
    """Seed of the weights' initialisation and of the data order."""
    log_every: int = 10
    """Steps between rows of metrics.csv (and TensorBoard points)."""
    val_every: int = 250
    """Steps between validation passes (on the val split, when the dataset has one)."""
    val_batches: int = 8
    """Batches in a validation pass."""
    checkpoint_every: int = 250
    """Steps between checkpoints (the last two are kept)."""
    freeze_static: bool = False
    """Keep the static geometry encoder fixed (the paper freezes its pretrained Uni3D)."""
    pretrained_static: Path | None = None
    """Local safetensors file with static-encoder weights to start from."""
    object_points: int | None = None
    """Override the config's object point count (must match the dataset)."""
    tool_points: int | None = None
    """Override the config's tool point count (must match the dataset)."""
    device: str = "auto"
    """auto (CUDA when present), cpu, cuda or cuda:N (under torchrun, cuda is each rank's
    local device)."""
    amp: str = "auto"
    """bf16 autocast: auto (on where the device supports it), on or off."""
    threads: int = 0
    """torch intra-op threads per process (0: leave torch's default)."""
    progress: bool = True
    """Show a progress bar."""

    def __post_init__(self) -> None:
        # Everything is checked here, before a folder is made: a refused start writes nothing.
        self.data, self.out = Path(self.data), Path(self.out)
        if self.recipe is not None:
            apply_recipe(self, self.recipe)
        if self.init is not None and not (self.resume and C.latest(self.out) is not None):
            C.check_ckpt(self.init, "--init")  # (a resume loads its checkpoint instead)
        if self.method not in METHODS:
            raise MoreError(f"unknown method {self.method!r}; choose one of {', '.join(METHODS)}")
        if not 0 <= self.seed < SEED_LIMIT:  # the data order's numpy seed and noisy()'s bits
            raise MoreError(f"--seed must be in 0..{SEED_LIMIT - 1}, got {self.seed}")
        for name in ("steps", "batch_size", "log_every", "val_every", "checkpoint_every",
                     "val_batches"):  # fmt: skip
            if getattr(self, name) < 1:
                raise MoreError(f"--{name.replace('_', '-')} must be >= 1")
        for name in ("workers", "lr_warmup", "threads"):
            if getattr(self, name) < 0:
                raise MoreError(f"--{name.replace('_', '-')} must be >= 0")
        # Written as "not x > 0" so that NaN is refused too.
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise MoreError(f"--lr must be a positive number, got {self.lr}")
        if not (self.clip > 0 and math.isfinite(self.clip)):
            raise MoreError(f"--clip must be a positive number, got {self.clip}")
        for name in ("weight_decay", "gate_weight", "history_noise_m"):
            v = getattr(self, name)
            if not (v >= 0 and math.isfinite(v)):
                raise MoreError(f"--{name.replace('_', '-')} must be >= 0, got {v}")
        for name in ("warmup_fraction", "lr_final_ratio"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise MoreError(f"--{name.replace('_', '-')} must be in [0, 1]")
        for name in ("object_points", "tool_points"):
            v = getattr(self, name)
            if v is not None and v < 1:
                raise MoreError(f"--{name.replace('_', '-')} must be >= 1")
        if self.pretrained_static is not None and not Path(self.pretrained_static).is_file():
            raise MoreError(f"--pretrained-static {self.pretrained_static}: no such file")
        check_device(self.device)
        if self.amp not in ("auto", "on", "off"):
            raise MoreError("--amp must be auto, on or off")
        self.model_config()  # the size and the point counts
        if self.mix is not None:
            parse_mix(self.mix)

    def model_config(self) -> ModelConfig:
        over = {
            k: v
            for k, v in (("object_points", self.object_points), ("tool_points", self.tool_points))
            if v is not None
        }
        return model_config(self.config, self.method, **over)

    def to_json(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        for k, v in d.items():
            if isinstance(v, Path):
                d[k] = str(v)
        return d


SEED_LIMIT = 1 << 22
"""Seeds below this: :func:`noisy` packs ``seed << 40`` into a generator's 63 bits."""

# Fields that may differ between the original run and its --resume (they do not
# change what is computed). --data and --out may move (another machine's path, another
# spelling): the data itself is held to the run's by data_digest, the run is the
# folder's own; --init and --pretrained-static only seed step 0 (a resume loads the
# checkpoint's weights over them).
_RESUMABLE = {"resume", "progress", "steps", "log_every", "val_every", "checkpoint_every", "data",
              "out", "init", "pretrained_static"}  # fmt: skip


def data_digest(data: Path) -> str:
    """A digest of the datasets under ``data``: their manifests' contents and where they lie
    inside it (not the folder's own path, which another machine spells otherwise)."""
    import hashlib

    h = hashlib.sha256()
    for manifest in sorted(Path(data).rglob("manifest.json")):
        h.update(manifest.parent.relative_to(data).as_posix().encode() + b"\0")
        h.update(manifest.read_bytes())
    return h.hexdigest()


def _check_resume(cfg: TrainConfig, world: int) -> None:
    """Refuse, on every rank before anything is written, a --resume that would not train
    what the run would have: other data under --data, or another number of ranks (each
    rank's batch and shards depend on it, and the batches to skip are counted per rank)."""
    found = C.latest(cfg.out) if cfg.resume else None
    if found is None:
        return
    stored = C.read_run_config(cfg.out)
    digest = stored.get("data_digest")
    if digest is not None and digest != data_digest(cfg.data):
        raise MoreError(
            f"{cfg.out} was trained on other data than {cfg.data} holds (its manifests "
            "differ); resume with the run's dataset, or train a new run"
        )
    state = read_json(found[1] / "state.json", "a checkpoint state")
    ranks = int(state.get("world", 1)) if isinstance(state, dict) else 1
    if ranks != world:
        raise MoreError(
            f"{cfg.out} was trained on {ranks} rank(s), this resume runs {world}: each rank's "
            f"batches would differ; resume under torchrun --nproc-per-node {ranks} (in all)"
        )


TRACK_NOISE_K = 16
"""Neighbours a tracking-noise field is averaged over: ``calib.fusion.TRACK_SMOOTH_K``,
written again so that training does not import Open3D for one number."""


def tracking_noise(
    obj_hist: Tensor, rms: float | Tensor, generator: torch.Generator | None = None
) -> Tensor:
    """``(B, H', N, 3)`` -> noise like a camera track's, for those histories; ``rms`` is
    one length for all, or ``(B,)``, one per history.

    A tracked cloud (``calib.fusion.Track``) is the object's shape carried rigidly plus
    each frame's remainder: the nearest-point offsets to a fresh sample of the surface,
    averaged over 16 neighbours. On a rigid object that remainder is noise, new in every
    frame and smooth across the surface. So is this: per frame, Gaussian draws averaged
    over each point's ``TRACK_NOISE_K`` nearest neighbours in the history's first frame,
    scaled so that each history's offsets have RMS length ``rms`` (metres). The demo's
    rendered rig leaves 0.6-0.85 mm of rigid-fit residual per step (docs/real.md); two
    independent fields of RMS r leave about r * sqrt(2).
    """
    b, h, n, _ = obj_hist.shape
    first = obj_hist[:, 0].float()
    k = min(TRACK_NOISE_K, n)
    near = torch.cdist(first, first).topk(k, dim=-1, largest=False).indices  # (B, N, k)
    draws = torch.randn(b, h, n, 3, device=obj_hist.device, generator=generator)
    index = near.reshape(b, 1, n * k, 1).expand(b, h, n * k, 3)
    field = draws.gather(2, index).view(b, h, n, k, 3).mean(dim=3)
    length = field.square().sum(-1).mean(dim=(1, 2)).sqrt().clamp_min(1e-12)  # (B,)
    scale = torch.as_tensor(rms, dtype=field.dtype, device=field.device) / length
    return (field * scale.view(b, 1, 1, 1)).to(obj_hist.dtype)


NOISE_RANKS = 256
"""Ranks that :func:`noisy`'s seeds keep apart (the rank takes the seed's low 8 bits)."""


def check_noise_ranks(cfg: TrainConfig, world: int) -> None:
    """Refuse ``--history-noise-m`` over more ranks than its seeds keep apart: rank 256 at
    step s would draw rank 0's noise of step s xor 1."""
    if cfg.history_noise_m > 0 and world > NOISE_RANKS:
        raise MoreError(f"--history-noise-m draws its noise per rank for at most {NOISE_RANKS} "
                        f"ranks; this run has {world}")  # fmt: skip


def noisy(batch: Batch, cfg: TrainConfig, step: int, rank: int) -> Batch:
    """``batch`` with ``--history-noise-m`` tracking noise in its histories (targets as they
    were). Step ``step`` of rank ``rank`` draws from its own generator, so a resumed run
    draws what the uninterrupted one did, and each rank draws its own."""
    if cfg.history_noise_m <= 0:
        return batch
    oh = batch.obj_hist
    g = torch.Generator(device=oh.device)
    g.manual_seed((cfg.seed << 40) ^ (step << 8) ^ rank)
    rms = cfg.history_noise_m * torch.rand(oh.shape[0], device=oh.device, generator=g)
    return batch._replace(obj_hist=oh + tracking_noise(oh, rms, g))


class Objective(nn.Module):
    """The whole training forward (rollout + loss) as one module, so DDP sees one forward."""

    def __init__(self, model: WorldModel, cfg: TrainConfig) -> None:
        super().__init__()
        self.model = model
        self.gate_weight = cfg.gate_weight
        self.teacher = model.cfg.method == "no-self-rollout"

    def forward(self, b: Batch, label_routing: bool) -> tuple[Tensor, Tensor, Tensor]:
        m = self.model.cfg
        routing = "label" if label_routing else "gate"
        r = rollout(
            self.model,
            b.obj_hist,
            b.tool_seq,
            m.horizon,
            routing=routing,
            labels=b.regime,
            truth=b.target if self.teacher else None,
        )
        mse = ((r.preds.float() - b.target) / LOSS_UNIT).square().sum(-1).mean(dim=(0, 2)).sum()
        ce = torch.zeros((), device=mse.device)
        if m.gated:
            ce = torch.stack(
                [F.cross_entropy(lg.float(), b.regime) for lg in r.logits if lg is not None]
            ).mean()
        return mse + self.gate_weight * ce, mse.detach(), ce.detach()


def train_step(
    objective: nn.Module,
    optim: torch.optim.Optimizer,
    params: list[nn.Parameter],
    batch: Batch,
    lr: float,
    label_routing: bool,
    clip: float,
) -> Tensor:
    """One optimiser step; returns ``[loss, mse_cm2, gate_ce]`` of this process's batch."""
    for group in optim.param_groups:
        group["lr"] = lr
    loss, mse, ce = objective(batch, label_routing)
    # Backward even for a non-finite loss, so DDP ranks stay in step; the caller stops
    # the run before any checkpoint holds the spoilt weights.
    optim.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(params, clip)
    optim.step()
    return torch.stack([loss.detach(), mse, ce])


def lr_at(step: int, cfg: TrainConfig) -> float:
    """Linear warm-up, then cosine decay to ``lr_final_ratio * lr`` at ``steps``."""
    if step < cfg.lr_warmup:
        return cfg.lr * (step + 1) / cfg.lr_warmup
    span = max(1, cfg.steps - cfg.lr_warmup)
    frac = min(1.0, (step - cfg.lr_warmup) / span)
    floor = cfg.lr * cfg.lr_final_ratio
    return floor + (cfg.lr - floor) * 0.5 * (1.0 + math.cos(math.pi * frac))


@dataclass
class TrainResult:
    run: Path
    steps: int
    seconds: float
    final_loss: float
    parameters: int


def _distributed() -> tuple[int, int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    return rank, world, local


def _device(cfg: TrainConfig, local_rank: int) -> torch.device:
    device = resolve_device(cfg.device, local_rank)
    if device.type == "cuda":
        torch.cuda.set_device(device)
    _autocast(cfg, device)  # --amp on without bfloat16: refused now, before --out is claimed
    return device


def _autocast(cfg: TrainConfig, device: torch.device) -> contextlib.AbstractContextManager[Any]:
    bf16_ok = device.type == "cuda" and torch.cuda.is_bf16_supported()
    if cfg.amp == "on" and not bf16_ok:
        raise MoreError("--amp on needs a GPU with bfloat16 support")
    if cfg.amp == "off" or not bf16_ok:
        return contextlib.nullcontext()
    return torch.autocast("cuda", dtype=torch.bfloat16)


def first_steps(cfg: TrainConfig) -> int:
    """The ``--steps`` the run was started with (its config.json keeps them; a resume
    with other ``--steps`` does not rewrite them): the label-routed warm-up is that
    run's, so a longer resume does not route by label again after joint fine-tuning."""
    path = cfg.out / C.CONFIG_NAME
    if not path.is_file():
        return cfg.steps
    return int(C.read_run_config(cfg.out)["train"].get("steps", cfg.steps))


def _prepare_run(cfg: TrainConfig, mcfg: ModelConfig) -> None:
    """Claim ``--out`` as a run folder and write config.json, or check --resume against it.

    A config.json without any checkpoint is what a start that failed left behind: it
    holds nothing to continue, so it is replaced by this run's.
    """
    path = cfg.out / C.CONFIG_NAME
    if cfg.resume and not path.is_file():
        raise MoreError(f"{cfg.out}: nothing to resume (no {C.CONFIG_NAME})")
    claim_folder(cfg.out, "run", allow_unmarked=_unmarked_run(cfg.out))
    mine = {"model": mcfg.to_json(), "train": cfg.to_json(), "data_digest": data_digest(cfg.data)}
    if path.is_file() and C.latest(cfg.out) is not None:
        if not cfg.resume:
            raise MoreError(
                f"{cfg.out} already holds a run; pass --resume to continue it, "
                "or choose another --out"
            )
        stored = C.read_run_config(cfg.out)
        if stored["model"] != mine["model"]:
            s = ModelConfig.from_json(stored["model"])
            raise MoreError(
                f"{cfg.out} was trained with config {s.name}/{s.method}; you asked for "
                f"{mcfg.name}/{mcfg.method} (the checkpoint comes from another config)"
            )
        # An option newer than the stored run reads as its default: the run had it off.
        defaults = TrainConfig.__dataclass_fields__
        changed = sorted(
            k
            for k, v in mine["train"].items()
            if k not in _RESUMABLE and stored["train"].get(k, defaults[k].default) != v
        )
        if changed:
            raise MoreError(
                f"{cfg.out}: --resume with different training option(s) {', '.join(changed)}; "
                "rerun with the original values"
            )
        return
    write_json_atomic(path, mine)


RUN_CONTENTS = {C.CONFIG_NAME, "metrics.csv", "tb", "checkpoints", "ranks"}
"""What a run folder holds; an unmarked folder of only these (with a config) is a run."""


def _unmarked_run(out: Path) -> bool:
    """True for a run folder written before folders were marked, a failed start's included."""
    out = Path(out)
    return (out / C.CONFIG_NAME).is_file() and {p.name for p in out.iterdir()} <= RUN_CONTENTS


def _check_inputs(
    cfg: TrainConfig, mcfg: ModelConfig, rank: int = 0
) -> tuple[list[Any], list[Any]]:
    """The train and val episodes, after the folders' kinds; nothing is written yet."""
    if rank == 0:  # the writer's check (another rank may look while rank 0 claims it)
        check_folder(cfg.out, "run", allow_unmarked=_unmarked_run(cfg.out))
    require_kind(cfg.data, "dataset", "--data")
    train_refs = scan(cfg.data, "train", mcfg) if cfg.mix is None else _mix_refs(cfg, mcfg)
    try:
        val_refs = scan(cfg.data, "val", mcfg)
    except EmptySplit:
        val_refs = []  # a small dataset may have no validation object; training still runs
    return train_refs, val_refs


CSV_FIELDS = ["step", "stage", "lr", "loss", "mse_cm2", "gate_ce", "val_mse_cm2", "seconds"]


def _trim_csv(path: Path, step: int) -> None:
    """Drop rows logged after ``step`` (written before a crash past the last checkpoint)."""
    if not path.is_file():
        return
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    if not rows:
        return
    # A row cut mid-write by the crash has fewer fields (or a cut number): not kept.
    whole = [r for r in rows[1:] if len(r) == len(CSV_FIELDS) and r[0].isdigit()]
    kept = [rows[0]] + [r for r in whole if int(r[0]) <= step]
    # atomic_path's temporary is the kind remove_stale_temporaries knows to clear.
    with atomic_path(path) as tmp, open(tmp, "w", newline="") as fh:
        csv.writer(fh).writerows(kept)


class MetricsLog:
    """Rank 0's record of a run: metrics.csv rows and the same scalars for TensorBoard."""

    def __init__(self, run: Path, start: int) -> None:
        from torch.utils.tensorboard import SummaryWriter

        self.csv = run / "metrics.csv"
        _trim_csv(self.csv, start)
        # The row logged at the checkpoint's own step is kept (the resume starts after it).
        self.tb = SummaryWriter(str(run / "tb"), purge_step=start + 1 if start else None)
        if not self.csv.is_file():
            with open(self.csv, "w", newline="") as fh:
                csv.writer(fh).writerow(CSV_FIELDS)

    def row(self, step: int, stage: str, lr: float, stats: Tensor, val_mse: float | None,
            seconds: float) -> None:  # fmt: skip
        loss, mse, ce = (float(x) for x in stats)
        with open(self.csv, "a", newline="") as fh:
            csv.writer(fh).writerow([
                step, stage, f"{lr:.6g}", f"{loss:.6g}", f"{mse:.6g}", f"{ce:.6g}",
                "" if val_mse is None else f"{val_mse:.6g}", f"{seconds:.1f}",
            ])  # fmt: skip
        for name, value in (("train/loss", loss), ("train/mse_cm2", mse),
                            ("train/gate_ce", ce), ("train/lr", lr)):  # fmt: skip
            self.tb.add_scalar(name, value, step)
        if val_mse is not None:
            self.tb.add_scalar("val/mse_cm2", val_mse, step)

    def close(self) -> None:
        self.tb.close()


def train(cfg: TrainConfig) -> TrainResult:
    """Train (or resume) the run ``cfg.out``; see the module docstring.

    Order: the config is valid (``__post_init__``), the input and output folders are
    of the right kind and the data fits the model; only then is ``--out`` written.
    """
    t0 = time.perf_counter()
    mcfg = cfg.model_config()
    rank, world, local = _distributed()
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    if cfg.method == "heuristic":
        if rank == 0:
            _check_inputs(cfg, mcfg)  # the same data checks as a learned run
            _prepare_run(cfg, mcfg)
            C.save_checkpoint(cfg.out, 0, build_model(mcfg), None, {"stage": "none"})
        return TrainResult(cfg.out, 0, time.perf_counter() - t0, float("nan"), 0)
    if cfg.batch_size % world:
        raise MoreError(f"--batch-size {cfg.batch_size} does not split over {world} ranks")
    check_noise_ranks(cfg, world)
    device = _device(cfg, local)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    try:
        return _train(cfg, mcfg, rank, world, device, t0)
    finally:
        if world > 1 and dist.is_initialized():
            dist.destroy_process_group()


def _build(
    cfg: TrainConfig, mcfg: ModelConfig, device: torch.device
) -> tuple[WorldModel, torch.optim.Optimizer, list[nn.Parameter], int]:
    """The model and its optimiser, from the newest checkpoint under --resume: and its step."""
    torch.manual_seed(cfg.seed)
    model = build_model(mcfg)
    assert isinstance(model, WorldModel)
    found = C.latest(cfg.out) if cfg.resume else None
    if cfg.pretrained_static is not None and found is None:
        model.static.load_pretrained(cfg.pretrained_static)
    if cfg.freeze_static:
        model.static.freeze()
    model.to(device)
    params = [p for p in model.parameters() if p.requires_grad]
    optim = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    start = 0
    if found is not None:
        start, folder = found
        C.load_weights(model, folder / "model.safetensors", mcfg.name)
        C.load_optimizer(optim, folder)
    elif cfg.init is not None:
        init_weights(model, mcfg, cfg.init)
    return model, optim, params, start


def _train(
    cfg: TrainConfig,
    mcfg: ModelConfig,
    rank: int,
    world: int,
    device: torch.device,
    t0: float,
) -> TrainResult:
    # Data flow: shards -> per-rank batch stream -> rollout + loss -> optimiser step;
    # rank 0 logs every --log-every steps, validates every --val-every, and every rank
    # takes part in each checkpoint.
    train_refs, val_refs = _check_inputs(cfg, mcfg, rank)
    _check_resume(cfg, world)
    if rank == 0:
        _prepare_run(cfg, mcfg)
        for folder in (cfg.out, C.ckpt_root(cfg.out), cfg.out / "ranks"):
            remove_stale_temporaries(folder)  # a crash's half-written files and checkpoints
        if not val_refs:
            print(f"note: {cfg.data} has no val split; training runs without validation")
        for line in loader_notes(cfg, train_refs, world):
            print(line)
    if world > 1:
        dist.barrier()

    model, optim, params, start = _build(cfg, mcfg, device)
    objective: nn.Module = Objective(model, cfg)
    if world > 1:
        objective = nn.parallel.DistributedDataParallel(
            objective, device_ids=[device.index] if device.type == "cuda" else None
        )

    stream = _stream(cfg, mcfg, train_refs, rank, world)
    val = _val_batches(val_refs, mcfg, cfg) if rank == 0 and val_refs else []
    log = MetricsLog(cfg.out, start) if rank == 0 else None
    bar = tqdm(
        total=cfg.steps,
        initial=start,
        disable=not cfg.progress or rank != 0,
        desc=f"train {mcfg.name}/{mcfg.method}",
        unit="step",
        dynamic_ncols=True,
    )
    warm_steps = round(cfg.warmup_fraction * first_steps(cfg)) if mcfg.gated else 0
    before = trained_seconds(cfg.out) if start else 0.0  # wall time of the runs resumed
    loss_value = float("nan")
    model.train()
    data = batches(stream, cfg.workers, skip=start) if start < cfg.steps else iter(())
    for step in range(start, cfg.steps):
        b = noisy(Batch(*(x.to(device) for x in next(data))), cfg, step, rank)
        lr = lr_at(step, cfg)
        label_routing = step < warm_steps
        with _autocast(cfg, device):
            stats = train_step(objective, optim, params, b, lr, label_routing, cfg.clip)
        if world > 1:  # first: a NaN on one rank reaches all, and every rank stops alike
            dist.all_reduce(stats)
            stats /= world
        if not torch.isfinite(stats[0]):
            raise MoreError(f"loss became {float(stats[0])} at step {step}; lower --lr")
        loss_value = float(stats[0])
        done = step + 1
        bar.update(1)
        validate = bool(val) and (done % cfg.val_every == 0 or done == cfg.steps)
        if log is not None and (done % cfg.log_every == 0 or done == cfg.steps or validate):
            stage = "warm" if label_routing else "joint"
            bar.set_postfix(loss=f"{loss_value:.4f}", stage=stage)
            val_mse = _validate(model, val, device) if validate else None
            log.row(done, stage, lr, stats, val_mse, time.perf_counter() - t0)
        if done % cfg.checkpoint_every == 0 or done == cfg.steps:
            seconds = before + time.perf_counter() - t0
            _checkpoint(cfg, done, model, optim, rank, world, seconds)
    bar.close()
    if log is not None:
        log.close()
    return TrainResult(
        cfg.out, cfg.steps, time.perf_counter() - t0, loss_value, count_parameters(model)
    )


def _checkpoint(
    cfg: TrainConfig,
    step: int,
    model: WorldModel,
    optim: torch.optim.Optimizer,
    rank: int,
    world: int,
    seconds: float,
) -> None:
    if rank == 0:
        extra = {"world": world, "machine": machine(), "train_seconds": round(seconds, 1)}
        C.save_checkpoint(cfg.out, step, model, optim, extra)
    if world > 1:
        # Every rank records a digest of its weights: the replicas must agree exactly.
        write_json_atomic(
            cfg.out / "ranks" / f"rank-{rank}.json",
            {"step": step, "rank": rank, "sha256": C.weights_digest(model)},
        )
        dist.barrier()


def _stream(
    cfg: TrainConfig, mcfg: ModelConfig, refs: list[Any], rank: int, world: int
) -> ShardStream | MixedStream:
    """The training batches: one stream of every episode, or the --mix of named datasets."""
    if cfg.mix is None:
        return ShardStream(refs, mcfg, cfg.batch_size // world, cfg.seed, rank, world)
    mix = parse_mix(cfg.mix)
    sizes = mix_sizes(cfg.batch_size // world, list(mix.values()))
    groups = mix_groups(cfg, refs)
    streams = [ShardStream(groups[name], mcfg, size, cfg.seed, rank, world)
               for name, size in zip(mix, sizes, strict=True)]  # fmt: skip
    return MixedStream(streams)


def mix_groups(cfg: TrainConfig, refs: list[Any]) -> dict[str, list[Any]]:
    """The --mix's datasets by name, each with its episodes of ``refs``."""
    assert cfg.mix is not None
    return {name: [r for r in refs if (cfg.data / name) in r.shard.parents]
            for name in parse_mix(cfg.mix)}  # fmt: skip


def loader_notes(cfg: TrainConfig, refs: list[Any], world: int) -> list[str]:
    """A line for each stream whose shards are fewer than its loader processes: each
    process streams whole shards, so the extra ones end at once and the rest do the work
    (nothing is lost; the run is slower than the --workers asked)."""
    procs = world * max(cfg.workers, 1)
    groups = {"--data": refs} if cfg.mix is None else {
        f"--mix {name}": mine for name, mine in mix_groups(cfg, refs).items()
    }  # fmt: skip
    notes = []
    for what, mine in groups.items():
        shards = len({r.shard for r in mine})
        if shards < procs:
            notes.append(f"note: {what} has {shards} shard(s) for {procs} loader process(es) "
                         f"({world} rank(s) x {max(cfg.workers, 1)}): {procs - shards} will "
                         "have none to read")  # fmt: skip
    return notes


def _mix_refs(cfg: TrainConfig, mcfg: ModelConfig) -> list[Any]:
    """The train episodes of every dataset the --mix names (each a folder in --data)."""
    assert cfg.mix is not None
    refs: list[Any] = []
    for name in parse_mix(cfg.mix):
        folder = cfg.data / name
        if not folder.is_dir():
            raise MoreError(f"--mix {name}: {folder} is not a dataset folder inside --data")
        require_kind(folder, "dataset", f"--mix {name}")
        refs += scan(folder, "train", mcfg)
    return refs


def _val_batches(refs: list[Any], mcfg: ModelConfig, cfg: TrainConfig) -> list[Batch]:
    """The fixed validation batches. A bad val episode is refused as a training one is (it
    was dropped without a word); a val split too small for one batch, or for
    --val-batches of them, is said once (no validation, or windows seen twice)."""
    stream = ShardStream(refs, mcfg, cfg.batch_size, seed=12345)
    out: list[Batch] = []
    for item in stream:
        if len(out) >= cfg.val_batches:
            break
        if not isinstance(item, Batch):
            raise MoreError(f"val split: {item.message}")
        out.append(item)
    windows = sum(max(0, r.frames - mcfg.history - mcfg.horizon + 1) for r in refs)
    if not out:
        print(f"note: the val split holds {windows} window(s), under one batch of "
              f"{cfg.batch_size}; training runs without validation")  # fmt: skip
    elif windows < len(out) * cfg.batch_size:
        print(f"note: the val split holds {windows} window(s); its {len(out)} batch(es) of "
              f"{cfg.batch_size} see some twice")  # fmt: skip
    return out


@torch.no_grad()
def _validate(model: WorldModel, val: list[Batch], device: torch.device) -> float:
    was = model.training
    model.eval()
    total = 0.0
    for b in val:
        b = Batch(*(x.to(device) for x in b))
        r = rollout(model, b.obj_hist, b.tool_seq, model.cfg.horizon, routing="gate")
        total += float(((r.preds - b.target) / LOSS_UNIT).square().sum(-1).mean(dim=(0, 2)).sum())
    model.train(was)
    return total / len(val)


def describe(result: TrainResult) -> str:
    return json.dumps(
        {
            "run": str(result.run),
            "steps": result.steps,
            "seconds": round(result.seconds, 1),
            "final_loss": result.final_loss,
            "parameters": result.parameters,
        }
    )
