from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
import torch

from more.core.geometry import chamfer_np
from more.model import encoders
from more.model.config import ModelConfig
from more.model.world_model import Model, build_model
from more.plan import mpc as M
from tests.model.test_world_model import _perturbed
from tests.plan.conftest import FakeDriver, box_cloud

H = 8


def _sphere(n: int = 400, r: float = 0.05) -> np.ndarray:
    rng = np.random.default_rng(1)
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True) * r + np.array([0.45, 0.0, 0.06])


def test_outward_normals_of_a_sphere_are_radial() -> None:
    pts = _sphere()
    n = M.outward_normals(pts)
    radial = (pts - pts.mean(0)) / np.linalg.norm(pts - pts.mean(0), axis=1, keepdims=True)
    cos = np.einsum("ij,ij->i", n, radial)
    assert cos.min() > 0.95 and cos.mean() > 0.99  # PCA over 16 neighbours: a few degrees


def test_push_candidates_start_clear_of_the_object_and_drive_through_the_contact() -> None:
    d = FakeDriver()
    cloud = box_cloud(256)
    cfg = M.MPCConfig(contacts=16, directions=3)
    c = M.push_candidates(cloud, d.pose, d.tool_points_at, cfg, H, np.random.default_rng(0))
    assert c.poses.shape == (48, cfg.push_frames, 4, 4)
    assert c.tool_seq.shape == (48, H + cfg.push_frames, d.tool_points, 3)
    move = c.poses[:, -1, :3, 3] - c.start[:, :3, 3]
    np.testing.assert_allclose(move[:, 2], 0.0, atol=1e-12)  # horizontal pushes
    length = np.linalg.norm(move, axis=1)
    # The fake tool is a ring of 20 points, radius 1 cm: it reaches r cos(pi/20) .. r.
    reach = length - cfg.standoff_m - cfg.push_m
    assert reach.min() >= 0.01 * np.cos(np.pi / 20) - 1e-9 and reach.max() <= 0.01 + 1e-9
    # The tool at every start is clear of the object.
    for k in range(48):
        tool = c.tool_seq[k, H - 1]
        gap = np.linalg.norm(tool[:, None, :2] - cloud[None, :, :2], axis=-1).min()
        assert gap > 0.002  # oblique pushes near an edge come closer than the standoff
    # The tool history is the tool waiting at the start; the waypoints are a straight line.
    np.testing.assert_allclose(c.tool_seq[:, 0], c.tool_seq[:, H - 1])
    np.testing.assert_allclose(c.poses[:, -1, :3, 3], c.start[:, :3, 3] + move, atol=1e-12)


def test_move_candidates_are_uniform_in_the_cube() -> None:
    d = FakeDriver()
    cfg = M.MPCConfig()
    hist = np.repeat(d.tool_points_at(d.pose)[None], H, axis=0)
    c = M.move_candidates(d.pose, 0.05, hist, d.tool_points_at, cfg, H, np.random.default_rng(0),
                          samples=4000)  # fmt: skip
    delta = c.poses[:, -1, :3, 3] - d.pose[:3, 3]
    assert np.abs(delta).max() <= cfg.cube_m / 2
    # Uniform on [-a, a]: mean 0, variance a^2 / 3.
    a = cfg.cube_m / 2
    np.testing.assert_allclose(delta.mean(0), 0.0, atol=0.004)
    np.testing.assert_allclose(delta.var(0), a**2 / 3, rtol=0.08)
    np.testing.assert_allclose(c.tool_seq[0, :H], hist)  # the real history is kept


def test_choose_takes_the_best_candidate_and_stop_step() -> None:
    costs = np.array([[3.0, 2.0, 2.5], [1.9, 0.4, 0.7], [0.5, 0.6, 0.9]])
    assert M.choose(costs) == (1, 1)


def test_a_diverged_rollout_is_never_chosen() -> None:
    """A candidate whose predicted cloud holds a NaN point costs +inf (its Chamfer read 0,
    the best there is, and the planner chose it); every candidate diverged is a fault."""
    from more.plan.driver import DriverFault

    goal = box_cloud(64)
    preds = np.repeat(goal[None, None] + np.float32(0.02), 3, axis=0).repeat(2, axis=1)
    preds[1, :] = goal  # the exact goal, at both steps
    preds[2, 1, 7] = np.nan
    cands = M.Candidates(*(np.zeros((3, 2)),) * 4, "push")
    c = M.cost(preds, goal, cands, M.MPCConfig())
    assert np.isinf(c[2, 1]) and np.isfinite(np.delete(c.ravel(), 5)).all()
    assert M.choose(c)[0] == 1
    preds[1, 1, 0] = np.nan  # the exact goal diverges at its second step: its first stays
    assert M.choose(M.cost(preds, goal, cands, M.MPCConfig())) == (1, 0)
    with pytest.raises(DriverFault, match="diverged"):
        M.choose(np.full((3, 2), np.inf))


