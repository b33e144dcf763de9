"""Loading a scenario refuses bad input early (bullet_cbf.scenario.load, issue 24):
special files and oversized files before they are read, counts and depths before any
validation allocates, other encodings by name; and a bare name finds ``./NAME.toml``
before the shipped scenario of that name, as ``docs/outputs.md`` says."""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

import pytest
from cli_helpers import one_error, ramp_text, run_cli

from bullet_cbf import scenario
from bullet_cbf.paths import SCENARIOS_DIR
from bullet_cbf.scenario import MAX_EVENTS, MAX_FILE_BYTES, MAX_VEHICLES, ScenarioError


def _within(seconds: float, fn) -> object:
    """``fn()``'s result or exception, failing the test if it takes longer (a hang)."""
    box: list = []

    def call() -> None:
        try:
            box.append(fn())
        except BaseException as exc:
            box.append(exc)

    worker = threading.Thread(target=call, daemon=True)
    worker.start()
    worker.join(seconds)
    assert box, f"did not return within {seconds} s"
    return box[0]


def test_special_files_are_refused_before_they_are_read(tmp_path: Path, capsys) -> None:
    fifo = tmp_path / "pipe.toml"
    os.mkfifo(fifo)  # no writer: reading it would block forever
    cases = {
        "/dev/zero": "zero: is a device, not a regular file",
        str(fifo): "pipe.toml: is a FIFO, not a regular file",
    }
    for path, message in cases.items():
        got = _within(5.0, lambda path=path: scenario.load(path))
        assert isinstance(got, ScenarioError) and str(got) == message
        rc, _, err = _within(10.0, lambda path=path: run_cli(capsys, "run", path, "--out", "o"))
        assert rc == 2 and one_error(err) == message
    assert not Path("o").exists()


def test_an_oversized_file_or_text_is_refused_before_parsing(tmp_path: Path) -> None:
    big = tmp_path / "big.toml"
    with open(big, "wb") as fh:
        fh.truncate(MAX_FILE_BYTES + 1)  # sparse: costs no disk
    t0 = time.perf_counter()
    with pytest.raises(ScenarioError, match=r"^big\.toml: larger than 4194304 bytes"):
        scenario.load(big)
    with pytest.raises(ScenarioError, match=r"^<string>: longer than 4194304 characters"):
        scenario.loads("#" * (MAX_FILE_BYTES + 1))
    assert time.perf_counter() - t0 < 5.0


def test_counts_and_depths_are_checked_before_validation_allocates() -> None:
    data = scenario.load("ramp_merge").spec.model_dump(mode="json")
    car = data["vehicles"][1]
    million = dict(data, vehicles=[car] * 10**6)
    t0 = time.perf_counter()
    with pytest.raises(ScenarioError, match=rf"^x: vehicles: at most {MAX_VEHICLES} entries"):
        scenario.from_dict(million, "x")
    assert time.perf_counter() - t0 < 1.0  # refused before any of them is looked at
    more = dict(data, vehicles=[dict(car, id=f"c{i}") for i in range(MAX_VEHICLES + 1)])
    with pytest.raises(ScenarioError, match=r"^x: vehicles: at most 100 entries, got 101"):
        scenario.from_dict(more, "x")
    events = [{"trigger": {"type": "time", "at": 1.0}, "action": {"type": "end_trial"}}]
    with pytest.raises(ScenarioError, match=rf"^x: events: at most {MAX_EVENTS} entries"):
        scenario.from_dict(dict(data, events=events * (MAX_EVENTS + 1)), "x")
    loop: dict = {}
    loop["again"] = loop  # a circular reference is nested too deeply
    with pytest.raises(ScenarioError, match=r"nested more than 32 levels deep"):
        scenario.from_dict(dict(data, noise=loop), "x")


def test_other_encodings_are_named_and_a_utf8_bom_is_dropped(tmp_path: Path) -> None:
    text = ramp_text()
    path = tmp_path / "ramp.toml"
    path.write_bytes(b"\xef\xbb\xbf" + text.encode())
    assert scenario.load(path).vehicle_ids == ["ego", "s1"]
    assert scenario.loads("\ufeff" + text).vehicle_ids == ["ego", "s1"]
    assert scenario.loads(text.encode()).vehicle_ids == ["ego", "s1"]  # bytes, like a file
    for encoding, words in (("utf-16", "is UTF-16 text"), ("utf-16-le", "NUL byte at line 1")):
        path.write_bytes(text.encode(encoding))
        with pytest.raises(ScenarioError, match=rf"^ramp\.toml: {words}"):
            scenario.load(path)
    with pytest.raises(ScenarioError, match=r"scenario text must be str or bytes, got int"):
        scenario.loads(5)


def test_a_bare_name_finds_name_toml_in_the_current_folder_first(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    assert scenario.find("roundabout") == SCENARIOS_DIR / "roundabout.toml"
    Path("roundabout").mkdir()  # a folder of that name (a results folder) does not win
    assert scenario.find("roundabout") == SCENARIOS_DIR / "roundabout.toml"
    Path("roundabout.toml").write_text(ramp_text())
    assert scenario.find("roundabout") == Path("roundabout.toml")
    assert scenario.load("roundabout").vehicle_ids == ["ego", "s1"]  # the local file
