"""``more eval`` on several processes or Ray tasks: the episodes split across tasks.

:func:`more.model.metrics.evaluate` cuts the split into consecutive groups of
chunks (:func:`split`); each task (:func:`eval_chunks`) rolls every method out on
its group and returns the running sums, and :func:`merge` adds them up in task
order, so the per-step curves keep the order of a local run and every mean equals
it up to the order of the float additions. The models travel as their configs and
weights (put once into Ray's object store), not as paths to reload.
"""

from __future__ import annotations

import itertools
from collections import defaultdict
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from more.core.episode import read_episode
from more.core.errors import MoreError
from more.core.executor import Done, Failed, Outcome, Tick, fetch
from more.model.data import EpisodeRef, check_finite, episode_windows
from more.model.device import resolve_device
from more.model.metrics import MIX_OWN, MIX_TOP, _Acc, step_metrics
from more.model.world_model import Model, build_model, rollout

Sums = dict[str, dict[str, _Acc]]


def split(chunks: list[list[EpisodeRef]], groups: int) -> list[list[list[EpisodeRef]]]:
    """At most ``groups`` consecutive, near-equal runs of ``chunks``."""
    cut = np.linspace(0, len(chunks), min(len(chunks), groups) + 1).round().astype(int)
    return [chunks[a:b] for a, b in itertools.pairwise(cut)]


@dataclass
class EvalJob:
    """Consecutive chunks for one task; ``methods`` holds the models, or (on another
    process) a handle to their configs and weights."""

    methods: Any
    names: list[str]
    chunks: list[list[EpisodeRef]]
    device: str
    precision: str = "fp32"


def weights(model: Model) -> dict[str, torch.Tensor]:
    return {k: v.detach().cpu() for k, v in model.state_dict().items()}


def value(outcome: Outcome) -> Sums:
    if isinstance(outcome, Failed):
        raise MoreError(f"eval: a task died {outcome.tries} times ({outcome.reason}); rerun it")
    assert isinstance(outcome, Done)
    sums: Sums = outcome.value
    return sums


def eval_chunks(job: EvalJob, tick: Tick) -> Sums:
    """The task body: every method on the job's chunks; returns the running sums."""
    methods = fetch(job.methods)
    device = resolve_device(job.device)  # "auto" on a node: that node's own
    models = []
    for _, model, mcfg, _, *weights in methods:
        if model is None:  # shipped: rebuilt from the weights, not from the run folder
            model = build_model(mcfg)
            model.load_state_dict(weights[0])
        model.precision = job.precision
        models.append((model.to(device).eval(), mcfg))
    ref_cfg, h = models[0][1], models[0][1].history
    acc: Sums = {n: defaultdict(_Acc) for n in job.names}
    with torch.no_grad():
        for chunk in job.chunks:
            regime = chunk[0].regime
            eps = [read_episode(r.shard, r.index) for r in chunk]
            for ep, ref in zip(eps, chunk, strict=True):
                check_finite(ep, ref)
            label = ref_cfg.experts.index(regime)
            parts = [episode_windows(ep, ref_cfg, ref_cfg.horizon) for ep in eps]
            w = {
                k: torch.from_numpy(np.concatenate([p[k] for p in parts])).to(device)
                for k in parts[0]
            }
            obj = torch.from_numpy(np.stack([ep.object_points for ep in eps])).to(device)
            tool = torch.from_numpy(np.stack([ep.tool_points for ep in eps])).to(device)
            long_steps = obj.shape[1] - h
            for (model, mcfg), name in zip(models, job.names, strict=True):
                a = acc[name][regime]
                r = rollout(model, w["obj_hist"], w["tool_seq"], mcfg.horizon)
                cur = w["obj_hist"][:, -1:].expand_as(r.preds)
                for k, v in step_metrics(r.preds, w["target"], cur, regime).items():
                    a.add(k, v)
                if mcfg.gated and r.routes[0] is not None:
                    a.gate_hits += int((r.routes[0] == label).sum())
                    a.gate_total += r.routes[0].numel()
                if mcfg.mixes_softly and r.logits[0] is not None:
                    mix = r.logits[0].double().softmax(dim=-1)  # the weights it mixes by
                    a.add(MIX_TOP, mix.max(dim=-1).values)
                    a.add(MIX_OWN, mix[:, label])
                lr = rollout(model, obj[:, :h], tool, long_steps)
                start = obj[:, h - 1 : h].expand_as(lr.preds)
                m = step_metrics(lr.preds, obj[:, h:], start, regime)
                for k, v in m.items():
                    a.add(k, v, long=True)
                for i in range(len(eps)):
                    a.per_step["rmse"].append(m["rmse"][i].tolist())
                    a.per_step["cd"].append(m["cd"][i].tolist())
            tick(len(chunk))
    return acc


def merge(parts: list[Sums], names: list[str]) -> Sums:
    """The tasks' running sums as one, in task order (so the per-step curves keep their order)."""
    acc: Sums = {n: defaultdict(_Acc) for n in names}
    for part in parts:
        for name, regimes in part.items():
            for regime, p in regimes.items():
                a = acc[name][regime]
                for field in ("sums", "counts", "long_sums", "long_counts"):
                    mine, theirs = getattr(a, field), getattr(p, field)
                    for k, v in theirs.items():
                        mine[k] += v
                for k, curves in p.per_step.items():
                    a.per_step[k] += curves
                a.gate_hits += p.gate_hits
                a.gate_total += p.gate_total
    return acc