def _moving_model(precision: str = "fp32") -> Model:
    """A small model whose predictions differ from candidate to candidate: a freshly built
    one predicts no motion at all (its output layers start at zero)."""
    torch.manual_seed(0)
    cfg = ModelConfig(object_points=256, tool_points=20, object_patches=16, tool_patches=4)
    model = build_model(cfg)
    _perturbed(model, 0.1)
    model.precision = precision
    return model


def test_batched_rollout_equals_one_candidate_at_a_time() -> None:
    pred = M.ModelPredictor(_moving_model(), H, chunk=16)
    d = FakeDriver()
    cloud = box_cloud(256)
    c = M.push_candidates(cloud, d.pose, d.tool_points_at, M.MPCConfig(contacts=6, push_frames=3),
                          H, np.random.default_rng(0))  # fmt: skip
    hist = np.repeat(cloud[None], H, axis=0)
    for route in (None, 1):
        pred.route = route
        batched = pred.predict(hist, c)
        one_by_one = pred.predict(hist, c, sequential=True)
        assert batched.shape == (18, 3, 256, 3)
        assert np.abs(batched[0] - batched[17]).max() > 1e-5  # candidates predict apart
        np.testing.assert_allclose(batched, one_by_one, atol=2e-6)


def _three_chunks(precision: str) -> tuple[M.ModelPredictor, np.ndarray, M.Candidates]:
    """A moving model's predictor in chunks of 4, a history and 12 push candidates."""
    pred = M.ModelPredictor(_moving_model(precision), H, chunk=4)
    d = FakeDriver()
    cloud = box_cloud(256)
    c = M.push_candidates(cloud, d.pose, d.tool_points_at, M.MPCConfig(contacts=4, push_frames=3),
                          H, np.random.default_rng(0))  # fmt: skip
    return pred, np.repeat(cloud[None], H, axis=0), c


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_chunks_side_by_side_give_the_bits_of_chunks_in_turn(
    precision: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    pred, hist, c = _three_chunks(precision)
    pools: list[int] = []

    class CountingPool(ThreadPoolExecutor):
        def __init__(self, workers: int) -> None:
            pools.append(workers)
            super().__init__(workers)

    monkeypatch.setattr(M, "ThreadPoolExecutor", CountingPool)
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)  # one thread: the chunks run in turn
        in_turn = pred.predict(hist, c)
        torch.set_num_threads(4)  # more threads than the 3 chunks: in turn, each op split
        assert np.array_equal(pred.predict(hist, c), in_turn) and pools == []
        torch.set_num_threads(2)  # three chunks of 4 over two threads
        side_by_side = pred.predict(hist, c)
        assert pools == [2]
        assert torch.get_num_threads() == 2  # put back
    finally:
        torch.set_num_threads(before)
    assert side_by_side.shape == (12, 3, 256, 3)
    assert np.abs(in_turn[0] - in_turn[11]).max() > 1e-5  # candidates predict apart
    np.testing.assert_array_equal(side_by_side, in_turn)


def test_the_mpc_bench_counts_a_replans_flops_whatever_the_threads() -> None:
    """The FLOP counter sees only its own thread; side by side, the chunks run on others.
    And it counts ``aten`` products only: not the linear layers on oneDNN."""
    from torch.utils.flop_counter import FlopCounterMode

    from bench.mpc import replan_flops

    pred, hist, c = _three_chunks("fp32")
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)  # the chunks in turn, on this thread
        with encoders.onednn_linear(False), FlopCounterMode(display=False) as in_turn:
            pred.predict(hist, c)
        with FlopCounterMode(display=False) as onednn:
            pred.predict(hist, c)
        torch.set_num_threads(2)  # where predict runs the three chunks side by side
        with encoders.onednn_linear(False), FlopCounterMode(display=False) as naive:
            pred.predict(hist, c)
        assert naive.get_total_flops() < in_turn.get_total_flops()  # what the bench read
        if encoders.ONEDNN_LINEAR:
            assert onednn.get_total_flops() < in_turn.get_total_flops() / 2
        assert replan_flops(pred, hist, c) == in_turn.get_total_flops() > 0
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def _heuristic() -> M.ModelPredictor:
    return M.ModelPredictor(build_model(ModelConfig(method="heuristic")), H)


