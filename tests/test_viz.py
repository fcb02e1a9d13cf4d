"""Scene pictures: PNGs on real AV2 scenes, the crop box, map polylines, mismatched predictions."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from matplotlib.figure import Figure

from imr.inference.baselines import Baseline
from imr.cli import main
from imr.constants import PointSide, PolygonType, TrackCategory
from imr.data.av2 import read_scenario
from imr.data.dataset import collate
from imr.inference.predictions import from_model_output
from imr.viz.scene import VizError, check_prediction, crop_box, draw_scene, iterations_figure, save_figure, scene_figure
from imr.viz.map import crosswalk_outline, polylines

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def scenes(av2_dirs):
    """Every shared AV2 scene, those with a future (train) first."""
    return sorted((read_scenario(d) for d in av2_dirs), key=lambda s: s.num_future == 0)


def baseline_predictions(scene, name="cv_multi", num_future=60):
    batch = collate([scene])
    return from_model_output(batch, Baseline(name, num_future)(batch)).scene(scene.scenario_id)


def test_scene_figure_writes_png_for_real_scenes(scenes, tmp_path):
    for scene in scenes:  # train (with future) and test (no future)
        path = tmp_path / f"{scene.scenario_id}.png"
        save_figure(scene_figure(scene, baseline_predictions(scene), size_in=4), path, dpi=60)
        data = path.read_bytes()
        assert data[:8] == PNG_MAGIC and len(data) > 10_000  # a drawn map, not an empty canvas
    assert not list(tmp_path.glob(".*.png"))  # no temp files left behind


def test_crop_box_contains_every_scored_agent(scenes):
    for scene in scenes:
        pred = baseline_predictions(scene)
        x0, x1, y0, y1 = crop_box(scene, pred, margin=5.0, min_size=10.0, aspect=1.5)
        assert (x1 - x0) == pytest.approx(1.5 * (y1 - y0)) and (y1 - y0) >= 10.0
        ag = scene.agents
        scored = np.isin(ag.category, [int(TrackCategory.SCORED_TRACK), int(TrackCategory.FOCAL_TRACK)])
        pts = np.concatenate([ag.position[scored][ag.valid[scored]], pred.trajectory[np.isin(pred.category, [2, 3])].reshape(-1, 2)])
        assert len(pts) > 0
        assert (pts[:, 0] >= x0 + 5 - 1e-9).all() and (pts[:, 0] <= x1 - 5 + 1e-9).all()
        assert (pts[:, 1] >= y0 + 5 - 1e-9).all() and (pts[:, 1] <= y1 - 5 + 1e-9).all()


def test_draw_scene_sets_the_crop_and_equal_aspect(scenes):
    scene = scenes[0]
    ax = Figure().add_subplot()
    box = draw_scene(ax, scene, baseline_predictions(scene, "constant_velocity"))
    assert ax.get_xlim() == pytest.approx(box[:2]) and ax.get_ylim() == pytest.approx(box[2:])
    assert ax.get_aspect() == 1.0
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert "ground truth" in labels and "predicted worlds" in labels and "focal agent" in labels


def test_polylines_are_continuous_and_cover_every_point(scenes):
    m = scenes[0].map
    lines = polylines(m)
    assert sum(len(xy) - 1 for *_, xy in lines) == len(m.point_position)  # every vector once
    lanes = np.flatnonzero(m.polygon_type != int(PolygonType.PEDESTRIAN))
    assert {(p, s) for p, s, _, _ in lines} >= {(int(p), int(s)) for p in lanes for s in PointSide}
    for p, s, _, xy in lines:
        rows = np.flatnonzero((m.point_polygon == p) & (m.point_side == s))
        assert np.allclose(xy[:-1], m.point_position[rows])  # starts of its vectors, in order
        assert np.linalg.norm(xy[-1] - xy[-2]) == pytest.approx(m.point_magnitude[rows[-1]], abs=1e-6)


def test_crosswalk_outline_is_not_self_crossing():
    left = np.array([[0.0, 0.0], [10.0, 0.0]])
    right_same = np.array([[0.0, 3.0], [10.0, 3.0]])
    right_flipped = right_same[::-1]
    for right in (right_same, right_flipped):
        out = crosswalk_outline(left, right)
        x, y = out[:, 0], out[:, 1]
        assert 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))) == pytest.approx(30.0)


def test_check_prediction_refuses_other_scenes_tracks_and_horizons(scenes):
    scene = scenes[0]
    pred = baseline_predictions(scene)
    check_prediction(scene, pred)
    with pytest.raises(VizError, match="not in the data"):
        check_prediction(scene, replace(pred, track_id=np.array([f"x{i}" for i in range(pred.num_agents)], object)))
    with pytest.raises(VizError, match="future steps"):
        check_prediction(scene, baseline_predictions(scene, num_future=30))
    with pytest.raises(VizError, match="given for scene"):
        check_prediction(scenes[1], pred)


def test_iterations_figure_has_one_panel_per_iteration(scenes):
    scene = scenes[0]
    preds = [baseline_predictions(scene, "constant_velocity"), baseline_predictions(scene)]
    fig = iterations_figure(scene, preds, [0, 1], panel_in=3)
    assert len(fig.axes) == 2 and [a.get_title() for a in fig.axes] == ["iteration 1 of 2", "iteration 2 of 2"]
    assert fig.axes[0].get_xlim() == fig.axes[1].get_xlim()  # one crop for all panels


def test_viz_cli_single_scene_and_gallery(av2_dirs, tmp_path):
    train = av2_dirs[0].parent
    pred = tmp_path / "cv.parquet"
    assert main(["predict", "--baseline", "cv_multi", "--data", str(train), "--out", str(pred), "--no-progress"]) == 0
    sid = av2_dirs[0].name
    assert main(["viz", "--pred", str(pred), "--data", str(train), "--scenario", sid, "--out", str(tmp_path / "one.png"),
                 "--dpi", "50"]) == 0
    assert (tmp_path / "one.png").read_bytes()[:8] == PNG_MAGIC
    assert main(["viz", "--pred", str(pred), "--data", str(train), "--all", "5", "--out", str(tmp_path / "gal"),
                 "--dpi", "40"]) == 0
    n_train = len([d for d in av2_dirs if d.parent == train])
    assert len(list((tmp_path / "gal").glob("*.png"))) == n_train


def test_synthetic_scene_draws_its_route_alternatives(tmp_path):
    from imr.data.synth import generate_dataset, read_sidecar
    from imr.inference.predict import open_scenes
    from imr.viz.scene import ROUTE

    (sid,) = generate_dataset(tmp_path / "syn", 1, seed=3, progress=False)
    scene = open_scenes(tmp_path / "syn")[0]
    routes = read_sidecar(tmp_path / "syn" / sid)
    ax = Figure().add_subplot()
    box = draw_scene(ax, scene, baseline_predictions(scene), routes=routes)
    drawn = [l for l in ax.get_lines() if l.get_color() == ROUTE]
    assert len(drawn) == sum(int((r.probabilities > 0).sum()) for r in routes.values())
    assert "possible routes" in [t.get_text() for t in ax.get_legend().get_texts()]
    for r in routes.values():  # the crop keeps every alternative in view
        ends = r.futures[:, -1]
        assert (ends[:, 0] > box[0]).all() and (ends[:, 0] < box[1]).all()
        assert (ends[:, 1] > box[2]).all() and (ends[:, 1] < box[3]).all()


def test_viz_cli_iteration_panels(av2_dirs, tmp_path):
    train = av2_dirs[0].parent
    pred = tmp_path / "cv.parquet"
    assert main(["predict", "--baseline", "constant_velocity", "--data", str(train), "--out", str(pred), "--all-iterations",
                 "--no-progress"]) == 0
    assert (tmp_path / "cv.iter0.parquet").is_file()
    out = tmp_path / "it.png"
    assert main(["viz", "--pred", str(pred), "--data", str(train), "--scenario", av2_dirs[0].name, "--iterations",
                 "--out", str(out), "--dpi", "40"]) == 0
    assert out.read_bytes()[:8] == PNG_MAGIC


def test_draw_scene_output_is_unchanged_on_a_fixed_synthetic_scene(tmp_path):
    """What draw_scene puts on the axes for one fixed scene (synth seed 3, cv_multi, routes): the
    artists by kind, the lines by colour and layer, the labels and the drawn coordinates, as
    recorded before draw_scene was split into helpers."""
    from collections import Counter

    from imr.data.synth import generate_dataset, read_sidecar
    from imr.inference.predict import open_scenes

    (sid,) = generate_dataset(tmp_path / "syn", 1, seed=3, progress=False)
    scene = open_scenes(tmp_path / "syn")[0]
    ax = Figure().add_subplot()
    draw_scene(ax, scene, baseline_predictions(scene), routes=read_sidecar(tmp_path / "syn" / sid))
    kinds = Counter(type(c).__name__ for c in ax.get_children())
    assert kinds == {"Line2D": 92, "Rectangle": 16, "LineCollection": 7, "Annotation": 7, "Spine": 4, "Text": 3,
                     "PatchCollection": 2, "Circle": 1, "AnchoredSizeBar": 1, "XAxis": 1, "YAxis": 1, "Legend": 1}
    lines = Counter((line.get_color(), line.get_zorder()) for line in ax.get_lines())
    assert lines == {("#1f5fbf", 4): 60, ("#8fbf8f", 5): 11, ("#ff7f0e", 4.5): 10, ("#8e44ad", 4.6): 6,
                     ("#2ca02c", 5): 4, ("#d62728", 5): 1}
    assert [t.get_text() for t in ax.texts] == ["0.35", "0.15", "0.15", "0.15", "0.10", "0.10", "focal"]
    drawn = sum(np.asarray(line.get_xydata()).sum() for line in ax.get_lines())
    assert drawn == pytest.approx(31143220.2, abs=0.5)
