"""One sensing slot of a closed-loop run, as the graph records it and as the offline engine produces it.

A run (live graph, lockstep graph or offline engine) is a list of :class:`SlotRecord`, one per camera
frame the BS decided on, in frame order. The closed-loop metrics (``ccisac_bringup.study.closed_loop``)
read only this, so the three clocks are measured by one function. ``ccisac-eval`` builds the records
from a recording's contract topics, joined by header stamp (the frame's capture time).
"""

from __future__ import annotations

from dataclasses import dataclass

from ccisac_msgs_py.types import ESI, MSI, VSI, BeamDecision, SlotResources, UAVTruth


@dataclass(frozen=True)
class SlotRecord:
    """The slot of one camera frame.

    ``stamp_ns``: the frame's capture time [ns] (the header stamp of every record below);
    ``frame_index``: the scenario's global frame index (``UAVTruth.frame_index``);
    ``truth``: the UAV at capture; ``vsi``: the VSI the slot used (None: vision missing);
    ``esi``, ``msi``, ``beam``, ``resources``: what bs_node publishes for the slot.
    """

    stamp_ns: int
    frame_index: int
    truth: UAVTruth
    vsi: VSI | None
    esi: ESI
    msi: MSI
    beam: BeamDecision
    resources: SlotResources
