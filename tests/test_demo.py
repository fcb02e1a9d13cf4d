"""`imr demo`: the quick pipeline end to end, reuse on a second run, stage errors, the report table."""

from __future__ import annotations

import io
import json
import re
import shutil
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from imr.demo.config import QUICK, DemoError
from imr.demo.run import run_demo
from imr.pipeline.markers import read_marker
from imr.pipeline.stages import synth_split
from imr.demo.report import metric_value, metrics_table, verdict
from imr.pipeline.gallery import pick_gallery

CMD = [sys.executable, "-m", "imr.cli", "demo", "--quick", "--no-progress"]


def _demo(out: Path, *extra: str) -> tuple[subprocess.CompletedProcess, float]:
    t0 = time.perf_counter()
    proc = subprocess.run([*CMD, "--out", str(out), *extra], capture_output=True, text=True, timeout=300)
    return proc, time.perf_counter() - t0


@pytest.fixture(scope="module")
def quick_runs(tmp_path_factory):
    """Two quick demo runs into the same folder: (out, first, second, checkpoint mtime after the first)."""
    out = tmp_path_factory.mktemp("demo") / "out"
    first, t1 = _demo(out)
    assert first.returncode == 0, first.stderr[-3000:]
    ckpts = sorted(out.glob("train/*/checkpoints/last.ckpt"))
    stamps = {p: p.stat().st_mtime_ns for p in [*ckpts, *out.glob("predictions/*.parquet")]}
    second, t2 = _demo(out)
    assert second.returncode == 0, second.stderr[-3000:]
    return out, (first, t1), (second, t2), stamps


def test_quick_demo_writes_report_with_both_rows_and_figures(quick_runs):
    out, (first, _), _, _ = quick_runs
    report = (out / "report.md").read_text()
    header = next(line for line in report.splitlines() if line.startswith("| metric |"))
    assert "IMR (K=6)" in header and "constant velocity (K=1)" in header and "lane following (K=6)" in header
    links = re.findall(r"!\[[^\]]*\]\(([^)]+\.png)\)", report)
    assert len(links) >= QUICK.num_gallery  # the gallery scenes (+ one refinement figure)
    for link in links:
        assert (out / link).is_file() and (out / link).stat().st_size > 10_000, link
    # every stage announced itself on stderr, in order
    headers = re.findall(r"\[demo (\d+)/(\d+)\] ([a-zA-Z ]+):", first.stderr)
    assert [int(n) for n, _, _ in headers][::2] == list(range(1, int(headers[0][1]) + 1))


def test_report_table_matches_metrics_json(quick_runs):
    out = quick_runs[0]
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["IMR"]["num_worlds"] == 6 and metrics["constant velocity"]["num_worlds"] == 1
    assert metrics["IMR"]["num_scenes"] == QUICK.num_val
    report = (out / "report.md").read_text()
    row = next(line for line in report.splitlines() if line.startswith("| multi avgMinFDE6 "))
    cells = [float(c.strip(" *")) for c in row.split("|")[2:-2]]
    # IMR at K=6; constant velocity has one world, so its K=6 row is its K=1 value
    assert cells[0] == pytest.approx(metrics["IMR"]["multi"]["avgMinFDE6"], abs=5e-4)
    assert cells[1] == pytest.approx(metrics["constant velocity"]["multi"]["avgMinFDE1"], abs=5e-4)


def test_second_run_reuses_everything(quick_runs):
    out, (_, t1), (second, t2), stamps = quick_runs
    assert stamps and all(p.stat().st_mtime_ns == m for p, m in stamps.items())  # no retraining, no re-predicting
    assert len(list(out.glob("train/*/checkpoints/last.ckpt"))) == 1
    for stage in ("synth train", "synth val", "prep train", "prep val", "train", "predict IMR", "gallery"):
        assert re.search(rf"\] {stage}: reused in", second.stderr), stage
    assert t2 < t1


