"""bullet_cbf: full-size cars in pybullet, parametric CBF drivers, CMS causality, learned α."""

from __future__ import annotations

__version__ = "0.1.0"

from bullet_cbf import envs as envs  # registers the gymnasium ids (imports gymnasium only)
