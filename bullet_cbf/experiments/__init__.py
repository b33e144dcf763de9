"""The paper's experiments over the batch machinery: the efficiency experiment
(:mod:`.efficiency`), the α table (Table I, :mod:`.alpha_table`) and the evaluation of
the ego's causality labels (:mod:`.causality_eval`); their reports (:mod:`.report`).

``bullet-cbf reproduce NAME`` runs :func:`reproduce`; each experiment is imported when it
runs, so importing one does not import the others."""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Any

from bullet_cbf.batch.store import BatchError

EXPERIMENTS = {
    "efficiency": "bullet_cbf.experiments.efficiency:reproduce_efficiency",
    "alpha-table": "bullet_cbf.experiments.alpha_table.table:reproduce_alpha_table",
}
"""``bullet-cbf reproduce NAME`` → ``module:function`` that runs it and writes its report
(paper Sec. IV-B; paper Table I, α-estimation accuracy)."""


def reproduce(name: str, out: Path, **options: Any) -> dict[str, Path]:
    """Run the named paper experiment (see :data:`EXPERIMENTS`); return its report files."""
    if name not in EXPERIMENTS:
        raise BatchError(f"reproduce: unknown experiment '{name}' ({', '.join(EXPERIMENTS)})")
    module, func = EXPERIMENTS[name].split(":")
    return getattr(importlib.import_module(module), func)(Path(out), **options)