def test_with_an_exact_model_the_plan_reaches_a_reachable_goal() -> None:
    d = FakeDriver()
    cloud = box_cloud(256)
    goal = cloud + np.array([0.02, 0.01, 0.0], np.float32)  # pushed along (2, 1)
    cfg = M.MPCConfig(contacts=16, directions=3, push_m=0.03)
    rng = np.random.default_rng(0)
    c = M.push_candidates(cloud, d.pose, d.tool_points_at, cfg, H, rng)
    choice = M.plan(_heuristic(), np.repeat(cloud[None], H, 0), goal, c, cfg, rng,
                    d.tool_points_at, H)  # fmt: skip
    start = chamfer_np(cloud, goal, "l2")
    assert choice.cost < 0.35 * start
    # The chosen push (to its stop step) moves the tool roughly along the goal's offset.
    p = choice.candidates.poses[choice.candidate]
    move = p[choice.stop, :3, 3] - choice.candidates.start[choice.candidate, :3, 3]
    assert move[:2] @ np.array([2, 1]) / np.sqrt(5) / np.linalg.norm(move[:2]) > 0.8


@pytest.mark.parametrize("refine", ["mppi", "cem"])
def test_refinement_finds_pushes_between_the_sampled_directions(refine: str) -> None:
    d = FakeDriver()
    cloud = box_cloud(256)
    goal = cloud + np.array([0.025 * np.cos(0.6), 0.025 * np.sin(0.6), 0.0], np.float32)
    base = M.MPCConfig(contacts=4, directions=1, push_m=0.03)
    plain = M.plan(_heuristic(), np.repeat(cloud[None], H, 0), goal,
                   M.push_candidates(cloud, d.pose, d.tool_points_at, base, H,
                                     np.random.default_rng(0)),
                   base, np.random.default_rng(0), d.tool_points_at, H)  # fmt: skip
    cfg = M.MPCConfig(contacts=4, directions=1, push_m=0.03, refine=refine, refine_iters=3)
    refined = M.plan(_heuristic(), np.repeat(cloud[None], H, 0), goal,
                     M.push_candidates(cloud, d.pose, d.tool_points_at, cfg, H,
                                       np.random.default_rng(0)),
                     cfg, np.random.default_rng(0), d.tool_points_at, H)  # fmt: skip
    assert refined.cost < 0.7 * plain.cost


def test_mppi_keeps_refining_when_a_sample_diverges() -> None:
    """One perturbed sample whose rollout diverged (NaN) costs +inf: MPPI's weights come
    from the finite samples (its spread read NaN, every weight NaN and the mean a NaN
    end point), and the refined plan is the one without the diverged sample."""
    d = FakeDriver()
    cloud = box_cloud(256)
    goal = cloud + np.array([0.025 * np.cos(0.6), 0.025 * np.sin(0.6), 0.0], np.float32)
    cfg = M.MPCConfig(contacts=4, directions=1, push_m=0.03, refine="mppi", refine_iters=3)
    exact = _heuristic()

    class Diverging:
        """The exact model, but the first perturbed sample of each refinement is NaN."""

        def __init__(self) -> None:
            self.calls = 0

        def predict(self, obj_hist: np.ndarray, cands: M.Candidates) -> np.ndarray:
            self.calls += 1
            p = exact.predict(obj_hist, cands)
            if self.calls % 2 == 0:  # the perturbed batch (the mean candidate comes next)
                p[0] = np.nan
            return p

        def gate(self, obj_hist: np.ndarray, tool_hist: np.ndarray) -> np.ndarray | None:
            return None

    def run(predictor: M.Predictor) -> M.Choice:
        return M.plan(predictor, np.repeat(cloud[None], H, 0), goal,
                      M.push_candidates(cloud, d.pose, d.tool_points_at, cfg, H,
                                        np.random.default_rng(0)),
                      cfg, np.random.default_rng(0), d.tool_points_at, H)  # fmt: skip

    diverging = run(Diverging())
    assert np.isfinite(diverging.cost) and np.isfinite(diverging.candidates.poses).all()
    plain_cfg = M.MPCConfig(contacts=4, directions=1, push_m=0.03)
    plain = M.plan(exact, np.repeat(cloud[None], H, 0), goal,
                   M.push_candidates(cloud, d.pose, d.tool_points_at, plain_cfg, H,
                                     np.random.default_rng(0)),
                   plain_cfg, np.random.default_rng(0), d.tool_points_at, H)  # fmt: skip
    assert diverging.cost < 0.7 * plain.cost  # the refinement still did its work


