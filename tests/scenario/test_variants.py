"""The shipped scenario variants are generated from their base scenario's text.

``ramp_merge_cautious.toml`` and ``ramp_merge_paper.toml`` are ``ramp_merge.toml`` with a
few changes, ``roundabout_entry.toml`` is ``roundabout.toml`` with one: :data:`VARIANTS`
states each variant as those changes (text edits of the base, each of which must match
the base exactly as often as it says) and nothing else.  The shipped files stay whole
files (the loader, ``bullet-cbf run NAME`` and the stored output digests read them), so
the test is that each file *is* the text generated from its base: a change to a base
reaches its variants by regenerating them, ``python tests/scenario/test_variants.py
--write``, never by editing a copy by hand.
"""

from __future__ import annotations

import re
import sys
from dataclasses import dataclass

import pytest

from bullet_cbf import scenario
from bullet_cbf.paths import SCENARIOS_DIR


@dataclass(frozen=True)
class Edit:
    """``old`` (a literal, or a pattern) becomes ``new``, ``count`` times in the base."""

    old: str | re.Pattern[str]
    new: str
    count: int = 1


@dataclass(frozen=True)
class Variant:
    base: str
    edits: tuple[Edit, ...]


def _name(base: str, name: str, old_description: str, description: str) -> Edit:
    return Edit(
        f'name = "{base}"\ndescription = "{old_description}"\n',
        f'name = "{name}"\ndescription = "{description}"\n',
    )


RAMP_DESCRIPTION = "Ego on the on-ramp, one assertive CBF-QP car on the main lane"
RAMP_SPAWN = "start = { distance_to_merge = [58.0, 66.0] }\n"

VARIANTS = {
    "ramp_merge_cautious": Variant(
        "ramp_merge",
        (
            Edit(
                "# The main-lane car is assertive (α = [3, 0.1]): it yields late, so an"
                " impact-aware\n# ego has little to gain here (the control of the efficiency"
                " experiment; the\n# cautious variant is ramp_merge_cautious.toml).\n",
                "# ramp_merge.toml with one change: the main-lane car is cautious"
                " (α = [0.5, 0.02]):\n# it starts giving way far from the ego, which is where"
                " an impact-aware ego, by\n# making room for it, gains time (the efficiency"
                " scenario of the paper's ramp\n# experiment; ramp_merge.toml, with an"
                " assertive car, is the control).\n",
            ),
            _name(
                "ramp_merge",
                "ramp_merge_cautious",
                RAMP_DESCRIPTION,
                "Ego on the on-ramp, one cautious CBF-QP car on the main lane",
            ),
            Edit("alpha = [3.0, 0.1]\n", "alpha = [0.5, 0.02]\n"),
        ),
    ),
    "ramp_merge_paper": Variant(
        "ramp_merge",
        (
            Edit(  # the base's whole description, up to its completion line
                re.compile(r"\A# Highway on-ramp merge.*?(?=^# Completion:)", re.S | re.M),
                "# ramp_merge.toml with one change: both cars start 38–46 m before the merge"
                " point,\n# the paper's range (Sec. IV-B).  On physical cars that is too close:"
                " the two cars\n# start 12–16 m apart on converging lanes, and their CBF-QPs"
                " conflict from the first\n# ticks.  With the paper's barrier form"
                ' (barrier = "paper") the safety set is left\n# in 4 of 20 noise-free seeds'
                " (tests/test_controllers_sim.py pins the\n# numbers); the acceleration-level"
                " form keeps h ≥ 0.  The ego starts 0.8–1.4 m up\n# the descent: the descent"
                " cannot reach closer to the merge point (bullet_cbf.world.track).\n",
            ),
            _name(
                "ramp_merge",
                "ramp_merge_paper",
                RAMP_DESCRIPTION,
                "Ramp merge with the paper's spawn, 38–46 m before the merge point",
            ),
            Edit(RAMP_SPAWN, "start = { distance_to_merge = [38.0, 46.0] }\n", count=2),
        ),
    ),
    "roundabout_entry": Variant(
        "roundabout",
        (
            Edit(
                re.compile(r"\A"),
                "# The roundabout of roundabout.toml with ONE change: s3 starts at ring"
                " s = 128 m\n# instead of 105 m, so that it reaches the ego's entry"
                " (ring s ≈ 160 m) when the\n# ego does and the two must resolve who goes"
                " first: the paper's Fig. 4 (the ego and\n# a circulating car at an entry,"
                " a deadlock under CBF-QP).  In roundabout.toml the\n# ego never comes within"
                " reach of another car's constraint, so an impact-aware and a\n# CBF-QP ego"
                " drive identically there.  s3's start was chosen on development seeds\n#"
                " (batch seed 1, 8 paired trials, acceleration-level drivers) among 124, 128,"
                " 136 and\n# 140 m: at 136 and 140 m s3 passes the entry before the ego"
                " arrives (no interaction:\n# 0 % gain); at 128 m a CBF-QP ego and s3 stand"
                " off at the entry (2 of 8 deadlocks).\n# Used by `bullet-cbf reproduce"
                " efficiency`; the α-table experiment keeps roundabout.toml.\n",
            ),
            Edit(
                "#   * s1, s2, s3, s7 and the ego circulate or merge where nobody conflicts"
                " with them:\n",
                "#   * s1, s2, s7 (in roundabout.toml also s3 and the ego) circulate or merge"
                " where\n#     nobody conflicts with them:\n",
            ),
            _name(
                "roundabout",
                "roundabout_entry",
                "Single-lane roundabout, ego + seven CBF-QP drivers (paper Fig. 1)",
                "Roundabout with s3 meeting the ego at its entry",
            ),
            Edit("start = { s = 105.0 }\n", "start = { s = 128.0 }  # roundabout.toml: 105.0\n"),
        ),
    ),
}
"""Every shipped scenario that is another one with changes: its base and the changes."""


def generate(name: str) -> str:
    """The text of variant ``name``: its base's shipped text with the variant's edits."""
    variant = VARIANTS[name]
    text = (SCENARIOS_DIR / f"{variant.base}.toml").read_text(encoding="utf-8")
    for edit in variant.edits:
        pattern = edit.old if isinstance(edit.old, re.Pattern) else re.compile(re.escape(edit.old))
        text, n = pattern.subn(lambda _m, new=edit.new: new, text)
        if n != edit.count:
            raise ValueError(
                f"{name}: {edit.old!r} occurs {n} times in {variant.base}.toml, "
                f"expected {edit.count}: update VARIANTS"
            )
    return text


@pytest.mark.parametrize("name", sorted(VARIANTS))
def test_the_shipped_variant_is_generated_from_its_base(name):
    """The shipped file is its generated text, byte for byte, and loads as ``name``."""
    assert (SCENARIOS_DIR / f"{name}.toml").read_text(encoding="utf-8") == generate(name), (
        f"scenarios/{name}.toml is not {VARIANTS[name].base}.toml with its edits: run "
        "python tests/scenario/test_variants.py --write"
    )
    assert scenario.loads(generate(name), f"{name}.toml").spec.name == name


if __name__ == "__main__" and sys.argv[1:] == ["--write"]:
    for name in VARIANTS:
        (SCENARIOS_DIR / f"{name}.toml").write_text(generate(name), encoding="utf-8")
        print(f"wrote scenarios/{name}.toml")
