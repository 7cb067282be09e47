"""A frame's detection (+ crop) -> its VSI, paper Sec. IV (pure Python, no rclpy): v2eda_node's core and the
offline closed-loop engine's.

:class:`VsiEstimator` holds the frozen batch-1 V2EDA (``models.inference.FrozenV2EDA``) and decides validity:

* "no detection" -> VSI(valid = False) (the BS then tracks Echo-only);
* detected, the model needs the crop and there is none -> VSI(valid = False) (v2eda_node: its crop did not
  come within ``crop_wait_s``, counted ``crop_missing``);
* detected -> V2EDA on the eq. (9) box [x_c, y_c, w, h] and the eq. (10) 64x64 crop -> VSI(valid, theta, phi,
  score of the detection) (eqs. (26)-(27)).
"""

from __future__ import annotations

import numpy as np

from ccisac_msgs_py.types import VSI, Crop, Detection


class VsiEstimator:
    """The VSI of one frame at a time (module docstring). ``model``: a ``FrozenV2EDA`` (or anything with its
    ``predict_angles(box (1, 4), crop (1, 64, 64, 3) | None) -> (theta (1,), phi (1,))`` and ``uses_crop``)."""

    def __init__(self, model):
        self.model = model
        self.uses_crop = bool(getattr(model, "uses_crop", True))

    @classmethod
    def from_weights(cls, name: str, weights_dir: str | None = None) -> VsiEstimator:
        """v2eda_node's model: the registry's ``name`` (``model_names.V2EDA_NAMES``) from ``weights_dir`` (None:
        the shipped weights), frozen for batch 1. Raises what ``models.weights.load_weights`` raises."""
        from .models.inference import FrozenV2EDA
        from .models.weights import load_weights

        model, _meta = load_weights(name, weights_dir or None)
        return cls(FrozenV2EDA(model.eval(), name))

    def vsi(self, det: Detection, crop: Crop | None) -> VSI:
        """The VSI of the frame of ``det`` (stamped with it); ``crop``: its crop, or None when it has none."""
        if not det.detected or (self.uses_crop and crop is None):
            return VSI(det.stamp_ns, False)
        image = crop.image[None] if (self.uses_crop and crop is not None) else None
        theta, phi = self.model.predict_angles(np.array([det.box_xywh]), image)
        return VSI(det.stamp_ns, True, float(theta[0]), float(phi[0]), det.score)
