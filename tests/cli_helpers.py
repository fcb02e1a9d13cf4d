"""The bad-input check shared by the CLI bad-input matrices (test_cli_bad_input_apps / _runs)."""

from __future__ import annotations

from pathlib import Path

from imr.cli import main


def snapshot(folder: Path) -> dict[str, tuple[bytes | None, int]]:
    """Every file and folder under ``folder``: bytes and mtime (folders: None, mtime)."""
    return {str(p.relative_to(folder)): (p.read_bytes() if p.is_file() else None, p.stat().st_mtime_ns)
            for p in sorted(folder.rglob("*"))}


def check_bad_input(argv: list[str], cmd: str, culprit: str, problem: str, files: dict[str, Path], capsys) -> None:
    """``imr argv`` (``{name}`` filled from ``files``) exits 2 with one line ``imr <cmd>: error: ...``
    that names ``culprit`` and ``problem``, no traceback, and nothing under ``files["dir"]`` changes."""
    before = snapshot(files["dir"])
    try:
        rc = main([a.format(**files) for a in argv])
    except SystemExit as e:  # usage errors exit from argparse
        rc = e.code
    err = capsys.readouterr().err.strip()
    assert rc == 2, err
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"imr {cmd}: error: "), err
    assert culprit.format(**files) in lines[0] and problem in lines[0], err
    assert "Traceback" not in err
    assert snapshot(files["dir"]) == before, "a file was created, changed or deleted"
