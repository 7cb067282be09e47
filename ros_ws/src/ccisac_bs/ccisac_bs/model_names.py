"""The names of the learning modules' registry (``ccisac_bs.models.MODELS``), without torch.

A node validates its ``model`` parameter against these names before it loads torch and the weights;
``ccisac_bs.models`` builds its registry from the same tables, so the two cannot disagree.
"""

from __future__ import annotations

#: V2EDA CLI name -> ``V2EDAConfig.variant`` (paper Sec. IV and its ablations, docs/models.md).
V2EDA_VARIANTS = {"v2eda": "full", "v2eda-nocrop": "nocrop", "v2eda-concat": "concat",
                  "v2eda-single-token": "single-token"}
#: MMFE CLI name -> ``MMFEConfig.fusion`` (paper Sec. V; "mean" is MMFE w/o Fuse).
MMFE_FUSIONS = {"mmfe": "grif", "mmfe-nofuse": "mean"}
#: The Echo-only baseline (paper Sec. VI-B).
ECHO_ONLY = "echo-only"

V2EDA_NAMES = tuple(V2EDA_VARIANTS)
MODEL_NAMES = (*V2EDA_NAMES, *MMFE_FUSIONS, ECHO_ONLY)
