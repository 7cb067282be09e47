"""``ccisac-scene3d RECORDING.mcap --out FILE.png``: the 3-D view of a recording, drawn from its spatial topics.

What Foxglove's 3-D panel shows of a ``graph.mcap`` (docs/graph.md, "Spatial topics"), rendered with matplotlib
from the recorded messages alone: the frames of ``/ccisac/tf_static/camera`` and ``/ccisac/tf/uav`` (the BS at
the origin of ``bs_enu``, the camera and its frustum ``/ccisac/camera/frustum`` placed by the camera's transform,
the UAV's track and its position at the slot), and the slot's ``/ccisac/bs/markers`` as recorded (the scanned
beams' cells, the chosen beam, the VSI / ESI / MSI rays, the ESI range; their recorded colours). One panel per
slot: by default the slot that lit the most beams and the middle slot of the longest track (``--stamp`` picks
others). It prints, per panel, the slot's label and the angle between the MSI ray and the true direction.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ccisac_msgs_py import cli, frames, spatial, topics
from ccisac_msgs_py.convert import stamp_from_msg

#: What the view reads of the recording.
READ = (topics.TF_CAMERA, topics.TF_UAV, topics.CAMERA_FRUSTUM, topics.BS_MARKERS)
#: At most this many panels.
MAX_PANELS = 3


@dataclass
class Recording:
    """The spatial topics of one recording: the camera's transform (4x4, camera -> bs_enu), the frustum's
    segments [m] in the camera frame, the UAV's positions [m] by stamp [ns], the BS markers by stamp (ns -> marker)."""

    camera: np.ndarray | None = None
    frustum: np.ndarray | None = None
    uav: dict[int, np.ndarray] = field(default_factory=dict)
    markers: dict[int, dict] = field(default_factory=dict)

    @property
    def stamps(self) -> list[int]:
        return sorted(self.markers)


def load(path: Path) -> Recording:
    """Read the spatial topics of ``path`` (``ValueError`` naming what is missing)."""
    from ccisac_msgs_py.mcap_io import read_messages

    rec = Recording()
    for m in read_messages(path, [t.name for t in READ], allow_partial=True):
        msg = m.deserialize()
        if m.topic == topics.TF_CAMERA.name:
            rec.camera = spatial.transform_matrix(msg)
        elif m.topic == topics.TF_UAV.name:
            rec.uav[stamp_from_msg(msg.header.stamp)] = spatial.transform_matrix(msg)[:3, 3]
        elif m.topic == topics.CAMERA_FRUSTUM.name:
            rec.frustum = spatial.marker_segments(msg.markers[0])
        elif msg.markers:
            rec.markers[stamp_from_msg(msg.markers[0].header.stamp)] = {mk.ns: mk for mk in msg.markers}
    missing = [t.name for t, have in zip(READ, (rec.camera is not None, rec.uav, rec.frustum is not None,
                                                  rec.markers)) if not have]
    if missing:
        raise ValueError(f"{path}: no {', '.join(missing)} (a recording of ccisac-launch with the spatial topics)")
    return rec


def _scanned(markers: dict) -> int:
    m = markers.get(spatial.NS_SCANNED)
    return 0 if m is None or m.action != 0 else len(m.points)


