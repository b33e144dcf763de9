"""``python -m bullet_cbf.cli``: the same command as ``bullet-cbf``."""

from bullet_cbf.cli import entry

entry()
