"""``lc2``'s main: a user-fixable error (lc2's own, or a file-system one) is one line on
stderr naming the file or key, exit status 2, never a traceback."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lc2_core.cli.main import main


def _one_line(capsys: pytest.CaptureFixture[str], command: str) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"lc2 {command}: error: "), err
    return err[0]


def _scan(path: Path) -> Path:
    rng = np.random.default_rng(0)
    xyz = rng.uniform(-20, 20, (500, 3)).astype(np.float32)
    np.save(path, xyz)
    return path


def test_project_bad_inputs_and_outputs(tmp_path: Path, capsys) -> None:
    scan = _scan(tmp_path / "scan.npy")
    assert main(["project", str(scan), "--out", str(tmp_path / "out")]) == 0
    assert (tmp_path / "out" / "scan_range.npy").is_file()
    capsys.readouterr()
    cases = {"missing.bin": None, "text.npy": b"not an array\n",
             "words.npy": np.array([["a", "b", "c"]]), "image.npz": b"PK\x03\x04junk"}
    expected = {"missing.bin": "missing.bin: No such file or directory",
                "text.npy": "text.npy: not a readable .npy array file",
                "words.npy": "words.npy: expected an N x 3+ array of real numbers (a scan), "
                             "got <U1 (1, 3)",
                "image.npz": "image.npz: not a readable .npz array file"}
    for name, content in cases.items():
        path = tmp_path / name
        if isinstance(content, bytes):
            path.write_bytes(content)
        elif content is not None:
            np.save(path, content)
        assert main(["project", str(path), "--out", str(tmp_path / "out")]) == 2
        assert expected[name] in _one_line(capsys, "project")
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    assert main(["project", str(scan), "--out", str(blocker / "sub")]) == 2
    assert f"{blocker / 'sub'}: Not a directory" in _one_line(capsys, "project")


def test_config_check_binary_file_and_unknown_preset(tmp_path: Path, capsys) -> None:
    binary = tmp_path / "model.bin"
    binary.write_bytes(bytes(range(256)))
    assert main(["config", "check", "--config", str(binary)]) == 2
    assert "is not a text (UTF-8) file" in _one_line(capsys, "config")
    preset = tmp_path / "preset.yaml"
    preset.write_text("sensor:\n  preset: nosuch\n")
    assert main(["config", "check", "--config", str(preset)]) == 2
    line = _one_line(capsys, "config")
    assert f"{preset}: sensor.preset: unknown preset 'nosuch'" in line
    preset.write_text("sensor:\n  preset: vlp-16\n")
    assert main(["config", "check", "--config", str(preset)]) == 0
