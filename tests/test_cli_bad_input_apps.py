"""Bad input to synth / demo / experiment / bench (and config files of any command): exit 2,
one line naming the culprit, and not one file created, changed or deleted, checked before any
work starts. Same contract as `test_cli_bad_input_runs.py`; usage errors (argparse) included.

Each entry of `CASES` is ``argv, command, culprit, problem``.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from cli_helpers import check_bad_input



@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("bad_apps")
    (d / "foreign").mkdir()
    (d / "foreign" / "notes.txt").write_text("not scenarios")
    (d / "afile").write_text("a file, not a folder")
    (d / "bad.yaml").write_text("model: [1, 2\n")
    (d / "latin1.yaml").write_bytes("# réglages\nseed: 1\n".encode("latin-1"))
    (d / "unknown.yaml").write_text("model:\n  hidden_dimm: 16\n")
    return {"dir": d}


CASES = {
    # synth
    "synth-negative-num": (["synth", "--out", "{dir}/s", "--num", "-1"], "synth", "--num -1", ">= 0"),
    "synth-zero-workers": (["synth", "--out", "{dir}/s", "--num", "2", "--workers", "0"], "synth", "--workers 0",
                           ">= 1"),
    "synth-no-out": (["synth", "--num", "2"], "synth", "--out", "required"),
    "synth-out-is-a-file": (["synth", "--out", "{dir}/afile", "--num", "1"], "synth", "{dir}/afile", "not a folder"),
    "synth-foreign-out": (["synth", "--out", "{dir}/foreign", "--num", "1"], "synth", "notes.txt",
                          "not synthetic scenarios"),
    "synth-stats-of-no-scenarios": (["synth", "--stats", "{dir}/foreign"], "synth", "{dir}/foreign",
                                    "no synthetic scenarios"),
    "synth-num-not-an-int": (["synth", "--out", "{dir}/s", "--num", "many"], "synth", "--num", "invalid int"),
    "synth-nothing-to-do": (["synth"], "synth", "--num", "nothing to do"),
    # demo: the training config and --set are checked before --out is created
    "demo-missing-config": (["demo", "--quick", "--out", "{dir}/d", "--config", "{dir}/nope.yaml"], "demo",
                            "{dir}/nope.yaml", "not found"),
    "demo-bad-yaml": (["demo", "--quick", "--out", "{dir}/d", "--config", "{dir}/bad.yaml"], "demo",
                      "{dir}/bad.yaml", "not valid YAML at line"),
    "demo-not-utf8": (["demo", "--quick", "--out", "{dir}/d", "--config", "{dir}/latin1.yaml"], "demo",
                      "{dir}/latin1.yaml", "not UTF-8"),
    "demo-unknown-key": (["demo", "--quick", "--out", "{dir}/d", "--config", "{dir}/unknown.yaml"], "demo",
                         "model.hidden_dimm", "unknown config key"),
    "demo-negative-lr": (["demo", "--quick", "--out", "{dir}/d", "--set", "optim.lr=-1"], "demo", "optim.lr",
                         "must be > 0"),
    "demo-bad-set": (["demo", "--quick", "--out", "{dir}/d", "--set", "nokey"], "demo", "nokey", "key.sub=value"),
    "demo-zero-scenes": (["demo", "--quick", "--out", "{dir}/d", "--num-train", "0"], "demo", "num_train=0", ">= 1"),
    "demo-out-is-a-file": (["demo", "--quick", "--out", "{dir}/afile"], "demo", "{dir}/afile", "not a folder"),
    "demo-out-under-a-file": (["demo", "--quick", "--out", "{dir}/afile/d"], "demo", "{dir}/afile/d",
                              "Not a directory"),
    # experiment
    "experiment-negative-seed": (["experiment", "loss_ablation", "--out", "{dir}/e", "--seeds", "-1"], "experiment",
                                 "--seeds -1", ">= 0"),
    "experiment-out-is-a-file": (["experiment", "loss_ablation", "--out", "{dir}/afile", "--budget", "tiny"],
                                 "experiment", "{dir}/afile", "not a folder"),
    "experiment-unknown-name": (["experiment", "nothing", "--out", "{dir}/e"], "experiment", "nothing",
                                "invalid choice"),
    "experiment-scenes-not-eth": (["experiment", "loss_ablation", "--out", "{dir}/e", "--scenes", "eth",
                                   "--budget", "tiny"], "experiment", "--scenes", "eth_ucy"),
    "experiment-variants-not-ablation": (["experiment", "eth_ucy", "--out", "{dir}/e", "--variants", "loss=mode",
                                          "--budget", "tiny"], "experiment", "--variants", "eth_ablation only"),
    "experiment-unknown-variant": (["experiment", "eth_ablation", "--out", "{dir}/e", "--variants", "loss=l1"],
                                   "experiment", "--variants", "invalid choice"),
    "experiment-ledger-is-a-file": (["experiment", "eth_ucy", "--out", "{dir}/e", "--ledger", "{dir}/afile",
                                     "--budget", "tiny"], "experiment", "{dir}/afile", "not a folder"),
    "experiment-recorded-without-ledger": (["experiment", "eth_ucy", "--out", "{dir}/e", "--recorded",
                                            "--budget", "tiny"], "experiment", "--recorded", "give --ledger"),
    # bench
    "bench-bad-yaml": (["bench", "model", "--config", "{dir}/bad.yaml"], "bench model", "{dir}/bad.yaml",
                       "not valid YAML"),
    "bench-model-no-raw": (["bench", "model", "--raw", "{dir}/noraw"], "bench model", "{dir}/noraw", "not a folder"),
    "bench-prep-no-raw": (["bench", "prep", "--raw", "{dir}/noraw"], "bench prep", "{dir}/noraw", "not a folder"),
    "bench-neighbors-raw-file": (["bench", "neighbors", "--raw", "{dir}/afile"], "bench neighbors", "{dir}/afile",
                                 "not a folder"),
    "bench-fit-json-no-folder": (["bench", "fit", "--json", "{dir}/nodir/f.json"], "bench fit", "{dir}/nodir/f.json",
                                 "folder does not exist"),
    "bench-unknown": (["bench", "nothing"], "bench", "nothing", "invalid choice"),
    "bench-config-missing": (["bench", "model", "--config", "{dir}/typo.yaml"], "bench model",
                             "{dir}/typo.yaml", "no such file"),
    "bench-model-repeat-0": (["bench", "model", "--repeat", "0"], "bench model", "--repeat", ">= 1"),
    "bench-prep-copies-0": (["bench", "prep", "--copies", "0"], "bench prep", "--copies", ">= 1"),
    "bench-fit-steps-0": (["bench", "fit", "--steps", "0"], "bench fit", "--steps", ">= 1"),
    # config files, as every command reads them
    "train-not-utf8": (["train", "--config", "{dir}/latin1.yaml"], "train", "{dir}/latin1.yaml", "not UTF-8"),
    "train-bad-yaml": (["train", "--config", "{dir}/bad.yaml"], "train", "{dir}/bad.yaml", "not valid YAML"),
    "train-config-is-a-folder": (["train", "--config", "{dir}/foreign"], "train", "{dir}/foreign", "a folder"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_input_exits_2_names_the_culprit_and_changes_nothing(case, files, capsys):
    argv, cmd, culprit, problem = CASES[case]
    check_bad_input(argv, cmd, culprit, problem, files, capsys)
