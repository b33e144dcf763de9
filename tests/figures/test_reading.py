"""``plot`` on damaged folders (bullet_cbf.figures.reading, issue 24): every broken file is
exit 2 with one line naming the file (and the line or the field), never a traceback,
and nothing is written."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from cli_helpers import one_error, run_cli, write_ramp

from bullet_cbf import batch, cli


@pytest.fixture(scope="module")
def folders(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("reading")
    ramp = write_ramp(root)
    run = root / "run"
    assert cli.main(["run", str(ramp), "--duration", "1", "--no-progress", "--out", str(run)]) == 0
    fake = root / "batch"
    fake.mkdir()
    ident = {"scenario": "ramp_merge", "controllers": {}, "seed": 0, "duration": None}
    (fake / batch.MANIFEST).write_text(json.dumps({"identity": ident, "trials": 2}))
    rows = [{"index": i, "status": "ok", "task_time": 3.0 + i} for i in range(2)]
    (fake / batch.RESULTS).write_text("".join(batch.encode_row(r) + "\n" for r in rows))
    return {"run": run, "batch": fake}


def _damage(src: Path, dst: Path, name: str, content: str, append: bool = False) -> Path:
    shutil.copytree(src, dst)
    path = dst / name
    path.write_text((path.read_text() if append else "") + content)
    return dst


CASES = {
    "empty trajectory": ("run", "trajectory.csv", "", False, "trajectory.csv: empty (no header"),
    "header only": ("run", "trajectory.csv", "t,vehicle,x,y\n", False, "no column 'speed'"),
    "garbage row": ("run", "trajectory.csv", 'x,y,"z\n', True, "fields, the header has 20"),
    "not a number": ("run", "trajectory.csv", "zz" + ",0" * 19 + "\n", True, "column t: 'zz'"),
    "summary list": ("run", "summary.json", "[1, 2]", False, "summary.json: expected an object"),
    "summary junk": ("run", "summary.json", "{nope", False, "summary.json: not valid JSON"),
    "causality junk": ("run", "causality.csv", "t,target\n1,s1\n", False, "no column 'neighbour'"),
    "results line": ("batch", batch.RESULTS, "garbage{\n", True, "results.jsonl: line 3 is not"),
    "results index": ("batch", batch.RESULTS, '{"index": "x"}\n', True, "line 3 is not a result"),
    "manifest list": ("batch", batch.MANIFEST, "[]", False, "manifest.json: expected an object"),
    "manifest junk": ("batch", batch.MANIFEST, "{}", False, "no 'identity' of a batch"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_a_damaged_file_is_one_line_naming_it(
    case: str, folders: dict[str, Path], tmp_path: Path, capsys
) -> None:
    kind, name, content, append, words = CASES[case]
    folder = _damage(folders[kind], tmp_path / kind, name, content, append)
    rc, _, err = run_cli(capsys, "plot", folder)
    assert rc == 2, err
    msg = one_error(err)
    assert msg.startswith(str(folder / name)), msg
    assert words in msg, msg
    assert not (folder / "figures").exists()  # nothing written


def test_a_special_file_in_a_folder_is_refused_not_waited_on(
    folders: dict[str, Path], tmp_path: Path, capsys
) -> None:
    import os

    folder = tmp_path / "run"
    shutil.copytree(folders["run"], folder)
    (folder / "summary.json").unlink()
    os.mkfifo(folder / "summary.json")  # would block a plain read forever
    rc, _, err = run_cli(capsys, "plot", folder)
    assert rc == 2
    assert one_error(err) == f"{folder / 'summary.json'}: is a FIFO, not a regular file"
