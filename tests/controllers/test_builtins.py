"""The built-in controllers are a package (:mod:`bullet_cbf.controllers`): importable,
subclassable from a user's file, named by name, import string, path and entry point, and
the specs stored before they moved (``…/controllers/cbf_qp.py:CbfQp``) still load.

The shipped ``controllers/`` folder holds the examples a user copies (``template.py``,
``idm.py``); they run as named by path.  ``import bullet_cbf`` and plotting a folder
import none of the controllers.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from cli_helpers import edit, ramp_text, read_csv, read_summary, rows_of, run_cli, write_ramp

import bullet_cbf
from bullet_cbf import control, scenario
from bullet_cbf.paths import CONTROLLERS_DIR
from bullet_cbf.sim import Simulation, output

ROOT = Path(bullet_cbf.__file__).resolve().parent.parent

CAP = 3.0
"""What the user's subclass caps the built-in CBF-QP's command at [m/s]."""

MY_QP = f"""
from bullet_cbf.controllers import CbfQp


class MyQp(CbfQp):
    '''The built-in CBF-QP, its command capped at {CAP} m/s.'''

    def act(self, obs):
        decision = super().act(obs)
        decision.speed = min(decision.speed, {CAP})
        return decision


class Same(CbfQp):
    '''The built-in as it is (decides in the built-in's batches).'''
