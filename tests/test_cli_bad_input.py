"""Bad input to predict / eval / submit / ensemble / viz: exit 2 and one line that says what is wrong.

Each case runs the command in-process (an uncaught exception fails the test) and checks the
exit code, that stderr is ``imr <cmd>: error: ...`` naming the problem, and that no traceback
is printed; one case runs the real ``imr`` executable.
"""

from __future__ import annotations

import subprocess
import sys

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from imr.cli import main

TEST_ID = "0a0af725-fbc3-41de-b969-3be718f694e2"  # the shared AV2 test-split scenario (no future)


@pytest.fixture(scope="module")
def files(shared_data, tmp_path_factory):
    """Prediction files and wrong files shared by every case."""
    d = tmp_path_factory.mktemp("bad_input")
    train, test = shared_data / "av2" / "train", shared_data / "av2" / "test"
    for name, data, extra in (("good", train, []), ("elsewhere", test, []), ("short", train, ["--num-future", "30"])):
        assert main(["predict", "--baseline", "cv_multi", "--data", str(data), "--out", str(d / f"{name}.parquet"),
                     "--no-progress", *extra]) == 0
    (d / "text.txt").write_text("scenario_id,track_id\nnot,a parquet\n")
    (d / "text.parquet").write_text("this is not parquet\n")
    pq.write_table(pa.table({"a": [1, 2], "b": ["x", "y"]}), d / "other.parquet")
    assert main(["submit", "--pred", str(d / "good.parquet"), "--benchmark", "multi", "--out", str(d / "sub.parquet")]) == 0
    (d / "empty").mkdir()
    return {"dir": d, "train": train, "test": test, **{p.stem: p for p in d.glob("*.parquet")}, "txt": d / "text.txt"}


def run_cli(argv, capsys):
    rc = main([str(a) for a in argv])
    err = capsys.readouterr().err
    return rc, err


