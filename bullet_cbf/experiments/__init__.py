"""The paper's experiments over the batch machinery: the efficiency experiment
(:mod:`.efficiency`), the α table (Table I, :mod:`.alpha_table`) and the evaluation of
the ego's causality labels (:mod:`.causality_eval`, reported by :mod:`.causality_report`),
the falsification samplers (:mod:`.falsification`) and the noise-free safety table
(:mod:`.safety`);
their reports (:mod:`.report`).

``bullet-cbf reproduce NAME`` runs :func:`reproduce`; each experiment is imported when it
runs, so importing one does not import the others."""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Any

from bullet_cbf.batch.options import BatchOptions
from bullet_cbf.batch.store import BatchError

EXPERIMENTS = {
    "efficiency": "bullet_cbf.experiments.efficiency:reproduce_efficiency",
    "alpha-table": "bullet_cbf.experiments.alpha_table.table:reproduce_alpha_table",
    "causality": "bullet_cbf.experiments.causality_report:reproduce_causality",
    "falsification": "bullet_cbf.experiments.falsification:reproduce_falsification",
    "safety": "bullet_cbf.experiments.safety:reproduce_safety",
    "rl": "bullet_cbf.experiments.rl_report:reproduce_rl",
}
"""``bullet-cbf reproduce NAME`` → ``module:function`` that runs it and writes its report
(paper Sec. IV-B; paper Table I, α-estimation accuracy; the CMS labels of Fig. 1 scored
against the target's active constraints; the falsification samplers compared, issue 25;
every shipped scenario noise-free in every barrier form, issue 26; the RL benchmark,
issue 28)."""


def reproduce(
    name: str, out: Path, options: BatchOptions | None = None, **kwargs: Any
) -> dict[str, Path]:
    """Run the named paper experiment (see :data:`EXPERIMENTS`) with the batch
    ``options`` (``trials`` None: the experiment's own default) and its own ``kwargs``;
    return its report files."""
    if name not in EXPERIMENTS:
        raise BatchError(f"reproduce: unknown experiment '{name}' ({', '.join(EXPERIMENTS)})")
    module, func = EXPERIMENTS[name].split(":")
    run = getattr(importlib.import_module(module), func)
    return run(Path(out), options or BatchOptions(), **kwargs)