"""


def run_subprocess(code: str) -> str:
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=False,
        env=os.environ | {"PYTHONPATH": str(ROOT)},
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    return done.stdout.strip()


def test_the_built_ins_import_as_classes_and_are_the_registered_ones() -> None:
    from bullet_cbf.controllers import CbfQp, Constant, Idm, ImpactAware, Nominal, Scripted

    names = {
        "nominal": Nominal, "constant": Constant, "scripted": Scripted, "cbf_qp": CbfQp,
        "impact_aware": ImpactAware, "idm": Idm,
    }  # fmt: skip
    assert set(names) == set(control.BUILTIN)
    for name, cls in names.items():
        assert control.resolve(name) is cls
        assert control.resolve(control.BUILTIN[name]) is cls  # the import string
        assert control.resolve(f"bullet_cbf.controllers:{cls.__name__}") is cls
        assert issubclass(cls, control.Controller)
    import bullet_cbf.controllers as pkg

    assert set(pkg.__all__) <= set(dir(pkg))
    with pytest.raises(AttributeError, match="no attribute 'Nope'"):
        pkg.Nope  # noqa: B018


def test_import_bullet_cbf_imports_no_controller_and_one_name_imports_one_module() -> None:
    code = (
        "import sys, bullet_cbf, bullet_cbf.control\n"
        "print(sorted(m for m in sys.modules if m.startswith('bullet_cbf.controllers')))\n"
        "from bullet_cbf.controllers import Nominal\n"
        "print(sorted(m for m in sys.modules if m.startswith('bullet_cbf.controllers')))\n"
    )
    before, after = run_subprocess(code).splitlines()
    assert before == "[]"
    assert after == "['bullet_cbf.controllers', 'bullet_cbf.controllers.nominal']"


def test_a_user_subclass_of_cbf_qp_runs_from_the_command_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """``--controller s1=my.py:MyQp`` (relative to the current folder): its ``act`` decides
    (the built-in's batch would not know of the cap, so the subclass decides alone)."""
    (tmp_path / "my.py").write_text(MY_QP)
    ramp = write_ramp(tmp_path)
    monkeypatch.chdir(tmp_path)
    for spec, out in (("my.py:MyQp", "mine"), ("cbf_qp", "builtin")):
        rc, _, err = run_cli(
            capsys, "run", ramp, "--seed", 2, "--duration", 1.5, "--controller", f"s1={spec}",
            "--out", out,
        )  # fmt: skip
        assert rc == 0, err
        assert read_summary(tmp_path / out)["controller_errors"] == []
    mine = [float(r["cmd_speed"]) for r in rows_of(read_csv(tmp_path / "mine"), "s1")]
    builtin = [float(r["cmd_speed"]) for r in rows_of(read_csv(tmp_path / "builtin"), "s1")]
    assert len(mine) == len(builtin) == 30
    assert max(builtin) > CAP + 1.0  # the cap is visible
    assert max(mine) <= CAP
    assert read_summary(tmp_path / "mine")["controllers"]["s1"] == "my.py:MyQp"


def test_a_user_subclass_named_in_a_scenario_file_takes_the_built_ins_params(
    tmp_path: Path,
) -> None:
    """``controller = "ctrl/my.py:MyQp"`` relative to the scenario file, with a parameter
    of the built-in's ``Params`` (validated as for ``cbf_qp``)."""
    (tmp_path / "ctrl").mkdir()
    (tmp_path / "ctrl" / "my.py").write_text(MY_QP)
    s1 = '[[vehicles]]\nid = "s1"\n'
    text = edit(ramp_text(), s1, s1 + 'controller = "ctrl/my.py:MyQp"\nparams = { q = 3 }\n')
    path = write_ramp(tmp_path, text, "mine.toml")
    with Simulation(scenario.load(path), seed=1, duration=1.0) as sim:
        ctrl = sim.agents["s1"].controller
        assert type(ctrl).__name__ == "MyQp" and ctrl.params.q == 3
        assert control.batch_key(ctrl) is None
        cmds = []
        for _ in range(10):
            sim.step()
            cmds.append(sim.agents["s1"].cmd)
        assert max(cmds) <= CAP and sim.log.controller_errors == []
    bad = edit(text, "params = { q = 3 }", "params = { q = 0 }")
    with pytest.raises(scenario.ScenarioError, match=r"vehicles\[1\]\.params\.q: Input"):
        scenario.load(write_ramp(tmp_path, bad, "bad.toml"))


def test_a_subclass_that_changes_nothing_decides_in_the_built_ins_batch(tmp_path: Path) -> None:
    (tmp_path / "my.py").write_text(MY_QP)
    same = control.create(f"{tmp_path / 'my.py'}:Same")
    assert control.batch_key(same) == control.batch_key(control.create("cbf_qp")) is not None
    assert control.batch_key(control.create(f"{tmp_path / 'my.py'}:MyQp")) is None
    assert control.batch_key(control.create("cbf_qp", {"solver": "daqp"})) is None


def test_an_entry_point_may_name_a_subclass_of_a_built_in(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    site = tmp_path / "site"
    (site / "qp_ep_pkg").mkdir(parents=True)
    (site / "qp_ep_pkg" / "__init__.py").write_text(MY_QP)
    info = site / "qp_ep_pkg-1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: qp-ep-pkg\nVersion: 1.0\n")
    (info / "entry_points.txt").write_text("[bullet_cbf.controllers]\nmy_qp = qp_ep_pkg:MyQp\n")
    monkeypatch.syspath_prepend(str(site))
    monkeypatch.delitem(sys.modules, "qp_ep_pkg", raising=False)
    from bullet_cbf.controllers import CbfQp

    cls = control.resolve("my_qp")
    assert cls.__name__ == "MyQp" and issubclass(cls, CbfQp)


OLD_SPECS = [
    "controllers/nominal.py:Nominal",
    "controllers/constant.py:Constant",
    "controllers/constant.py:Scripted",
    "controllers/cbf_qp.py:CbfQp",
    "controllers/impact_aware.py:ImpactAware",
    "controllers/idm.py:Idm",
]
"""The old shipped files (``control.BUILTIN`` before the package), as a spec names them."""


@pytest.mark.parametrize("old", OLD_SPECS)
def test_a_stored_path_to_an_old_shipped_file_names_the_built_in(old: str, tmp_path: Path) -> None:
    """Relative (to a folder whose ``controllers/`` no longer holds it), absolute (a
    checkout or a wheel, ``…/_shipped/controllers/``), as a scenario text, a batch
    manifest or a counterexample file stored it."""
    file, name = old.split(":")
    want = control.resolve(control.MOVED_FILES[old.removeprefix("controllers/")])
    assert want.__name__ == name and want.__module__.startswith("bullet_cbf.controllers.")
    assert control.resolve(old, tmp_path) is want
    assert control.resolve(old, tmp_path / "scenarios" / "..") is want
    assert control.resolve(f"{tmp_path / 'old_checkout' / file}:{name}") is want
    wheel = tmp_path / "site-packages" / "bullet_cbf" / "_shipped" / file
    assert control.resolve(f"{wheel}:{name}") is want
    if name != "Idm":  # the shipped folder holds the example idm.py (below)
        assert control.resolve(f"{CONTROLLERS_DIR / file.split('/')[1]}:{name}") is want


def test_a_path_that_is_no_old_built_in_is_still_a_missing_file(tmp_path: Path) -> None:
    for spec in ("controllers/cbf_qp.py:Other", "mine/cbf_qp.py:CbfQp", "controllers/x.py:X"):
        with pytest.raises(control.ControllerError, match="controller file not found"):
            control.resolve(spec, tmp_path)
    # a file that exists is loaded as it is, even where an old built-in was
    (tmp_path / "controllers").mkdir()
    (tmp_path / "controllers" / "cbf_qp.py").write_text("class CbfQp:\n    def act(self, o):\n"
                                                        "        return 1.0\n")  # fmt: skip
    cls = control.resolve("controllers/cbf_qp.py:CbfQp", tmp_path)
    assert cls.__module__.startswith("bullet_cbf_user_controllers.")


def test_an_old_scenario_text_naming_the_shipped_file_drives_as_the_name(tmp_path: Path) -> None:
    """A copy of a scenario that named ``../controllers/cbf_qp.py:CbfQp`` (relative to the
    ``scenarios/`` folder) runs the same trajectory, byte for byte, as ``cbf_qp``."""
    (tmp_path / "scenarios").mkdir()
    text = edit(
        ramp_text(), 'controller = "cbf_qp"', 'controller = "../controllers/cbf_qp.py:CbfQp"'
    )
    old = write_ramp(tmp_path / "scenarios", text, "old.toml")
    runs = []
    for sc in (scenario.load(old), scenario.loads(ramp_text(), "ramp.toml")):
        with Simulation(sc, seed=4, duration=1.0) as sim:
            runs.append(output.trajectory_csv(sim.run()))
            assert sim.log.controller_errors == []
    assert runs[0] == runs[1]


def test_a_batch_folder_storing_an_old_path_reruns(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from bullet_cbf.batch import folder_trial

    old = f"{tmp_path / 'gone' / 'controllers' / 'cbf_qp.py'}:CbfQp"
    out = tmp_path / "batch"
    rc, _, err = run_cli(
        capsys, "batch", write_ramp(tmp_path), "--trials", 1, "--duration", 0.5, "--workers",
        1, "--no-progress", "--controller", f"s1={old}", "--out", out,
    )  # fmt: skip
    assert rc == 0, err
    again = folder_trial(out, 0)
    assert again.controllers == {"s1": old}
    with Simulation(again.scenario, seed=again.seed, controllers=again.controllers) as sim:
        sim.step()
        assert type(sim.agents["s1"].controller) is control.resolve("cbf_qp")


def test_the_shipped_examples_run_by_path() -> None:
    """``controllers/idm.py:Idm`` drives as ``idm``; its ``PatientIdm`` and the template's
    ``MyController`` run without an error."""
    runs = {}
    for spec in ("idm", "controllers/idm.py:Idm", "controllers/idm.py:PatientIdm",
                 "controllers/template.py:MyController"):  # fmt: skip
        path_spec = spec if ":" not in spec else f"{CONTROLLERS_DIR.parent / spec}"
        sc = scenario.loads(ramp_text(), "ramp.toml")
        with Simulation(sc, seed=5, duration=1.0, controllers={"s1": path_spec}) as sim:
            runs[spec] = output.trajectory_csv(sim.run())
            assert sim.log.controller_errors == [], spec
    assert runs["idm"] == runs["controllers/idm.py:Idm"]
    assert runs["controllers/template.py:MyController"] != runs["idm"]
    patient = control.create(
        f"{CONTROLLERS_DIR / 'idm.py'}:PatientIdm", {"horizon": 30.0, "s0": 3.0}
    )
    assert (patient.params.T, patient.params.horizon, patient.params.s0) == (2.5, 30.0, 3.0)


def test_plotting_a_run_folder_imports_no_controller(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    rc, _, err = run_cli(capsys, "run", write_ramp(tmp_path), "--duration", 0.5, "--out", out)
    assert rc == 0, err
    code = (
        "import sys; from pathlib import Path\n"
        "from bullet_cbf.figures.plots import plot_folder\n"
        f"assert plot_folder(Path({str(out)!r}))\n"
        "print(sorted(m for m in sys.modules if m.startswith('bullet_cbf.controllers')"
        " or m.startswith('bullet_cbf_user_controllers')))\n"
    )
    assert run_subprocess(code) == "[]"