CASES = {
    # eval
    "eval-missing-pred": (["eval", "--pred", "{dir}/nope.parquet", "--data", "{train}"], "eval", "not found"),
    "eval-text-pred": (["eval", "--pred", "{text}", "--data", "{train}"], "eval", "not a readable parquet"),
    "eval-txt-pred": (["eval", "--pred", "{txt}", "--data", "{train}"], "eval", "not a readable parquet"),
    "eval-other-schema": (["eval", "--pred", "{other}", "--data", "{train}"], "eval", "not an IMR prediction file"),
    "eval-submission-file": (["eval", "--pred", "{sub}", "--data", "{train}"], "eval", "not an IMR prediction file"),
    "eval-other-scenes": (["eval", "--pred", "{elsewhere}", "--data", "{train}"], "eval", "not in the ground truth"),
    "eval-other-horizon": (["eval", "--pred", "{short}", "--data", "{train}"], "eval", "30 future steps"),
    "eval-no-future": (["eval", "--pred", "{elsewhere}", "--data", "{test}"], "eval", "no future steps"),
    "eval-missing-data": (["eval", "--pred", "{good}", "--data", "{dir}/nodata"], "eval", "not found"),
    "eval-empty-data": (["eval", "--pred", "{good}", "--data", "{dir}/empty"], "eval", "no scenario folders"),
    # submit
    "submit-missing": (["submit", "--pred", "{dir}/nope.parquet", "--benchmark", "multi", "--out", "{dir}/s.parquet"],
                       "submit", "not found"),
    "submit-text": (["submit", "--pred", "{text}", "--benchmark", "single", "--out", "{dir}/s.parquet"], "submit",
                    "not a readable parquet"),
    "submit-other-schema": (["submit", "--pred", "{other}", "--benchmark", "multi", "--out", "{dir}/s.parquet"], "submit",
                            "not an IMR prediction file"),
    "submit-other-horizon": (["submit", "--pred", "{short}", "--benchmark", "multi", "--out", "{dir}/s.parquet"], "submit",
                             "expects 60"),
    "submit-other-scenes": (["submit", "--pred", "{elsewhere}", "--benchmark", "multi", "--out", "{dir}/s.parquet",
                             "--data", "{train}"], "submit", "have no prediction"),
    # ensemble
    "ensemble-missing": (["ensemble", "--pred", "{good}", "{dir}/nope.parquet", "--out", "{dir}/e.parquet"], "ensemble",
                         "not found"),
    "ensemble-text": (["ensemble", "--pred", "{good}", "{text}", "--out", "{dir}/e.parquet"], "ensemble",
                      "not a readable parquet"),
    "ensemble-other-schema": (["ensemble", "--pred", "{other}", "{good}", "--out", "{dir}/e.parquet"], "ensemble",
                              "not an IMR prediction file"),
    "ensemble-other-horizon": (["ensemble", "--pred", "{good}", "{short}", "--out", "{dir}/e.parquet"], "ensemble",
                               "predicts 30 steps"),
    "ensemble-other-scenes": (["ensemble", "--pred", "{good}", "{elsewhere}", "--out", "{dir}/e.parquet"], "ensemble",
                              "other scenes"),
    # viz
    "viz-missing": (["viz", "--pred", "{dir}/nope.parquet", "--data", "{train}", "--all", "1", "--out", "{dir}/g"], "viz",
                    "not found"),
    "viz-text": (["viz", "--pred", "{text}", "--data", "{train}", "--all", "1", "--out", "{dir}/g"], "viz",
                 "not a readable parquet"),
    "viz-other-schema": (["viz", "--pred", "{other}", "--data", "{train}", "--all", "1", "--out", "{dir}/g"], "viz",
                         "not an IMR prediction file"),
    "viz-scenario-not-predicted": (["viz", "--pred", "{good}", "--data", "{train}", "--scenario", TEST_ID, "--out",
                                    "{dir}/v.png"], "viz", "is not in"),
    "viz-scenario-not-in-data": (["viz", "--pred", "{elsewhere}", "--data", "{train}", "--scenario", TEST_ID, "--out",
                                  "{dir}/v.png"], "viz", "is not among"),
    "viz-gallery-other-scenes": (["viz", "--pred", "{elsewhere}", "--data", "{train}", "--all", "3", "--out", "{dir}/g"], "viz",
                                 "none of the"),
    "viz-other-horizon": (["viz", "--pred", "{short}", "--data", "{train}", "--all", "1", "--out", "{dir}/g"], "viz",
                          "30 future steps"),
    "viz-no-iteration-files": (["viz", "--pred", "{good}", "--data", "{train}", "--all", "1", "--iterations", "--out",
                                "{dir}/g"], "viz", "--all-iterations"),
    # predict
    "predict-missing-data": (["predict", "--baseline", "constant_velocity", "--data", "{dir}/nodata", "--out",
                              "{dir}/p.parquet"], "predict", "not found"),
    "predict-empty-data": (["predict", "--baseline", "constant_velocity", "--data", "{dir}/empty", "--out",
                            "{dir}/p.parquet"], "predict", "no scenario folders"),
    "predict-bad-weights": (["predict", "--ckpt", "{txt}", "--data", "{train}", "--out", "{dir}/p.parquet"], "predict",
                            "expected a .ckpt"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_input_exits_2_with_a_clear_message(case, files, capsys):
    argv, cmd, expected = CASES[case]
    argv = [a.format(**files) for a in argv]
    rc, err = run_cli(argv, capsys)
    assert rc == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"imr {cmd}: error: "), err
    assert expected in lines[0], err
    assert "Traceback" not in err


def test_real_executable_prints_no_traceback(files):
    proc = subprocess.run(
        [sys.executable, "-m", "imr.cli", "eval", "--pred", str(files["other"]), "--data", str(files["train"])],
        capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 2
    assert proc.stderr.startswith("imr eval: error: ") and "Traceback" not in proc.stderr
    assert str(files["other"]) in proc.stderr  # names the file
