"""The geometric segmenter against rendered masks; the sam3 adapter's contract; perception.

Rendered one-object scenes (tests/real/scenes.py): rigid and deformable assets of the
sim library, flat and thin ones included, each at a random pose on the table.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.spatial import cKDTree

from more.core.errors import MoreError
from more.plan.driver import PerceptionLost
from more.real.perception import Perception, PerceptionOptions
from more.real.segment import GeometricSegmenter, NoObject, SeveralObjects, make_segmenter
from more.real.segment_sam3 import Sam3Segmenter
from tests.real import scenes

ASSETS = [
    "rigid/prim_plank",  # thin (1.4 cm)
    "rigid/prim_disk",  # flat
    "rigid/prim_flat_box",
    "rigid/mug",
    "rigid/duck",
    "rigid/toy_shape_sorter",
    "rigid/rand_007",
    "deform/flat_box",  # flat, deformable
    "deform/torus",
    "deform/bunny",
    "deform/capsule",
]
IOU_MIN = 0.9


@pytest.fixture(scope="module")
def rig() -> tuple[dict, dict]:
    return scenes.rig(3)


def _place(k: int) -> tuple[tuple[float, float], float]:
    rng = np.random.default_rng([11, k])
    return (0.5 + float(rng.uniform(-0.04, 0.04)), float(rng.uniform(-0.04, 0.04))), float(
        rng.uniform(-np.pi, np.pi)
    )


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_geometric_masks_match_rendered_masks(rig: tuple[dict, dict]) -> None:
    cams, poses = rig
    seg = GeometricSegmenter()
    results, views = {}, {}
    for k, asset in enumerate(ASSETS):
        xy, yaw = _place(k)
        scene = scenes.render([(asset, xy, yaw)], cams, poses, seed=k)
        masks = seg.masks(scene.views)
        seen = [s for s in scene.views if scene.masks[s].sum() > 50]
        views[asset] = len(seen)
        results[asset] = float(np.mean([scenes.iou(masks[s], scene.masks[s]) for s in seen]))
    assert min(views.values()) >= 2, views  # every object was judged in several views
    assert all(v >= IOU_MIN for v in results.values()), results


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_no_object_several_objects_and_a_seed(rig: tuple[dict, dict]) -> None:
    cams, poses = rig
    empty = scenes.render([], cams, poses, seed=0)
    with pytest.raises(NoObject, match="nothing stands on the table"):
        GeometricSegmenter().masks(empty.views)
    two = scenes.render(
        [("rigid/prim_sphere", (0.5, 0.08), 0.0), ("rigid/prim_sphere", (0.5, -0.08), 0.0)],
        cams, poses, seed=1,
    )  # fmt: skip
    with pytest.raises(SeveralObjects, match="2 objects"):
        GeometricSegmenter().masks(two.views)
    from more.real.segment import GeometricOptions

    seeded = GeometricSegmenter(GeometricOptions(seed=(0.5, 0.08, 0.0))).masks(two.views)
    seen = [s for s in two.views if two.masks[s].sum() > 50]
    assert np.mean([scenes.iou(seeded[s], two.masks[s]) for s in seen]) >= IOU_MIN
    # Perception says why it lost the object.
    per = Perception(scenes.rig_json(cams, poses), GeometricSegmenter())
    with pytest.raises(PerceptionLost, match="no object mask"):
        per.observe(empty.frameset())


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_perception_tracks_the_true_surface(rig: tuple[dict, dict]) -> None:
    cams, poses = rig
    per = Perception(scenes.rig_json(cams, poses), GeometricSegmenter(), PerceptionOptions())
    first = scenes.render([("rigid/prim_hex_prism", (0.5, 0.0), 0.2)], cams, poses, seed=5)
    pts = per.observe(first.frameset(0))
    assert pts.shape == (512, 3) and pts.dtype == np.float32
    d, _ = cKDTree(first.surface).query(pts)
    assert np.sqrt(np.mean(d**2)) < 2e-3  # world frame, against the true surface
    moved = scenes.render([("rigid/prim_hex_prism", (0.51, 0.0), 0.2)], cams, poses, seed=6)
    after = per.observe(moved.frameset(1))
    # Tracked: point i moves with the object (1 cm along x), not re-sampled.
    step = after - pts
    assert np.median(step[:, 0]) == pytest.approx(0.01, abs=2e-3)
    assert np.median(np.abs(step[:, 1:])) < 2e-3
    far = scenes.render([("rigid/prim_hex_prism", (0.6, 0.0), 0.2)], cams, poses, seed=7)
    with pytest.raises(PerceptionLost, match="jumped"):
        per.observe(far.frameset(2))
    per.reset()
    assert per.observe(far.frameset(3)).shape == (512, 3)


class StandInProcessor:
    """Has Sam3Processor's two calls; returns the given masks and scores for every image."""

    def __init__(self, masks: np.ndarray, scores: list[float]) -> None:
        self.masks, self.scores = masks, scores
        self.calls: list[Any] = []

    def set_image(self, image: Any) -> dict[str, Any]:
        self.calls.append(("image", image.size, image.mode))
        return {"image": image}

    def set_text_prompt(self, state: dict[str, Any], prompt: str) -> dict[str, Any]:
        self.calls.append(("prompt", prompt))
        return {"masks": self.masks, "scores": np.asarray(self.scores), "boxes": None}


