"""Where the shipped assets, scenarios and example controllers live (wheel or checkout).

The example controllers (``controllers/``: ``template.py``, ``idm.py``) are files a user
copies and names by path; the built-ins are the package :mod:`bullet_cbf.controllers`.
"""

from __future__ import annotations

from pathlib import Path

_PKG = Path(__file__).resolve().parent


def _shipped(name: str) -> Path:
    inside = _PKG / "_shipped" / name
    if inside.is_dir():
        return inside
    return _PKG.parent / name


ASSETS_DIR = _shipped("assets")
SCENARIOS_DIR = _shipped("scenarios")
CONTROLLERS_DIR = _shipped("controllers")