def default_stamps(rec: Recording) -> list[int]:
    """The slot that lit the most beams, and the middle slot of the longest run of tracked slots that hit."""
    stamps = rec.stamps
    text = {}
    for s in stamps:
        m = rec.markers[s].get(spatial.NS_LABEL)
        text[s] = m.text if m is not None and m.action == 0 else ""
    out = [max(stamps, key=lambda s: _scanned(rec.markers[s]))]
    best, run = [], []
    for s in stamps:
        run = [*run, s] if text[s].startswith("track") and " hit" in text[s] else []
        if len(run) > len(best):
            best = run
    if best and best[len(best) // 2] not in out:
        out.append(best[len(best) // 2])
    return out


def _segments(marker) -> np.ndarray:
    return spatial.marker_segments(marker).reshape(-1, 2, 3)


def _rgba(marker) -> tuple[float, float, float, float]:
    c = marker.color
    return (c.r, c.g, c.b, max(c.a, 0.3))


def msi_error_deg(rec: Recording, stamp: int) -> float | None:
    """Angle [deg] between the slot's MSI ray and the true direction of the UAV at that stamp (None: no MSI)."""
    m = rec.markers[stamp].get(spatial.NS_MSI)
    if m is None or m.action != 0 or stamp not in rec.uav:
        return None
    ray = spatial.marker_segments(m)[1]
    truth = rec.uav[stamp]
    c = float(ray @ truth / (np.linalg.norm(ray) * np.linalg.norm(truth)))
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))


def draw(ax, rec: Recording, stamp: int) -> None:
    """One panel: the frames, the camera and its frustum, the UAV's track and position, the slot's markers."""
    from mpl_toolkits.mplot3d.art3d import Line3DCollection

    markers = rec.markers[stamp]
    pts = [np.zeros((1, 3))]
    ax.scatter(*np.zeros(3), color="k", marker="^", s=60)
    ax.text(0, 0, -8, "BS", color="k")
    cam = rec.camera
    frustum = rec.frustum.reshape(-1, 3) @ cam[:3, :3].T + cam[:3, 3]
    ax.add_collection3d(Line3DCollection(frustum.reshape(-1, 2, 3), colors=[(0.1, 0.6, 0.6, 0.8)], linewidths=0.8))
    ax.scatter(*cam[:3, 3], color=(0.1, 0.6, 0.6), marker="s", s=40)
    ax.text(*(cam[:3, 3] + (0, 0, -8)), "camera", color=(0.1, 0.5, 0.5))
    pts += [frustum, cam[:3, 3][None]]
    track = np.array([rec.uav[s] for s in sorted(rec.uav)])
    ax.plot(*track.T, color="0.45", linewidth=0.8, linestyle=":")
    if stamp in rec.uav:
        ax.scatter(*rec.uav[stamp], color="r", s=30)
        ax.text(*(rec.uav[stamp] + (0, 0, 5)), "UAV", color="r")
    pts.append(track)
    for ns, width in ((spatial.NS_SCANNED, 0.4), (spatial.NS_CHOSEN, 1.6)):
        m = markers.get(ns)
        if m is not None and m.action == 0 and m.points:
            ax.add_collection3d(Line3DCollection(_segments(m), colors=[_rgba(m)], linewidths=width))
            pts.append(spatial.marker_segments(m))
    for ns in (spatial.NS_VSI, spatial.NS_ESI, spatial.NS_MSI):
        m = markers.get(ns)
        if m is not None and m.action == 0:
            seg = spatial.marker_segments(m)
            ax.plot(*seg.T, color=_rgba(m), linewidth=2.0, label=ns.upper())
            pts.append(seg)
    m = markers.get(spatial.NS_ESI_RANGE)
    if m is not None and m.action == 0:
        p = m.pose.position
        ax.scatter(p.x, p.y, p.z, color=_rgba(m), s=25, marker="o")
    allp = np.concatenate(pts)
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    span = np.maximum(hi - lo, 1.0)
    ax.set(xlim=(lo[0], hi[0]), ylim=(lo[1], hi[1]), zlim=(lo[2], hi[2]), xlabel="E [m]", ylabel="N [m]",
           zlabel="U [m]")
    ax.set_box_aspect(tuple(span))
    ax.view_init(elev=18, azim=-150)  # from the south-west: the beams cross the view
    label = markers.get(spatial.NS_LABEL)
    err = msi_error_deg(rec, stamp)
    title = f"t = {stamp / 1e9:.2f} s: {label.text if label is not None else ''}"
    if err is not None:
        title += f"\nMSI {err:.2f} deg from the truth"
    ax.set_title(title, fontsize=9)
    ax.legend(loc="upper left", fontsize=7)


def build_parser():
    p = cli.ArgumentParser(prog="ccisac-scene3d", description=__doc__.split("\n\n")[0])
    p.add_argument("recording", type=cli.input_file, help="graph.mcap of ccisac-launch")
    p.add_argument("--out", required=True, type=cli.output_file, help="image to write (png, svg, pdf)")
    p.add_argument("--stamp", type=cli.number(0, integer=True), action="append",
                   help=f"header stamp [ns] of a slot to draw (repeatable, up to {MAX_PANELS}; default: the slot "
                   "that lit the most beams and a tracked one)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    try:
        rec = load(args.recording)
    except (ValueError, OSError) as exc:
        return cli.fail("ccisac-scene3d", exc)
    stamps = args.stamp or default_stamps(rec)
    unknown = [s for s in stamps if s not in rec.markers]
    if unknown:
        return cli.fail("ccisac-scene3d", f"--stamp {unknown[0]}: no slot with that stamp; the recording's slots "
                        f"run from {rec.stamps[0]} to {rec.stamps[-1]} ns ({len(rec.stamps)} slots)")
    if len(stamps) > MAX_PANELS:
        return cli.fail("ccisac-scene3d", f"--stamp: at most {MAX_PANELS} slots, got {len(stamps)}")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(6.5 * len(stamps), 6.0))
    for i, s in enumerate(stamps):
        ax = fig.add_subplot(1, len(stamps), i + 1, projection="3d")
        draw(ax, rec, s)
        label = rec.markers[s].get(spatial.NS_LABEL)
        err = msi_error_deg(rec, s)
        d = rec.uav.get(s)
        truth = "" if d is None else ", truth theta {:.1f} deg phi {:.1f} deg d {:.1f} m".format(
            *(math.degrees(a) for a in frames.enu_to_bs_polar(d)[:2]), float(np.linalg.norm(d)))
        print(f"slot {s} ns: {label.text if label is not None else '?'}{truth}"
              + ("" if err is None else f", MSI {err:.2f} deg from it"))
    fig.suptitle(f"{args.recording.name}: bs_enu, from the recorded TF and markers", fontsize=10)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    plt.close(fig)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