def _views(h: int = 48, w: int = 64) -> dict[str, Any]:
    from more.core.capture import CameraInfo
    from more.real.segment import View

    cam = CameraInfo(w, h, np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]]))
    return {"c": View(cam, np.eye(4), np.zeros((h, w, 3), np.uint8), np.zeros((h, w), np.uint16))}


class _Fixed:
    """A segmenter that returns the masks it was given (for the perception's own checks)."""

    name = "fixed"

    def __init__(self, masks: dict[str, np.ndarray]) -> None:
        self._masks = masks

    def masks(self, views: Any) -> dict[str, np.ndarray]:
        return self._masks


def test_perception_refuses_too_few_points_and_unknown_cameras() -> None:
    from more.real.realsense import CameraFrame, FrameSet

    views = _views()
    cam = views["c"].camera
    rig = {"cameras": {"c": {**cam.to_json(), "T_world_cam": np.eye(4).tolist()}}}
    depth = np.full((48, 64), 500, np.uint16)
    frames = FrameSet(0, {"c": CameraFrame(np.zeros((48, 64, 3), np.uint8), depth, 0.0, 0.0)})
    small = np.zeros((48, 64), bool)
    small[20:30, 20:30] = True  # 100 pixels, fewer than the 512 points asked for
    with pytest.raises(PerceptionLost, match="too few object points"):
        Perception(rig, _Fixed({"c": small})).observe(frames)
    with pytest.raises(PerceptionLost, match="no object mask in any of the 1 view"):
        Perception(rig, _Fixed({"c": np.zeros((48, 64), bool)})).observe(frames)
    other = FrameSet(0, {"x": frames.frames["c"]})
    with pytest.raises(MoreError, match="camera x is not in rig"):
        Perception(rig, _Fixed({"c": small})).observe(other)


def test_sam3_adapter_contract(tmp_path: Path) -> None:
    one = np.zeros((1, 1, 48, 64), bool)
    one[0, 0, 10:20, 5:15] = True
    proc = StandInProcessor(one, [0.9])
    seg = Sam3Segmenter(prompt=" box ", processor=proc)
    masks = seg.masks(_views())
    assert masks["c"].dtype == bool and masks["c"].sum() == 100 and masks["c"][15, 10]
    assert proc.calls == [("image", (64, 48), "RGB"), ("prompt", "box")]
    # Several confident detections: refused; a weak second one is not a detection.
    two = np.concatenate([one, one], axis=0)
    with pytest.raises(SeveralObjects, match="2 objects match 'box'"):
        Sam3Segmenter(prompt="box", processor=StandInProcessor(two, [0.8, 0.7])).masks(_views())
    got = Sam3Segmenter(prompt="box", processor=StandInProcessor(two, [0.8, 0.2])).masks(_views())
    assert got["c"].sum() == 100
    with pytest.raises(NoObject, match="no object matches 'box'"):
        Sam3Segmenter(prompt="box", processor=StandInProcessor(one, [0.1])).masks(_views())
    with pytest.raises(MoreError, match="sam3 returned masks"):
        Sam3Segmenter(prompt="box", processor=StandInProcessor(one[..., :10], [0.9])).masks(
            _views()
        )
    # Local files only, one line naming what is missing.
    with pytest.raises(MoreError, match="needs a text prompt"):
        Sam3Segmenter(prompt="", processor=proc)
    with pytest.raises(MoreError, match=r"checkpoint .*sam3\.pt.* not found.*--weights"):
        make_segmenter("sam3", prompt="box", weights=tmp_path / "sam3.pt")
    (tmp_path / "sam3.pt").write_bytes(b"x")
    with pytest.raises(MoreError, match=r"bpe_simple_vocab_16e6\.txt\.gz.*--tokenizer"):
        make_segmenter("sam3", prompt="box", weights=tmp_path / "sam3.pt", tokenizer=None)
    with pytest.raises(MoreError, match="unknown segmenter 'magic'"):
        make_segmenter("magic")
