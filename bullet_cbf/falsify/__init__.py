"""Falsification: search a scenario's parameters for the trial that breaks a controller
(``bullet-cbf falsify``).  The space file and applying it (:mod:`.space`), the
objectives and the worker task (:mod:`.objective`), the optuna search over the batch
backends (:mod:`.search`), the folder (:mod:`.folder`) and its output files
(:mod:`.outputs`).  This package's ``__init__`` imports nothing of them (plots read a
folder through :mod:`.folder` without the optimiser): import the modules."""
