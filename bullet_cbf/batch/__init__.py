"""Batches of seeded trials that lose nothing: running them (:mod:`.run`), one trial and
its row (:mod:`.trial`), where they run (:mod:`.backends`) and the folder on disk
(:mod:`.store`).  The public names are importable from here
(``bullet_cbf.batch.run_batch``, ``BatchOptions``, ``trial``, ``trial_seed``, ...)."""

from bullet_cbf.batch.options import BatchOptions
from bullet_cbf.batch.run import OUTPUTS, BatchResult, run_batch
from bullet_cbf.batch.store import (
    FORMAT,
    MANIFEST,
    RESULTS,
    SCENARIO_COPY,
    BatchError,
    ResultsStore,
    check_identity,
    code_sha256,
    encode_row,
    git_commit,
    read_rows,
    rows_csv,
)
from bullet_cbf.batch.trial import DIGITS, FolderTrial, folder_trial, run_task, trial, trial_seed

__all__ = [
    "DIGITS",
    "FORMAT",
    "MANIFEST",
    "OUTPUTS",
    "RESULTS",
    "SCENARIO_COPY",
    "BatchError",
    "BatchOptions",
    "BatchResult",
    "FolderTrial",
    "ResultsStore",
    "check_identity",
    "code_sha256",
    "encode_row",
    "folder_trial",
    "git_commit",
    "read_rows",
    "rows_csv",
    "run_batch",
    "run_task",
    "trial",
    "trial_seed",
]