def test_failed_stage_names_itself_and_what_to_do(quick_runs, tmp_path):
    out = quick_runs[0]
    proc, _ = _demo(out, "--config", str(tmp_path / "missing.yaml"))
    assert proc.returncode == 2  # `imr demo` checks the config before any stage runs
    assert proc.stderr.strip().startswith("imr demo: error: ") and "missing.yaml" in proc.stderr
    with pytest.raises(DemoError, match="stage 5/11 'train' failed") as e:  # a stage that fails names itself
        run_demo(replace(QUICK, config=str(tmp_path / "missing.yaml"), progress=False), out, log=io.StringIO())
    assert "missing.yaml" in str(e.value) and "what to do:" in str(e.value)


def test_synth_split_resumes_and_redoes_on_new_parameters(tmp_path):
    out = tmp_path / "s"
    m1, reused = synth_split(out, 2, seed=3, offset=0, workers=1, progress=False)
    assert not reused and m1["num_scenes"] == 2
    first_scene = sorted(d for d in out.iterdir() if d.is_dir())[0]
    stamp = first_scene.stat().st_mtime_ns
    assert synth_split(out, 2, seed=3, offset=0, workers=1, progress=False)[1]  # reused
    # a killed run: marker pending, one scene missing -> only the missing one is written
    marker = json.loads((out / ".demo-done.json").read_text())
    (out / ".demo-done.json").write_text(json.dumps({**marker, "done": False}))
    last = sorted(d for d in out.iterdir() if d.is_dir() and d != first_scene)[0]
    shutil.rmtree(last)
    _, reused = synth_split(out, 2, seed=3, offset=0, workers=1, progress=False)
    assert not reused and last.is_dir() and first_scene.stat().st_mtime_ns == stamp
    # other parameters: the old scenarios go, the new ones come
    m3, _ = synth_split(out, 1, seed=4, offset=0, workers=1, progress=False)
    assert len([d for d in out.iterdir() if d.is_dir()]) == 1 and m3["key"] != m1["key"]
    assert read_marker(out)["done"]


def _results(k: int, fde: float, cov: float) -> dict:
    """Results shaped like `evaluate`'s; at K=1 the K and the 1 keys are the same metric."""
    return {"num_worlds": k, "multi": {"avgMinFDE1": fde + 1, f"avgMinFDE{k}": fde, f"avgBrierMinFDE{k}": fde + 0.5},
            "single": {"minFDE1": fde + 1, f"minFDE{k}": fde}, "synthetic": {"mode_coverage": cov}}


def test_metrics_table_bolds_best_and_fills_k6_rows_of_single_world_predictors():
    metrics = {"IMR": _results(6, 1.0, 0.9), "constant velocity": _results(1, 3.0, 0.4)}
    assert metric_value(metrics["constant velocity"], "multi", "avgMinFDE", 6) == 3.0  # its K=1 value
    table = metrics_table(metrics).splitlines()
    fde6 = next(line for line in table if line.startswith("| multi avgMinFDE6 "))
    assert "**1.000**" in fde6 and "| 3.000 |" in fde6
    cov = next(line for line in table if line.startswith("| synthetic mode_coverage "))
    assert "**0.900**" in cov  # higher is better there
    missing = next(line for line in table if line.startswith("| multi actorMR6 "))
    assert missing.count("—") == 2
    assert verdict(metrics).startswith("IMR beats constant velocity")
    assert verdict({"IMR": _results(6, 5.0, 0.1), "constant velocity": _results(1, 3.0, 0.4)}).startswith(
        "IMR does not beat")


class _Alt:
    def __init__(self, p):
        self.probabilities = np.asarray(p)


class _Scene:
    def __init__(self, focal):
        self.focal_index = 0
        self.agents = type("A", (), {"track_id": np.array([focal])})()


def test_pick_gallery_prefers_multimodal_focal_agents():
    truth = [(_Scene("a"), {"a": _Alt([1.0])}), (_Scene("b"), {"b": _Alt([0.5, 0.5])}), (_Scene("c"), None),
             (_Scene("d"), {"d": _Alt([0.2, 0.0, 0.8])})]
    assert pick_gallery(truth, 3) == [1, 3, 0]
    assert pick_gallery(truth, 10) == [1, 3, 0, 2]
