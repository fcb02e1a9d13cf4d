"""Bad input to train / resume / export / predict / prep: exit 2, one line naming the culprit, and
not one file created, changed or deleted (the whole fixture folder is compared before and after).

Each entry of `CASES` is ``argv, command, culprit, problem``: the message must contain both the
culprit (the file or option at fault) and the problem.
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import pytest
import yaml

from imr.inference.checkpoint import export_weights, sidecar_path
from imr.io import write_json
from imr.config import to_dict
from imr.data.cache_format import INDEX_NAME
from imr.data.cache_prep import build_index
from imr.training.model_size import TINY_MODEL
from imr.training.train import train

sys.path.insert(0, str(Path(__file__).parent))
from cli_helpers import check_bad_input  # noqa: E402
from train_helpers import synth_cache, tiny_config  # noqa: E402

WRONG_HIDDEN_DIM = 2 * TINY_MODEL.hidden_dim


def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, Path]:
    """A trained tiny run, its exported weights, and damaged copies of both."""
    d = tmp_path_factory.mktemp("bad_runs")
    cache = synth_cache(d / "synth", num=2)
    cfg = tiny_config(cache, d / "runs", ["trainer.max_steps=2", "trainer.limit_val_batches=0"])
    (d / "run.yaml").write_text(yaml.safe_dump(to_dict(cfg)))
    train(cfg, run_dir=d / "run")
    ckpt = d / "run" / "checkpoints" / "last.ckpt"
    export_weights(ckpt, d / "w.safetensors")
    for name in ("trunc", "empty"):
        shutil.copytree(d / "run", d / f"run_{name}")
    _truncate(d / "run_trunc" / "checkpoints" / "last.ckpt")
    (d / "run_empty" / "checkpoints" / "last.ckpt").write_bytes(b"")
    shutil.copyfile(ckpt, d / "trunc.ckpt")
    _truncate(d / "trunc.ckpt")
    (d / "empty.ckpt").write_bytes(b"")
    shutil.copyfile(d / "w.safetensors", d / "trunc.safetensors")
    _truncate(d / "trunc.safetensors")
    shutil.copyfile(d / "w.safetensors", d / "resized.safetensors")
    meta = json.loads(sidecar_path(d / "w.safetensors").read_text())
    meta["model"]["hidden_dim"] = WRONG_HIDDEN_DIM
    sidecar_path(d / "resized.safetensors").write_text(json.dumps(meta))
    (d / "empty_cache").mkdir()
    write_json(d / "empty_cache" / INDEX_NAME, build_index({"source": "synth", "part": None}, []))
    (d / "foreign").mkdir()
    (d / "foreign" / "notes.txt").write_text("not a cache")
    return {"dir": d, "cache": cache, "raw": d / "synth" / "raw"}


CASES = {
    # train: options are checked before any run folder exists
    "train-negative-lr": (["train", "--config", "{dir}/run.yaml", "--set", "optim.lr=-1e-3"], "train", "optim.lr",
                          "must be > 0"),
    "train-zero-lr": (["train", "--config", "{dir}/run.yaml", "--set", "optim.lr=0"], "train", "optim.lr", "> 0"),
    "train-batch-size-0": (["train", "--config", "{dir}/run.yaml", "--set", "data.batch_size=0"], "train",
                           "data.batch_size", "at least 1"),
    "train-negative-workers": (["train", "--config", "{dir}/run.yaml", "--set", "data.num_workers=-1"], "train",
                               "data.num_workers", ">= 0"),
    "train-empty-cache": (["train", "--config", "{dir}/run.yaml", "--set", "data.train_cache={dir}/empty_cache"],
                          "train", "{dir}/empty_cache", "holds no scenes"),
    "train-missing-cache": (["train", "--config", "{dir}/run.yaml", "--set", "data.val_cache={dir}/nocache"], "train",
                            "{dir}/nocache", "no scene cache"),
    "train-missing-config": (["train", "--config", "{dir}/nope.yaml"], "train", "{dir}/nope.yaml", "not found"),
    "train-unknown-key": (["train", "--config", "{dir}/run.yaml", "--set", "optim.lrr=1"], "train", "optim.lrr",
                          "unknown config key"),
    "train-existing-run": (["train", "--config", "{dir}/run.yaml", "--run-dir", "{dir}/run"], "train", "{dir}/run",
                           "already holds a run"),
    # resume: a failed resume leaves the run folder byte-identical
    "resume-truncated-ckpt": (["train", "--resume", "{dir}/run_trunc"], "train", "{dir}/run_trunc/checkpoints/last.ckpt",
                              "truncated"),
    "resume-empty-ckpt": (["train", "--resume", "{dir}/run_empty"], "train", "{dir}/run_empty/checkpoints/last.ckpt",
                          "empty file"),
    "resume-shape-change": (["train", "--resume", "{dir}/run", "--set", f"model.hidden_dim={WRONG_HIDDEN_DIM}"],
                            "train", f"model.hidden_dim {TINY_MODEL.hidden_dim} -> {WRONG_HIDDEN_DIM}",
                            "changes the model's shapes"),
    "resume-no-run": (["train", "--resume", "{dir}/norun", "--config", "{dir}/run.yaml"], "train", "{dir}/norun",
                      "nothing to resume"),
    "resume-with-run-dir": (["train", "--resume", "{dir}/run", "--run-dir", "{dir}/other"], "train", "--run-dir",
                            "exclude each other"),
    "resume-negative-lr": (["train", "--resume", "{dir}/run", "--set", "optim.lr=-1"], "train", "optim.lr", "> 0"),
    # export
    "export-truncated-ckpt": (["export", "--ckpt", "{dir}/trunc.ckpt", "--out", "{dir}/x.safetensors"], "export",
                              "{dir}/trunc.ckpt", "truncated"),
    "export-empty-ckpt": (["export", "--ckpt", "{dir}/empty.ckpt", "--out", "{dir}/x.safetensors"], "export",
                          "{dir}/empty.ckpt", "empty file"),
    "export-missing-ckpt": (["export", "--ckpt", "{dir}/nope.ckpt", "--out", "{dir}/x.safetensors"], "export",
                            "{dir}/nope.ckpt", "not found"),
    "export-bad-suffix": (["export", "--ckpt", "{dir}/run/checkpoints/last.ckpt", "--out", "{dir}/x.pt"], "export",
                          "{dir}/x.pt", ".safetensors"),
    # predict
    "predict-truncated-ckpt": (["predict", "--ckpt", "{dir}/trunc.ckpt", "--data", "{cache}", "--out", "{dir}/p.parquet"],
                               "predict", "{dir}/trunc.ckpt", "truncated"),
    "predict-empty-ckpt": (["predict", "--ckpt", "{dir}/empty.ckpt", "--data", "{cache}", "--out", "{dir}/p.parquet"],
                           "predict", "{dir}/empty.ckpt", "empty file"),
    "predict-truncated-safetensors": (["predict", "--ckpt", "{dir}/trunc.safetensors", "--data", "{cache}", "--out",
                                       "{dir}/p.parquet"], "predict", "{dir}/trunc.safetensors", "unreadable weights"),
    "predict-sidecar-sizes": (["predict", "--ckpt", "{dir}/resized.safetensors", "--data", "{cache}", "--out",
                               "{dir}/p.parquet"], "predict", "{dir}/resized.json", "do not match"),
    # prep
    "prep-foreign-out": (["prep", "--source", "synth", "--raw", "{raw}", "--out", "{dir}/foreign"], "prep",
                         "{dir}/foreign", "not an imr cache"),
    "prep-other-cache": (["prep", "--source", "av2", "--raw", "{raw}", "--out", "{cache}"], "prep", "{cache}",
                         "cache of other inputs"),
    "prep-zero-workers": (["prep", "--source", "synth", "--raw", "{raw}", "--out", "{dir}/new", "--workers", "0"],
                          "prep", "--workers", ">= 1"),
    "prep-no-raw": (["prep", "--source", "synth", "--raw", "{dir}/noraw", "--out", "{dir}/new"], "prep",
                    "{dir}/noraw", "not a folder"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_input_exits_2_names_the_culprit_and_changes_nothing(case, files, capsys):
    argv, cmd, culprit, problem = CASES[case]
    check_bad_input(argv + (["--no-progress"] if cmd == "prep" else []), cmd, culprit, problem, files, capsys)