def test_the_obstacle_term_steers_the_tool_around_a_box() -> None:
    d = FakeDriver()
    cloud = box_cloud(256)
    goal = cloud + np.array([0.03, 0.0, 0.0], np.float32)
    # A wall right behind the object's -x face: pushes from there go through it.
    wall = (0.39, 0.41, -0.2, 0.2, 0.0, 0.3)
    cfg = M.MPCConfig(obstacle_weight=1.0, obstacles=(wall,))
    rng = np.random.default_rng(0)
    c = M.push_candidates(cloud, d.pose, d.tool_points_at, cfg, H, rng)
    choice = M.plan(_heuristic(), np.repeat(cloud[None], H, 0), goal, c, cfg, rng,
                    d.tool_points_at, H)  # fmt: skip
    path = choice.candidates.poses[choice.candidate, : choice.stop + 1, :3, 3]
    inside = (path[:, 0] > 0.39) & (path[:, 0] < 0.41)
    assert not inside.any()
    free = M.plan(_heuristic(), np.repeat(cloud[None], H, 0), goal, c,
                  M.MPCConfig(), rng, d.tool_points_at, H)  # fmt: skip
    fpath = free.candidates.poses[free.candidate, : free.stop + 1, :3, 3]
    assert ((fpath[:, 0] > 0.39) & (fpath[:, 0] < 0.41)).any()  # the wall mattered


def test_the_model_bench_counts_the_attention_products(monkeypatch: pytest.MonkeyPatch) -> None:
    """bench/model.py's FLOPs of one prediction hold the attention's two products per
    call, 2 B h L S e each (counted with gradients on, the fused kernel the attention
    then calls was left out: about 8 % of a tiny step)."""
    import torch.nn.functional as F
    from torch.utils.flop_counter import FlopCounterMode

    from bench.model import _flops, _inputs
    from more.model.config import model_config

    torch.manual_seed(0)
    model = build_model(model_config("tiny")).eval()
    shapes: list[tuple[int, ...]] = []
    fused = F.scaled_dot_product_attention

    def recording(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        shapes.append((*q.shape, k.shape[2]))  # (B, h, L, e, S)
        return fused(q, k, v)

    monkeypatch.setattr(encoders.F, "scaled_dot_product_attention", recording)
    obj, tool = _inputs(1, torch.device("cpu"))
    with encoders.onednn_linear(False), FlopCounterMode(display=False) as without:
        model(obj, tool)  # gradients on: the attention goes through the fused kernel
    assert shapes
    attention = sum(2 * 2 * b * h * n * e * s for b, h, n, e, s in shapes)
    assert _flops(model, torch.device("cpu")) == without.get_total_flops() + attention


def test_the_model_bench_ceiling_rebuilds_every_product_of_a_step() -> None:
    """bench/model.py's matmul ceiling times the products a traced step runs, each
    rebuilt alone from the profiler's shapes: their FLOPs add up to what torch's FLOP
    counter counts in the same step (within the cdist products that the counter does
    not see: under 1 %), and a rebuilt linear layer's FLOPs are 2 K per output
    element."""
    from bench.model import _flops, _inputs, _matmul_calls, _product
    from more.model.config import model_config
    from more.model.traced import FixedRoute

    torch.manual_seed(0)
    model = build_model(model_config("tiny")).eval()
    fixed = FixedRoute(model)
    obj, tool = _inputs(4, torch.device("cpu"))
    labels = torch.zeros(4, dtype=torch.long)
    with torch.inference_mode():
        for _ in range(2):  # traced on the second call
            fixed(obj, tool, "label", labels, False)
        calls = _matmul_calls(lambda: fixed(obj, tool, "label", labels, False))
        products = {key: _product(*key, torch.device("cpu")) for key in calls}
    names = {name for name, _ in calls}
    assert "aten::bmm" in names  # the attention's products
    assert names & {"mkldnn::_linear_pointwise", "aten::addmm"}  # the linear layers
    total = sum(n * products[key][1] for key, n in calls.items())
    counted = 4 * _flops(lambda o, t: model(o, t, "label", torch.zeros(1, dtype=torch.long),
                                            False), torch.device("cpu"))  # fmt: skip
    assert counted <= total <= 1.01 * counted
    (name, shapes), _ = next((k, n) for k, n in calls.items() if k[0] != "aten::bmm")
    call, flops = products[(name, shapes)]
    with torch.inference_mode():
        out = call()
    assert isinstance(out, torch.Tensor)
    assert flops == 2 * out.numel() * next(s for s in shapes if len(s) == 2)[1]
