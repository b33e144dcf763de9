"""Cross Map Smoothness (CMS) causality: which neighbour is the target car reacting to?
The index (Algorithm 1: :func:`cms_index`, :func:`cms_index_batch`, their brute-force
reference, :class:`CmsOptions`) is :mod:`.cms`; the online monitor of the ego and the
ROC AUC are :mod:`.monitor`.  The public names are importable from here
(``bullet_cbf.causality.cms_index``, ...)."""

from bullet_cbf.causality.cms import (
    CmsOptions,
    cms_index,
    cms_index_batch,
    cms_index_bruteforce,
    cms_rows,
    delay_embed,
    make_options,
)
from bullet_cbf.causality.monitor import CausalityMonitor, roc_auc

__all__ = [
    "CausalityMonitor",
    "CmsOptions",
    "cms_index",
    "cms_index_batch",
    "cms_index_bruteforce",
    "cms_rows",
    "delay_embed",
    "make_options",
    "roc_auc",
]
