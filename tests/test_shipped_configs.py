"""Every YAML file under configs/ loads, and every run config trains one step."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import pytest

from imr.config import ConfigError, load_yaml
from imr.training.train import train
from imr.training.run_config import RunConfig, load_run_config

sys.path.insert(0, str(Path(__file__).parent))
from test_train import Recorder  # noqa: E402
from train_helpers import make_cache, synth_cache, tiny_config  # noqa: E402

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
RUN_CONFIGS = sorted(CONFIGS.glob("*.yaml"))


def test_the_shipped_run_configs_are_there():
    assert {p.stem for p in RUN_CONFIGS} >= {"av2", "demo", "eth_ucy"}


@pytest.mark.parametrize("path", sorted(CONFIGS.rglob("*.yaml")), ids=lambda p: p.stem)
def test_loads_without_unknown_keys(path):
    cfg = load_run_config(path)
    assert isinstance(cfg, RunConfig)
    # every key written in the file is a field that took the written value
    data = load_yaml(path)
    for section, values in data.items():
        if isinstance(values, dict):
            for key, value in values.items():
                got = getattr(getattr(cfg, section), key)
                assert got == (tuple(value) if isinstance(value, list) else value), f"{section}.{key}"


def test_av2_is_the_paper_recipe():
    c = load_run_config(CONFIGS / "av2.yaml")
    m = c.model
    assert (m.hidden_dim, m.num_iterations, m.num_segments, m.num_layers_per_block, m.num_modes) == (128, 6, 3, 3, 6)
    assert (c.loss.w_mode, c.loss.w_world, c.loss.regression) == (0.5, 1.0, "mode_world")
    assert (c.optim.lr, c.optim.weight_decay, c.optim.scheduler, c.optim.eta_min) == (5e-4, 0.1, "cosine", 0.0)
    assert (m.dropout, c.data.batch_size, c.trainer.max_epochs) == (0.1, 32, 60)


def test_a_typo_in_a_shipped_config_is_named(tmp_path):
    bad = tmp_path / "demo.yaml"
    bad.write_text((CONFIGS / "demo.yaml").read_text().replace("hidden_dim:", "hiden_dim:"))
    with pytest.raises(ConfigError, match="model.hiden_dim"):
        load_run_config(bad)


@pytest.fixture(scope="module")
def caches(tmp_path_factory, shared_data) -> dict[str, Path]:
    tmp = tmp_path_factory.mktemp("shipped")
    eth = make_cache(shared_data / "eth_ucy" / "eth" / "test", tmp / "eth_cache", source="eth_ucy")
    return {"synth": synth_cache(tmp / "synth", num=2), "eth_ucy": eth}


@pytest.mark.parametrize("path", RUN_CONFIGS, ids=lambda p: p.stem)
def test_one_training_step(path, caches, tmp_path):
    source = load_run_config(path).data.source
    cache = caches["eth_ucy" if source == "eth_ucy" else "synth"]  # av2 runs on synthetic AV2 scenes
    rec = Recorder()
    cfg = tiny_config(cache, tmp_path, ["trainer.max_steps=1", "trainer.max_epochs=1", "trainer.limit_train_batches=1",
                                        "trainer.limit_val_batches=1", "data.batch_size=2"], base=path)
    run = train(cfg, callbacks=[rec])
    assert len(rec.losses) == 1 and math.isfinite(rec.losses[0])
    assert f"val/minFDE{cfg.model.num_modes}" in (run / "csv" / "metrics.csv").read_text()
    assert load_run_config(run / "config.yaml").model == cfg.model  # the run dir holds the resolved config
