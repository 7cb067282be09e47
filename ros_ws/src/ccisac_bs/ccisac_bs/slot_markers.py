"""The markers of one sensing slot: what the BS illuminated, chose and believed, for rviz / Foxglove.

A core (no rclpy). :func:`slot_marker_array` turns a :class:`ccisac_bs.slot_physics.SlotRun` and the slot's VSI
into the ``visualization_msgs/MarkerArray`` of ``/ccisac/bs/markers`` (``ccisac_msgs_py.spatial.slot_markers``:
the cells of the beams lit this slot, in scan order and at their own levels, eq. (8); the decision's cell, green
when the UAV was hit; the VSI, ESI and MSI rays; the ESI range; a label with the phase, level and beam count).
"""

from __future__ import annotations

from ccisac_msgs_py import spatial
from ccisac_msgs_py.types import VSI

from .codebook import Beam
from .slot_physics import SlotRun


def beam_cell(beam: Beam) -> spatial.Cell:
    """The cell of a codebook beam in spatial frequency, ``(h_lo, h_hi, v_lo, v_hi)`` [rad] (eq. (7))."""
    return spatial.cell_from_centre(beam.center_psi, beam.width_psi)


def slot_label(run: SlotRun) -> str:
    """One line for the 3-D view: phase, level s, beams illuminated, hit or miss, and the MSI's method."""
    d, msi = run.outcome.beam, run.outcome.msi
    method = f", {msi.method.cli_name}" if msi.valid else ""
    return f"{d.phase.name.lower()} s={d.level} beams={d.beams_scanned} {'hit' if d.hit else 'miss'}{method}"


def slot_marker_array(run: SlotRun, vsi: VSI | None):
    """The MarkerArray of one slot, stamped with the frame's capture time (module docstring)."""
    args, kwargs = _slot_marker_args(run, vsi)
    return spatial.slot_markers(*args, **kwargs)


def slot_marker_cdr(run: SlotRun, vsi: VSI | None) -> bytes:
    """:func:`slot_marker_array` serialised, what ``bs_node`` publishes (``spatial.slot_markers_cdr``: the same
    message, without building it in Python; docs/graph.md, "Per-message cost")."""
    args, kwargs = _slot_marker_args(run, vsi)
    return spatial.slot_markers_cdr(*args, **kwargs)


def _slot_marker_args(run: SlotRun, vsi: VSI | None) -> tuple[tuple, dict]:
    """The arguments of ``spatial.slot_markers`` for one slot."""
    out = run.outcome
    d = out.beam
    esi, msi = out.esi, out.msi
    args = (d.stamp_ns, [beam_cell(b) for b, _t in run.lit], beam_cell(Beam(d.level, d.m_h, d.m_v)), d.hit)
    kwargs = dict(
        vsi=(vsi.theta_rad, vsi.phi_rad) if vsi is not None and vsi.valid else None,
        esi=(esi.theta_rad, esi.phi_rad, esi.range_m) if esi.valid else None,
        msi=(msi.theta_rad, msi.phi_rad) if msi.valid else None,
        label=slot_label(run),
    )
    return args, kwargs
