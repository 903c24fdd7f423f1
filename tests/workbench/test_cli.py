"""The CLI: a file the user gave that cannot be used is one line naming the file and what is wrong, exit code 1."""

from __future__ import annotations

from pathlib import Path

import pytest

from workbench.cli import main


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (lambda tmp: ["run", "--params", str(tmp / "missing.yaml")], "missing.yaml: cannot read"),
        (lambda tmp: ["run", "--replay", str(tmp)], "meta.json: missing"),
    ],
)
def test_an_unusable_file_is_one_line_not_a_traceback(tmp_path: Path, capsys, args, message) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(args(tmp_path))
    assert exit_info.value.code == 1
    err = capsys.readouterr().err
    assert err.startswith("workbench: error: ") and message in err
    assert "Traceback" not in err
