"""Where the scenario of a ``bullet-cbf run`` folder is, found from the folder's files
alone (nothing here loads or validates a scenario, which would import its controllers):
the one search behind the plots' safety radius (read as TOML data) and the video's
re-run (loaded, checked against ``scenario_sha256``); and what a folder of figures holds
(:data:`PLOT_LAYOUT`, the guard of ``plot --out`` and of the ``figures/`` subfolders of
the ``reproduce`` folders)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from bullet_cbf.sim.output import FILE, Layout


def run_scenario_files(folder: Path, summary: dict[str, Any]) -> list[tuple[Path, Path | None]]:
    """The files that may hold a run folder's scenario, in the order to try them, each
    with the folder its relative controller paths resolve in (None: the file's own).

    The folder's ``scenario.toml`` copy (resolving where the original file was,
    ``summary["scenario_path"]``), the original file, a copy in the parent folder, and
    the shipped scenario named ``summary["scenario"]``; only files that exist.
    """
    from bullet_cbf.paths import SCENARIOS_DIR

    folder = Path(folder)
    original = summary.get("scenario_path")
    original = Path(original) if isinstance(original, str) else None
    found: list[tuple[Path, Path | None]] = [
        (folder / "scenario.toml", None if original is None else original.parent)
    ]
    if original is not None:
        found.append((original, None))
    found.append((folder.parent / "scenario.toml", None))
    name = summary.get("scenario")
    if isinstance(name, str) and name.isidentifier():
        found.append((SCENARIOS_DIR / f"{name}.toml", None))
    return [(path, base) for path, base in found if path.is_file()]


FIGURE_STEMS = (
    "control_deviation",
    "distance",
    "causality",
    "completion_times",
    "alpha_errors",
    "representative_seed",
    "alpha_plane_*",
    "alpha_time_*",
)
"""Every figure ``plot`` and ``reproduce`` draw (``.png``, ``.pdf``)."""
FIGURE_FILES: Layout = {f"{s}.{e}": FILE for s in FIGURE_STEMS for e in ("png", "pdf")} | {
    "*.gif": FILE,
    "representative_seed.csv": FILE,
    "alpha_trace_*.csv": FILE,
}
"""The files of a figures folder (a :data:`bullet_cbf.sim.output.Layout`): the figures,
``--video``'s GIFs and the data files drawn beside two of them."""
PLOT_LAYOUT: Layout = FIGURE_FILES | {"*": FIGURE_FILES}
"""What ``plot`` writes into its ``--out`` folder: figures, and one subfolder of them per
barrier form of an alpha-table folder."""
